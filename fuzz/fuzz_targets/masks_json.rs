#![no_main]
//! `cargo +nightly fuzz run masks_json`: see `wheat3dgs::fuzz`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| wheat3dgs::fuzz::fuzz_one("masks_json", data));
