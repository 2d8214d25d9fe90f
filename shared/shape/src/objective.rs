//! The multi-frame objective of one object (paper IV-C, equation "whole loss") and its
//! Gauss-Newton linearisation with analytic Jacobians.
//!
//! `E = l1 L_surf + 1/Q_m sum_v l2 L_mask(v) + 1/Q_d sum_v l3 L_depth(v) + l4 ||w||^2_P
//!   (+ k4 E_rot for the DSP-SLAM configurations)`
//!
//! over the latent (w through G_phi for NF models, z for DeepSDF) and the 7-DoF pose. The
//! paper sums the per-frame terms; its text averages them, as here (`Q_m`, `Q_d`: the views
//! with mask / depth rays; the sum is the same objective with l2, l3 scaled by Q).
//!
//! **Gauss-Newton residuals** (every residual `r` enters as `rho(r)`, `rho(r) = r^2`, Huber or
//! Cauchy ([`Kernel`]); IRLS weights for the robust kernels):
//! * surface, per point k: `r_k = sqrt(l1 / N) F_theta(T p_k, z)`; `sum r_k^2 = l1 L_surf`.
//! * mask, per box ray r of view v: `r_r = sqrt(l2 / (Q_m |Omega_MB(v)|)) sqrt(c_r)` with
//!   `c_r = sum_i p(t_r = i) psi_r(i)` the paper's per-ray cost (the escape probability inside
//!   the mask, one minus it outside, see [`crate::render`]); `sum r_r^2` is exactly
//!   `l2 / Q_m sum_v L_mask(v)`, the paper's average of probabilities, not a square of it.
//!   `d sqrt(c) = dc / (2 sqrt(c))`: the Gauss-Newton step on `sqrt(c)` halves `c` where the
//!   linear model holds, and a ray with `c = 0` (exactly consistent) has zero gradient (its
//!   samples are outside the band then), so the singularity is never met (`c < 1e-12` rows
//!   are skipped).
//! * depth, per ray u of Omega_SB(v) (depth rays with their measured depth, box rays outside
//!   the mask with the escape depth as target): `r_u = sqrt(l3 / (Q_d |Omega_SB(v)|)) (d_u -
//!   sum_i p_i d_i)`; `sum r_u^2 = l3 / Q_d sum_v L_depth(v)`.
//! * prior: `l4 ||w||^2` (NF) or `l4 ||z||^2 / sigma_z^2` (DeepSDF), analytically.
//! * rotation (DSP-SLAM's E_rot, `dsp*` only): `r = sqrt(k4) (1 - y_o . g)`, y_o the object's
//!   y axis (down) and g the mean down axis of the views' cameras, both in the world.
//!
//! Jacobians: every ray residual depends on the SDF values `s_i` of its samples; `d r / d s_i
//! = d r / d e_i * d e_i / d s_i` is non-zero only in the band `|s_i| < sigma` in front of the
//! first occupied sample; `d s_i / d(z, q)` comes from the decoder's backward pass, `dz/dw`
//! from G_phi, and `d q / d delta` from the pose (left increment of `T_object_world` in the
//! normalised frame: `q <- q + dt + dw x q + ds q`).
//!
//! **Sampling modes** ([`Sampling`]): every sample is a point `q_i = T (o + d_i r)` of the
//! normalised frame; samples outside the unit sphere (where the decoder was not trained) are
//! empty (`e = 1`), as DSP-SLAM does. `All` evaluates every sample inside the sphere and
//! takes the Jacobians of all of them; `Band` takes Jacobians only in the band; `Coarse`
//! first evaluates every `stride`-th sample of each ray, refines (evaluates every sample of)
//! only the intervals whose ends are within `sigma + L stride dq / 2` of the surface or on
//! both sides of it (dq: the sample spacing in the normalised frame, L: a Lipschitz bound of
//! F_theta, 1 for an SDF), stops each ray at its first occupied sample (nothing behind it has
//! an effect), treats the samples of intervals it skipped as empty, and takes Jacobians in the
//! band. The coarse pass itself marches front to back (all rays' next coarse samples in one
//! decoder batch per wave) and stops a ray at its first occupied coarse sample, so the coarse
//! samples behind it, which neither the refinement nor the rendering use, are never
//! evaluated (the same values bit for bit, about 28 % fewer decoder rows at Q = 5). The
//! coarse mode's samples go through the decoder's f32 forward pass
//! ([`crate::decoder::Decoder::forward_f32`], within about 1e-6 of f64): they only decide
//! emptiness and the band; the surface points and every Jacobian row are evaluated in f64.

use crate::decoder::{Workspace, WorkspaceF32};
use crate::model::ShapeModel;
use crate::pose::Similarity;
use crate::rays::{Ray, ViewSampling};
use crate::render::{empty_probability, render_ray};

/// A robust kernel: `rho(r)` replaces `r^2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kernel {
    /// `r^2`.
    Squared,
    /// Huber with threshold `d`: `r^2` for `|r| <= d`, `2 d |r| - d^2` beyond.
    Huber(f64),
    /// Cauchy with scale `c`: `c^2 ln(1 + r^2 / c^2)` (`r^2` near 0; the influence of a
    /// residual falls beyond `c`, so far outliers pull less than with Huber).
    Cauchy(f64),
}

impl Kernel {
    /// `(rho(r), IRLS weight)`.
    #[inline]
    pub fn eval(self, r: f64) -> (f64, f64) {
        match self {
            Kernel::Huber(d) if r.abs() > d => (2.0 * d * r.abs() - d * d, d / r.abs()),
            Kernel::Cauchy(c) => {
                let u = 1.0 + (r * r) / (c * c);
                (c * c * u.ln(), 1.0 / u)
            }
            _ => (r * r, 1.0),
        }
    }
}

