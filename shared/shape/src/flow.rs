//! The Gaussianization flow G_phi (Meng et al. 2020): `w = G_phi^{-1}(z)` is a stack of
//! `[orthogonal layer, kernel layer]` pairs applied to the code z; the last output is w,
//! standard normal for codes of the training distribution.
//!
//! * Orthogonal layer: `Q = H_1 H_2 ... H_m`, Householder reflections
//!   `H = I - 2 v v^T / (v^T v)` (m = 16 spans all of O(16)).
//! * Kernel layer, per dimension: `y = Phi^{-1}(C(x))`, `C(x) = 1/K sum_k sigmoid((x - mu_k)/s_k)`
//!   (a mixture of logistic CDFs with learned centres `mu_k` and bandwidths `s_k = exp(rho_k)`),
//!   evaluated in log space so that far tails neither underflow nor saturate.
//!
//! z -> w is closed form ([`Flow::inverse`]). w -> z ([`Flow::forward`], i.e. G_phi) inverts
//! each kernel dimension by safeguarded Newton inside an exact bracket (bisection fallback),
//! working on log C or log(1 - C) whichever tail is smaller. dz/dw follows from the inverse
//! function theorem. `log p(z) = log N(w; 0, I) + sum log |dy/dx|` (rotations have |det| = 1).

use crate::decoder::CODE_DIM;
use crate::normal;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

const D: usize = CODE_DIM;

/// Numerically stable `ln sigmoid(t)`.
fn log_sigmoid(t: f64) -> f64 {
    if t >= 0.0 {
        -(-t).exp().ln_1p()
    } else {
        t - t.exp().ln_1p()
    }
}

/// Terms more than this below the maximum of a log-sum-exp contribute less than 1e-19
/// relative (below the f64 epsilon): they are skipped, which also keeps `exp` off its slow
/// underflow path and subnormal numbers out of the sums.
const LSE_CUTOFF: f64 = 44.0;

fn logsumexp(v: &[f64]) -> f64 {
    let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    let mut s = 0.0;
    for &x in v {
        let d = x - m;
        if d > -LSE_CUTOFF {
            s += d.exp();
        }
    }
    m + s.ln()
}

/// One orthogonal layer as a product of Householder reflections.
#[derive(Debug, Clone, PartialEq)]
pub struct Householder {
    /// Reflection vectors `v_j` (each of dimension 16), `Q = H_1 ... H_m`.
    pub vectors: Vec<[f64; D]>,
}

fn reflect(v: &[f64; D], x: &mut [f64; D]) {
    let b: f64 = v.iter().map(|a| a * a).sum();
    let a: f64 = v.iter().zip(x.iter()).map(|(p, q)| p * q).sum();
    let f = 2.0 * a / b;
    for (xi, vi) in x.iter_mut().zip(v) {
        *xi -= f * vi;
    }
}

impl Householder {
    /// `Q x` (applies H_m first).
    pub fn apply(&self, x: &mut [f64; D]) {
        for v in self.vectors.iter().rev() {
            reflect(v, x);
        }
    }
    /// `Q^T x` (applies H_1 first).
    pub fn apply_t(&self, x: &mut [f64; D]) {
        for v in &self.vectors {
            reflect(v, x);
        }
    }
}

/// One kernel layer: per dimension K logistic kernels.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelLayer {
    /// Centres, `[dim][k]`.
    pub mu: Vec<Vec<f64>>,
    /// Log bandwidths, `[dim][k]`.
    pub log_s: Vec<Vec<f64>>,
}

/// Per-dimension evaluation of a kernel layer with what the gradients need.
#[derive(Debug, Clone, Copy, Default)]
struct KernelEval {
    y: f64,
    /// log dy/dx.
    log_dydx: f64,
}

