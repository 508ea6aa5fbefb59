#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| ag_fuzz::fits(data));
