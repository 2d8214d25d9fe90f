//! TOML launch configs (`deploy/*.toml`), parsed and checked as `nfslam run` does.
#![no_main]
#[path = "../src/bodies.rs"]
mod bodies;
libfuzzer_sys::fuzz_target!(|data: &[u8]| bodies::launch_config(data));
