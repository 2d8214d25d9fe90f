//! Trajectory and object evaluation for NF-SLAM.
//!
//! - [`io`]: KITTI (`r11 r12 r13 tx ... r33 tz` per line), KITTI with a frame index
//!   (`frame r11 ... tz`), TUM (`stamp tx ty tz qx qy qz qw`) and recordings; association by
//!   frame index, stamps or order.
//! - [`align`]: Umeyama least-squares alignment (SE3 or Sim3) of estimated positions to ground truth.
//! - [`metrics`]: ATE, RPE and the KITTI odometry metric exactly as the KITTI devkit
//!   (`evaluate_odometry.cpp`) defines it.
//! - [`cli`]: `nfslam eval traj EST [GT] [--align se3|sim3] [--plot FILE] [--json]`.
//! - [`plot`]: the top-view PNG of `--plot`.
//! - [`objects`]: object metrics of the paper's section V-B: exact oriented 3D IoU, IoU
//!   matching, the unidirectional and bidirectional chamfer distances, median/mean/std.
//!
//! Poses are `T_world_camera` (camera-to-world), as in KITTI pose files.

pub mod align;
pub mod cli;
pub mod io;
pub mod metrics;
pub mod objects;
pub mod plot;

pub use align::{Alignment, umeyama};
pub use io::{Association, EvalError, Pairs, Trajectory, TrajectoryFormat, associate_pairs};
pub use metrics::{AteStats, KittiStats, RpeStats, ate, kitti_odometry, rpe};
