//! From a shape fit's 7x7 pose information to the camera-object measurements of the joint
//! graph.
//!
//! The fit reports the Gauss-Newton Hessian `H` of its objective for the pose increment
//! `x = (dt, dw, ds)`, `T <- (e^ds Exp(dw), dt) * T` (ARCHITECTURE.md). The joint graph keeps
//! the rigid part `T_wo` and perturbs it on the left in se(3), `[omega; upsilon]`; the scale
//! stays the fit's. Steps:
//!
//! 1. **Scale about the centre, then marginalised.** `ds` scales about the *world origin*, so
//!    it also moves the centre by `ds t`. The centre's displacement is `dc = dt + ds t` (plus
//!    the rotation's `dw x t`, which se(3)'s left perturbation has too), so with
//!    `y = (dc, dw, ds) = M x` the information becomes `M^-T H M^-1`, and the scale is
//!    marginalised by the Schur complement: what remains is the information of the centre and
//!    orientation whatever the size. (Marginalising `ds` in `x` would wrongly remove most of
//!    the translation information along `t`.)
//! 2. **Statistical scale.** The objective `E = 1/n sum r^2` is a mean over the job's points of
//!    squared residuals in normalised SDF units, whose Hessian is `(2/n) sum J^T J`, so `H` is
//!    uncalibrated: `I = n H / (2 max(E, e_min))` (the residual variance estimated by the
//!    final cost `E`), then capped so that no direction of
//!    the centre is known better than `sigma_min` metres (a fit's residuals are correlated,
//!    its formal precision is optimistic).
//! 3. **Per keyframe.** With cameras fixed, `e = Log(Z^-1 T_cw T_wo) ~ Ad(T_wo^-1) b` for a
//!    left increment `b` of `T_wo`, so a measurement from each of the Q views carries
//!    `Ad(T_wo)^T I Ad(T_wo) / Q`: together, with the cameras fixed, they hold exactly `I`.

use nalgebra::{Matrix6, SMatrix, SymmetricEigen};
use nfslam_geometry::Se3;
use nfslam_geometry::lie::se3_adjoint;

/// Settings of the conversion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InformationParams {
    /// Smallest standard deviation of the object centre in any direction, metres.
    pub sigma_min: f64,
    /// Floor of the residual variance estimate (normalised SDF units squared).
    pub min_cost: f64,
}

impl Default for InformationParams {
    fn default() -> Self {
        Self {
            sigma_min: 0.05,
            min_cost: 1e-4,
        }
    }
}

type Matrix7 = SMatrix<f64, 7, 7>;

/// Step 1: the 6x6 information of the rigid pose in `[omega; upsilon]` (left se(3) increment
/// of `T_wo`) from the 7x7 information in `(dt, dw, ds)` at centre `t`. `None` when a value is
/// not finite.
pub fn rigid_information(info7: &[f64; 49], t: &nalgebra::Vector3<f64>) -> Option<Matrix6<f64>> {
    if !info7.iter().all(|v| v.is_finite()) || !t.iter().all(|v| v.is_finite()) {
        return None;
    }
    let h = Matrix7::from_row_slice(info7);
    let h = 0.5 * (h + h.transpose());
    // y = M x with M = [[I, 0, t], [0, I, 0], [0, 0, 1]]; M^-1 = [[I, 0, -t], [0, I, 0], [0, 0, 1]].
    let mut minv = Matrix7::identity();
    for i in 0..3 {
        minv[(i, 6)] = -t[i];
    }
    let hy = minv.transpose() * h * minv;
    // Marginalise ds (index 6).
    let a = hy.fixed_view::<6, 6>(0, 0).into_owned();
    let b = hy.fixed_view::<6, 1>(0, 6).into_owned();
    let c = hy[(6, 6)];
    let marg = if c > 1e-12 * (1.0 + a.diagonal().abs().max()) {
        a - b * b.transpose() / c
    } else {
        a
    };
    // Reorder (dc, dw) -> (omega, upsilon) = (dw, dc).
    let mut out = Matrix6::zeros();
    let perm = [3usize, 4, 5, 0, 1, 2];
    for i in 0..6 {
        for j in 0..6 {
            out[(i, j)] = marg[(perm[i], perm[j])];
        }
    }
    Some(0.5 * (out + out.transpose()))
}

