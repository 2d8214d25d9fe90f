//! Exact squared Euclidean distance transform of a 3D voxel grid (Felzenszwalb and
//! Huttenlocher, "Distance Transforms of Sampled Functions", 2012): three separable passes of
//! the 1D lower envelope of parabolas, linear in the number of voxels.

/// A dense 3D grid of `n[0] x n[1] x n[2]` voxels, index `(i * n[1] + j) * n[2] + k`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims(pub [usize; 3]);

impl Dims {
    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.0[0] * self.0[1] * self.0[2]
    }

    /// Whether the grid has no voxels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear index of voxel `(i, j, k)`.
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.0[1] + j) * self.0[2] + k
    }
}

const INF: f32 = 1e20;

/// 1D squared distance transform of `f` (0 at features, INF elsewhere) into `d`; `v` and `z`
/// are scratch (lengths n and n + 1).
fn edt_1d(f: &[f32], d: &mut [f32], v: &mut [usize], z: &mut [f32]) {
    let sq = |q: usize| (q * q) as f32;
    // Lower envelope of the parabolas of the finite entries.
    let mut k: Option<usize> = None;
    for q in 0..f.len() {
        if f[q] >= INF {
            continue;
        }
        let Some(mut kk) = k else {
            k = Some(0);
            v[0] = q;
            z[0] = -INF;
            z[1] = INF;
            continue;
        };
        let mut s;
        loop {
            let p = v[kk];
            s = ((f[q] + sq(q)) - (f[p] + sq(p))) / (2.0 * (q - p) as f32);
            if s <= z[kk] {
                // z[0] = -INF, so this stops at kk = 0.
                kk -= 1;
            } else {
                break;
            }
        }
        kk += 1;
        v[kk] = q;
        z[kk] = s;
        z[kk + 1] = INF;
        k = Some(kk);
    }
    if k.is_none() {
        d.fill(INF);
        return;
    }
    let mut kk = 0usize;
    for (q, dq) in d.iter_mut().enumerate() {
        while z[kk + 1] < q as f32 {
            kk += 1;
        }
        let p = v[kk];
        let dx = q as f32 - p as f32;
        *dq = dx * dx + f[p];
    }
}

/// Squared distance (in voxels) from every voxel to the nearest voxel where `feature` is
/// true; a very large value (1e20) when there is none.
pub fn squared_edt(feature: &[bool], dims: Dims) -> Vec<f32> {
    let [n0, n1, n2] = dims.0;
    let mut g: Vec<f32> = feature.iter().map(|&b| if b { 0.0 } else { INF }).collect();
    let nmax = n0.max(n1).max(n2);
    let mut f = vec![0f32; nmax];
    let mut d = vec![0f32; nmax];
    let mut v = vec![0usize; nmax];
    let mut z = vec![0f32; nmax + 1];
    // Along k (contiguous).
    for i in 0..n0 {
        for j in 0..n1 {
            let o = dims.index(i, j, 0);
            f[..n2].copy_from_slice(&g[o..o + n2]);
            edt_1d(&f[..n2], &mut d[..n2], &mut v, &mut z);
            g[o..o + n2].copy_from_slice(&d[..n2]);
        }
    }
    // Along j.
    for i in 0..n0 {
        for k in 0..n2 {
            for j in 0..n1 {
                f[j] = g[dims.index(i, j, k)];
            }
            edt_1d(&f[..n1], &mut d[..n1], &mut v, &mut z);
            for j in 0..n1 {
                g[dims.index(i, j, k)] = d[j];
            }
        }
    }
    // Along i.
    for j in 0..n1 {
        for k in 0..n2 {
            for i in 0..n0 {
                f[i] = g[dims.index(i, j, k)];
            }
            edt_1d(&f[..n0], &mut d[..n0], &mut v, &mut z);
            for i in 0..n0 {
                g[dims.index(i, j, k)] = d[i];
            }
        }
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_brute_force() {
        let dims = Dims([7, 5, 6]);
        let mut feat = vec![false; dims.len()];
        let pts = [(0, 0, 0), (6, 4, 5), (3, 2, 1), (3, 2, 2), (1, 4, 5)];
        for p in pts {
            feat[dims.index(p.0, p.1, p.2)] = true;
        }
        let d = squared_edt(&feat, dims);
        for i in 0..7 {
            for j in 0..5 {
                for k in 0..6 {
                    let want = pts
                        .iter()
                        .map(|p| {
                            let a = i as f32 - p.0 as f32;
                            let b = j as f32 - p.1 as f32;
                            let c = k as f32 - p.2 as f32;
                            a * a + b * b + c * c
                        })
                        .fold(f32::INFINITY, f32::min);
                    assert_eq!(d[dims.index(i, j, k)], want, "({i},{j},{k})");
                }
            }
        }
        let none = squared_edt(&vec![false; dims.len()], dims);
        assert!(none.iter().all(|&v| v >= 1e19));
    }
}
