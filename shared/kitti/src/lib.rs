//! KITTI file formats, so the same loaders serve real KITTI data and the synthetic world.
//!
//! - Odometry layout: `calib.txt` ([`Calib`]; only P0/P1 required), `times.txt` (optional:
//!   a nominal rate otherwise, [`Timestamps`]), `poses.txt` (`T_world_camera` per frame as a
//!   row-major 3x4), `image_0/`, `image_1/` 8-bit grey PNGs ([`OdometrySequence`]).
//! - Raw drives: `calib_cam_to_cam.txt` ([`Calib::read_cam_to_cam`]), `image_00/data/`,
//!   `image_01/data/`, `image_00/timestamps.txt` ([`Layout::Raw`]).
//! - KITTI-MOTS instance PNGs (16-bit, `class_id * 1000 + instance_id`), [`InstanceMap`].
//! - KITTI tracking labels ([`TrackingLabel`]).
//! - Velodyne scans (`.bin`, float32 x, y, z, intensity).
//!
//! Every error names the file concerned ([`KittiError::path`]). Writers use the shortest
//! decimal form that reads back to the same `f64`, and fixed PNG encoder settings, so the
//! same data always gives the same bytes.

mod calib;
mod error;
mod image;
mod labels;
mod sequence;
mod text;
mod velodyne;

pub use calib::Calib;
pub use error::KittiError;
pub use image::{
    InstanceMap, png_size, read_grey_png, read_mots_png, write_grey_png, write_mots_png,
};
pub use labels::{TrackingLabel, read_tracking_labels, write_tracking_labels};
pub use sequence::{Layout, OdometrySequence, OpenOptions, Timestamps, read_raw_timestamps};
pub use text::{
    read_poses, read_times, se3_from_row_major, se3_to_row_major, write_poses, write_times,
};
pub use velodyne::{read_velodyne, write_velodyne};
