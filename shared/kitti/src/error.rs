//! The one error type of the crate: every variant names the file it is about.

use std::path::PathBuf;

/// Errors reading or writing KITTI files. Every variant carries the path of the file concerned.
#[derive(Debug, thiserror::Error)]
pub enum KittiError {
    /// The file or directory could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// File concerned.
        path: PathBuf,
        /// Underlying I/O error.
        source: std::io::Error,
    },
    /// A text line could not be parsed.
    #[error("{}:{line}: {msg}", path.display())]
    Parse {
        /// File concerned.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A required entry (file, directory, calibration key) is missing.
    #[error("{}: missing {what}", path.display())]
    Missing {
        /// File or directory concerned.
        path: PathBuf,
        /// What is missing.
        what: String,
    },
    /// A PNG is corrupt, truncated or of the wrong colour type / bit depth.
    #[error("{}: bad PNG: {msg}", path.display())]
    Png {
        /// File concerned.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// The content is well formed but inconsistent (wrong size, wrong count, bad values).
    #[error("{}: {msg}", path.display())]
    Invalid {
        /// File concerned.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
}

impl KittiError {
    /// The file this error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            KittiError::Io { path, .. }
            | KittiError::Parse { path, .. }
            | KittiError::Missing { path, .. }
            | KittiError::Png { path, .. }
            | KittiError::Invalid { path, .. } => path,
        }
    }
}

pub(crate) fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> KittiError + '_ {
    move |source| KittiError::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub(crate) fn read_text(path: &std::path::Path) -> Result<String, KittiError> {
    std::fs::read_to_string(path).map_err(io(path))
}

pub(crate) fn write_bytes(path: &std::path::Path, bytes: &[u8]) -> Result<(), KittiError> {
    std::fs::write(path, bytes).map_err(io(path))
}

/// Parses whitespace-separated finite floats of one line.
pub(crate) fn parse_floats(
    path: &std::path::Path,
    line: usize,
    text: &str,
) -> Result<Vec<f64>, KittiError> {
    text.split_whitespace()
        .map(|tok| match tok.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(KittiError::Parse {
                path: path.to_path_buf(),
                line,
                msg: format!("non-finite number {tok:?}"),
            }),
            Err(_) => Err(KittiError::Parse {
                path: path.to_path_buf(),
                line,
                msg: format!("not a number: {tok:?}"),
            }),
        })
        .collect()
}
