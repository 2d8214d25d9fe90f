use crate::Mesh;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub(crate) fn sample_surface(mesh: &Mesh, n: usize, seed: u64) -> Vec<[f64; 3]> {
    let nt = mesh.triangles.len();
    if nt == 0 || n == 0 {
        return Vec::new();
    }
    let mut cdf = Vec::with_capacity(nt);
    let mut acc = 0.0;
    for t in 0..nt {
        acc += mesh.triangle_area(t);
        cdf.push(acc);
    }
    if acc <= 0.0 {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let u: f64 = rng.random::<f64>() * acc;
        let t = cdf.partition_point(|&c| c < u).min(nt - 1);
        let [a, b, c] = mesh.triangle(t);
        let mut r1: f64 = rng.random();
        let mut r2: f64 = rng.random();
        if r1 + r2 > 1.0 {
            r1 = 1.0 - r1;
            r2 = 1.0 - r2;
        }
        out.push([
            a[0] + r1 * (b[0] - a[0]) + r2 * (c[0] - a[0]),
            a[1] + r1 * (b[1] - a[1]) + r2 * (c[1] - a[1]),
            a[2] + r1 * (b[2] - a[2]) + r2 * (c[2] - a[2]),
        ]);
    }
    out
}
