//! Camera-object factor of the joint graph (paper III-D): a measured relative pose `T_co`
//! between a camera pose and an object pose node.
//!
//! Variables: the camera `T_cw` and the object's rigid pose `T_wo` (object -> world, the
//! rotation and translation of `T_world_object`; its scale is the shape's and is not a graph
//! variable), both [`VarId::Pose`] and left-perturbed like every pose of the graph:
//! `T <- Exp(delta) T`, `delta = [omega; upsilon]`.
//!
//! Residual: `e = Log(Z^-1 T_cw T_wo)` (6-d, `[omega; upsilon]`), whitened by the measurement's
//! information `I` (`chi2 = e^T I e`). Jacobians (exact, with the SE(3) left Jacobian):
//! `de/d(delta_c) = J_l^-1(e) Ad(Z^-1)`, `de/d(delta_o) = J_l^-1(e) Ad(Z^-1 T_cw)`.

use nalgebra::{Matrix6, Vector6};
use nfslam_geometry::Se3;
use nfslam_geometry::lie::{se3_adjoint, se3_left_jacobian_inv, se3_log};

use super::{Factor, Linearization, Robust, Values, VarId};

/// A square root `S` of a symmetric positive semi-definite information matrix, `S^T S = I`
/// (negative eigenvalues, from rounding, are clamped to zero). `None` when a value is not
/// finite.
pub fn information_sqrt(info: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    if !info.iter().all(|v| v.is_finite()) {
        return None;
    }
    let sym = 0.5 * (info + info.transpose());
    let e = sym.symmetric_eigen();
    let mut s = Matrix6::zeros();
    for k in 0..6 {
        let l = e.eigenvalues[k].max(0.0).sqrt();
        let v = e.eigenvectors.column(k);
        for c in 0..6 {
            s[(k, c)] = l * v[c];
        }
    }
    Some(s)
}

/// Relative-pose measurement `Z = T_co` between camera `camera` (`T_cw`) and object `object`
/// (`T_wo`).
#[derive(Clone, Debug)]
pub struct CameraObjectFactor {
    vars: [VarId; 2],
    /// `Z^-1 = T_oc`.
    z_inv: Se3,
    /// Square root of the information (`r = sqrt_info * e`).
    sqrt_info: Matrix6<f64>,
    /// Robust kernel.
    pub kernel: Robust,
}

impl CameraObjectFactor {
    /// A factor between camera pose `camera` and object pose `object` (indices into
    /// [`Values::poses`]), measured `t_co`, with information `info` in the residual's tangent.
    /// `None` when the information is not finite.
    pub fn new(
        camera: usize,
        object: usize,
        t_co: &Se3,
        info: &Matrix6<f64>,
        kernel: Robust,
    ) -> Option<Self> {
        Some(Self {
            vars: [VarId::Pose(camera), VarId::Pose(object)],
            z_inv: t_co.inverse(),
            sqrt_info: information_sqrt(info)?,
            kernel,
        })
    }

    fn poses<'a>(&self, values: &'a Values) -> Option<(&'a Se3, &'a Se3)> {
        let (VarId::Pose(c), VarId::Pose(o)) = (self.vars[0], self.vars[1]) else {
            return None;
        };
        Some((values.poses.get(c)?, values.poses.get(o)?))
    }

    fn raw_error(&self, values: &Values) -> Option<(Se3, Vector6<f64>)> {
        let (t_cw, t_wo) = self.poses(values)?;
        let a = self.z_inv * t_cw;
        let e = se3_log(&(a * t_wo));
        e.iter().all(|v| v.is_finite()).then_some((a, e))
    }
}

impl Factor for CameraObjectFactor {
    fn variables(&self) -> &[VarId] {
        &self.vars
    }

    fn dim(&self) -> usize {
        6
    }

    fn error(&self, values: &Values) -> Option<Linearization> {
        let (_, e) = self.raw_error(values)?;
        let r = self.sqrt_info * e;
        let mut l = Linearization::new(6);
        l.residual.copy_from_slice(r.as_slice());
        Some(l)
    }

    fn chi2(&self, values: &Values) -> Option<f64> {
        let (_, e) = self.raw_error(values)?;
        Some((self.sqrt_info * e).norm_squared())
    }

