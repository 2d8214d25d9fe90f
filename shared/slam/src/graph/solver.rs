//! Levenberg-Marquardt over a [`Graph`] with the Schur complement on points.
//!
//! Normal equations `H dx = b` (`b = -J^T W r`, robust weights by IRLS) are assembled per
//! block: pose-pose blocks straight into the dense reduced camera matrix, pose-point blocks
//! `W` (6x3) and point blocks `V` (3x3). Points are eliminated,
//! `S = U - W V^-1 W^T`, `S dx_c = b_c - W V^-1 b_p`, the reduced camera system is solved by
//! faer's dense Cholesky, and points are recovered by back substitution. Damping is
//! `H + lambda I` (g2o's LM), lambda started at `1e-5 max diag(H)` and adapted by the gain
//! ratio (Nielsen). All loops run in a fixed order: results are deterministic.

use faer::Mat;
use faer::linalg::solvers::Solve;
use nalgebra::{Matrix3, Matrix6x3, Vector3, Vector6};
use nfslam_geometry::lie::se3_left_update;

use super::{Factor, Values, VarId};

/// Errors of graph construction and solving.
#[derive(Debug, thiserror::Error)]
pub enum SolveError {
    /// A factor names a variable that does not exist.
    #[error("factor {factor} refers to {var:?}, which does not exist")]
    MissingVariable {
        /// Factor index.
        factor: usize,
        /// The variable.
        var: VarId,
    },
    /// A factor couples two points, which the Schur solver does not support.
    #[error("factor {0} couples more than one point")]
    TwoPoints(usize),
    /// The initial cost is not finite.
    #[error("initial cost is not finite (NaN or infinite value in the graph)")]
    NonFinite,
}

/// Options of the Levenberg-Marquardt solver.
#[derive(Clone, Copy, Debug)]
pub struct LmOptions {
    /// Maximum number of linearisations.
    pub max_iterations: usize,
    /// Initial damping relative to the largest diagonal entry of H.
    pub tau: f64,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub min_relative_decrease: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        Self {
            max_iterations: 10,
            tau: 1e-8,
            min_relative_decrease: 1e-6,
        }
    }
}

/// What an optimisation did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LmReport {
    /// Linearisations performed.
    pub iterations: usize,
    /// Accepted steps.
    pub accepted: usize,
    /// Robust cost before.
    pub initial_cost: f64,
    /// Robust cost after.
    pub final_cost: f64,
}

/// A factor graph: values, which of them are held fixed, and factors (each active or not).
#[derive(Default)]
pub struct Graph {
    /// Current estimates.
    pub values: Values,
    /// Per pose: held constant.
    pub fixed_poses: Vec<bool>,
    /// Per point: held constant.
    pub fixed_points: Vec<bool>,
    /// The factors.
    pub factors: Vec<Box<dyn Factor>>,
    /// Per factor: included in the optimisation (ORB-SLAM2's edge level 0).
    pub active: Vec<bool>,
}

#[derive(Clone, Copy)]
enum Slot {
    Fixed,
    Pose(usize),
    /// Point block and, per pose variable of the same factor, handled via `w_slot`.
    Point(usize),
}

pub(crate) struct Structure {
    n_pose: usize,
    n_point: usize,
    /// Per factor, per variable.
    slots: Vec<[Slot; super::MAX_VARS]>,
    /// Per factor, per variable: index into the flat W array when the variable is a free pose
    /// and the factor has a free point.
    w_slot: Vec<[usize; super::MAX_VARS]>,
    /// Per point block: range into `w_pose` / W.
    w_range: Vec<(usize, usize)>,
    /// Reduced pose index of each W block.
    w_pose: Vec<usize>,
    /// Original pose index of each reduced pose.
    pub(crate) pose_of: Vec<usize>,
    /// Original point index of each reduced point.
    pub(crate) point_of: Vec<usize>,
}

