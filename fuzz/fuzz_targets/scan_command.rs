#![no_main]
//! `cargo +nightly fuzz run scan_command`: see `wheat3dgs::fuzz`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| wheat3dgs::fuzz::fuzz_one("scan_command", data));
