//! KITTI text files: calib.txt, poses, times.txt, tracking labels (the first byte picks).
#![no_main]
#[path = "../src/bodies.rs"]
mod bodies;
libfuzzer_sys::fuzz_target!(|data: &[u8]| bodies::kitti_text(data));
