//! Bundle adjustment on top of the factor graph: ORB-SLAM2's local BA schedule
//! (5 robust iterations, outlier removal by the chi-square gate, 10 more without outliers).

use nfslam_geometry::{CHI2_MONO_95, CHI2_STEREO_95};

use crate::graph::solver::{Graph, LmOptions, LmReport, SolveError};
use crate::object_nodes::CHI2_6D_95;

/// Early exit: a phase stops once an accepted step lowers the robust cost by less than this
/// fraction (the remaining steps would move poses by far less than their uncertainty).
pub const MIN_RELATIVE_DECREASE: f64 = 1e-4;

/// What [`bundle_adjust`] did.
#[derive(Clone, Debug, Default)]
pub struct BaReport {
    /// First (robust) phase.
    pub first: LmReport,
    /// Second phase after outlier removal.
    pub second: LmReport,
    /// Factors deactivated as outliers.
    pub outliers: Vec<usize>,
}

/// ORB-SLAM2's local BA schedule on a prepared graph: `iters.0` LM iterations, then every
/// active factor whose chi2 exceeds its gate (12.592 for 6-d camera-object residuals, 7.815 for
/// 3-d, 5.991 for 2-d) or whose point is behind the camera is deactivated, then `iters.1` more
/// iterations. Factors already undefined at the start are deactivated first.
pub fn bundle_adjust(g: &mut Graph, iters: (usize, usize)) -> Result<BaReport, SolveError> {
    // Observations that are undefined at the start (point behind the camera) are outliers.
    let mut outliers = Vec::new();
    for i in 0..g.factors.len() {
        if g.active[i] && g.chi2(i).is_none() {
            g.active[i] = false;
            outliers.push(i);
        }
    }
    let first = g.optimize(&LmOptions {
        max_iterations: iters.0,
        min_relative_decrease: MIN_RELATIVE_DECREASE,
        ..Default::default()
    })?;
    for i in 0..g.factors.len() {
        if !g.active[i] {
            continue;
        }
        let gate = match g.factors[i].dim() {
            d if d >= 6 => CHI2_6D_95,
            d if d >= 3 => CHI2_STEREO_95,
            _ => CHI2_MONO_95,
        };
        match g.chi2(i) {
            Some(c) if c <= gate => {}
            _ => {
                g.active[i] = false;
                outliers.push(i);
            }
        }
    }
    let second = g.optimize(&LmOptions {
        max_iterations: iters.1,
        min_relative_decrease: MIN_RELATIVE_DECREASE,
        ..Default::default()
    })?;
    Ok(BaReport {
        first,
        second,
        outliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::ba_problem as synthetic;
    use nfslam_geometry::StereoCamera;
    use nfslam_geometry::lie::se3_log;

    #[test]
    fn perturbed_poses_and_points_converge_back() {
        let (truth, mut g) = synthetic(8, 400, usize::MAX, 11);
        let before = g.cost();
        let r = bundle_adjust(&mut g, (5, 10)).unwrap();
        assert!(r.second.final_cost < 1e-2 * before, "{before} -> {r:?}");
        for (a, b) in g.values.poses.iter().zip(&truth.poses) {
            let e = se3_log(&(a * b.inverse()));
            assert!(
                e.fixed_rows::<3>(0).norm() < 1e-3 && e.fixed_rows::<3>(3).norm() < 0.02,
                "{e}"
            );
        }
        // Point errors in units of the single-view stereo depth std (sigma_z = z^2 sigma / bf,
        // disparity sigma = 0.3 sqrt(2/3) px for uniform +-0.3 px noise): several views must do better than one.
        let cam = StereoCamera::kitti_00();
        let mut norm = 0.0;
        for (a, b) in g.values.points.iter().zip(&truth.points) {
            let sigma_z = b.z * b.z * (0.3 * (2.0f64 / 3.0).sqrt()) / cam.bf();
            norm += (a - b).norm() / sigma_z;
        }
        norm /= truth.points.len() as f64;
        assert!(norm < 1.0, "mean normalised point error {norm}");
        // Fixed poses did not move.
        assert_eq!(g.values.poses[0], truth.poses[0]);
        // Noise of +-0.3 px stays inside the gate: (almost) nothing is an outlier.
        assert!(
            r.outliers.len() < g.factors.len() / 100,
            "{}",
            r.outliers.len()
        );
        // Deterministic: the same problem gives the same bytes.
        let (_, mut g2) = synthetic(8, 400, usize::MAX, 11);
        bundle_adjust(&mut g2, (5, 10)).unwrap();
        assert_eq!(g.values.poses, g2.values.poses);
        assert_eq!(g.values.points, g2.values.points);
    }

    #[test]
    fn schur_step_equals_dense_gauss_newton_step() {
        // One undamped step through the Schur path must equal the full dense GN step.
        let (_, g) = synthetic(4, 60, usize::MAX, 5);
        let st_values = g.values.clone();
        // Dense: assemble J over all free variables by finite composition of factor Jacobians.
        let free_poses: Vec<usize> = (0..4).filter(|i| !g.fixed_poses[*i]).collect();
        let np = free_poses.len() * 6;
        let n = np + 3 * st_values.points.len();
        let mut h = nalgebra::DMatrix::<f64>::zeros(n, n);
        let mut b = nalgebra::DVector::<f64>::zeros(n);
        for f in &g.factors {
            let l = f.linearize(&st_values).unwrap();
            let (_, w) = f.robust().apply(l.chi2());
            let mut j = nalgebra::DMatrix::<f64>::zeros(l.dim, n);
            for (k, v) in f.variables().iter().enumerate() {
                let (off, d) = match *v {
                    crate::graph::VarId::Pose(i) => match free_poses.iter().position(|&p| p == i) {
                        Some(q) => (q * 6, 6),
                        None => continue,
                    },
                    crate::graph::VarId::Point(p) => (np + 3 * p, 3),
                };
                for r in 0..l.dim {
                    for c in 0..d {
                        j[(r, off + c)] = l.jacobians[k][r][c];
                    }
                }
            }
            let res = nalgebra::DVector::from_row_slice(&l.residual[..l.dim]);
            h += w * j.transpose() * &j;
            b -= w * j.transpose() * res;
        }
        // Unobserved points make H singular: damp both paths identically.
        let lambda = 1e-9;
        for i in 0..n {
            h[(i, i)] += lambda;
        }
        let dense = h.cholesky().unwrap().solve(&b);
        let st = g.structure().unwrap();
        let ne = g.assemble(&st);
        let (dxc, dxp) = g.solve(&st, &ne, lambda).unwrap();
        for (c, &pose) in st.pose_of.iter().enumerate() {
            let q = free_poses.iter().position(|&x| x == pose).unwrap();
            for k in 0..6 {
                let (d, e) = (dxc[6 * c + k], dense[6 * q + k]);
                assert!(
                    (d - e).abs() < 1e-6 * (1.0 + e.abs()),
                    "pose {pose}: {d} vs {e}"
                );
            }
        }
        for (rp, d) in dxp.iter().enumerate() {
            let p = st.point_of[rp];
            for k in 0..3 {
                let e = dense[np + 3 * p + k];
                assert!(
                    (d[k] - e).abs() < 1e-6 * (1.0 + e.abs()),
                    "point {p}: {d} vs {e}"
                );
            }
        }
    }
}