    fn linearize(&self, values: &Values) -> Option<Linearization> {
        let (a, e) = self.raw_error(values)?;
        let jl = self.sqrt_info * se3_left_jacobian_inv(&e);
        let jc = jl * se3_adjoint(&self.z_inv);
        let jo = jl * se3_adjoint(&a);
        let r = self.sqrt_info * e;
        let mut l = Linearization::new(6);
        for row in 0..6 {
            l.residual[row] = r[row];
            for c in 0..6 {
                l.jacobians[0][row][c] = jc[(row, c)];
                l.jacobians[1][row][c] = jo[(row, c)];
            }
        }
        Some(l)
    }

    fn robust(&self) -> Robust {
        self.kernel
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::jacobian_error;
    use crate::graph::solver::{Graph, LmOptions};
    use nfslam_geometry::lie::se3_exp;

    fn pose(a: [f64; 6]) -> Se3 {
        se3_exp(&Vector6::from_row_slice(&a))
    }

    fn info() -> Matrix6<f64> {
        // A full, anisotropic information (rotation stiffer than translation).
        let a = Matrix6::from_fn(|i, j| ((i * 7 + j * 3) % 5) as f64 * 0.1);
        a * a.transpose()
            + Matrix6::from_diagonal(&Vector6::new(400.0, 300.0, 500.0, 20.0, 30.0, 10.0))
    }

    #[test]
    fn jacobians_match_finite_differences_away_from_the_optimum() {
        let t_cw = pose([0.1, -0.3, 0.05, 1.0, 0.5, -8.0]);
        let t_wo = pose([0.02, 1.2, -0.1, 4.0, 1.0, 20.0]);
        // A measurement off by a sizeable error, so J_l^-1(e) is far from the identity.
        let z = pose([0.3, -0.2, 0.4, 0.5, -0.4, 0.3]) * t_cw * t_wo;
        let f = CameraObjectFactor::new(0, 1, &z, &info(), Robust::None).unwrap();
        let values = Values {
            poses: vec![t_cw, t_wo],
            points: vec![],
        };
        let err = jacobian_error(&f, &values, 1e-6).unwrap();
        assert!(err < 1e-5, "Jacobian error {err}");
        let l = f.linearize(&values).unwrap();
        assert!((l.chi2() - f.chi2(&values).unwrap()).abs() < 1e-9 * (1.0 + l.chi2()));
        // chi2 = e^T I e.
        let e = se3_log(&(z.inverse() * t_cw * t_wo));
        assert!((l.chi2() - (e.transpose() * info() * e)[(0, 0)]).abs() < 1e-8 * l.chi2());
    }

    #[test]
    fn an_exact_measurement_has_zero_error_and_pulls_a_free_object_onto_it() {
        let t_cw = pose([0.1, -0.3, 0.05, 1.0, 0.5, -8.0]);
        let t_wo_true = pose([0.02, 1.2, -0.1, 4.0, 1.0, 20.0]);
        let z = t_cw * t_wo_true;
        let f = CameraObjectFactor::new(0, 1, &z, &info(), Robust::None).unwrap();
        let exact = Values {
            poses: vec![t_cw, t_wo_true],
            points: vec![],
        };
        assert!(f.chi2(&exact).unwrap() < 1e-20);
        let mut g = Graph::new(Values {
            poses: vec![t_cw, pose([0.1, 1.0, 0.0, 5.0, 0.0, 18.0])],
            points: vec![],
        });
        g.fixed_poses[0] = true;
        g.add_factor(Box::new(f));
        let r = g.optimize(&LmOptions::default()).unwrap();
        assert!(r.final_cost < 1e-12, "{r:?}");
        let d = se3_log(&(g.values.poses[1] * t_wo_true.inverse()));
        assert!(d.norm() < 1e-6, "{d}");
    }

    #[test]
    fn semi_definite_information_has_a_square_root_and_nan_has_none() {
        let mut i = Matrix6::zeros();
        i[(0, 0)] = 4.0;
        i[(3, 3)] = 9.0;
        let s = information_sqrt(&i).unwrap();
        assert!((s.transpose() * s - i).norm() < 1e-12);
        let s2 = information_sqrt(&info()).unwrap();
        assert!((s2.transpose() * s2 - info()).norm() < 1e-9);
        i[(1, 2)] = f64::NAN;
        assert!(information_sqrt(&i).is_none());
    }
}
