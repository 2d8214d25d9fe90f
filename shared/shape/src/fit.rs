//! Fitting a code (and optionally a 7-DoF similarity pose) to 3D points.
//!
//! Objective (the paper's L_surf plus the prior):
//! `E = 1/N sum_k rho(F_theta(T p_k, z(l))) + lambda * ||l||^2_P`, where the latent `l` is
//! w with `z = G_phi(w)` and `||w||^2_P = ||w||^2` for NF models, or z itself with
//! `||z||^2_P = ||z||^2 / sigma^2` for the DeepSDF baseline; rho is Huber (or plain squares);
//! `T p = s R p + t` maps the input points into the normalized object frame.
//!
//! [`Fitter::fit_gn`] is Levenberg-Marquardt damped Gauss-Newton on the analytic Jacobians
//! (IRLS weights for Huber); [`Fitter::fit_adam`] runs Adam on the same objective. Pose
//! increments are `delta = (dt, dw, ds)` applied on the left:
//! `T <- (e^ds Exp(dw), dt) * T`. A [`Fitter`] preallocates every buffer for a maximum number
//! of points: the iteration loops allocate nothing.

use crate::decoder::{CODE_DIM, Workspace};
use crate::flow::MAX_FLOW_LAYERS;
use crate::model::ShapeModel;
pub use crate::pose::Similarity;

/// Latent plus pose parameters.
pub const N_PARAMS: usize = CODE_DIM + 7;

/// Fitting options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitOptions {
    /// Also optimise the 7-DoF pose.
    pub optimise_pose: bool,
    /// Maximum Gauss-Newton iterations (evaluations of the Jacobian).
    pub max_iterations: usize,
    /// lambda, weight of the latent prior.
    pub prior_weight: f64,
    /// Huber threshold in normalized SDF units (None: plain least squares).
    pub huber: Option<f64>,
    /// Initial Levenberg-Marquardt damping (relative to the Hessian diagonal).
    pub initial_damping: f64,
    /// Stop when the relative decrease of the objective by an accepted step, or the one the
    /// undamped Gauss-Newton model predicts, is below this.
    pub tolerance: f64,
    /// MAP prior weight lambda = sigma_r^2 / N, the residual variance estimated by the data
    /// term over the number of points (the MAP estimate for Gaussian residuals and the model's
    /// prior). Gauss-Newton: converge loosely (10 x `tolerance`) with `prior_weight`, then
    /// re-estimate lambda after every accepted step until convergence (no extra evaluations:
    /// the prior terms are re-weighted analytically). Adam: lambda set once, at half of its
    /// steps. Off by default.
    pub map_prior: bool,
    /// Adam learning rate (initial).
    pub adam_lr: f64,
    /// Adam iterations.
    pub adam_iterations: usize,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            optimise_pose: false,
            max_iterations: 20,
            prior_weight: 1e-6,
            huber: Some(0.02),
            initial_damping: 1e-3,
            tolerance: 3e-3,
            map_prior: false,
            adam_lr: 0.02,
            adam_iterations: 200,
        }
    }
}

/// Result of a fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitResult {
    /// The latent (w for NF models, z for the baseline).
    pub latent: [f64; CODE_DIM],
    /// The code z.
    pub code: [f64; CODE_DIM],
    /// The pose (unchanged unless optimised).
    pub pose: Similarity,
    /// Iterations (Jacobian evaluations for GN, steps for Adam).
    pub iterations: usize,
    /// Final objective value.
    pub cost: f64,
    /// Objective value at the start.
    pub initial_cost: f64,
}

/// One objective evaluation of a Gauss-Newton fit (see [`Fitter::fit_gn_traced`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnStep {
    /// The objective at the evaluated point (with `map_prior`, of the prior weight in force
    /// at that step: the objective changes when the weight is re-estimated).
    pub cost: f64,
    /// Whether the point was accepted (always true for the initial point).
    pub accepted: bool,
    /// Levenberg-Marquardt damping of the step (0 for the initial point).
    pub damping: f64,
    /// Decrease of the objective the Gauss-Newton model predicted for the step.
    pub predicted: f64,
    /// Squared Newton decrement `g^T H^-1 g` at the step's origin (the undamped model's
    /// predicted decrease; NaN for the initial point).
    pub newton_decrement: f64,
}

