//! `calib.txt` of the KITTI odometry layout: projection matrices P0..P3 and Tr.

use std::fmt::Write as _;
use std::path::Path;

use nfslam_geometry::StereoCamera;

use crate::error::{KittiError, parse_floats, read_text, write_bytes};

/// KITTI odometry calibration: `P0..P3` (row-major 3x4 projection matrices of the rectified
/// cameras 0..3) and `Tr` (row-major 3x4, velodyne -> camera 0), when present.
#[derive(Clone, Debug, PartialEq)]
pub struct Calib {
    /// P0..P3, row-major 3x4.
    pub p: [[f64; 12]; 4],
    /// Tr: velodyne -> cam0, row-major 3x4.
    pub tr: Option<[f64; 12]>,
}

impl Calib {
    /// Reads `calib.txt` (`P0: 12 numbers` ... `P3:`, optional `Tr:`; other keys are ignored).
    pub fn read(path: &Path) -> Result<Calib, KittiError> {
        let text = read_text(path)?;
        let mut p: [Option<[f64; 12]>; 4] = [None; 4];
        let mut tr = None;
        for (idx, line) in text.lines().enumerate() {
            let line_no = idx + 1;
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let Some((key, rest)) = line.split_once(':') else {
                return Err(KittiError::Parse {
                    path: path.to_path_buf(),
                    line: line_no,
                    msg: format!("expected `KEY: values`, got {line:?}"),
                });
            };
            let slot = match key.trim() {
                "P0" => &mut p[0],
                "P1" => &mut p[1],
                "P2" => &mut p[2],
                "P3" => &mut p[3],
                "Tr" | "Tr_velo_cam" | "Tr_velo_to_cam" => &mut tr,
                _ => continue,
            };
            let values = parse_floats(path, line_no, rest)?;
            let arr: [f64; 12] = values.try_into().map_err(|v: Vec<f64>| KittiError::Parse {
                path: path.to_path_buf(),
                line: line_no,
                msg: format!("{} needs 12 numbers, got {}", key.trim(), v.len()),
            })?;
            *slot = Some(arr);
        }
        let mut out = [[0.0; 12]; 4];
        for (i, slot) in p.iter().enumerate() {
            out[i] = slot.ok_or_else(|| KittiError::Missing {
                path: path.to_path_buf(),
                what: format!("P{i}"),
            })?;
        }
        Ok(Calib { p: out, tr })
    }

    /// Writes `calib.txt` (shortest round-trip decimal form, so reading gives the same numbers).
    pub fn write(&self, path: &Path) -> Result<(), KittiError> {
        let mut s = String::new();
        for (i, m) in self.p.iter().enumerate() {
            let _ = writeln!(s, "P{i}: {}", join(m));
        }
        if let Some(tr) = &self.tr {
            let _ = writeln!(s, "Tr: {}", join(tr));
        }
        write_bytes(path, s.as_bytes())
    }

    /// Calibration of a rectified stereo camera: P0 = K [I|0], P1 = K [I|(-b,0,0)];
    /// P2 = P0 and P3 = P1 (the synthetic world has no separate colour cameras).
    pub fn from_camera(cam: &StereoCamera, tr: Option<[f64; 12]>) -> Calib {
        let p0 = [
            cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        let mut p1 = p0;
        p1[3] = -cam.fx * cam.baseline;
        Calib {
            p: [p0, p1, p0, p1],
            tr,
        }
    }

    /// The stereo camera of cameras 0 (left) and 1 (right): intrinsics from P0, baseline
    /// `-P1[3] / P1[0]`. `path` in errors is `calib.txt` of unknown location, so callers that
    /// know the file should prefer [`Calib::stereo_camera_of`].
    pub fn stereo_camera(&self, width: u32, height: u32) -> Result<StereoCamera, KittiError> {
        self.stereo_camera_of(Path::new("calib.txt"), width, height)
    }

    /// As [`Calib::stereo_camera`], naming `path` in errors.
    pub fn stereo_camera_of(
        &self,
        path: &Path,
        width: u32,
        height: u32,
    ) -> Result<StereoCamera, KittiError> {
        let p0 = &self.p[0];
        let p1 = &self.p[1];
        let bad = |msg: String| KittiError::Invalid {
            path: path.to_path_buf(),
            msg,
        };
        if p0[0] <= 0.0 || p0[5] <= 0.0 {
            return Err(bad(format!(
                "P0 focal lengths must be positive, got fx {} fy {}",
                p0[0], p0[5]
            )));
        }
        if p1[0] <= 0.0 {
            return Err(bad(format!("P1 fx must be positive, got {}", p1[0])));
        }
        let baseline = -p1[3] / p1[0];
        if baseline.is_nan() || baseline <= 0.0 || baseline.is_infinite() {
            return Err(bad(format!(
                "baseline -P1[3]/P1[0] must be positive, got {baseline}"
            )));
        }
        if width == 0 || height == 0 {
            return Err(bad(format!("image size {width}x{height} is empty")));
        }
        Ok(StereoCamera {
            width,
            height,
            fx: p0[0],
            fy: p0[5],
            cx: p0[2],
            cy: p0[6],
            baseline,
        })
    }
}

pub(crate) fn join(v: &[f64]) -> String {
    let mut s = String::new();
    for (i, x) in v.iter().enumerate() {
        if i > 0 {
            s.push(' ');
        }
        let _ = write!(s, "{x:e}");
    }
    s
}
