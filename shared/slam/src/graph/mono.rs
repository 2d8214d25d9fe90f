//! Monocular reprojection factor `(u_l, v)` between a pose and a point, for features without
//! a stereo match.

use nfslam_geometry::{StereoCamera, StereoObservation, stereo_residual};

use super::{Factor, Linearization, Robust, Values, VarId};

/// Left-image observation of point `point` from pose `pose`, isotropic pixel noise `sigma`.
#[derive(Clone, Debug)]
pub struct MonoFactor {
    vars: [VarId; 2],
    /// Camera model (only the left intrinsics are used).
    pub camera: StereoCamera,
    /// Measured left pixel.
    pub uv: [f64; 2],
    /// `1 / sigma`.
    pub inv_sigma: f64,
    /// Robust kernel.
    pub kernel: Robust,
}

impl MonoFactor {
    /// A mono factor with the given pose and point indices.
    pub fn new(
        pose: usize,
        point: usize,
        camera: StereoCamera,
        uv: [f64; 2],
        sigma: f64,
        kernel: Robust,
    ) -> Self {
        Self {
            vars: [VarId::Pose(pose), VarId::Point(point)],
            camera,
            uv,
            inv_sigma: 1.0 / sigma,
            kernel,
        }
    }
}

impl Factor for MonoFactor {
    fn variables(&self) -> &[VarId] {
        &self.vars
    }

    fn dim(&self) -> usize {
        2
    }

    fn linearize(&self, values: &Values) -> Option<Linearization> {
        let (VarId::Pose(i), VarId::Point(j)) = (self.vars[0], self.vars[1]) else {
            return None;
        };
        let obs = StereoObservation {
            u_left: self.uv[0],
            v: self.uv[1],
            u_right: 0.0,
        };
        // The first two rows of the stereo residual are the mono residual.
        let r = stereo_residual(&self.camera, &values.poses[i], &values.points[j], &obs)?;
        let mut l = Linearization::new(2);
        let s = self.inv_sigma;
        for row in 0..2 {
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
        let e = [z.u_left - self.uv[0], z.v - self.uv[1]];
        Some((e[0] * e[0] + e[1] * e[1]) * self.inv_sigma * self.inv_sigma)
    }

    fn robust(&self) -> Robust {
        self.kernel
    }
}