pub(crate) struct Normal {
    s: Vec<f64>,
    bc: Vec<f64>,
    v: Vec<Matrix3<f64>>,
    bp: Vec<Vector3<f64>>,
    w: Vec<Matrix6x3<f64>>,
}

const NO_W: usize = usize::MAX;

/// One chunk's share of the point elimination: `W V^-1 W^T` (upper block triangle),
/// `W V^-1 b_p`, and the inverted point blocks.
type SchurPart = (Vec<f64>, Vec<f64>, Vec<Matrix3<f64>>);

impl Graph {
    /// An empty graph over `values` with nothing fixed.
    pub fn new(values: Values) -> Self {
        let (np, nl) = (values.poses.len(), values.points.len());
        Self {
            values,
            fixed_poses: vec![false; np],
            fixed_points: vec![false; nl],
            factors: Vec::new(),
            active: Vec::new(),
        }
    }

    /// Adds a factor (active) and returns its index.
    pub fn add_factor(&mut self, f: Box<dyn Factor>) -> usize {
        self.factors.push(f);
        self.active.push(true);
        self.factors.len() - 1
    }

    /// Squared whitened error of factor `i` at the current values (`None` if undefined).
    pub fn chi2(&self, i: usize) -> Option<f64> {
        self.factors[i].chi2(&self.values)
    }

    /// Total robust cost of the active factors; undefined factors count as infinite.
    pub fn cost(&self) -> f64 {
        cost_of(&self.factors, &self.active, &self.values)
    }

    pub(crate) fn structure(&self) -> Result<Structure, SolveError> {
        let mut pose_idx = vec![usize::MAX; self.values.poses.len()];
        let mut n_pose = 0;
        let mut point_idx = vec![usize::MAX; self.values.points.len()];
        let mut n_point = 0;
        let mut pose_of = Vec::new();
        let mut point_of = Vec::new();
        for (fi, f) in self.factors.iter().enumerate() {
            if !self.active[fi] {
                continue;
            }
            let mut points = 0;
            for v in f.variables() {
                match *v {
                    VarId::Pose(i) => {
                        if i >= self.values.poses.len() {
                            return Err(SolveError::MissingVariable {
                                factor: fi,
                                var: *v,
                            });
                        }
                        if !self.fixed_poses[i] && pose_idx[i] == usize::MAX {
                            pose_idx[i] = n_pose;
                            pose_of.push(i);
                            n_pose += 1;
                        }
                    }
                    VarId::Point(j) => {
                        if j >= self.values.points.len() {
                            return Err(SolveError::MissingVariable {
                                factor: fi,
                                var: *v,
                            });
                        }
                        points += 1;
                        if !self.fixed_points[j] && point_idx[j] == usize::MAX {
                            point_idx[j] = n_point;
                            point_of.push(j);
                            n_point += 1;
                        }
                    }
                }
            }
            if points > 1 {
                return Err(SolveError::TwoPoints(fi));
            }
        }
        // W blocks: for each point block, the sorted set of free poses coupled to it.
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        let mut slots = Vec::with_capacity(self.factors.len());
        for (fi, f) in self.factors.iter().enumerate() {
            let mut s = [Slot::Fixed; super::MAX_VARS];
            if self.active[fi] {
                for (k, v) in f.variables().iter().enumerate() {
                    s[k] = match *v {
                        VarId::Pose(i) if pose_idx[i] != usize::MAX => Slot::Pose(pose_idx[i]),
                        VarId::Point(j) if point_idx[j] != usize::MAX => Slot::Point(point_idx[j]),
                        _ => Slot::Fixed,
                    };
                }
                let pt = s.iter().find_map(|x| match x {
                    Slot::Point(p) => Some(*p),
                    _ => None,
                });
                if let Some(p) = pt {
                    for x in &s {
                        if let Slot::Pose(c) = x {
                            pairs.push((p, *c));
                        }
                    }
                }
            }
            slots.push(s);
        }
        pairs.sort_unstable();
        pairs.dedup();
        let mut w_range = vec![(0, 0); n_point];
        let w_pose: Vec<usize> = pairs.iter().map(|&(_, c)| c).collect();
        let mut k = 0;
        while k < pairs.len() {
            let p = pairs[k].0;
            let start = k;
            while k < pairs.len() && pairs[k].0 == p {
                k += 1;
            }
            w_range[p] = (start, k);
        }
        // Points without a free pose get the empty range at their place, so that the ranges
        // of consecutive points are contiguous.
        let mut at = 0;
        for r in w_range.iter_mut() {
            if r.0 == r.1 {
                *r = (at, at);
            }
            at = r.1;
        }
        let w_slot = slots
            .iter()
            .map(|s| {
                let mut out = [NO_W; super::MAX_VARS];
                let pt = s.iter().find_map(|x| match x {
                    Slot::Point(p) => Some(*p),
                    _ => None,
                });
                if let Some(p) = pt {
                    let (a, b) = w_range[p];
                    for (k, x) in s.iter().enumerate() {
                        if let Slot::Pose(c) = x {
                            out[k] = a + w_pose[a..b].binary_search(c).unwrap();
                        }
                    }
                }
                out
            })
            .collect();
        Ok(Structure {
            n_pose,
            n_point,
            slots,
            w_slot,
            w_range,
            w_pose,
            pose_of,
            point_of,
        })
    }

