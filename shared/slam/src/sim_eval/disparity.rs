//! Stereo disparity accuracy against the synthetic world's ground truth (`nfslam eval
//! disparity`): the front-end's matched keypoints are compared with the disparity `bf / z` of
//! the rendered left depth, binned by the true disparity (1-3, 3-10, 10-30, over 30 px:
//! roughly 130-390 m, 39-130 m, 13-39 m and under 13 m with the KITTI camera).
//!
//! Ground truth at a keypoint: a plane is fitted in disparity space, `d(u, v) = a + b u + c v`,
//! to the true disparities of the level-0 pixels under the matcher's SAD window (11 x 11
//! pixels at the keypoint's octave); a plane in the world is exactly such a plane, so the fit
//! gives the true disparity at the keypoint's sub-pixel position even on slanted surfaces
//! (road, façades seen at an angle). Keypoints whose window is not one plane (residual above
//! 0.02 px: a depth edge, a corner, sky) have no single true disparity and are left out,
//! counted as `not_planar`.
//!
//! Per bin: count, signed bias (mean and median of `d_est - d_true` over matches within 1 px;
//! the rest are counted as mismatches) and spread (standard deviation and 1.4826 x MAD).

use std::path::Path;

use nfslam_eval::metrics::median;
use nfslam_geometry::{Se3, StereoCamera};
use nfslam_sim::output::SimConfig;
use nfslam_sim::render::{RenderConfig, render_stereo};
use nfslam_sim::world::{WorldConfig, build};
use nfslam_vision::frontend::{Frontend, FrontendConfig, StereoFeatures};
use serde::Serialize;

use super::SimEvalError;

/// Bin edges (true disparity, pixels): `[1, 3), [3, 10), [10, 30), [30, inf)`.
pub const BINS: [(f64, f64); 4] = [(1.0, 3.0), (3.0, 10.0), (10.0, 30.0), (30.0, f64::INFINITY)];

/// Matches farther than this from the true disparity are mismatches (counted, not in the bias).
pub const INLIER_PX: f64 = 1.0;

/// Largest plane-fit residual (px) for a keypoint to have a true disparity.
pub const PLANAR_PX: f64 = 0.02;

/// Statistics of one disparity bin.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BinStats {
    /// Lower edge of the true disparity, pixels.
    pub from_px: f64,
    /// Upper edge (infinite for the last bin).
    pub to_px: f64,
    /// Matches with a true disparity in the bin.
    pub matches: usize,
    /// Of them, within [`INLIER_PX`] of the truth.
    pub inliers: usize,
    /// Mean signed error of the inliers, `d_est - d_true`, pixels.
    pub bias_mean_px: f64,
    /// Median signed error of the inliers, pixels.
    pub bias_median_px: f64,
    /// Standard deviation of the inliers' error, pixels.
    pub std_px: f64,
    /// 1.4826 x median absolute deviation of the inliers' error, pixels.
    pub mad_px: f64,
    /// Mean relative depth error of the inliers, `z_est / z_true - 1`, percent.
    pub depth_bias_percent: f64,
}

/// One matched keypoint with a true disparity.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Sample {
    /// Frame.
    pub frame: u64,
    /// Keypoint column / row (level 0) and octave.
    pub x: f32,
    /// Row.
    pub y: f32,
    /// Octave.
    pub octave: u8,
    /// Estimated disparity, pixels.
    pub d_est: f64,
    /// True disparity, pixels.
    pub d_true: f64,
}

/// The whole measurement.
#[derive(Clone, Debug, Default, Serialize)]
pub struct DisparityReport {
    /// Frames measured.
    pub frames: usize,
    /// Stereo matches seen.
    pub matches: usize,
    /// Matches without a single true disparity (depth edge, sky) under their window.
    pub not_planar: usize,
    /// Matches with a true disparity below the first bin (farther than ~390 m, sky).
    pub below_bins: usize,
    /// Per bin.
    pub bins: Vec<BinStats>,
    /// Every sample (for plots; not serialised).
    #[serde(skip)]
    pub samples: Vec<Sample>,
}

/// The true disparity at `(x, y)` from a plane fitted to the true disparities of the window,
/// or `None` when the window is not planar (or leaves the image, or sees the sky).
pub fn true_disparity(
    depth: &[f32],
    width: usize,
    height: usize,
    bf: f64,
    x: f64,
    y: f64,
    half: i64,
) -> Option<f64> {
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    if cx - half < 0 || cy - half < 0 || cx + half >= width as i64 || cy + half >= height as i64 {
        return None;
    }
    // Least squares on (1, du, dv) with du, dv relative to the centre pixel.
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = nalgebra::Vector3::<f64>::zeros();
    let mut pts = Vec::with_capacity(((2 * half + 1) * (2 * half + 1)) as usize);
    for dv in -half..=half {
        for du in -half..=half {
            let z = depth[(cy + dv) as usize * width + (cx + du) as usize] as f64;
            if !z.is_finite() || z <= 0.0 {
                return None;
            }
            let d = bf / z;
            let a = nalgebra::Vector3::new(1.0, du as f64, dv as f64);
            ata += a * a.transpose();
            atb += a * d;
            pts.push((du as f64, dv as f64, d));
        }
    }
    let p = ata.cholesky()?.solve(&atb);
    let worst = pts
        .iter()
        .map(|&(u, v, d)| (p[0] + p[1] * u + p[2] * v - d).abs())
        .fold(0.0, f64::max);
    (worst <= PLANAR_PX).then(|| p[0] + p[1] * (x - cx as f64) + p[2] * (y - cy as f64))
}

