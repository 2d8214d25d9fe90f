//! KITTI-MOTS txt (frame track class height width RLE lines).
#![no_main]
#[path = "../src/bodies.rs"]
mod bodies;
libfuzzer_sys::fuzz_target!(|data: &[u8]| bodies::mots_txt(data));