    pub(crate) fn assemble(&self, st: &Structure) -> Normal {
        let n = 6 * st.n_pose;
        // Factors grouped by their free point (in factor order within a point), then the
        // factors without a free point. Points are split into a fixed number of chunks, each
        // accumulated on its own (pose blocks into a partial S); partials are summed in chunk
        // order, so the bytes never depend on the thread count.
        const CHUNKS: usize = 8;
        let per = st.n_point.div_ceil(CHUNKS).max(1);
        let chunk_of = |p: usize| (p / per).min(CHUNKS - 1);
        let mut lists: Vec<Vec<usize>> = vec![Vec::new(); CHUNKS + 1];
        for (fi, slots) in st.slots.iter().enumerate() {
            if !self.active[fi] {
                continue;
            }
            let pt = slots.iter().find_map(|x| match x {
                Slot::Point(p) => Some(*p),
                _ => None,
            });
            match pt {
                Some(p) => lists[chunk_of(p)].push(fi),
                None => lists[CHUNKS].push(fi),
            }
        }
        let work = |c: usize| -> Normal {
            let (p0, p1) = if c < CHUNKS {
                ((c * per).min(st.n_point), ((c + 1) * per).min(st.n_point))
            } else {
                (0, 0)
            };
            let (w0, w1) = if p1 > p0 {
                (st.w_range[p0].0, st.w_range[p1 - 1].1)
            } else {
                (0, 0)
            };
            let mut part = Normal {
                s: vec![0.0; if lists[c].is_empty() { 0 } else { n * n }],
                bc: vec![0.0; if lists[c].is_empty() { 0 } else { n }],
                v: vec![Matrix3::zeros(); p1 - p0],
                bp: vec![Vector3::zeros(); p1 - p0],
                w: vec![Matrix6x3::zeros(); w1 - w0],
            };
            for &fi in &lists[c] {
                self.accumulate(st, fi, n, p0, w0, &mut part);
            }
            part
        };
        let parts: Vec<Normal> = run_chunks(CHUNKS + 1, st.n_point >= 256, work);
        let mut ne = Normal {
            s: vec![0.0; n * n],
            bc: vec![0.0; n],
            v: Vec::with_capacity(st.n_point),
            bp: Vec::with_capacity(st.n_point),
            w: Vec::with_capacity(st.w_pose.len()),
        };
        for part in parts {
            for (x, d) in ne.s.iter_mut().zip(&part.s) {
                *x += d;
            }
            for (x, d) in ne.bc.iter_mut().zip(&part.bc) {
                *x += d;
            }
            ne.v.extend(part.v);
            ne.bp.extend(part.bp);
            ne.w.extend(part.w);
        }
        ne
    }

