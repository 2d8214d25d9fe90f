//! The MCAP reader on arbitrary bytes: open (finished, unfinished or summary-less), every
//! message, the inspect summary, and `recover`. Errors are fine; a panic, a hang or an
//! allocation beyond the limits is a bug.
#![no_main]
#[path = "../src/bodies.rs"]
mod bodies;
libfuzzer_sys::fuzz_target!(|data: &[u8]| bodies::mcap_reader(data));
