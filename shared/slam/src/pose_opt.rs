//! Pose-only optimisation (ORB-SLAM2 `Optimizer::PoseOptimization`): the camera pose is refined
//! against fixed map points in 4 rounds of 10 Gauss-Newton iterations; after each round every
//! observation is re-classified as inlier or outlier by the chi-square gate (7.815 stereo, 5.991
//! mono), outliers are left out of the next round, and the Huber kernel is dropped for the last
//! two rounds.

use nalgebra::{Matrix6, Vector3, Vector6};
use nfslam_geometry::lie::se3_left_update;
use nfslam_geometry::{
    CHI2_MONO_95, CHI2_STEREO_95, Se3, StereoCamera, StereoObservation, stereo_residual,
};

use crate::graph::Robust;

/// `(chi2, residual, jacobian rows, rows used)`.
type WhitenedRows = (f64, [f64; 3], [[f64; 6]; 3], usize);

/// One 2D-3D correspondence for pose optimisation.
#[derive(Clone, Copy, Debug)]
pub struct PoseObservation {
    /// Map point in world coordinates (held fixed).
    pub point: Vector3<f64>,
    /// Measured pixel; `u_right < 0` means no stereo match (mono residual).
    pub obs: StereoObservation,
    /// `1 / sigma^2` of the measurement (ORB-SLAM2: `1 / 1.2^(2 octave)`).
    pub inv_sigma2: f64,
}

impl PoseObservation {
    fn is_stereo(&self) -> bool {
        self.obs.u_right >= 0.0
    }

    /// Squared whitened error and whitened Jacobian rows at `t_cw`.
    fn eval(&self, cam: &StereoCamera, t_cw: &Se3) -> Option<WhitenedRows> {
        let r = stereo_residual(cam, t_cw, &self.point, &self.obs)?;
        let dim = if self.is_stereo() { 3 } else { 2 };
        let s = self.inv_sigma2.sqrt();
        let mut res = [0.0; 3];
        let mut jac = [[0.0; 6]; 3];
        let mut chi2 = 0.0;
        for k in 0..dim {
            res[k] = s * r.residual[k];
            chi2 += res[k] * res[k];
            for c in 0..6 {
                jac[k][c] = s * r.jac_pose[(k, c)];
            }
        }
        Some((chi2, res, jac, dim))
    }

    fn threshold(&self) -> f64 {
        if self.is_stereo() {
            CHI2_STEREO_95
        } else {
            CHI2_MONO_95
        }
    }
}

/// Result of [`optimize_pose`].
#[derive(Clone, Debug)]
pub struct PoseOptResult {
    /// Refined `T_cw`.
    pub t_cw: Se3,
    /// Per observation: classified as outlier after the last round.
    pub outlier: Vec<bool>,
    /// Number of inliers.
    pub inliers: usize,
}

/// Refines `t_cw` against `obs`; `outlier` gives the initial classification (ORB-SLAM2 starts
/// with none) and `None` uses all-inliers.
pub fn optimize_pose(
    cam: &StereoCamera,
    t_cw: &Se3,
    obs: &[PoseObservation],
    initial_outliers: Option<&[bool]>,
) -> PoseOptResult {
    let mut pose = *t_cw;
    let mut outlier = initial_outliers.map_or_else(|| vec![false; obs.len()], |o| o.to_vec());
    if obs.len() < 3 {
        return PoseOptResult {
            t_cw: pose,
            outlier: vec![true; obs.len()],
            inliers: 0,
        };
    }
    for round in 0..4 {
        let kernel_on = round < 2;
        for _ in 0..10 {
            let mut h = Matrix6::<f64>::zeros();
            let mut b = Vector6::<f64>::zeros();
            let mut n = 0;
            for (o, &bad) in obs.iter().zip(&outlier) {
                if bad {
                    continue;
                }
                let Some((chi2, res, jac, dim)) = o.eval(cam, &pose) else {
                    continue;
                };
                let w = if kernel_on {
                    Robust::Huber(o.threshold().sqrt()).apply(chi2).1
                } else {
                    1.0
                };
                for k in 0..dim {
                    let j = Vector6::from_row_slice(&jac[k]);
                    h += w * j * j.transpose();
                    b -= w * j * res[k];
                }
                n += 1;
            }
            if n < 3 {
                break;
            }
            // A tiny Levenberg damping keeps degenerate configurations solvable.
            let damp = 1e-9 * h.diagonal().max().max(1e-12);
            let Some(chol) = (h + Matrix6::identity() * damp).cholesky() else {
                break;
            };
            let dx = chol.solve(&b);
            if !dx.iter().all(|v| v.is_finite()) {
                break;
            }
            pose = se3_left_update(&dx, &pose);
            if dx.norm() < 1e-10 {
                break;
            }
        }
        let mut n_bad = 0;
        for (o, bad) in obs.iter().zip(outlier.iter_mut()) {
            let chi2 = o.eval(cam, &pose).map_or(f64::INFINITY, |e| e.0);
            *bad = chi2 > o.threshold();
            n_bad += *bad as usize;
        }
        if obs.len() - n_bad < 10 {
            break;
        }
    }
    let inliers = outlier.iter().filter(|b| !**b).count();
    PoseOptResult {
        t_cw: pose,
        outlier,
        inliers,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;
    use nfslam_geometry::lie::se3_exp;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn recovers_pose_and_flags_outliers() {
        let cam = StereoCamera::kitti_00();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let truth = se3_exp(&Vector6::new(0.02, -0.05, 0.01, 0.3, 0.1, -1.0));
        let mut obs = Vec::new();
        let mut is_bad = Vec::new();
        while obs.len() < 300 {
            let p = Vector3::new(
                rng.random_range(-15.0..15.0),
                rng.random_range(-3.0..2.0),
                rng.random_range(4.0..50.0),
            );
            let pc = (truth * Point3::from(p)).coords;
            let Some(mut z) = cam.project(&pc) else {
                continue;
            };
            if !cam.contains(z.u_left, z.v) {
                continue;
            }
            z.u_left += rng.random_range(-0.5..0.5);
            z.v += rng.random_range(-0.5..0.5);
            z.u_right += rng.random_range(-0.5..0.5);
            let bad = obs.len() % 10 == 0;
            if bad {
                z.u_left += 40.0;
            }
            if obs.len() % 7 == 0 {
                z.u_right = -1.0;
            }
            is_bad.push(bad);
            obs.push(PoseObservation {
                point: p,
                obs: z,
                inv_sigma2: 1.0,
            });
        }
        let init = se3_exp(&Vector6::new(0.01, 0.01, -0.01, 0.2, -0.1, 0.3)) * truth;
        let r = optimize_pose(&cam, &init, &obs, None);
        let err = nfslam_geometry::lie::se3_log(&(r.t_cw * truth.inverse()));
        assert!(err.fixed_rows::<3>(0).norm() < 1e-3, "rot {err}");
        assert!(err.fixed_rows::<3>(3).norm() < 0.02, "trans {err}");
        assert_eq!(r.outlier, is_bad);
        assert_eq!(r.inliers, 270);
    }
}
