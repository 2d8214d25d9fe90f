//! SE3 pose-graph optimisation (ORB-SLAM2's essential-graph optimisation; stereo, so the scale
//! is known and the graph is SE3 rather than Sim3): Levenberg-Marquardt on the normal equations
//! assembled as a sparse matrix and factorised by faer's sparse Cholesky.
//!
//! Poses are `T_iw` (world to camera), left-perturbed `T_iw <- exp(d_i) T_iw`. An edge `(i, j)`
//! measures `Z_ij = T_iw T_jw^-1`; its residual is `log(Z_ij^-1 T_iw T_jw^-1)`. Jacobians are
//! central differences of that residual (6 x 12 per edge, cheap next to the factorisation).

use std::collections::BTreeMap;

use faer::Mat;
use faer::linalg::solvers::Solve;
use faer::sparse::{SparseColMat, Triplet};
use nalgebra::Vector6;
use nfslam_geometry::Se3;
use nfslam_geometry::lie::{se3_left_update, se3_log};

/// One relative-pose constraint.
#[derive(Clone, Copy, Debug)]
pub struct PoseEdge {
    /// First pose.
    pub i: usize,
    /// Second pose.
    pub j: usize,
    /// Measured `T_iw T_jw^-1`.
    pub z: Se3,
    /// Information weight (the same on all six components).
    pub weight: f64,
}

/// Errors of the pose graph.
#[derive(Debug, thiserror::Error)]
pub enum PoseGraphError {
    /// The normal equations are not positive definite even with damping.
    #[error("pose graph: normal equations not positive definite")]
    NotPositiveDefinite,
    /// An edge refers to a pose that does not exist.
    #[error("pose graph: edge ({i}, {j}) with {n} poses")]
    BadEdge {
        /// First index.
        i: usize,
        /// Second index.
        j: usize,
        /// Number of poses.
        n: usize,
    },
}

fn residual(z: &Se3, ti: &Se3, tj: &Se3) -> Vector6<f64> {
    se3_log(&(z.inverse() * ti * tj.inverse()))
}

/// Total weighted squared error.
pub fn cost(poses: &[Se3], edges: &[PoseEdge]) -> f64 {
    edges
        .iter()
        .map(|e| e.weight * residual(&e.z, &poses[e.i], &poses[e.j]).norm_squared())
        .sum()
}

