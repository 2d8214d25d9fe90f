//! The outer surface of a CAD mesh and its signed distance function, from the solid of
//! [`crate::solid`].
//!
//! * **Outer samples**: area-uniform samples of the mesh whose voxel touches the outside of
//!   the solid (one of its 26 neighbours is outside). Interior parts (seats, dashboards,
//!   panels more than a voxel behind the skin) are dropped. Each sample's outward normal is its
//!   triangle's normal, turned towards the side where the solid's signed voxel distance is
//!   larger (probes 1.5 voxels either side).
//! * **Patch samples**: where the closing bridged a hole (a window without glass, a gap
//!   between panels, a wheel-arch gap), the solid's boundary has no mesh triangles. Every
//!   boundary face between a solid and an outside voxel farther than three voxels from every
//!   outer sample gives one patch sample (the face centre moved onto the zero level of the
//!   interpolated signed voxel distance), with the normal of the signed distance's gradient;
//!   each stands for `h^2 / |n|_1` of area ([`OuterSurface::patch_weights`]).
//! * **Signed distance** ([`OuterSurface::signed_distance`]): the distance to the nearest
//!   sample (outer or patch; k-d tree). The sign: within two voxels of the solid's boundary,
//!   the sign of the mean distance to the tangent planes of the 8 nearest samples (one plane
//!   alone misjudges points just outside a convex edge); farther away, the solid's occupancy. The
//!   error of the magnitude is below the sample spacing (about 1 cm for 200 000 samples on a
//!   car); the sign is exact away from the surface and follows the mesh (not the voxels) near
//!   it.

use crate::solid::Solid;
use crate::{Mesh, cross, dot, norm, sub};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The outer surface as samples with outward normals, and the solid behind them.
pub struct OuterSurface {
    /// Sample points (outer mesh samples first, then patch samples).
    pub points: Vec<[f64; 3]>,
    /// Outward unit normals, one per point.
    pub normals: Vec<[f64; 3]>,
    /// Number of outer mesh samples (the first `mesh_samples` points); the rest are patches.
    pub mesh_samples: usize,
    /// Fraction of the mesh's area that is outer surface.
    pub outer_area_fraction: f64,
    /// Patch area over outer mesh area (what the closing added).
    pub patch_fraction: f64,
    /// Area each patch sample stands for (metres^2, in point order after the mesh samples);
    /// an outer mesh sample stands for the outer mesh area over `mesh_samples`.
    pub patch_weights: Vec<f64>,
    /// The solid.
    pub solid: Solid,
    tree: ImmutableKdTree<f64, 3>,
}

impl std::fmt::Debug for OuterSurface {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OuterSurface")
            .field("points", &self.points.len())
            .field("mesh_samples", &self.mesh_samples)
            .field("outer_area_fraction", &self.outer_area_fraction)
            .field("patch_fraction", &self.patch_fraction)
            .field("solid", &self.solid.report)
            .finish()
    }
}

/// Nearest samples whose tangent planes decide the sign near the surface.
const SIGN_NEIGHBOURS: std::num::NonZeroUsize = std::num::NonZeroUsize::new(8).unwrap();

/// Area-uniform samples with their triangle indices.
fn samples_with_triangles(mesh: &Mesh, n: usize, seed: u64) -> Vec<([f64; 3], usize)> {
    let nt = mesh.triangles.len();
    let mut cdf = Vec::with_capacity(nt);
    let mut acc = 0.0;
    for t in 0..nt {
        acc += mesh.triangle_area(t);
        cdf.push(acc);
    }
    if nt == 0 || acc <= 0.0 {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let u: f64 = rng.random::<f64>() * acc;
            let t = cdf.partition_point(|&c| c < u).min(nt - 1);
            let [a, b, c] = mesh.triangle(t);
            let (mut r1, mut r2): (f64, f64) = (rng.random(), rng.random());
            if r1 + r2 > 1.0 {
                r1 = 1.0 - r1;
                r2 = 1.0 - r2;
            }
            (
                [0, 1, 2].map(|k| a[k] + r1 * (b[k] - a[k]) + r2 * (c[k] - a[k])),
                t,
            )
        })
        .collect()
}

