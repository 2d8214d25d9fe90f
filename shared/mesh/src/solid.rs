//! The outer surface and the inside of an open, multi-component CAD mesh with interior parts:
//! a voxel flood fill with morphological closing.
//!
//! **Why a flood fill.** CAD cars are open (missing underbodies, windows without glass, gaps
//! between panels), made of many components, and full of interior geometry (seats, dashboards,
//! inner door skins). Ray parity and generalised winding numbers both count interior surfaces
//! as boundaries: an inner panel flips parity, and a winding number is fractional inside an
//! open shell and jumps across every closed seat. Visibility from many directions sees into
//! the cabin through a missing window and under the car between the wheels. A flood fill from
//! outside ignores everything it cannot reach, so interior parts vanish by construction; a
//! closing (dilate, fill, erode back) makes it robust to holes smaller than the closing radius
//! at the price of filling concavities narrower than that radius (wheel-arch gaps; not the
//! load bed of a pickup or the shape of the body).
//!
//! **Steps** ([`make_solid`], object frame, metres):
//! 1. A grid of cubic voxels, [`SolidOptions::resolution`] along the longest side, padded by
//!    the largest closing radius plus two voxels.
//! 2. Surface voxels: every voxel touched by a point of a barycentric grid of spacing at most
//!    h / 2 on every triangle.
//! 3. For closing radius r = 1, 2, ... voxels: dilate the surface by r (exact Euclidean
//!    distance transform, [`crate::edt`]), flood fill the outside from the grid boundary
//!    (6-connected), erode back by r (dilate the exterior by r). The solid is what remains.
//! 4. The radius: the smallest r whose solid volume is within [`SolidOptions::stable`] (2 %)
//!    of the volume at r + 1 *and* at least [`SolidOptions::min_fill`] of the tight box. A
//!    leaking shell (an open window) has almost no volume until its holes close, then the
//!    volume jumps and only creeps up with r as concavities fill.
//! 5. A shell without an underbody leaks at every radius (the flood fill enters from below), or
//!    closes only at a large radius where its walls' dilations meet. When no r up to
//!    [`SolidOptions::max_closing_m`] qualifies, or the radius found exceeds
//!    [`SolidOptions::small_closing_m`], the search is repeated with the voxels enclosed from
//!    five sides (the dilated surface lies on the +-x, +-z and up axis rays; down is left out)
//!    added to the dilated surface, visibility from five directions, and the larger solid
//!    wins (the enclosure leaves a pit behind a hole in a side, the flood fill a hollow
//!    behind an open bottom). Always adding the enclosure was tried: it fills the wheel
//!    arches and the space under the car between the wheels of well-closed meshes. When both
//!    fail, the mesh is reported as not made solid.
//!
//! The signed voxel distance (negative inside) of the solid is kept for far-field signs and
//! for the surface patches over closed holes ([`crate::outer`]).

use crate::edt::{Dims, squared_edt};
use crate::{Mesh, sub};

/// Settings of [`make_solid`].
#[derive(Clone, Debug, PartialEq)]
pub struct SolidOptions {
    /// Voxels along the longest side of the tight box.
    pub resolution: usize,
    /// Largest closing radius tried (metres, for a car in the object frame).
    pub max_closing_m: f64,
    /// Relative volume change from r to r + 1 below which the solid is stable.
    pub stable: f64,
    /// Smallest solid volume as a fraction of the tight box volume.
    pub min_fill: f64,
    /// Closing radius (metres) above which the five-sided enclosure is tried too.
    pub small_closing_m: f64,
}

impl Default for SolidOptions {
    fn default() -> Self {
        SolidOptions {
            resolution: 160,
            max_closing_m: 0.35,
            stable: 0.02,
            min_fill: 0.3,
            small_closing_m: 0.1,
        }
    }
}

/// What [`make_solid`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct SolidReport {
    /// Voxel edge (metres).
    pub voxel: f64,
    /// Closing radius used (voxels).
    pub closing_voxels: usize,
    /// Solid volume over the tight box volume.
    pub fill: f64,
    /// Solid volume (voxel count) for r = 1, 2, ... (the last radius search).
    pub volumes: Vec<usize>,
    /// The five-sided enclosure was needed (the flood fill alone leaked at every radius).
    pub five_sided: bool,
    /// The stability and fill criteria were met (else the solid at the largest radius is
    /// kept, and the mesh should not be trusted).
    pub solid: bool,
}

