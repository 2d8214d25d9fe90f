//! Front-end vision of NF-SLAM (paper, section III-C): ORB-SLAM2-faithful ORB features, semantic
//! ROI densification on vehicles, rectified stereo matching, and detection/mask ingest.
//!
//! Architecture invariant: a pure, deterministic library. No IPC, no iceoryx2, no wall clock in
//! results; the `services/frontend` process wires it to the bus. The same inputs give the same
//! output bytes for any thread count ([`Frontend`] on two threads pulls one fixed task list
//! through a shared counter: both pyramids, one task per (image, pyramid level) with all of
//! that level's work, the assembly of each image's keypoints, then chunks of stereo matching;
//! every task is a pure function of its inputs and its result is read back in task order).
//!
//! # Pipeline per stereo frame ([`Frontend::process`])
//! 1. ORB on each image ([`OrbExtractor`], ORB-SLAM2's `ORBextractor` with KITTI settings:
//!    2000 features, scale 1.2, 8 levels, FAST 20/7).
//! 2. ROI densification ([`OrbExtractor::detect_rois`]): for every detection of a vehicle class
//!    with score >= `min_score`, FAST again inside the box with much lower thresholds (7/3 by
//!    default), in smaller cells, with a budget proportional to the box area spread over the box
//!    by the quadtree, skipping corners that duplicate keypoints already found (same level,
//!    within `roi_duplicate_radius`). Done in both images: the left ROI is the box, the right ROI
//!    the box extended to the left by `right_roi_extension` (0.5) times its width, because the
//!    detector only sees the left image and a vehicle's disparity `bf / Z` is below half its box
//!    width `f W / Z` whenever its visible width `W` exceeds twice the baseline (0.54 m on KITTI).
//! 3. Stereo matching ([`compute_stereo_matches`], ORB-SLAM2's `Frame::ComputeStereoMatches`).
//!    The right image is extracted with `right_features_factor` (default 2) times the feature
//!    budget: its keypoints are only match candidates, and since each image's quadtree picks its
//!    own corners, plain ORB-SLAM2 (factor 1) finds a counterpart for only about half of the left
//!    keypoints (844 of 2003 on the KITTI test pair; 1047 with factor 2, 1556 with factor 2 and
//!    densification). The left keypoints, which are what SLAM uses, are unchanged.
//! 4. Instance tagging: a left keypoint inside a detection's mask (or box, without mask) gets
//!    1 + the detection's index in the frame's list (`StereoFeature::instance`, the
//!    FrameFeatures v2 `Keypoint.instance`); with overlaps the smallest box wins. Detections
//!    below `min_score` or with invalid fields tag nothing.
//!
//! # Contract for an external detector process
//! Any process (any language with an iceoryx2 binding: Rust, C, C++, Python) may act as the
//! detector. It subscribes to the `StereoFrame` topic (or reads the same images elsewhere) and
//! publishes one `Detections` message per stereo frame it handles:
//! - `frame_id`: the `frame_id` of the `StereoFrame` whose **left** image it ran on. This is the
//!   only key used to match; capture stamps are informational.
//! - one entry per object: `class_id` (1 car, 2 pedestrian: KITTI-MOTS numbering), `score` in
//!   `[0, 1]`, `bbox = [x_min, y_min, x_max, y_max]` in left-image pixels (pixel centres at
//!   integer coordinates, inclusive), optional `mask` as [`RleMask`] runs (row-major, starting
//!   with a 0-run, over the full image, summing to `width * height`), and `track_id` >= 1
//!   (stable across frames if the detector tracks, otherwise unique within the frame; 0 means
//!   "no id"; tagging is by index, so an instance without id still tags keypoints).
//! - a message with zero objects means "looked, found nothing" and is different from no message.
//! - messages should be published in frame order; a message for a frame that was already
//!   processed is dropped and counted as late ([`DetectionQueue::late`]).
//!
//! What the front-end does when detections are missing or late (it never blocks forever): each
//! stereo frame waits for its detections at most `max_wait_frames` newer stereo frames
//! ([`DetectionQueue`], deterministic, so a replay takes the same decisions from the recorded
//! order of inputs) and at most a wall-clock bound in milliseconds set by the service (the
//! service records the decision it took, so replay reproduces it). Then it proceeds with
//! [`Frontend::process_without_detections`]: plain ORB-SLAM2 extraction without densification,
//! no instance tags, `FrameStats::detections_missing = true`, and the counter
//! `FrontendCounters::frames_without_detections` incremented. With no detector configured at
//! all, the wait bound is 0 and every frame goes this way.
//!
//! # Reproducing ORB-SLAM2 exactly
//! `FrontendConfig { densify: false, right_features_factor: 1.0, .. }` with `OrbConfig::kitti()`
//! is ORB-SLAM2's stereo front-end (up to the documented deterministic differences below).
//!
//! # Measured on the KITTI test pair (`realdata/kitti-stereo-pair`, `cars.json` boxes)
//! Tests in `tests/realdata.rs` and `scripts/check_frontend.py` (OpenCV) check: >= 1500 stereo
//! matches (1556), disparities against an independent ZNCC block matcher (median 0.37 px, 87%
//! within 1 px) and OpenCV SGBM (median 0.43 px, 95% within 3 px), descriptors equal to OpenCV's
//! ORB on the same keypoints (0.6 of 256 bits on average: the pattern table is right), and the
//! densification gain on the 4 cars: keypoints 220 -> 1030, stereo matches 143 -> 695, points
//! closer than 40 baselines 79 -> 471.
//!
//! # Conventions
//! - Keypoint coordinates are level-0 pixels (pixel centres at integers), `angle` in degrees
//!   `[0, 360)` (OpenCV's `fastAtan2`), `size = (int)(31 * scale)`, `response` = FAST score.
//! - `u_right` and `depth` are -1 for keypoints without a stereo match; depth is `bf / d` in
//!   metres.
//! - Differences from ORB-SLAM2, all deterministic: see [`octree`] (tie order, tall regions),
//!   [`stereo`] (window bounds instead of reading the padded border), [`pyramid`] (fixed-point
//!   resize and blur close to, but not guaranteed bit-identical with, OpenCV's).

