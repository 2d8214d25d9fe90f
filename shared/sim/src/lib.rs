//! The embedded synthetic world of NF-SLAM.
//!
//! - [`vehicle`]: the procedural vehicle family (analytic SDFs, meshes, DeepSDF training samples,
//!   partial views), the data the shape model is trained on. Its docs fix the project's object
//!   frame (KITTI label convention) and the normalized frame of the decoder.
//!
//! Architecture invariant: a pure, deterministic library (seeded RNG, no wall clock, no IPC).

pub mod vehicle;

pub use vehicle::{BodyType, Material, Normalization, Split, Vehicle, VehicleParams, split_seeds};
