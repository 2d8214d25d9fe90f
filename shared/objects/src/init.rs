//! 3D box initialisation (paper III-C): the stereo method of Li et al. 2018 with the viewpoint
//! classifier replaced by a discretised PCA orientation of the object's points.
//!
//! 1. The box stands on the ground plane ([`crate::ground`]): its y axis is the plane's down
//!    normal and its bottom face lies on the plane.
//! 2. Yaw: the principal axis of the object's points projected on the ground, discretised to
//!    `yaw_step` bins. A partial view (only the rear, or one side) makes the principal axis
//!    ambiguous, so the candidates are the bins around the principal axis *and* around its
//!    perpendicular.
//!    The hint's direction (the road's, for a camera driving along it) and its perpendicular
//!    are candidates too: with a handful of points the principal axis is noise.
//! 3. Per candidate, the box is refined by the best fit of its projection to the 2D boxes of the
//!    sub-graph's keyframes (Li et al.'s edge constraints: each image edge of the detection is
//!    the extreme projection of a box corner), with the points on the box's visible faces and
//!    the dimensions near the class prior; parameters: centre on the ground (2), yaw, length,
//!    width, height; Levenberg-Marquardt on robust residuals. Visible points lie on the side
//!    faces a camera faces: each point is assigned the nearest such face (within
//!    `face_reach`) and its distance to that face's plane is a residual both ways, so the
//!    faces pass through the noisy points rather than enclosing them (a point that must only
//!    be inside the box drags the near faces to the points nearest the camera and grows the
//!    box to the depth noise's envelope); along the other axes a point only has to be inside.
//!    The faces are assigned from the candidate's first guess, then again from its fit, which
//!    is refined once more.
//!    The refined candidates are ranked by their cost plus a weak yaw prior towards the
//!    hint's direction, either heading (parked and passing cars mostly line up with the
//!    road): `(sin(yaw - yaw_hint) / sin(yaw_prior))^2`, at most 8.5 at 20 degrees, a few
//!    points' worth. It decides between a box and the same box turned by 90 degrees when the
//!    points and edges cannot (an occluded car seen from one side), is outweighed by the data
//!    of a well-observed car parked at an angle, and moves no candidate (it is not part of
//!    the refinement).
//!    Detection edges at the image border (truncated) or next to a nearer instance (occluded)
//!    constrain nothing and are left out by the caller ([`BoxView::edges`]).
//! 4. The lowest ranked cost wins; the heading sign (a box is symmetric) points along `heading_hint`.
//!
//! The result is `T_world_object` in the normalised-frame convention ([`Box3::t_world_object`]).

use nalgebra::{DMatrix, DVector, Vector2, Vector3};
use nfslam_geometry::{Se3, StereoCamera};

use crate::box3d::{Box3, project_box};
use crate::ground::Plane;

/// Dimensions prior of a class: `(length, height, width)` means and standard deviations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClassPrior {
    /// Mean `(length, height, width)`, metres.
    pub mean: Vector3<f64>,
    /// Standard deviation of each, metres.
    pub sigma: Vector3<f64>,
}

impl ClassPrior {
    /// Cars (KITTI-MOTS class 1): a compromise of KITTI's mean car (3.9 x 1.5 x 1.6 m) and
    /// the procedural family's (4.6 x 1.6 x 1.8 m), loose enough for vans.
    pub fn car() -> Self {
        Self {
            mean: Vector3::new(4.3, 1.55, 1.78),
            sigma: Vector3::new(0.5, 0.2, 0.12),
        }
    }

    /// The prior of a detector class (cars for every vehicle class; 2 = pedestrian).
    pub fn for_class(class_id: u16) -> Self {
        match class_id {
            2 => Self {
                mean: Vector3::new(0.8, 1.75, 0.6),
                sigma: Vector3::new(0.2, 0.15, 0.15),
            },
            _ => Self::car(),
        }
    }
}

/// One keyframe's 2D evidence.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxView {
    /// Pose `T_cw` (world to camera).
    pub t_cw: Se3,
    /// Camera.
    pub camera: StereoCamera,
    /// Detection box `[x_min, y_min, x_max, y_max]`, pixels.
    pub bbox: [f64; 4],
    /// Which edges constrain the box (left, top, right, bottom): false when truncated by the
    /// image border or occluded by a nearer instance.
    pub edges: [bool; 4],
}