/// Adds the matched keypoints of one frame to `samples` (with a true disparity) and counts
/// the others in `report`.
pub fn measure_frame(
    features: &StereoFeatures,
    depth: &[f32],
    cam: &StereoCamera,
    report: &mut DisparityReport,
) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let bf = cam.bf();
    for f in &features.features {
        if f.depth <= 0.0 {
            continue;
        }
        report.matches += 1;
        let scale = 1.2f64.powi(f.octave as i32);
        let half = (5.0 * scale).ceil() as i64;
        // Where the matcher's patch is centred in the level-0 image: level pixel i covers
        // level-0 `(i + 0.5) s - 0.5` (the pyramid's resize), the keypoint reports `i s`.
        let off = 0.5 * (scale - 1.0);
        let (x, y) = (f.x as f64 + off, f.y as f64 + off);
        let Some(d_true) = true_disparity(depth, w, h, bf, x, y, half) else {
            report.not_planar += 1;
            continue;
        };
        report.samples.push(Sample {
            frame: features.frame_id,
            x: f.x,
            y: f.y,
            octave: f.octave,
            d_est: (f.x - f.u_right) as f64,
            d_true,
        });
    }
}

/// Computes the per-bin statistics of the samples.
pub fn finish(report: &mut DisparityReport) {
    report.below_bins = report
        .samples
        .iter()
        .filter(|s| s.d_true < BINS[0].0)
        .count();
    report.bins = BINS
        .iter()
        .map(|&(lo, hi)| {
            let sel: Vec<&Sample> = report
                .samples
                .iter()
                .filter(|s| s.d_true >= lo && s.d_true < hi)
                .collect();
            let mut err: Vec<f64> = sel
                .iter()
                .map(|s| s.d_est - s.d_true)
                .filter(|e| e.abs() <= INLIER_PX)
                .collect();
            let depth: Vec<f64> = sel
                .iter()
                .filter(|s| (s.d_est - s.d_true).abs() <= INLIER_PX)
                .map(|s| s.d_true / s.d_est - 1.0)
                .collect();
            let n = err.len().max(1) as f64;
            let mean = err.iter().sum::<f64>() / n;
            let std = (err.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
            let med = median(&mut err);
            let mut dev: Vec<f64> = err.iter().map(|e| (e - med).abs()).collect();
            BinStats {
                from_px: lo,
                to_px: hi,
                matches: sel.len(),
                inliers: err.len(),
                bias_mean_px: mean,
                bias_median_px: med,
                std_px: std,
                mad_px: 1.4826 * median(&mut dev),
                depth_bias_percent: 100.0 * depth.iter().sum::<f64>() / depth.len().max(1) as f64,
            }
        })
        .collect();
}

/// Renders `frames` frames of a sim preset (every `step`-th frame of its trajectory, no files
/// written), runs the front-end on each and measures the disparities.
pub fn measure_preset(
    preset: &str,
    seed: u64,
    frames: usize,
    step: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<DisparityReport, SimEvalError> {
    let mut cfg = SimConfig::preset(preset, seed)?;
    cfg.frames = cfg.frames.max(frames * step.max(1));
    let traj = cfg.trajectory()?;
    let world = build(
        &traj.path,
        &WorldConfig {
            seed: cfg.seed,
            car_resolution: cfg.car_resolution,
            layout: cfg.world_layout(),
            ..Default::default()
        },
    );
    let rcfg = RenderConfig {
        noise: cfg.noise,
        seed: cfg.seed,
        ..Default::default()
    };
    let mut fe = Frontend::new(FrontendConfig::default(), cfg.camera)?;
    let mut report = DisparityReport::default();
    let poses: Vec<&Se3> = traj
        .poses
        .iter()
        .step_by(step.max(1))
        .take(frames)
        .collect();
    for (i, pose) in poses.iter().enumerate() {
        let frame = (i * step.max(1)) as u64;
        let (l, r) = render_stereo(&world, &cfg.camera, pose, &rcfg, frame);
        let f = fe.process(frame, &l.image, &r.image, &[])?;
        measure_frame(&f, &l.depth, &cfg.camera, &mut report);
        progress(i + 1, poses.len());
    }
    report.frames = poses.len();
    finish(&mut report);
    Ok(report)
}

/// Writes the samples as CSV (`frame,x,y,octave,d_est,d_true`) for external plots.
pub fn write_samples(path: &Path, report: &DisparityReport) -> Result<(), SimEvalError> {
    use std::fmt::Write as _;
    let mut s = String::from("frame,x,y,octave,d_est,d_true\n");
    for p in &report.samples {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{}",
            p.frame, p.x, p.y, p.octave, p.d_est, p.d_true
        );
    }
    std::fs::write(path, s).map_err(|source| SimEvalError::Io {
        path: path.to_path_buf(),
        source,
    })
}
