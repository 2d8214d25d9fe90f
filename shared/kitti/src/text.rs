//! `times.txt` and `poses.txt`.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion};
use nfslam_geometry::Se3;

use crate::calib::join;
use crate::error::{KittiError, parse_floats, read_text, write_bytes};

/// Reads `times.txt`: one timestamp in seconds per non-empty line.
pub fn read_times(path: &Path) -> Result<Vec<f64>, KittiError> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (idx, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = parse_floats(path, idx + 1, line)?;
        if v.len() != 1 {
            return Err(KittiError::Parse {
                path: path.to_path_buf(),
                line: idx + 1,
                msg: format!("expected one timestamp, got {} numbers", v.len()),
            });
        }
        out.push(v[0]);
    }
    Ok(out)
}

/// Writes `times.txt`, one timestamp per line (shortest round-trip form).
pub fn write_times(path: &Path, t: &[f64]) -> Result<(), KittiError> {
    let mut s = String::new();
    for x in t {
        let _ = writeln!(s, "{x:e}");
    }
    write_bytes(path, s.as_bytes())
}

/// Converts a row-major 3x4 `[R|t]` into an `Se3`; `None` when R is not a rotation (within 1e-3).
pub fn se3_from_row_major(m: &[f64; 12]) -> Option<Se3> {
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err.is_nan() || err >= 1e-3 || r.determinant() <= 0.0 {
        return None;
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Some(Se3::from_parts(Translation3::new(m[3], m[7], m[11]), q))
}

/// The row-major 3x4 `[R|t]` of an `Se3`.
pub fn se3_to_row_major(p: &Se3) -> [f64; 12] {
    let r = p.rotation.to_rotation_matrix();
    let r = r.matrix();
    let t = &p.translation.vector;
    [
        r[(0, 0)],
        r[(0, 1)],
        r[(0, 2)],
        t.x,
        r[(1, 0)],
        r[(1, 1)],
        r[(1, 2)],
        t.y,
        r[(2, 0)],
        r[(2, 1)],
        r[(2, 2)],
        t.z,
    ]
}

/// Reads a KITTI pose file: per non-empty line the 12 values of `T_world_camera` (row-major 3x4).
pub fn read_poses(path: &Path) -> Result<Vec<Se3>, KittiError> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (idx, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = parse_floats(path, idx + 1, line)?;
        let arr: [f64; 12] = v.try_into().map_err(|v: Vec<f64>| KittiError::Parse {
            path: path.to_path_buf(),
            line: idx + 1,
            msg: format!("a pose needs 12 numbers, got {}", v.len()),
        })?;
        let pose = se3_from_row_major(&arr).ok_or_else(|| KittiError::Parse {
            path: path.to_path_buf(),
            line: idx + 1,
            msg: "the 3x3 block is not a rotation".into(),
        })?;
        out.push(pose);
    }
    Ok(out)
}

/// Writes a KITTI pose file (shortest round-trip form).
pub fn write_poses(path: &Path, p: &[Se3]) -> Result<(), KittiError> {
    let mut s = String::new();
    for pose in p {
        let _ = writeln!(s, "{}", join(&se3_to_row_major(pose)));
    }
    write_bytes(path, s.as_bytes())
}
