#![no_main]
//! `cargo +nightly fuzz run gaussians_ply`: see `wheat3dgs::fuzz`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| wheat3dgs::fuzz::fuzz_one("gaussians_ply", data));