impl KernelLayer {
    fn k(&self) -> usize {
        self.mu[0].len()
    }
    /// (log C(x), log(1 - C(x))).
    fn log_cdf_both(&self, d: usize, x: f64) -> (f64, f64) {
        let k = self.k();
        let mut lo = [0.0f64; 64];
        let mut up = [0.0f64; 64];
        for j in 0..k {
            let t = (x - self.mu[d][j]) * (-self.log_s[d][j]).exp();
            lo[j] = log_sigmoid(t);
            up[j] = log_sigmoid(-t);
        }
        let lk = (k as f64).ln();
        (logsumexp(&lo[..k]) - lk, logsumexp(&up[..k]) - lk)
    }
    /// log C'(x).
    fn log_density(&self, d: usize, x: f64) -> f64 {
        let k = self.k();
        let mut v = [0.0f64; 64];
        for j in 0..k {
            let ls = self.log_s[d][j];
            let t = (x - self.mu[d][j]) * (-ls).exp();
            v[j] = log_sigmoid(t) + log_sigmoid(-t) - ls;
        }
        logsumexp(&v[..k]) - (k as f64).ln()
    }
    fn eval(&self, d: usize, x: f64) -> KernelEval {
        let (lo, up) = self.log_cdf_both(d, x);
        let y = normal::inv_cdf_log(lo, up);
        KernelEval {
            y,
            log_dydx: self.log_density(d, x) - normal::log_pdf(y),
        }
    }
    /// log C(x), log(1 - C(x)) and log C'(x) in one pass; `inv_s[j] = 1 / s_j`.
    ///
    /// While every kernel is within `|t| < 600` of its centre (always, near fitted codes),
    /// in linear space: per kernel one `exp` (`e = exp(-|t|)`, `q = 1 / (1 + e)`, the
    /// sigmoid and its complement are `q` and `e q`, the density `e q^2 / s`, none of them
    /// computed by a cancelling subtraction, so their sums have full relative precision down
    /// to 1e-260), then three logs. Further out, where `exp(-|t|)` would underflow, in log
    /// space (log-sum-exps).
    fn log_all(&self, d: usize, x: f64, inv_s: &[f64]) -> (f64, f64, f64) {
        let k = self.k();
        let mu = &self.mu[d];
        let (mut sc, mut su, mut sd) = (0.0, 0.0, 0.0);
        let mut linear = true;
        for j in 0..k {
            let t = (x - mu[j]) * inv_s[j];
            if t.abs() >= 600.0 {
                linear = false;
                break;
            }
            let e = (-t.abs()).exp();
            let q = 1.0 / (1.0 + e);
            let eq = e * q;
            let (c, u) = if t >= 0.0 { (q, eq) } else { (eq, q) };
            sc += c;
            su += u;
            sd += eq * q * inv_s[j];
        }
        if linear {
            let lk = (k as f64).ln();
            return (sc.ln() - lk, su.ln() - lk, sd.ln() - lk);
        }
        self.log_all_log_space(d, x, inv_s)
    }

    /// [`KernelLayer::log_all`] in log space (one `exp` and one `ln_1p` per kernel plus the
    /// three log-sum-exps).
    fn log_all_log_space(&self, d: usize, x: f64, inv_s: &[f64]) -> (f64, f64, f64) {
        let k = self.k();
        let (mu, ls) = (&self.mu[d], &self.log_s[d]);
        let mut lo = [0.0f64; 64];
        let mut up = [0.0f64; 64];
        let mut de = [0.0f64; 64];
        for j in 0..k {
            let t = (x - mu[j]) * inv_s[j];
            // ln(1 + e^-|t|), negligible (< 1e-19 absolute) beyond the cutoff.
            let l1 = if t.abs() < LSE_CUTOFF {
                (-t.abs()).exp().ln_1p()
            } else {
                0.0
            };
            let (a, b) = if t >= 0.0 {
                (-l1, -t - l1)
            } else {
                (t - l1, -l1)
            };
            lo[j] = a;
            up[j] = b;
            de[j] = a + b - ls[j];
        }
        let lk = (k as f64).ln();
        (
            logsumexp(&lo[..k]) - lk,
            logsumexp(&up[..k]) - lk,
            logsumexp(&de[..k]) - lk,
        )
    }

