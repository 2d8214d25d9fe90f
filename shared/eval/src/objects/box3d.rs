//! Oriented 3D boxes of vehicles and their exact 3D IoU.
//!
//! A box stands upright: its height runs along the frame's y axis (down, as in KITTI camera and
//! world frames) and it turns about y by `yaw`, KITTI's `rotation_y` (object x axis
//! `(cos yaw, 0, -sin yaw)`, object z axis `(sin yaw, 0, cos yaw)`; see ARCHITECTURE.md,
//! "Objects: agreed interfaces"). The 3D IoU is then exact: the area of the intersection of the
//! two footprints in the ground plane (x, z) (convex polygon clipping) times the overlap of the
//! two height intervals, over the union of the volumes (as the KITTI 3D benchmark and the
//! paper's Table III compute it).

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

/// An upright oriented box: centre, yaw about the vertical y axis, dimensions.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct OrientedBox {
    /// Box centre (metres).
    pub center: [f64; 3],
    /// Rotation about y (KITTI `rotation_y`), radians.
    pub yaw: f64,
    /// (length along object x, height along y, width along object z), metres.
    pub dimensions: [f64; 3],
}

/// Yaw (about y) of a rotation whose object x axis is its first column: the angle of that axis
/// projected into the ground plane (x, z), in KITTI's `rotation_y` sense.
pub fn yaw_of(r: &Matrix3<f64>) -> f64 {
    let x = r.column(0);
    (-x[2]).atan2(x[0])
}

/// `a - b` wrapped into (-pi, pi].
pub fn angle_difference(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d - std::f64::consts::TAU
    } else {
        d
    }
}

