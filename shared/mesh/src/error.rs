use std::path::PathBuf;

/// Errors from mesh file I/O.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file content is malformed.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the line or element where known.
        what: String,
    },
    /// The mesh itself is invalid (e.g. index out of range, NaN coordinate).
    #[error("{path}: invalid mesh: {what}")]
    Invalid {
        /// The file being written or read.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
}
