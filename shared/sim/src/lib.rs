//! The embedded synthetic world of NF-SLAM.
//!
//! - [`vehicle`]: the procedural vehicle family (analytic SDFs, meshes, DeepSDF training samples,
//!   partial views), the data the shape model is trained on. Its docs fix the project's object
//!   frame (KITTI label convention) and the normalized frame of the decoder.
//! - [`trajectory`]: procedural drives and KITTI pose-file drives with their road centreline.
//! - [`world`]: the street (road, markings, kerbs, pavements, façades, poles, trees, parked cars);
//!   [`highway`]: the motorway of the `highway` preset.
//! - [`raster`], [`shade`], [`render`]: a z-buffer triangle rasteriser whose G-buffer gives the
//!   grey image, depth and instance ids of both cameras in one pass each.
//!
//! - [`lidar`]: a 64-beam lidar whose points lie exactly on the world's triangles.
//! - [`output`]: a whole sequence in KITTI odometry layout with ground truth (see its docs for
//!   the directory layout), and the shape dataset export; [`cli`] is `nfslam sim`.
//!
//! Conventions: world frame = the first left camera's frame (KITTI: x right, y down, z
//! forward), poses are `T_world_camera`, the road is flat 1.65 m below the camera for
//! procedural drives, the velodyne frame is KITTI's (x forward, y left, z up; `Tr` in
//! `calib.txt`), 10 Hz, metres and seconds. Object frame and normalized shape frame: see
//! [`vehicle`].
//!
//! Architecture invariant: a pure, deterministic library (seeded RNG, no wall clock, no IPC;
//! threads only split work whose results are combined in a fixed order).

pub mod bench;
pub mod cli;
pub mod highway;
pub mod lidar;
pub mod output;
pub mod raster;
pub mod render;
pub mod shade;
pub mod trajectory;
pub mod vehicle;
pub mod world;

pub use vehicle::{BodyType, Material, Normalization, Split, Vehicle, VehicleParams, split_seeds};
