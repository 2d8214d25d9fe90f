//! The message contract: FlatBuffers schemas (`schemas/*.fbs`), the Rust code `flatc`
//! generated from them (`src/generated`, committed; regenerate with `scripts/gen-msgs.sh`),
//! the binary schemas (`bfbs/`, written into MCAP files and iceoryx2 type definitions) and
//! the registry of topics with their explicit schema versions.
//!
//! Every message carries a [`Header`]: logical frame id, capture stamp in nanoseconds,
//! producer sequence number, producer name, and the inputs consumed since the producer's
//! previous output.

#[allow(
    unsafe_code,
    missing_docs,
    unused_imports,
    clippy::all,
    non_camel_case_types,
    dead_code
)]
#[rustfmt::skip]
mod generated;

pub mod build;
mod convert;
mod topics;

pub use convert::{
    calibration_from_camera, camera_from_calibration, pose_from_se3, se3_from_pose,
    sim3_from_sim3_pose, sim3_pose_from_sim3,
};
pub use generated::nfslam::msgs::*;
pub use topics::markers;
pub use topics::{
    HeaderView, INCARNATION_ENV, INCARNATION_SHIFT, LANE_SHIFT, LANES, TOPICS, Topic, TopicInfo,
    fingerprint, first_seq, header_of, incarnation_of, lane_of, topic_by_id, topic_by_name,
};

/// Re-export of the FlatBuffers runtime the generated code was built for.
pub use flatbuffers;
