//! Recording errors: each names the file and what is wrong with it.

use std::path::PathBuf;

/// What went wrong writing or reading a recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The file could not be created, read or written.
    #[error("{}: {op}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// The MCAP library refused the file or a write.
    #[error("{}: {what}: {source}", path.display())]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What was being done.
        what: String,
        /// The mcap crate's error.
        source: mcap::McapError,
    },
    /// The file does not start with the MCAP magic.
    #[error("{}: not an MCAP file ({len} bytes, no MCAP magic at the start)", path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// Its length.
        len: usize,
    },
    /// The file was cut short (no footer / end magic): the recorder did not finish it.
    #[error(
        "{}: truncated MCAP file ({len} bytes): {detail}; the recorder did not finish it",
        path.display()
    )]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Its length.
        len: usize,
        /// What is missing.
        detail: String,
    },
    /// The file is structurally broken (bad CRC, bad index, unreadable record).
    #[error("{}: corrupt MCAP file: {detail}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// A channel of the file was recorded with another schema version than this build speaks.
    #[error(
        "{}: topic {topic} was recorded with schema {schema} v{recorded}, this build speaks \
         v{ours}; replay it with the build that recorded it or convert the recording",
        path.display()
    )]
    SchemaVersion {
        /// The file.
        path: PathBuf,
        /// Topic name.
        topic: String,
        /// Schema name.
        schema: String,
        /// Version in the file.
        recorded: String,
        /// Version of this build.
        ours: u32,
    },
    /// A channel that claims to be an NF-SLAM topic does not match the registry.
    #[error("{}: channel {channel}: {detail}", path.display())]
    BadChannel {
        /// The file.
        path: PathBuf,
        /// Channel topic.
        channel: String,
        /// What is wrong.
        detail: String,
    },
    /// A message is not a valid FlatBuffer of its topic's schema.
    #[error("{}: topic {topic}: {what} is not a valid {schema}: {detail}", path.display())]
    InvalidMessage {
        /// The file.
        path: PathBuf,
        /// Topic name.
        topic: String,
        /// Schema name.
        schema: String,
        /// Which message (e.g. "message 12 of the file").
        what: String,
        /// Verifier error.
        detail: String,
    },
    /// A derived Foxglove message could not be encoded.
    #[error("{}: cannot encode Foxglove channel {channel}: {detail}", path.display())]
    Encode {
        /// The file.
        path: PathBuf,
        /// Channel topic.
        channel: String,
        /// Encoder error.
        detail: String,
    },
}

impl RecordError {
    pub(crate) fn mcap(
        path: &std::path::Path,
        what: impl Into<String>,
        e: mcap::McapError,
    ) -> Self {
        match e {
            // An I/O error (a full disk) stays one, so that callers can tell it apart.
            mcap::McapError::Io(source) => RecordError::Io {
                path: path.to_path_buf(),
                op: "write recording",
                source,
            },
            e => RecordError::Mcap {
                path: path.to_path_buf(),
                what: what.into(),
                source: e,
            },
        }
    }

    /// Whether this is a write that failed because the disk (or quota) is full.
    pub fn is_disk_full(&self) -> bool {
        matches!(self, RecordError::Io { source, .. } if crate::writer::is_disk_full(source))
    }
}