    /// Solves `y = Phi^{-1}(C(x))` for x; returns x, log dy/dx at x, and the number of CDF
    /// evaluations and bisection steps it took.
    ///
    /// Works in the smaller tail: `g(x) = log C(x) - log Phi(y)` for `y <= 0`, or
    /// `g(x) = log Phi(-y) - log(1 - C(x))` for `y > 0`; g is increasing, and its residual is
    /// a relative error of the tail probability, meaningful down to the far tails. Newton on g
    /// inside an exact bracket (every kernel at the target quantile: all kernels below / above
    /// p bound the mixture); a step leaving the bracket is replaced by bisection. The start is
    /// the mean of the kernel quantiles. Stops when `|g| <= 1e-13` (the floating-point floor
    /// of a log-probability of order one), after a Newton step below `1e-12 (1 + |x|)`, or
    /// when the bracket has collapsed to that width (100 evaluations at most).
    fn invert_counted(&self, d: usize, y: f64) -> (f64, f64, usize, usize) {
        let lower = y <= 0.0;
        let target = normal::log_cdf(if lower { y } else { -y });
        // logit(p) = log p - log(1 - p), with log(1 - p) = ln(-expm1(log p)).
        let lp = target;
        let l1mp = (-lp.exp_m1()).ln();
        let logit = if lower { lp - l1mp } else { l1mp - lp };
        let k = self.k();
        let mut inv_s = [0.0f64; 64];
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        let mut mean = 0.0;
        for j in 0..k {
            let s = self.log_s[d][j].exp();
            inv_s[j] = 1.0 / s;
            let xq = self.mu[d][j] + s * logit;
            lo = lo.min(xq);
            hi = hi.max(xq);
            mean += xq;
        }
        let inv_s = &inv_s[..k];
        let log_phi_y = normal::log_pdf(y);
        let mut x = (mean / k as f64).clamp(lo, hi);
        let mut evals = 0;
        let mut bisections = 0;
        loop {
            let (a, b, ld) = self.log_all(d, x, inv_s);
            evals += 1;
            let g = if lower { a - target } else { target - b };
            let done = |x: f64| (x, ld - log_phi_y);
            if g.abs() <= 1e-13 || evals >= 100 {
                let (x, l) = done(x);
                return (x, l, evals, bisections);
            }
            if g > 0.0 {
                hi = x;
            } else {
                lo = x;
            }
            // d/dx log C = C'/C; d/dx -log(1 - C) = C'/(1 - C).
            let slope = (ld - if lower { a } else { b }).exp();
            let step = g / slope;
            let tol = 1e-12 * (1.0 + x.abs());
            if step.abs() <= tol {
                // Quadratic convergence: the last step's own error is negligible, so take it
                // (log dy/dx changes by a relative 1e-12 at most).
                let (_, l) = done(x);
                return (x - step, l, evals, bisections);
            }
            if hi - lo <= tol {
                let (x, l) = done(x);
                return (x, l, evals, bisections);
            }
            let xn = x - step;
            x = if xn.is_finite() && xn > lo && xn < hi {
                xn
            } else {
                bisections += 1;
                0.5 * (lo + hi)
            };
        }
    }
}

/// Work counters of the per-dimension inversions in [`Flow::forward_counted`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InversionStats {
    /// One-dimensional inversions (layers x 16).
    pub inversions: usize,
    /// Kernel-CDF evaluations over all inversions (one per Newton or bisection step).
    pub evaluations: usize,
    /// Largest number of evaluations of a single inversion.
    pub max_evaluations: usize,
    /// Newton steps rejected by the bracket and replaced by bisection.
    pub bisections: usize,
}

/// The flow G_phi.
#[derive(Debug, Clone, PartialEq)]
pub struct Flow {
    /// `[orthogonal, kernel]` pairs in the z -> w order.
    pub layers: Vec<(Householder, KernelLayer)>,
}

/// Maximum number of `[orthogonal, kernel]` pairs (fixed-size traces, no allocation).
pub const MAX_FLOW_LAYERS: usize = 8;

/// Intermediate values of z -> w for one sample (for Jacobians and gradients).
#[derive(Debug, Clone)]
pub struct FlowTrace {
    /// Input of each orthogonal layer (`u_l`), and at index `n_layers` the output w.
    pub u: [[f64; D]; MAX_FLOW_LAYERS + 1],
    /// Kernel-layer inputs (after the rotation) per layer.
    pub x: [[f64; D]; MAX_FLOW_LAYERS],
    /// log dy/dx per layer and dimension.
    pub log_dydx: [[f64; D]; MAX_FLOW_LAYERS],
    /// Number of layers used.
    pub n_layers: usize,
}

