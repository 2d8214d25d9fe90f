//! Object metrics of the paper's section V-B (pure functions, no I/O):
//!
//! - [`box3d`]: upright oriented boxes, exact 3D IoU (footprint polygon intersection times
//!   height overlap), centre and yaw errors;
//! - [`matching`]: one-to-one assignment of estimates to ground truth on 3D IoU (Hungarian,
//!   threshold [`matching::DEFAULT_IOU_THRESHOLD`]);
//! - [`chamfer`]: the unidirectional chamfer d_UCD from ground-truth lidar points to the
//!   reconstructed surface, and the bidirectional d_CD against a ground-truth mesh;
//! - [`stats`]: median / mean / std per column.
//!
//! The end-to-end evaluation of a recording (`nfslam eval objects`) is in `shared/harness`.

pub mod box3d;
pub mod chamfer;
pub mod matching;
pub mod stats;

pub use box3d::{OrientedBox, angle_difference, yaw_of};
pub use chamfer::{bidirectional_chamfer, unidirectional_chamfer};
pub use matching::{DEFAULT_IOU_THRESHOLD, Match, Matching, match_boxes, match_iou_matrix};
pub use stats::Summary;