// Image kernels index several arrays with one loop variable; iterators would obscure them.
#![allow(clippy::needless_range_loop)]

pub mod bench;
pub mod cli;
pub mod detection;
pub mod fast;
pub mod frontend;
pub mod io;
pub mod octree;
pub mod orb;
pub mod pattern;
pub mod pyramid;
pub mod rle;
pub mod stereo;

pub use detection::{
    CLASS_CAR, CLASS_PEDESTRIAN, Detection, DetectionLookup, DetectionQueue, read_box_json,
    read_mots_png, read_mots_txt,
};
pub use frontend::{
    FrameStats, Frontend, FrontendConfig, FrontendCounters, ScheduleProfile, StereoFeature,
    StereoFeatures,
};
pub use orb::{Descriptor, KeyPoint, OrbConfig, OrbExtractor, OrbFeatures, Roi, hamming};
pub use pyramid::Pyramid;
pub use rle::{MaskError, RleMask};
pub use stereo::{
    StereoMatches, StereoStats, compute_stereo_matches, compute_stereo_matches_threads,
};

/// Errors of this crate; file errors name the file.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A PNG could not be decoded or has the wrong format.
    #[error("{path}: {msg}")]
    Png {
        /// The file.
        path: String,
        /// What is wrong.
        msg: String,
    },
    /// A text or JSON file is malformed.
    #[error("{path}: line {line}: {msg}")]
    Parse {
        /// The file (empty when parsing a string).
        path: String,
        /// 1-based line (0 when unknown).
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A mask is inconsistent.
    #[error("mask: {0}")]
    Mask(String),
    /// Invalid settings.
    #[error("config: {0}")]
    Config(String),
    /// Invalid input images.
    #[error("input: {0}")]
    Input(String),
}

impl VisionError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.display().to_string(),
            source,
        }
    }

    /// Attaches a file name to an error that was produced without one.
    pub(crate) fn in_file(self, path: &std::path::Path) -> Self {
        let p = path.display().to_string();
        match self {
            Self::Parse { line, msg, .. } => Self::Parse { path: p, line, msg },
            Self::Mask(msg) => Self::Parse {
                path: p,
                line: 0,
                msg,
            },
            other => other,
        }
    }
}
