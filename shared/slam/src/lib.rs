//! Stereo SLAM mapper library (ORB-SLAM2's role): factor graph and bundle adjustment,
//! pose-only optimisation, map, ORB matching, tracking and local mapping (stereo and two-view
//! triangulated points, [`triangulate`]; fusion of duplicates and culling, [`fusion`]),
//! bag-of-words vocabulary, relocalisation and loop closing (essential graph on faer sparse Cholesky, then
//! global BA), and the end-to-end evaluation on rendered sequences ([`sim_eval`]).
//!
//! The mapper service calls [`Tracker::track`] per frame and [`Tracker::take_changes`] to
//! publish what moved. Commands for the CLI: [`cli`] (`nfslam bench slam`),
//! [`sim_eval::cli`] (`nfslam eval sim`), [`vocab::cli`] (`nfslam train vocab`).
//!
//! Pure and deterministic: no IPC, no wall clock, no hash-order dependence; containers are
//! `Vec` and `BTreeMap`.
//!
//! Pose convention inside the optimiser: `T_cw` (world to camera), left-perturbed. The map
//! stores `T_cw` too (named `t_cw`) and exposes `T_world_camera` as `pose_wc()`.

// Index loops over small fixed-size blocks read like the maths they implement.
#![allow(clippy::needless_range_loop)]

pub mod ba;
pub mod bench;
pub mod cli;
pub mod frame;
pub mod fusion;
pub mod graph;
pub mod loop_closing;
pub mod map;
pub mod matcher;
pub mod object_nodes;
pub mod pose_graph;
pub mod pose_opt;
pub mod sim_eval;
pub mod synthetic;
pub mod tracker;
pub mod triangulate;
pub mod vocab;

pub use frame::{Descriptor, FrameObservation, Keypoint};
pub use map::{KeyFrame, KfId, Map, MapChanges, MapPoint, PointId};
pub use tracker::{FrameResult, TrackError, Tracker, TrackerParams, TrackerStats, TrackingState};
