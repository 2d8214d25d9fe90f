//! Triangle meshes for NF-SLAM.
//!
//! * [`Mesh`]: indexed triangle mesh with optional per-vertex normals, PLY and OBJ I/O
//!   (see [`io`] for the exact byte format), area, bounds, area-weighted surface sampling and an
//!   inside test by ray parity.
//! * [`marching_cubes`]: zero level set extraction from a batched scalar field (negative inside,
//!   positive outside), coarse-to-fine, watertight for closed level sets.
//! * [`chamfer_bidirectional`] / [`chamfer_unidirectional`]: the paper's chamfer distance
//!   (mean squared nearest-neighbour distances) on a k-d tree.
//! * [`SurfaceDistance`]: exact point-to-surface distances (closest point on the triangles, a
//!   bounding-volume hierarchy), for chamfer distances of points that lie on a surface.
//! * Car CAD meshes as users bring them: [`orient`] (up, length and front axes and the metric
//!   scale found automatically), [`overrides`] (corrections for the meshes it gets wrong),
//!   [`prep`] ([`prep::load_oriented_car`], the one loader for training, benchmarks and the
//!   synthetic world; [`prep::prepare_car`] adds the outer surface for SDF sampling: [`solid`]
//!   (voxel flood fill with closing, [`edt`]) and [`outer`]), and the first hit of a ray on
//!   the triangles ([`SurfaceDistance::first_hit`]).
//!
//! Architecture invariant: pure and deterministic, no I/O beyond the explicit file functions.

mod chamfer;
mod distance;
pub mod edt;
mod error;
mod inside;
pub mod io;
mod marching;
pub mod orient;
pub mod outer;
pub mod overrides;
pub mod prep;
mod ray;
mod sample;
pub mod solid;

pub use chamfer::{chamfer_bidirectional, chamfer_unidirectional, nearest_sq_distances};
pub use distance::{SurfaceDistance, closest_point_on_triangle};
pub use error::MeshError;
pub use marching::{MarchingStats, marching_cubes, marching_cubes_with_stats};

/// An indexed triangle mesh in metres (or any consistent unit).
///
/// Triangles are counter-clockwise seen from outside (right-hand rule gives the outward normal)
/// for meshes produced by [`marching_cubes`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions.
    pub vertices: Vec<[f64; 3]>,
    /// Unit vertex normals: empty, or exactly one per vertex.
    pub normals: Vec<[f64; 3]>,
    /// Triangles as indices into `vertices`.
    pub triangles: Vec<[u32; 3]>,
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

impl Mesh {
    /// Corner positions of triangle `t`.
    pub fn triangle(&self, t: usize) -> [[f64; 3]; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// Area of triangle `t`.
    pub fn triangle_area(&self, t: usize) -> f64 {
        let [a, b, c] = self.triangle(t);
        0.5 * norm(cross(sub(b, a), sub(c, a)))
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| self.triangle_area(t))
            .sum()
    }

    /// Axis-aligned bounds `(min, max)` of the vertices; `([0;3],[0;3])` for an empty mesh.
    pub fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        if self.vertices.is_empty() {
            return ([0.0; 3], [0.0; 3]);
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for v in &self.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        (lo, hi)
    }

    /// Signed volume by the divergence theorem (positive for outward-oriented closed meshes).
    pub fn signed_volume(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle(t);
                dot(a, cross(b, c)) / 6.0
            })
            .sum()
    }

    /// Checks structural validity: indices in range, normals empty or one per vertex, all
    /// coordinates finite. Returns a description of the first problem.
    pub fn validate(&self) -> Result<(), String> {
        if !self.normals.is_empty() && self.normals.len() != self.vertices.len() {
            return Err(format!(
                "{} normals for {} vertices",
                self.normals.len(),
                self.vertices.len()
            ));
        }
        for (i, v) in self.vertices.iter().enumerate() {
            if v.iter().any(|c| !c.is_finite()) {
                return Err(format!("vertex {i} is not finite: {v:?}"));
            }
        }
        let n = self.vertices.len() as u64;
        for (i, t) in self.triangles.iter().enumerate() {
            if t.iter().any(|&k| k as u64 >= n) {
                return Err(format!("triangle {i} {t:?} indexes past {n} vertices"));
            }
        }
        Ok(())
    }

    /// Counts edges whose two directed half-edges do not pair up exactly once each.
    ///
    /// Zero means the mesh is closed (watertight) and consistently oriented: every undirected
    /// edge is used by exactly two triangles, once in each direction.
    pub fn boundary_or_nonmanifold_edges(&self) -> usize {
        use std::collections::BTreeMap;
        let mut count: BTreeMap<(u32, u32), (u32, u32)> = BTreeMap::new();
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                let e = count.entry((a.min(b), a.max(b))).or_default();
                if a < b {
                    e.0 += 1;
                } else {
                    e.1 += 1;
                }
            }
        }
        count.values().filter(|&&(f, b)| f != 1 || b != 1).count()
    }

    /// Area-weighted uniform samples on the surface, deterministic for a seed.
    pub fn sample_surface(&self, n: usize, seed: u64) -> Vec<[f64; 3]> {
        sample::sample_surface(self, n, seed)
    }

    /// Whether `p` is inside the mesh, by the parity of ray crossings.
    ///
    /// Three rays in fixed, irrational directions are cast and the majority vote is returned,
    /// so a ray grazing an edge or passing through a small hole of a not-quite-watertight mesh
    /// does not flip the answer. For a mesh with large holes, the answer is that of the
    /// majority of the three rays (documented behaviour, used for user meshes in training).
    pub fn contains_by_ray_parity(&self, p: [f64; 3]) -> bool {
        inside::contains_by_ray_parity(self, p)
    }
}
