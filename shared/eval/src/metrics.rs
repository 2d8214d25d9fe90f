//! ATE, RPE and the KITTI odometry metric.

use nalgebra::Vector3;
use nfslam_geometry::Se3;
use serde::Serialize;

use crate::align::{Alignment, umeyama};
use crate::io::EvalError;

/// Absolute trajectory error: statistics of `|gt_i - A(est_i)|` after alignment `A`.
#[derive(Clone, Debug, Serialize)]
pub struct AteStats {
    /// Whether the alignment estimated a scale (Sim3) or not (SE3).
    pub with_scale: bool,
    /// Estimated alignment scale (1 for SE3).
    pub scale: f64,
    /// Root mean square position error in metres.
    pub rmse: f64,
    /// Mean position error in metres.
    pub mean: f64,
    /// Median position error in metres.
    pub median: f64,
    /// Largest position error in metres.
    pub max: f64,
    /// Ground-truth path length in metres (sum of consecutive position distances).
    pub path_length: f64,
    /// Number of pose pairs.
    pub count: usize,
    /// The alignment itself (not serialised).
    #[serde(skip)]
    pub alignment: Option<Alignment>,
}

/// Median of `v` (sorted in place; mean of the two middle values for an even count; NaN when empty).
pub fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Path length of a trajectory: sum of distances between consecutive positions.
pub fn path_length(poses: &[Se3]) -> f64 {
    poses
        .windows(2)
        .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
        .sum()
}

/// ATE of `est` against `gt` (paired by index) after Umeyama alignment (Sim3 when `with_scale`).
pub fn ate(est: &[Se3], gt: &[Se3], with_scale: bool) -> Result<AteStats, EvalError> {
    let src: Vec<Vector3<f64>> = est.iter().map(|p| p.translation.vector).collect();
    let dst: Vec<Vector3<f64>> = gt.iter().map(|p| p.translation.vector).collect();
    let a = umeyama(&src, &dst, with_scale)?;
    let mut errs: Vec<f64> = src
        .iter()
        .zip(&dst)
        .map(|(s, d)| (d - a.apply_point(s)).norm())
        .collect();
    let n = errs.len() as f64;
    let rmse = (errs.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let mean = errs.iter().sum::<f64>() / n;
    let max = errs.iter().copied().fold(0.0, f64::max);
    let med = median(&mut errs);
    Ok(AteStats {
        with_scale,
        scale: a.scale,
        rmse,
        mean,
        median: med,
        max,
        path_length: path_length(gt),
        count: est.len(),
        alignment: Some(a),
    })
}

/// Relative pose error over a fixed frame offset (Sturm et al. 2012):
/// `E_i = (gt_i^-1 gt_{i+d})^-1 (est_i^-1 est_{i+d})`.
#[derive(Clone, Debug, Serialize)]
pub struct RpeStats {
    /// Frame offset `d`.
    pub delta: usize,
    /// RMSE of the translation of `E_i` in metres.
    pub trans_rmse: f64,
    /// Mean translation error in metres.
    pub trans_mean: f64,
    /// RMSE of the rotation angle of `E_i` in degrees.
    pub rot_rmse_deg: f64,
    /// Mean rotation angle in degrees.
    pub rot_mean_deg: f64,
    /// Number of pairs.
    pub count: usize,
}

/// RPE of `est` against `gt` (paired by index) over an offset of `delta` frames.
pub fn rpe(est: &[Se3], gt: &[Se3], delta: usize) -> Result<RpeStats, EvalError> {
    if est.len() != gt.len() {
        return Err(EvalError::Association(format!(
            "{} vs {} poses",
            est.len(),
            gt.len()
        )));
    }
    if delta == 0 || gt.len() <= delta {
        return Err(EvalError::NotEnough(format!(
            "RPE with offset {delta} needs more than {delta} poses, got {}",
            gt.len()
        )));
    }
    let (mut t2, mut t1, mut r2, mut r1) = (0.0, 0.0, 0.0, 0.0);
    let n = gt.len() - delta;
    for i in 0..n {
        let dg = gt[i].inverse() * gt[i + delta];
        let de = est[i].inverse() * est[i + delta];
        let e = dg.inverse() * de;
        let t = e.translation.vector.norm();
        let r = e.rotation.angle().to_degrees();
        t2 += t * t;
        t1 += t;
        r2 += r * r;
        r1 += r;
    }
    let nf = n as f64;
    Ok(RpeStats {
        delta,
        trans_rmse: (t2 / nf).sqrt(),
        trans_mean: t1 / nf,
        rot_rmse_deg: (r2 / nf).sqrt(),
        rot_mean_deg: r1 / nf,
        count: n,
    })
}

/// Sub-sequence lengths of the KITTI odometry benchmark, metres.
pub const KITTI_LENGTHS: [f64; 8] = [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0];
/// First-frame step of the KITTI odometry benchmark (every second at 10 Hz).
pub const KITTI_STEP: usize = 10;

/// One KITTI sub-sequence error, as `errors` in the devkit.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct KittiSegment {
    /// First frame.
    pub first_frame: usize,
    /// Segment length (one of [`KITTI_LENGTHS`]), metres.
    pub length: f64,
    /// Rotation error per metre, radians / metre.
    pub r_err: f64,
    /// Translation error per metre (a fraction).
    pub t_err: f64,
}