fn unit_normal(mesh: &Mesh, t: usize) -> Option<[f64; 3]> {
    let [a, b, c] = mesh.triangle(t);
    let n = cross(sub(b, a), sub(c, a));
    let l = norm(n);
    (l > 0.0 && l.is_finite()).then(|| [n[0] / l, n[1] / l, n[2] / l])
}

impl OuterSurface {
    /// Samples the outer surface of `mesh` (the mesh `solid` was built from): `n` area-uniform
    /// mesh samples before the outer test, patches at the same density.
    pub fn new(mesh: &Mesh, solid: Solid, n: usize, seed: u64) -> OuterSurface {
        let h = solid.h;
        let dims = solid.dims;
        let touches_outside = |p: [f64; 3]| -> bool {
            let c = [0, 1, 2].map(|k| ((p[k] - solid.origin[k]) / h).round() as isize);
            for di in -1..=1 {
                for dj in -1..=1 {
                    for dk in -1..=1 {
                        let v = [c[0] + di, c[1] + dj, c[2] + dk];
                        if (0..3).any(|k| v[k] < 0 || v[k] >= dims.0[k] as isize) {
                            return true;
                        }
                        if !solid.inside[dims.index(v[0] as usize, v[1] as usize, v[2] as usize)] {
                            return true;
                        }
                    }
                }
            }
            false
        };
        let all = samples_with_triangles(mesh, n, seed);
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for (p, t) in &all {
            if !touches_outside(*p) {
                continue;
            }
            let Some(nt) = unit_normal(mesh, *t) else {
                continue;
            };
            let probe =
                |s: f64| solid.signed_distance([0, 1, 2].map(|k| p[k] + s * 1.5 * h * nt[k]));
            let flip = probe(1.0) < probe(-1.0);
            points.push(*p);
            normals.push(if flip { nt.map(|v| -v) } else { nt });
        }
        let mesh_samples = points.len();
        let outer_area_fraction = mesh_samples as f64 / all.len().max(1) as f64;
        // Patches: the solid's boundary away from every outer sample. One sample per
        // boundary voxel face (solid voxel, outside 6-neighbour), moved onto the zero level of
        // the interpolated signed voxel distance along the face normal.
        let mut patch_area = 0.0;
        let mut weights: Vec<f64> = Vec::new();
        if mesh_samples > 0 {
            let near: ImmutableKdTree<f64, 3> =
                ImmutableKdTree::new_from_slice(&points).expect("finite samples");
            let [n0, n1, n2] = dims.0;
            for i in 1..n0 - 1 {
                for j in 1..n1 - 1 {
                    for k in 1..n2 - 1 {
                        if !solid.inside[dims.index(i, j, k)] {
                            continue;
                        }
                        let c = [
                            solid.origin[0] + i as f64 * h,
                            solid.origin[1] + j as f64 * h,
                            solid.origin[2] + k as f64 * h,
                        ];
                        for (axis, sign) in [(0, -1), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1)] {
                            let mut v = [i, j, k];
                            v[axis] = (v[axis] as isize + sign) as usize;
                            if solid.inside[dims.index(v[0], v[1], v[2])] {
                                continue;
                            }
                            let mut nrm = [0.0; 3];
                            nrm[axis] = sign as f64;
                            let mut q = c;
                            q[axis] += 0.5 * h * sign as f64;
                            // One secant step along the normal onto the zero level.
                            let d0 = solid.signed_distance(q);
                            let mut q1 = q;
                            q1[axis] += 0.25 * h * sign as f64;
                            let d1 = solid.signed_distance(q1);
                            if (d1 - d0).abs() > 1e-12 {
                                let t = (-d0 / (d1 - d0) * 0.25).clamp(-0.5, 0.5);
                                q[axis] += t * h * sign as f64;
                            }
                            let d2 = near
                                .query(&q)
                                .nearest_one::<SquaredEuclidean<f64>>()
                                .execute()
                                .distance;
                            if d2 > (3.0 * h) * (3.0 * h) {
                                // Normal from the gradient of the signed voxel distance; a
                                // face stands for h^2 / |n|_1 of surface (the faces of a
                                // surface with unit normal n number |n|_1 / h^2 per area).
                                let g = [0, 1, 2].map(|a| {
                                    let mut qp = q;
                                    let mut qm = q;
                                    qp[a] += 0.5 * h;
                                    qm[a] -= 0.5 * h;
                                    solid.signed_distance(qp) - solid.signed_distance(qm)
                                });
                                let gl = norm(g);
                                let n = if gl > 1e-12 { g.map(|v| v / gl) } else { nrm };
                                let l1 = n[0].abs() + n[1].abs() + n[2].abs();
                                points.push(q);
                                normals.push(n);
                                weights.push(h * h / l1.max(1.0));
                                patch_area += h * h / l1.max(1.0);
                            }
                        }
                    }
                }
            }
        }
        let outer_area = mesh.area() * outer_area_fraction;
        let patch_fraction = if outer_area > 0.0 {
            patch_area / outer_area
        } else {
            0.0
        };
        let tree = ImmutableKdTree::new_from_slice(if points.is_empty() {
            &[[f64::MAX; 3]][..]
        } else {
            &points[..]
        })
        .expect("finite samples");
        OuterSurface {
            points,
            normals,
            mesh_samples,
            outer_area_fraction,
            patch_fraction,
            patch_weights: weights,
            solid,
            tree,
        }
    }

    /// The outer mesh samples (without patches).
    pub fn mesh_points(&self) -> &[[f64; 3]] {
        &self.points[..self.mesh_samples]
    }

    /// Area of the outer surface (mesh part plus patches), given the mesh's area.
    pub fn area(&self, mesh_area: f64) -> f64 {
        mesh_area * self.outer_area_fraction + self.patch_weights.iter().sum::<f64>()
    }

    /// `n` points of the outer surface, area-uniform over the mesh part and the patches
    /// (drawn with replacement from the samples; deterministic for a seed); `mesh_area` is the
    /// mesh's total area.
    pub fn sample(&self, n: usize, mesh_area: f64, seed: u64) -> Vec<[f64; 3]> {
        if self.points.is_empty() {
            return Vec::new();
        }
        let w_mesh = mesh_area * self.outer_area_fraction / self.mesh_samples.max(1) as f64;
        let a_mesh = w_mesh * self.mesh_samples as f64;
        let mut cdf = Vec::with_capacity(self.patch_weights.len());
        let mut acc = a_mesh;
        for w in &self.patch_weights {
            acc += w;
            cdf.push(acc);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let u = rng.random::<f64>() * acc;
                let i = if u < a_mesh || cdf.is_empty() {
                    ((u / w_mesh.max(1e-300)) as usize).min(self.mesh_samples.saturating_sub(1))
                } else {
                    self.mesh_samples + cdf.partition_point(|&c| c < u).min(cdf.len() - 1)
                };
                self.points[i]
            })
            .collect()
    }

    /// Signed distance to the outer surface (negative inside), see the module docs.
    pub fn signed_distance(&self, p: [f64; 3]) -> f64 {
        if self.points.is_empty() {
            return self.solid.signed_distance(p);
        }
        let near = self
            .tree
            .query(&p)
            .nearest_n::<SquaredEuclidean<f64>>(SIGN_NEIGHBOURS)
            .execute();
        let d = near.first().map_or(f64::INFINITY, |n| n.distance.sqrt());
        let sv = self.solid.signed_distance(p);
        let inside = if sv.abs() > 2.0 * self.solid.h {
            sv < 0.0
        } else {
            // The mean signed distance to the tangent planes of the nearest samples: at a
            // convex edge the samples of both faces vote, so a point just outside the edge
            // is not taken for inside by the nearest face's plane alone.
            near.iter()
                .map(|n| {
                    let i = n.item as usize;
                    dot(sub(p, self.points[i]), self.normals[i])
                })
                .sum::<f64>()
                < 0.0
        };
        if inside { -d } else { d }
    }

    /// Whether a point on the mesh is on the outer surface (its voxel touches the outside of
    /// the solid): the test applied to the samples, for ray hits.
    pub fn is_outer(&self, p: [f64; 3]) -> bool {
        if self.points.is_empty() {
            return false;
        }
        let nn = self
            .tree
            .query(&p)
            .nearest_one::<SquaredEuclidean<f64>>()
            .execute();
        (nn.item as usize) < self.mesh_samples && nn.distance.sqrt() < 1.5 * self.solid.h
    }
}