/// Preallocated fitting state for one model and up to `capacity` points.
#[derive(Debug, Clone)]
pub struct Fitter {
    ws: Workspace,
    xs: Vec<[f64; 3]>,
    ones: Vec<f64>,
    jx: Vec<[f64; 3]>,
    jz: Vec<[f64; CODE_DIM]>,
    /// log dy/dx of the flow's kernel layers at the last candidate (for its dz/dw).
    flow_ld: [[f64; CODE_DIM]; MAX_FLOW_LAYERS],
}

/// Objective, gradient and Gauss-Newton Hessian at one parameter point.
#[derive(Debug, Clone, Copy)]
pub struct Linearisation {
    /// E.
    pub cost: f64,
    /// dE/dparams / 2 (latent, then pose).
    pub grad: [f64; N_PARAMS],
    /// Gauss-Newton approximation of d^2E/dparams^2 / 2.
    pub hess: [[f64; N_PARAMS]; N_PARAMS],
    /// The code z.
    pub code: [f64; CODE_DIM],
}

fn huber_weight(r: f64, h: Option<f64>) -> (f64, f64) {
    // Returns (rho(r) with rho = r^2 near 0, IRLS weight).
    match h {
        Some(d) if r.abs() > d => (2.0 * d * r.abs() - d * d, d / r.abs()),
        _ => (r * r, 1.0),
    }
}

impl Fitter {
    /// Buffers for `model` and up to `capacity` points.
    ///
    /// Panics unless the model's code is 16-d ([`CODE_DIM`]): this point-cloud fitter (the
    /// Tables I/II benchmark) is specialised for the NF models' dimension; any dimension fits
    /// through [`crate::objective`] and [`crate::object`].
    pub fn new(model: &ShapeModel, capacity: usize) -> Fitter {
        assert_eq!(
            model.code_dim(),
            CODE_DIM,
            "Fitter is for {CODE_DIM}-d codes; use the object objective for other dimensions"
        );
        Fitter {
            ws: model.decoder.workspace(capacity),
            xs: vec![[0.0; 3]; capacity],
            ones: vec![1.0; capacity],
            jx: vec![[0.0; 3]; capacity],
            jz: vec![[0.0; CODE_DIM]; capacity],
            flow_ld: [[0.0; CODE_DIM]; MAX_FLOW_LAYERS],
        }
    }

    /// Maximum number of points.
    pub fn capacity(&self) -> usize {
        self.ws.capacity()
    }

    /// E, its gradient and Gauss-Newton Hessian (both halved) at `(latent, pose)`.
    pub fn linearise(
        &mut self,
        model: &ShapeModel,
        points: &[[f64; 3]],
        latent: &[f64; CODE_DIM],
        pose: &Similarity,
        opts: &FitOptions,
        with_hessian: bool,
    ) -> Linearisation {
        let (code, jzl) = self.forward_pass(model, points, latent, pose);
        self.linearise_after_forward(model, points.len(), latent, opts, with_hessian, code, jzl)
    }

    /// G_phi (with dz/dw) and the decoder forward pass at `(latent, pose)`; the workspace then
    /// holds the activations [`Fitter::linearise_after_forward`] and
    /// [`Fitter::cost_after_forward`] use.
    fn forward_pass(
        &mut self,
        model: &ShapeModel,
        points: &[[f64; 3]],
        latent: &[f64; CODE_DIM],
        pose: &Similarity,
    ) -> ([f64; CODE_DIM], [[f64; CODE_DIM]; CODE_DIM]) {
        let n = points.len();
        assert!(n <= self.capacity(), "more points than the fitter capacity");
        let (code, jzl) = match &model.flow {
            Some(f) => f.forward_with_jacobian(latent),
            None => {
                let mut id = [[0.0; CODE_DIM]; CODE_DIM];
                for (i, row) in id.iter_mut().enumerate() {
                    row[i] = 1.0;
                }
                (*latent, id)
            }
        };
        for (x, p) in self.xs.iter_mut().zip(points) {
            *x = pose.apply(*p);
        }
        model.decoder.forward(&self.xs[..n], &code, &mut self.ws);
        (code, jzl)
    }

    /// z = G_phi(latent) (recording what its Jacobian needs) and the decoder forward pass at
    /// `(latent, pose)`, for a candidate whose cost decides whether the Jacobians are needed.
    fn forward_pass_cost(
        &mut self,
        model: &ShapeModel,
        points: &[[f64; 3]],
        latent: &[f64; CODE_DIM],
        pose: &Similarity,
    ) -> [f64; CODE_DIM] {
        let n = points.len();
        assert!(n <= self.capacity(), "more points than the fitter capacity");
        let code = match &model.flow {
            Some(f) => f.forward_recording(latent, &mut self.flow_ld),
            None => *latent,
        };
        for (x, p) in self.xs.iter_mut().zip(points) {
            *x = pose.apply(*p);
        }
        model.decoder.forward(&self.xs[..n], &code, &mut self.ws);
        code
    }

