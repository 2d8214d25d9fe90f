//! Conversions between message structs and the geometry types.

use crate::{Pose, Sim3Pose, StereoCalibration};
use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use nfslam_geometry::{Se3, Sim3, StereoCamera};

/// Message pose from a rigid transform.
pub fn pose_from_se3(t: &Se3) -> Pose {
    let q = t.rotation.quaternion();
    Pose::new(
        q.i,
        q.j,
        q.k,
        q.w,
        t.translation.x,
        t.translation.y,
        t.translation.z,
    )
}

/// Rigid transform from a message pose (the quaternion is re-normalised).
pub fn se3_from_pose(p: &Pose) -> Se3 {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(p.qw(), p.qx(), p.qy(), p.qz()));
    Se3::from_parts(Translation3::new(p.tx(), p.ty(), p.tz()), q)
}

/// Message similarity from a Sim3 (`x = s R q + t`, as `T_world_object`).
pub fn sim3_pose_from_sim3(t: &Sim3) -> Sim3Pose {
    let q = t.isometry.rotation.quaternion();
    let tr = &t.isometry.translation;
    Sim3Pose::new(q.i, q.j, q.k, q.w, tr.x, tr.y, tr.z, t.scaling())
}

/// Sim3 from a message similarity (the quaternion is re-normalised); `None` when the scale is
/// not finite and positive or a value is not finite.
pub fn sim3_from_sim3_pose(p: &Sim3Pose) -> Option<Sim3> {
    let v = [
        p.qx(),
        p.qy(),
        p.qz(),
        p.qw(),
        p.tx(),
        p.ty(),
        p.tz(),
        p.scale(),
    ];
    if !v.iter().all(|x| x.is_finite()) || p.scale() <= 0.0 {
        return None;
    }
    let qn = Quaternion::new(p.qw(), p.qx(), p.qy(), p.qz());
    if qn.norm() < 1e-12 {
        return None;
    }
    let q = UnitQuaternion::from_quaternion(qn);
    Some(Sim3::from_parts(
        Translation3::new(p.tx(), p.ty(), p.tz()),
        q,
        p.scale(),
    ))
}

/// Message calibration from a stereo camera.
pub fn calibration_from_camera(c: &StereoCamera) -> StereoCalibration {
    StereoCalibration::new(c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.baseline)
}

/// Stereo camera from a message calibration.
pub fn camera_from_calibration(c: &StereoCalibration) -> StereoCamera {
    StereoCamera {
        width: c.width(),
        height: c.height(),
        fx: c.fx(),
        fy: c.fy(),
        cx: c.cx(),
        cy: c.cy(),
        baseline: c.baseline(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn pose_round_trip() {
        let t = Se3::new(Vector3::new(1.0, -2.0, 3.5), Vector3::new(0.1, -0.4, 0.25));
        let back = se3_from_pose(&pose_from_se3(&t));
        assert!((back.to_homogeneous() - t.to_homogeneous()).norm() < 1e-12);
    }

    #[test]
    fn sim3_round_trip_and_bad_scales() {
        let r = UnitQuaternion::from_scaled_axis(Vector3::new(0.2, -0.7, 0.1));
        let t = Sim3::from_parts(Translation3::new(4.0, 1.5, -20.0), r, 2.4);
        let m = sim3_pose_from_sim3(&t);
        let back = sim3_from_sim3_pose(&m).unwrap();
        let q = nalgebra::Point3::new(0.3, -0.5, 0.9);
        // x = s R q + t, independently.
        let want = r * q.coords * 2.4 + Vector3::new(4.0, 1.5, -20.0);
        assert!((back.transform_point(&q).coords - want).norm() < 1e-12);
        assert!((m.scale() - 2.4).abs() < 1e-15);
        for bad in [0.0, -1.0, f64::NAN] {
            let p = Sim3Pose::new(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, bad);
            assert!(sim3_from_sim3_pose(&p).is_none(), "scale {bad}");
        }
        let zero_q = Sim3Pose::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert!(sim3_from_sim3_pose(&zero_q).is_none());
    }

    #[test]
    fn calibration_round_trip() {
        let c = StereoCamera::kitti_00();
        assert_eq!(camera_from_calibration(&calibration_from_camera(&c)), c);
    }
}