    /// Adds factor `fi` to a chunk's normal equations (`p0`, `w0`: the chunk's first point and
    /// W block). Products run over the residual's rows only and the blocks' real sizes.
    fn accumulate(
        &self,
        st: &Structure,
        fi: usize,
        n: usize,
        p0: usize,
        w0: usize,
        ne: &mut Normal,
    ) {
        let f = &self.factors[fi];
        let Some(l) = f.linearize(&self.values) else {
            return;
        };
        let (_, weight) = f.robust().apply(l.chi2());
        let vars = f.variables();
        let slots = &st.slots[fi];
        let dim = l.dim;
        let r = &l.residual;
        let jac = &l.jacobians;
        // Fast path: a free pose and a free point, at most 3 residual rows (stereo and mono
        // reprojection), with fixed-size products. Rows beyond `dim` are zero.
        if dim <= 3
            && vars.len() == 2
            && let (Slot::Pose(ca), Slot::Point(p)) = (slots[0], slots[1])
        {
            let jp = nalgebra::SMatrix::<f64, 3, 6>::from_fn(|k, c| jac[0][k][c]);
            let jl = Matrix3::from_fn(|k, c| jac[1][k][c]);
            let rv = Vector3::new(r[0], r[1], r[2]) * weight;
            let jpt = jp.transpose();
            let jlw = jl * weight;
            let hpp = jpt * (jp * weight);
            let w = jpt * jlw;
            let v = jl.transpose() * jlw;
            let gp = jpt * rv;
            let gl = jl.transpose() * rv;
            for i in 0..6 {
                ne.bc[6 * ca + i] -= gp[i];
                let row = (6 * ca + i) * n + 6 * ca;
                for j in 0..6 {
                    ne.s[row + j] += hpp[(i, j)];
                }
            }
            ne.w[st.w_slot[fi][0] - w0] += w;
            ne.v[p - p0] += v;
            ne.bp[p - p0] -= gl;
            return;
        }
        let width = |a: usize| match slots[a] {
            Slot::Pose(_) => 6,
            Slot::Point(_) => 3,
            Slot::Fixed => 0,
        };
        // Weighted Jacobian rows.
        let mut jw = [[[0.0f64; 6]; super::MAX_RESIDUAL]; super::MAX_VARS];
        for a in 0..vars.len() {
            for k in 0..dim {
                for c in 0..width(a) {
                    jw[a][k][c] = jac[a][k][c] * weight;
                }
            }
        }
        for a in 0..vars.len() {
            let wa = width(a);
            if wa == 0 {
                continue;
            }
            // Gradient -J^T W r.
            let mut g = [0.0f64; 6];
            for c in 0..wa {
                let mut x = 0.0;
                for k in 0..dim {
                    x += jw[a][k][c] * r[k];
                }
                g[c] = x;
            }
            match slots[a] {
                Slot::Fixed => {}
                Slot::Pose(ca) => {
                    for i in 0..6 {
                        ne.bc[6 * ca + i] -= g[i];
                    }
                    for b in 0..vars.len() {
                        match slots[b] {
                            Slot::Pose(cb) => {
                                for i in 0..6 {
                                    let row = (6 * ca + i) * n + 6 * cb;
                                    for j in 0..6 {
                                        let mut x = 0.0;
                                        for k in 0..dim {
                                            x += jac[a][k][i] * jw[b][k][j];
                                        }
                                        ne.s[row + j] += x;
                                    }
                                }
                            }
                            Slot::Point(_) => {
                                let wk = st.w_slot[fi][a] - w0;
                                let w = &mut ne.w[wk];
                                for i in 0..6 {
                                    for j in 0..3 {
                                        let mut x = 0.0;
                                        for k in 0..dim {
                                            x += jac[a][k][i] * jw[b][k][j];
                                        }
                                        w[(i, j)] += x;
                                    }
                                }
                            }
                            Slot::Fixed => {}
                        }
                    }
                }
                Slot::Point(p) => {
                    let p = p - p0;
                    for i in 0..3 {
                        ne.bp[p][i] -= g[i];
                        for j in 0..3 {
                            let mut x = 0.0;
                            for k in 0..dim {
                                x += jac[a][k][i] * jw[a][k][j];
                            }
                            ne.v[p][(i, j)] += x;
                        }
                    }
                }
            }
        }
    }

