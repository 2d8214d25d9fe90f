//! Rectified pinhole stereo camera.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// A rectified stereo pair: identical pinhole intrinsics, the right camera displaced by
/// `baseline` metres along +x of the left camera.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StereoCamera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x in pixels.
    pub fx: f64,
    /// Focal length along y in pixels.
    pub fy: f64,
    /// Principal point x in pixels.
    pub cx: f64,
    /// Principal point y in pixels.
    pub cy: f64,
    /// Distance between the optical centres in metres (positive).
    pub baseline: f64,
}

/// A point seen by a rectified stereo camera: left pixel and right-image column.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoObservation {
    /// Left image column.
    pub u_left: f64,
    /// Left (and right) image row.
    pub v: f64,
    /// Right image column.
    pub u_right: f64,
}

impl StereoCamera {
    /// KITTI odometry sequences 00-02: 1241x376, fx 718.856, baseline 0.5372 m.
    pub fn kitti_00() -> Self {
        Self {
            width: 1241,
            height: 376,
            fx: 718.856,
            fy: 718.856,
            cx: 607.1928,
            cy: 185.2157,
            baseline: 386.1448 / 718.856,
        }
    }

    /// `fx * baseline`, the disparity of a point at one metre depth.
    pub fn bf(&self) -> f64 {
        self.fx * self.baseline
    }

    /// The intrinsic matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Projects a point in left-camera coordinates; `None` when it is not in front (z <= 0).
    pub fn project(&self, p: &Vector3<f64>) -> Option<StereoObservation> {
        if p.z <= 0.0 {
            return None;
        }
        let inv_z = 1.0 / p.z;
        let u_left = self.fx * p.x * inv_z + self.cx;
        let v = self.fy * p.y * inv_z + self.cy;
        Some(StereoObservation {
            u_left,
            v,
            u_right: u_left - self.bf() * inv_z,
        })
    }

    /// Back-projects a left pixel at a given depth (z) into left-camera coordinates.
    pub fn backproject(&self, u: f64, v: f64, depth: f64) -> Vector3<f64> {
        Vector3::new(
            (u - self.cx) * depth / self.fx,
            (v - self.cy) * depth / self.fy,
            depth,
        )
    }

    /// Depth from disparity `u_left - u_right`; `None` for non-positive disparity.
    pub fn depth_from_disparity(&self, disparity: f64) -> Option<f64> {
        (disparity > 0.0).then(|| self.bf() / disparity)
    }

    /// Triangulates a stereo observation into left-camera coordinates.
    pub fn triangulate(&self, obs: &StereoObservation) -> Option<Vector3<f64>> {
        let depth = self.depth_from_disparity(obs.u_left - obs.u_right)?;
        Some(self.backproject(obs.u_left, obs.v, depth))
    }

    /// Whether a pixel lies inside the image.
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= -0.5 && v >= -0.5 && u < self.width as f64 - 0.5 && v < self.height as f64 - 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_then_triangulate_is_identity() {
        let cam = StereoCamera::kitti_00();
        let p = Vector3::new(1.5, -0.7, 12.3);
        let obs = cam.project(&p).unwrap();
        let q = cam.triangulate(&obs).unwrap();
        assert!((p - q).norm() < 1e-9, "{p} vs {q}");
        assert!((cam.bf() - 386.1448).abs() < 1e-9);
    }

    #[test]
    fn points_behind_are_rejected() {
        let cam = StereoCamera::kitti_00();
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(cam.depth_from_disparity(0.0).is_none());
    }
}
