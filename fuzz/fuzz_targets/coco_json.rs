#![no_main]
//! `cargo +nightly fuzz run coco_json`: see `wheat3dgs::fuzz`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| wheat3dgs::fuzz::fuzz_one("coco_json", data));
