//! PNG images: grey camera images and 16-bit instance masks (KITTI-MOTS layout), through the
//! KITTI reader and the detector's mask reader.
#![no_main]
#[path = "../src/bodies.rs"]
mod bodies;
libfuzzer_sys::fuzz_target!(|data: &[u8]| bodies::png(data));
