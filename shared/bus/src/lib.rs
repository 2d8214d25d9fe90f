//! The bus: typed, zero-copy publish/subscribe of NF-SLAM messages over iceoryx2 shared memory.
//!
//! - A publisher builds each FlatBuffers message directly in shared memory
//!   (`loan_flatbuffer`); a subscriber verifies the root and reads it in place.
//! - Every topic of a run lives under a run prefix (`<prefix>/<topic>`), so two runs or two
//!   tests never see each other.
//! - Readers sleep on an iceoryx2 event per topic (listener or WaitSet), never busy-spin.
//! - Each topic's service carries its schema version as an attribute and its binary schema as
//!   the iceoryx2 type definition; a process built against another version gets
//!   [`BusError::SchemaVersion`] on connect.
//! - Backpressure: no overflow; a publisher waits for a full subscriber buffer up to a
//!   configurable timeout, then drops that subscriber's copy and reports it
//!   ([`BusError::Undelivered`]) instead of blocking forever on a dead reader.

mod ack;
mod bus;
mod error;
mod publisher;
pub mod runtime;
mod subscriber;

pub use ack::{AckPublisher, AckSubscriber};
pub use bus::{Bus, MAX_READER_BUFFER, TopicOptions, cleanup_dead_nodes, dead_node_count};
pub use error::BusError;
pub use publisher::{
    MessageMeta, Prepared, Publisher, RawMarker, RawPublisher, ShmBuilder, build_header,
};
pub use subscriber::{RawSubscriber, Received, RunWaiter, Subscriber};