/// One switchable term: weight (0 = off) and kernel (its threshold in the residual's units
/// before weighting: normalised SDF units, sqrt of probability, metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Term {
    /// lambda.
    pub weight: f64,
    /// Robust kernel.
    pub kernel: Kernel,
}

impl Term {
    /// A term that is off.
    pub const OFF: Term = Term {
        weight: 0.0,
        kernel: Kernel::Squared,
    };
    /// Whether the term runs.
    pub fn on(&self) -> bool {
        self.weight > 0.0
    }
}

/// How the samples of the rays are evaluated (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// Every sample inside the unit sphere, Jacobians of all of them.
    All,
    /// Every sample inside the unit sphere, Jacobians in the band only.
    Band,
    /// Coarse pass every `stride` samples, refinement near the surface (both in f32),
    /// Jacobians in the band.
    Coarse {
        /// Coarse stride (samples).
        stride: usize,
    },
}

/// The terms and their settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectiveOptions {
    /// l1, surface term on the points.
    pub surface: Term,
    /// l2, mask term on the box rays.
    pub mask: Term,
    /// l3, depth term on the depth rays and the box rays outside the mask.
    pub depth: Term,
    /// l4, latent prior: on `||w||^2` (NF), on `||z||^2 / sigma_z^2` (DeepSDF) or, with
    /// `prior_raw`, on the raw `||z||^2` (DSP-SLAM's `k3 ||z||^2`).
    pub prior: f64,
    /// The prior on the raw latent, without the DeepSDF code-scale normalisation.
    pub prior_raw: bool,
    /// k4, DSP-SLAM's rotation prior (0 = off).
    pub rotation: f64,
    /// sigma of the empty probability (normalised SDF units).
    pub sigma: f64,
    /// Sample evaluation mode.
    pub sampling: Sampling,
    /// Lipschitz bound of F_theta used by the coarse pass.
    pub lipschitz: f64,
    /// Optimise the pose with the latent.
    pub optimise_pose: bool,
}

/// Per-term values of the objective.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Costs {
    /// Surface term.
    pub surface: f64,
    /// Mask term.
    pub mask: f64,
    /// Depth term.
    pub depth: f64,
    /// Prior (and rotation prior).
    pub prior: f64,
}

impl Costs {
    /// The objective.
    pub fn total(&self) -> f64 {
        self.surface + self.mask + self.depth + self.prior
    }
}

/// Rows evaluated by the decoder per batch (bounds the workspace).
const CHUNK: usize = 2048;

/// Coarse samples per ray in one wave of the coarse pass's front-to-back march
/// ([`Sampling::Coarse`]): the rays' waves are evaluated as one decoder batch, and a ray
/// stops marching after the wave that holds its first occupied coarse sample.
const MARCH_WAVE: usize = 2;

/// The objective of one object with every buffer preallocated (see the module docs).
#[derive(Debug, Clone)]
pub struct Objective {
    /// Code dimension.
    d: usize,
    /// Parameters: d + 7 (pose) or d.
    np: usize,
    opts: ObjectiveOptions,
    /// Surface points (world).
    points: Vec<[f64; 3]>,
    rays: Vec<Ray>,
    views: Vec<ViewSampling>,
    /// Per ray: weight of its mask residual (0: none) and of its depth residual (0: none),
    /// and the depth target.
    w_mask: Vec<f64>,
    w_depth: Vec<f64>,
    target: Vec<f64>,
    /// Mean down axis of the cameras (rotation prior).
    down: [f64; 3],
    n_samples: usize,
    ws: Workspace,
    /// The f32 pass of the coarse sampling's ray samples.
    ws32: WorkspaceF32,
    // --- State of the last evaluation.
    pose: Similarity,
    latent: Vec<f64>,
    code: Vec<f64>,
    costs: Costs,
    s_points: Vec<f64>,
    /// Per ray: the ray's origin and direction in the normalised frame, its sample range in
    /// the unit sphere.
    q_origin: Vec<[f64; 3]>,
    q_dir: Vec<[f64; 3]>,
    range: Vec<(u32, u32)>,
    /// Coarse pass: the rays still marching and their coarse samples done so far.
    march: Vec<(u32, u32)>,
    /// Whether a ray stops marching at its first occupied coarse sample (always, except in
    /// the unit test that compares with evaluating every coarse sample).
    march_stops: bool,
    /// Per ray x sample: SDF value (NaN: not evaluated, empty).
    s_slots: Vec<f64>,
    /// Per ray x sample: d escape / d s and d depth / d s.
    g_escape: Vec<f64>,
    g_depth: Vec<f64>,
    /// Per ray: escape probability and rendered depth.
    escape: Vec<f64>,
    depth: Vec<f64>,
    // --- Scratch.
    q_batch: Vec<[f64; 3]>,
    slot_batch: Vec<u32>,
    s_batch: Vec<f64>,
    jz: Vec<f64>,
    jx: Vec<[f64; 3]>,
    e_tmp: Vec<f64>,
    d_tmp: Vec<f64>,
    de_tmp: Vec<f64>,
    ge_tmp: Vec<f64>,
    gd_tmp: Vec<f64>,
    row: Vec<f64>,
    row_m: Vec<f64>,
    row_d: Vec<f64>,
    /// Gradient and GN Hessian (halved) in (z, pose) coordinates.
    gz: Vec<f64>,
    hz: Vec<f64>,
    jzl: Vec<f64>,
    tmat: Vec<f64>,
    flow_ld: [[f64; crate::decoder::CODE_DIM]; crate::flow::MAX_FLOW_LAYERS],
    /// Decoder rows since the last reset (for the benchmark).
    evaluated: usize,
    jacobian_rows: usize,
}

