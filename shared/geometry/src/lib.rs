//! Geometry shared by every algorithm crate.
//!
//! Conventions (fixed once for the whole project):
//! - Camera frame is KITTI's: x right, y down, z forward; units are metres.
//! - A pose `T_world_camera` maps camera coordinates into world coordinates
//!   (`p_world = T * p_camera`), as in KITTI pose files.
//! - Pixel coordinates have their origin at the centre of the top-left pixel.

mod camera;
mod image;
pub mod lie;
pub mod reprojection;

pub use camera::{StereoCamera, StereoObservation};
pub use image::GreyImage;
pub use reprojection::{CHI2_MONO_95, CHI2_STEREO_95, StereoResidual, stereo_residual};

/// Rigid transform (SE3), `nalgebra::Isometry3<f64>`.
pub type Se3 = nalgebra::Isometry3<f64>;
/// Similarity transform (Sim3), `nalgebra::Similarity3<f64>`.
pub type Sim3 = nalgebra::Similarity3<f64>;
/// 3D point or vector in metres.
pub type Vec3 = nalgebra::Vector3<f64>;
