//! A small factor graph for bundle adjustment (GTSAM / g2o style).
//!
//! - Variables live in [`Values`]: camera poses `T_cw` (6-DoF, left-perturbed on se(3),
//!   tangent `[omega; upsilon]`) and 3D points (3-DoF, eliminated by the Schur complement).
//! - Factors implement [`Factor`]: they name their variables and return a whitened residual
//!   with one Jacobian per variable. A new residual type is one small file implementing the
//!   trait ([`stereo::StereoFactor`], [`mono::MonoFactor`], the joint graph's
//!   [`object::CameraObjectFactor`]); the solver ([`solver`]) never knows which factor types
//!   exist.
//! - A pose variable is any left-perturbed SE3: camera poses `T_cw`, and object pose nodes
//!   `T_wo` of the joint graph ([`crate::object_nodes`]).
//! - Constraint: a factor may touch any number of poses but at most one point (this is what
//!   makes point blocks 3x3 block-diagonal for the Schur complement).

pub mod mono;
pub mod object;
pub mod solver;
pub mod stereo;

use nalgebra::Vector3;
use nfslam_geometry::Se3;

/// Largest residual dimension a factor may have.
pub const MAX_RESIDUAL: usize = 6;
/// Largest number of variables one factor may connect.
pub const MAX_VARS: usize = 4;

/// A variable of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum VarId {
    /// Camera pose `T_cw`, index into [`Values::poses`].
    Pose(usize),
    /// 3D point in world coordinates, index into [`Values::points`].
    Point(usize),
}

impl VarId {
    /// Tangent dimension of the variable.
    pub fn dim(&self) -> usize {
        match self {
            VarId::Pose(_) => 6,
            VarId::Point(_) => 3,
        }
    }
}

/// Current estimate of every variable.
#[derive(Clone, Debug, Default)]
pub struct Values {
    /// Camera poses `T_cw` (world to camera).
    pub poses: Vec<Se3>,
    /// World points.
    pub points: Vec<Vector3<f64>>,
}

/// Robust kernel applied to a factor's squared whitened error `chi2`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Robust {
    /// Plain least squares.
    None,
    /// Huber with threshold `delta` on the whitened error norm.
    Huber(f64),
}

impl Robust {
    /// `(rho(chi2), rho'(chi2))`: robust cost and the IRLS weight.
    pub fn apply(&self, chi2: f64) -> (f64, f64) {
        match *self {
            Robust::None => (chi2, 1.0),
            Robust::Huber(d) => {
                if chi2 <= d * d {
                    (chi2, 1.0)
                } else {
                    let e = chi2.sqrt();
                    (2.0 * d * e - d * d, d / e)
                }
            }
        }
    }
}

/// A factor's residual and Jacobians at the current values, whitened (multiplied by the square
/// root of the information), so that `chi2 = |residual|^2`.
#[derive(Clone, Debug)]
pub struct Linearization {
    /// Residual dimension (rows used).
    pub dim: usize,
    /// Whitened residual, first `dim` entries used.
    pub residual: [f64; MAX_RESIDUAL],
    /// Per variable (in [`Factor::variables`] order), row-major `dim x var_dim` Jacobian of
    /// the whitened residual.
    pub jacobians: [[[f64; 6]; MAX_RESIDUAL]; MAX_VARS],
}

impl Linearization {
    /// A zeroed linearisation with `dim` residual rows.
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            residual: [0.0; MAX_RESIDUAL],
            jacobians: [[[0.0; 6]; MAX_RESIDUAL]; MAX_VARS],
        }
    }

    /// `chi2 = |residual|^2`.
    pub fn chi2(&self) -> f64 {
        self.residual[..self.dim].iter().map(|r| r * r).sum()
    }
}

