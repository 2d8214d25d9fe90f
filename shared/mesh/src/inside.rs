use crate::{Mesh, cross, dot, sub};

/// Fixed ray directions (not axis aligned, irrational ratios) for the parity votes.
const DIRS: [[f64; 3]; 3] = [
    [0.577_215_664_9, 0.301_9, 0.759_134_856_3],
    [-0.618_033_988_7, 0.707_3, 0.343_145_750_5],
    [0.267_949_192_4, -0.841_470_984_8, -0.469_846_310_4],
];

/// Möller-Trumbore: does the ray `o + t d`, t > 0, cross triangle (a, b, c)?
fn ray_hits(o: [f64; 3], d: [f64; 3], a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> bool {
    let e1 = sub(b, a);
    let e2 = sub(c, a);
    let pv = cross(d, e2);
    let det = dot(e1, pv);
    if det.abs() < 1e-300 {
        return false;
    }
    let inv = 1.0 / det;
    let tv = sub(o, a);
    let u = dot(tv, pv) * inv;
    if !(0.0..=1.0).contains(&u) {
        return false;
    }
    let qv = cross(tv, e1);
    let v = dot(d, qv) * inv;
    if v < 0.0 || u + v > 1.0 {
        return false;
    }
    dot(e2, qv) * inv > 0.0
}

pub(crate) fn contains_by_ray_parity(mesh: &Mesh, p: [f64; 3]) -> bool {
    let mut votes = 0;
    for d in DIRS {
        let mut hits = 0usize;
        for t in 0..mesh.triangles.len() {
            let [a, b, c] = mesh.triangle(t);
            if ray_hits(p, d, a, b, c) {
                hits += 1;
            }
        }
        if hits % 2 == 1 {
            votes += 1;
        }
    }
    votes >= 2
}