    /// The previous single-threaded assembly with zero-padded 6x6 blocks (reference for tests
    /// and the profile).
    #[cfg(test)]
    pub(crate) fn assemble_reference(&self, st: &Structure) -> Normal {
        let n = 6 * st.n_pose;
        let mut ne = Normal {
            s: vec![0.0; n * n],
            bc: vec![0.0; n],
            v: vec![Matrix3::zeros(); st.n_point],
            bp: vec![Vector3::zeros(); st.n_point],
            w: vec![Matrix6x3::zeros(); st.w_pose.len()],
        };
        for (fi, f) in self.factors.iter().enumerate() {
            if !self.active[fi] {
                continue;
            }
            let Some(l) = f.linearize(&self.values) else {
                continue;
            };
            let (_, weight) = f.robust().apply(l.chi2());
            let vars = f.variables();
            let slots = &st.slots[fi];
            // Zero-padded 6x6 Jacobians and residual: fixed-size products are fast.
            let r =
                nalgebra::SVector::<f64, 6>::from_fn(
                    |i, _| if i < l.dim { l.residual[i] } else { 0.0 },
                );
            let mut jw: [nalgebra::Matrix6<f64>; super::MAX_VARS] =
                [nalgebra::Matrix6::zeros(); super::MAX_VARS];
            let mut jt: [nalgebra::Matrix6<f64>; super::MAX_VARS] =
                [nalgebra::Matrix6::zeros(); super::MAX_VARS];
            for a in 0..vars.len() {
                if matches!(slots[a], Slot::Fixed) {
                    continue;
                }
                let ja = nalgebra::Matrix6::from_fn(|row, c| {
                    if row < l.dim {
                        l.jacobians[a][row][c]
                    } else {
                        0.0
                    }
                });
                jt[a] = ja.transpose();
                jw[a] = ja * weight;
            }
            for a in 0..vars.len() {
                match slots[a] {
                    Slot::Fixed => {}
                    Slot::Pose(ca) => {
                        let g = jt[a] * r * weight;
                        for i in 0..6 {
                            ne.bc[6 * ca + i] -= g[i];
                        }
                        for b in 0..vars.len() {
                            match slots[b] {
                                Slot::Pose(cb) => {
                                    let h = jt[a] * jw[b];
                                    for i in 0..6 {
                                        let row = (6 * ca + i) * n + 6 * cb;
                                        for j in 0..6 {
                                            ne.s[row + j] += h[(i, j)];
                                        }
                                    }
                                }
                                Slot::Point(_) => {
                                    let h = jt[a] * jw[b];
                                    let wk = st.w_slot[fi][a];
                                    ne.w[wk] += h.fixed_view::<6, 3>(0, 0);
                                }
                                Slot::Fixed => {}
                            }
                        }
                    }
                    Slot::Point(p) => {
                        let g = jt[a] * r * weight;
                        let h = jt[a] * jw[a];
                        ne.bp[p] -= g.fixed_rows::<3>(0);
                        ne.v[p] += h.fixed_view::<3, 3>(0, 0);
                    }
                }
            }
        }
        ne
    }

