//! The stereo reprojection residual `(u_l, v, u_r)` with analytic Jacobians.
//!
//! With `T_cw` (world to camera), a world point `X` and `p = T_cw X`, the predicted observation
//! is `pi(p) = (fx x/z + cx, fy y/z + cy, fx x/z + cx - bf/z)` and the residual is
//! `r = pi(p) - z_obs`. Pose Jacobians are for the left perturbation
//! `T_cw <- exp(delta) T_cw`, `delta = [omega; upsilon]`, so `dp/ddelta = [-[p]x | I]`.

use nalgebra::{Matrix3, Matrix3x6, Vector3};

use crate::lie::hat;
use crate::{Se3, StereoCamera, StereoObservation};

/// Residual and Jacobians of one stereo observation.
#[derive(Clone, Copy, Debug)]
pub struct StereoResidual {
    /// `pi(T_cw X) - z_obs`, pixels.
    pub residual: Vector3<f64>,
    /// d residual / d delta (left perturbation of `T_cw`).
    pub jac_pose: Matrix3x6<f64>,
    /// d residual / d X (world point).
    pub jac_point: Matrix3<f64>,
    /// Point in camera coordinates.
    pub p_cam: Vector3<f64>,
}

/// Jacobian of the stereo projection `pi` w.r.t. the camera-frame point.
pub fn stereo_projection_jacobian(cam: &StereoCamera, p: &Vector3<f64>) -> Matrix3<f64> {
    let iz = 1.0 / p.z;
    let iz2 = iz * iz;
    Matrix3::new(
        cam.fx * iz,
        0.0,
        -cam.fx * p.x * iz2,
        0.0,
        cam.fy * iz,
        -cam.fy * p.y * iz2,
        cam.fx * iz,
        0.0,
        -cam.fx * p.x * iz2 + cam.bf() * iz2,
    )
}

/// Evaluates the stereo residual; `None` when the point is not in front of the camera.
pub fn stereo_residual(
    cam: &StereoCamera,
    t_cw: &Se3,
    x_world: &Vector3<f64>,
    obs: &StereoObservation,
) -> Option<StereoResidual> {
    let p = t_cw.rotation * x_world + t_cw.translation.vector;
    let pred = cam.project(&p)?;
    let residual = Vector3::new(
        pred.u_left - obs.u_left,
        pred.v - obs.v,
        pred.u_right - obs.u_right,
    );
    let jp = stereo_projection_jacobian(cam, &p);
    let mut dpose = Matrix3x6::zeros();
    dpose.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-hat(&p)));
    dpose
        .fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&Matrix3::identity());
    let r = t_cw.rotation.to_rotation_matrix();
    Some(StereoResidual {
        residual,
        jac_pose: jp * dpose,
        jac_point: jp * r.matrix(),
        p_cam: p,
    })
}

/// Chi-square 95 % threshold for 3 degrees of freedom (the stereo gate of ORB-SLAM2).
pub const CHI2_STEREO_95: f64 = 7.815;
/// Chi-square 95 % threshold for 2 degrees of freedom (monocular observations).
pub const CHI2_MONO_95: f64 = 5.991;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie::se3_exp;
    use nalgebra::Vector6;

    #[test]
    fn jacobians_match_finite_differences() {
        let cam = StereoCamera::kitti_00();
        let t = se3_exp(&Vector6::new(0.05, -0.1, 0.02, 0.3, -0.2, 1.0));
        let x = Vector3::new(2.0, -1.0, 15.0);
        let obs = StereoObservation {
            u_left: 700.0,
            v: 150.0,
            u_right: 680.0,
        };
        let r0 = stereo_residual(&cam, &t, &x, &obs).unwrap();
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let rp = stereo_residual(&cam, &(se3_exp(&d) * t), &x, &obs).unwrap();
            let rm = stereo_residual(&cam, &(se3_exp(&-d) * t), &x, &obs).unwrap();
            let fd = (rp.residual - rm.residual) / (2.0 * h);
            let an = r0.jac_pose.column(k);
            assert!(
                (fd - an).norm() < 1e-4 * (1.0 + an.norm()),
                "pose {k}: {fd} vs {an}"
            );
        }
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            let rp = stereo_residual(&cam, &t, &(x + d), &obs).unwrap();
            let rm = stereo_residual(&cam, &t, &(x - d), &obs).unwrap();
            let fd = (rp.residual - rm.residual) / (2.0 * h);
            let an = r0.jac_point.column(k);
            assert!(
                (fd - an).norm() < 1e-4 * (1.0 + an.norm()),
                "point {k}: {fd} vs {an}"
            );
        }
    }

    #[test]
    fn residual_is_zero_at_the_projection() {
        let cam = StereoCamera::kitti_00();
        let t = se3_exp(&Vector6::new(0.0, 0.2, 0.0, 1.0, 0.0, 0.0));
        let x = Vector3::new(-3.0, 1.0, 20.0);
        let obs = cam
            .project(&(t * nalgebra::Point3::from(x)).coords)
            .unwrap();
        let r = stereo_residual(&cam, &t, &x, &obs).unwrap();
        assert!(r.residual.norm() < 1e-9);
    }
}