/// A solid voxel model of a mesh: occupancy and signed voxel distance.
#[derive(Clone, Debug)]
pub struct Solid {
    /// Centre of voxel (0, 0, 0) (metres).
    pub origin: [f64; 3],
    /// Voxel edge (metres).
    pub h: f64,
    /// Grid size.
    pub dims: Dims,
    /// Occupancy (true = inside the solid).
    pub inside: Vec<bool>,
    /// Signed distance (metres) from each voxel centre to the nearest voxel centre of the
    /// other kind, +- half a voxel (negative inside): a voxel-precision signed distance.
    pub signed: Vec<f32>,
    /// Decisions.
    pub report: SolidReport,
}

/// Marks the voxels touched by the surface.
fn surface_voxels(mesh: &Mesh, origin: [f64; 3], h: f64, dims: Dims) -> Vec<bool> {
    let mut s = vec![false; dims.len()];
    let n = dims.0;
    let mut mark = |p: [f64; 3]| {
        let i = ((p[0] - origin[0]) / h).round();
        let j = ((p[1] - origin[1]) / h).round();
        let k = ((p[2] - origin[2]) / h).round();
        if i >= 0.0
            && j >= 0.0
            && k >= 0.0
            && (i as usize) < n[0]
            && (j as usize) < n[1]
            && (k as usize) < n[2]
        {
            s[dims.index(i as usize, j as usize, k as usize)] = true;
        }
    };
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.triangle(t);
        let e = |p: [f64; 3], q: [f64; 3]| crate::norm(sub(p, q));
        let longest = e(a, b).max(e(b, c)).max(e(c, a));
        let m = ((2.0 * longest / h).ceil() as usize).max(1);
        for i in 0..=m {
            for j in 0..=(m - i) {
                let (u, v) = (i as f64 / m as f64, j as f64 / m as f64);
                mark([
                    a[0] + u * (b[0] - a[0]) + v * (c[0] - a[0]),
                    a[1] + u * (b[1] - a[1]) + v * (c[1] - a[1]),
                    a[2] + u * (b[2] - a[2]) + v * (c[2] - a[2]),
                ]);
            }
        }
    }
    s
}

/// Flood fill from the grid boundary through voxels where `blocked` is false (6-connected).
fn flood_outside(blocked: &[bool], dims: Dims) -> Vec<bool> {
    let [n0, n1, n2] = dims.0;
    let mut out = vec![false; dims.len()];
    let mut queue: Vec<u32> = Vec::new();
    let push = |i: usize, out: &mut Vec<bool>, queue: &mut Vec<u32>| {
        if !blocked[i] && !out[i] {
            out[i] = true;
            queue.push(i as u32);
        }
    };
    for i in 0..n0 {
        for j in 0..n1 {
            for k in 0..n2 {
                if i == 0 || j == 0 || k == 0 || i == n0 - 1 || j == n1 - 1 || k == n2 - 1 {
                    push(dims.index(i, j, k), &mut out, &mut queue);
                }
            }
        }
    }
    let (s0, s1) = (n1 * n2, n2);
    while let Some(q) = queue.pop() {
        let q = q as usize;
        let (i, rem) = (q / s0, q % s0);
        let (j, k) = (rem / s1, rem % s1);
        if i > 0 {
            push(q - s0, &mut out, &mut queue);
        }
        if i + 1 < n0 {
            push(q + s0, &mut out, &mut queue);
        }
        if j > 0 {
            push(q - s1, &mut out, &mut queue);
        }
        if j + 1 < n1 {
            push(q + s1, &mut out, &mut queue);
        }
        if k > 0 {
            push(q - 1, &mut out, &mut queue);
        }
        if k + 1 < n2 {
            push(q + 1, &mut out, &mut queue);
        }
    }
    out
}

