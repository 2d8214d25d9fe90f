//! Object landmarks over the SLAM map (paper III-B and III-C): which map points fall in which
//! instance mask in which keyframe, one object per physical vehicle across keyframes, each
//! object's sub-graph (its Q most recent keyframes, points, masks and boxes), the 3D box
//! initialisation, and the object map that issues shape jobs and applies their results.
//!
//! - [`messages`]: plain mirrors of ShapeJob / ShapeResult / ObjectUpdate v2 (the service
//!   layer converts them to and from FlatBuffers).
//! - [`schedule`]: when jobs are issued (at most one outstanding per object, worker
//!   `object_id mod n_workers`) and when results are applied (due `delay` keyframes after
//!   their job; lockstep waits at that point, other rates apply what arrived).
//! - [`segment`]: per keyframe, the keypoints, map points and depth-consistent 3D points of
//!   each instance mask.
//! - [`association`]: instances to objects by shared map points (majority vote), 3D
//!   proximity and track ids (never alone).
//! - [`ground`], [`init`], [`box3d`]: the ground plane, the 3D box initialisation (Li et al.
//!   2018 with a discretised PCA yaw) and oriented boxes.
//! - [`information`]: a fit's 7x7 pose information to camera-object measurements.
//! - [`object_map`]: the state machine the mapper drives ([`ObjectMap`]): keyframes in, shape
//!   jobs out, results in, object updates out; object nodes of the joint graph written to the
//!   SLAM map (`nfslam_slam::object_nodes`).
//! - [`worker`]: the shape worker's computation (ShapeJob -> `nfslam_shape` fit -> mesh ->
//!   ShapeResult), for the shape-worker process and the end-to-end test; [`lidar`]: the
//!   `dsp` configuration's lidar points (a sequence's scans inside the job's box).
//!
//! Architecture invariant: a pure, deterministic library (no IPC, no wall clock, ordered
//! containers only); the same keyframes and results in the same order give the same objects.

pub mod association;
pub mod box3d;
pub mod ground;
pub mod information;
pub mod init;
pub mod lidar;
pub mod messages;
pub mod object_map;
pub mod schedule;
pub mod segment;
pub mod worker;

pub use messages::{
    FitConfig, FitStatus, JobKey, ObjectId, ObjectState, ObjectUpdate, ShapeJob, ShapeResult,
    ShapeView,
};
pub use object_map::{
    Applied, KeyframeReport, Object, ObjectError, ObjectMap, ObjectParams, ObjectStats,
};
pub use schedule::{ResultQueue, Scheduler, StaleResult};
