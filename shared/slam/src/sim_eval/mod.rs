//! End-to-end evaluation on a synthetic sequence: `nfslam-sim` renders a stereo sequence (cached
//! in a directory), `nfslam-vision`'s front-end extracts ORB stereo features from every pair,
//! the tracker runs on them, and `nfslam-eval` compares the trajectory with the ground truth.
//!
//! The run is deterministic: the sequence, the features and the tracker are.

pub mod cli;
pub mod disparity;

use std::path::{Path, PathBuf};

use nfslam_eval::{Trajectory, TrajectoryFormat, ate, kitti_odometry};
use nfslam_geometry::{Se3, StereoCamera};
use nfslam_kitti::OdometrySequence;
use nfslam_sim::output::{SimConfig, generate};
use nfslam_vision::frontend::{Frontend, FrontendConfig, StereoFeatures};
use serde::Serialize;

use crate::frame::{FrameObservation, Keypoint};
use crate::tracker::{Tracker, TrackerParams};

/// Errors of the end-to-end run.
#[derive(Debug, thiserror::Error)]
pub enum SimEvalError {
    /// The simulator failed.
    #[error("sim: {0}")]
    Sim(#[from] nfslam_sim::output::SimError),
    /// Reading the sequence failed.
    #[error("sequence: {0}")]
    Kitti(#[from] nfslam_kitti::KittiError),
    /// The front-end failed.
    #[error("front-end: {0}")]
    Vision(#[from] nfslam_vision::VisionError),
    /// Tracking failed.
    #[error("tracking: {0}")]
    Track(#[from] crate::tracker::TrackError),
    /// Evaluation failed.
    #[error("evaluation: {0}")]
    Eval(#[from] nfslam_eval::EvalError),
    /// A file could not be written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// Converts the front-end's output of one frame into the tracker's input.
pub fn observation_from_features(f: &StereoFeatures, stamp_ns: u64) -> FrameObservation {
    FrameObservation {
        frame_id: f.frame_id,
        stamp_ns,
        keypoints: f
            .features
            .iter()
            .map(|s| Keypoint {
                x: s.x,
                y: s.y,
                octave: s.octave,
                angle: s.angle,
                response: s.response,
                descriptor: s.descriptor,
                u_right: s.u_right,
                depth: s.depth,
                instance: s.instance,
            })
            .collect(),
    }
}

/// The sequence directory of a configuration inside `cache`: rendered once, reused while its
/// `summary.json` (written last by the simulator) exists.
pub fn ensure_sequence(
    preset: &str,
    frames: Option<usize>,
    seed: u64,
    cache: &Path,
    progress: impl FnMut(usize, usize),
) -> Result<PathBuf, SimEvalError> {
    let mut cfg = SimConfig::preset(preset, seed)?;
    if let Some(n) = frames {
        cfg.frames = n;
    }
    cfg.lidar = false;
    let dir = cache.join(format!("{preset}-{}-seed{seed}", cfg.frames));
    if !dir.join("summary.json").is_file() {
        generate(&cfg, &dir, progress)?;
    }
    Ok(dir)
}

/// Runs the front-end on every stereo pair of a KITTI-layout sequence.
pub fn extract_observations(
    seq: &OdometrySequence,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<FrameObservation>, SimEvalError> {
    let mut fe = Frontend::new(FrontendConfig::default(), seq.camera)?;
    let mut out = Vec::with_capacity(seq.len);
    for i in 0..seq.len {
        let (l, r) = seq.load_stereo(i)?;
        let f = fe.process(i as u64, &l, &r, &[])?;
        let stamp_ns = (seq.times[i] * 1e9).round() as u64;
        out.push(observation_from_features(&f, stamp_ns));
        progress(i + 1, seq.len);
    }
    Ok(out)
}

/// Accuracy of one tracker run against the ground truth.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    /// Whether loop closing was enabled.
    pub loop_closing: bool,
    /// Frames.
    pub frames: usize,
    /// Frames where tracking failed (not initialised or lost).
    pub lost_frames: usize,
    /// Keyframes in the final map.
    pub keyframes: usize,
    /// Map points in the final map.
    pub map_points: usize,
    /// Loops closed.
    pub loops_closed: usize,
    /// Relocalisations.
    pub relocalisations: usize,
    /// The tracker's counters (also triangulated and fused points).
    pub stats: crate::tracker::TrackerStats,
    /// Ground-truth path length, metres.
    pub path_length_m: f64,
    /// ATE RMSE after SE3 alignment, metres.
    pub ate_rmse_m: f64,
    /// ATE as a percentage of the path length.
    pub ate_percent_of_path: f64,
    /// Length of the estimated path against the ground truth's, minus one, percent (the
    /// scale error that accumulated: positive when the estimate is too long).
    pub length_error_percent: f64,
    /// Scale of the Sim3 alignment of the estimate onto the ground truth.
    pub sim3_scale: f64,
    /// KITTI t_rel, percent (None when the path is shorter than 100 m).
    pub t_rel_percent: Option<f64>,
    /// KITTI r_rel, degrees per 100 m.
    pub r_rel_deg_per_100m: Option<f64>,
    /// Median tracking time per frame, milliseconds (wall clock, for information only).
    pub tracking_median_ms: f64,
    /// 99th percentile of the tracking time per frame, milliseconds (frames are fed back to
    /// back, faster than a camera: a frame that must wait for local mapping counts the wait).
    pub tracking_p99_ms: f64,
    /// Frames after which local mapping is applied (0: synchronous, inside the keyframe's
    /// frame).
    pub mapping_delay: u64,
    /// Frames that created a keyframe (with a mapping delay of 0, local mapping and loop
    /// closing run in them).
    pub keyframe_frames: usize,
    /// Median time of the frames that created a keyframe, milliseconds (wall clock).
    pub keyframe_median_ms: f64,
    /// 90th percentile time of the frames that created a keyframe, milliseconds (wall clock).
    pub keyframe_p90_ms: f64,
    /// Estimated trajectory (`T_world_camera` per frame; a lost frame repeats the previous).
    #[serde(skip)]
    pub estimate: Vec<Se3>,
}

/// Runs the tracker over the observations and evaluates the final trajectory.
pub fn run_tracker(
    camera: StereoCamera,
    obs: &[FrameObservation],
    gt: &[Se3],
    loop_closing: bool,
    progress: impl FnMut(usize, usize),
) -> Result<RunReport, SimEvalError> {
    run_tracker_delayed(camera, obs, gt, loop_closing, None, progress)
}

/// [`run_tracker`] with a mapping delay (`None`: the default of [`TrackerParams`]).
pub fn run_tracker_delayed(
    camera: StereoCamera,
    obs: &[FrameObservation],
    gt: &[Se3],
    loop_closing: bool,
    mapping_delay: Option<u64>,
    progress: impl FnMut(usize, usize),
) -> Result<RunReport, SimEvalError> {
    let mut params = TrackerParams::new(camera);
    params.loop_closing = loop_closing;
    if let Some(d) = mapping_delay {
        params.mapping_delay = d;
    }
    run_tracker_with(params, obs, gt, progress)
}

/// [`run_tracker`] with explicit tracker settings.
pub fn run_tracker_with(
    params: TrackerParams,
    obs: &[FrameObservation],
    gt: &[Se3],
    mut progress: impl FnMut(usize, usize),
) -> Result<RunReport, SimEvalError> {
    let loop_closing = params.loop_closing;
    let mut tracker = Tracker::new(params);
    let mut lost = 0;
    let mut times = Vec::with_capacity(obs.len());
    let mut kf_times = Vec::new();
    for (i, o) in obs.iter().enumerate() {
        let t0 = std::time::Instant::now();
        let r = tracker.track(o)?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        times.push(ms);
        if r.keyframe.is_some() {
            kf_times.push(ms);
        }
        if r.pose_wc.is_none() {
            lost += 1;
        }
        progress(i + 1, obs.len());
    }
    // The last keyframe's local mapping may still be running.
    tracker.finish()?;
    // Final poses: frames relative to their (optimised) reference keyframes.
    let traj = tracker.trajectory();
    let mut estimate = Vec::with_capacity(obs.len());
    let mut it = traj.iter().peekable();
    for o in obs {
        while it.peek().is_some_and(|(f, _)| *f < o.frame_id) {
            it.next();
        }
        let p = match it.peek() {
            Some((f, p)) if *f == o.frame_id => *p,
            _ => estimate.last().copied().unwrap_or_else(Se3::identity),
        };
        estimate.push(p);
    }
    let n = estimate.len().min(gt.len());
    let a = ate(&estimate[..n], &gt[..n], false)?;
    let a_sim3 = ate(&estimate[..n], &gt[..n], true)?;
    let est_len = nfslam_eval::metrics::path_length(&estimate[..n]);
    let k = kitti_odometry(&estimate[..n], &gt[..n]).ok();
    times.sort_by(f64::total_cmp);
    kf_times.sort_by(f64::total_cmp);
    let pct = |v: &[f64], q: f64| {
        if v.is_empty() {
            0.0
        } else {
            v[((v.len() - 1) as f64 * q).round() as usize]
        }
    };
    Ok(RunReport {
        loop_closing,
        frames: obs.len(),
        lost_frames: lost,
        keyframes: tracker.map.keyframes.len(),
        map_points: tracker.map.points.len(),
        loops_closed: tracker.stats().loops_closed,
        relocalisations: tracker.stats().relocalisations,
        stats: tracker.stats(),
        path_length_m: a.path_length,
        ate_rmse_m: a.rmse,
        ate_percent_of_path: 100.0 * a.rmse / a.path_length.max(1e-12),
        length_error_percent: 100.0 * (est_len / a.path_length.max(1e-12) - 1.0),
        sim3_scale: a_sim3.scale,
        t_rel_percent: k.as_ref().map(|k| k.t_rel_percent),
        r_rel_deg_per_100m: k.as_ref().map(|k| k.r_rel_deg_per_100m),
        tracking_median_ms: times.get(times.len() / 2).copied().unwrap_or(0.0),
        tracking_p99_ms: pct(&times, 0.99),
        mapping_delay: tracker.params.mapping_delay,
        keyframe_frames: kf_times.len(),
        keyframe_median_ms: pct(&kf_times, 0.5),
        keyframe_p90_ms: pct(&kf_times, 0.9),
        estimate,
    })
}

/// Writes a trajectory in KITTI format.
pub fn write_trajectory(path: &Path, poses: &[Se3]) -> Result<(), SimEvalError> {
    Trajectory::from_poses(poses.to_vec()).write(path, TrajectoryFormat::Kitti)?;
    Ok(())
}

/// The cache's format tag; bumped when the front-end's output changes, so that stale caches are
/// re-extracted instead of read (02: zero-mean SAD in the stereo refinement, 24 December).
const CACHE_MAGIC: &[u8; 8] = b"NFSOBS03";

/// Writes observations to a binary cache file (little endian; a format tag first).
pub fn write_observations(path: &Path, obs: &[FrameObservation]) -> Result<(), SimEvalError> {
    let mut b = Vec::new();
    b.extend_from_slice(CACHE_MAGIC);
    b.extend_from_slice(&(obs.len() as u64).to_le_bytes());
    for o in obs {
        b.extend_from_slice(&o.frame_id.to_le_bytes());
        b.extend_from_slice(&o.stamp_ns.to_le_bytes());
        b.extend_from_slice(&(o.keypoints.len() as u64).to_le_bytes());
        for k in &o.keypoints {
            for v in [k.x, k.y, k.angle, k.response, k.u_right, k.depth] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.push(k.octave);
            b.extend_from_slice(&k.instance.to_le_bytes());
            b.extend_from_slice(&k.descriptor);
        }
    }
    std::fs::write(path, b).map_err(|source| SimEvalError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a file written by [`write_observations`]; a wrong tag or a truncated file is an error
/// naming the file.
pub fn read_observations(path: &Path) -> Result<Vec<FrameObservation>, SimEvalError> {
    let bad = |msg: &str| SimEvalError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, msg.to_string()),
    };
    let b = std::fs::read(path).map_err(|source| SimEvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if b.len() < 16 || &b[..8] != CACHE_MAGIC {
        return Err(bad("not an observation cache (bad tag)"));
    }
    let mut at = 8;
    let mut take = |n: usize| -> Result<&[u8], SimEvalError> {
        let s = b.get(at..at + n).ok_or_else(|| bad("truncated"))?;
        at += n;
        Ok(s)
    };
    let u64_ = |s: &[u8]| u64::from_le_bytes(s.try_into().unwrap());
    let n = u64_(take(8)?) as usize;
    let mut out = Vec::with_capacity(n.min(1 << 20));
    for _ in 0..n {
        let frame_id = u64_(take(8)?);
        let stamp_ns = u64_(take(8)?);
        let m = u64_(take(8)?) as usize;
        let mut keypoints = Vec::with_capacity(m.min(1 << 20));
        for _ in 0..m {
            let mut f = [0f32; 6];
            for v in f.iter_mut() {
                *v = f32::from_le_bytes(take(4)?.try_into().unwrap());
            }
            let octave = take(1)?[0];
            let instance = u32::from_le_bytes(take(4)?.try_into().unwrap());
            let descriptor: [u8; 32] = take(32)?.try_into().unwrap();
            keypoints.push(Keypoint {
                x: f[0],
                y: f[1],
                angle: f[2],
                response: f[3],
                u_right: f[4],
                depth: f[5],
                octave,
                instance,
                descriptor,
            });
        }
        out.push(FrameObservation {
            frame_id,
            stamp_ns,
            keypoints,
        });
    }
    Ok(out)
}

/// Observations of a sequence directory, extracted once and cached in `observations.bin`
/// next to the images.
pub fn cached_observations(
    dir: &Path,
    progress: impl FnMut(usize, usize),
) -> Result<(OdometrySequence, Vec<FrameObservation>), SimEvalError> {
    cached_observations_in(dir, &dir.join("observations.bin"), progress)
}

/// [`cached_observations`] with the cache in the file `cache` (for sequences that must not be
/// written to, such as shared real data).
pub fn cached_observations_in(
    dir: &Path,
    cache: &Path,
    progress: impl FnMut(usize, usize),
) -> Result<(OdometrySequence, Vec<FrameObservation>), SimEvalError> {
    let seq = OdometrySequence::open(dir)?;
    let cache = cache.to_path_buf();
    if cache.is_file()
        && let Ok(obs) = read_observations(&cache)
        && obs.len() == seq.len
    {
        return Ok((seq, obs));
    }
    let obs = extract_observations(&seq, progress)?;
    write_observations(&cache, &obs)?;
    Ok((seq, obs))
}
