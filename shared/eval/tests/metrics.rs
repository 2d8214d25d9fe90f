//! Trajectory metrics against errors known in closed form, on real KITTI ground truth and on
//! synthetic straight paths.

use std::f64::consts::PI;
use std::path::Path;

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use nfslam_eval::metrics::KITTI_LENGTHS;
use nfslam_eval::{Trajectory, ate, kitti_odometry, rpe};
use nfslam_geometry::Se3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn kitti(seq: &str) -> Vec<Se3> {
    let p = format!(
        "{}/../../../shared/realdata/kitti-poses/{seq}.txt",
        env!("CARGO_MANIFEST_DIR")
    );
    Trajectory::read(Path::new(&p)).unwrap().poses
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller.
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

/// A straight path along +z with `n` steps of `h` metres and camera rotations `rot(d)`.
fn straight(n: usize, h: f64, rot: impl Fn(f64) -> UnitQuaternion<f64>) -> Vec<Se3> {
    (0..n)
        .map(|i| {
            let d = i as f64 * h;
            Se3::from_parts(Translation3::new(0.0, 0.0, d), rot(d))
        })
        .collect()
}

/// Devkit segment end on a straight path of step `h`: first index with distance > len, so the
/// segment spans `h * (floor(len / h) + 1)` metres (for len / h not an integer).
fn expected_straight_ratio(n: usize, h: f64) -> f64 {
    let mut sum = 0.0;
    let mut count = 0;
    for first in (0..n).step_by(10) {
        for len in KITTI_LENGTHS {
            let k = (len / h).floor() as usize + 1;
            if first + k < n {
                sum += h * k as f64 / len;
                count += 1;
            }
        }
    }
    sum / count as f64
}

#[test]
fn scale_error_on_straight_path_is_closed_form() {
    let (n, h, s) = (1500, 0.9, 1.02);
    let gt = straight(n, h, |_| UnitQuaternion::identity());
    let est: Vec<Se3> = gt
        .iter()
        .map(|p| Se3::from_parts((p.translation.vector * s).into(), p.rotation))
        .collect();
    let k = kitti_odometry(&est, &gt).unwrap();
    let expected = (s - 1.0) * 100.0 * expected_straight_ratio(n, h);
    assert!(
        (k.t_rel_percent - expected).abs() < 1e-9,
        "{} vs {expected}",
        k.t_rel_percent
    );
    assert!(k.r_rel_deg_per_100m.abs() < 1e-9);
}

#[test]
fn rotation_drift_per_metre_is_closed_form() {
    // Rotation about the direction of travel at w rad/m: E = Rz(-w * span), t(E) = 0.
    let (n, h, w) = (1500, 0.9, 1e-4);
    let gt = straight(n, h, |_| UnitQuaternion::identity());
    let est = straight(n, h, |d| {
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), w * d)
    });
    let k = kitti_odometry(&est, &gt).unwrap();
    let expected = w * 180.0 / PI * 100.0 * expected_straight_ratio(n, h);
    assert!(
        (k.r_rel_deg_per_100m - expected).abs() < 1e-9,
        "{} vs {expected}",
        k.r_rel_deg_per_100m
    );
    assert!(k.t_rel_percent.abs() < 1e-9);
}

#[test]
fn rigid_transform_of_kitti_sequences_gives_zero_error() {
    let w = Se3::from_parts(
        Translation3::new(120.0, -3.0, 55.0),
        UnitQuaternion::from_euler_angles(0.1, 1.3, -0.4),
    );
    for seq in ["00", "04", "07"] {
        let gt = kitti(seq);
        let est: Vec<Se3> = gt.iter().map(|p| w * p).collect();
        let k = kitti_odometry(&est, &gt).unwrap();
        assert!(
            k.t_rel_percent < 1e-8 && k.r_rel_deg_per_100m < 1e-6,
            "{seq}: t_rel {} r_rel {}",
            k.t_rel_percent,
            k.r_rel_deg_per_100m
        );
        let a = ate(&est, &gt, false).unwrap();
        // 04 is an almost straight line, which leaves the roll about it ill-conditioned.
        assert!(a.rmse < 1e-6, "{seq}: ATE {}", a.rmse);
        let r = rpe(&est, &gt, 1).unwrap();
        assert!(r.trans_rmse < 1e-9 && r.rot_rmse_deg < 1e-5);
    }
}