    /// dz/dlatent after [`Fitter::forward_pass_cost`] (the identity for the baseline).
    fn flow_jacobian(&self, model: &ShapeModel) -> [[f64; CODE_DIM]; CODE_DIM] {
        match &model.flow {
            Some(f) => f.jacobian_from_log_dydx(&self.flow_ld),
            None => {
                let mut id = [[0.0; CODE_DIM]; CODE_DIM];
                for (i, row) in id.iter_mut().enumerate() {
                    row[i] = 1.0;
                }
                id
            }
        }
    }

    fn prior_lambda(model: &ShapeModel, opts: &FitOptions) -> f64 {
        let prior_scale = match model.flow {
            Some(_) => 1.0,
            None => 1.0 / (model.config.code_sigma * model.config.code_sigma),
        };
        opts.prior_weight * prior_scale
    }

    /// The objective after [`Fitter::forward_pass`] (the same sums, in the same order, as
    /// [`Fitter::linearise_after_forward`], so the two values are identical).
    fn cost_after_forward(
        &self,
        model: &ShapeModel,
        n: usize,
        latent: &[f64; CODE_DIM],
        opts: &FitOptions,
    ) -> f64 {
        let mut data_cost = 0.0;
        for &r in &self.ws.sdf()[..n] {
            data_cost += huber_weight(r, opts.huber).0;
        }
        let inv_n = 1.0 / n.max(1) as f64;
        let lam = Self::prior_lambda(model, opts);
        data_cost * inv_n + latent.iter().map(|v| v * v).sum::<f64>() * lam
    }

    /// Backward pass and accumulation after [`Fitter::forward_pass`].
    #[allow(clippy::too_many_arguments)]
    fn linearise_after_forward(
        &mut self,
        model: &ShapeModel,
        n: usize,
        latent: &[f64; CODE_DIM],
        opts: &FitOptions,
        with_hessian: bool,
        code: [f64; CODE_DIM],
        jzl: [[f64; CODE_DIM]; CODE_DIM],
    ) -> Linearisation {
        model.decoder.backward(
            &mut self.ws,
            &self.ones[..n],
            Some(&mut self.jx[..n]),
            Some(self.jz[..n].as_flattened_mut()),
            None,
        );
        // Accumulate in (z, pose) coordinates, then map the z block through dz/dlatent.
        let mut gz = [0.0; N_PARAMS];
        let mut hz = [[0.0; N_PARAMS]; N_PARAMS];
        let mut data_cost = 0.0;
        let inv_n = 1.0 / n.max(1) as f64;
        let np = if opts.optimise_pose {
            N_PARAMS
        } else {
            CODE_DIM
        };
        let sdf = self.ws.sdf();
        for k in 0..n {
            let r = sdf[k];
            let (rho, wgt) = huber_weight(r, opts.huber);
            data_cost += rho;
            let mut j = [0.0; N_PARAMS];
            j[..CODE_DIM].copy_from_slice(&self.jz[k]);
            if opts.optimise_pose {
                let jx = self.jx[k];
                let x = self.xs[k];
                j[CODE_DIM..CODE_DIM + 3].copy_from_slice(&jx);
                j[CODE_DIM + 3] = x[1] * jx[2] - x[2] * jx[1];
                j[CODE_DIM + 4] = x[2] * jx[0] - x[0] * jx[2];
                j[CODE_DIM + 5] = x[0] * jx[1] - x[1] * jx[0];
                j[CODE_DIM + 6] = x[0] * jx[0] + x[1] * jx[1] + x[2] * jx[2];
            }
            let wr = wgt * r * inv_n;
            for a in 0..np {
                gz[a] += wr * j[a];
            }
            if with_hessian {
                let wn = wgt * inv_n;
                for a in 0..np {
                    let wja = wn * j[a];
                    for b in a..np {
                        hz[a][b] += wja * j[b];
                    }
                }
            }
        }
        let lam = Self::prior_lambda(model, opts);
        let prior: f64 = latent.iter().map(|v| v * v).sum::<f64>() * lam;
        // Map: g_l = J^T g_z, H_ll = J^T H_zz J, H_lp = J^T H_zp, with J = dz/dlatent.
        let mut out = Linearisation {
            cost: data_cost * inv_n + prior,
            grad: [0.0; N_PARAMS],
            hess: [[0.0; N_PARAMS]; N_PARAMS],
            code,
        };
        for a in 0..CODE_DIM {
            out.grad[a] = (0..CODE_DIM).map(|i| jzl[i][a] * gz[i]).sum::<f64>() + lam * latent[a];
        }
        out.grad[CODE_DIM..np].copy_from_slice(&gz[CODE_DIM..np]);
        if with_hessian {
            for a in 0..np {
                for b in 0..a {
                    hz[a][b] = hz[b][a];
                }
            }
            // T = H_zz J  (16 x 16), then J^T T.
            let mut t = [[0.0; CODE_DIM]; CODE_DIM];
            for i in 0..CODE_DIM {
                for b in 0..CODE_DIM {
                    t[i][b] = (0..CODE_DIM).map(|m| hz[i][m] * jzl[m][b]).sum();
                }
            }
            for a in 0..CODE_DIM {
                for b in 0..CODE_DIM {
                    out.hess[a][b] = (0..CODE_DIM).map(|i| jzl[i][a] * t[i][b]).sum();
                }
                out.hess[a][a] += lam;
                for p in CODE_DIM..np {
                    let v: f64 = (0..CODE_DIM).map(|i| jzl[i][a] * hz[i][p]).sum();
                    out.hess[a][p] = v;
                    out.hess[p][a] = v;
                }
            }
            for p in CODE_DIM..np {
                for q in CODE_DIM..np {
                    out.hess[p][q] = hz[p][q];
                }
            }
        }
        out
    }