/// Objective value, gradient and Gauss-Newton Hessian (both halved, latent first, then the
/// pose) at one point.
#[derive(Debug, Clone, PartialEq)]
pub struct Linearisation {
    /// Parameters (latent dimension + 7 with the pose).
    pub np: usize,
    /// E.
    pub cost: f64,
    /// dE/dparams / 2.
    pub grad: Vec<f64>,
    /// GN approximation of d^2E/dparams^2 / 2, row-major `np x np`.
    pub hess: Vec<f64>,
}

impl Linearisation {
    /// Zeros for `np` parameters.
    pub fn zeros(np: usize) -> Linearisation {
        Linearisation {
            np,
            cost: 0.0,
            grad: vec![0.0; np],
            hess: vec![0.0; np * np],
        }
    }
}

impl Objective {
    /// An empty objective for `model` with `opts`.
    pub fn new(model: &ShapeModel, opts: ObjectiveOptions) -> Objective {
        let d = model.code_dim();
        let np = d + if opts.optimise_pose { 7 } else { 0 };
        Objective {
            d,
            np,
            opts,
            points: Vec::new(),
            rays: Vec::new(),
            views: Vec::new(),
            w_mask: Vec::new(),
            w_depth: Vec::new(),
            target: Vec::new(),
            down: [0.0, 1.0, 0.0],
            n_samples: 2,
            ws: model.decoder.workspace(CHUNK),
            ws32: model.decoder.workspace_f32(CHUNK),
            pose: Similarity::identity(),
            latent: vec![0.0; d],
            code: vec![0.0; d],
            costs: Costs::default(),
            s_points: Vec::new(),
            q_origin: Vec::new(),
            q_dir: Vec::new(),
            range: Vec::new(),
            march: Vec::new(),
            march_stops: true,
            s_slots: Vec::new(),
            g_escape: Vec::new(),
            g_depth: Vec::new(),
            escape: Vec::new(),
            depth: Vec::new(),
            q_batch: Vec::new(),
            slot_batch: Vec::new(),
            s_batch: Vec::new(),
            jz: Vec::new(),
            jx: Vec::new(),
            e_tmp: Vec::new(),
            d_tmp: Vec::new(),
            de_tmp: Vec::new(),
            ge_tmp: Vec::new(),
            gd_tmp: Vec::new(),
            row: vec![0.0; np],
            row_m: vec![0.0; np],
            row_d: vec![0.0; np],
            gz: vec![0.0; np],
            hz: vec![0.0; np * np],
            jzl: vec![0.0; d * d],
            tmat: vec![0.0; d * d],
            flow_ld: [[0.0; crate::decoder::CODE_DIM]; crate::flow::MAX_FLOW_LAYERS],
            evaluated: 0,
            jacobian_rows: 0,
        }
    }

    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.np
    }

    /// The options.
    pub fn options(&self) -> &ObjectiveOptions {
        &self.opts
    }

    /// Sets the data: surface points (world), rays, per-view sampling, samples per ray and
    /// the down axis for the rotation prior. Computes every per-ray weight; allocates only
    /// when the data is larger than any before.
    pub fn set_data(
        &mut self,
        points: &[[f64; 3]],
        rays: &[Ray],
        views: &[ViewSampling],
        samples_per_ray: usize,
        down: [f64; 3],
    ) {
        self.points.clear();
        self.points.extend_from_slice(points);
        self.rays.clear();
        self.rays.extend_from_slice(rays);
        self.views.clear();
        self.views.extend_from_slice(views);
        self.n_samples = samples_per_ray.max(2);
        self.down = down;
        let nr = rays.len();
        let nv = views.len();
        // Residual counts per view.
        let (mut nm, mut nd) = (vec![0usize; nv], vec![0usize; nv]);
        let mask_on = self.opts.mask.on();
        let depth_on = self.opts.depth.on();
        for r in rays {
            let v = r.view as usize;
            if mask_on && r.outside_mask.is_some() {
                nm[v] += 1;
            }
            if depth_on && (r.depth.is_some() || r.outside_mask == Some(true)) {
                nd[v] += 1;
            }
        }
        let qm = nm.iter().filter(|&&c| c > 0).count().max(1) as f64;
        let qd = nd.iter().filter(|&&c| c > 0).count().max(1) as f64;
        self.w_mask.clear();
        self.w_depth.clear();
        self.target.clear();
        for r in rays {
            let v = r.view as usize;
            let has_m = mask_on && r.outside_mask.is_some();
            let has_d = depth_on && (r.depth.is_some() || r.outside_mask == Some(true));
            self.w_mask.push(if has_m {
                self.opts.mask.weight / (qm * nm[v] as f64)
            } else {
                0.0
            });
            self.w_depth.push(if has_d {
                self.opts.depth.weight / (qd * nd[v] as f64)
            } else {
                0.0
            });
            self.target.push(r.depth.unwrap_or(views[v].d_far));
        }
        let ns = self.n_samples;
        let slots = nr * ns;
        self.s_points.resize(points.len(), 0.0);
        for v in [&mut self.s_slots, &mut self.g_escape, &mut self.g_depth] {
            v.resize(slots, 0.0);
        }
        self.escape.resize(nr, 1.0);
        self.depth.resize(nr, 0.0);
        self.q_origin.resize(nr, [0.0; 3]);
        self.q_dir.resize(nr, [0.0; 3]);
        self.range.resize(nr, (0, 0));
        self.march.reserve(nr.saturating_sub(self.march.len()));
        let cap = points.len().max(slots).max(1);
        self.q_batch.reserve(cap.saturating_sub(self.q_batch.len()));
        self.slot_batch
            .reserve(cap.saturating_sub(self.slot_batch.len()));
        self.s_batch.resize(cap.max(self.s_batch.len()), 0.0);
        let rows = points.len() + slots;
        self.jz.resize((rows * self.d).max(self.jz.len()), 0.0);
        self.jx.resize(rows.max(self.jx.len()), [0.0; 3]);
        for v in [
            &mut self.e_tmp,
            &mut self.d_tmp,
            &mut self.de_tmp,
            &mut self.ge_tmp,
            &mut self.gd_tmp,
        ] {
            v.resize(ns, 0.0);
        }
    }

    /// The terms of the last evaluation.
    pub fn costs(&self) -> Costs {
        self.costs
    }

    /// z of the last evaluation.
    pub fn code(&self) -> &[f64] {
        &self.code
    }

    /// Decoder rows evaluated (forward passes of points and ray samples) and Jacobian rows
    /// (forward and backward passes of the linearisations) since [`Objective::reset_work`].
    pub fn work(&self) -> (usize, usize) {
        (self.evaluated, self.jacobian_rows)
    }

    /// Zeroes the counters of [`Objective::work`].
    pub fn reset_work(&mut self) {
        self.evaluated = 0;
        self.jacobian_rows = 0;
    }

    /// SDF values of `q_batch[..n]` into `s_batch[..n]` in chunks; with `jac`, also the
    /// per-row ds/dz (into `jz`, row stride d) and ds/dq (into `jx`).
    fn run_decoder(&mut self, model: &ShapeModel, n: usize, jac: bool) {
        self.run_decoder_in(model, n, jac, false);
    }

    /// [`Objective::run_decoder`]; with `f32` (no Jacobians) the forward pass in f32
    /// ([`crate::decoder::Decoder::forward_f32`]).
    fn run_decoder_in(&mut self, model: &ShapeModel, n: usize, jac: bool, f32: bool) {
        let d = self.d;
        let mut start = 0;
        while start < n {
            let end = (start + CHUNK).min(n);
            let m = end - start;
            if f32 && !jac {
                model
                    .decoder
                    .forward_f32(&self.q_batch[start..end], &self.code, &mut self.ws32);
                self.s_batch[start..end].copy_from_slice(self.ws32.sdf());
                start = end;
                continue;
            }
            model
                .decoder
                .forward(&self.q_batch[start..end], &self.code, &mut self.ws);
            self.s_batch[start..end].copy_from_slice(self.ws.sdf());
            if jac {
                model.decoder.backward_unit(
                    &mut self.ws,
                    Some(&mut self.jx[start..end]),
                    Some(&mut self.jz[start * d..end * d]),
                );
            }
            start = end;
            let _ = m;
        }
        self.evaluated += if jac { 0 } else { n };
        if jac {
            self.jacobian_rows += n;
        }
    }

    /// Evaluates E at `(latent, pose)`; keeps what [`Objective::linearise`] needs. `pose` is
    /// `T_object_world` (world -> normalised frame).
    pub fn evaluate(&mut self, model: &ShapeModel, latent: &[f64], pose: &Similarity) -> f64 {
        let d = self.d;
        self.latent.copy_from_slice(latent);
        self.pose = *pose;
        match &model.flow {
            Some(f) => {
                let w: &[f64; crate::decoder::CODE_DIM] = latent
                    .try_into()
                    .expect("NF latent has the flow's dimension");
                let z = f.forward_recording(w, &mut self.flow_ld);
                self.code.copy_from_slice(&z);
            }
            None => self.code.copy_from_slice(latent),
        }
        let mut costs = Costs::default();
        // Surface term.
        if self.opts.surface.on() && !self.points.is_empty() {
            let n = self.points.len();
            self.q_batch.clear();
            self.q_batch
                .extend(self.points.iter().map(|p| pose.apply(*p)));
            self.run_decoder(model, n, false);
            self.s_points.copy_from_slice(&self.s_batch[..n]);
            let k = self.opts.surface.kernel;
            let w = self.opts.surface.weight / n as f64;
            let mut c = 0.0;
            for &s in &self.s_points {
                c += k.eval(s).0;
            }
            costs.surface = w * c;
        }
        // Rays.
        if !self.rays.is_empty() {
            self.evaluate_rays(model);
            let (km, kd) = (self.opts.mask.kernel, self.opts.depth.kernel);
            for (r, ray) in self.rays.iter().enumerate() {
                if self.w_mask[r] > 0.0 {
                    let c = mask_cost(ray, self.escape[r]);
                    costs.mask += self.w_mask[r] * km.eval(c.sqrt()).0;
                }
                if self.w_depth[r] > 0.0 {
                    let res = self.depth[r] - self.target[r];
                    costs.depth += self.w_depth[r] * kd.eval(res).0;
                }
            }
        }
        // Priors.
        let lam = self.prior_lambda(model);
        costs.prior = lam * latent.iter().map(|v| v * v).sum::<f64>();
        if self.opts.rotation > 0.0 && self.opts.optimise_pose {
            let r = self.rotation_residual().0;
            costs.prior += r * r;
        }
        let _ = d;
        self.costs = costs;
        costs.total()
    }

    fn prior_lambda(&self, model: &ShapeModel) -> f64 {
        match model.flow {
            Some(_) => self.opts.prior,
            None if self.opts.prior_raw => self.opts.prior,
            None => self.opts.prior / (model.config.code_sigma * model.config.code_sigma),
        }
    }

    /// DSP-SLAM's rotation residual `sqrt(k4) (1 - y_o . g)` and its derivative with respect
    /// to the rotation increment `dw` of `T_object_world`: with `v = R_ow g`,
    /// `y_o . g = e_y . v` and `d(e_y . Exp(dw) v) = dw . (v x e_y)`.
    fn rotation_residual(&self) -> (f64, [f64; 3]) {
        let r = &self.pose.rotation;
        let g = self.down;
        let v = [
            r[0][0] * g[0] + r[0][1] * g[1] + r[0][2] * g[2],
            r[1][0] * g[0] + r[1][1] * g[1] + r[1][2] * g[2],
            r[2][0] * g[0] + r[2][1] * g[1] + r[2][2] * g[2],
        ];
        let k = self.opts.rotation.sqrt();
        // v x e_y = (-v_z, 0, v_x).
        (k * (1.0 - v[1]), [k * v[2], 0.0, -k * v[0]])
    }

    /// Ray geometry, sample evaluation (per the sampling mode) and rendering.
    fn evaluate_rays(&mut self, model: &ShapeModel) {
        let ns = self.n_samples;
        let pose = self.pose;
        let sr = pose.scale;
        let rot = pose.rotation;
        self.s_slots.fill(f64::NAN);
        // Per ray: origin and direction in the normalised frame, sample range in the sphere.
        for (r, ray) in self.rays.iter().enumerate() {
            let vs = &self.views[ray.view as usize];
            let qo = pose.apply(ray.origin);
            let mut qd = [0.0; 3];
            for i in 0..3 {
                qd[i] =
                    sr * (rot[i][0] * ray.dir[0] + rot[i][1] * ray.dir[1] + rot[i][2] * ray.dir[2]);
            }
            self.q_origin[r] = qo;
            self.q_dir[r] = qd;
            // |qo + d qd|^2 < 1: a d^2 + 2 b d + c < 0.
            let a = qd[0] * qd[0] + qd[1] * qd[1] + qd[2] * qd[2];
            let b = qo[0] * qd[0] + qo[1] * qd[1] + qo[2] * qd[2];
            let c = qo[0] * qo[0] + qo[1] * qo[1] + qo[2] * qo[2] - 1.0;
            let disc = b * b - a * c;
            self.range[r] = if disc <= 0.0 || a <= 0.0 {
                (0, 0)
            } else {
                let sq = disc.sqrt();
                let (t0, t1) = ((-b - sq) / a, (-b + sq) / a);
                let i0 = ((t0 - vs.d_min) / vs.d_step).ceil().max(0.0);
                let i1 = ((t1 - vs.d_min) / vs.d_step).floor().min(ns as f64 - 1.0);
                if i1 < i0 {
                    (0, 0)
                } else {
                    (i0 as u32, i1 as u32 + 1)
                }
            };
        }
        match self.opts.sampling {
            Sampling::All | Sampling::Band => {
                self.q_batch.clear();
                self.slot_batch.clear();
                for r in 0..self.rays.len() {
                    let (i0, i1) = self.range[r];
                    for i in i0..i1 {
                        self.push_slot(r, i as usize);
                    }
                }
                self.flush_slots(model);
            }
            Sampling::Coarse { stride } => {
                let k = stride.max(1);
                self.coarse_march(model, k);
                // Refinement: per ray, intervals between coarse samples up to the first
                // occupied one.
                let sigma = self.opts.sigma;
                self.q_batch.clear();
                self.slot_batch.clear();
                for r in 0..self.rays.len() {
                    let (i0, i1) = self.range[r];
                    if i1 <= i0 {
                        continue;
                    }
                    let vs = &self.views[self.rays[r].view as usize];
                    let qd = self.q_dir[r];
                    let dq = vs.d_step * (qd[0] * qd[0] + qd[1] * qd[1] + qd[2] * qd[2]).sqrt();
                    let tau = sigma + self.opts.lipschitz * k as f64 * dq / 2.0;
                    let base = r * ns;
                    let (i0, i1) = (i0 as usize, i1 as usize);
                    let mut a = i0;
                    if self.s_slots[base + a] <= -sigma {
                        continue;
                    }
                    loop {
                        let b = if a + k < i1 { a + k } else { i1 - 1 };
                        if b <= a {
                            break;
                        }
                        let (sa, sb) = (self.s_slots[base + a], self.s_slots[base + b]);
                        let near = sa.abs().min(sb.abs()) < tau || (sa > 0.0) != (sb > 0.0);
                        if near {
                            for i in a + 1..b {
                                self.push_slot(r, i);
                            }
                        }
                        if sb <= -sigma {
                            break;
                        }
                        a = b;
                    }
                }
                self.flush_slots(model);
            }
        }
        // Rendering.
        let sigma = self.opts.sigma;
        for r in 0..self.rays.len() {
            let vs = self.views[self.rays[r].view as usize];
            let base = r * ns;
            for i in 0..ns {
                let s = self.s_slots[base + i];
                let (e, de) = if s.is_nan() {
                    (1.0, 0.0)
                } else {
                    empty_probability(s, sigma)
                };
                self.e_tmp[i] = e;
                self.de_tmp[i] = de;
                self.d_tmp[i] = vs.d_min + i as f64 * vs.d_step;
            }
            let (esc, dep) = render_ray(
                &self.e_tmp,
                &self.d_tmp,
                vs.d_far,
                &mut self.ge_tmp,
                &mut self.gd_tmp,
            );
            self.escape[r] = esc;
            self.depth[r] = dep;
            for i in 0..ns {
                self.g_escape[base + i] = self.ge_tmp[i] * self.de_tmp[i];
                self.g_depth[base + i] = self.gd_tmp[i] * self.de_tmp[i];
            }
        }
    }

    /// The coarse pass of [`Sampling::Coarse`]: the coarse samples `i0, i0 + k, ...` and the
    /// last sample `i1 - 1` of every ray, evaluated front to back in waves of
    /// [`MARCH_WAVE`] coarse samples per ray over all rays at once (one decoder batch per
    /// wave). A ray leaves the march after the wave holding its first coarse sample with
    /// `s < -sigma`: that sample is occupied (`e = 0`), so nothing behind it changes the
    /// ray's escape probability, its rendered depth or any derivative, and the refinement
    /// stops at it (or before it) too. The samples behind it stay unevaluated (empty), which
    /// gives exactly the values of evaluating every coarse sample.
    fn coarse_march(&mut self, model: &ShapeModel, k: usize) {
        let ns = self.n_samples;
        let sigma = self.opts.sigma;
        // Per ray: the number of coarse samples already evaluated; rays still marching.
        self.march.clear();
        for r in 0..self.rays.len() {
            let (i0, i1) = self.range[r];
            if i1 > i0 {
                self.march.push((r as u32, 0));
            }
        }
        while !self.march.is_empty() {
            self.q_batch.clear();
            self.slot_batch.clear();
            for m in 0..self.march.len() {
                let (r, j) = self.march[m];
                let r = r as usize;
                let (i0, i1) = (self.range[r].0 as usize, self.range[r].1 as usize);
                let n_coarse = (i1 - 1 - i0).div_ceil(k) + 1;
                for jj in j as usize..(j as usize + MARCH_WAVE).min(n_coarse) {
                    self.push_slot(r, (i0 + jj * k).min(i1 - 1));
                }
            }
            self.flush_slots(model);
            // Advance every ray over its wave; drop the finished ones (order kept).
            let mut keep = 0;
            for m in 0..self.march.len() {
                let (r, j) = self.march[m];
                let ru = r as usize;
                let (i0, i1) = (self.range[ru].0 as usize, self.range[ru].1 as usize);
                let n_coarse = (i1 - 1 - i0).div_ceil(k) + 1;
                let end = (j as usize + MARCH_WAVE).min(n_coarse);
                let base = ru * ns;
                let occupied = self.march_stops
                    && (j as usize..end)
                        .any(|jj| self.s_slots[base + (i0 + jj * k).min(i1 - 1)] < -sigma);
                if !occupied && end < n_coarse {
                    self.march[keep] = (r, end as u32);
                    keep += 1;
                }
            }
            self.march.truncate(keep);
        }
    }

    #[inline]
    fn slot_point(&self, r: usize, i: usize) -> [f64; 3] {
        let vs = &self.views[self.rays[r].view as usize];
        let d = vs.d_min + i as f64 * vs.d_step;
        let (qo, qd) = (self.q_origin[r], self.q_dir[r]);
        [qo[0] + d * qd[0], qo[1] + d * qd[1], qo[2] + d * qd[2]]
    }

    #[inline]
    fn push_slot(&mut self, r: usize, i: usize) {
        let q = self.slot_point(r, i);
        self.q_batch.push(q);
        self.slot_batch.push((r * self.n_samples + i) as u32);
    }

    /// Evaluates the pushed samples into `s_slots`: in f32 for [`Sampling::Coarse`] (its
    /// samples only decide emptiness and the band; the Jacobian rows are f64).
    fn flush_slots(&mut self, model: &ShapeModel) {
        let n = self.q_batch.len();
        let f32 = matches!(self.opts.sampling, Sampling::Coarse { .. });
        self.run_decoder_in(model, n, false, f32);
        for k in 0..n {
            self.s_slots[self.slot_batch[k] as usize] = self.s_batch[k];
        }
    }

    /// Gradient and GN Hessian (halved) at the point of the last [`Objective::evaluate`],
    /// into `lin` (`lin.np` must be [`Objective::n_params`]); without `hessian` only the
    /// cost and the gradient (the Hessian is left as it was).
    pub fn linearise(&mut self, model: &ShapeModel, lin: &mut Linearisation, hessian: bool) {
        let d = self.d;
        let np = self.np;
        let pose_on = self.opts.optimise_pose;
        self.gz.fill(0.0);
        self.hz.fill(0.0);
        // Jacobian rows: the points, then the band samples ray by ray.
        self.q_batch.clear();
        self.slot_batch.clear();
        let n_pts = if self.opts.surface.on() {
            self.points.len()
        } else {
            0
        };
        for k in 0..n_pts {
            let q = self.pose.apply(self.points[k]);
            self.q_batch.push(q);
        }
        let all = self.opts.sampling == Sampling::All;
        let ns = self.n_samples;
        for r in 0..self.rays.len() {
            if self.w_mask[r] == 0.0 && self.w_depth[r] == 0.0 {
                continue;
            }
            for i in 0..ns {
                let slot = r * ns + i;
                let s = self.s_slots[slot];
                if s.is_nan() {
                    continue;
                }
                let needed = self.g_escape[slot] != 0.0 || self.g_depth[slot] != 0.0;
                if needed || all {
                    let q = self.slot_point(r, i);
                    self.q_batch.push(q);
                    self.slot_batch.push(slot as u32);
                }
            }
        }
        let n_rows = self.q_batch.len();
        self.run_decoder(model, n_rows, true);
        // Surface rows.
        if n_pts > 0 {
            let k = self.opts.surface.kernel;
            let w = self.opts.surface.weight / n_pts as f64;
            for p in 0..n_pts {
                let s = self.s_batch[p];
                let (_, irls) = k.eval(s);
                self.jacobian_row(p);
                let (row, gz, hz) = (&self.row, &mut self.gz, &mut self.hz);
                accumulate(gz, hz, row, np, w * irls, s, hessian);
            }
        }
        // Ray rows.
        let (km, kd) = (self.opts.mask.kernel, self.opts.depth.kernel);
        let mut cursor = n_pts;
        let mut r_prev = usize::MAX;
        let nb = self.slot_batch.len();
        let mut b = 0;
        while b < nb {
            let r = self.slot_batch[b] as usize / ns;
            debug_assert!(r != r_prev);
            r_prev = r;
            self.row_m.fill(0.0);
            self.row_d.fill(0.0);
            while b < nb && self.slot_batch[b] as usize / ns == r {
                let slot = self.slot_batch[b] as usize;
                self.jacobian_row(cursor);
                let (ge, gd) = (self.g_escape[slot], self.g_depth[slot]);
                for a in 0..np {
                    self.row_m[a] += ge * self.row[a];
                    self.row_d[a] += gd * self.row[a];
                }
                cursor += 1;
                b += 1;
            }
            let ray = &self.rays[r];
            if self.w_mask[r] > 0.0 {
                let c = mask_cost(ray, self.escape[r]);
                if c > 1e-12 {
                    // r = sqrt(c): dr = dc / (2 sqrt c); dc = +-d escape.
                    let rc = c.sqrt();
                    let f = if ray.outside_mask == Some(true) {
                        -0.5 / rc
                    } else {
                        0.5 / rc
                    };
                    for a in 0..np {
                        self.row_m[a] *= f;
                    }
                    let (_, irls) = km.eval(rc);
                    accumulate(
                        &mut self.gz,
                        &mut self.hz,
                        &self.row_m,
                        np,
                        self.w_mask[r] * irls,
                        rc,
                        hessian,
                    );
                }
            }
            if self.w_depth[r] > 0.0 {
                let res = self.depth[r] - self.target[r];
                let (_, irls) = kd.eval(res);
                accumulate(
                    &mut self.gz,
                    &mut self.hz,
                    &self.row_d,
                    np,
                    self.w_depth[r] * irls,
                    res,
                    hessian,
                );
            }
        }
        // Rotation prior.
        if self.opts.rotation > 0.0 && pose_on {
            let (res, jw) = self.rotation_residual();
            self.row.fill(0.0);
            self.row[d + 3..d + 6].copy_from_slice(&jw);
            accumulate(&mut self.gz, &mut self.hz, &self.row, np, 1.0, res, hessian);
        }
        for a in 0..np {
            for c in 0..a {
                self.hz[a * np + c] = self.hz[c * np + a];
            }
        }
        // Map the code block through dz/dlatent: g_l = J^T g_z, H_ll = J^T H_zz J,
        // H_lp = J^T H_zp.
        let lam = self.prior_lambda(model);
        let jzl = &mut self.jzl;
        match &model.flow {
            Some(f) => {
                let j = f.jacobian_from_log_dydx(&self.flow_ld);
                for i in 0..d {
                    jzl[i * d..(i + 1) * d].copy_from_slice(&j[i]);
                }
            }
            None => {
                jzl.fill(0.0);
                for i in 0..d {
                    jzl[i * d + i] = 1.0;
                }
            }
        }
        lin.cost = self.costs.total();
        let (g, h) = (&mut lin.grad, &mut lin.hess);
        for a in 0..d {
            let mut s = 0.0;
            for i in 0..d {
                s += jzl[i * d + a] * self.gz[i];
            }
            g[a] = s + lam * self.latent[a];
        }
        g[d..np].copy_from_slice(&self.gz[d..np]);
        if !hessian {
            return;
        }
        if model.flow.is_none() {
            // dz/dz = I.
            for a in 0..d {
                h[a * np..a * np + np].copy_from_slice(&self.hz[a * np..a * np + np]);
                h[a * np + a] += lam;
                for p in d..np {
                    h[p * np + a] = self.hz[a * np + p];
                }
            }
        } else {
            // T = H_zz J, then J^T T.
            let t = &mut self.tmat;
            for i in 0..d {
                for b2 in 0..d {
                    let mut s = 0.0;
                    for m in 0..d {
                        s += self.hz[i * np + m] * jzl[m * d + b2];
                    }
                    t[i * d + b2] = s;
                }
            }
            for a in 0..d {
                for b2 in 0..d {
                    let mut s = 0.0;
                    for i in 0..d {
                        s += jzl[i * d + a] * t[i * d + b2];
                    }
                    h[a * np + b2] = s;
                }
                h[a * np + a] += lam;
                for p in d..np {
                    let mut s = 0.0;
                    for i in 0..d {
                        s += jzl[i * d + a] * self.hz[i * np + p];
                    }
                    h[a * np + p] = s;
                    h[p * np + a] = s;
                }
            }
        }
        for p in d..np {
            for q in d..np {
                h[p * np + q] = self.hz[p * np + q];
            }
        }
    }

    /// `row = [ds/dz, ds/d delta]` of Jacobian row `k` of the last decoder pass.
    #[inline]
    fn jacobian_row(&mut self, k: usize) {
        let d = self.d;
        self.row[..d].copy_from_slice(&self.jz[k * d..(k + 1) * d]);
        if self.opts.optimise_pose {
            let g = self.jx[k];
            let x = self.q_batch[k];
            self.row[d..d + 3].copy_from_slice(&g);
            self.row[d + 3] = x[1] * g[2] - x[2] * g[1];
            self.row[d + 4] = x[2] * g[0] - x[0] * g[2];
            self.row[d + 5] = x[0] * g[1] - x[1] * g[0];
            self.row[d + 6] = x[0] * g[0] + x[1] * g[1] + x[2] * g[2];
        }
    }
}

