#![no_main]
//! `cargo +nightly fuzz run ply_points`: see `wheat3dgs::fuzz`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| wheat3dgs::fuzz::fuzz_one("ply_points", data));