impl BoxView {
    /// Edge flags of a box: edges within `border` pixels of the image border are truncated.
    pub fn untruncated_edges(bbox: &[f64; 4], camera: &StereoCamera, border: f64) -> [bool; 4] {
        [
            bbox[0] > border,
            bbox[1] > border,
            bbox[2] < camera.width as f64 - 1.0 - border,
            bbox[3] < camera.height as f64 - 1.0 - border,
        ]
    }
}

/// Settings of the initialisation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitParams {
    /// Yaw bin width, degrees.
    pub yaw_step_deg: f64,
    /// Bins tried on each side of the principal axis and of its perpendicular.
    pub yaw_bins: i32,
    /// Pixel standard deviation of a detection edge.
    pub sigma_px: f64,
    /// Huber threshold of edge residuals, in standard deviations.
    pub huber_px: f64,
    /// Standard deviation of a point outside the box, metres.
    pub sigma_point: f64,
    /// Huber threshold of point residuals, in standard deviations.
    pub huber_point: f64,
    /// Standard deviation of a point's distance to the nearest visible side face, metres
    /// (stereo depth noise and the car body's departure from its box).
    pub sigma_surface: f64,
    /// A point farther than this from every visible side face is not on one (interior or
    /// stray), metres.
    pub face_reach: f64,
    /// Levenberg-Marquardt iterations per candidate.
    pub iterations: usize,
    /// Scale of the yaw prior towards the heading hint's axis (either heading), degrees; 0
    /// turns it off.
    pub yaw_prior_deg: f64,
}

impl Default for InitParams {
    fn default() -> Self {
        Self {
            yaw_step_deg: 15.0,
            yaw_bins: 2,
            sigma_px: 3.0,
            huber_px: 2.0,
            sigma_point: 0.2,
            huber_point: 2.0,
            sigma_surface: 0.2,
            face_reach: 0.8,
            iterations: 25,
            yaw_prior_deg: 20.0,
        }
    }
}

/// Why no box could be initialised.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum InitError {
    /// Too few finite points.
    #[error("{0} finite points (need 3)")]
    TooFewPoints(usize),
    /// The ground plane is unusable.
    #[error("ground plane has a non-finite or zero normal")]
    BadGround,
    /// No candidate converged to a finite box.
    #[error("no yaw candidate gave a finite box")]
    NoFiniteBox,
}

/// What the initialisation found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitResult {
    /// The box.
    pub bbox: Box3,
    /// Final robust cost of the winning candidate (without the yaw prior).
    pub cost: f64,
    /// Yaw of the principal axis (radians, in the ground basis), before discretisation.
    pub pca_yaw: f64,
    /// Candidates evaluated.
    pub candidates: usize,
    /// Edge constraints used (over all views).
    pub edges_used: usize,
}

/// Everything [`init_box`] is given for one object (kept by
/// [`crate::ObjectMap::capture_init_inputs`] for offline evaluation).
#[derive(Clone, Debug, PartialEq)]
pub struct InitInputs {
    /// The object's points (world).
    pub points: Vec<Vector3<f64>>,
    /// The 2D evidence of its sub-graph's keyframes.
    pub views: Vec<BoxView>,
    /// The ground plane under it.
    pub ground: Plane,
    /// Its class prior.
    pub prior: ClassPrior,
    /// The heading hint (the newest keyframe's viewing direction).
    pub heading_hint: Vector3<f64>,
}

impl InitInputs {
    /// [`init_box`] on these inputs.
    pub fn run(&self, params: &InitParams) -> Result<InitResult, InitError> {
        init_box(
            &self.points,
            &self.views,
            &self.ground,
            &self.prior,
            &self.heading_hint,
            params,
        )
    }
}

/// Ground basis: `e1` along the projected hint, `e2 = down x e1`, and the 2D coordinates of a
/// point.
struct Basis {
    down: Vector3<f64>,
    e1: Vector3<f64>,
    e2: Vector3<f64>,
    plane: Plane,
}