#[test]
fn scale_error_on_kitti_matches_chord_over_length() {
    // est = [R_i | s t_i]: E = [I | (1 - s) R_f^T (t_l - t_f)], so t_err = |s-1| chord / len.
    let s = 0.97;
    for seq in ["00", "05"] {
        let gt = kitti(seq);
        let est: Vec<Se3> = gt
            .iter()
            .map(|p| Se3::from_parts((p.translation.vector * s).into(), p.rotation))
            .collect();
        let k = kitti_odometry(&est, &gt).unwrap();
        let chord_ratio: f64 = k
            .segments
            .iter()
            .map(|seg| {
                // Independent recomputation of the segment end from the path itself.
                let f = seg.first_frame;
                let mut d = 0.0;
                let mut l = f;
                while d <= seg.length {
                    d += (gt[l + 1].translation.vector - gt[l].translation.vector).norm();
                    l += 1;
                }
                (gt[l].translation.vector - gt[f].translation.vector).norm() / seg.length
            })
            .sum::<f64>()
            / k.count as f64;
        let expected = (1.0 - s) * 100.0 * chord_ratio;
        assert!((k.t_rel_percent - expected).abs() < 1e-9, "{seq}");
        // chord <= path length, so t_rel <= |s - 1|; city blocks (00) bring it well below.
        assert!(
            k.t_rel_percent <= 3.0 + 1e-9 && k.t_rel_percent > 1.0,
            "{seq}: {}",
            k.t_rel_percent
        );
        assert!(k.r_rel_deg_per_100m < 1e-6);
        // Sim3 alignment removes a pure scale error, SE3 alignment does not.
        assert!(ate(&est, &gt, true).unwrap().rmse < 1e-8);
        let a = ate(&est, &gt, true).unwrap();
        assert!((a.scale - 1.0 / s).abs() < 1e-9);
        assert!(ate(&est, &gt, false).unwrap().rmse > 1.0);
    }
}

#[test]
fn position_noise_gives_expected_ate_and_rpe() {
    let sigma = 0.05;
    let gt = kitti("00");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let est: Vec<Se3> = gt
        .iter()
        .map(|p| {
            let n = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * sigma;
            Se3::from_parts((p.translation.vector + n).into(), p.rotation)
        })
        .collect();
    let n = gt.len() as f64;
    // E|e|^2 = 3 sigma^2, less the 6 degrees of freedom the alignment absorbs.
    let expected = sigma * (3.0 * (1.0 - 2.0 / n)).sqrt();
    let a = ate(&est, &gt, false).unwrap();
    assert!(
        (a.rmse / expected - 1.0).abs() < 0.03,
        "{} vs {expected}",
        a.rmse
    );
    // RPE over one frame: t(E) = R^T (n_i - n_{i+1}), E|.|^2 = 6 sigma^2.
    let r = rpe(&est, &gt, 1).unwrap();
    let expected = sigma * 6f64.sqrt();
    assert!(
        (r.trans_rmse / expected - 1.0).abs() < 0.03,
        "{} vs {expected}",
        r.trans_rmse
    );
    assert!(r.rot_rmse_deg < 1e-5);
}

#[test]
fn short_paths_and_mismatches_are_errors() {
    let gt = straight(50, 1.0, |_| UnitQuaternion::identity());
    assert!(kitti_odometry(&gt, &gt).is_err());
    assert!(kitti_odometry(&gt[..10], &gt).is_err());
    assert!(rpe(&gt, &gt, 60).is_err());
}
