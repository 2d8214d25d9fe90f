//! Triangle meshes: PLY (ASCII and binary) and OBJ (the first byte picks).
#![no_main]
#[path = "../src/bodies.rs"]
mod bodies;
libfuzzer_sys::fuzz_target!(|data: &[u8]| bodies::mesh(data));
