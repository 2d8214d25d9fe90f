//! SO(3) and SE(3) exponential and logarithm maps.
//!
//! Tangent vectors of SE(3) are ordered `xi = [omega; upsilon]` (rotation first, then
//! translation, as g2o's `SE3Quat`), and `exp(xi) = [exp(omega) | V(omega) upsilon]`.
//! Updates are left perturbations: `T <- exp(delta) * T`.

use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::Se3;

/// The skew-symmetric matrix `[w]x` with `[w]x v = w x v`.
pub fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// SO(3) exponential (Rodrigues), accurate for small angles.
pub fn so3_exp(w: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*w)
}

/// SO(3) logarithm: the rotation vector, angle in [0, pi].
pub fn so3_log(r: &UnitQuaternion<f64>) -> Vector3<f64> {
    r.scaled_axis()
}

/// The left Jacobian `V(w)` of SO(3): `t = V(w) upsilon` in the SE(3) exponential.
pub fn so3_left_jacobian(w: &Vector3<f64>) -> Matrix3<f64> {
    let th2 = w.norm_squared();
    let k = hat(w);
    if th2 < 1e-10 {
        return Matrix3::identity() + 0.5 * k + k * k / 6.0;
    }
    let th = th2.sqrt();
    Matrix3::identity() + (1.0 - th.cos()) / th2 * k + (th - th.sin()) / (th2 * th) * k * k
}

/// Inverse of [`so3_left_jacobian`].
pub fn so3_left_jacobian_inv(w: &Vector3<f64>) -> Matrix3<f64> {
    let th2 = w.norm_squared();
    let k = hat(w);
    if th2 < 1e-10 {
        return Matrix3::identity() - 0.5 * k + k * k / 12.0;
    }
    let th = th2.sqrt();
    let half = 0.5 * th;
    let coef = (1.0 - half * half.cos() / half.sin()) / th2;
    Matrix3::identity() - 0.5 * k + coef * k * k
}

/// SE(3) exponential of `xi = [omega; upsilon]`.
pub fn se3_exp(xi: &Vector6<f64>) -> Se3 {
    let w = xi.fixed_rows::<3>(0).into_owned();
    let u = xi.fixed_rows::<3>(3).into_owned();
    Se3::from_parts(Translation3::from(so3_left_jacobian(&w) * u), so3_exp(&w))
}

/// Re-projects the rotation of a pose onto the unit quaternions. Products of poses accumulate
/// rounding in the quaternion norm, and because `inverse()` conjugates, a velocity
/// `T_k T_{k-1}^-1` compounds it frame after frame: renormalise after every update.
pub fn renormalize(t: &Se3) -> Se3 {
    Se3::from_parts(
        t.translation,
        UnitQuaternion::new_normalize(*t.rotation.quaternion()),
    )
}

/// `exp(delta) * t`, renormalised: the left-perturbation update of every optimiser.
pub fn se3_left_update(delta: &Vector6<f64>, t: &Se3) -> Se3 {
    renormalize(&(se3_exp(delta) * t))
}

/// SE(3) logarithm, the inverse of [`se3_exp`] (rotation angle below pi).
pub fn se3_log(t: &Se3) -> Vector6<f64> {
    let w = so3_log(&t.rotation);
    let u = so3_left_jacobian_inv(&w) * t.translation.vector;
    let mut xi = Vector6::zeros();
    xi.fixed_rows_mut::<3>(0).copy_from(&w);
    xi.fixed_rows_mut::<3>(3).copy_from(&u);
    xi
}

/// The coupling block `Q(rho, phi)` of the SE(3) left Jacobian (Barfoot, "State Estimation for
/// Robotics", eq. 7.86), with `phi` the rotation and `rho` the translation part of the tangent.
fn se3_q(phi: &Vector3<f64>, rho: &Vector3<f64>) -> Matrix3<f64> {
    let th2 = phi.norm_squared();
    let (p, r) = (hat(phi), hat(rho));
    let (c1, c2, c3) = if th2 < 1e-8 {
        (1.0 / 6.0, 1.0 / 24.0, 1.0 / 120.0)
    } else {
        let th = th2.sqrt();
        let (s, c) = th.sin_cos();
        (
            (th - s) / (th2 * th),
            (th2 + 2.0 * c - 2.0) / (2.0 * th2 * th2),
            (2.0 * th - 3.0 * s + th * c) / (2.0 * th2 * th2 * th),
        )
    };
    let prp = p * r * p;
    0.5 * r
        + c1 * (p * r + r * p + prp)
        + c2 * (p * p * r + r * p * p - 3.0 * prp)
        + c3 * (prp * p + p * prp)
}

/// Inverse of the SE(3) left Jacobian at `xi = [omega; upsilon]`:
/// `log(exp(delta) * exp(xi)) = xi + J_l^-1(xi) delta + O(|delta|^2)`.
pub fn se3_left_jacobian_inv(xi: &Vector6<f64>) -> nalgebra::Matrix6<f64> {
    let w = xi.fixed_rows::<3>(0).into_owned();
    let u = xi.fixed_rows::<3>(3).into_owned();
    let ji = so3_left_jacobian_inv(&w);
    let q = se3_q(&w, &u);
    let mut out = nalgebra::Matrix6::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&ji);
    out.fixed_view_mut::<3, 3>(3, 3).copy_from(&ji);
    out.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-ji * q * ji));
    out
}

