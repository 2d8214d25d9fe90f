//! Bus errors.

/// What went wrong on the bus.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// A name could not be turned into an iceoryx2 name.
    #[error("invalid bus name {name:?}: {reason}")]
    InvalidName {
        /// The name.
        name: String,
        /// Why.
        reason: String,
    },
    /// The running service of a topic has another schema version than this process.
    #[error(
        "topic {topic}: this process speaks schema {schema} v{ours}, the running service does not ({detail}); rebuild the services from the same tree"
    )]
    SchemaVersion {
        /// Topic name.
        topic: String,
        /// Schema name.
        schema: String,
        /// Our version.
        ours: u32,
        /// What iceoryx2 reported.
        detail: String,
    },
    /// An iceoryx2 operation failed.
    #[error("bus: {op} on {service}: {detail}")]
    Ipc {
        /// Operation.
        op: &'static str,
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A received payload is not a valid FlatBuffer of the topic's schema.
    #[error("topic {topic}: received an invalid {schema} buffer: {detail}")]
    InvalidPayload {
        /// Topic name.
        topic: String,
        /// Schema name.
        schema: String,
        /// Verifier error.
        detail: String,
    },
    /// A message could not be delivered to every subscriber within the backpressure timeout.
    #[error(
        "topic {topic}: message seq {seq} was not delivered to every subscriber within {timeout_ms} ms (a reader is stuck or dead)"
    )]
    Undelivered {
        /// Topic name.
        topic: String,
        /// Sequence number of the message.
        seq: u64,
        /// Timeout in milliseconds.
        timeout_ms: u64,
    },
    /// The bytes handed to a raw publisher are not a finished FlatBuffer.
    #[error("topic {topic}: cannot republish {len} bytes: {reason}")]
    BadRawMessage {
        /// Topic name.
        topic: String,
        /// Length of the bytes.
        len: usize,
        /// Why.
        reason: String,
    },
    /// The private shared-memory domain of this user cannot be set up.
    #[error("shared memory: {reason}")]
    Domain {
        /// What is wrong.
        reason: String,
    },
    /// Writing the binary schema file failed.
    #[error("cannot write schema file {path}: {source}")]
    SchemaFile {
        /// Path.
        path: std::path::PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

pub(crate) fn ipc(op: &'static str, service: &str, e: impl std::fmt::Debug) -> BusError {
    BusError::Ipc {
        op,
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}
