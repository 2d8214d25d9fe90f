//! Orientation and metric scale of a car CAD mesh: from its file's axes and units into the
//! object frame (x forward, y down, z left, origin at the tight box centre, metres; the frame
//! of `nfslam_sim::vehicle`).
//!
//! CAD cars come in arbitrary axes (z or y up, the length along x or y, the front either way)
//! and units (metres, inches, millimetres or none). [`orient_car`] finds, from area-uniform
//! surface samples of the whole mesh:
//!
//! 1. **Length axis**: the input axis of the largest bounding-box extent when the first
//!    principal axis (PCA of the samples) lies within 10 degrees of it, else the principal axis
//!    itself (a warning: the mesh is not axis-aligned).
//! 2. **Lateral axis**: the direction perpendicular to the length whose mid-plane mirrors the
//!    shape onto itself best (cars are left-right symmetric). The asymmetry of a plane is the
//!    median distance from the mirrored samples to the nearest original sample; directions are
//!    searched every 4 degrees and refined to 0.5 degrees, and snapped to an input axis within 4 degrees. The
//!    up axis is perpendicular to both.
//! 3. **Up sign, greenhouse rule**: the cabin is shorter and narrower than the body below it.
//!    The length and width (2nd to 98th percentile) of the samples in the highest 20 % of the
//!    height are compared with those of the lowest 20 %; the score is
//!    `ln(l_low / l_high) + ln(w_low / w_high)`, positive when the candidate points up. When
//!    it is below [`UP_MARGIN`] in magnitude, the CAD convention decides (+z up, else +y up).
//!    (A ground-contact rule, four small tyre patches against a broad roof, was tried first
//!    and failed on the many models with a flat underbody panel.)
//! 4. **Front sign, nose rule**: the front end is lower than the rear end for almost every car
//!    (a bonnet ahead of the windscreen against a boot deck, tailgate or load bed at the back).
//!    The 95th percentiles of the height of the samples in the first and last 10 % of the
//!    length are compared (as a fraction of the height); the lower end is the front. The cabin
//!    set-back (the roof's centroid lies behind the middle, as a fraction of the length) is
//!    added with half the weight as a tie-break.
//! 5. **Metric scale, unit rule**: of metres, millimetres, centimetres, inches and feet, those
//!    that give plausible car dimensions (length 3.0-6.3 m, width 1.45-2.5 m, height 1.0-2.7
//!    m, mirrors included), and of those the one whose width is nearest 1.8 m. When none does (model units), the
//!    width is scaled to [`NOMINAL_WIDTH_M`], the most constant dimension of passenger cars.
//!
//! A mesh the rules get wrong is corrected by an [`OrientOverride`] (forward and up as signed
//! input axes, and / or the length in metres). Every decision's margin is in the
//! [`OrientReport`], with a warning when a margin is small.

use crate::{Mesh, cross, dot, norm, sub};
use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A signed input axis, written `+x`, `-y`, ... in overrides and reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct SignedAxis {
    /// 0, 1, 2 for x, y, z.
    pub axis: usize,
    /// Pointing along the negative axis.
    pub negative: bool,
}

impl SignedAxis {
    /// Parses `+x`, `-y`, `z` (no sign means `+`), case-insensitive.
    pub fn parse(s: &str) -> Result<SignedAxis, String> {
        let t = s.trim().to_ascii_lowercase();
        let (negative, rest) = match t.strip_prefix('-') {
            Some(r) => (true, r),
            None => (false, t.strip_prefix('+').unwrap_or(&t)),
        };
        let axis = match rest {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            _ => {
                return Err(format!(
                    "`{s}` is not a signed axis (+x, -x, +y, -y, +z, -z)"
                ));
            }
        };
        Ok(SignedAxis { axis, negative })
    }

    /// The unit vector.
    pub fn vector(self) -> [f64; 3] {
        let mut v = [0.0; 3];
        v[self.axis] = if self.negative { -1.0 } else { 1.0 };
        v
    }

    /// The signed axis a unit vector is (within 1e-9), if any.
    pub fn of_vector(v: [f64; 3]) -> Option<SignedAxis> {
        (0..3).find_map(|k| {
            let off: f64 = (0..3).filter(|&j| j != k).map(|j| v[j].abs()).sum();
            (off < 1e-9 && (v[k].abs() - 1.0).abs() < 1e-9).then_some(SignedAxis {
                axis: k,
                negative: v[k] < 0.0,
            })
        })
    }
}

