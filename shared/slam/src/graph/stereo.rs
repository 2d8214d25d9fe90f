//! Stereo reprojection factor `(u_l, v, u_r)` between a pose and a point.

use nfslam_geometry::{StereoCamera, StereoObservation, stereo_residual};

use super::{Factor, Linearization, Robust, Values, VarId};

/// Stereo observation of point `point` from pose `pose`, isotropic pixel noise `sigma`.
#[derive(Clone, Debug)]
pub struct StereoFactor {
    vars: [VarId; 2],
    /// Camera model.
    pub camera: StereoCamera,
    /// Measured observation.
    pub obs: StereoObservation,
    /// `1 / sigma` (ORB-SLAM2: `sigma = 1.2^octave` pixels).
    pub inv_sigma: f64,
    /// Robust kernel.
    pub kernel: Robust,
}

impl StereoFactor {
    /// A stereo factor with the given pose and point indices.
    pub fn new(
        pose: usize,
        point: usize,
        camera: StereoCamera,
        obs: StereoObservation,
        sigma: f64,
        kernel: Robust,
    ) -> Self {
        Self {
            vars: [VarId::Pose(pose), VarId::Point(point)],
            camera,
            obs,
            inv_sigma: 1.0 / sigma,
            kernel,
        }
    }
}

impl Factor for StereoFactor {
    fn variables(&self) -> &[VarId] {
        &self.vars
    }

    fn dim(&self) -> usize {
        3
    }

    fn linearize(&self, values: &Values) -> Option<Linearization> {
        let (VarId::Pose(i), VarId::Point(j)) = (self.vars[0], self.vars[1]) else {
            return None;
        };
        let r = stereo_residual(&self.camera, &values.poses[i], &values.points[j], &self.obs)?;
        let mut l = Linearization::new(3);
        let s = self.inv_sigma;
        for row in 0..3 {
            l.residual[row] = s * r.residual[row];
            for c in 0..6 {
                l.jacobians[0][row][c] = s * r.jac_pose[(row, c)];
            }
            for c in 0..3 {
                l.jacobians[1][row][c] = s * r.jac_point[(row, c)];
            }
        }
        Some(l)
    }

    fn chi2(&self, values: &Values) -> Option<f64> {
        let (VarId::Pose(i), VarId::Point(j)) = (self.vars[0], self.vars[1]) else {
            return None;
        };
        let t = &values.poses[i];
        let p = t.rotation * values.points[j] + t.translation.vector;
        let z = self.camera.project(&p)?;
        let e = [
            z.u_left - self.obs.u_left,
            z.v - self.obs.v,
            z.u_right - self.obs.u_right,
        ];
        Some((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) * self.inv_sigma * self.inv_sigma)
    }

    fn robust(&self) -> Robust {
        self.kernel
    }
}
