//! End-to-end harnesses of NF-SLAM, above the algorithm crates (they read recordings and
//! ground truth, generate sequences and spawn runs; the metrics themselves are the pure
//! functions of `nfslam_eval::objects`).
//!
//! - [`truth`]: ground-truth vehicles of a KITTI-layout directory (tracking labels, velodyne,
//!   poses; the sim's exact poses and meshes).
//! - [`estimates`]: the object map, keyframes and camera poses of a recording.
//! - [`evaluate`]: `nfslam eval objects` (matching, 3D IoU, chamfer distances, pose errors,
//!   counts).
//! - [`tables`]: `nfslam eval tables` (sequences, runs of every configuration, the paper's
//!   Tables III/IV analogues as Markdown/CSV/JSON).
//! - [`inprocess`]: the object pipeline's libraries in one process (`eval tables --in-process`).
//! - [`diagnose`]: `nfslam eval diagnose` (where the object IoU is lost: box initialisation,
//!   fits, oracle re-fits with the true box and cameras, data conditions).
//! - [`realtime`]: the realtime half of `nfslam bench graph --objects` (frames dropped,
//!   whether tracking waited for the shape workers, shape-job latency from issue to
//!   application in wall time and in frames / keyframes).
//! - [`plot`]: top-view PNGs (ground-truth and estimated boxes, mesh silhouettes, trajectory).
//! - [`cli`]: the command-line entry points.

pub mod cli;
pub mod diagnose;
pub mod estimates;
pub mod evaluate;
pub mod inprocess;
pub mod plot;
pub mod realtime;
pub mod tables;
pub mod truth;

pub use estimates::{EstObject, Estimates};
pub use evaluate::{EvalOptions, FrameMode, ObjectsReport, evaluate};
pub use truth::{GroundTruth, GtObject, RangeFilter, Source, TruthOptions};
