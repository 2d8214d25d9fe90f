//! Trajectory files: KITTI, KITTI with a frame index, TUM, and NF-SLAM recordings.
//!
//! KITTI: one pose per line, the 12 row-major values of the 3x4 matrix `[R|t]` of
//! `T_world_camera`; no stamps (frames are 10 Hz, stamp = index / 10 when one is needed); the
//! line index is the frame index. KITTI with a frame index: `frame r11 ... tz` (13 values),
//! frames in any order, each at most once. Recordings: the final trajectory of
//! `nfslam_record::export::traj` (frame ids and stamps).
//! TUM: `stamp tx ty tz qx qy qz qw` per line (seconds, metres, Hamilton quaternion with the
//! scalar last), `#` starts a comment.
//!
//! Rotations read from files are projected onto SO(3) by SVD (files carry 6-7 digits), so a
//! pose read back is a proper rigid transform.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion};
use nfslam_geometry::Se3;

/// Errors of trajectory reading, writing and evaluation; each names the file or the input at fault.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// File concerned.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A line could not be parsed.
    #[error("{path}:{line}: {msg}")]
    Parse {
        /// File concerned.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// The file holds no pose.
    #[error("{0}: no pose in file")]
    Empty(PathBuf),
    /// Estimated and ground-truth trajectories cannot be associated.
    #[error("cannot associate trajectories: {0}")]
    Association(String),
    /// A KITTI pose file could not be read or written (`nfslam-kitti`).
    #[error(transparent)]
    Kitti(#[from] nfslam_kitti::KittiError),
    /// A recording could not be read (`nfslam-record`).
    #[error(transparent)]
    Record(#[from] nfslam_record::RecordError),
    /// A metric needs more poses (or a longer path) than given.
    #[error("not enough data: {0}")]
    NotEnough(String),
}

/// File format of a trajectory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum TrajectoryFormat {
    /// KITTI odometry pose file (12 values per line; the line index is the frame index).
    Kitti,
    /// KITTI with a frame-index column first (13 values per line), as kitti-odom-eval and
    /// many odometry tools write it.
    KittiIndexed,
    /// TUM RGB-D format (8 values per line with a stamp).
    Tum,
    /// An NF-SLAM recording (MCAP): the mapper's final trajectory with frame ids and stamps.
    Recording,
}

/// A camera trajectory: poses `T_world_camera` with optional stamps in seconds and optional
/// frame indices.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Stamps in seconds, one per pose, when the format carries them.
    pub stamps: Option<Vec<f64>>,
    /// Frame indices, one per pose, when the format carries them (KITTI with an index column,
    /// recordings); a plain KITTI file's frame index is its line index.
    pub frames: Option<Vec<u64>>,
    /// Poses `T_world_camera`.
    pub poses: Vec<Se3>,
}

/// The closest rotation to a 3x3 matrix (Frobenius norm), by SVD.
pub fn closest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    Rotation3::from_matrix_unchecked(u * d * v_t)
}

fn parse_numbers(path: &Path, line_no: usize, line: &str) -> Result<Vec<f64>, EvalError> {
    line.split_whitespace()
        .map(|tok| {
            let v: f64 = tok.parse().map_err(|_| EvalError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                msg: format!("not a number: {tok:?}"),
            })?;
            if !v.is_finite() {
                return Err(EvalError::Parse {
                    path: path.to_path_buf(),
                    line: line_no,
                    msg: format!("non-finite value {tok:?}"),
                });
            }
            Ok(v)
        })
        .collect()
}

/// The rigid transform of a row-major 3x4 `[R|t]` whose 3x3 block is within 1e-3 of a rotation
/// (files carry 6-7 digits: the block is projected onto SO(3)).
fn pose_of_row_major(path: &Path, line_no: usize, v: &[f64]) -> Result<Se3, EvalError> {
    let m = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let r = closest_rotation(&m);
    if (r.matrix() - m).abs().max() > 1e-3 {
        return Err(EvalError::Parse {
            path: path.to_path_buf(),
            line: line_no,
            msg: "3x3 part is not a rotation (off by more than 1e-3)".into(),
        });
    }
    Ok(Se3::from_parts(
        Translation3::new(v[3], v[7], v[11]),
        UnitQuaternion::from_rotation_matrix(&r),
    ))
}

