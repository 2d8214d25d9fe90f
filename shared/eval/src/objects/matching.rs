//! One-to-one assignment of estimated objects to ground-truth vehicles on 3D IoU.
//!
//! The assignment maximises the total IoU over pairs whose IoU reaches a threshold (Hungarian
//! algorithm, O(n^3), exact), rather than greedily taking the best pair first: in a row of parked
//! cars a greedy choice can give one estimate that straddles two cars to the wrong one and leave
//! its neighbour unmatched, while the optimum is unique for generic IoUs and does not depend on
//! the order of the inputs (ties aside).
//!
//! Threshold: [`DEFAULT_IOU_THRESHOLD`] = 0.1. Low on purpose: an estimate that is a poor but
//! real reconstruction of a car stays matched and its low IoU enters the statistics, instead of
//! disappearing into the "missed" count and flattering the mean. Parked cars stand at least
//! 0.6 m apart, so an estimate of one car reaches 0.1 with its neighbour only when it is already
//! displaced by most of a car length.

use serde::Serialize;

use super::box3d::OrientedBox;

/// Default IoU a pair needs to be matched.
pub const DEFAULT_IOU_THRESHOLD: f64 = 0.1;

/// One matched pair.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Match {
    /// Index into the estimates.
    pub estimate: usize,
    /// Index into the ground truth.
    pub truth: usize,
    /// Their 3D IoU.
    pub iou: f64,
}

/// Result of [`match_boxes`].
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Matching {
    /// Matched pairs, by increasing estimate index.
    pub matches: Vec<Match>,
    /// Estimates without a match, increasing.
    pub unmatched_estimates: Vec<usize>,
    /// Ground-truth boxes without a match, increasing.
    pub unmatched_truth: Vec<usize>,
}

