//! Ray casting on the bounding-volume hierarchy of [`SurfaceDistance`]: the first
//! intersection of a ray with a mesh (two-sided triangles), for partial views of CAD meshes.

use crate::distance::Node;
use crate::{SurfaceDistance, cross, dot, sub};

/// Möller-Trumbore, two-sided: the ray parameter of the intersection, if any.
fn ray_triangle(o: [f64; 3], d: [f64; 3], a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> Option<f64> {
    let e1 = sub(b, a);
    let e2 = sub(c, a);
    let pv = cross(d, e2);
    let det = dot(e1, pv);
    if det.abs() < 1e-300 {
        return None;
    }
    let inv = 1.0 / det;
    let tv = sub(o, a);
    let u = dot(tv, pv) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let qv = cross(tv, e1);
    let v = dot(d, qv) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    Some(dot(e2, qv) * inv)
}

/// Entry parameter of the ray into a node's box within `(t_min, t_max)`, if it enters.
fn slab(n: &Node, o: [f64; 3], inv: [f64; 3], t_min: f64, t_max: f64) -> Option<f64> {
    let (mut t0, mut t1) = (t_min, t_max);
    for k in 0..3 {
        let a = (n.lo[k] - o[k]) * inv[k];
        let b = (n.hi[k] - o[k]) * inv[k];
        let (a, b) = if a <= b { (a, b) } else { (b, a) };
        // NaN (a ray lying in a face plane) leaves the bounds as they are.
        if a > t0 {
            t0 = a;
        }
        if b < t1 {
            t1 = b;
        }
        if t0 > t1 {
            return None;
        }
    }
    Some(t0)
}

impl SurfaceDistance {
    /// The smallest `t` in `(t_min, t_max)` where the ray `o + t d` meets a triangle.
    pub fn first_hit(&self, o: [f64; 3], d: [f64; 3], t_min: f64, t_max: f64) -> Option<f64> {
        if self.nodes.is_empty() {
            return None;
        }
        let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
        let mut best: Option<f64> = None;
        let mut t_best = t_max;
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let n = &self.nodes[ni];
            if slab(n, o, inv, t_min, t_best).is_none() {
                continue;
            }
            if n.count > 0 {
                let s = n.first as usize;
                for &ti in &self.order[s..s + n.count as usize] {
                    let [a, b, c] = self.tris[ti as usize];
                    if let Some(t) = ray_triangle(o, d, a, b, c)
                        && t > t_min
                        && t < t_best
                    {
                        t_best = t;
                        best = Some(t);
                    }
                }
            } else {
                let (l, r) = (n.first as usize, n.first as usize + 1);
                let tl = slab(&self.nodes[l], o, inv, t_min, t_best);
                let tr = slab(&self.nodes[r], o, inv, t_min, t_best);
                // Visit the nearer child first (pushed last).
                match (tl, tr) {
                    (Some(a), Some(b)) if a <= b => stack.extend([r, l]),
                    (Some(_), Some(_)) => stack.extend([l, r]),
                    (Some(_), None) => stack.push(l),
                    (None, Some(_)) => stack.push(r),
                    (None, None) => {}
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn first_hit_matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut tris = Vec::new();
        for _ in 0..300 {
            let c = [0, 1, 2].map(|_| rng.random::<f64>() * 4.0 - 2.0);
            tris.push([0, 1, 2].map(|_| [0, 1, 2].map(|k| c[k] + rng.random::<f64>() * 0.6 - 0.3)));
        }
        let sd = SurfaceDistance::from_triangles(tris.clone());
        let mut hits = 0;
        for i in 0..500 {
            let o = [0, 1, 2].map(|_| rng.random::<f64>() * 8.0 - 4.0);
            // Aimed at a random point of the cluster, so that many rays hit.
            let target = [0, 1, 2].map(|_| rng.random::<f64>() * 3.0 - 1.5);
            let mut d = [0, 1, 2].map(|k| target[k] - o[k]);
            if i % 10 == 0 {
                d[1] = 0.0; // parallel to a slab: the infinite inverse
            }
            let l = dot(d, d).sqrt();
            let d = d.map(|v| v / l);
            let brute = tris
                .iter()
                .filter_map(|t| {
                    ray_triangle(o, d, t[0], t[1], t[2]).filter(|&t| t > 0.0 && t < 100.0)
                })
                .fold(None, |acc: Option<f64>, t| {
                    Some(acc.map_or(t, |a| a.min(t)))
                });
            assert_eq!(sd.first_hit(o, d, 0.0, 100.0), brute);
            hits += brute.is_some() as usize;
        }
        assert!(hits > 50, "{hits} hits");
    }
}