    /// Levenberg-Marquardt damped Gauss-Newton from a warm start (see [`Fitter::fit_gn_traced`]).
    pub fn fit_gn(
        &mut self,
        model: &ShapeModel,
        points: &[[f64; 3]],
        init_latent: &[f64; CODE_DIM],
        init_pose: &Similarity,
        opts: &FitOptions,
    ) -> FitResult {
        self.fit_gn_traced(model, points, init_latent, init_pose, opts, &mut |_| {})
    }

    /// [`Fitter::fit_gn`], reporting every objective evaluation to `trace`.
    ///
    /// Levenberg-Marquardt with Marquardt's scaling (damping `mu diag(H)`; `mu *= 0.3` after
    /// an accepted step, `mu *= 10` after a rejected one). A candidate is evaluated with the
    /// forward pass only (and G_phi without its Jacobian); the backward pass, dz/dw and the
    /// Hessian run for accepted steps only. Stops (i) before spending an evaluation when the
    /// undamped Gauss-Newton step predicts a relative decrease below `tolerance` (the squared
    /// Newton decrement `g^T H^-1 g` over E), (ii) after an accepted step that decreased E by
    /// less than `tolerance` relatively, (iii) when the damping exceeds 1e8 or (iv) after
    /// `max_iterations` evaluations. (Nielsen's gain-ratio damping update was tried: more
    /// rejected steps on these piecewise-linear ReLU objectives.)
    pub fn fit_gn_traced(
        &mut self,
        model: &ShapeModel,
        points: &[[f64; 3]],
        init_latent: &[f64; CODE_DIM],
        init_pose: &Similarity,
        opts_in: &FitOptions,
        trace: &mut dyn FnMut(&GnStep),
    ) -> FitResult {
        let mut o = *opts_in;
        let opts = &mut o;
        let np = if opts.optimise_pose {
            N_PARAMS
        } else {
            CODE_DIM
        };
        let mut latent = *init_latent;
        let mut pose = *init_pose;
        let mut lin = self.linearise(model, points, &latent, &pose, &*opts, true);
        let initial_cost = lin.cost;
        trace(&GnStep {
            cost: lin.cost,
            accepted: true,
            damping: 0.0,
            predicted: 0.0,
            newton_decrement: f64::NAN,
        });
        let mut mu = opts.initial_damping;
        let mut iterations = 1;
        // The squared Newton decrement of the current linearisation (NaN: not yet computed).
        let mut decrement = f64::NAN;
        let mut phase = 0;
        let tol0 = opts.tolerance;
        if opts.map_prior {
            opts.tolerance *= 10.0;
        }
        loop {
            let converged = self.gn_phase(
                model,
                points,
                opts,
                np,
                &mut latent,
                &mut pose,
                &mut lin,
                &mut mu,
                &mut iterations,
                &mut decrement,
                trace,
                phase == 1,
            );
            if !(converged && opts.map_prior && phase == 0) {
                break;
            }
            // MAP prior weight: lambda = sigma_r^2 / N with the residual variance estimated
            // by the data term; the linearisation is re-weighted analytically, and again after
            // every accepted step of phase 1 (`gn_phase`'s `reweight_each`).
            phase = 1;
            opts.tolerance = tol0;
            Self::map_reweight(model, points.len(), opts, &latent, &mut lin);
            decrement = f64::NAN;
        }
        FitResult {
            latent,
            code: lin.code,
            pose,
            iterations,
            cost: lin.cost,
            initial_cost,
        }
    }

