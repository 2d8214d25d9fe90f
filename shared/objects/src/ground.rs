//! The ground plane under an object, from the map (paper III-C: the box stands on it).
//!
//! The prior is the plane `camera_height` below the keyframe's camera, orthogonal to its y axis
//! (down in KITTI's camera frame). Map points around the object that lie in no instance mask and
//! near that prior are fitted by least squares (the normal from the smallest principal axis),
//! twice with a shrinking band; too few points, or a normal tilted more than
//! `max_tilt_deg` from the prior's, keep the prior.

use nalgebra::{Matrix3, Vector3};
use nfslam_geometry::Se3;

/// A plane `down . x = offset` with `down` the unit normal pointing into the ground.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// Unit normal pointing down (the object y axis of boxes standing on it).
    pub down: Vector3<f64>,
    /// `down . x` of the points on the plane.
    pub offset: f64,
}

impl Plane {
    /// Height of a point above the plane (positive above ground).
    pub fn height(&self, p: &Vector3<f64>) -> f64 {
        self.offset - self.down.dot(p)
    }

    /// Orthogonal projection onto the plane.
    pub fn project(&self, p: &Vector3<f64>) -> Vector3<f64> {
        p + self.down * self.height(p)
    }

    /// The prior plane: `camera_height` below the camera of `T_world_camera`, orthogonal to the
    /// camera's y axis.
    pub fn below_camera(t_wc: &Se3, camera_height: f64) -> Plane {
        let down = t_wc.rotation * Vector3::y();
        let c = t_wc.translation.vector;
        Plane {
            down,
            offset: down.dot(&c) + camera_height,
        }
    }
}

/// Settings of the ground estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundParams {
    /// Camera height above the road for the prior, metres (KITTI and the sim: 1.65).
    pub camera_height: f64,
    /// Points farther than this (horizontally) from the object are not used, metres.
    pub radius: f64,
    /// Half width of the first inlier band around the prior, metres.
    pub band: f64,
    /// Points needed to replace the prior.
    pub min_points: usize,
    /// Largest angle between the fitted and the prior normal, degrees.
    pub max_tilt_deg: f64,
}

impl Default for GroundParams {
    fn default() -> Self {
        Self {
            camera_height: 1.65,
            radius: 12.0,
            band: 0.3,
            min_points: 20,
            max_tilt_deg: 8.0,
        }
    }
}

/// Fits the ground near `center` from background map points `points`, starting from `prior`.
/// Returns the plane and the number of inliers it was fitted to (0: the prior was kept).
pub fn estimate_ground(
    points: &[Vector3<f64>],
    center: &Vector3<f64>,
    prior: &Plane,
    params: &GroundParams,
) -> (Plane, usize) {
    let near: Vec<Vector3<f64>> = points
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .filter(|p| {
            let d = *p - center;
            let horiz = d - prior.down * prior.down.dot(&d);
            horiz.norm() <= params.radius
        })
        .copied()
        .collect();
    let mut plane = *prior;
    let mut used = 0;
    for band in [params.band, params.band / 3.0] {
        let inl: Vec<&Vector3<f64>> = near
            .iter()
            .filter(|p| plane.height(p).abs() <= band)
            .collect();
        if inl.len() < params.min_points {
            break;
        }
        let mean = inl.iter().copied().sum::<Vector3<f64>>() / inl.len() as f64;
        let mut cov = Matrix3::zeros();
        for p in &inl {
            let d = *p - mean;
            cov += d * d.transpose();
        }
        let eig = cov.symmetric_eigen();
        let (k, _) = eig
            .eigenvalues
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1).then(a.0.cmp(&b.0)))
            .unwrap();
        let mut n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
        if n.dot(&prior.down) < 0.0 {
            n = -n;
        }
        if n.dot(&prior.down).clamp(-1.0, 1.0).acos().to_degrees() > params.max_tilt_deg {
            break;
        }
        plane = Plane {
            down: n,
            offset: n.dot(&mean),
        };
        used = inl.len();
    }
    (plane, used)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn a_tilted_road_is_recovered_from_points_and_clutter_is_ignored() {
        // Camera 1.65 m above a road tilted by 2 degrees about x; the prior assumes level.
        let t_wc = Se3::identity();
        let prior = Plane::below_camera(&t_wc, 1.65);
        assert!((prior.height(&Vector3::new(0.0, 1.65, 5.0))).abs() < 1e-12);
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 2f64.to_radians());
        let true_down = tilt * Vector3::y();
        let origin = Vector3::new(0.0, 1.60, 10.0);
        let mut pts = Vec::new();
        for i in 0..15 {
            for j in 0..15 {
                let (a, b) = (-7.0 + i as f64, 3.0 + j as f64);
                let e1 = tilt * Vector3::x();
                let e2 = tilt * Vector3::z();
                // Deterministic +-2 cm roughness.
                let n = 0.02 * (((i * 7 + j * 3) % 5) as f64 - 2.0) / 2.0;
                pts.push(origin + a * e1 + (b - 10.0) * e2 + n * true_down);
            }
        }
        // A car body and a facade: far from the plane.
        for k in 0..40 {
            pts.push(Vector3::new(2.0 + 0.05 * k as f64, 0.6, 12.0));
            pts.push(Vector3::new(-8.0, -2.0 + 0.1 * k as f64, 10.0));
        }
        let (plane, used) = estimate_ground(
            &pts,
            &Vector3::new(0.0, 1.0, 10.0),
            &prior,
            &Default::default(),
        );
        assert!(used >= 150, "{used}");
        assert!(plane.down.angle(&true_down).to_degrees() < 0.2);
        assert!(plane.height(&origin).abs() < 0.02);
        // Too few points keep the prior.
        let (p2, used2) =
            estimate_ground(&pts[..5], &Vector3::zeros(), &prior, &Default::default());
        assert_eq!((p2, used2), (prior, 0));
        // A camera rolled by 90 degrees has its own down.
        let rolled = Se3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        let pr = Plane::below_camera(&rolled, 1.0);
        assert!((pr.down - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!(
            (pr.project(&Vector3::new(5.0, 2.0, 3.0)) - Vector3::new(0.0, 2.0, 3.0)).norm() < 1e-12
        );
    }
}
