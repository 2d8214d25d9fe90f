//! Oriented 3D boxes in the object-frame convention (x forward, y down, z left, origin at the
//! box centre), their projection into a camera, and their overlap.

use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use nfslam_eval::objects::box3d::{convex_intersection, polygon_area};
use nfslam_geometry::{Se3, Sim3, StereoCamera};

/// Normalisation scale of a box: `s = 1.05 |half extents|` (ARCHITECTURE.md; the shape lies in
/// the unit sphere of the decoder frame).
pub fn normalisation_scale(dimensions: &Vector3<f64>) -> f64 {
    1.05 * (0.5 * dimensions).norm()
}

/// An oriented box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Box3 {
    /// Centre in world coordinates.
    pub center: Vector3<f64>,
    /// Object axes in the world (columns: x forward, y down, z left).
    pub rotation: UnitQuaternion<f64>,
    /// `(length, height, width)` along object (x, y, z), metres.
    pub dimensions: Vector3<f64>,
}

impl Box3 {
    /// A box from a heading (unit object x in the world), the down direction (object y) and
    /// dimensions; the heading is made orthogonal to `down`.
    pub fn from_axes(
        center: Vector3<f64>,
        forward: Vector3<f64>,
        down: Vector3<f64>,
        dimensions: Vector3<f64>,
    ) -> Option<Box3> {
        let y = down.try_normalize(1e-12)?;
        let x = (forward - y * y.dot(&forward)).try_normalize(1e-9)?;
        let z = x.cross(&y);
        let m = Matrix3::from_columns(&[x, y, z]);
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
        Some(Box3 {
            center,
            rotation,
            dimensions,
        })
    }

    /// The box of a `T_world_object` with given dimensions.
    pub fn from_pose(pose: &Sim3, dimensions: Vector3<f64>) -> Box3 {
        Box3 {
            center: pose.isometry.translation.vector,
            rotation: pose.isometry.rotation,
            dimensions,
        }
    }

    /// Half extents.
    pub fn half(&self) -> Vector3<f64> {
        0.5 * self.dimensions
    }

    /// `T_world_object` in the normalised-frame convention (`x_world = s R q + t`).
    pub fn t_world_object(&self) -> Sim3 {
        Sim3::from_parts(
            self.center.into(),
            self.rotation,
            normalisation_scale(&self.dimensions),
        )
    }

    /// Rigid object -> world transform (metres, no scale).
    pub fn pose(&self) -> Se3 {
        Se3::from_parts(self.center.into(), self.rotation)
    }

    /// A world point in object coordinates (metres).
    pub fn to_object(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.inverse() * (p - self.center)
    }

    /// Whether a world point lies inside the box grown by `margin` on every side.
    pub fn contains(&self, p: &Vector3<f64>, margin: f64) -> bool {
        let q = self.to_object(p);
        let h = self.half();
        (0..3).all(|i| q[i].abs() <= h[i] + margin)
    }

    /// Euclidean distance from a world point to the box (0 inside).
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        let q = self.to_object(p);
        let h = self.half();
        Vector3::from_fn(|i, _| (q[i].abs() - h[i]).max(0.0)).norm()
    }

    /// The 8 corners in world coordinates.
    pub fn corners(&self) -> [Vector3<f64>; 8] {
        let h = self.half();
        let mut out = [Vector3::zeros(); 8];
        for (k, c) in out.iter_mut().enumerate() {
            let s = Vector3::new(
                if k & 1 == 0 { -1.0 } else { 1.0 },
                if k & 2 == 0 { -1.0 } else { 1.0 },
                if k & 4 == 0 { -1.0 } else { 1.0 },
            );
            *c = self.center + self.rotation * h.component_mul(&s);
        }
        out
    }

    /// Whether every value is finite and the dimensions are positive.
    pub fn is_valid(&self) -> bool {
        self.center.iter().all(|v| v.is_finite())
            && self.rotation.coords.iter().all(|v| v.is_finite())
            && self.dimensions.iter().all(|v| v.is_finite() && *v > 0.0)
    }

    /// Volume in cubic metres.
    pub fn volume(&self) -> f64 {
        self.dimensions.x * self.dimensions.y * self.dimensions.z
    }
}

/// The image rectangle `[u_min, v_min, u_max, v_max]` of a box projected into a camera with
/// pose `T_cw`, or `None` when a corner is behind (or too close to) the camera.
pub fn project_box(b: &Box3, t_cw: &Se3, camera: &StereoCamera) -> Option<[f64; 4]> {
    let mut r = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for c in b.corners() {
        let p = t_cw * Point3::from(c);
        if p.z.is_nan() || p.z <= 0.1 {
            return None;
        }
        let u = camera.fx * p.x / p.z + camera.cx;
        let v = camera.fy * p.y / p.z + camera.cy;
        r = [r[0].min(u), r[1].min(v), r[2].max(u), r[3].max(v)];
    }
    Some(r)
}

/// Footprint of a box on the plane orthogonal to `up_axis` (a unit vector), in the basis
/// `(e1, e2)` of that plane, corners in order.
fn footprint(b: &Box3, e1: &Vector3<f64>, e2: &Vector3<f64>) -> [[f64; 2]; 4] {
    let r = b.rotation.to_rotation_matrix();
    let (x, z) = (
        r.matrix().column(0) * b.half().x,
        r.matrix().column(2) * b.half().z,
    );
    let mut out = [[0.0; 2]; 4];
    for (k, (sx, sz)) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)]
        .into_iter()
        .enumerate()
    {
        let c = b.center + sx * x + sz * z;
        out[k] = [c.dot(e1), c.dot(e2)];
    }
    out
}

