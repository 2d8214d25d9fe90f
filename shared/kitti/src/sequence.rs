//! A KITTI stereo sequence directory: the odometry layout or a raw drive.

use std::path::{Path, PathBuf};

use nfslam_geometry::{GreyImage, StereoCamera};

use crate::calib::Calib;
use crate::error::{KittiError, io, read_text};
use crate::image::{png_size, read_grey_png};
use crate::text::read_times;

/// Directory layout of a sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// KITTI odometry: `image_0/`, `image_1/` with `NNNNNN.png`, `calib.txt`, `times.txt`.
    Odometry,
    /// KITTI raw drive (`*_sync`): `image_00/data/`, `image_01/data/` with `NNNNNNNNNN.png`,
    /// `image_00/timestamps.txt`, `calib_cam_to_cam.txt` in the drive directory or its parent
    /// (the date directory, where the raw archives put it).
    Raw,
}

/// Where the frame timestamps came from.
#[derive(Clone, Debug, PartialEq)]
pub enum Timestamps {
    /// Read from this file (`times.txt`, or the raw drive's `image_00/timestamps.txt`).
    File(PathBuf),
    /// The sequence has no timestamp file: frame `i` is at `i / rate_hz` seconds.
    Nominal {
        /// The nominal frame rate, Hz (from the caller's configuration).
        rate_hz: f64,
    },
}

/// Options of [`OdometrySequence::open_with`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OpenOptions {
    /// Frame rate assumed when the sequence has no timestamp file (KITTI records at 10 Hz).
    pub nominal_rate_hz: f64,
}

impl Default for OpenOptions {
    fn default() -> Self {
        Self {
            nominal_rate_hz: 10.0,
        }
    }
}

/// A KITTI stereo sequence (odometry layout or a raw drive, see [`Layout`]): rectified grey
/// frames numbered from 0 in both image folders, the calibration, and timestamps.
#[derive(Clone, Debug, PartialEq)]
pub struct OdometrySequence {
    /// The sequence directory.
    pub dir: PathBuf,
    /// Its layout.
    pub layout: Layout,
    /// Its calibration.
    pub calib: Calib,
    /// The calibration file it was read from.
    pub calib_path: PathBuf,
    /// Stereo camera from P0/P1 and the size of frame 0.
    pub camera: StereoCamera,
    /// Timestamps in seconds, one per frame.
    pub times: Vec<f64>,
    /// Where [`OdometrySequence::times`] came from.
    pub timestamps: Timestamps,
    /// Number of frames.
    pub len: usize,
}

