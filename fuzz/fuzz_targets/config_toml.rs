#![no_main]
//! `cargo +nightly fuzz run config_toml`: see `wheat3dgs::fuzz`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| wheat3dgs::fuzz::fuzz_one("config_toml", data));
