//! The NF-SLAM recording format: one MCAP file per run holding every exchange of the run.
//!
//! Layout of a recording (the contract that `nfslam replay`, `nfslam inspect` and
//! `scripts/check_mcap.py` rely on):
//! - Header record: profile `nfslam`, library `nfslam-record`.
//! - Metadata record `nfslam.run` ([`RunInfo`]: source, config, format version). No wall
//!   clock, no host, no run prefix: identical runs give identical files.
//! - One channel per topic of [`nfslam_msgs::TOPICS`], registered up front in registry order
//!   on topic `/<name>`: schema encoding `flatbuffer`, schema name `nfslam.msgs.<Root>`,
//!   schema data the binary schema (`.bfbs`), message encoding `flatbuffer`, channel metadata
//!   `nfslam.schema_version`, `nfslam.topic_id`, `nfslam.fingerprint` (hex FNV-1a 64 of the
//!   bfbs). Payloads are the published bytes verbatim.
//! - MCAP `sequence` is the header's producer sequence number modulo 2^32 (the full u64 stays
//!   in the payload); `log_time` and `publish_time` are the header's capture stamp in ns.
//! - Derived Foxglove channels (protobuf well-known schemas) so that a recording opens in
//!   Foxglove as it is: see [`foxglove_channels`]. Images are stored once: as PNG on the
//!   Foxglove image channels, with zeros in the `/stereo_frame` message's pixel bytes
//!   (channel metadata `nfslam.pixels`), put back by the reader: see [`images`].
//! - Zstd chunks of ~4 MB (single-threaded compression at a fixed level, so the bytes do not
//!   depend on the machine), message indexes, chunk indexes, statistics, summary offsets.
//!   The recorder also closes a chunk once it is a second old and whenever it owes an
//!   acknowledgement, syncing it to disk: a crash loses at most the open chunk, and the reader
//!   recovers every closed one ([`Recording::warnings`], `nfslam recover`).
//! - A restarted recorder writes a new *segment* of the same recording ([`segment_path`]);
//!   opening the first segment reads them all.
//! - Limits: no record or chunk over [`MAX_CHUNK_BYTES`], no message over
//!   [`MAX_MESSAGE_BYTES`], and every string, map and byte array of a record checked against
//!   the record's own length before the `mcap` crate parses it (a crafted file cannot exhaust
//!   memory).
//!
//! Messages are kept in recording order; the writer detects sequence gaps per
//! (topic, producer) and so does the reader, from the recorded sequence numbers.

pub mod bench;
mod bounds;
pub mod cli;
mod error;
pub mod export;
pub mod feed;
pub mod foxglove_channels;
pub mod foxglove_objects;
mod gaps;
pub mod images;
pub mod objects_summary;
mod reader;
pub mod recover;
pub mod resume;
mod segment;
pub mod shape_latency;
#[cfg(test)]
mod test_objects;
mod writer;

pub use error::RecordError;
pub use gaps::{Gap, GapTracker, Restart};
pub use objects_summary::{ObjectEntry, ObjectsSummary};
pub use reader::{
    ChannelSummary, InspectSummary, RecordedMessage, Recording, SegmentSummary, TopicSummary,
    run_segments, segment_path,
};
pub use segment::{MAX_CHUNK_BYTES, MAX_MESSAGE_BYTES};
pub use writer::{RecordingStats, RecordingWriter, WriterOptions, is_disk_full};

/// Name of the MCAP metadata record holding [`RunInfo`].
pub const RUN_METADATA: &str = "nfslam.run";
/// Version of this recording layout, written into the run metadata.
pub const FORMAT_VERSION: &str = "1";
/// Schema encoding and message encoding of NF-SLAM channels.
pub const FLATBUFFER: &str = "flatbuffer";
/// Channel metadata key: schema version of the topic.
pub const META_SCHEMA_VERSION: &str = "nfslam.schema_version";
/// Channel metadata key: numeric topic id.
pub const META_TOPIC_ID: &str = "nfslam.topic_id";
/// Channel metadata key: FNV-1a 64 of the binary schema, 16 hex digits.
pub const META_FINGERPRINT: &str = "nfslam.fingerprint";

/// What a run recorded, written as the MCAP metadata record `nfslam.run`.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RunInfo {
    /// Where the inputs came from (e.g. a KITTI directory or an MCAP file).
    pub source: String,
    /// The launch configuration (TOML text or a name).
    pub config: String,
}

/// MCAP channel topic of an NF-SLAM topic.
pub fn channel_topic(info: &nfslam_msgs::TopicInfo) -> String {
    format!("/{}", info.name)
}
