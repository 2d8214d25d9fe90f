//! The embedded synthetic world of NF-SLAM.
//!
//! - [`vehicle`]: the procedural vehicle family (analytic SDFs, meshes, DeepSDF training samples,
//!   partial views), the data the shape model is trained on. Its docs fix the project's object
//!   frame (KITTI label convention) and the normalized frame of the decoder.
//! - [`trajectory`]: procedural drives and KITTI pose-file drives with their road centreline.
//! - [`world`]: the street (road, markings, kerbs, pavements, façades, poles, trees, parked cars).
//! - [`raster`], [`shade`], [`render`]: a z-buffer triangle rasteriser whose G-buffer gives the
//!   grey image, depth and instance ids of both cameras in one pass each.
//!
//! Architecture invariant: a pure, deterministic library (seeded RNG, no wall clock, no IPC;
//! threads only split work whose results are combined in a fixed order).

pub mod bench;
pub mod cli;
pub mod lidar;
pub mod output;
pub mod raster;
pub mod render;
pub mod shade;
pub mod trajectory;
pub mod vehicle;
pub mod world;

pub use vehicle::{BodyType, Material, Normalization, Split, Vehicle, VehicleParams, split_seeds};