    /// Solves the damped system; returns `(dx_poses, dx_points)` or `None` if not positive definite.
    pub(crate) fn solve(
        &self,
        st: &Structure,
        ne: &Normal,
        lambda: f64,
    ) -> Option<(Vec<f64>, Vec<Vector3<f64>>)> {
        let n = 6 * st.n_pose;
        // Point elimination in a fixed number of chunks (independent of the thread count), each
        // into its own partial S; partials are summed in chunk order, so the bytes of the
        // result never depend on how many threads ran.
        const CHUNKS: usize = 8;
        let per = st.n_point.div_ceil(CHUNKS).max(1);
        let work = |c: usize| -> Option<SchurPart> {
            let (p0, p1) = ((c * per).min(st.n_point), ((c + 1) * per).min(st.n_point));
            let mut s = vec![0.0; if p1 > p0 { n * n } else { 0 }];
            let mut bc = vec![0.0; if p1 > p0 { n } else { 0 }];
            let mut vinv = Vec::with_capacity(p1 - p0);
            for p in p0..p1 {
                let vi = (ne.v[p] + Matrix3::identity() * lambda).try_inverse()?;
                let (a, b) = st.w_range[p];
                for k in a..b {
                    let y = ne.w[k] * vi;
                    let ck = st.w_pose[k];
                    let yb = y * ne.bp[p];
                    for i in 0..6 {
                        bc[6 * ck + i] += yb[i];
                    }
                    // Upper block triangle only: W poses are sorted, so cm >= ck for m >= k.
                    for m in k..b {
                        let cm = st.w_pose[m];
                        let blk = y * ne.w[m].transpose();
                        for i in 0..6 {
                            let row = (6 * ck + i) * n + 6 * cm;
                            for j in 0..6 {
                                s[row + j] += blk[(i, j)];
                            }
                        }
                    }
                }
                vinv.push(vi);
            }
            Some((s, bc, vinv))
        };
        let parts: Vec<SchurPart> = run_chunks(CHUNKS, st.n_point >= 256, work)
            .into_iter()
            .collect::<Option<_>>()?;
        let mut s = ne.s.clone();
        let mut bc = ne.bc.clone();
        let mut vinv = Vec::with_capacity(st.n_point);
        for part in parts {
            let (ps, pb, pv) = part;
            for (x, d) in s.iter_mut().zip(&ps) {
                *x -= d;
            }
            for (x, d) in bc.iter_mut().zip(&pb) {
                *x -= d;
            }
            vinv.extend(pv);
        }
        let dxc: Vec<f64> = if n > 0 {
            // The Schur update touched the upper block triangle; U itself is symmetric.
            let a = Mat::<f64>::from_fn(n, n, |i, j| {
                let v = if i / 6 <= j / 6 {
                    s[i * n + j]
                } else {
                    s[j * n + i]
                };
                if i == j { v + lambda } else { v }
            });
            let rhs = Mat::<f64>::from_fn(n, 1, |i, _| bc[i]);
            let llt = a.llt(faer::Side::Lower).ok()?;
            let x = llt.solve(&rhs);
            (0..n).map(|i| x[(i, 0)]).collect()
        } else {
            Vec::new()
        };
        let mut dxp = Vec::with_capacity(st.n_point);
        for p in 0..st.n_point {
            let mut r = ne.bp[p];
            let (a, b) = st.w_range[p];
            for k in a..b {
                let c = st.w_pose[k];
                let d = Vector6::from_row_slice(&dxc[6 * c..6 * c + 6]);
                r -= ne.w[k].transpose() * d;
            }
            dxp.push(vinv[p] * r);
        }
        if dxc.iter().any(|x| !x.is_finite())
            || dxp.iter().any(|x| !x.iter().all(|v| v.is_finite()))
        {
            return None;
        }
        Some((dxc, dxp))
    }

    fn apply(&self, st: &Structure, dxc: &[f64], dxp: &[Vector3<f64>]) -> Values {
        let mut v = self.values.clone();
        for (c, &i) in st.pose_of.iter().enumerate() {
            let d = Vector6::from_row_slice(&dxc[6 * c..6 * c + 6]);
            v.poses[i] = se3_left_update(&d, &v.poses[i]);
        }
        for (p, &j) in st.point_of.iter().enumerate() {
            v.points[j] += dxp[p];
        }
        v
    }