/// The adjoint of SE(3) in the `[omega; upsilon]` ordering:
/// `T exp(xi) T^-1 = exp(Ad(T) xi)`.
pub fn se3_adjoint(t: &Se3) -> nalgebra::Matrix6<f64> {
    let r: Rotation3<f64> = t.rotation.to_rotation_matrix();
    let r = *r.matrix();
    let mut ad = nalgebra::Matrix6::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(hat(&t.translation.vector) * r));
    ad
}

#[cfg(test)]
mod tests {
    use super::*;

    fn xi(a: [f64; 6]) -> Vector6<f64> {
        Vector6::from_row_slice(&a)
    }

    #[test]
    fn exp_log_round_trip() {
        for a in [
            [0.1, -0.2, 0.3, 1.0, 2.0, -3.0],
            [1e-9, 0.0, 2e-9, 0.5, 0.0, 0.1],
            [2.5, 0.3, -0.7, -4.0, 0.2, 9.0],
            [0.0; 6],
        ] {
            let x = xi(a);
            let back = se3_log(&se3_exp(&x));
            assert!((back - x).norm() < 1e-9, "{x} -> {back}");
        }
    }

    #[test]
    fn exp_matches_matrix_exponential() {
        // exp of the 4x4 twist matrix by a long Taylor series is independent truth.
        let x = xi([0.4, -0.3, 0.9, 1.5, -2.0, 0.7]);
        let mut m = nalgebra::Matrix4::zeros();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&hat(&Vector3::new(x[0], x[1], x[2])));
        m[(0, 3)] = x[3];
        m[(1, 3)] = x[4];
        m[(2, 3)] = x[5];
        let mut term = nalgebra::Matrix4::identity();
        let mut sum = nalgebra::Matrix4::identity();
        for k in 1..40 {
            term = term * m / k as f64;
            sum += term;
        }
        let t = se3_exp(&x).to_homogeneous();
        assert!((t - sum).norm() < 1e-10, "{t} vs {sum}");
    }

    #[test]
    fn left_jacobian_inverse_is_inverse() {
        for w in [Vector3::new(0.3, -1.0, 0.5), Vector3::new(1e-7, 0.0, 0.0)] {
            let p = so3_left_jacobian(&w) * so3_left_jacobian_inv(&w);
            assert!((p - Matrix3::identity()).norm() < 1e-9);
        }
    }

    #[test]
    fn renormalize_restores_a_unit_rotation() {
        let t = se3_exp(&xi([0.3, -0.2, 0.5, 1.0, 2.0, 3.0]));
        let q = *t.rotation.quaternion() * 0.7;
        let bad = Se3::from_parts(t.translation, UnitQuaternion::new_unchecked(q));
        let p = nalgebra::Point3::new(1.0, -2.0, 5.0);
        // A non-unit quaternion breaks T^-1 T = I; the renormalised pose does not.
        assert!(((bad.inverse() * (bad * p)) - p).norm() > 0.1);
        let good = renormalize(&bad);
        assert!(((good.inverse() * (good * p)) - p).norm() < 1e-12);
        assert!(good.rotation.angle_to(&t.rotation) < 1e-12);
        let d = xi([0.01, 0.0, 0.0, 0.0, 0.1, 0.0]);
        let u = se3_left_update(&d, &t);
        assert!((u.rotation.quaternion().norm() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn adjoint_conjugates() {
        let t = se3_exp(&xi([0.3, 0.2, -0.5, 1.0, -2.0, 0.5]));
        let x = xi([0.01, -0.02, 0.03, 0.1, 0.05, -0.2]);
        let lhs = t * se3_exp(&x) * t.inverse();
        let rhs = se3_exp(&(se3_adjoint(&t) * x));
        assert!((lhs.to_homogeneous() - rhs.to_homogeneous()).norm() < 1e-10);
    }
    #[test]
    fn se3_left_jacobian_inverse_matches_finite_differences() {
        for a in [
            [0.3, -0.2, 0.5, 1.0, -2.0, 0.7],
            [1e-6, 2e-6, -1e-6, 0.4, 0.1, -0.3],
            [0.0, 0.0, 0.0, 1.0, 2.0, 3.0],
            [2.0, -1.0, 0.5, -3.0, 0.2, 5.0],
        ] {
            let x = xi(a);
            let t = se3_exp(&x);
            let ji = se3_left_jacobian_inv(&x);
            let h = 1e-6;
            for c in 0..6 {
                let mut d = Vector6::zeros();
                d[c] = h;
                let p = se3_log(&(se3_exp(&d) * t));
                let m = se3_log(&(se3_exp(&-d) * t));
                let fd = (p - m) / (2.0 * h);
                let an = ji.column(c);
                assert!(
                    (fd - an).norm() < 1e-6 * (1.0 + an.norm()),
                    "{x} col {c}: {fd} vs {an}"
                );
            }
        }
    }
}
