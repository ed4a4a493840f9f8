#![no_main]
//! `cargo +nightly fuzz run heads_csv`: see `wheat3dgs::fuzz`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| wheat3dgs::fuzz::fuzz_one("heads_csv", data));