/// The KITTI odometry metric over a whole sequence.
#[derive(Clone, Debug, Serialize)]
pub struct KittiStats {
    /// Average translation error, percent (devkit `t_err * 100`).
    pub t_rel_percent: f64,
    /// Average rotation error, degrees per 100 m (devkit `r_err * 180/pi * 100`).
    pub r_rel_deg_per_100m: f64,
    /// Per-length averages: (length, t_rel %, r_rel deg/100 m, count).
    pub per_length: Vec<(f64, f64, f64, usize)>,
    /// Number of sub-sequences averaged.
    pub count: usize,
    /// All sub-sequence errors (not serialised).
    #[serde(skip)]
    pub segments: Vec<KittiSegment>,
}

/// Cumulative ground-truth distances (devkit `trajectoryDistances`).
pub fn trajectory_distances(poses: &[Se3]) -> Vec<f64> {
    let mut dist = Vec::with_capacity(poses.len());
    dist.push(0.0);
    for w in poses.windows(2) {
        let d = (w[0].translation.vector - w[1].translation.vector).norm();
        dist.push(dist.last().unwrap() + d);
    }
    dist
}

/// First frame whose distance exceeds `dist[first] + len` (devkit `lastFrameFromSegmentLength`).
fn last_frame_from_segment_length(dist: &[f64], first: usize, len: f64) -> Option<usize> {
    (first..dist.len()).find(|&i| dist[i] > dist[first] + len)
}

/// The KITTI odometry metric exactly as `evaluate_odometry.cpp` of the KITTI devkit computes it
/// (`calcSequenceErrors` then the plain average over all sub-sequences): for every first frame
/// in steps of 10 and every length in 100..800 m, the pose error
/// `E = (est_f^-1 est_l)^-1 (gt_f^-1 gt_l)` gives `t_err = |t(E)| / len` and
/// `r_err = acos(clamp((tr R(E) - 1) / 2)) / len`. The devkit computes in `float`; this uses
/// `f64`. Poses are paired by index.
pub fn kitti_odometry(est: &[Se3], gt: &[Se3]) -> Result<KittiStats, EvalError> {
    if est.len() != gt.len() {
        return Err(EvalError::Association(format!(
            "{} estimated vs {} ground-truth poses",
            est.len(),
            gt.len()
        )));
    }
    if gt.is_empty() {
        return Err(EvalError::NotEnough("empty trajectory".into()));
    }
    let dist = trajectory_distances(gt);
    let mut segments = Vec::new();
    for first in (0..gt.len()).step_by(KITTI_STEP) {
        for &len in &KITTI_LENGTHS {
            let Some(last) = last_frame_from_segment_length(&dist, first, len) else {
                continue;
            };
            let delta_gt = gt[first].inverse() * gt[last];
            let delta_est = est[first].inverse() * est[last];
            let e = delta_est.inverse() * delta_gt;
            let m = e.rotation.to_rotation_matrix();
            let d = 0.5 * (m[(0, 0)] + m[(1, 1)] + m[(2, 2)] - 1.0);
            let r_err = d.clamp(-1.0, 1.0).acos();
            let t_err = e.translation.vector.norm();
            segments.push(KittiSegment {
                first_frame: first,
                length: len,
                r_err: r_err / len,
                t_err: t_err / len,
            });
        }
    }
    if segments.is_empty() {
        return Err(EvalError::NotEnough(format!(
            "ground-truth path is {:.1} m long; the KITTI metric needs more than 100 m",
            dist.last().unwrap()
        )));
    }
    let n = segments.len() as f64;
    let t = segments.iter().map(|s| s.t_err).sum::<f64>() / n;
    let r = segments.iter().map(|s| s.r_err).sum::<f64>() / n;
    let per_length = KITTI_LENGTHS
        .iter()
        .filter_map(|&len| {
            let sel: Vec<_> = segments.iter().filter(|s| s.length == len).collect();
            (!sel.is_empty()).then(|| {
                let k = sel.len() as f64;
                (
                    len,
                    sel.iter().map(|s| s.t_err).sum::<f64>() / k * 100.0,
                    sel.iter().map(|s| s.r_err).sum::<f64>() / k * 100.0 * 180.0
                        / std::f64::consts::PI,
                    sel.len(),
                )
            })
        })
        .collect();
    Ok(KittiStats {
        t_rel_percent: t * 100.0,
        r_rel_deg_per_100m: r * 100.0 * 180.0 / std::f64::consts::PI,
        per_length,
        count: segments.len(),
        segments,
    })
}