/// Minimum-cost assignment of every row of a `rows x cols` cost matrix (`rows <= cols`) to a
/// distinct column (Hungarian algorithm with potentials, shortest augmenting paths).
/// Returns the column of each row.
fn hungarian(cost: &[Vec<f64>], cols: usize) -> Vec<usize> {
    let n = cost.len();
    let m = cols;
    debug_assert!(n <= m);
    // 1-based arrays as in the classic formulation; p[j] = row assigned to column j (0 = none).
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; m + 1];
    let mut p = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=m {
                if used[j] {
                    continue;
                }
                let cur = cost[i0 - 1][j - 1] - u[i0] - v[j];
                if cur < minv[j] {
                    minv[j] = cur;
                    way[j] = j0;
                }
                if minv[j] < delta {
                    delta = minv[j];
                    j1 = j;
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut row_to_col = vec![usize::MAX; n];
    for j in 1..=m {
        if p[j] != 0 {
            row_to_col[p[j] - 1] = j - 1;
        }
    }
    row_to_col
}

/// Matches `estimates` to `truth` one to one, maximising the total IoU over pairs with
/// `iou >= threshold` (pairs below it are never matched).
pub fn match_boxes(estimates: &[OrientedBox], truth: &[OrientedBox], threshold: f64) -> Matching {
    let iou: Vec<Vec<f64>> = estimates
        .iter()
        .map(|e| truth.iter().map(|t| e.iou(t)).collect())
        .collect();
    match_iou_matrix(&iou, truth.len(), threshold)
}

/// [`match_boxes`] on a precomputed `estimates x truth` IoU matrix.
pub fn match_iou_matrix(iou: &[Vec<f64>], n_truth: usize, threshold: f64) -> Matching {
    let n_est = iou.len();
    let allowed = |e: usize, t: usize| iou[e][t] >= threshold && iou[e][t] > 0.0;
    // Cost 1 - IoU for allowed pairs, 1 (= leaving both unmatched) otherwise: the minimum total
    // cost is the maximum total IoU of allowed pairs. Rows are the smaller side.
    let transpose = n_est > n_truth;
    let (rows, cols) = if transpose {
        (n_truth, n_est)
    } else {
        (n_est, n_truth)
    };
    let cost: Vec<Vec<f64>> = (0..rows)
        .map(|r| {
            (0..cols)
                .map(|c| {
                    let (e, t) = if transpose { (c, r) } else { (r, c) };
                    if allowed(e, t) { 1.0 - iou[e][t] } else { 1.0 }
                })
                .collect()
        })
        .collect();
    let assign = if rows == 0 {
        Vec::new()
    } else {
        hungarian(&cost, cols)
    };
    let mut est_to_truth = vec![None; n_est];
    for (r, &c) in assign.iter().enumerate() {
        if c == usize::MAX {
            continue;
        }
        let (e, t) = if transpose { (c, r) } else { (r, c) };
        if allowed(e, t) {
            est_to_truth[e] = Some(t);
        }
    }
    let mut out = Matching::default();
    let mut truth_used = vec![false; n_truth];
    for (e, t) in est_to_truth.iter().enumerate() {
        match t {
            Some(t) => {
                truth_used[*t] = true;
                out.matches.push(Match {
                    estimate: e,
                    truth: *t,
                    iou: iou[e][*t],
                });
            }
            None => out.unmatched_estimates.push(e),
        }
    }
    out.unmatched_truth = (0..n_truth).filter(|&t| !truth_used[t]).collect();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A street of parked cars on both sides, 0.6-3 m apart, as the sim places them.
    fn street(rng: &mut ChaCha8Rng, n: usize) -> Vec<OrientedBox> {
        let mut out = Vec::new();
        let mut s = [0.0, 0.0];
        for i in 0..n {
            let side = i % 2;
            let l = rng.random_range(3.6..5.0);
            let b = OrientedBox {
                center: [if side == 0 { -4.5 } else { 4.5 }, 0.8, s[side] + l / 2.0],
                yaw: std::f64::consts::FRAC_PI_2 + rng.random_range(-0.06..0.06),
                dimensions: [l, rng.random_range(1.3..1.8), rng.random_range(1.6..1.95)],
            };
            s[side] += l + rng.random_range(0.6..3.0);
            out.push(b);
        }
        out
    }

    #[test]
    fn shuffled_perturbed_copy_matches_back_one_to_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let truth = street(&mut rng, 40);
        let mut perm: Vec<usize> = (0..truth.len()).collect();
        for i in (1..perm.len()).rev() {
            let j = rng.random_range(0..=i);
            perm.swap(i, j);
        }
        // Estimates: shifted up to 0.3 m, turned up to 0.1 rad, resized up to 10 %, shuffled;
        // plus two estimates far from any car.
        let mut est: Vec<OrientedBox> = perm
            .iter()
            .map(|&t| {
                let g = truth[t];
                OrientedBox {
                    center: [
                        g.center[0] + rng.random_range(-0.3..0.3),
                        g.center[1] + rng.random_range(-0.1..0.1),
                        g.center[2] + rng.random_range(-0.3..0.3),
                    ],
                    yaw: g.yaw + rng.random_range(-0.1..0.1),
                    dimensions: g.dimensions.map(|d| d * rng.random_range(0.9..1.1)),
                }
            })
            .collect();
        for z in [-50.0, 500.0] {
            est.push(OrientedBox {
                center: [0.0, 0.8, z],
                ..truth[0]
            });
        }
        let m = match_boxes(&est, &truth, DEFAULT_IOU_THRESHOLD);
        assert_eq!(m.matches.len(), truth.len());
        for mm in &m.matches {
            assert_eq!(mm.truth, perm[mm.estimate], "estimate {}", mm.estimate);
            assert!(mm.iou > 0.4);
        }
        assert_eq!(m.unmatched_estimates, vec![truth.len(), truth.len() + 1]);
        assert!(m.unmatched_truth.is_empty());
        // Swapping the roles gives the transposed matching.
        let back = match_boxes(&truth, &est, DEFAULT_IOU_THRESHOLD);
        assert_eq!(back.matches.len(), truth.len());
        for mm in &back.matches {
            assert_eq!(perm[mm.truth], mm.estimate);
        }
        assert_eq!(back.unmatched_truth, vec![truth.len(), truth.len() + 1]);
    }

    #[test]
    fn optimal_assignment_beats_greedy() {
        // Greedy would pair e0 with t0 (0.6) and leave e1 with nothing above threshold;
        // the optimum pairs e0-t1 (0.5) and e1-t0 (0.55).
        let iou = vec![vec![0.6, 0.5], vec![0.55, 0.0]];
        let m = match_iou_matrix(&iou, 2, 0.1);
        assert_eq!(
            m.matches,
            vec![
                Match {
                    estimate: 0,
                    truth: 1,
                    iou: 0.5
                },
                Match {
                    estimate: 1,
                    truth: 0,
                    iou: 0.55
                }
            ]
        );
    }

    #[test]
    fn pairs_below_the_threshold_never_match() {
        let iou = vec![vec![0.09, 0.0], vec![0.0, 0.3]];
        let m = match_iou_matrix(&iou, 2, 0.1);
        assert_eq!(m.matches.len(), 1);
        assert_eq!((m.matches[0].estimate, m.matches[0].truth), (1, 1));
        assert_eq!(m.unmatched_estimates, vec![0]);
        assert_eq!(m.unmatched_truth, vec![0]);
        let empty = match_iou_matrix(&[], 3, 0.1);
        assert_eq!(empty.unmatched_truth, vec![0, 1, 2]);
        let none = match_boxes(&[], &[], 0.1);
        assert!(none.matches.is_empty());
    }
}