    /// Runs Levenberg-Marquardt on the active factors.
    pub fn optimize(&mut self, opts: &LmOptions) -> Result<LmReport, SolveError> {
        let st = self.structure()?;
        let mut cost = self.cost();
        if !cost.is_finite() {
            return Err(SolveError::NonFinite);
        }
        let mut report = LmReport {
            initial_cost: cost,
            final_cost: cost,
            ..Default::default()
        };
        if st.n_pose == 0 && st.n_point == 0 {
            return Ok(report);
        }
        let mut lambda = -1.0;
        let mut nu = 2.0;
        for _ in 0..opts.max_iterations {
            report.iterations += 1;
            let ne = self.assemble(&st);
            if lambda < 0.0 {
                let n = 6 * st.n_pose;
                let mut maxd: f64 = 0.0;
                for i in 0..n {
                    maxd = maxd.max(ne.s[i * n + i]);
                }
                for v in &ne.v {
                    maxd = maxd.max(v[(0, 0)]).max(v[(1, 1)]).max(v[(2, 2)]);
                }
                lambda = opts.tau * maxd.max(1e-12);
            }
            let mut accepted = false;
            for _ in 0..10 {
                let Some((dxc, dxp)) = self.solve(&st, &ne, lambda) else {
                    lambda *= nu;
                    nu *= 2.0;
                    continue;
                };
                let new_values = self.apply(&st, &dxc, &dxp);
                let new_cost = cost_of(&self.factors, &self.active, &new_values);
                // Predicted decrease dx . (lambda dx + b).
                let mut pred = 0.0;
                for (i, d) in dxc.iter().enumerate() {
                    pred += d * (lambda * d + ne.bc_orig(i));
                }
                for (p, d) in dxp.iter().enumerate() {
                    pred += d.dot(&(lambda * d + ne.bp[p]));
                }
                let rho = (cost - new_cost) / pred.max(1e-300);
                if new_cost.is_finite() && new_cost < cost && rho > 0.0 {
                    self.values = new_values;
                    let rel = (cost - new_cost) / cost.max(1e-300);
                    cost = new_cost;
                    lambda *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                    nu = 2.0;
                    accepted = true;
                    report.accepted += 1;
                    if rel < opts.min_relative_decrease {
                        report.final_cost = cost;
                        return Ok(report);
                    }
                    break;
                }
                lambda *= nu;
                nu *= 2.0;
            }
            if !accepted {
                break;
            }
        }
        report.final_cost = cost;
        Ok(report)
    }
}

impl Normal {
    fn bc_orig(&self, i: usize) -> f64 {
        self.bc[i]
    }
}

fn cost_of(factors: &[Box<dyn Factor>], active: &[bool], values: &Values) -> f64 {
    let mut c = 0.0;
    for (f, &a) in factors.iter().zip(active) {
        if !a {
            continue;
        }
        match f.chi2(values) {
            Some(x) => c += f.robust().apply(x).0,
            None => return f64::INFINITY,
        }
    }
    c
}