/// Voxels enclosed by `blocked` in the five directions +-x, +-z and up (-y, the object
/// frame's up): each of those axis rays meets a blocked voxel. The down direction is left out,
/// so a shell without an underbody still encloses its inside.
fn enclosed_from_five_sides(blocked: &[bool], dims: Dims) -> Vec<bool> {
    let [n0, n1, n2] = dims.0;
    let mut count = vec![0u8; dims.len()];
    // Along i (x) both ways, along k (z) both ways, along j towards j = 0 (up).
    for j in 0..n1 {
        for k in 0..n2 {
            let mut seen = false;
            for i in 0..n0 {
                let q = dims.index(i, j, k);
                count[q] += seen as u8;
                seen |= blocked[q];
            }
            seen = false;
            for i in (0..n0).rev() {
                let q = dims.index(i, j, k);
                count[q] += seen as u8;
                seen |= blocked[q];
            }
        }
    }
    for i in 0..n0 {
        for j in 0..n1 {
            let mut seen = false;
            for k in 0..n2 {
                let q = dims.index(i, j, k);
                count[q] += seen as u8;
                seen |= blocked[q];
            }
            seen = false;
            for k in (0..n2).rev() {
                let q = dims.index(i, j, k);
                count[q] += seen as u8;
                seen |= blocked[q];
            }
        }
        for k in 0..n2 {
            let mut seen = false;
            for j in 0..n1 {
                let q = dims.index(i, j, k);
                count[q] += seen as u8;
                seen |= blocked[q];
            }
        }
    }
    count.iter().map(|&c| c == 5).collect()
}

/// Builds the solid of a mesh (see the module docs). The mesh must have a positive extent.
pub fn make_solid(mesh: &Mesh, opts: &SolidOptions) -> Solid {
    let (lo, hi) = mesh.bounds();
    let ext = sub(hi, lo);
    let longest = ext[0].max(ext[1]).max(ext[2]).max(1e-12);
    let h = longest / opts.resolution.max(8) as f64;
    let rmax = ((opts.max_closing_m / h).ceil() as usize).max(1);
    let pad = rmax + 2;
    let n = [0, 1, 2].map(|k| (ext[k] / h).ceil() as usize + 1 + 2 * pad);
    let dims = Dims(n);
    let origin = [0, 1, 2].map(|k| lo[k] - pad as f64 * h);
    let surf = surface_voxels(mesh, origin, h, dims);
    let d_surf = squared_edt(&surf, dims);
    let box_voxels = (ext[0] / h) * (ext[1] / h) * (ext[2] / h);
    let solid_at = |r: usize, five: bool| -> Vec<bool> {
        let r2 = (r * r) as f32;
        let mut blocked: Vec<bool> = d_surf.iter().map(|&d| d <= r2).collect();
        if five {
            let enclosed = enclosed_from_five_sides(&blocked, dims);
            for (b, e) in blocked.iter_mut().zip(&enclosed) {
                *b |= *e;
            }
        }
        let outside = flood_outside(&blocked, dims);
        let d_out = squared_edt(&outside, dims);
        d_out.iter().map(|&d| d > r2).collect()
    };
    // The radius search: first with the flood fill alone; when that fails, or needs more than
    // `opts.small_closing_m`, also with the five-sided enclosure (a shell open at the bottom
    // leaks at every radius, or closes only when its walls' dilations meet), keeping the
    // smaller radius.
    // (the stable radius and its solid if found, the last radius tried and its solid, the
    // volumes per radius).
    type Search = (Option<(usize, Vec<bool>)>, (usize, Vec<bool>), Vec<usize>);
    let search = |five: bool| -> Search {
        let mut volumes = Vec::new();
        let mut prev: Option<(usize, Vec<bool>, usize)> = None;
        for r in 1..=rmax + 1 {
            let s = solid_at(r, five);
            let v = s.iter().filter(|&&b| b).count();
            volumes.push(v);
            if let Some((pr, ps, pv)) = prev.take() {
                let stable = (v as f64 - pv as f64).abs() <= opts.stable * v.max(1) as f64;
                if stable && pv as f64 >= opts.min_fill * box_voxels {
                    return (Some((pr, ps.clone())), (pr, ps), volumes);
                }
            }
            prev = Some((r, s, v));
        }
        let (r, s, _) = prev.expect("at least one radius");
        (None, (r, s), volumes)
    };
    let small = (opts.small_closing_m / h).round() as usize;
    let (mut found, mut last, mut volumes) = search(false);
    let mut five_sided = false;
    if found.as_ref().is_none_or(|(r, _)| *r > small) {
        let (f5, l5, v5) = search(true);
        let count = |s: &Vec<bool>| s.iter().filter(|&&b| b).count();
        let better = match (&found, &f5) {
            (None, Some(_)) => true,
            (Some((_, s0)), Some((_, s5))) => count(s5) > count(s0),
            _ => false,
        };
        if better || (found.is_none() && f5.is_none()) {
            (found, last, volumes, five_sided) = (f5, l5, v5, true);
        }
    }
    let solid_ok = found.is_some();
    let (r, inside) = found.unwrap_or(last);
    let d_in = squared_edt(&inside, dims);
    let outside: Vec<bool> = inside.iter().map(|&b| !b).collect();
    let d_out = squared_edt(&outside, dims);
    let signed = inside
        .iter()
        .zip(d_in.iter().zip(&d_out))
        .map(|(&ins, (&di, &dout))| {
            if ins {
                -((dout.sqrt() - 0.5) * h as f32)
            } else {
                (di.sqrt() - 0.5) * h as f32
            }
        })
        .collect();
    let fill = inside.iter().filter(|&&b| b).count() as f64 / box_voxels.max(1.0);
    Solid {
        origin,
        h,
        dims,
        inside,
        signed,
        report: SolidReport {
            voxel: h,
            closing_voxels: r,
            fill,
            volumes,
            five_sided,
            solid: solid_ok,
        },
    }
}