/// Gradients of one `[orthogonal, kernel]` pair: Householder vectors, mu, log_s.
pub type LayerGrads = (Vec<[f64; D]>, Vec<Vec<f64>>, Vec<Vec<f64>>);

/// Gradients of a loss with respect to the flow parameters (same layout as [`Flow`]).
#[derive(Debug, Clone, PartialEq)]
pub struct FlowGrads {
    /// Per layer: Householder vectors, mu, log_s.
    pub layers: Vec<LayerGrads>,
}

impl FlowGrads {
    /// Zeros shaped like `flow`.
    pub fn zeros(flow: &Flow) -> FlowGrads {
        FlowGrads {
            layers: flow
                .layers
                .iter()
                .map(|(h, k)| {
                    (
                        vec![[0.0; D]; h.vectors.len()],
                        vec![vec![0.0; k.k()]; D],
                        vec![vec![0.0; k.k()]; D],
                    )
                })
                .collect(),
        }
    }
}

impl Flow {
    /// A flow with `n_layers` pairs, `n_reflections` Householder vectors per orthogonal layer
    /// (random, seeded) and `n_kernels` kernels per dimension, initialised from data: each
    /// kernel layer's centres are the quantiles of its (rotated) input over `codes`, its
    /// bandwidths Silverman-style from the spread; the data are pushed through each layer to
    /// initialise the next. With no codes, centres are spread over [-2, 2] with unit bandwidth.
    pub fn init(
        codes: &[[f64; D]],
        n_layers: usize,
        n_reflections: usize,
        n_kernels: usize,
        seed: u64,
    ) -> Flow {
        assert!((1..=64).contains(&n_kernels) && n_layers <= MAX_FLOW_LAYERS);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut data: Vec<[f64; D]> = codes.to_vec();
        let mut layers = Vec::new();
        for _ in 0..n_layers {
            let vectors: Vec<[f64; D]> = (0..n_reflections)
                .map(|_| {
                    let mut v = [0.0; D];
                    for x in v.iter_mut() {
                        // Box-Muller from two uniforms.
                        let (u1, u2): (f64, f64) = (rng.random(), rng.random());
                        *x = (-2.0 * (1.0 - u1).ln()).sqrt()
                            * (2.0 * std::f64::consts::PI * u2).cos();
                    }
                    v
                })
                .collect();
            let h = Householder { vectors };
            for x in &mut data {
                h.apply(x);
            }
            let mut mu = vec![vec![0.0; n_kernels]; D];
            let mut log_s = vec![vec![0.0; n_kernels]; D];
            for d in 0..D {
                if data.len() >= 2 {
                    let mut col: Vec<f64> = data.iter().map(|x| x[d]).collect();
                    col.sort_by(|a, b| a.total_cmp(b));
                    let n = col.len() as f64;
                    let mean = col.iter().sum::<f64>() / n;
                    let std = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n)
                        .sqrt()
                        .max(1e-6);
                    for k in 0..n_kernels {
                        let q = (k as f64 + 0.5) / n_kernels as f64 * (n - 1.0);
                        let (i0, f) = (q.floor() as usize, q - q.floor());
                        let i1 = (i0 + 1).min(col.len() - 1);
                        mu[d][k] = col[i0] * (1.0 - f) + col[i1] * f;
                        // Logistic scale s has std s*pi/sqrt(3); Silverman's rule for K points.
                        let bw = 1.06 * std * (n_kernels as f64).powf(-0.2);
                        log_s[d][k] = (bw * 3f64.sqrt() / std::f64::consts::PI).ln();
                    }
                } else {
                    for k in 0..n_kernels {
                        mu[d][k] = -2.0 + 4.0 * (k as f64 + 0.5) / n_kernels as f64;
                        log_s[d][k] = 0.0;
                    }
                }
            }
            let kl = KernelLayer { mu, log_s };
            for x in &mut data {
                for d in 0..D {
                    x[d] = kl.eval(d, x[d]).y;
                }
            }
            layers.push((h, kl));
        }
        Flow { layers }
    }

    /// z -> w (closed form) with the trace needed for Jacobians and gradients.
    pub fn inverse_trace(&self, z: &[f64; D]) -> FlowTrace {
        let nl = self.layers.len();
        let mut t = FlowTrace {
            u: [[0.0; D]; MAX_FLOW_LAYERS + 1],
            x: [[0.0; D]; MAX_FLOW_LAYERS],
            log_dydx: [[0.0; D]; MAX_FLOW_LAYERS],
            n_layers: nl,
        };
        let mut u = *z;
        for (l, (h, k)) in self.layers.iter().enumerate() {
            t.u[l] = u;
            h.apply(&mut u);
            t.x[l] = u;
            for d in 0..D {
                let e = k.eval(d, u[d]);
                u[d] = e.y;
                t.log_dydx[l][d] = e.log_dydx;
            }
        }
        t.u[nl] = u;
        t
    }

    /// w = G_phi^{-1}(z).
    pub fn inverse(&self, z: &[f64; D]) -> [f64; D] {
        self.inverse_trace(z).u[self.layers.len()]
    }

    /// z = G_phi(w), by per-dimension inversion of the kernel layers.
    pub fn forward(&self, w: &[f64; D]) -> [f64; D] {
        self.forward_counted(w).0
    }

    /// [`Flow::forward`] with the work counters of its inversions (for tests and profiling).
    pub fn forward_counted(&self, w: &[f64; D]) -> ([f64; D], InversionStats) {
        let mut ld = [[0.0; D]; MAX_FLOW_LAYERS];
        self.forward_impl(w, &mut ld)
    }

    /// w -> z, recording log dy/dx of every kernel dimension at its solution.
    fn forward_impl(
        &self,
        w: &[f64; D],
        log_dydx: &mut [[f64; D]; MAX_FLOW_LAYERS],
    ) -> ([f64; D], InversionStats) {
        let mut x = *w;
        let mut st = InversionStats::default();
        for (l, (h, k)) in self.layers.iter().enumerate().rev() {
            for d in 0..D {
                let (xi, ld, evals, bis) = k.invert_counted(d, x[d]);
                x[d] = xi;
                log_dydx[l][d] = ld;
                st.inversions += 1;
                st.evaluations += evals;
                st.max_evaluations = st.max_evaluations.max(evals);
                st.bisections += bis;
            }
            h.apply_t(&mut x);
        }
        (x, st)
    }

    /// z = G_phi(w) and dz/dw (row-major 16x16: `jac[i][j] = dz_i/dw_j`), from one pass: the
    /// inversion yields the kernel derivatives at its solutions.
    pub fn forward_with_jacobian(&self, w: &[f64; D]) -> ([f64; D], [[f64; D]; D]) {
        let mut ld = [[0.0; D]; MAX_FLOW_LAYERS];
        let (z, _) = self.forward_impl(w, &mut ld);
        (z, self.jacobian_from_log_dydx(&ld))
    }

    /// dz/dw at the point z (inverse function theorem on the closed-form z -> w).
    pub fn jacobian_at_z(&self, z: &[f64; D]) -> [[f64; D]; D] {
        let t = self.inverse_trace(z);
        self.jacobian_from_log_dydx(&t.log_dydx)
    }

    /// z = G_phi(w), recording log dy/dx of every kernel dimension at its solution into
    /// `log_dydx` (for [`Flow::jacobian_from_log_dydx`] later: a candidate's z without the cost
    /// of its Jacobian).
    pub fn forward_recording(
        &self,
        w: &[f64; D],
        log_dydx: &mut [[f64; D]; MAX_FLOW_LAYERS],
    ) -> [f64; D] {
        self.forward_impl(w, log_dydx).0
    }

    /// dz/dw from the kernel derivatives recorded by [`Flow::forward_recording`].
    pub fn jacobian_from_log_dydx(&self, log_dydx: &[[f64; D]; MAX_FLOW_LAYERS]) -> [[f64; D]; D] {
        // dz/dw = Q1^T D1^-1 Q2^T D2^-1 ... ; build column by column: for e_j, apply
        // D_L^-1, Q_L^T, ..., D_1^-1, Q_1^T.
        let mut inv_d = [[0.0; D]; MAX_FLOW_LAYERS];
        for (l, row) in inv_d.iter_mut().enumerate().take(self.layers.len()) {
            for d in 0..D {
                row[d] = (-log_dydx[l][d]).exp();
            }
        }
        let mut jac = [[0.0; D]; D];
        for j in 0..D {
            let mut v = [0.0; D];
            v[j] = 1.0;
            for (l, (h, _)) in self.layers.iter().enumerate().rev() {
                for d in 0..D {
                    v[d] *= inv_d[l][d];
                }
                h.apply_t(&mut v);
            }
            for i in 0..D {
                jac[i][j] = v[i];
            }
        }
        jac
    }

    /// log p(z) under the flow.
    pub fn log_density(&self, z: &[f64; D]) -> f64 {
        let t = self.inverse_trace(z);
        let w = t.u[t.n_layers];
        let mut lp: f64 = w.iter().map(|&v| normal::log_pdf(v)).sum();
        for ld in &t.log_dydx[..t.n_layers] {
            lp += ld.iter().sum::<f64>();
        }
        lp
    }

    /// Negative log-likelihood of one code and, accumulated into `grads`, its gradient with
    /// respect to every flow parameter.
    pub fn nll_and_grad(&self, z: &[f64; D], grads: &mut FlowGrads) -> f64 {
        let t = self.inverse_trace(z);
        let nl = self.layers.len();
        let w = t.u[nl];
        let mut nll: f64 = -w.iter().map(|&v| normal::log_pdf(v)).sum::<f64>();
        for ld in &t.log_dydx[..nl] {
            nll -= ld.iter().sum::<f64>();
        }
        // g = dL/d(output of the current layer).
        let mut g = w;
        for l in (0..nl).rev() {
            let (h, kl) = &self.layers[l];
            let (gh, gmu, gls) = &mut grads.layers[l];
            let kk = kl.k();
            let mut gx = [0.0; D];
            for d in 0..D {
                let x = t.x[l][d];
                let y = t.u[l + 1][d];
                let log_phi_y = normal::log_pdf(y);
                let ldydx = t.log_dydx[l][d];
                let dydx = ldydx.exp();
                // Per kernel: p, q, log(p q / s) and responsibilities r_k of C'.
                let mut lpq = [0.0f64; 64];
                let mut ts = [0.0f64; 64];
                let mut pk = [0.0f64; 64];
                for j in 0..kk {
                    let ls = kl.log_s[d][j];
                    let tt = (x - kl.mu[d][j]) * (-ls).exp();
                    ts[j] = tt;
                    pk[j] = 1.0 / (1.0 + (-tt).exp());
                    lpq[j] = log_sigmoid(tt) + log_sigmoid(-tt) - ls;
                }
                let lse = logsumexp(&lpq[..kk]);
                let lk = (kk as f64).ln();
                // dL/dx through y and through -log dy/dx.
                let mut dd_dx_over_d = 0.0;
                for j in 0..kk {
                    let r = (lpq[j] - lse).exp();
                    let s = kl.log_s[d][j].exp();
                    dd_dx_over_d += r * (1.0 - 2.0 * pk[j]) / s;
                }
                // l(x) = log D(x) - log phi(y(x)); dl/dx = D'/D + y dy/dx.
                let dl_dx = dd_dx_over_d + y * dydx;
                gx[d] = g[d] * dydx - dl_dx;
                for j in 0..kk {
                    let s = kl.log_s[d][j].exp();
                    // dy/dmu_j = -(1/K) p q / s / phi(y); dy/drho_j = -(1/K) p q t / phi(y).
                    let base = (lpq[j] - lk - log_phi_y).exp();
                    let dy_dmu = -base;
                    let dy_drho = -base * s * ts[j];
                    let r = (lpq[j] - lse).exp();
                    let dd_dmu_over_d = -r * (1.0 - 2.0 * pk[j]) / s;
                    let dd_drho_over_d = -r * ((1.0 - 2.0 * pk[j]) * ts[j] + 1.0);
                    gmu[d][j] += g[d] * dy_dmu - (dd_dmu_over_d + y * dy_dmu);
                    gls[d][j] += g[d] * dy_drho - (dd_drho_over_d + y * dy_drho);
                }
            }
            // Through Q = H_1 ... H_m: forward applied H_m first. Recompute the
            // intermediate inputs.
            let m = h.vectors.len();
            let mut inter = vec![[0.0; D]; m + 1];
            inter[m] = t.u[l];
            for j in (0..m).rev() {
                let mut v = inter[j + 1];
                reflect(&h.vectors[j], &mut v);
                inter[j] = v;
            }
            // inter[0] is the output (= t.x[l]); H_j maps inter[j+1] -> inter[j].
            let mut gy = gx;
            for j in 0..m {
                let v = &h.vectors[j];
                let xin = &inter[j + 1];
                let b: f64 = v.iter().map(|a| a * a).sum();
                let a: f64 = v.iter().zip(xin).map(|(p, q)| p * q).sum();
                let gv_dot: f64 = v.iter().zip(&gy).map(|(p, q)| p * q).sum();
                for k in 0..D {
                    gh[j][k] += -2.0
                        * (gy[k] * a / b + gv_dot * xin[k] / b - 2.0 * a * gv_dot * v[k] / (b * b));
                }
                reflect(v, &mut gy); // H symmetric: dL/dx_in = H dL/dy
            }
            g = gy;
        }
        nll
    }

    /// Flattened parameter vector (Householder vectors, mu, log_s per layer).
    pub fn params(&self) -> Vec<f64> {
        let mut p = Vec::new();
        for (h, k) in &self.layers {
            for v in &h.vectors {
                p.extend_from_slice(v);
            }
            for d in 0..D {
                p.extend_from_slice(&k.mu[d]);
            }
            for d in 0..D {
                p.extend_from_slice(&k.log_s[d]);
            }
        }
        p
    }

    /// Sets parameters from [`Flow::params`] order.
    pub fn set_params(&mut self, p: &[f64]) {
        let mut i = 0;
        for (h, k) in &mut self.layers {
            for v in &mut h.vectors {
                v.copy_from_slice(&p[i..i + D]);
                i += D;
            }
            let kk = k.mu[0].len();
            for d in 0..D {
                k.mu[d].copy_from_slice(&p[i..i + kk]);
                i += kk;
            }
            for d in 0..D {
                k.log_s[d].copy_from_slice(&p[i..i + kk]);
                i += kk;
            }
        }
    }
}

