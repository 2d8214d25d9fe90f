//! Trajectory and object evaluation for NF-SLAM.
//!
//! - [`io`]: KITTI (`r11 r12 r13 tx ... r33 tz` per line) and TUM
//!   (`stamp tx ty tz qx qy qz qw`) trajectory files.
//! - [`align`]: Umeyama least-squares alignment (SE3 or Sim3) of estimated positions to ground truth.
//! - [`metrics`]: ATE, RPE and the KITTI odometry metric exactly as the KITTI devkit
//!   (`evaluate_odometry.cpp`) defines it.
//! - [`cli`]: `nfslam eval traj EST GT [--json]`.
//! - [`objects`]: object metrics of the paper's section V-B: exact oriented 3D IoU, IoU
//!   matching, the unidirectional and bidirectional chamfer distances, median/mean/std.
//!
//! Poses are `T_world_camera` (camera-to-world), as in KITTI pose files.

pub mod align;
pub mod cli;
pub mod io;
pub mod metrics;
pub mod objects;

pub use align::{Alignment, umeyama};
pub use io::{EvalError, Trajectory, TrajectoryFormat};
pub use metrics::{AteStats, KittiStats, RpeStats, ate, kitti_odometry, rpe};
