#![no_main]
//! `cargo +nightly fuzz run colmap_binary`: see `wheat3dgs::fuzz`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| wheat3dgs::fuzz::fuzz_one("colmap_binary", data));