    /// Sets `opts.prior_weight` to the MAP weight (data term of `lin` over `n`) and re-weights
    /// the linearisation's prior terms (cost, gradient, Hessian) analytically.
    fn map_reweight(
        model: &ShapeModel,
        n: usize,
        opts: &mut FitOptions,
        latent: &[f64; CODE_DIM],
        lin: &mut Linearisation,
    ) {
        let lam0 = Self::prior_lambda(model, opts);
        let prior_norm: f64 = latent.iter().map(|v| v * v).sum();
        let data = lin.cost - lam0 * prior_norm;
        opts.prior_weight = (data / n.max(1) as f64).max(1e-12);
        let dl = Self::prior_lambda(model, opts) - lam0;
        lin.cost += dl * prior_norm;
        for a in 0..CODE_DIM {
            lin.grad[a] += dl * latent[a];
            lin.hess[a][a] += dl;
        }
    }

    /// Levenberg-Marquardt iterations of [`Fitter::fit_gn_traced`] until a stop; true if it
    /// stopped by convergence (not by the evaluation cap or the damping limit).
    #[allow(clippy::too_many_arguments)]
    fn gn_phase(
        &mut self,
        model: &ShapeModel,
        points: &[[f64; 3]],
        opts: &mut FitOptions,
        np: usize,
        latent: &mut [f64; CODE_DIM],
        pose: &mut Similarity,
        lin: &mut Linearisation,
        mu: &mut f64,
        iterations: &mut usize,
        decrement: &mut f64,
        trace: &mut dyn FnMut(&GnStep),
        reweight_each: bool,
    ) -> bool {
        while *iterations < opts.max_iterations {
            if decrement.is_nan() {
                // Undamped Gauss-Newton prediction (a tiny ridge keeps it defined).
                let mut a = lin.hess;
                let mut rhs = [0.0; N_PARAMS];
                for i in 0..np {
                    a[i][i] += 1e-12 * lin.hess[i][i] + 1e-15;
                    rhs[i] = -lin.grad[i];
                }
                *decrement = match cholesky_solve(&mut a, &mut rhs, np) {
                    Some(d) => -(0..np).map(|i| lin.grad[i] * d[i]).sum::<f64>(),
                    None => f64::INFINITY,
                };
                if *decrement <= opts.tolerance * lin.cost {
                    return true;
                }
            }
            let mut a = lin.hess;
            let mut rhs = [0.0; N_PARAMS];
            for i in 0..np {
                a[i][i] += *mu * (lin.hess[i][i] + 1e-9);
                rhs[i] = -lin.grad[i];
            }
            let Some(delta) = cholesky_solve(&mut a, &mut rhs, np) else {
                *mu *= 10.0;
                continue;
            };
            // Predicted decrease of E = E0 + 2 g.d + d^T H d (grad and hess are halved).
            let mut predicted = 0.0;
            for i in 0..np {
                let hd: f64 = (0..np).map(|j| lin.hess[i][j] * delta[j]).sum();
                predicted -= 2.0 * lin.grad[i] * delta[i] + delta[i] * hd;
            }
            let mut cand = *latent;
            for i in 0..CODE_DIM {
                cand[i] += delta[i];
            }
            let cand_pose = if opts.optimise_pose {
                pose.retract(&delta[CODE_DIM..])
            } else {
                *pose
            };
            // Cost first; the backward pass and the Hessian only for an accepted step.
            let code = self.forward_pass_cost(model, points, &cand, &cand_pose);
            let new_cost = self.cost_after_forward(model, points.len(), &cand, opts);
            *iterations += 1;
            let accepted = new_cost < lin.cost;
            trace(&GnStep {
                cost: new_cost,
                accepted,
                damping: *mu,
                predicted,
                newton_decrement: *decrement,
            });
            if accepted {
                let jzl = self.flow_jacobian(model);
                let new =
                    self.linearise_after_forward(model, points.len(), &cand, opts, true, code, jzl);
                debug_assert_eq!(new.cost, new_cost);
                let rel = (lin.cost - new.cost) / lin.cost.max(1e-300);
                *latent = cand;
                *pose = cand_pose;
                *lin = new;
                *decrement = f64::NAN;
                *mu = (*mu * 0.3).max(1e-9);
                if reweight_each {
                    Self::map_reweight(model, points.len(), opts, latent, lin);
                }
                if rel < opts.tolerance {
                    return true;
                }
            } else {
                *mu *= 10.0;
                if *mu > 1e8 {
                    return false;
                }
            }
        }
        false
    }

