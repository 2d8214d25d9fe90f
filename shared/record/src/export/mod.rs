//! `nfslam export`: what a run produced, taken out of its recording into the files other
//! tools read. [`traj`]: the camera trajectory (KITTI, KITTI with frame indices, TUM);
//! [`cli`]: the command. [`export_all`] writes everything the recording holds into one
//! directory.

pub mod cli;
pub mod traj;

use std::path::{Path, PathBuf};

use crate::error::RecordError;
use crate::reader::Recording;
use traj::{PoseSource, TrajFormat, recorded_trajectory};

/// One file written by an export, with what it holds.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Written {
    /// The file.
    pub path: PathBuf,
    /// What it holds (for the command's summary).
    pub what: String,
}

fn write(path: &Path, text: &str) -> Result<(), RecordError> {
    std::fs::write(path, text).map_err(|source| RecordError::Io {
        path: path.to_path_buf(),
        op: "writing the export",
        source,
    })
}

/// Writes everything the recording holds into `dir` (created if needed): the final camera
/// trajectory as `trajectory_kitti.txt` (one line per frame) and `trajectory_tum.txt`.
pub fn export_all(rec: &Recording, dir: &Path) -> Result<Vec<Written>, RecordError> {
    std::fs::create_dir_all(dir).map_err(|source| RecordError::Io {
        path: dir.to_path_buf(),
        op: "creating the export directory",
        source,
    })?;
    let mut out = Vec::new();
    let t = recorded_trajectory(rec, PoseSource::Final)?;
    if !t.frames.is_empty() {
        for (format, name) in [
            (TrajFormat::Kitti, "trajectory_kitti.txt"),
            (TrajFormat::Tum, "trajectory_tum.txt"),
        ] {
            let (text, filled, rows) = t.to_text(format);
            let path = dir.join(name);
            write(&path, &text)?;
            out.push(Written {
                path,
                what: traj::describe(format, rows, filled),
            });
        }
    }
    Ok(out)
}