fn cross2(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Signed area of a polygon in (x, z) (shoelace; positive when counter-clockwise in x-z).
pub fn polygon_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    if n < 3 {
        return 0.0;
    }
    0.5 * (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum::<f64>()
}

/// Intersection of two convex polygons, both counter-clockwise (Sutherland-Hodgman: `subject`
/// clipped by each edge of `clip`). Exact up to rounding; empty when they do not overlap.
pub fn convex_intersection(subject: &[[f64; 2]], clip: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out: Vec<[f64; 2]> = subject.to_vec();
    let m = clip.len();
    for i in 0..m {
        if out.is_empty() {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % m]);
        let input = std::mem::take(&mut out);
        let k = input.len();
        for j in 0..k {
            let (p, q) = (input[j], input[(j + 1) % k]);
            let (sp, sq) = (cross2(a, b, p), cross2(a, b, q));
            let (pin, qin) = (sp >= 0.0, sq >= 0.0);
            if pin {
                out.push(p);
            }
            if pin != qin {
                let t = sp / (sp - sq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
    }
    out
}

impl OrientedBox {
    /// A box from a centre, a rotation (its y axis should be vertical; only the yaw of its x
    /// axis is kept) and dimensions (length, height, width).
    pub fn from_rotation(center: Vector3<f64>, r: &Matrix3<f64>, dimensions: [f64; 3]) -> Self {
        OrientedBox {
            center: [center.x, center.y, center.z],
            yaw: yaw_of(r),
            dimensions,
        }
    }

    /// Rotation of the box (about y by `yaw`).
    pub fn rotation(&self) -> Matrix3<f64> {
        let (s, c) = self.yaw.sin_cos();
        Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
    }

    /// Volume in cubic metres.
    pub fn volume(&self) -> f64 {
        let [l, h, w] = self.dimensions;
        (l * h * w).max(0.0)
    }

    /// Footprint corners in the ground plane (x, z), counter-clockwise (positive
    /// [`polygon_area`]).
    pub fn footprint(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let ex = [c, -s]; // object x in (x, z)
        let ez = [s, c]; // object z in (x, z)
        let (hl, hw) = (0.5 * self.dimensions[0], 0.5 * self.dimensions[2]);
        let at = |a: f64, b: f64| {
            [
                self.center[0] + a * hl * ex[0] + b * hw * ez[0],
                self.center[2] + a * hl * ex[1] + b * hw * ez[1],
            ]
        };
        let mut p = [at(1.0, 1.0), at(-1.0, 1.0), at(-1.0, -1.0), at(1.0, -1.0)];
        if polygon_area(&p) < 0.0 {
            p.reverse();
        }
        p
    }

    /// Whether `p` lies inside the box (boundary included).
    pub fn contains(&self, p: [f64; 3]) -> bool {
        let q = self.to_local(p);
        (0..3).all(|k| q[k].abs() <= 0.5 * self.dimensions[k])
    }

    /// `p` in the box frame (object x forward, y down, z left; origin at the centre).
    pub fn to_local(&self, p: [f64; 3]) -> [f64; 3] {
        let d = Vector3::new(
            p[0] - self.center[0],
            p[1] - self.center[1],
            p[2] - self.center[2],
        );
        let q = self.rotation().transpose() * d;
        [q.x, q.y, q.z]
    }

    /// Overlap of the height intervals along y, metres.
    pub fn height_overlap(&self, other: &OrientedBox) -> f64 {
        let (a0, a1) = (
            self.center[1] - 0.5 * self.dimensions[1],
            self.center[1] + 0.5 * self.dimensions[1],
        );
        let (b0, b1) = (
            other.center[1] - 0.5 * other.dimensions[1],
            other.center[1] + 0.5 * other.dimensions[1],
        );
        (a1.min(b1) - a0.max(b0)).max(0.0)
    }

    /// Volume of the intersection: footprint intersection area times height overlap.
    pub fn intersection_volume(&self, other: &OrientedBox) -> f64 {
        let h = self.height_overlap(other);
        if h <= 0.0 {
            return 0.0;
        }
        // Quick reject on the circumscribed circles.
        let r = |b: &OrientedBox| 0.5 * b.dimensions[0].hypot(b.dimensions[2]);
        let d = (self.center[0] - other.center[0]).hypot(self.center[2] - other.center[2]);
        if d > r(self) + r(other) {
            return 0.0;
        }
        let poly = convex_intersection(&self.footprint(), &other.footprint());
        polygon_area(&poly).max(0.0) * h
    }

    /// Exact 3D IoU in [0, 1]; 0 when either box has no volume.
    pub fn iou(&self, other: &OrientedBox) -> f64 {
        let (va, vb) = (self.volume(), other.volume());
        if va <= 0.0 || vb <= 0.0 {
            return 0.0;
        }
        let i = self.intersection_volume(other);
        (i / (va + vb - i)).clamp(0.0, 1.0)
    }

    /// Distance between the centres, metres.
    pub fn center_distance(&self, other: &OrientedBox) -> f64 {
        let d = [
            self.center[0] - other.center[0],
            self.center[1] - other.center[1],
            self.center[2] - other.center[2],
        ];
        (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
    }

    /// Absolute yaw difference in [0, pi], radians.
    pub fn yaw_error(&self, other: &OrientedBox) -> f64 {
        angle_difference(self.yaw, other.yaw).abs()
    }

    /// Yaw difference up to the car's front/back symmetry, in [0, pi/2]: a box turned by pi is
    /// the same box, so this is the orientation error the 3D IoU sees.
    pub fn yaw_error_symmetric(&self, other: &OrientedBox) -> f64 {
        let e = self.yaw_error(other);
        e.min(std::f64::consts::PI - e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn car(center: [f64; 3], yaw: f64) -> OrientedBox {
        OrientedBox {
            center,
            yaw,
            dimensions: [4.2, 1.5, 1.8],
        }
    }

    /// IoU by Monte-Carlo over the bounding cube of both boxes (stratified: one point per cell
    /// of a jittered grid), for an estimate independent of the polygon clipping.
    fn iou_monte_carlo(a: &OrientedBox, b: &OrientedBox, per_axis: usize, seed: u64) -> f64 {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for bx in [a, b] {
            let r = 0.5 * bx.dimensions[0].hypot(bx.dimensions[2]);
            let ext = [r, 0.5 * bx.dimensions[1], r];
            for k in 0..3 {
                lo[k] = lo[k].min(bx.center[k] - ext[k]);
                hi[k] = hi[k].max(bx.center[k] + ext[k]);
            }
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (mut inter, mut union) = (0u64, 0u64);
        let n = per_axis as f64;
        for i in 0..per_axis {
            for j in 0..per_axis {
                for k in 0..per_axis {
                    let u = [
                        (i as f64 + rng.random::<f64>()) / n,
                        (j as f64 + rng.random::<f64>()) / n,
                        (k as f64 + rng.random::<f64>()) / n,
                    ];
                    let p = [0, 1, 2].map(|d| lo[d] + u[d] * (hi[d] - lo[d]));
                    let (ia, ib) = (a.contains(p), b.contains(p));
                    inter += (ia && ib) as u64;
                    union += (ia || ib) as u64;
                }
            }
        }
        inter as f64 / union as f64
    }

    #[test]
    fn identical_boxes_have_iou_one() {
        for yaw in [0.0, 0.3, -2.0, std::f64::consts::PI] {
            let b = car([1.0, 0.9, 12.0], yaw);
            assert!((b.iou(&b) - 1.0).abs() < 1e-12, "yaw {yaw}: {}", b.iou(&b));
        }
        // A box turned by pi is the same box.
        let (a, b) = (
            car([0.0; 3], 0.4),
            car([0.0; 3], 0.4 + std::f64::consts::PI),
        );
        assert!((a.iou(&b) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn disjoint_boxes_have_iou_zero() {
        let a = car([0.0, 0.0, 0.0], 0.0);
        // Apart in the ground plane, touching corners included.
        assert_eq!(a.iou(&car([4.2, 0.0, 0.0], 0.0)), 0.0);
        assert_eq!(a.iou(&car([10.0, 0.0, 3.0], 1.0)), 0.0);
        // Same footprint, stacked (no height overlap).
        assert_eq!(a.iou(&car([0.0, -1.6, 0.0], 0.0)), 0.0);
        // Footprints that overlap only in their circumscribed circles.
        assert_eq!(a.iou(&car([0.0, 0.0, 2.0], 0.0)), 0.0);
        // Degenerate box.
        let flat = OrientedBox {
            dimensions: [4.0, 0.0, 2.0],
            ..a
        };
        assert_eq!(a.iou(&flat), 0.0);
    }

    #[test]
    fn axis_aligned_shift_has_the_closed_form_iou() {
        let a = car([0.0, 0.0, 0.0], 0.0);
        // Shift by d along the length: overlap (l - d) / (l + d).
        for d in [0.1, 0.5, 1.0, 2.0] {
            let b = car([d, 0.0, 0.0], 0.0);
            let want = (4.2 - d) / (4.2 + d);
            assert!(
                (a.iou(&b) - want).abs() < 1e-12,
                "{d}: {} vs {want}",
                a.iou(&b)
            );
        }
        // Height shift by d: (h - d) / (h + d).
        let b = car([0.0, 0.3, 0.0], 0.0);
        assert!((a.iou(&b) - 1.2 / 1.8).abs() < 1e-12);
    }

    #[test]
    fn rotated_overlaps_agree_with_monte_carlo() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        let mut cases = vec![
            (
                car([0.0; 3], 0.0),
                car([0.0; 3], std::f64::consts::FRAC_PI_4),
            ),
            (car([0.0; 3], 0.2), car([0.7, 0.2, -0.4], 1.1)),
            (car([0.0; 3], 0.0), car([1.5, -0.3, 0.9], 0.5)),
        ];
        for _ in 0..3 {
            let a = OrientedBox {
                center: [0.0, 0.0, 0.0],
                yaw: rng.random_range(-3.0..3.0),
                dimensions: [
                    rng.random_range(3.5..5.0),
                    rng.random_range(1.3..1.9),
                    rng.random_range(1.6..2.0),
                ],
            };
            let b = OrientedBox {
                center: [
                    rng.random_range(-1.5..1.5),
                    rng.random_range(-0.4..0.4),
                    rng.random_range(-1.0..1.0),
                ],
                yaw: rng.random_range(-3.0..3.0),
                dimensions: [
                    rng.random_range(3.5..5.0),
                    rng.random_range(1.3..1.9),
                    rng.random_range(1.6..2.0),
                ],
            };
            cases.push((a, b));
        }
        for (i, (a, b)) in cases.iter().enumerate() {
            let exact = a.iou(b);
            assert!(
                exact > 0.05 && exact < 0.99,
                "case {i} is a real partial overlap: {exact}"
            );
            // 160^3 = 4.1 M stratified samples: standard error well below 1e-3.
            let mc = iou_monte_carlo(a, b, 160, i as u64);
            assert!(
                (exact - mc).abs() < 1e-3,
                "case {i}: exact {exact} vs MC {mc}"
            );
            assert!((exact - b.iou(a)).abs() < 1e-12, "symmetric");
        }
    }

    #[test]
    fn yaw_of_rotation_and_errors() {
        let b = car([0.0; 3], 0.7);
        assert!((yaw_of(&b.rotation()) - 0.7).abs() < 1e-12);
        let x = b.rotation().column(0).into_owned();
        assert!((x - Vector3::new(0.7f64.cos(), 0.0, -0.7f64.sin())).norm() < 1e-12);
        let c = car([3.0, 4.0, 0.0], 0.7 + std::f64::consts::PI - 0.1);
        assert!((b.center_distance(&c) - 5.0).abs() < 1e-12);
        assert!((b.yaw_error(&c) - (std::f64::consts::PI - 0.1)).abs() < 1e-12);
        assert!((b.yaw_error_symmetric(&c) - 0.1).abs() < 1e-12);
        assert!((angle_difference(3.0, -3.0) - (6.0 - std::f64::consts::TAU)).abs() < 1e-12);
    }

    #[test]
    fn contains_and_local_frame() {
        let b = car([1.0, 0.0, 2.0], std::f64::consts::FRAC_PI_2);
        // Yaw pi/2: object x = (0, 0, -1) in (x, y, z).
        let front = [1.0, 0.0, 2.0 - 2.0];
        let q = b.to_local(front);
        assert!((q[0] - 2.0).abs() < 1e-12 && q[1].abs() < 1e-12 && q[2].abs() < 1e-12);
        assert!(b.contains(front));
        assert!(!b.contains([1.0, 0.0, 2.0 - 2.2]));
    }
}