impl FlowGrads {
    /// Flattened in [`Flow::params`] order.
    pub fn flat(&self) -> Vec<f64> {
        let mut p = Vec::new();
        for (h, mu, ls) in &self.layers {
            for v in h {
                p.extend_from_slice(v);
            }
            for m in mu {
                p.extend_from_slice(m);
            }
            for s in ls {
                p.extend_from_slice(s);
            }
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_space_kernel_sums_match_log_space() {
        // Kernels of different widths and centres; points from the centre to far in both
        // tails (t up to about 500, C down to e^-500) agree with the log-space evaluation.
        let kl = KernelLayer {
            mu: vec![vec![-1.5, -0.2, 0.1, 0.9, 2.0, 3.0]; D],
            log_s: vec![vec![-2.0, -0.5, 0.0, 0.3, -1.0, 0.7]; D],
        };
        let inv_s: Vec<f64> = kl.log_s[0].iter().map(|l| (-l).exp()).collect();
        let mut n = 0;
        for i in -400..=400 {
            let x = i as f64 * 0.1;
            let a = kl.log_all(0, x, &inv_s);
            let b = kl.log_all_log_space(0, x, &inv_s);
            for (u, v) in [(a.0, b.0), (a.1, b.1), (a.2, b.2)] {
                assert!(
                    (u - v).abs() <= 1e-13 * (1.0 + v.abs()),
                    "x {x}: {a:?} vs {b:?}"
                );
            }
            n += 1;
        }
        assert_eq!(n, 801);
        // Beyond the linear range the log-space path is used (finite far-tail values).
        let far = kl.log_all(0, 5000.0, &inv_s);
        assert!(
            far.1.is_finite() && far.1 < -600.0 && far.0 <= 0.0,
            "{far:?}"
        );
    }
}
