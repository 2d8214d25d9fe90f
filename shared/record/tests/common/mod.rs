//! Helpers shared by the record crate's integration tests.

use nfslam_msgs::{Header, HeaderArgs, InputRef, flatbuffers};

/// A message header: capture stamp 1 s + 0.1 s per frame.
pub fn header<'a>(
    fbb: &mut flatbuffers::FlatBufferBuilder<'a>,
    producer: &str,
    seq: u64,
    frame_id: u64,
    inputs: &[InputRef],
) -> flatbuffers::WIPOffset<Header<'a>> {
    let producer = fbb.create_string(producer);
    let inputs = fbb.create_vector(inputs);
    Header::create(
        fbb,
        &HeaderArgs {
            frame_id,
            stamp_ns: 1_000_000_000 + frame_id * 100_000_000,
            seq,
            producer: Some(producer),
            inputs: Some(inputs),
        },
    )
}