/// Runs `work(c)` for the chunks `0..n`, spread round-robin over the available cores when
/// `parallel` (else inline), and returns the results in chunk order: sums over them are the same
/// for every thread count.
fn run_chunks<T: Send>(n: usize, parallel: bool, work: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .min(n);
    if !parallel || threads <= 1 {
        return (0..n).map(work).collect();
    }
    let mut out: Vec<Option<T>> = (0..n).map(|_| None).collect();
    let results: Vec<Vec<(usize, T)>> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let work = &work;
                sc.spawn(move || {
                    (t..n)
                        .step_by(threads)
                        .map(|c| (c, work(c)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("solver chunk worker panicked"))
            .collect()
    });
    for (c, r) in results.into_iter().flatten() {
        out[c] = Some(r);
    }
    out.into_iter()
        .map(|x| x.expect("every chunk ran"))
        .collect()
}

#[cfg(test)]
mod profile {
    use super::*;

    /// The chunked, threaded assembly equals the straightforward one up to rounding.
    #[test]
    fn chunked_assembly_equals_reference() {
        let (_, g) = crate::synthetic::ba_problem(6, 1500, 600, 2);
        let st = g.structure().unwrap();
        let (a, b) = (g.assemble(&st), g.assemble_reference(&st));
        let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * (1.0 + x.abs().max(y.abs()));
        assert_eq!(a.s.len(), b.s.len());
        // The reference fills the full block matrix; compare the upper block triangle.
        let n = 6 * st.n_pose;
        for i in 0..n {
            for j in 0..n {
                if i / 6 <= j / 6 {
                    assert!(close(a.s[i * n + j], b.s[i * n + j]), "S {i} {j}");
                }
            }
        }
        assert!(a.bc.iter().zip(&b.bc).all(|(x, y)| close(*x, *y)));
        assert_eq!(a.v.len(), b.v.len());
        assert!(
            a.v.iter()
                .zip(&b.v)
                .all(|(x, y)| (x - y).norm() <= 1e-9 * (1.0 + y.norm()))
        );
        assert!(
            a.bp.iter()
                .zip(&b.bp)
                .all(|(x, y)| (x - y).norm() <= 1e-9 * (1.0 + y.norm()))
        );
        assert_eq!(a.w.len(), b.w.len());
        assert!(
            a.w.iter()
                .zip(&b.w)
                .all(|(x, y)| (x - y).norm() <= 1e-9 * (1.0 + y.norm()))
        );
        assert!(st.n_point > 256, "exercise the threaded path");
    }

    /// Timing breakdown of one LM iteration on the realistic synthetic problem:
    /// `cargo test --release -p nfslam-slam --lib profile -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn profile_local_ba() {
        let (_, mut g) = crate::synthetic::ba_problem(10, 8000, 2000, 1);
        let t = std::time::Instant::now();
        let st = g.structure().unwrap();
        let t_struct = t.elapsed();
        let med = |f: &dyn Fn()| {
            let mut v: Vec<f64> = (0..15)
                .map(|_| {
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            v.sort_by(f64::total_cmp);
            v[7]
        };
        let new = med(&|| {
            std::hint::black_box(g.assemble(&st));
        });
        let old = med(&|| {
            std::hint::black_box(g.assemble_reference(&st));
        });
        eprintln!(
            "assemble median {new:.2} ms, previous (zero-padded 6x6, one thread) {old:.2} ms"
        );
        let t = std::time::Instant::now();
        let ne = g.assemble(&st);
        let t_asm = t.elapsed();
        let t = std::time::Instant::now();
        let (dxc, dxp) = g.solve(&st, &ne, 1e-3).unwrap();
        let t_solve = t.elapsed();

        let t = std::time::Instant::now();
        let v = g.apply(&st, &dxc, &dxp);
        let c = cost_of(&g.factors, &g.active, &v);
        let t_cost = t.elapsed();
        let t = std::time::Instant::now();
        let r = g.optimize(&LmOptions::default()).unwrap();
        let t_opt = t.elapsed();
        let (_, mut g2) = crate::synthetic::ba_problem(10, 8000, 2000, 1);
        let t = std::time::Instant::now();
        let ba = crate::ba::bundle_adjust(&mut g2, (5, 10)).unwrap();
        eprintln!(
            "bundle_adjust (5, 10): {:?}; phases {:?} / {:?}",
            t.elapsed(),
            ba.first,
            ba.second
        );
        eprintln!(
            "structure {t_struct:?} assemble {t_asm:?} solve {t_solve:?} apply+cost {t_cost:?} ({c:.1}); optimize {t_opt:?} {r:?}"
        );
    }
}