/// Whether a file starts with the MCAP magic.
fn is_mcap(path: &Path) -> bool {
    use std::io::Read as _;
    let mut magic = [0u8; 8];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut magic))
        .is_ok_and(|_| &magic == b"\x89MCAP0\r\n")
}

impl Trajectory {
    /// A trajectory without stamps or frame indices.
    pub fn from_poses(poses: Vec<Se3>) -> Self {
        Self {
            stamps: None,
            frames: None,
            poses,
        }
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// Whether there is no pose.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// The frame index of every pose: explicit, or the line index of a file without stamps
    /// (plain KITTI); `None` for stamped files without indices (TUM).
    pub fn frame_indices(&self) -> Option<Vec<u64>> {
        match (&self.frames, &self.stamps) {
            (Some(f), _) => Some(f.clone()),
            (None, None) => Some((0..self.poses.len() as u64).collect()),
            (None, Some(_)) => None,
        }
    }

    /// Reads a trajectory file: an NF-SLAM recording (MCAP magic; its final trajectory,
    /// [`Trajectory::from_recording`]), or a text file whose format is detected from the
    /// number of values per line (12: KITTI, 13: KITTI with a frame index, 8: TUM).
    pub fn read(path: &Path) -> Result<Self, EvalError> {
        Ok(Self::read_with_format(path)?.0)
    }

    /// [`Trajectory::read`], also returning the detected format.
    pub fn read_with_format(path: &Path) -> Result<(Self, TrajectoryFormat), EvalError> {
        if is_mcap(path) {
            return Ok((Self::from_recording(path)?, TrajectoryFormat::Recording));
        }
        let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let first = text
            .lines()
            .map(|l| l.split('#').next().unwrap_or("").trim())
            .find(|l| !l.is_empty());
        if first.is_some_and(|l| l.split_whitespace().count() == 12) {
            // KITTI pose files are nfslam-kitti's format: one parser for the project.
            // nfslam-kitti converts the (6-digit, slightly non-orthonormal) matrix without
            // renormalising the quaternion; a non-unit quaternion breaks `inverse()`.
            let poses = nfslam_kitti::read_poses(path)?;
            return Ok((
                Self::from_poses(
                    poses
                        .iter()
                        .map(nfslam_geometry::lie::renormalize)
                        .collect(),
                ),
                TrajectoryFormat::Kitti,
            ));
        }
        Self::parse(path, &text)
    }

    /// The final camera trajectory of an NF-SLAM recording (tracked frames, with their frame
    /// ids and capture stamps), as `nfslam export RUN.mcap traj` writes it.
    pub fn from_recording(path: &Path) -> Result<Self, EvalError> {
        use nfslam_record::export::traj::{PoseSource, recorded_trajectory};
        let rec = nfslam_record::Recording::open(path)?;
        let t = recorded_trajectory(&rec, PoseSource::Final)?;
        let rows = t.tracked_rows();
        if rows.is_empty() {
            return Err(EvalError::Empty(path.to_path_buf()));
        }
        Ok(Self {
            stamps: Some(rows.iter().map(|r| r.stamp_s).collect()),
            frames: Some(rows.iter().map(|r| r.frame).collect()),
            poses: rows.iter().map(|r| r.pose).collect(),
        })
    }

    /// Parses in-memory contents (`path` only names the source in errors); returns the detected
    /// format. Files are read with [`Trajectory::read`], which hands KITTI files to
    /// `nfslam-kitti`.
    pub fn parse(path: &Path, text: &str) -> Result<(Self, TrajectoryFormat), EvalError> {
        let mut format = None;
        let mut stamps = Vec::new();
        let mut frames = Vec::new();
        let mut poses = Vec::new();
        let mut seen = std::collections::BTreeMap::new();
        for (i, raw) in text.lines().enumerate() {
            let line_no = i + 1;
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let v = parse_numbers(path, line_no, line)?;
            let this = match v.len() {
                12 => TrajectoryFormat::Kitti,
                13 => TrajectoryFormat::KittiIndexed,
                8 => TrajectoryFormat::Tum,
                n => {
                    return Err(EvalError::Parse {
                        path: path.to_path_buf(),
                        line: line_no,
                        msg: format!(
                            "{n} values; expected 12 (KITTI), 13 (KITTI with a frame index) or 8 (TUM)"
                        ),
                    });
                }
            };
            if *format.get_or_insert(this) != this {
                return Err(EvalError::Parse {
                    path: path.to_path_buf(),
                    line: line_no,
                    msg: format!("{} values, but the file started as {:?}", v.len(), format),
                });
            }
            match this {
                TrajectoryFormat::Kitti => poses.push(pose_of_row_major(path, line_no, &v)?),
                TrajectoryFormat::KittiIndexed => {
                    let f = v[0];
                    if f < 0.0 || f.fract() != 0.0 || f > 1e15 {
                        return Err(EvalError::Parse {
                            path: path.to_path_buf(),
                            line: line_no,
                            msg: format!("frame index {f} is not a non-negative whole number"),
                        });
                    }
                    if let Some(prev) = seen.insert(f as u64, line_no) {
                        return Err(EvalError::Parse {
                            path: path.to_path_buf(),
                            line: line_no,
                            msg: format!("frame {f} already given on line {prev}"),
                        });
                    }
                    frames.push(f as u64);
                    poses.push(pose_of_row_major(path, line_no, &v[1..])?);
                }
                TrajectoryFormat::Tum => {
                    let q = Quaternion::new(v[7], v[4], v[5], v[6]);
                    if (q.norm() - 1.0).abs() > 1e-3 {
                        return Err(EvalError::Parse {
                            path: path.to_path_buf(),
                            line: line_no,
                            msg: format!("quaternion norm {} is not 1", q.norm()),
                        });
                    }
                    stamps.push(v[0]);
                    poses.push(Se3::from_parts(
                        Translation3::new(v[1], v[2], v[3]),
                        UnitQuaternion::from_quaternion(q),
                    ));
                }
                TrajectoryFormat::Recording => unreachable!("text files hold no recording"),
            }
        }
        let Some(format) = format else {
            return Err(EvalError::Empty(path.to_path_buf()));
        };
        let stamps = (format == TrajectoryFormat::Tum).then_some(stamps);
        let frames = (format == TrajectoryFormat::KittiIndexed).then_some(frames);
        Ok((
            Self {
                stamps,
                frames,
                poses,
            },
            format,
        ))
    }

    /// Formats the trajectory (the writers of `nfslam export`): KITTI writes one line per pose
    /// in order; KITTI-indexed uses the frame indices (line indices when there are none); TUM
    /// without stamps uses `index / 10` seconds (KITTI's 10 Hz).
    pub fn to_text(&self, format: TrajectoryFormat) -> String {
        use nfslam_record::export::traj::{TrajFormat, TrajRow, format_rows};
        let frames = self.frame_indices();
        let rows: Vec<TrajRow> = self
            .poses
            .iter()
            .enumerate()
            .map(|(i, p)| TrajRow {
                frame: frames.as_ref().map_or(i as u64, |f| f[i]),
                stamp_s: self.stamps.as_ref().map_or(i as f64 * 0.1, |st| st[i]),
                pose: *p,
            })
            .collect();
        let f = match format {
            TrajectoryFormat::Kitti | TrajectoryFormat::Recording => TrajFormat::Kitti,
            TrajectoryFormat::KittiIndexed => TrajFormat::KittiIndexed,
            TrajectoryFormat::Tum => TrajFormat::Tum,
        };
        format_rows(&rows, f)
    }

    /// Writes the trajectory to `path` in `format` ([`Trajectory::to_text`]; a recording
    /// format writes KITTI).
    pub fn write(&self, path: &Path, format: TrajectoryFormat) -> Result<(), EvalError> {
        std::fs::write(path, self.to_text(format)).map_err(|source| EvalError::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// How two trajectories were paired.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Association {
    /// By frame index (a KITTI file's line index, an index column, a recording's frame ids),
    /// as kitti-odom-eval does; frames missing on either side are left out.
    FrameIndex,
    /// By nearest stamp within `max_dt`.
    Stamps,
    /// By position in the files (equal lengths required).
    Order,
}

/// Paired poses of two trajectories.
#[derive(Clone, Debug)]
pub struct Pairs {
    /// How they were paired.
    pub how: Association,
    /// Estimated poses.
    pub est: Vec<Se3>,
    /// Ground-truth poses.
    pub gt: Vec<Se3>,
    /// Estimated poses left without a ground-truth partner.
    pub unmatched_est: usize,
    /// Ground-truth poses without an estimate.
    pub unmatched_gt: usize,
}

/// Pairs estimated and ground-truth poses.
///
/// - When either side carries frame indices and both have them (explicitly, or as the line
///   index of a plain KITTI file), poses are paired by frame index in ascending order (as
///   kitti-odom-eval associates); frames on one side only are counted as unmatched.
/// - Otherwise, when both carry stamps, each estimated pose is matched to the ground-truth
///   pose with the nearest stamp if it lies within `max_dt` seconds.
/// - Otherwise poses are paired by position and the lengths must be equal.
pub fn associate_pairs(est: &Trajectory, gt: &Trajectory, max_dt: f64) -> Result<Pairs, EvalError> {
    let explicit = est.frames.is_some() || gt.frames.is_some();
    if let (true, Some(fe), Some(fg)) = (explicit, est.frame_indices(), gt.frame_indices()) {
        let by_frame: std::collections::BTreeMap<u64, usize> =
            fg.iter().enumerate().map(|(i, &f)| (f, i)).collect();
        let mut order: Vec<usize> = (0..fe.len()).collect();
        order.sort_by_key(|&i| fe[i]);
        let (mut e, mut g) = (Vec::new(), Vec::new());
        for i in order {
            if let Some(&j) = by_frame.get(&fe[i]) {
                e.push(est.poses[i]);
                g.push(gt.poses[j]);
            }
        }
        if e.is_empty() {
            return Err(EvalError::Association(format!(
                "no common frame index ({} estimated frames {}..{}, {} ground-truth frames {}..{})",
                fe.len(),
                fe.iter().min().unwrap_or(&0),
                fe.iter().max().unwrap_or(&0),
                fg.len(),
                fg.iter().min().unwrap_or(&0),
                fg.iter().max().unwrap_or(&0),
            )));
        }
        let n = e.len();
        return Ok(Pairs {
            how: Association::FrameIndex,
            est: e,
            gt: g,
            unmatched_est: est.len() - n,
            unmatched_gt: gt.len() - n,
        });
    }
    if est.stamps.is_some() && gt.stamps.is_some() {
        let (e, g) = associate(est, gt, max_dt)?;
        let n = e.len();
        return Ok(Pairs {
            how: Association::Stamps,
            est: e,
            gt: g,
            unmatched_est: est.len() - n,
            unmatched_gt: gt.len() - n,
        });
    }
    let (e, g) = associate(est, gt, max_dt)?;
    Ok(Pairs {
        how: Association::Order,
        est: e,
        gt: g,
        unmatched_est: 0,
        unmatched_gt: 0,
    })
}

/// Pairs estimated and ground-truth poses by stamps or, without stamps on both sides, by index.
///
/// When both carry stamps, each estimated pose is matched to the ground-truth pose with the
/// nearest stamp if it lies within `max_dt` seconds (unmatched estimates are dropped; the number
/// kept is returned in the pair count). Otherwise poses are paired by index and the lengths
/// must be equal. [`associate_pairs`] also pairs by frame index.
pub fn associate(
    est: &Trajectory,
    gt: &Trajectory,
    max_dt: f64,
) -> Result<(Vec<Se3>, Vec<Se3>), EvalError> {
    match (&est.stamps, &gt.stamps) {
        (Some(se), Some(sg)) => {
            let mut order: Vec<usize> = (0..sg.len()).collect();
            order.sort_by(|&a, &b| sg[a].total_cmp(&sg[b]));
            let sorted: Vec<f64> = order.iter().map(|&i| sg[i]).collect();
            let (mut e, mut g) = (Vec::new(), Vec::new());
            for (i, &t) in se.iter().enumerate() {
                let k = sorted.partition_point(|&x| x < t);
                let best = [k.checked_sub(1), (k < sorted.len()).then_some(k)]
                    .into_iter()
                    .flatten()
                    .min_by(|&a, &b| (sorted[a] - t).abs().total_cmp(&(sorted[b] - t).abs()));
                if let Some(j) = best
                    && (sorted[j] - t).abs() <= max_dt
                {
                    e.push(est.poses[i]);
                    g.push(gt.poses[order[j]]);
                }
            }
            if e.is_empty() {
                return Err(EvalError::Association(format!(
                    "no estimated stamp within {max_dt} s of a ground-truth stamp"
                )));
            }
            Ok((e, g))
        }
        _ => {
            if est.len() != gt.len() {
                return Err(EvalError::Association(format!(
                    "{} estimated poses vs {} ground-truth poses and no stamps on both sides",
                    est.len(),
                    gt.len()
                )));
            }
            Ok((est.poses.clone(), gt.poses.clone()))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SEQ04: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/realdata/kitti-poses/04.txt"
    );

    #[test]
    fn kitti_round_trip_and_tum_round_trip() {
        let t = Trajectory::read(Path::new(SEQ04)).unwrap();
        assert_eq!(t.len(), 271);
        assert!(t.stamps.is_none());
        // The last pose of 04 from the file, third row: translation z is the 12th value.
        let text = std::fs::read_to_string(SEQ04).unwrap();
        let last: Vec<f64> = text
            .lines()
            .last()
            .unwrap()
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        let p = t.poses.last().unwrap();
        assert!((p.translation.z - last[11]).abs() < 1e-9);
        let r = p.rotation.to_rotation_matrix();
        assert!((r[(1, 2)] - last[6]).abs() < 1e-5);
        for fmt in [
            TrajectoryFormat::Kitti,
            TrajectoryFormat::KittiIndexed,
            TrajectoryFormat::Tum,
        ] {
            let (back, f) = Trajectory::parse(Path::new("mem"), &t.to_text(fmt)).unwrap();
            assert_eq!(f, fmt);
            for (a, b) in t.poses.iter().zip(&back.poses) {
                assert!((a.translation.vector - b.translation.vector).norm() < 1e-6);
                assert!(a.rotation.angle_to(&b.rotation) < 1e-8);
            }
        }
    }

    #[test]
    fn bad_files_name_file_and_line() {
        let e = Trajectory::parse(Path::new("x.txt"), "1 2 3\n").unwrap_err();
        assert!(e.to_string().contains("x.txt:1"), "{e}");
        let e = Trajectory::parse(
            Path::new("x.txt"),
            "# c\n0 0 0 0 0 0 0 1\n0 0 0 NaN 0 0 0 1\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("x.txt:3"), "{e}");
        let e = Trajectory::parse(Path::new("x.txt"), "0 0 0 0 0 0 0 2\n").unwrap_err();
        assert!(e.to_string().contains("quaternion"), "{e}");
        assert!(matches!(
            Trajectory::parse(Path::new("x.txt"), "# only\n"),
            Err(EvalError::Empty(_))
        ));
        assert!(Trajectory::read(Path::new("/nonexistent/traj.txt")).is_err());
    }

    #[test]
    fn stamp_association_matches_nearest() {
        let p = |x: f64| Se3::translation(x, 0.0, 0.0);
        let gt = Trajectory {
            frames: None,
            stamps: Some(vec![0.0, 0.1, 0.2, 0.3]),
            poses: vec![p(0.0), p(1.0), p(2.0), p(3.0)],
        };
        let est = Trajectory {
            frames: None,
            stamps: Some(vec![0.101, 0.29, 0.9]),
            poses: vec![p(10.0), p(30.0), p(90.0)],
        };
        let (e, g) = associate(&est, &gt, 0.02).unwrap();
        assert_eq!(e.len(), 2);
        assert_eq!(g[0].translation.x, 1.0);
        assert_eq!(g[1].translation.x, 3.0);
    }
}
