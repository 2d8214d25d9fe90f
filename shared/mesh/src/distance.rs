//! Exact point-to-surface distances: a bounding-volume hierarchy over a mesh's triangles.
//!
//! The chamfer distances of [`crate::chamfer_unidirectional`] compare two point sets, so a
//! point lying exactly on a surface is still a sample spacing away from the nearest sample.
//! [`SurfaceDistance`] measures to the triangles themselves (closest point on a triangle as in
//! Ericson, *Real-Time Collision Detection*, 5.1.5), so a point on the surface is at distance 0,
//! whatever the triangle sizes (CAD meshes have long thin triangles; a k-d tree of vertices or
//! centroids would need a search radius as large as the largest triangle).

use crate::{Mesh, dot, sub};

/// Triangles per BVH leaf.
const LEAF: usize = 4;

#[derive(Clone, Debug)]
pub(crate) struct Node {
    pub(crate) lo: [f64; 3],
    pub(crate) hi: [f64; 3],
    /// Leaf: `first..first+count` in `order`; inner: `count == 0`, children at `first`, `first+1`.
    pub(crate) first: u32,
    pub(crate) count: u32,
}

/// A query structure for the exact distance from points to a triangle mesh's surface.
///
/// Deterministic: the hierarchy depends only on the triangles, and a query returns the smallest
/// distance over all triangles (ties do not change the distance).
#[derive(Clone, Debug)]
pub struct SurfaceDistance {
    pub(crate) tris: Vec<[[f64; 3]; 3]>,
    pub(crate) order: Vec<u32>,
    pub(crate) nodes: Vec<Node>,
}