impl std::fmt::Display for SignedAxis {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = if self.negative { '-' } else { '+' };
        write!(f, "{s}{}", ['x', 'y', 'z'][self.axis])
    }
}

/// Manual corrections for one mesh; `None` fields are found automatically.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OrientOverride {
    /// The input axis the car's front points along.
    pub forward: Option<SignedAxis>,
    /// The input axis pointing up (from the wheels to the roof).
    pub up: Option<SignedAxis>,
    /// The car's length in metres (sets the scale instead of the unit rule).
    pub length_m: Option<f64>,
}

/// What [`orient_car`] decided and how sure it was.
#[derive(Clone, Debug, PartialEq)]
pub struct OrientReport {
    /// The car's forward direction in input coordinates (`+y`, or a vector when not an axis).
    pub forward: String,
    /// The up direction in input coordinates.
    pub up: String,
    /// The scale rule: `m`, `mm`, `cm`, `in`, `ft`, `width 1.80 m` or `override length`.
    pub unit: String,
    /// Metres per input unit.
    pub scale: f64,
    /// Length, height, width of the tight box in metres (object x, y, z extents).
    pub dimensions: [f64; 3],
    /// Mirror asymmetry of the lateral mid-plane over that of the up mid-plane (small: clear).
    pub symmetry_ratio: f64,
    /// Greenhouse score of the chosen up direction (negative only when the CAD convention or
    /// an override decided).
    pub up_margin: f64,
    /// Nose rule plus half the cabin set-back of the chosen front (negative only when
    /// overridden).
    pub front_margin: f64,
    /// Forward or up came from an override.
    pub overridden: bool,
    /// Low-confidence decisions, in words.
    pub warnings: Vec<String>,
}

/// A similarity from input coordinates to the object frame: `x_obj = scale R x_in + t`.
#[derive(Clone, Debug, PartialEq)]
pub struct CarFrame {
    /// Rows: the object x (forward), y (down) and z (left) axes in input coordinates.
    pub rotation: [[f64; 3]; 3],
    /// Metres per input unit.
    pub scale: f64,
    /// Translation (metres), putting the tight box centre at the origin.
    pub translation: [f64; 3],
    /// Decisions and margins.
    pub report: OrientReport,
}

impl CarFrame {
    /// Maps an input point into the object frame.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [
            self.scale * dot(r[0], p) + self.translation[0],
            self.scale * dot(r[1], p) + self.translation[1],
            self.scale * dot(r[2], p) + self.translation[2],
        ]
    }

    /// The mesh in the object frame (a proper rotation: triangle winding is kept; normals are
    /// rotated).
    pub fn transform_mesh(&self, mesh: &Mesh) -> Mesh {
        let r = &self.rotation;
        Mesh {
            vertices: mesh.vertices.iter().map(|&v| self.apply(v)).collect(),
            normals: mesh
                .normals
                .iter()
                .map(|&n| [dot(r[0], n), dot(r[1], n), dot(r[2], n)])
                .collect(),
            triangles: mesh.triangles.clone(),
        }
    }
}

/// Samples used for the orientation statistics.
const SAMPLES: usize = 20_000;
/// Plausible car dimensions (metres) for the unit rule: length, width, height ranges.
const LENGTH_M: (f64, f64) = (3.0, 6.3);
const WIDTH_M: (f64, f64) = (1.45, 2.5);
const HEIGHT_M: (f64, f64) = (1.0, 2.7);
/// The width the fallback scale rule gives a car (metres).
pub const NOMINAL_WIDTH_M: f64 = 1.80;
/// Below this greenhouse score the CAD convention decides the up sign.
pub const UP_MARGIN: f64 = 0.25;
/// Below this front margin the report warns.
pub const FRONT_MARGIN: f64 = 0.03;
const UNITS: [(&str, f64); 5] = [
    ("m", 1.0),
    ("mm", 0.001),
    ("cm", 0.01),
    ("in", 0.0254),
    ("ft", 0.3048),
];

fn normalize(v: [f64; 3]) -> [f64; 3] {
    let n = norm(v);
    [v[0] / n, v[1] / n, v[2] / n]
}

fn scale3(v: [f64; 3], s: f64) -> [f64; 3] {
    [v[0] * s, v[1] * s, v[2] * s]
}

