#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| asternav_fuzz::frame_decoders::run(data));
