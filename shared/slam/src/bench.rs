//! Benchmarks behind `nfslam bench slam`: per-frame tracking time and local BA time on the
//! synthetic street (2000 features per frame, 10 local keyframes), plus the accuracy of the same
//! run against its ground truth.
//!
//! Timing uses the wall clock here only, never inside the algorithms.

use std::time::Instant;

use nfslam_geometry::{Se3, StereoCamera};
use serde::Serialize;

use crate::ba::bundle_adjust;
use crate::synthetic::{ObservationNoise, observe, street_world};
use crate::tracker::{LocalProblem, Tracker, TrackerParams, TrackingState};

/// Benchmark settings.
#[derive(Clone, Debug)]
pub struct BenchConfig {
    /// Ground-truth trajectory (`T_world_camera`), e.g. a KITTI pose file.
    pub trajectory: Vec<Se3>,
    /// World points per metre of path.
    pub points_per_metre: usize,
    /// Seed of world and observations.
    pub seed: u64,
    /// Local BA repetitions.
    pub ba_repeats: usize,
    /// Frames after which local mapping is applied (0: synchronous).
    pub mapping_delay: u64,
    /// Frames per second fed to the tracker (a camera's rate; 0: back to back). With local
    /// mapping on its thread the rate matters: the thread has `mapping_delay` frame periods.
    pub rate_hz: f64,
}

/// Timing statistics in milliseconds.
#[derive(Clone, Debug, Serialize)]
pub struct Timing {
    /// Median.
    pub median_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest.
    pub max_ms: f64,
    /// Samples.
    pub count: usize,
}

impl Timing {
    fn of(mut v: Vec<f64>) -> Self {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let at = |q: f64| {
            if n == 0 {
                f64::NAN
            } else {
                v[((n - 1) as f64 * q).round() as usize]
            }
        };
        Self {
            median_ms: at(0.5),
            p90_ms: at(0.9),
            p99_ms: at(0.99),
            max_ms: at(1.0),
            count: n,
        }
    }
}

/// What the benchmark measured.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// Frames fed.
    pub frames: usize,
    /// Frames lost.
    pub lost: usize,
    /// Mean keypoints per frame.
    pub mean_features: f64,
    /// Keyframes in the final map.
    pub keyframes: usize,
    /// Map points in the final map.
    pub map_points: usize,
    /// `Tracker::track` on frames that made no keyframe.
    pub tracking: Timing,
    /// `Tracker::track` on keyframe frames (includes local mapping when it is synchronous).
    pub tracking_with_local_mapping: Timing,
    /// `Tracker::track` on every frame after the first (keyframe frames and frames that
    /// take a local-mapping result, waiting for it if needed, included).
    pub tracking_all: Timing,
    /// Frames after which local mapping was applied.
    pub mapping_delay: u64,
    /// Frames per second fed (0: back to back).
    pub rate_hz: f64,
    /// Local BA (build + 5 + 10 LM iterations) over the last keyframe and its 9 best covisible.
    pub local_ba: Timing,
    /// Local BA problem size: (free + fixed poses, points, observations).
    pub local_ba_size: (usize, usize, usize),
    /// Local BA on a synthetic problem of realistic size (10 keyframes, at most 2000
    /// observations each, 8000 candidate points).
    pub local_ba_synthetic: Timing,
    /// Its size: (poses, points, observations).
    pub local_ba_synthetic_size: (usize, usize, usize),
    /// Estimated poses `T_world_camera` (last good pose repeated when lost).
    #[serde(skip)]
    pub estimate: Vec<Se3>,
}

/// Runs the benchmark.
pub fn run(cfg: &BenchConfig, mut progress: impl FnMut(usize, usize)) -> BenchReport {
    let cam = StereoCamera::kitti_00();
    let world = street_world(&cfg.trajectory, cfg.points_per_metre, cfg.seed);
    let noise = ObservationNoise::default();
    let mut params = TrackerParams::new(cam);
    params.mapping_delay = cfg.mapping_delay;
    let mut tracker = Tracker::new(params);
    let (mut t_plain, mut t_kf, mut t_all) = (Vec::new(), Vec::new(), Vec::new());
    let start = Instant::now();
    let mut estimate = Vec::with_capacity(cfg.trajectory.len());
    let mut lost = 0;
    let mut features = 0usize;
    for (i, pose) in cfg.trajectory.iter().enumerate() {
        let obs = observe(&world, &cam, pose, i as u64, &noise, cfg.seed + 1);
        features += obs.keypoints.len();
        if cfg.rate_hz > 0.0 {
            // Frame i arrives at i / rate, as from a camera.
            let due = start + std::time::Duration::from_secs_f64(i as f64 / cfg.rate_hz);
            if let Some(d) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
        let t0 = Instant::now();
        let r = tracker.track(&obs);
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let r = match r {
            Ok(r) => r,
            Err(_) => {
                lost += 1;
                estimate.push(*estimate.last().unwrap_or(&Se3::identity()));
                continue;
            }
        };
        if i > 0 {
            t_all.push(ms);
            if r.keyframe.is_some() {
                t_kf.push(ms);
            } else {
                t_plain.push(ms);
            }
        }
        match r.pose_wc {
            Some(p) if r.state == TrackingState::Ok => estimate.push(p),
            _ => {
                lost += 1;
                estimate.push(*estimate.last().unwrap_or(&Se3::identity()));
            }
        }
        progress(i + 1, cfg.trajectory.len());
    }
    let _ = tracker.finish();
    // Local BA on the final map, repeated on fresh copies.
    let last = *tracker.map.keyframes.keys().next_back().unwrap_or(&0);
    let mut t_ba = Vec::new();
    let mut size = (0, 0, 0);
    if let Some(k) = tracker.map.keyframes.get(&last) {
        let mut local = vec![last];
        local.extend(k.best_covisibles(9));
        local.sort_unstable();
        for _ in 0..cfg.ba_repeats.max(1) {
            let t0 = Instant::now();
            let mut p = LocalProblem::build(&tracker.map, &local, &tracker.pyramid, &cam);
            let _ = bundle_adjust(&mut p.graph, (5, 10));
            t_ba.push(t0.elapsed().as_secs_f64() * 1e3);
            size = (p.pose_ids.len(), p.point_ids.len(), p.factor_obs.len());
        }
    }
    let mut t_syn = Vec::new();
    let mut syn_size = (0, 0, 0);
    for r in 0..cfg.ba_repeats.max(1) {
        let (_, mut g) = crate::synthetic::ba_problem(10, 8000, 2000, cfg.seed + r as u64);
        syn_size = (g.values.poses.len(), g.values.points.len(), g.factors.len());
        let t0 = Instant::now();
        let _ = bundle_adjust(&mut g, (5, 10));
        t_syn.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    BenchReport {
        local_ba_synthetic: Timing::of(t_syn),
        local_ba_synthetic_size: syn_size,
        frames: cfg.trajectory.len(),
        lost,
        mean_features: features as f64 / cfg.trajectory.len().max(1) as f64,
        keyframes: tracker.map.keyframes.len(),
        map_points: tracker.map.points.len(),
        tracking: Timing::of(t_plain),
        tracking_with_local_mapping: Timing::of(t_kf),
        tracking_all: Timing::of(t_all),
        mapping_delay: cfg.mapping_delay,
        rate_hz: cfg.rate_hz,
        local_ba: Timing::of(t_ba),
        local_ba_size: size,
        estimate,
    }
}