impl Basis {
    fn new(plane: &Plane, hint: &Vector3<f64>) -> Option<Basis> {
        let down = plane.down.try_normalize(1e-9)?;
        let mut e1 = (hint - down * down.dot(hint)).try_normalize(1e-9);
        if e1.is_none() {
            let h = if down.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::z()
            };
            e1 = (h - down * down.dot(&h)).try_normalize(1e-9);
        }
        let e1 = e1?;
        let e2 = down.cross(&e1);
        Some(Basis {
            down,
            e1,
            e2,
            plane: Plane {
                down,
                offset: plane.offset / plane.down.norm(),
            },
        })
    }

    fn uv(&self, p: &Vector3<f64>) -> Vector2<f64> {
        Vector2::new(p.dot(&self.e1), p.dot(&self.e2))
    }

    /// World direction of yaw `a` on the ground (a = 0 along e1).
    fn dir(&self, a: f64) -> Vector3<f64> {
        self.e1 * a.cos() + self.e2 * a.sin()
    }

    /// The box of parameters `(u, v, yaw, length, width, height)`: footprint centre `(u, v)`
    /// on the plane, bottom on the plane.
    fn make(&self, x: &[f64]) -> Option<Box3> {
        let dims = Vector3::new(x[3], x[5], x[4]);
        if !dims.iter().all(|d| d.is_finite() && *d > 0.05) {
            return None;
        }
        let foot = self.e1 * x[0] + self.e2 * x[1] + self.down * self.plane.offset;
        let center = foot - self.down * (0.5 * x[5]);
        Box3::from_axes(center, self.dir(x[2]), self.down, dims)
    }
}

fn huber_residual(r: f64, delta: f64) -> f64 {
    let a = r.abs();
    if a <= delta {
        r
    } else {
        r.signum() * (2.0 * delta * a - delta * delta).sqrt()
    }
}

/// Robust residuals of a parameter vector (see the module docs).
#[allow(clippy::too_many_arguments)]
fn residuals(
    basis: &Basis,
    x: &[f64],
    points: &[Vector3<f64>],
    faces: &[Option<Face>],
    views: &[BoxView],
    prior: &ClassPrior,
    p: &InitParams,
    out: &mut Vec<f64>,
) -> bool {
    out.clear();
    let Some(b) = basis.make(x) else {
        return false;
    };
    let h = b.half();
    for (q, face) in points.iter().zip(faces) {
        let o = b.to_object(q);
        for i in 0..3 {
            let r = match face {
                // On a visible face: its signed distance to the face plane, both ways.
                Some(f) if f.axis == i => (f.sign * o[i] - h[i]) / p.sigma_surface,
                _ => (o[i].abs() - h[i]).max(0.0) / p.sigma_point,
            };
            out.push(huber_residual(r, p.huber_point));
        }
    }
    for v in views {
        let proj = project_box(&b, &v.t_cw, &v.camera);
        for e in 0..4 {
            if !v.edges[e] {
                continue;
            }
            let r = match proj {
                Some(r) => (r[e] - v.bbox[e]) / p.sigma_px,
                // A box behind the camera explains nothing: a constant, large penalty.
                None => 50.0,
            };
            out.push(huber_residual(r, p.huber_px));
        }
    }
    for (i, d) in [x[3], x[5], x[4]].into_iter().enumerate() {
        out.push((d - prior.mean[i]) / prior.sigma[i]);
    }
    out.iter().all(|r| r.is_finite())
}

/// A side face of a box: object axis (0 = x, 2 = z) and sign.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Face {
    axis: usize,
    sign: f64,
}

/// The face of box `b` each point lies on: the nearest (within `reach` metres) of the side
/// faces (not top or bottom) that some view's camera faces, else None (interior or stray).
fn assign_faces(
    b: &Box3,
    points: &[Vector3<f64>],
    views: &[BoxView],
    reach: f64,
) -> Vec<Option<Face>> {
    let h = b.half();
    // The cameras' centres in the box's frame.
    let eyes: Vec<Vector3<f64>> = views
        .iter()
        .map(|v| b.to_object(&v.t_cw.inverse().translation.vector))
        .collect();
    let mut faces = Vec::new();
    for axis in [0usize, 2] {
        for sign in [-1.0, 1.0] {
            if eyes.iter().any(|c| sign * c[axis] > h[axis]) {
                faces.push(Face { axis, sign });
            }
        }
    }
    points
        .iter()
        .map(|q| {
            let o = b.to_object(q);
            let mut best: Option<(f64, Face)> = None;
            for f in &faces {
                // Distance to the face rectangle.
                let mut d2 = (f.sign * o[f.axis] - h[f.axis]).powi(2);
                for k in 0..3 {
                    if k != f.axis {
                        d2 += (o[k].abs() - h[k]).max(0.0).powi(2);
                    }
                }
                if d2 <= reach * reach && best.is_none_or(|(bd, _)| d2 < bd) {
                    best = Some((d2, *f));
                }
            }
            best.map(|(_, f)| f)
        })
        .collect()
}

fn cost_of(r: &[f64]) -> f64 {
    r.iter().map(|v| v * v).sum()
}

