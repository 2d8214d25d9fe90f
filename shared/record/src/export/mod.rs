//! `nfslam export`: what a run produced, taken out of its recording into the files other
//! tools read. [`traj`]: the camera trajectory (KITTI, KITTI with frame indices, TUM);
//! [`objects`]: the objects and their meshes (PLY); [`labels`]: the objects as KITTI tracking
//! labels; [`cli`]: the command. [`export_all`] writes everything the recording holds into one
//! directory.

pub mod cli;
pub mod labels;
pub mod objects;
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

/// The left camera of a recording (the calibration of its first frame_features or
/// stereo_frame message).
pub fn recorded_camera(
    rec: &Recording,
) -> Result<Option<nfslam_geometry::StereoCamera>, RecordError> {
    use nfslam_msgs::{self as msgs, TopicId};
    let mut camera = None;
    rec.for_each_message(|m| {
        if camera.is_some() {
            return Ok(());
        }
        let c = match m.topic.id {
            TopicId::FrameFeatures => msgs::flatbuffers::root::<msgs::FrameFeatures>(&m.bytes)
                .ok()
                .and_then(|f| f.calibration().copied()),
            TopicId::StereoFrame => msgs::flatbuffers::root::<msgs::StereoFrame>(&m.bytes)
                .ok()
                .and_then(|f| f.calibration().copied()),
            _ => None,
        };
        camera = c.map(|c| msgs::camera_from_calibration(&c));
        Ok(())
    })?;
    Ok(camera)
}

/// Writes the meshes of the fitted objects as `dir/object_<id>.ply`; returns what it wrote
/// and the number of objects left out for want of a mesh.
pub fn export_objects(
    objects: &[objects::RecordedObject],
    dir: &Path,
) -> Result<(Vec<Written>, usize), RecordError> {
    std::fs::create_dir_all(dir).map_err(|source| RecordError::Io {
        path: dir.to_path_buf(),
        op: "creating the objects directory",
        source,
    })?;
    let mut out = Vec::new();
    let mut unmeshed = 0;
    for o in objects {
        if o.triangles.is_empty() {
            unmeshed += 1;
            continue;
        }
        let path = dir.join(format!("object_{}.ply", o.object_id));
        objects::write_ply(o, &path)?;
        out.push(Written {
            path,
            what: format!(
                "object {} ({}, {:.2} x {:.2} x {:.2} m): {} vertices, {} triangles, world frame",
                o.object_id,
                labels::kitti_type(o.class_id),
                o.dimensions[0],
                o.dimensions[1],
                o.dimensions[2],
                o.vertices.len(),
                o.triangles.len()
            ),
        });
    }
    Ok((out, unmeshed))
}

/// Writes everything the recording holds into `dir` (created if needed): the final camera
/// trajectory as `trajectory_kitti.txt` (one line per frame) and `trajectory_tum.txt`; with
/// objects, `objects/object_<id>.ply` per fitted object and `label_02.txt` (KITTI tracking
/// labels of every object per frame).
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
    let objs = objects::recorded_objects(rec)?;
    if !objs.is_empty() {
        let (written, _) = export_objects(&objs, &dir.join("objects"))?;
        out.extend(written);
        if let Some(camera) = recorded_camera(rec)? {
            let l = labels::labels(&objs, &t.frames, &camera);
            let path = dir.join("label_02.txt");
            write(&path, &labels::to_text(&l))?;
            out.push(Written {
                path,
                what: format!(
                    "KITTI tracking labels: {} boxes of {} objects over {} frames",
                    l.len(),
                    objs.len(),
                    t.tracked()
                ),
            });
        }
    }
    Ok(out)
}