impl Solid {
    /// Voxel indices of a point (clamped), and whether it was inside the grid.
    fn voxel_of(&self, p: [f64; 3]) -> ([usize; 3], bool) {
        let mut inside = true;
        let idx = [0, 1, 2].map(|k| {
            let f = ((p[k] - self.origin[k]) / self.h).round();
            let n = self.dims.0[k] as f64;
            if f < 0.0 || f >= n {
                inside = false;
            }
            f.clamp(0.0, n - 1.0) as usize
        });
        (idx, inside)
    }

    /// Whether `p` is in a solid voxel (false outside the grid).
    pub fn contains(&self, p: [f64; 3]) -> bool {
        let (v, ok) = self.voxel_of(p);
        ok && self.inside[self.dims.index(v[0], v[1], v[2])]
    }

    /// Trilinear interpolation of the signed voxel distance (metres, negative inside); far
    /// outside the grid, the distance to the grid plus the boundary value.
    pub fn signed_distance(&self, p: [f64; 3]) -> f64 {
        let n = self.dims.0;
        let mut f = [0.0; 3];
        let mut i0 = [0usize; 3];
        let mut extra = 0.0f64;
        for k in 0..3 {
            let x = (p[k] - self.origin[k]) / self.h;
            let xc = x.clamp(0.0, (n[k] - 1) as f64);
            extra += ((x - xc) * self.h).powi(2);
            let b = (xc.floor() as usize).min(n[k].saturating_sub(2));
            i0[k] = b;
            f[k] = xc - b as f64;
        }
        let mut s = 0.0;
        for c in 0..8 {
            let o = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
            let w: f64 = (0..3)
                .map(|k| if o[k] == 1 { f[k] } else { 1.0 - f[k] })
                .product();
            if w == 0.0 {
                continue;
            }
            let idx = [0, 1, 2].map(|k| (i0[k] + o[k]).min(n[k] - 1));
            s += w * self.signed[self.dims.index(idx[0], idx[1], idx[2])] as f64;
        }
        s + extra.sqrt()
    }

    /// Signed voxel distance at a voxel-grid point, for marching cubes.
    pub fn signed_at(&self, i: usize, j: usize, k: usize) -> f32 {
        self.signed[self.dims.index(i, j, k)]
    }
}
