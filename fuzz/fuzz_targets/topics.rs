//! FlatBuffers verification of every topic, and everything a service does with a verified
//! message: the recorder's writer (header check and the derived Foxglove channels), the
//! front-end's image and detection decoding, the mapper's feature decoding. The first byte
//! picks the topic. A crafted recording replayed by the player reaches exactly these.
#![no_main]
#[path = "../src/bodies.rs"]
mod bodies;
libfuzzer_sys::fuzz_target!(|data: &[u8]| bodies::topics(data));