/// The paper's per-ray mask cost from the escape probability.
#[inline]
fn mask_cost(ray: &Ray, escape: f64) -> f64 {
    if ray.outside_mask == Some(true) {
        (1.0 - escape).max(0.0)
    } else {
        escape
    }
}

/// `g += w r j`, and with `hessian` `H += w j j^T` (upper triangle).
#[inline]
fn accumulate(g: &mut [f64], h: &mut [f64], j: &[f64], np: usize, w: f64, r: f64, hessian: bool) {
    let wr = w * r;
    for a in 0..np {
        g[a] += wr * j[a];
        let wa = w * j[a];
        if !hessian {
            continue;
        }
        if wa == 0.0 {
            continue;
        }
        let hrow = &mut h[a * np..(a + 1) * np];
        for b in a..np {
            hrow[b] += wa * j[b];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each kernel's IRLS weight is `rho'(r) / (2 r)` (central differences of `rho`), so a
    /// Gauss-Newton step with it minimises `sum rho(r)`; Cauchy's influence `rho'` falls
    /// beyond its scale and Huber's stays at `2 d`.
    #[test]
    fn kernel_weights_are_the_derivative_of_rho() {
        for k in [Kernel::Squared, Kernel::Huber(0.02), Kernel::Cauchy(0.02)] {
            for r in [-0.3f64, -0.05, -0.021, -0.004, 0.001, 0.019, 0.03, 0.2, 1.5] {
                let h = 1e-6 * (1.0 + r.abs());
                let d = (k.eval(r + h).0 - k.eval(r - h).0) / (2.0 * h);
                let (rho, w) = k.eval(r);
                assert!(rho >= 0.0 && w > 0.0 && w <= 1.0, "{k:?} at {r}");
                assert!(
                    (d - 2.0 * w * r).abs() <= 1e-6 * d.abs().max(1e-3),
                    "{k:?} at {r}: rho' {d} against 2 w r {}",
                    2.0 * w * r
                );
            }
        }
        let influence = |k: Kernel, r: f64| 2.0 * k.eval(r).1 * r;
        assert!(influence(Kernel::Cauchy(0.02), 0.2) < 0.2 * influence(Kernel::Cauchy(0.02), 0.02));
        assert!((influence(Kernel::Huber(0.02), 0.2) - 0.04).abs() < 1e-12);
    }

    /// The front-to-back march of the coarse pass (rays stop at their first occupied coarse
    /// sample) gives bit for bit the rendering, the cost and the linearisation of evaluating
    /// every coarse sample, with fewer decoder rows.
    #[test]
    fn coarse_march_stops_without_changing_anything() {
        let model = ShapeModel::load(&ShapeModel::default_nf_path()).expect("shipped NF weights");
        let z = &model.codes[3];
        let w = model
            .flow
            .as_ref()
            .expect("NF")
            .inverse(z.as_slice().try_into().expect("16-d"));
        // Object 12 m in front of the camera, scale 2.6 m, yawed; a grid of rays over it.
        let pose = Similarity::identity()
            .retract(&[0.0, 0.0, 0.0, 0.05, 0.6, -0.03, 2.6f64.ln()])
            .retract(&[1.0, 0.9, 12.0, 0.0, 0.0, 0.0, 0.0])
            .inverse();
        let c = pose.inverse().translation;
        let (fx, cx, cy) = (718.856, 607.19, 185.22);
        let (u0, v0, rad) = (
            fx * c[0] / c[2] + cx,
            fx * c[1] / c[2] + cy,
            fx * 2.6 / c[2],
        );
        let mut rays = Vec::new();
        for j in 0..16 {
            for i in 0..24 {
                let u = u0 - 0.9 * rad + 1.8 * rad * i as f64 / 23.0;
                let v = v0 - 0.6 * rad + 1.2 * rad * j as f64 / 15.0;
                let depth_ray = (i + j) % 4 == 0;
                rays.push(Ray {
                    view: 0,
                    origin: [0.0; 3],
                    dir: [(u - cx) / fx, (v - cy) / fx, 1.0],
                    pixel: [u, v],
                    outside_mask: (!depth_ray).then_some((i * 7 + j * 3) % 5 < 2),
                    depth: depth_ray.then_some(c[2]),
                });
            }
        }
        let vs = ViewSampling {
            d_min: c[2] - 2.6,
            d_step: 5.2 / 49.0,
            d_far: 1.1 * (c[2] + 2.6),
        };
        let term = |weight| Term {
            weight,
            kernel: Kernel::Squared,
        };
        let opts = ObjectiveOptions {
            surface: Term::OFF,
            mask: term(0.5),
            depth: term(0.3),
            prior: 1e-3,
            prior_raw: false,
            rotation: 0.0,
            sigma: 0.03,
            sampling: Sampling::Coarse { stride: 2 },
            lipschitz: 1.0,
            optimise_pose: true,
        };
        let run = |stops: bool| {
            let mut obj = Objective::new(&model, opts);
            obj.march_stops = stops;
            obj.set_data(&[], &rays, &[vs], 50, [0.0, 1.0, 0.0]);
            let e = obj.evaluate(&model, &w, &pose);
            let mut lin = Linearisation::zeros(obj.n_params());
            obj.linearise(&model, &mut lin, true);
            (e, lin, obj)
        };
        let (e_stop, lin_stop, stop) = run(true);
        let (e_all, lin_all, all) = run(false);
        assert_eq!(e_stop.to_bits(), e_all.to_bits());
        assert_eq!(lin_stop, lin_all);
        assert_eq!(stop.escape, all.escape);
        assert_eq!(stop.depth, all.depth);
        assert_eq!(stop.g_escape, all.g_escape);
        assert_eq!(stop.g_depth, all.g_depth);
        // Some rays hit the object (escape 0) and the march saved their samples behind it.
        assert!(stop.escape.iter().filter(|&&e| e == 0.0).count() > 50);
        let (rows_stop, rows_all) = (stop.work().0, all.work().0);
        assert!(
            (rows_stop as f64) < 0.9 * rows_all as f64,
            "{rows_stop} vs {rows_all}"
        );
    }
}
