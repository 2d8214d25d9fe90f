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
//! - Backpressure: no overflow; a publisher waits for a living reader with a full buffer (up to
//!   [`TopicOptions::delivery_timeout`], then that reader's copy is dropped and counted, never
//!   an error), and removes a dead reader (its process gone) within [`DEAD_READER_CHECK`].
//! - Liveness: the bus operations that wait record it in the process's [`Activity`], which the
//!   heartbeat thread ([`runtime::Heartbeat`]) reports.
//! - Private shared memory and run-scoped cleanup: see [`domain`].

mod ack;
mod activity;
mod bus;
pub mod domain;
mod error;
mod publisher;
pub mod runtime;
mod subscriber;

pub use ack::{AckPublisher, AckSubscriber};
pub use activity::{Activity, ActivitySnapshot, WaitGuard};
pub use bus::{Bus, DEAD_READER_CHECK, MAX_HISTORY, MAX_READER_BUFFER, TopicOptions};
pub use domain::{cleanup_dead_nodes_of, cleanup_dead_runs, nodes, run_is_alive};
pub use error::BusError;
pub use publisher::{
    MessageMeta, Prepared, Publisher, RawMarker, RawPublisher, ShmBuilder, build_header,
};
pub use subscriber::{RawSubscriber, Received, RunWaiter, Subscriber};
