#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| asternav_fuzz::bank_manifest::run(data));
