//! A KITTI odometry sequence directory.

use std::path::{Path, PathBuf};

use nfslam_geometry::{GreyImage, StereoCamera};

use crate::calib::Calib;
use crate::error::{KittiError, io};
use crate::image::{png_size, read_grey_png};
use crate::text::read_times;

/// A KITTI odometry sequence: `image_0/` and `image_1/` with `NNNNNN.png` frames numbered
/// from 0, `calib.txt` and `times.txt` (one line per frame).
#[derive(Clone, Debug, PartialEq)]
pub struct OdometrySequence {
    /// The sequence directory.
    pub dir: PathBuf,
    /// Its calibration.
    pub calib: Calib,
    /// Stereo camera from P0/P1 and the size of frame 0.
    pub camera: StereoCamera,
    /// Timestamps in seconds, one per frame.
    pub times: Vec<f64>,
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

impl OdometrySequence {
    /// Opens a sequence directory, checking that both image folders hold the same frames
    /// `000000.png ..`, that `times.txt` has one line per frame and that P0/P1 make a stereo pair.
    pub fn open(dir: &Path) -> Result<OdometrySequence, KittiError> {
        let calib_path = dir.join("calib.txt");
        if !calib_path.is_file() {
            return Err(KittiError::Missing {
                path: calib_path,
                what: "calibration file".into(),
            });
        }
        let calib = Calib::read(&calib_path)?;
        let left_dir = dir.join("image_0");
        let right_dir = dir.join("image_1");
        let left = png_names(&left_dir)?;
        let right = png_names(&right_dir)?;
        for (i, name) in left.iter().enumerate() {
            if *name != format!("{i:06}.png") {
                return Err(KittiError::Missing {
                    path: left_dir.join(format!("{i:06}.png")),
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
                path: right_dir.join(format!("{first:06}.png")),
                what: format!(
                    "right frame matching the left one ({} left, {} right frames)",
                    left.len(),
                    right.len()
                ),
            });
        }
        let len = left.len();
        let times_path = dir.join("times.txt");
        let times = read_times(&times_path)?;
        if times.len() != len {
            return Err(KittiError::Invalid {
                path: times_path,
                msg: format!("{} timestamps for {len} frames", times.len()),
            });
        }
        let (w, h) = png_size(&left_dir.join(&left[0]))?;
        let camera = calib.stereo_camera_of(&calib_path, w, h)?;
        Ok(OdometrySequence {
            dir: dir.to_path_buf(),
            calib,
            camera,
            times,
            len,
        })
    }

    /// Path of left frame `i`.
    pub fn left_path(&self, i: usize) -> PathBuf {
        self.dir.join("image_0").join(format!("{i:06}.png"))
    }

    /// Path of right frame `i`.
    pub fn right_path(&self, i: usize) -> PathBuf {
        self.dir.join("image_1").join(format!("{i:06}.png"))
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