/// Step 2: statistically scaled and capped information (positive semi-definite; negative
/// eigenvalues from rounding are clamped). `n_points` is the job's point count, `final_cost`
/// the fit's objective.
pub fn calibrate(
    rigid: &Matrix6<f64>,
    n_points: usize,
    final_cost: f64,
    params: &InformationParams,
) -> Option<Matrix6<f64>> {
    if !rigid.iter().all(|v| v.is_finite()) || !final_cost.is_finite() {
        return None;
    }
    let e = SymmetricEigen::new(*rigid);
    let lmax = e.eigenvalues.max();
    if lmax.is_nan() || lmax <= 0.0 {
        return None;
    }
    let mut vals = e.eigenvalues;
    for v in vals.iter_mut() {
        *v = v.max(0.0);
    }
    let psd = e.eigenvectors * Matrix6::from_diagonal(&vals) * e.eigenvectors.transpose();
    let k = n_points.max(1) as f64 / (2.0 * final_cost.max(params.min_cost));
    let info = psd * k;
    // The centre's best-known direction: largest eigenvalue of its information with the
    // rotation marginalised (the translation block of the Schur complement).
    let r = info.fixed_view::<3, 3>(0, 0).into_owned();
    let tb = info.fixed_view::<3, 3>(3, 0).into_owned();
    let tt = info.fixed_view::<3, 3>(3, 3).into_owned();
    let reg = nalgebra::Matrix3::identity() * 1e-12 * (1.0 + r.diagonal().abs().max());
    let marg = match (r + reg).try_inverse() {
        Some(ri) => tt - tb * ri * tb.transpose(),
        None => tt,
    };
    let best = SymmetricEigen::new(0.5 * (marg + marg.transpose()))
        .eigenvalues
        .max();
    let cap = 1.0 / (params.sigma_min * params.sigma_min);
    let info = if best > cap {
        info * (cap / best)
    } else {
        info
    };
    Some(0.5 * (info + info.transpose()))
}