/// Eigenvector of the largest eigenvalue of a symmetric 3x3 matrix (cyclic Jacobi).
fn principal_axis(mut a: [[f64; 3]; 3]) -> [f64; 3] {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..50 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        if off < 1e-15 * (a[0][0].abs() + a[1][1].abs() + a[2][2].abs()).max(1e-300) {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // A <- J^T A J with J the rotation in the (p, q) plane; V <- V J.
            for row in a.iter_mut() {
                let (akp, akq) = (row[p], row[q]);
                row[p] = c * akp - s * akq;
                row[q] = s * akp + c * akq;
            }
            let (rp, rq) = (a[p], a[q]);
            for k in 0..3 {
                a[p][k] = c * rp[k] - s * rq[k];
                a[q][k] = s * rp[k] + c * rq[k];
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let k = (0..3)
        .max_by(|&i, &j| a[i][i].total_cmp(&a[j][j]))
        .unwrap_or(0);
    normalize([v[0][k], v[1][k], v[2][k]])
}

/// Median distance from the samples mirrored in the plane through `c` with normal `n` to the
/// nearest original sample.
fn mirror_asymmetry(
    tree: &ImmutableKdTree<f64, 3>,
    s: &[[f64; 3]],
    c: [f64; 3],
    n: [f64; 3],
) -> f64 {
    let mut d: Vec<f64> = s
        .iter()
        .step_by(8)
        .map(|&p| {
            let k = 2.0 * dot(sub(p, c), n);
            let q = sub(p, scale3(n, k));
            tree.query(&q)
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute()
                .distance
        })
        .collect();
    d.sort_by(|a, b| a.total_cmp(b));
    d.get(d.len() / 2).map_or(f64::INFINITY, |v| v.sqrt())
}

fn describe(v: [f64; 3]) -> String {
    match SignedAxis::of_vector(v) {
        Some(a) => a.to_string(),
        None => format!("({:.3}, {:.3}, {:.3})", v[0], v[1], v[2]),
    }
}

fn percentile(mut v: Vec<f64>, q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Coordinates (forward, up, lateral) of samples around `c`.
fn project(s: &[[f64; 3]], c: [f64; 3], f: [f64; 3], u: [f64; 3], l: [f64; 3]) -> Vec<[f64; 3]> {
    s.iter()
        .map(|&p| {
            let d = sub(p, c);
            [dot(d, f), dot(d, u), dot(d, l)]
        })
        .collect()
}

fn range(v: &[[f64; 3]], k: usize) -> (f64, f64) {
    v.iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p[k]), hi.max(p[k]))
        })
}

/// Extent (2nd to 98th percentile) of coordinate `k` of the samples whose height (index 1)
/// is in `[h0, h1]`.
fn slab_extent(v: &[[f64; 3]], k: usize, h0: f64, h1: f64) -> f64 {
    let c: Vec<f64> = v
        .iter()
        .filter(|p| p[1] >= h0 && p[1] <= h1)
        .map(|p| p[k])
        .collect();
    if c.len() < 10 {
        return f64::NAN;
    }
    percentile(c.clone(), 0.98) - percentile(c, 0.02)
}

/// Greenhouse score of index 1 as up (see the module docs).
fn up_score(v: &[[f64; 3]]) -> f64 {
    let (h0, h1) = range(v, 1);
    let slab = 0.2 * (h1 - h0);
    let r = |k: usize| (slab_extent(v, k, h0, h0 + slab) / slab_extent(v, k, h1 - slab, h1)).ln();
    let s = r(0) + r(2);
    if s.is_finite() { s } else { 0.0 }
}

/// Nose rule and cabin set-back of index 0 as forward (positive: it is forward).
fn front_score(v: &[[f64; 3]]) -> (f64, f64) {
    let (x0, x1) = range(v, 0);
    let (h0, h1) = range(v, 1);
    let (lx, hh) = ((x1 - x0).max(1e-300), (h1 - h0).max(1e-300));
    let end = |front: bool| {
        percentile(
            v.iter()
                .filter(|p| {
                    if front {
                        p[0] > x1 - 0.1 * lx
                    } else {
                        p[0] < x0 + 0.1 * lx
                    }
                })
                .map(|p| p[1])
                .collect(),
            0.95,
        )
    };
    let nose = (end(false) - end(true)) / hh;
    let roof: Vec<f64> = v
        .iter()
        .filter(|p| p[1] > h1 - 0.15 * hh)
        .map(|p| (p[0] - 0.5 * (x0 + x1)) / lx)
        .collect();
    let setback = if roof.is_empty() {
        0.0
    } else {
        -roof.iter().sum::<f64>() / roof.len() as f64
    };
    let nose = if nose.is_finite() { nose } else { 0.0 };
    (nose, setback)
}

