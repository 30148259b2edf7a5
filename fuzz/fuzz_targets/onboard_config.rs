#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| asternav_fuzz::onboard_config::run(data));
