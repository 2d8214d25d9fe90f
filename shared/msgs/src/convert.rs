//! Conversions between message structs and the geometry types.

use crate::{Pose, StereoCalibration};
use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use nfslam_geometry::{Se3, StereoCamera};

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
    fn calibration_round_trip() {
        let c = StereoCamera::kitti_00();
        assert_eq!(camera_from_calibration(&calibration_from_camera(&c)), c);
    }
}