/// Bird's-eye-view and 3D overlap of two boxes whose y axes are (nearly) the same `down`
/// direction (boxes standing on one ground plane, which need not be the world's x-z plane as
/// in `nfslam_eval::objects::OrientedBox`): `(bev_iou, iou_3d)`. The footprints are
/// intersected exactly on the plane orthogonal to `down`; heights overlap along `down`.
pub fn overlap(a: &Box3, b: &Box3, down: &Vector3<f64>) -> (f64, f64) {
    let Some(n) = down.try_normalize(1e-12) else {
        return (0.0, 0.0);
    };
    if !a.is_valid() || !b.is_valid() {
        return (0.0, 0.0);
    }
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::z()
    };
    let e1 = n.cross(&helper).normalize();
    let e2 = n.cross(&e1);
    // Counter-clockwise footprints, intersected exactly (nfslam-eval's polygon clipping).
    let ccw = |mut f: [[f64; 2]; 4]| {
        if polygon_area(&f) < 0.0 {
            f.reverse();
        }
        f
    };
    let (fa, fb) = (ccw(footprint(a, &e1, &e2)), ccw(footprint(b, &e1, &e2)));
    let inter = polygon_area(&convex_intersection(&fa, &fb)).abs();
    let (aa, ab) = (polygon_area(&fa).abs(), polygon_area(&fb).abs());
    let bev = inter / (aa + ab - inter).max(1e-12);
    let (ca, cb) = (a.center.dot(&n), b.center.dot(&n));
    let ha = a.half().y;
    let hb = b.half().y;
    let dh = ((ca + ha).min(cb + hb) - (ca - ha).max(cb - hb)).max(0.0);
    let vi = inter * dh;
    let iou = vi / (aa * 2.0 * ha + ab * 2.0 * hb - vi).max(1e-12);
    (bev, iou)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn car(x: f64, z: f64, yaw: f64) -> Box3 {
        let f = Vector3::new(yaw.cos(), 0.0, -yaw.sin());
        Box3::from_axes(
            Vector3::new(x, 0.8, z),
            f,
            Vector3::y(),
            Vector3::new(4.0, 1.5, 2.0),
        )
        .unwrap()
    }

    #[test]
    fn axes_follow_the_object_frame_convention() {
        let b = car(1.0, 10.0, 0.0);
        let r = b.rotation.to_rotation_matrix();
        // x forward = world x, y down = world y, z left = x cross y = world z.
        assert!((r.matrix() - Matrix3::identity()).norm() < 1e-12);
        let s = b.t_world_object();
        let q = Point3::new(0.5 / s.scaling(), 0.0, 0.0);
        let w = s * q;
        assert!((w.coords - Vector3::new(1.5, 0.8, 10.0)).norm() < 1e-12);
        assert!((s.scaling() - 1.05 * Vector3::<f64>::new(2.0, 0.75, 1.0).norm()).abs() < 1e-12);
        assert!(b.contains(&Vector3::new(2.9, 1.5, 10.9), 0.0));
        assert!(!b.contains(&Vector3::new(3.1, 0.8, 10.0), 0.0));
        assert!((b.distance(&Vector3::new(4.0, 0.8, 10.0)) - 1.0).abs() < 1e-12);
        assert_eq!(b.corners().len(), 8);
    }

    #[test]
    fn overlap_matches_closed_forms() {
        let a = car(0.0, 10.0, 0.0);
        let (bev, iou) = overlap(&a, &a, &Vector3::y());
        assert!((bev - 1.0).abs() < 1e-12 && (iou - 1.0).abs() < 1e-12);
        // Shifted by 1 m along x: intersection 3 x 2 of two 4 x 2 footprints.
        let b = car(1.0, 10.0, 0.0);
        let (bev, iou) = overlap(&a, &b, &Vector3::y());
        assert!((bev - 6.0 / 10.0).abs() < 1e-12, "{bev}");
        assert!((iou - 6.0 / 10.0).abs() < 1e-12, "{iou}");
        // Rotated by 90 degrees about the centre: the 2 x 2 square in the middle.
        let c = car(0.0, 10.0, std::f64::consts::FRAC_PI_2);
        let (bev, _) = overlap(&a, &c, &Vector3::y());
        assert!((bev - 4.0 / 12.0).abs() < 1e-9, "{bev}");
        // Half the height: 3D IoU halves the volume overlap.
        let mut d = a;
        d.center.y += 0.75;
        let (_, iou) = overlap(&a, &d, &Vector3::y());
        assert!((iou - 1.0 / 3.0).abs() < 1e-12, "{iou}");
        // Disjoint and degenerate boxes.
        assert_eq!(overlap(&a, &car(10.0, 10.0, 0.3), &Vector3::y()).0, 0.0);
        let mut bad = a;
        bad.dimensions.x = f64::NAN;
        assert_eq!(overlap(&a, &bad, &Vector3::y()), (0.0, 0.0));
    }

    #[test]
    fn projection_encloses_the_corners_and_rejects_boxes_behind() {
        let cam = StereoCamera::kitti_00();
        let b = car(0.0, 10.0, 0.4);
        let r = project_box(&b, &Se3::identity(), &cam).unwrap();
        for c in b.corners() {
            let u = cam.fx * c.x / c.z + cam.cx;
            assert!(u >= r[0] - 1e-9 && u <= r[2] + 1e-9);
        }
        assert!(r[0] < cam.cx && r[2] > cam.cx);
        assert!(project_box(&car(0.0, -10.0, 0.0), &Se3::identity(), &cam).is_none());
        assert!(project_box(&car(0.0, 1.0, 0.0), &Se3::identity(), &cam).is_none());
    }
}
