//! KITTI calibration files: the odometry `calib.txt` (P0..P3, Tr) and the raw drives'
//! `calib_cam_to_cam.txt` (+ `calib_velo_to_cam.txt`).

use std::fmt::Write as _;
use std::path::Path;

use nfslam_geometry::StereoCamera;

use crate::error::{KittiError, parse_floats, read_text, write_bytes};

/// Rectified stereo calibration of a KITTI sequence: the projection matrices of the rectified
/// cameras (row-major 3x4; `P0`/`P1` the grey pair, required; `P2`/`P3` the colour pair, often
/// absent from copies that keep only the grey images) and `Tr` (row-major 3x4, velodyne ->
/// camera 0), when present.
#[derive(Clone, Debug, PartialEq)]
pub struct Calib {
    /// P0 (left grey camera), row-major 3x4.
    pub p0: [f64; 12],
    /// P1 (right grey camera), row-major 3x4.
    pub p1: [f64; 12],
    /// P2 and P3 (colour cameras), when the file has them.
    pub p_colour: Option<[[f64; 12]; 2]>,
    /// Tr: velodyne -> cam0, row-major 3x4.
    pub tr: Option<[f64; 12]>,
}

/// One `KEY: values` line of a KITTI calibration file.
struct Entry {
    key: String,
    line: usize,
    values: String,
}

/// The `KEY: values` lines of a KITTI calibration file, in file order. Values are parsed only
/// for the keys a caller asks for, so text entries (`calib_time: 09-Jan-2012 13:57:47`) pass.
fn read_entries(path: &Path) -> Result<Vec<Entry>, KittiError> {
    let text = read_text(path)?;
    let mut out = Vec::new();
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
        out.push(Entry {
            key: key.trim().to_string(),
            line: line_no,
            values: rest.to_string(),
        });
    }
    Ok(out)
}

/// The values of the first entry named one of `keys`, checked to be `N` numbers.
fn entry<const N: usize>(
    path: &Path,
    entries: &[Entry],
    keys: &[&str],
) -> Result<Option<[f64; N]>, KittiError> {
    let Some(e) = entries.iter().find(|e| keys.contains(&e.key.as_str())) else {
        return Ok(None);
    };
    let values = parse_floats(path, e.line, &e.values)?;
    let arr: [f64; N] = values.try_into().map_err(|v: Vec<f64>| KittiError::Parse {
        path: path.to_path_buf(),
        line: e.line,
        msg: format!("{} needs {N} numbers, got {}", e.key, v.len()),
    })?;
    Ok(Some(arr))
}

fn missing(path: &Path, what: &str) -> KittiError {
    KittiError::Missing {
        path: path.to_path_buf(),
        what: what.to_string(),
    }
}

fn required<T>(path: &Path, v: Option<T>, what: &str) -> Result<T, KittiError> {
    v.ok_or_else(|| missing(path, what))
}

impl Calib {
    /// Reads an odometry `calib.txt`: `P0:` and `P1:` (12 numbers each) are required; `P2:`,
    /// `P3:` (both or neither) and `Tr:` (also `Tr_velo_cam`, `Tr_velo_to_cam`) are optional;
    /// other keys are ignored.
    pub fn read(path: &Path) -> Result<Calib, KittiError> {
        let e = read_entries(path)?;
        let p0 = required(path, entry::<12>(path, &e, &["P0"])?, "P0")?;
        let p1 = required(path, entry::<12>(path, &e, &["P1"])?, "P1")?;
        let p2 = entry::<12>(path, &e, &["P2"])?;
        let p3 = entry::<12>(path, &e, &["P3"])?;
        let p_colour = match (p2, p3) {
            (Some(a), Some(b)) => Some([a, b]),
            (None, None) => None,
            (Some(_), None) => return Err(missing(path, "P3 (P2 is given)")),
            (None, Some(_)) => return Err(missing(path, "P2 (P3 is given)")),
        };
        let tr = entry::<12>(path, &e, &["Tr", "Tr_velo_cam", "Tr_velo_to_cam"])?;
        Ok(Calib {
            p0,
            p1,
            p_colour,
            tr,
        })
    }

    /// Reads the rectified calibration of a KITTI raw drive, `calib_cam_to_cam.txt`:
    /// `P_rect_00`/`P_rect_01` (required) become P0/P1, `P_rect_02`/`P_rect_03` the colour pair;
    /// returns the calibration and the rectified image size `S_rect_00` (width, height) when
    /// given. When `calib_velo_to_cam.txt` lies next to it (`R:` 9 and `T:` 3 numbers), `Tr` is
    /// `R_rect_00 [R|T]` (velodyne -> rectified camera 0, as the odometry `Tr`).
    pub fn read_cam_to_cam(path: &Path) -> Result<(Calib, Option<(u32, u32)>), KittiError> {
        let e = read_entries(path)?;
        let p0 = required(path, entry::<12>(path, &e, &["P_rect_00"])?, "P_rect_00")?;
        let p1 = required(path, entry::<12>(path, &e, &["P_rect_01"])?, "P_rect_01")?;
        let p2 = entry::<12>(path, &e, &["P_rect_02"])?;
        let p3 = entry::<12>(path, &e, &["P_rect_03"])?;
        let size = entry::<2>(path, &e, &["S_rect_00"])?
            .map(|[w, h]| -> Result<(u32, u32), KittiError> {
                if w < 1.0 || h < 1.0 || w.fract() != 0.0 || h.fract() != 0.0 || w > 1e6 || h > 1e6
                {
                    return Err(KittiError::Invalid {
                        path: path.to_path_buf(),
                        msg: format!("S_rect_00 must be a positive whole image size, got {w} {h}"),
                    });
                }
                Ok((w as u32, h as u32))
            })
            .transpose()?;
        let r_rect = entry::<9>(path, &e, &["R_rect_00"])?;
        let velo = path.with_file_name("calib_velo_to_cam.txt");
        let tr = if velo.is_file() {
            let v = read_entries(&velo)?;
            let r = required(&velo, entry::<9>(&velo, &v, &["R"])?, "R")?;
            let t = required(&velo, entry::<3>(&velo, &v, &["T"])?, "T")?;
            let rr = r_rect.unwrap_or([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
            let mut out = [0.0; 12];
            for i in 0..3 {
                for j in 0..4 {
                    out[4 * i + j] = (0..3)
                        .map(|k| rr[3 * i + k] * if j < 3 { r[3 * k + j] } else { t[k] })
                        .sum();
                }
            }
            Some(out)
        } else {
            None
        };
        let p_colour = match (p2, p3) {
            (Some(a), Some(b)) => Some([a, b]),
            _ => None,
        };
        Ok((
            Calib {
                p0,
                p1,
                p_colour,
                tr,
            },
            size,
        ))
    }

    /// Writes `calib.txt` (shortest round-trip decimal form, so reading gives the same numbers).
    pub fn write(&self, path: &Path) -> Result<(), KittiError> {
        let mut s = String::new();
        let _ = writeln!(s, "P0: {}", join(&self.p0));
        let _ = writeln!(s, "P1: {}", join(&self.p1));
        if let Some([p2, p3]) = &self.p_colour {
            let _ = writeln!(s, "P2: {}", join(p2));
            let _ = writeln!(s, "P3: {}", join(p3));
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
            p0,
            p1,
            p_colour: Some([p0, p1]),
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
        let p0 = &self.p0;
        let p1 = &self.p1;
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
