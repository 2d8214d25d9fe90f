//! A small factor graph for bundle adjustment (GTSAM / g2o style).
//!
//! - Variables live in [`Values`]: camera poses `T_cw` (6-DoF, left-perturbed on se(3),
//!   tangent `[omega; upsilon]`) and 3D points (3-DoF, eliminated by the Schur complement).
//! - Factors implement [`Factor`]: they name their variables and return a whitened residual
//!   with one Jacobian per variable. A new residual type is one small file implementing the
//!   trait ([`stereo::StereoFactor`], [`mono::MonoFactor`]); the solver ([`solver`]) never
//!   knows which factor types exist.
//! - Constraint: a factor may touch any number of poses but at most one point (this is what
//!   makes point blocks 3x3 block-diagonal for the Schur complement).

pub mod mono;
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
    /// Evaluates the whitened residual and its Jacobians; `None` when undefined.
    fn linearize(&self, values: &Values) -> Option<Linearization>;
    /// Robust kernel.
    fn robust(&self) -> Robust;
}