fn tri_bounds(t: &[[f64; 3]; 3]) -> ([f64; 3], [f64; 3]) {
    let mut lo = t[0];
    let mut hi = t[0];
    for p in &t[1..] {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}

/// Squared distance from `p` to the box `[lo, hi]` (0 inside).
fn box_sq_distance(p: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> f64 {
    let mut d = 0.0;
    for k in 0..3 {
        let e = (lo[k] - p[k]).max(0.0).max(p[k] - hi[k]);
        d += e * e;
    }
    d
}

/// Closest point to `p` on triangle (a, b, c) (Ericson 5.1.5); exact for degenerate triangles
/// too (they reduce to a segment or a point through the same region tests).
pub fn closest_point_on_triangle(p: [f64; 3], a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> [f64; 3] {
    let add =
        |o: [f64; 3], d: [f64; 3], s: f64| [o[0] + s * d[0], o[1] + s * d[1], o[2] + s * d[2]];
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = sub(p, b);
    let d3 = dot(ab, bp);
    let d4 = dot(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let den = d1 - d3;
        return if den > 0.0 { add(a, ab, d1 / den) } else { a };
    }
    let cp = sub(p, c);
    let d5 = dot(ab, cp);
    let d6 = dot(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let den = d2 - d6;
        return if den > 0.0 { add(a, ac, d2 / den) } else { a };
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let den = (d4 - d3) + (d5 - d6);
        return if den > 0.0 {
            add(b, sub(c, b), (d4 - d3) / den)
        } else {
            b
        };
    }
    let sum = va + vb + vc;
    if sum.abs() < f64::MIN_POSITIVE {
        // Degenerate triangle classified as interior: fall back to its nearest corner/edge.
        return [a, b, c]
            .into_iter()
            .min_by(|x, y| dot(sub(p, *x), sub(p, *x)).total_cmp(&dot(sub(p, *y), sub(p, *y))))
            .unwrap_or(a);
    }
    let v = vb / sum;
    let w = vc / sum;
    [
        a[0] + ab[0] * v + ac[0] * w,
        a[1] + ab[1] * v + ac[1] * w,
        a[2] + ab[2] * v + ac[2] * w,
    ]
}

impl SurfaceDistance {
    /// Builds the hierarchy over the mesh's triangles (vertices as they are: transform the mesh
    /// first to measure in another frame). Triangles with out-of-range indices are skipped.
    pub fn new(mesh: &Mesh) -> SurfaceDistance {
        let n = mesh.vertices.len();
        let tris: Vec<[[f64; 3]; 3]> = mesh
            .triangles
            .iter()
            .filter(|t| t.iter().all(|&i| (i as usize) < n))
            .map(|&[a, b, c]| {
                [
                    mesh.vertices[a as usize],
                    mesh.vertices[b as usize],
                    mesh.vertices[c as usize],
                ]
            })
            .filter(|t| t.iter().flatten().all(|v| v.is_finite()))
            .collect();
        Self::from_triangles(tris)
    }

    /// Builds the hierarchy over explicit triangles.
    pub fn from_triangles(tris: Vec<[[f64; 3]; 3]>) -> SurfaceDistance {
        let mut order: Vec<u32> = (0..tris.len() as u32).collect();
        let centroids: Vec<[f64; 3]> = tris
            .iter()
            .map(|t| {
                [
                    (t[0][0] + t[1][0] + t[2][0]) / 3.0,
                    (t[0][1] + t[1][1] + t[2][1]) / 3.0,
                    (t[0][2] + t[1][2] + t[2][2]) / 3.0,
                ]
            })
            .collect();
        let mut nodes = Vec::new();
        if !tris.is_empty() {
            nodes.push(Node {
                lo: [0.0; 3],
                hi: [0.0; 3],
                first: 0,
                count: 0,
            });
            // Iterative build: (node index, range start, range end).
            let mut stack = vec![(0usize, 0usize, tris.len())];
            while let Some((ni, s, e)) = stack.pop() {
                let mut lo = [f64::INFINITY; 3];
                let mut hi = [f64::NEG_INFINITY; 3];
                for &t in &order[s..e] {
                    let (a, b) = tri_bounds(&tris[t as usize]);
                    for k in 0..3 {
                        lo[k] = lo[k].min(a[k]);
                        hi[k] = hi[k].max(b[k]);
                    }
                }
                nodes[ni].lo = lo;
                nodes[ni].hi = hi;
                if e - s <= LEAF {
                    nodes[ni].first = s as u32;
                    nodes[ni].count = (e - s) as u32;
                    continue;
                }
                // Median split of the centroids along the longest axis of their bounds.
                let mut clo = [f64::INFINITY; 3];
                let mut chi = [f64::NEG_INFINITY; 3];
                for &t in &order[s..e] {
                    let c = centroids[t as usize];
                    for k in 0..3 {
                        clo[k] = clo[k].min(c[k]);
                        chi[k] = chi[k].max(c[k]);
                    }
                }
                let axis = (0..3)
                    .max_by(|&i, &j| (chi[i] - clo[i]).total_cmp(&(chi[j] - clo[j])))
                    .unwrap_or(0);
                let mid = s + (e - s) / 2;
                order[s..e].select_nth_unstable_by(mid - s, |&x, &y| {
                    centroids[x as usize][axis]
                        .total_cmp(&centroids[y as usize][axis])
                        .then(x.cmp(&y))
                });
                let left = nodes.len();
                for _ in 0..2 {
                    nodes.push(Node {
                        lo: [0.0; 3],
                        hi: [0.0; 3],
                        first: 0,
                        count: 0,
                    });
                }
                nodes[ni].first = left as u32;
                nodes[ni].count = 0;
                stack.push((left + 1, mid, e));
                stack.push((left, s, mid));
            }
        }
        SurfaceDistance { tris, order, nodes }
    }

    /// Number of triangles indexed.
    pub fn triangles(&self) -> usize {
        self.tris.len()
    }

    /// Squared distance from `p` to the nearest point of the surface, and that point;
    /// `None` for a surface without triangles.
    pub fn closest(&self, p: [f64; 3]) -> Option<(f64, [f64; 3])> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut best = (f64::INFINITY, [0.0; 3]);
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let node = &self.nodes[ni];
            if box_sq_distance(p, node.lo, node.hi) >= best.0 {
                continue;
            }
            if node.count > 0 {
                let s = node.first as usize;
                for &t in &self.order[s..s + node.count as usize] {
                    let [a, b, c] = self.tris[t as usize];
                    let q = closest_point_on_triangle(p, a, b, c);
                    let d = dot(sub(p, q), sub(p, q));
                    if d < best.0 {
                        best = (d, q);
                    }
                }
            } else {
                let (l, r) = (node.first as usize, node.first as usize + 1);
                let dl = box_sq_distance(p, self.nodes[l].lo, self.nodes[l].hi);
                let dr = box_sq_distance(p, self.nodes[r].lo, self.nodes[r].hi);
                // Visit the nearer child first (pushed last).
                if dl <= dr {
                    stack.push(r);
                    stack.push(l);
                } else {
                    stack.push(l);
                    stack.push(r);
                }
            }
        }
        Some(best)
    }

    /// Squared distance from `p` to the surface (infinity for an empty surface).
    pub fn sq_distance(&self, p: [f64; 3]) -> f64 {
        self.closest(p).map_or(f64::INFINITY, |(d, _)| d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(tris: &[[[f64; 3]; 3]], p: [f64; 3]) -> f64 {
        tris.iter()
            .map(|t| {
                let q = closest_point_on_triangle(p, t[0], t[1], t[2]);
                dot(sub(p, q), sub(p, q))
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn closest_point_regions_of_one_triangle() {
        let (a, b, c) = ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        // Interior: straight above the face.
        let close = |p: [f64; 3], q: [f64; 3]| (0..3).all(|k| (p[k] - q[k]).abs() < 1e-15);
        assert!(close(
            closest_point_on_triangle([0.2, 0.3, 2.0], a, b, c),
            [0.2, 0.3, 0.0]
        ));
        // Vertex regions.
        assert_eq!(closest_point_on_triangle([-1.0, -1.0, 0.5], a, b, c), a);
        assert_eq!(closest_point_on_triangle([2.0, -0.5, 0.0], a, b, c), b);
        assert_eq!(closest_point_on_triangle([-0.5, 3.0, 0.0], a, b, c), c);
        // Edge regions.
        assert!(close(
            closest_point_on_triangle([0.5, -2.0, 0.0], a, b, c),
            [0.5, 0.0, 0.0]
        ));
        let q = closest_point_on_triangle([1.0, 1.0, 0.0], a, b, c);
        assert!((q[0] - 0.5).abs() < 1e-15 && (q[1] - 0.5).abs() < 1e-15);
        // Degenerate (all corners equal).
        assert_eq!(closest_point_on_triangle([1.0, 1.0, 1.0], a, a, a), a);
    }

    #[test]
    fn bvh_matches_brute_force_on_a_random_soup() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut r = |s: f64| rng.random_range(-s..s);
        let mut tris = Vec::new();
        for _ in 0..500 {
            let c = [r(5.0), r(5.0), r(5.0)];
            let t = [0, 1, 2].map(|_| [c[0] + r(0.6), c[1] + r(0.6), c[2] + r(0.6)]);
            tris.push(t);
        }
        // One long sliver, like a CAD panel.
        tris.push([[-9.0, 0.0, 0.0], [9.0, 0.0, 0.0], [9.0, 0.01, 0.0]]);
        let sd = SurfaceDistance::from_triangles(tris.clone());
        for _ in 0..300 {
            let p = [r(8.0), r(8.0), r(8.0)];
            let (a, b) = (sd.sq_distance(p), brute(&tris, p));
            assert!((a - b).abs() <= 1e-12 * (1.0 + b), "{a} vs {b}");
        }
    }

    #[test]
    fn points_on_the_surface_are_at_zero_distance() {
        let mesh = Mesh {
            vertices: vec![
                [0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [0.0, 3.0, 0.0],
                [0.0, 0.0, 1.0],
            ],
            normals: vec![],
            triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        };
        let sd = SurfaceDistance::new(&mesh);
        for p in mesh.sample_surface(200, 3) {
            assert!(sd.sq_distance(p) < 1e-24);
        }
        assert!(
            SurfaceDistance::new(&Mesh::default())
                .closest([0.0; 3])
                .is_none()
        );
    }
}