/// Step 3: the information of one of `views` camera-object measurements of an object at
/// `t_wo`.
pub fn per_view_information(info: &Matrix6<f64>, t_wo: &Se3, views: usize) -> Matrix6<f64> {
    let ad = se3_adjoint(t_wo);
    let m = ad.transpose() * info * ad / views.max(1) as f64;
    0.5 * (m + m.transpose())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Vector3, Vector6};
    use nfslam_geometry::lie::se3_exp;

    /// A 7x7 information from a random-ish Jacobian (rows of a fit).
    fn info7() -> [f64; 49] {
        let mut j = SMatrix::<f64, 40, 7>::zeros();
        for r in 0..40 {
            for c in 0..7 {
                j[(r, c)] = (((r * 13 + c * 7) % 11) as f64 - 5.0) / 5.0
                    + if r % 7 == c { 2.0 } else { 0.0 };
            }
        }
        let h = j.transpose() * j;
        let mut out = [0.0; 49];
        for i in 0..7 {
            for k in 0..7 {
                out[i * 7 + k] = h[(i, k)];
            }
        }
        out
    }

    /// The marginal information of (dw, dc) equals the inverse of the corresponding block of
    /// the covariance of the *actual* centre displacement `dt + ds t + dw x t - (dw x t)` and
    /// rotation: an independent construction through the covariance.
    #[test]
    fn scale_is_marginalised_about_the_centre() {
        let t = Vector3::new(12.0, 1.0, 40.0);
        let h = Matrix7::from_row_slice(&info7());
        let cov = h.try_inverse().unwrap();
        // Linear map from x = (dt, dw, ds) to (omega, dc) with dc = dt + ds t: [omega; upsilon].
        let mut a = SMatrix::<f64, 6, 7>::zeros();
        for i in 0..3 {
            a[(i, 3 + i)] = 1.0;
            a[(3 + i, i)] = 1.0;
            a[(3 + i, 6)] = t[i];
        }
        let cov6 = a * cov * a.transpose();
        let want = cov6.try_inverse().unwrap();
        let got = rigid_information(&info7(), &t).unwrap();
        assert!((got - want).norm() < 1e-8 * want.norm(), "{got} vs {want}");
        // A fit that knows the centre and the size independently (diagonal in y = (dc, dw, ds)):
        // the rigid information is that diagonal; marginalising ds in x instead (the wrong
        // way) would lose almost all of the information along t.
        let hy = Matrix7::from_diagonal(&SMatrix::<f64, 7, 1>::from_column_slice(&[
            100.0, 100.0, 100.0, 50.0, 50.0, 50.0, 100.0,
        ]));
        let mut m = Matrix7::identity();
        for i in 0..3 {
            m[(i, 6)] = t[i];
        }
        let hx = m.transpose() * hy * m;
        let flat: [f64; 49] = std::array::from_fn(|k| hx[(k / 7, k % 7)]);
        let got = rigid_information(&flat, &t).unwrap();
        let want = Matrix6::from_diagonal(&Vector6::new(50.0, 50.0, 50.0, 100.0, 100.0, 100.0));
        assert!((got - want).norm() < 1e-6, "{got}");
        let naive = hx.fixed_view::<6, 6>(0, 0).into_owned()
            - hx.fixed_view::<6, 1>(0, 6) * hx.fixed_view::<1, 6>(6, 0) / hx[(6, 6)];
        let dir = t.normalize();
        let along = (dir.transpose() * naive.fixed_view::<3, 3>(0, 0) * dir)[(0, 0)];
        assert!(along < 1.0, "naive information along t: {along}");
        let mut bad = info7();
        bad[3] = f64::NAN;
        assert!(rigid_information(&bad, &t).is_none());
    }

    #[test]
    fn calibration_caps_the_best_direction_and_keeps_the_shape() {
        let d = Vector6::new(1e4, 2e4, 5e3, 1e6, 4e5, 1e3);
        let raw = Matrix6::from_diagonal(&d);
        let p = InformationParams::default();
        let c = calibrate(&raw, 500, 0.01, &p).unwrap();
        // Translation information capped at 1 / 0.05^2 = 400 in its best direction.
        assert!((c[(3, 3)] - 400.0).abs() < 1e-6, "{c}");
        // Ratios kept.
        assert!((c[(4, 4)] / c[(3, 3)] - 0.4).abs() < 1e-9);
        assert!((c[(0, 0)] / c[(3, 3)] - 1e-2).abs() < 1e-9);
        // A weak fit stays weak: n / 2E scaling only.
        let weak = Matrix6::from_diagonal(&Vector6::repeat(1e-4));
        let c = calibrate(&weak, 10, 0.1, &p).unwrap();
        assert!((c[(0, 0)] - 5e-3).abs() < 1e-12);
        assert!(calibrate(&Matrix6::zeros(), 10, 0.1, &p).is_none());
        assert!(calibrate(&raw, 10, f64::NAN, &p).is_none());
    }

    /// With cameras fixed, the Q per-view measurements together hold the object's information:
    /// the Gauss-Newton Hessian of the Q factors with respect to the object equals `I`.
    #[test]
    fn per_view_measurements_add_up_to_the_fit_information() {
        let info = Matrix6::from_diagonal(&Vector6::new(50.0, 80.0, 40.0, 400.0, 300.0, 200.0));
        let t_wo = se3_exp(&Vector6::new(0.1, 1.3, -0.05, 5.0, 1.0, 25.0));
        let q = 4;
        let pv = per_view_information(&info, &t_wo, q);
        let mut total = Matrix6::zeros();
        for k in 0..q {
            let t_cw = se3_exp(&Vector6::new(
                0.01 * k as f64,
                0.02,
                0.0,
                0.0,
                0.0,
                -3.0 * k as f64,
            ));
            let z = t_cw * t_wo;
            // de/db = J_l^-1(0) Ad(Z^-1 T_cw) at the measurement.
            let j = se3_adjoint(&(z.inverse() * t_cw));
            total += j.transpose() * pv * j;
        }
        assert!((total - info).norm() < 1e-8 * info.norm(), "{total}");
    }
}
