//! Per-frame JSON boxes (`{"cars": [{"box": [x0, y0, x1, y1]}]}`).
#![no_main]
#[path = "../src/bodies.rs"]
mod bodies;
libfuzzer_sys::fuzz_target!(|data: &[u8]| bodies::box_json(data));