/// Finds the object frame of a car mesh (see the module docs for the rules); `over` replaces
/// any of the decisions. Errors describe a mesh that cannot be oriented (invalid, no
/// triangles, zero area or flat) or an inconsistent override.
pub fn orient_car(mesh: &Mesh, over: &OrientOverride) -> Result<CarFrame, String> {
    mesh.validate()?;
    if mesh.triangles.is_empty() {
        return Err("no triangles".into());
    }
    let area = mesh.area();
    if !(area.is_finite() && area > 0.0) {
        return Err(format!(
            "surface area is {area}: all triangles are degenerate"
        ));
    }
    let (lo, hi) = mesh.bounds();
    let ext = sub(hi, lo);
    let emax = ext[0].max(ext[1]).max(ext[2]);
    if ext.iter().any(|&e| e <= 1e-6 * emax) {
        return Err(format!(
            "flat: bounding box extents {:.4e} x {:.4e} x {:.4e}",
            ext[0], ext[1], ext[2]
        ));
    }
    if let (Some(f), Some(u)) = (over.forward, over.up)
        && f.axis == u.axis
    {
        return Err(format!(
            "override: forward {f} and up {u} are the same axis"
        ));
    }
    let s = mesh.sample_surface(SAMPLES, 0x0e1e_47a7);
    let c = scale3([lo[0] + hi[0], lo[1] + hi[1], lo[2] + hi[2]], 0.5);
    let mut warnings = Vec::new();

    // 1. Length axis.
    let mean = s
        .iter()
        .fold([0.0; 3], |a, p| [a[0] + p[0], a[1] + p[1], a[2] + p[2]]);
    let mean = scale3(mean, 1.0 / s.len() as f64);
    let mut cov = [[0.0; 3]; 3];
    for p in &s {
        let d = sub(*p, mean);
        for i in 0..3 {
            for j in 0..3 {
                cov[i][j] += d[i] * d[j];
            }
        }
    }
    let pca = principal_axis(cov);
    let kmax = (0..3)
        .max_by(|&i, &j| ext[i].total_cmp(&ext[j]))
        .unwrap_or(0);
    let mut length = if let Some(f) = over.forward {
        f.vector()
    } else if pca[kmax].abs() > 10f64.to_radians().cos() {
        SignedAxis {
            axis: kmax,
            negative: false,
        }
        .vector()
    } else {
        warnings.push(format!(
            "length axis from PCA {}: not within 10 deg of the longest input axis",
            describe(pca)
        ));
        pca
    };

    // 2. Lateral axis by mirror symmetry, up perpendicular to it.
    let tree: ImmutableKdTree<f64, 3> =
        ImmutableKdTree::new_from_slice(&s).map_err(|e| format!("k-d tree: {e}"))?;
    let (bu, bv) = match SignedAxis::of_vector(length) {
        Some(a) => {
            let mut u = [0.0; 3];
            let mut v = [0.0; 3];
            u[(a.axis + 1) % 3] = 1.0;
            v[(a.axis + 2) % 3] = 1.0;
            (u, v)
        }
        None => {
            let a0 = if length[0].abs() < 0.9 {
                [1.0, 0.0, 0.0]
            } else {
                [0.0, 1.0, 0.0]
            };
            let u = normalize(cross(length, a0));
            (u, cross(length, u))
        }
    };
    let dir = |t: f64| {
        let (ct, st) = (t.cos(), t.sin());
        normalize([
            ct * bu[0] + st * bv[0],
            ct * bu[1] + st * bv[1],
            ct * bu[2] + st * bv[2],
        ])
    };
    let asym = |t: f64| mirror_asymmetry(&tree, &s, c, dir(t));
    let (mut best_t, mut best_a) = (0.0, f64::INFINITY);
    for i in 0..45 {
        let t = (4.0 * i as f64).to_radians();
        let a = asym(t);
        if a < best_a {
            (best_t, best_a) = (t, a);
        }
    }
    let coarse = best_t;
    for i in -8..=8 {
        let t = coarse + (0.5 * i as f64).to_radians();
        let a = asym(t);
        if a < best_a {
            (best_t, best_a) = (t, a);
        }
    }
    let quarter = std::f64::consts::FRAC_PI_2;
    let snapped = (best_t / quarter).round() * quarter;
    if (best_t - snapped).abs() < 4f64.to_radians() {
        best_t = snapped;
        best_a = asym(best_t);
    } else {
        warnings.push(format!(
            "lateral axis {:.1} deg from an input axis",
            (best_t - snapped).abs().to_degrees()
        ));
    }
    let other_a = asym(best_t + quarter);
    let symmetry_ratio = best_a / other_a.max(1e-300);
    if symmetry_ratio > 0.5 {
        warnings.push(format!(
            "weak left-right symmetry: asymmetry ratio {symmetry_ratio:.2}"
        ));
    }
    let mut up = match over.up {
        Some(u) => {
            if dot(u.vector(), length).abs() > 1e-9 {
                return Err(format!(
                    "override: up {u} is not perpendicular to the length axis {}",
                    describe(length)
                ));
            }
            u.vector()
        }
        None => normalize(cross(dir(best_t), length)),
    };

    // 3. Up sign.
    let lateral = cross(length, up);
    let mut up_margin = up_score(&project(&s, c, length, up, lateral));
    if over.up.is_none() {
        let conv = [2usize, 1]
            .into_iter()
            .find(|&k| up[k].abs() > 1.0 - 1e-9)
            .map(|k| up[k].signum());
        let sign = match conv {
            Some(sg) if up_margin.abs() < UP_MARGIN => {
                warnings.push(format!(
                    "up by the CAD convention: greenhouse score {:.2}",
                    up_margin * sg
                ));
                sg
            }
            _ if up_margin < 0.0 => -1.0,
            _ => 1.0,
        };
        up = scale3(up, sign);
        up_margin *= sign;
        if conv.is_none() && up_margin < UP_MARGIN {
            warnings.push(format!("up uncertain: greenhouse score {up_margin:.2}"));
        }
    }

    // 4. Front sign.
    let lateral = cross(length, up);
    let (nose, setback) = front_score(&project(&s, c, length, up, lateral));
    let mut front_margin = nose + 0.5 * setback;
    if over.forward.is_none() {
        if front_margin < 0.0 {
            length = scale3(length, -1.0);
            front_margin = -front_margin;
        }
        if front_margin < FRONT_MARGIN {
            warnings.push(format!(
                "front/back uncertain: nose rule {:.3}, set-back {:.3}",
                nose.abs(),
                setback.abs()
            ));
        }
    }
    let forward = length;
    let down = scale3(up, -1.0);
    let left = cross(forward, down);
    let rotation = [forward, down, left];

    // 5. Scale.
    let mut blo = [f64::INFINITY; 3];
    let mut bhi = [f64::NEG_INFINITY; 3];
    for v in &mesh.vertices {
        let q = [dot(forward, *v), dot(down, *v), dot(left, *v)];
        for k in 0..3 {
            blo[k] = blo[k].min(q[k]);
            bhi[k] = bhi[k].max(q[k]);
        }
    }
    let dims = sub(bhi, blo);
    let (unit, scale) = match over.length_m {
        Some(l) if !(l.is_finite() && l > 0.0) => {
            return Err(format!("override: length {l} m is not positive"));
        }
        Some(l) => ("override length".to_string(), l / dims[0]),
        None => {
            let fits = |f: f64| {
                let (l, h, w) = (dims[0] * f, dims[1] * f, dims[2] * f);
                (LENGTH_M.0..=LENGTH_M.1).contains(&l)
                    && (WIDTH_M.0..=WIDTH_M.1).contains(&w)
                    && (HEIGHT_M.0..=HEIGHT_M.1).contains(&h)
            };
            let off = |f: f64| (dims[2] * f - NOMINAL_WIDTH_M).abs();
            match UNITS
                .iter()
                .filter(|(_, f)| fits(*f))
                .min_by(|a, b| off(a.1).total_cmp(&off(b.1)))
            {
                Some((u, f)) => (u.to_string(), *f),
                None => (
                    format!("width {NOMINAL_WIDTH_M:.2} m"),
                    NOMINAL_WIDTH_M / dims[2],
                ),
            }
        }
    };
    let centre = scale3([blo[0] + bhi[0], blo[1] + bhi[1], blo[2] + bhi[2]], 0.5);
    Ok(CarFrame {
        rotation,
        scale,
        translation: scale3(centre, -scale),
        report: OrientReport {
            forward: describe(forward),
            up: describe(up),
            unit,
            scale,
            dimensions: scale3(dims, scale),
            symmetry_ratio,
            up_margin,
            front_margin,
            overridden: over.forward.is_some() || over.up.is_some(),
            warnings,
        },
    })
}