/// The fit of one candidate: the points' faces assigned from the current box, then
/// [`refine_assigned`], twice (the second from the first's box).
fn refine(
    basis: &Basis,
    x0: [f64; 6],
    points: &[Vector3<f64>],
    views: &[BoxView],
    prior: &ClassPrior,
    p: &InitParams,
) -> Option<([f64; 6], f64)> {
    let mut best = (x0, f64::INFINITY);
    let mut unassigned = 0;
    for _ in 0..2 {
        let faces = assign_faces(&basis.make(&best.0)?, points, views, p.face_reach);
        unassigned = faces.iter().filter(|f| f.is_none()).count();
        best = refine_assigned(basis, best.0, points, &faces, views, prior, p)?;
    }
    // Candidates are compared with every point priced: one on no visible face (interior or
    // stray; free inside the box) costs what a point `face_reach` off its face would, or a
    // box swallowing its points deep inside would beat one whose faces pass through them.
    let c = huber_residual(p.face_reach / p.sigma_surface, p.huber_point);
    best.1 += unassigned as f64 * c * c;
    Some(best)
}

/// Levenberg-Marquardt with central-difference Jacobians on a parameter vector, the points'
/// faces fixed.
fn refine_assigned(
    basis: &Basis,
    x0: [f64; 6],
    points: &[Vector3<f64>],
    faces: &[Option<Face>],
    views: &[BoxView],
    prior: &ClassPrior,
    p: &InitParams,
) -> Option<([f64; 6], f64)> {
    let mut x = x0;
    let mut r = Vec::new();
    if !residuals(basis, &x, points, faces, views, prior, p, &mut r) {
        return None;
    }
    let mut cost = cost_of(&r);
    let mut lambda = 1e-3;
    let steps = [1e-4, 1e-4, 1e-5, 1e-4, 1e-4, 1e-4];
    let (mut rp, mut rm) = (Vec::new(), Vec::new());
    for _ in 0..p.iterations {
        let m = r.len();
        let mut j = DMatrix::<f64>::zeros(m, 6);
        for c in 0..6 {
            let (mut xp, mut xm) = (x, x);
            xp[c] += steps[c];
            xm[c] -= steps[c];
            if !residuals(basis, &xp, points, faces, views, prior, p, &mut rp)
                || !residuals(basis, &xm, points, faces, views, prior, p, &mut rm)
                || rp.len() != m
                || rm.len() != m
            {
                return Some((x, cost));
            }
            for k in 0..m {
                j[(k, c)] = (rp[k] - rm[k]) / (2.0 * steps[c]);
            }
        }
        let jt = j.transpose();
        let h = &jt * &j;
        let g = &jt * DVector::from_column_slice(&r);
        let mut improved = false;
        for _ in 0..8 {
            let mut a = h.clone();
            for i in 0..6 {
                a[(i, i)] += lambda * (1.0 + h[(i, i)]);
            }
            let Some(ch) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let dx = ch.solve(&(-&g));
            let mut xn = x;
            for i in 0..6 {
                xn[i] += dx[i];
            }
            let mut rn = Vec::new();
            if residuals(basis, &xn, points, faces, views, prior, p, &mut rn) && rn.len() == m {
                let cn = cost_of(&rn);
                if cn < cost {
                    let rel = (cost - cn) / cost.max(1e-12);
                    x = xn;
                    r = rn;
                    cost = cn;
                    lambda = (lambda * 0.3).max(1e-9);
                    improved = rel > 1e-7;
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Some((x, cost))
}

/// Robust quantile of a sorted slice.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Initial footprint centre and extents along direction `a` for a candidate yaw: the visible
/// face is the one nearest the cameras, the box extends away from them.
fn initial_guess(
    basis: &Basis,
    uv: &[Vector2<f64>],
    camera_uv: &Vector2<f64>,
    a: f64,
    prior: &ClassPrior,
) -> [f64; 6] {
    let d = Vector2::new(a.cos(), a.sin());
    let n = Vector2::new(-a.sin(), a.cos());
    let mut along: Vec<f64> = uv.iter().map(|p| p.dot(&d)).collect();
    let mut across: Vec<f64> = uv.iter().map(|p| p.dot(&n)).collect();
    along.sort_by(f64::total_cmp);
    across.sort_by(f64::total_cmp);
    let place = |s: &[f64], cam: f64, size: f64| -> (f64, f64) {
        let (lo, hi) = (quantile(s, 0.05), quantile(s, 0.95));
        let size = size.max(hi - lo + 0.1);
        let c = if cam < lo {
            lo + 0.5 * size
        } else if cam > hi {
            hi - 0.5 * size
        } else {
            0.5 * (lo + hi)
        };
        (c, size)
    };
    let (ca, len) = place(&along, camera_uv.dot(&d), prior.mean.x);
    let (cn, wid) = place(&across, camera_uv.dot(&n), prior.mean.z);
    let c = d * ca + n * cn;
    let _ = basis;
    [c.x, c.y, a, len, wid, prior.mean.y]
}

/// Initialises the 3D box of an object from its points, the 2D boxes of its keyframes, the
/// ground plane and the class prior; `heading_hint` (e.g. the direction of travel) picks the
/// sign of the object x axis.
pub fn init_box(
    points: &[Vector3<f64>],
    views: &[BoxView],
    ground: &Plane,
    prior: &ClassPrior,
    heading_hint: &Vector3<f64>,
    params: &InitParams,
) -> Result<InitResult, InitError> {
    let pts: Vec<Vector3<f64>> = points
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .copied()
        .collect();
    if pts.len() < 3 {
        return Err(InitError::TooFewPoints(pts.len()));
    }
    if !ground.down.iter().all(|v| v.is_finite()) || !ground.offset.is_finite() {
        return Err(InitError::BadGround);
    }
    let basis = Basis::new(ground, heading_hint).ok_or(InitError::BadGround)?;
    let views: Vec<BoxView> = views
        .iter()
        .filter(|v| {
            v.bbox.iter().all(|x| x.is_finite())
                && v.bbox[2] > v.bbox[0]
                && v.bbox[3] > v.bbox[1]
                && v.t_cw.translation.vector.iter().all(|x| x.is_finite())
                && v.t_cw.rotation.coords.iter().all(|x| x.is_finite())
        })
        .cloned()
        .collect();
    let edges_used = views
        .iter()
        .map(|v| v.edges.iter().filter(|e| **e).count())
        .sum();
    let uv: Vec<Vector2<f64>> = pts.iter().map(|p| basis.uv(p)).collect();
    let mean = uv.iter().sum::<Vector2<f64>>() / uv.len() as f64;
    let mut cov = nalgebra::Matrix2::zeros();
    for p in &uv {
        let d = p - mean;
        cov += d * d.transpose();
    }
    let pca_yaw = 0.5 * (2.0 * cov[(0, 1)]).atan2(cov[(0, 0)] - cov[(1, 1)]);
    let cam_uv = if views.is_empty() {
        mean
    } else {
        views
            .iter()
            .map(|v| basis.uv(&v.t_cw.inverse().translation.vector))
            .sum::<Vector2<f64>>()
            / views.len() as f64
    };
    let step = params.yaw_step_deg.to_radians();
    let base = (pca_yaw / step).round() * step;
    let mut cands: Vec<f64> = Vec::new();
    let around_pca = [0.0, std::f64::consts::FRAC_PI_2]
        .into_iter()
        .flat_map(|axis| (-params.yaw_bins..=params.yaw_bins).map(move |k| (axis, k)))
        .map(|(axis, k)| base + axis + k as f64 * step);
    // The hint's axis (yaw 0 in the basis) and its perpendicular.
    for a in around_pca.chain([0.0, std::f64::consts::FRAC_PI_2]) {
        // Modulo pi (a box is symmetric), in [-pi/2, pi/2).
        let a = (a + std::f64::consts::FRAC_PI_2).rem_euclid(std::f64::consts::PI)
            - std::f64::consts::FRAC_PI_2;
        if !cands.iter().any(|c| (c - a).abs() < 1e-6) {
            cands.push(a);
        }
    }
    // The candidates are ranked by their cost plus the yaw prior's (which takes no part in
    // their refinement, so a box the data determine is the same with or without it).
    let yaw_prior = |x: &[f64; 6]| {
        if params.yaw_prior_deg > 0.0 {
            // Yaw 0 is the hint's direction in the ground basis; sin makes it either heading.
            (x[2].sin() / params.yaw_prior_deg.to_radians().sin()).powi(2)
        } else {
            0.0
        }
    };
    let mut best: Option<([f64; 6], f64, f64)> = None;
    for &a in &cands {
        let x0 = initial_guess(&basis, &uv, &cam_uv, a, prior);
        if let Some((x, c)) = refine(&basis, x0, &pts, &views, prior, params) {
            let ranked = c + yaw_prior(&x);
            if best.as_ref().is_none_or(|b| ranked < b.2) {
                best = Some((x, c, ranked));
            }
        }
    }
    let (x, cost, _) = best.ok_or(InitError::NoFiniteBox)?;
    let mut b = basis.make(&x).ok_or(InitError::NoFiniteBox)?;
    // Heading sign along the hint.
    let r = b.rotation.to_rotation_matrix();
    let fwd: Vector3<f64> = r.matrix().column(0).into_owned();
    if fwd.dot(heading_hint) < 0.0 {
        b = Box3::from_axes(b.center, -fwd, basis.down, b.dimensions)
            .ok_or(InitError::NoFiniteBox)?;
    }
    if !b.is_valid() {
        return Err(InitError::NoFiniteBox);
    }
    Ok(InitResult {
        bbox: b,
        cost,
        pca_yaw,
        candidates: cands.len(),
        edges_used,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::box3d::overlap;
    use nalgebra::Point3;

    /// Surface points of the faces of `b` visible from `eye` (a coarse grid on each face whose
    /// outward normal faces the eye), bottom face excluded.
    fn visible_surface(b: &Box3, eye: &Vector3<f64>) -> Vec<Vector3<f64>> {
        let h = b.half();
        let mut out = Vec::new();
        let r = b.rotation;
        for axis in [0usize, 1, 2] {
            for sign in [-1.0, 1.0] {
                if axis == 1 && sign > 0.0 {
                    continue;
                }
                let mut n = Vector3::zeros();
                n[axis] = sign;
                let c = b.center + r * (n.component_mul(&h));
                if (eye - c).dot(&(r * n)) <= 0.0 {
                    continue;
                }
                let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
                for i in 0..7 {
                    for j in 0..7 {
                        let mut q = n.component_mul(&h);
                        q[a1] = h[a1] * (-0.9 + 0.3 * i as f64);
                        q[a2] = h[a2] * (-0.9 + 0.3 * j as f64);
                        out.push(b.center + r * q);
                    }
                }
            }
        }
        out
    }

    fn view_of(b: &Box3, t_wc: &Se3, cam: &StereoCamera) -> BoxView {
        let t_cw = t_wc.inverse();
        let r = project_box(b, &t_cw, cam).unwrap();
        BoxView {
            t_cw,
            camera: *cam,
            bbox: r,
            edges: BoxView::untruncated_edges(&r, cam, 2.0),
        }
    }

    /// A car parked 6 m to the right of a straight road, at several yaws, seen from three
    /// camera positions while driving past: the box is recovered from its visible faces.
    #[test]
    fn boxes_of_parked_cars_are_recovered_from_partial_views() {
        let cam = StereoCamera::kitti_00();
        let ground = Plane {
            down: Vector3::y(),
            offset: 1.65,
        };
        for (k, yaw) in [0.0f64, 0.35, -0.5, 1.2, std::f64::consts::PI]
            .into_iter()
            .enumerate()
        {
            let dims = Vector3::new(4.6, 1.5, 1.8);
            let truth = car_at(4.0, 15.0 + k as f64, yaw, dims);
            let (pts, views) = seen_from(&truth, &[0.0, 3.0, 6.0], &cam);
            let r = init_car(&pts, &views, &ground);
            let (_, iou) = overlap(&r.bbox, &truth, &Vector3::y());
            assert!(iou > 0.8, "yaw {yaw}: IoU {iou}, box {:?}", r.bbox);
            // The heading follows the hint (z forward).
            let x = r.bbox.rotation * Vector3::x();
            assert!(x.z >= 0.0);
            // The result is a valid T_world_object.
            let t = r.bbox.t_world_object();
            let c = t * Point3::origin();
            assert!((c.coords - r.bbox.center).norm() < 1e-12);
        }
    }

    /// A car standing on the test ground (1.65 m below the camera), object x = (sin, 0, cos)
    /// of `yaw`.
    fn car_at(x: f64, z: f64, yaw: f64, dims: Vector3<f64>) -> Box3 {
        Box3::from_axes(
            Vector3::new(x, 1.65 - 0.5 * dims.y, z),
            Vector3::new(yaw.sin(), 0.0, yaw.cos()),
            Vector3::y(),
            dims,
        )
        .unwrap()
    }

    /// The visible surface points and the views of `truth` from cameras on the road at the
    /// given distances along z.
    fn seen_from(
        truth: &Box3,
        zs: &[f64],
        cam: &StereoCamera,
    ) -> (Vec<Vector3<f64>>, Vec<BoxView>) {
        let mut pts = Vec::new();
        let mut views = Vec::new();
        for &z in zs {
            let p = Se3::translation(0.0, 0.0, z);
            pts.extend(visible_surface(truth, &p.translation.vector));
            views.push(view_of(truth, &p, cam));
        }
        (pts, views)
    }

    /// Yaw error modulo 180 degrees of a box against a true yaw (object x = (sin, 0, cos)).
    fn yaw_error_deg(b: &Box3, yaw: f64) -> f64 {
        let f = b.rotation * Vector3::x();
        let e = (f.z.atan2(f.x) - yaw.cos().atan2(yaw.sin())).rem_euclid(std::f64::consts::PI);
        e.min(std::f64::consts::PI - e).to_degrees()
    }

    /// An occluded car ahead, seen from behind by one camera: a few points on its rear face,
    /// its left and right image edges hidden by nearer cars. The same box turned by 90 degrees
    /// explains this as well (the points on a long side, the hidden edges free), so only the
    /// yaw prior towards the direction of travel picks the car's axis; a car parked across
    /// the road and seen whole keeps its own axis against the prior.
    #[test]
    fn an_ambiguous_occluded_car_lines_up_with_the_road() {
        let cam = StereoCamera::kitti_00();
        let ground = Plane {
            down: Vector3::y(),
            offset: 1.65,
        };
        let dims = Vector3::new(4.4, 1.5, 1.8);
        let eye = Se3::translation(0.0, 0.0, 0.0);
        let mut worst_without: f64 = 0.0;
        for (k, yaw) in [0.04f64, -0.05, std::f64::consts::PI + 0.03]
            .into_iter()
            .enumerate()
        {
            let truth = car_at(2.5 + 0.5 * k as f64, 12.0 + 2.0 * k as f64, yaw, dims);
            // Every fifth point of the rear face (the face towards the camera along z).
            let rear: Vec<Vector3<f64>> = visible_surface(&truth, &eye.translation.vector)
                .into_iter()
                .filter(|q| (truth.to_object(q).x.abs() - 0.5 * dims.x).abs() < 1e-9)
                .step_by(5)
                .collect();
            assert!(rear.len() >= 6 && rear.len() <= 12, "{} points", rear.len());
            let mut view = view_of(&truth, &eye, &cam);
            view.edges = [false, true, false, true];
            let r = init_car(&rear, std::slice::from_ref(&view), &ground);
            let e = yaw_error_deg(&r.bbox, yaw);
            assert!(
                e < 10.0,
                "yaw {yaw}: yaw error {e:.1} deg, box {:?}",
                r.bbox
            );
            let without = init_box(
                &rear,
                std::slice::from_ref(&view),
                &ground,
                &ClassPrior::car(),
                &Vector3::z(),
                &InitParams {
                    yaw_prior_deg: 0.0,
                    ..InitParams::default()
                },
            )
            .unwrap();
            worst_without = worst_without.max(yaw_error_deg(&without.bbox, yaw));
        }
        eprintln!("worst yaw error without the prior: {worst_without:.1} deg");
        // Across the road, 8 m ahead, its long side seen whole from three cameras.
        let yaw = std::f64::consts::FRAC_PI_2 - 0.1;
        let truth = car_at(1.0, 14.0, yaw, dims);
        let (pts, views) = seen_from(&truth, &[0.0, 2.0, 4.0], &cam);
        let r = init_car(&pts, &views, &ground);
        let e = yaw_error_deg(&r.bbox, yaw);
        let (_, iou) = overlap(&r.bbox, &truth, &Vector3::y());
        assert!(
            e < 5.0 && iou > 0.8,
            "across the road: yaw error {e:.1} deg, IoU {iou:.3}"
        );
    }

    /// [`init_box`] of a car with the default settings, the heading hint along z.
    fn init_car(pts: &[Vector3<f64>], views: &[BoxView], ground: &Plane) -> InitResult {
        init_box(
            pts,
            views,
            ground,
            &ClassPrior::car(),
            &Vector3::z(),
            &InitParams::default(),
        )
        .unwrap()
    }

    /// Deterministic noise in [-1, 1) (a 64-bit linear congruential generator).
    struct Lcg(u64);

    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        }
    }

    /// Stereo points are noisy along the viewing ray (here uniform within +-0.8 m, a 0.46 m
    /// standard deviation: the depth noise of a car about 25 m away at 0.3 px of disparity
    /// noise): the box is placed by the visible faces through the points, not grown to the
    /// noise envelope of the points (which the old inside-the-box constraint did: lengths
    /// 5.5-5.7 m for a 4.4 m car, 3D IoU 0.63-0.77, mean 0.69). Cars parked 4 m to the right,
    /// 14-22 m ahead, along and against the direction of travel and at an angle, seen from
    /// three approaching cameras whose 2D boxes are exact.
    #[test]
    fn centre_is_not_pulled_towards_the_camera_by_depth_noise() {
        let cam = StereoCamera::kitti_00();
        let ground = Plane {
            down: Vector3::y(),
            offset: 1.65,
        };
        let mut rng = Lcg(7);
        let mut worst: f64 = 0.0;
        let mut ious = Vec::new();
        let noise = 0.8;
        for (k, yaw) in [0.0f64, std::f64::consts::PI, 0.3, -2.8]
            .into_iter()
            .enumerate()
        {
            let dims = Vector3::new(4.4, 1.5, 1.8);
            let truth = car_at(4.0, 14.0 + 2.5 * k as f64, yaw, dims);
            let mut pts = Vec::new();
            let mut views = Vec::new();
            for z in [0.0, 2.0, 4.0] {
                let p = Se3::translation(0.0, 0.0, z);
                let eye = p.translation.vector;
                for q in visible_surface(&truth, &eye) {
                    pts.push(q + (q - eye).normalize() * noise * rng.next());
                }
                views.push(view_of(&truth, &p, &cam));
            }
            let r = init_car(&pts, &views, &ground);
            let e = (r.bbox.center - truth.center).norm();
            worst = worst.max(e);
            let (_, iou) = overlap(&r.bbox, &truth, &Vector3::y());
            ious.push(iou);
            assert!(
                r.bbox.dimensions.x < 5.3 && r.bbox.dimensions.z < 2.2,
                "yaw {yaw}: dimensions {:?} (true 4.4 x 1.8)",
                r.bbox.dimensions
            );
            let ye = yaw_error_deg(&r.bbox, yaw);
            eprintln!(
                "yaw {yaw}: centre error {e:.3} m, IoU {iou:.3}, yaw error {ye:.1} deg, dims {:.2?}",
                r.bbox.dimensions.as_slice()
            );
        }
        eprintln!("worst centre error {worst:.3} m, IoUs {ious:.3?}");
        assert!(worst < 0.4, "worst centre error {worst:.2} m");
        let mean = ious.iter().sum::<f64>() / ious.len() as f64;
        assert!(mean > 0.78, "mean 3D IoU {mean:.3}: {ious:.3?}");
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        let g = Plane {
            down: Vector3::y(),
            offset: 1.65,
        };
        let p = ClassPrior::car();
        let ip = InitParams::default();
        let nan = Vector3::new(f64::NAN, 0.0, 1.0);
        assert_eq!(
            init_box(&[nan, nan, nan], &[], &g, &p, &Vector3::z(), &ip).unwrap_err(),
            InitError::TooFewPoints(0)
        );
        let pts: Vec<Vector3<f64>> = (0..10)
            .map(|i| Vector3::new(i as f64 * 0.3, 1.0, 10.0))
            .collect();
        let bad_ground = Plane {
            down: Vector3::zeros(),
            offset: 1.0,
        };
        assert_eq!(
            init_box(&pts, &[], &bad_ground, &p, &Vector3::z(), &ip).unwrap_err(),
            InitError::BadGround
        );
        // Degenerate and NaN boxes, a view behind the points: skipped or penalised, no panic.
        let cam = StereoCamera::kitti_00();
        let views = vec![
            BoxView {
                t_cw: Se3::identity(),
                camera: cam,
                bbox: [100.0, 50.0, 100.0, 40.0],
                edges: [true; 4],
            },
            BoxView {
                t_cw: Se3::identity(),
                camera: cam,
                bbox: [f64::NAN, 0.0, 1.0, 1.0],
                edges: [true; 4],
            },
            BoxView {
                t_cw: Se3::translation(0.0, 0.0, -30.0),
                camera: cam,
                bbox: [100.0, 100.0, 200.0, 200.0],
                edges: [true; 4],
            },
        ];
        let r = init_box(&pts, &views, &g, &p, &Vector3::z(), &ip).unwrap();
        assert!(r.bbox.is_valid());
        // Collinear points with no view: a box on the ground around them.
        let r = init_box(&pts, &[], &g, &p, &Vector3::z(), &ip).unwrap();
        assert!((r.bbox.center.y + 0.5 * r.bbox.dimensions.y - 1.65).abs() < 1e-9);
    }
}