    /// Adam on the same objective (learning rate halved at 50 % and 75 % of the iterations).
    pub fn fit_adam(
        &mut self,
        model: &ShapeModel,
        points: &[[f64; 3]],
        init_latent: &[f64; CODE_DIM],
        init_pose: &Similarity,
        opts_in: &FitOptions,
    ) -> FitResult {
        let mut o = *opts_in;
        let opts = &mut o;
        let np = if opts.optimise_pose {
            N_PARAMS
        } else {
            CODE_DIM
        };
        let mut latent = *init_latent;
        let mut pose = *init_pose;
        let (b1, b2, eps) = (0.9, 0.999, 1e-8);
        let mut m = [0.0; N_PARAMS];
        let mut v = [0.0; N_PARAMS];
        let mut initial_cost = f64::NAN;
        let mut last = None;
        for it in 0..opts.adam_iterations {
            let mut lin = self.linearise(model, points, &latent, &pose, &*opts, false);
            if it == 0 {
                initial_cost = lin.cost;
            }
            if opts.map_prior && it == opts.adam_iterations / 2 {
                // MAP prior weight from the data term at mid-run (see `FitOptions::map_prior`).
                let lam0 = Self::prior_lambda(model, opts);
                let prior_norm: f64 = latent.iter().map(|v| v * v).sum();
                let data = lin.cost - lam0 * prior_norm;
                opts.prior_weight = (data / points.len().max(1) as f64).max(1e-12);
                let dl = Self::prior_lambda(model, opts) - lam0;
                lin.cost += dl * prior_norm;
                for a in 0..CODE_DIM {
                    lin.grad[a] += dl * latent[a];
                }
            }
            let frac = it as f64 / opts.adam_iterations.max(1) as f64;
            let lr = opts.adam_lr
                * if frac < 0.5 {
                    1.0
                } else if frac < 0.75 {
                    0.5
                } else {
                    0.25
                };
            let t = (it + 1) as i32;
            let mut step = [0.0; N_PARAMS];
            for i in 0..np {
                let g = 2.0 * lin.grad[i];
                m[i] = b1 * m[i] + (1.0 - b1) * g;
                v[i] = b2 * v[i] + (1.0 - b2) * g * g;
                let mh = m[i] / (1.0 - b1.powi(t));
                let vh = v[i] / (1.0 - b2.powi(t));
                step[i] = -lr * mh / (vh.sqrt() + eps);
            }
            for i in 0..CODE_DIM {
                latent[i] += step[i];
            }
            if opts.optimise_pose {
                pose = pose.retract(&step[CODE_DIM..]);
            }
            last = Some(lin);
        }
        let fin = self.linearise(model, points, &latent, &pose, &*opts, false);
        let _ = last;
        FitResult {
            latent,
            code: fin.code,
            pose,
            iterations: opts.adam_iterations,
            cost: fin.cost,
            initial_cost,
        }
    }
}

/// Solves `A x = b` for SPD `A` (top-left `n x n`) in place; None if not positive definite.
fn cholesky_solve(
    a: &mut [[f64; N_PARAMS]; N_PARAMS],
    b: &mut [f64; N_PARAMS],
    n: usize,
) -> Option<[f64; N_PARAMS]> {
    for j in 0..n {
        let mut d = a[j][j];
        for k in 0..j {
            d -= a[j][k] * a[j][k];
        }
        if !(d > 0.0 && d.is_finite()) {
            return None;
        }
        let d = d.sqrt();
        a[j][j] = d;
        for i in j + 1..n {
            let mut s = a[i][j];
            for k in 0..j {
                s -= a[i][k] * a[j][k];
            }
            a[i][j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i][k] * b[k];
        }
        b[i] = s / a[i][i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k][i] * b[k];
        }
        b[i] = s / a[i][i];
    }
    let mut x = [0.0; N_PARAMS];
    x[..n].copy_from_slice(&b[..n]);
    Some(x)
}