fn png_names(dir: &Path) -> Result<Vec<String>, KittiError> {
    if !dir.is_dir() {
        return Err(KittiError::Missing {
            path: dir.to_path_buf(),
            what: "image directory".into(),
        });
    }
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let entry = entry.map_err(io(dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.ends_with(".png") {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

impl Layout {
    fn left_dir(self, dir: &Path) -> PathBuf {
        match self {
            Layout::Odometry => dir.join("image_0"),
            Layout::Raw => dir.join("image_00").join("data"),
        }
    }

    fn right_dir(self, dir: &Path) -> PathBuf {
        match self {
            Layout::Odometry => dir.join("image_1"),
            Layout::Raw => dir.join("image_01").join("data"),
        }
    }

    fn frame_name(self, i: usize) -> String {
        match self {
            Layout::Odometry => format!("{i:06}.png"),
            Layout::Raw => format!("{i:010}.png"),
        }
    }
}

/// Days since 1970-01-01 of a proleptic Gregorian date (H. Hinnant's `days_from_civil`).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146097 + doe - 719468
}

/// Reads a raw drive's `timestamps.txt` (`YYYY-MM-DD HH:MM:SS.fffffffff` per line) as seconds
/// since its first stamp.
pub fn read_raw_timestamps(path: &Path) -> Result<Vec<f64>, KittiError> {
    let text = read_text(path)?;
    let mut ns = Vec::new();
    for (idx, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let bad = || KittiError::Parse {
            path: path.to_path_buf(),
            line: idx + 1,
            msg: format!("expected `YYYY-MM-DD HH:MM:SS.fraction`, got {line:?}"),
        };
        let (date, time) = line.split_once(' ').ok_or_else(bad)?;
        let d: Vec<i64> = date
            .split('-')
            .map(|x| x.parse().map_err(|_| bad()))
            .collect::<Result<_, _>>()?;
        let (hms, frac) = time.trim().split_once('.').unwrap_or((time.trim(), ""));
        let t: Vec<i64> = hms
            .split(':')
            .map(|x| x.parse().map_err(|_| bad()))
            .collect::<Result<_, _>>()?;
        if d.len() != 3
            || t.len() != 3
            || frac.len() > 9
            || !frac.bytes().all(|b| b.is_ascii_digit())
        {
            return Err(bad());
        }
        if !(1..=12).contains(&d[1])
            || !(1..=31).contains(&d[2])
            || t[0] > 23
            || t[1] > 59
            || t[2] > 60
        {
            return Err(bad());
        }
        let frac_ns: i64 = if frac.is_empty() {
            0
        } else {
            frac.parse::<i64>().map_err(|_| bad())? * 10i64.pow(9 - frac.len() as u32)
        };
        let secs = days_from_civil(d[0], d[1], d[2]) * 86_400 + t[0] * 3600 + t[1] * 60 + t[2];
        ns.push(secs * 1_000_000_000 + frac_ns);
    }
    let first = ns.first().copied().unwrap_or(0);
    Ok(ns.iter().map(|&t| (t - first) as f64 * 1e-9).collect())
}

impl OdometrySequence {
    /// [`OdometrySequence::open_with`] with the default options (10 Hz when there are no
    /// timestamps).
    pub fn open(dir: &Path) -> Result<OdometrySequence, KittiError> {
        Self::open_with(dir, &OpenOptions::default())
    }

    /// Opens a sequence directory in either [`Layout`] (a raw drive when `image_00/data/`
    /// exists), checking that both image folders hold the same frames numbered from 0, that
    /// the timestamps (if any) give one per frame and that P0/P1 make a stereo pair. Only the
    /// grey pair's calibration is needed. Without a timestamp file, frames are
    /// `1 / nominal_rate_hz` apart ([`Timestamps::Nominal`]: callers should say so).
    pub fn open_with(dir: &Path, opts: &OpenOptions) -> Result<OdometrySequence, KittiError> {
        let layout = if dir.join("image_00").join("data").is_dir() {
            Layout::Raw
        } else {
            Layout::Odometry
        };
        let (calib, calib_path, raw_size) = match layout {
            Layout::Odometry => {
                let calib_path = dir.join("calib.txt");
                if !calib_path.is_file() {
                    return Err(KittiError::Missing {
                        path: calib_path,
                        what: "calibration file".into(),
                    });
                }
                (Calib::read(&calib_path)?, calib_path, None)
            }
            Layout::Raw => {
                let here = dir.join("calib_cam_to_cam.txt");
                let parent = dir.parent().map(|p| p.join("calib_cam_to_cam.txt"));
                let calib_path = match parent {
                    Some(p) if !here.is_file() && p.is_file() => p,
                    _ => here,
                };
                if !calib_path.is_file() {
                    return Err(KittiError::Missing {
                        path: calib_path,
                        what: "calibration file of the raw drive (also looked in the parent directory)"
                            .into(),
                    });
                }
                let (c, size) = Calib::read_cam_to_cam(&calib_path)?;
                (c, calib_path, size)
            }
        };
        let left_dir = layout.left_dir(dir);
        let right_dir = layout.right_dir(dir);
        let left = png_names(&left_dir)?;
        let right = png_names(&right_dir)?;
        for (i, name) in left.iter().enumerate() {
            if *name != layout.frame_name(i) {
                return Err(KittiError::Missing {
                    path: left_dir.join(layout.frame_name(i)),
                    what: format!("frame {i} (found {name} instead)"),
                });
            }
        }
        if left.is_empty() {
            return Err(KittiError::Missing {
                path: left_dir,
                what: "frames (no .png files)".into(),
            });
        }
        if left != right {
            let first = (0..left.len().max(right.len()))
                .find(|&i| left.get(i) != right.get(i))
                .unwrap_or(0);
            return Err(KittiError::Missing {
                path: right_dir.join(layout.frame_name(first)),
                what: format!(
                    "right frame matching the left one ({} left, {} right frames)",
                    left.len(),
                    right.len()
                ),
            });
        }
        let len = left.len();
        let times_path = match layout {
            Layout::Odometry => dir.join("times.txt"),
            Layout::Raw => dir.join("image_00").join("timestamps.txt"),
        };
        let (times, timestamps) = if times_path.is_file() {
            let t = match layout {
                Layout::Odometry => read_times(&times_path)?,
                Layout::Raw => read_raw_timestamps(&times_path)?,
            };
            if t.len() != len {
                return Err(KittiError::Invalid {
                    path: times_path,
                    msg: format!("{} timestamps for {len} frames", t.len()),
                });
            }
            (t, Timestamps::File(times_path))
        } else {
            let rate_hz = opts.nominal_rate_hz;
            if !(rate_hz.is_finite() && rate_hz > 0.0) {
                return Err(KittiError::Invalid {
                    path: times_path,
                    msg: format!(
                        "no timestamp file, and the nominal rate {rate_hz} Hz is not positive"
                    ),
                });
            }
            (
                (0..len).map(|i| i as f64 / rate_hz).collect(),
                Timestamps::Nominal { rate_hz },
            )
        };
        let first_png = left_dir.join(&left[0]);
        let (w, h) = png_size(&first_png)?;
        if let Some((sw, sh)) = raw_size
            && (sw, sh) != (w, h)
        {
            return Err(KittiError::Invalid {
                path: first_png,
                msg: format!(
                    "image is {w}x{h}, but S_rect_00 of {} says {sw}x{sh}",
                    calib_path.display()
                ),
            });
        }
        let camera = calib.stereo_camera_of(&calib_path, w, h)?;
        Ok(OdometrySequence {
            dir: dir.to_path_buf(),
            layout,
            calib,
            calib_path,
            camera,
            times,
            timestamps,
            len,
        })
    }

    /// Path of left frame `i`.
    pub fn left_path(&self, i: usize) -> PathBuf {
        self.layout
            .left_dir(&self.dir)
            .join(self.layout.frame_name(i))
    }

    /// Path of right frame `i`.
    pub fn right_path(&self, i: usize) -> PathBuf {
        self.layout
            .right_dir(&self.dir)
            .join(self.layout.frame_name(i))
    }

    /// Loads stereo pair `i`; an image whose size differs from the sequence's is an error naming it.
    pub fn load_stereo(&self, i: usize) -> Result<(GreyImage, GreyImage), KittiError> {
        let load = |path: PathBuf| -> Result<GreyImage, KittiError> {
            let img = read_grey_png(&path)?;
            if img.width != self.camera.width || img.height != self.camera.height {
                return Err(KittiError::Invalid {
                    path,
                    msg: format!(
                        "image is {}x{}, the sequence is {}x{}",
                        img.width, img.height, self.camera.width, self.camera.height
                    ),
                });
            }
            Ok(img)
        };
        if i >= self.len {
            return Err(KittiError::Missing {
                path: self.left_path(i),
                what: format!("frame {i} (sequence has {} frames)", self.len),
            });
        }
        Ok((load(self.left_path(i))?, load(self.right_path(i))?))
    }
}