/// A residual term of the graph.
pub trait Factor: Send + Sync {
    /// The variables this factor depends on (at most [`MAX_VARS`], at most one point).
    fn variables(&self) -> &[VarId];
    /// Residual dimension.
    fn dim(&self) -> usize;
    /// Evaluates the whitened residual only; `None` when it is undefined (e.g. point behind).
    fn error(&self, values: &Values) -> Option<Linearization> {
        self.linearize(values)
    }
    /// Squared whitened error only (the solver's cost evaluations); override for speed.
    fn chi2(&self, values: &Values) -> Option<f64> {
        self.error(values).map(|l| l.chi2())
    }
    /// Evaluates the whitened residual and its Jacobians; `None` when undefined.
    fn linearize(&self, values: &Values) -> Option<Linearization>;
    /// Robust kernel.
    fn robust(&self) -> Robust;
}

/// Largest difference between a factor's analytic Jacobians and central finite differences
/// (step `h`, left perturbation for poses), relative to `1 + |J|`: the check every new factor
/// type should pass in its tests.
pub fn jacobian_error(factor: &dyn Factor, values: &Values, h: f64) -> Option<f64> {
    let lin = factor.linearize(values)?;
    let mut worst: f64 = 0.0;
    for (k, var) in factor.variables().iter().enumerate() {
        for c in 0..var.dim() {
            let mut plus = values.clone();
            let mut minus = values.clone();
            match *var {
                VarId::Pose(i) => {
                    let mut d = nalgebra::Vector6::zeros();
                    d[c] = h;
                    plus.poses[i] = nfslam_geometry::lie::se3_left_update(&d, &values.poses[i]);
                    minus.poses[i] = nfslam_geometry::lie::se3_left_update(&-d, &values.poses[i]);
                }
                VarId::Point(j) => {
                    plus.points[j][c] += h;
                    minus.points[j][c] -= h;
                }
            }
            let rp = factor.error(&plus)?;
            let rm = factor.error(&minus)?;
            for r in 0..lin.dim {
                let fd = (rp.residual[r] - rm.residual[r]) / (2.0 * h);
                let an = lin.jacobians[k][r][c];
                worst = worst.max((fd - an).abs() / (1.0 + an.abs()));
            }
        }
    }
    Some(worst)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;
    use nfslam_geometry::lie::se3_exp;
    use nfslam_geometry::{StereoCamera, StereoObservation};

    #[test]
    fn stereo_and_mono_factor_jacobians_match_finite_differences() {
        let cam = StereoCamera::kitti_00();
        let values = Values {
            poses: vec![se3_exp(&Vector6::new(0.1, -0.05, 0.02, 0.5, -0.3, 2.0))],
            points: vec![Vector3::new(3.0, -1.0, 18.0)],
        };
        let obs = StereoObservation {
            u_left: 710.0,
            v: 160.0,
            u_right: 690.0,
        };
        let s = stereo::StereoFactor::new(0, 0, cam, obs, 1.44, Robust::None);
        let m = mono::MonoFactor::new(0, 0, cam, [710.0, 160.0], 1.2, Robust::None);
        assert!(jacobian_error(&s, &values, 1e-6).unwrap() < 1e-5);
        assert!(jacobian_error(&m, &values, 1e-6).unwrap() < 1e-5);
        // The fast chi2 path agrees with the full linearisation.
        for f in [&s as &dyn Factor, &m] {
            let a = f.chi2(&values).unwrap();
            let b = f.linearize(&values).unwrap().chi2();
            assert!((a - b).abs() < 1e-9 * (1.0 + b), "{a} vs {b}");
        }
        // Whitening: chi2 scales with 1 / sigma^2.
        let s1 = stereo::StereoFactor::new(0, 0, cam, obs, 1.0, Robust::None);
        let ratio = s1.error(&values).unwrap().chi2() / s.error(&values).unwrap().chi2();
        assert!((ratio - 1.44 * 1.44).abs() < 1e-9);
    }

    #[test]
    fn huber_is_continuous_and_downweights() {
        let k = Robust::Huber(2.0);
        let (a, wa) = k.apply(4.0 - 1e-9);
        let (b, wb) = k.apply(4.0 + 1e-9);
        assert!((a - b).abs() < 1e-6 && (wa - wb).abs() < 1e-6);
        let (c, w) = k.apply(100.0);
        assert!((c - (2.0 * 2.0 * 10.0 - 4.0)).abs() < 1e-12);
        assert!((w - 0.2).abs() < 1e-12);
    }
}