/// Optimises `poses` in place (fixed ones stay), at most `iterations` LM steps; returns the
/// final cost.
pub fn optimize(
    poses: &mut [Se3],
    fixed: &[bool],
    edges: &[PoseEdge],
    iterations: usize,
) -> Result<f64, PoseGraphError> {
    let n = poses.len();
    for e in edges {
        if e.i >= n || e.j >= n {
            return Err(PoseGraphError::BadEdge { i: e.i, j: e.j, n });
        }
    }
    // Free pose index.
    let mut var = vec![usize::MAX; n];
    let mut nv = 0;
    for i in 0..n {
        if !fixed[i] {
            var[i] = nv;
            nv += 1;
        }
    }
    let mut cur = cost(poses, edges);
    if nv == 0 {
        return Ok(cur);
    }
    let dim = 6 * nv;
    let mut lambda = 1e-6;
    let h = 1e-6;
    for _ in 0..iterations {
        let mut hm: BTreeMap<(usize, usize), f64> = BTreeMap::new();
        let mut b = vec![0.0; dim];
        for e in edges {
            let r = residual(&e.z, &poses[e.i], &poses[e.j]);
            let mut jac = [[0.0f64; 12]; 6];
            for (side, idx) in [(0usize, e.i), (1usize, e.j)] {
                if var[idx] == usize::MAX {
                    continue;
                }
                for c in 0..6 {
                    let mut d = Vector6::zeros();
                    d[c] = h;
                    let (mut pp, mut pm) = (poses[e.i], poses[e.j]);
                    let (mut qp, mut qm) = (poses[e.i], poses[e.j]);
                    if side == 0 {
                        pp = se3_left_update(&d, &poses[e.i]);
                        qp = se3_left_update(&(-d), &poses[e.i]);
                    } else {
                        pm = se3_left_update(&d, &poses[e.j]);
                        qm = se3_left_update(&(-d), &poses[e.j]);
                    }
                    let rp = residual(&e.z, &pp, &pm);
                    let rm = residual(&e.z, &qp, &qm);
                    for k in 0..6 {
                        jac[k][6 * side + c] = (rp[k] - rm[k]) / (2.0 * h);
                    }
                }
            }
            let blocks = [(0usize, e.i), (1usize, e.j)];
            for &(sa, ia) in &blocks {
                let va = var[ia];
                if va == usize::MAX {
                    continue;
                }
                for ca in 0..6 {
                    let row = 6 * va + ca;
                    let mut g = 0.0;
                    for k in 0..6 {
                        g += jac[k][6 * sa + ca] * r[k];
                    }
                    b[row] -= e.weight * g;
                    for &(sb, ib) in &blocks {
                        let vb = var[ib];
                        if vb == usize::MAX {
                            continue;
                        }
                        for cb in 0..6 {
                            let col = 6 * vb + cb;
                            if col > row {
                                continue;
                            }
                            let mut s = 0.0;
                            for k in 0..6 {
                                s += jac[k][6 * sa + ca] * jac[k][6 * sb + cb];
                            }
                            *hm.entry((row, col)).or_default() += e.weight * s;
                        }
                    }
                }
            }
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut trip: Vec<Triplet<usize, usize, f64>> = hm
                .iter()
                .map(|(&(r, c), &v)| Triplet::new(r, c, v))
                .collect();
            for d in 0..dim {
                let diag = hm.get(&(d, d)).copied().unwrap_or(0.0);
                trip.push(Triplet::new(d, d, lambda * diag.max(1e-9) + 1e-12));
            }
            let a = SparseColMat::<usize, f64>::try_new_from_triplets(dim, dim, &trip)
                .map_err(|_| PoseGraphError::NotPositiveDefinite)?;
            let Ok(llt) = a.sp_cholesky(faer::Side::Lower) else {
                lambda *= 10.0;
                continue;
            };
            let rhs = Mat::from_fn(dim, 1, |i, _| b[i]);
            let x = llt.solve(&rhs);
            let mut trial = poses.to_vec();
            for i in 0..n {
                if var[i] == usize::MAX {
                    continue;
                }
                let d = Vector6::from_fn(|k, _| x[(6 * var[i] + k, 0)]);
                trial[i] = se3_left_update(&d, &poses[i]);
            }
            let c = cost(&trial, edges);
            if c < cur {
                poses.copy_from_slice(&trial);
                let rel = (cur - c) / cur.max(1e-300);
                cur = c;
                lambda = (lambda / 10.0).max(1e-12);
                improved = rel > 1e-9;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Ok(cur)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nfslam_geometry::lie::se3_exp;

    /// A square loop of poses with odometry edges that drift, plus an exact loop edge: the
    /// optimisation pulls the last pose back next to the truth.
    #[test]
    fn loop_edge_removes_drift() {
        let n = 20;
        let truth: Vec<Se3> = (0..n)
            .map(|i| {
                let a = i as f64 / n as f64 * std::f64::consts::TAU;
                let wc = Se3::from_parts(
                    nalgebra::Translation3::new(10.0 * a.cos(), 0.0, 10.0 * a.sin()),
                    nalgebra::UnitQuaternion::from_euler_angles(0.0, -a, 0.0),
                );
                wc.inverse()
            })
            .collect();
        let drift = se3_exp(&Vector6::new(0.0, 0.01, 0.0, 0.02, 0.0, 0.01));
        let mut edges = Vec::new();
        let mut est = vec![truth[0]];
        for i in 1..n {
            let z = truth[i - 1] * truth[i].inverse();
            let zd = z * drift;
            edges.push(PoseEdge {
                i: i - 1,
                j: i,
                z: zd,
                weight: 1.0,
            });
            let prev = est[i - 1];
            est.push(zd.inverse() * prev);
        }
        edges.push(PoseEdge {
            i: n - 1,
            j: 0,
            z: truth[n - 1] * truth[0].inverse(),
            weight: 1.0,
        });
        let err = |p: &[Se3]| {
            (p[n - 1].inverse().translation.vector - truth[n - 1].inverse().translation.vector)
                .norm()
        };
        let before = err(&est);
        let mut fixed = vec![false; n];
        fixed[0] = true;
        let c0 = cost(&est, &edges);
        let c = optimize(&mut est, &fixed, &edges, 20).unwrap();
        assert!(c < 0.01 * c0, "cost {c0} -> {c}");
        let after = err(&est);
        assert!(after < 0.2 * before, "end error {before} -> {after}");
        assert_eq!(est[0], truth[0], "fixed pose moved");
    }
}
