//! KITTI and TUM trajectory files.
//!
//! KITTI: one pose per line, the 12 row-major values of the 3x4 matrix `[R|t]` of
//! `T_world_camera`; no stamps (frames are 10 Hz, stamp = index / 10 when one is needed).
//! TUM: `stamp tx ty tz qx qy qz qw` per line (seconds, metres, Hamilton quaternion with the
//! scalar last), `#` starts a comment.
//!
//! Rotations read from files are projected onto SO(3) by SVD (files carry 6-7 digits), so a
//! pose read back is a proper rigid transform.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};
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
    /// A metric needs more poses (or a longer path) than given.
    #[error("not enough data: {0}")]
    NotEnough(String),
}

/// File format of a trajectory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum TrajectoryFormat {
    /// KITTI odometry pose file (12 values per line).
    Kitti,
    /// TUM RGB-D format (8 values per line with a stamp).
    Tum,
}

/// A camera trajectory: poses `T_world_camera` with optional stamps in seconds.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Stamps in seconds, one per pose, when the format carries them.
    pub stamps: Option<Vec<f64>>,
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

impl Trajectory {
    /// A trajectory without stamps.
    pub fn from_poses(poses: Vec<Se3>) -> Self {
        Self {
            stamps: None,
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

    /// Reads a KITTI or TUM file; the format is detected from the number of values per line
    /// (12: KITTI, 8: TUM).
    pub fn read(path: &Path) -> Result<Self, EvalError> {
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
            return Ok(Self::from_poses(
                poses
                    .iter()
                    .map(nfslam_geometry::lie::renormalize)
                    .collect(),
            ));
        }
        Self::parse(path, &text).map(|(t, _)| t)
    }

    /// Parses in-memory contents (`path` only names the source in errors); returns the detected
    /// format. Files are read with [`Trajectory::read`], which hands KITTI files to
    /// `nfslam-kitti`.
    pub fn parse(path: &Path, text: &str) -> Result<(Self, TrajectoryFormat), EvalError> {
        let mut format = None;
        let mut stamps = Vec::new();
        let mut poses = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line_no = i + 1;
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let v = parse_numbers(path, line_no, line)?;
            let this = match v.len() {
                12 => TrajectoryFormat::Kitti,
                8 => TrajectoryFormat::Tum,
                n => {
                    return Err(EvalError::Parse {
                        path: path.to_path_buf(),
                        line: line_no,
                        msg: format!("{n} values; expected 12 (KITTI) or 8 (TUM)"),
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
                TrajectoryFormat::Kitti => {
                    let m = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
                    let r = closest_rotation(&m);
                    if (r.matrix() - m).abs().max() > 1e-3 {
                        return Err(EvalError::Parse {
                            path: path.to_path_buf(),
                            line: line_no,
                            msg: "3x3 part is not a rotation (off by more than 1e-3)".into(),
                        });
                    }
                    poses.push(Se3::from_parts(
                        Translation3::new(v[3], v[7], v[11]),
                        UnitQuaternion::from_rotation_matrix(&r),
                    ));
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
            }
        }
        let Some(format) = format else {
            return Err(EvalError::Empty(path.to_path_buf()));
        };
        let stamps = (format == TrajectoryFormat::Tum).then_some(stamps);
        Ok((Self { stamps, poses }, format))
    }

    /// Formats the trajectory; TUM without stamps uses `index / 10` seconds (KITTI's 10 Hz).
    pub fn to_text(&self, format: TrajectoryFormat) -> String {
        let mut s = String::new();
        for (i, p) in self.poses.iter().enumerate() {
            let t: Vector3<f64> = p.translation.vector;
            match format {
                TrajectoryFormat::Kitti => {
                    let r = p.rotation.to_rotation_matrix();
                    let m = r.matrix();
                    let vals = [
                        m[(0, 0)],
                        m[(0, 1)],
                        m[(0, 2)],
                        t.x,
                        m[(1, 0)],
                        m[(1, 1)],
                        m[(1, 2)],
                        t.y,
                        m[(2, 0)],
                        m[(2, 1)],
                        m[(2, 2)],
                        t.z,
                    ];
                    let line: Vec<String> = vals.iter().map(|v| format!("{v:.9e}")).collect();
                    let _ = writeln!(s, "{}", line.join(" "));
                }
                TrajectoryFormat::Tum => {
                    let stamp = self.stamps.as_ref().map_or(i as f64 * 0.1, |st| st[i]);
                    let q = p.rotation.quaternion();
                    let _ = writeln!(
                        s,
                        "{stamp:.9} {:.9} {:.9} {:.9} {:.12} {:.12} {:.12} {:.12}",
                        t.x, t.y, t.z, q.i, q.j, q.k, q.w
                    );
                }
            }
        }
        s
    }

    /// Writes the trajectory to `path` in `format` (KITTI through `nfslam-kitti`).
    pub fn write(&self, path: &Path, format: TrajectoryFormat) -> Result<(), EvalError> {
        if format == TrajectoryFormat::Kitti {
            return Ok(nfslam_kitti::write_poses(path, &self.poses)?);
        }
        std::fs::write(path, self.to_text(format)).map_err(|source| EvalError::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Pairs estimated and ground-truth poses.
///
/// When both carry stamps, each estimated pose is matched to the ground-truth pose with the
/// nearest stamp if it lies within `max_dt` seconds (unmatched estimates are dropped; the number
/// kept is returned in the pair count). Otherwise poses are paired by index and the lengths
/// must be equal.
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
        for fmt in [TrajectoryFormat::Kitti, TrajectoryFormat::Tum] {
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
            stamps: Some(vec![0.0, 0.1, 0.2, 0.3]),
            poses: vec![p(0.0), p(1.0), p(2.0), p(3.0)],
        };
        let est = Trajectory {
            stamps: Some(vec![0.101, 0.29, 0.9]),
            poses: vec![p(10.0), p(30.0), p(90.0)],
        };
        let (e, g) = associate(&est, &gt, 0.02).unwrap();
        assert_eq!(e.len(), 2);
        assert_eq!(g[0].translation.x, 1.0);
        assert_eq!(g[1].translation.x, 3.0);
    }
}
