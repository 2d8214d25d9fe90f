//! Fitting one object from a SLAM map: [`fit_object`] (the ARCHITECTURE contract "Objects:
//! agreed interfaces", library boundary of `shared/shape`).
//!
//! Input ([`ObjectProblem`]): the object's map points (world frame), optional lidar points,
//! the Q keyframes observing it ([`View`]: camera pose, calibration, 2D box, instance mask,
//! sparse measured depths), the initial `T_world_object` and an optional warm-start latent.
//! Output ([`ObjectFit`]): latent w, code z, the fitted `T_world_object`, the 7x7 pose
//! information, per-term costs, status and the views that were skipped with the reason.
//!
//! **Frames.** `T_world_object` is a Sim3 `(R, t, s)` with `x_world = s R q + t`, q in the
//! normalised (decoder) frame: object frame x forward, y down, z left, origin at the box
//! centre, `s = 1.05 |half extents|` metres per unit, so the shape lies in the unit sphere.
//! Pose increments are `delta = (dt, dw, ds)` on the left in the world frame:
//! `T <- (e^ds Exp(dw), dt) * T`; [`ObjectFit::information`] is in that tangent.
//!
//! **Configurations** ([`Config`], by name): `nf` (NF-SLAM: every term), `nf-mask` (NF-SLAM*:
//! mask term and prior), `dsp` (DSP-SLAM: SDF term on lidar points, rendering term, prior),
//! `dsp-stereo` (DSP-SLAM*: the same on stereo points), `surface` (the surface term and the
//! prior only). This first version runs the surface term L_surf, the prior and the 7-DoF pose
//! for every configuration (Levenberg-Marquardt Gauss-Newton, [`crate::fit::Fitter`]); the
//! mask and depth terms follow.
//!
//! Bad input never panics: a view that cannot contribute (empty mask, box outside the image,
//! box behind the camera, non-finite values) is skipped and listed with its reason in
//! [`ObjectFit::skipped_views`]; input without any usable data (all points NaN, no usable
//! view, a non-finite pose) is an [`InvalidInput`] error naming what is wrong.

use crate::decoder::CODE_DIM;
use crate::fit::{FitOptions, Fitter};
use crate::model::{ModelKind, ShapeModel};
use crate::pose::Similarity;

/// Pinhole intrinsics of the left camera (pixels; pixel centres at integer coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Focal length x.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// Image width (pixels).
    pub width: u32,
    /// Image height (pixels).
    pub height: u32,
}

/// A 2D box in left-image pixels, inclusive integer pixel coordinates as in Detections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box2 {
    /// Left column.
    pub x_min: f64,
    /// Top row.
    pub y_min: f64,
    /// Right column (inclusive).
    pub x_max: f64,
    /// Bottom row (inclusive).
    pub y_max: f64,
}

/// A binary instance mask over a pixel window of the image (usually the box): pixel
/// `(x0 + i, y0 + j)` is inside when `data[j * width + i] != 0`; pixels outside the window
/// are outside the mask.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    /// Window left column.
    pub x0: u32,
    /// Window top row.
    pub y0: u32,
    /// Window width.
    pub width: u32,
    /// Window height.
    pub height: u32,
    /// Row-major window pixels, non-zero = inside.
    pub data: Vec<u8>,
}

impl Mask {
    /// A mask over the window `(x0, y0, width, height)` from a per-pixel predicate on image
    /// coordinates (e.g. an RLE mask's `contains`).
    pub fn from_fn(
        x0: u32,
        y0: u32,
        width: u32,
        height: u32,
        mut inside: impl FnMut(u32, u32) -> bool,
    ) -> Mask {
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for j in 0..height {
            for i in 0..width {
                data.push(inside(x0 + i, y0 + j) as u8);
            }
        }
        Mask {
            x0,
            y0,
            width,
            height,
            data,
        }
    }

    /// Whether image pixel `(x, y)` is inside the mask.
    pub fn contains(&self, x: i64, y: i64) -> bool {
        let (i, j) = (x - self.x0 as i64, y - self.y0 as i64);
        if i < 0 || j < 0 || i >= self.width as i64 || j >= self.height as i64 {
            return false;
        }
        self.data
            .get(j as usize * self.width as usize + i as usize)
            .is_some_and(|&v| v != 0)
    }

    /// Number of pixels inside.
    pub fn area(&self) -> usize {
        self.data.iter().filter(|&&v| v != 0).count()
    }
}

/// A measured depth at a left-image pixel (stereo depth of a keypoint of the object).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthSample {
    /// Column (pixels).
    pub u: f64,
    /// Row (pixels).
    pub v: f64,
    /// Depth z along the camera axis (metres).
    pub depth: f64,
}

/// One keyframe observing the object.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Frame id (for the skip reasons).
    pub frame_id: u64,
    /// `T_world_camera` (scale 1).
    pub t_world_camera: Similarity,
    /// Left-camera intrinsics.
    pub camera: Camera,
    /// The object's 2D box.
    pub bbox: Box2,
    /// The instance mask (None: no mask; the mask term then skips this view).
    pub mask: Option<Mask>,
    /// Measured depths of the object's keypoints in this view.
    pub depths: Vec<DepthSample>,
}

/// Everything one fit needs.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ObjectProblem {
    /// The object's map points (world frame, metres), fused from the Q frames.
    pub points: Vec<[f64; 3]>,
    /// Lidar points of the object (world frame), for the `dsp` configuration; empty = none.
    pub lidar_points: Vec<[f64; 3]>,
    /// The keyframes observing the object.
    pub views: Vec<View>,
    /// Initial `T_world_object` (normalised-frame convention, see the module docs).
    pub t_world_object: Similarity,
    /// Warm-start latent (w for NF models, z for DeepSDF), of the model's code dimension;
    /// None = the zero latent.
    pub init_latent: Option<Vec<f64>>,
    /// Seed of the ray sampling.
    pub seed: u64,
}

/// A fitting configuration, selectable by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Config {
    /// `nf`: NF-SLAM, every term (surface, mask, depth, prior).
    Nf,
    /// `nf-mask`: NF-SLAM*, the mask term and the prior.
    NfMask,
    /// `dsp`: DSP-SLAM, SDF term on lidar points, rendering term, code prior.
    Dsp,
    /// `dsp-stereo`: DSP-SLAM*, the same with stereo points.
    DspStereo,
    /// `surface`: the surface term and the prior only.
    Surface,
}

impl Config {
    /// Every configuration.
    pub const ALL: [Config; 5] = [
        Config::Nf,
        Config::NfMask,
        Config::Dsp,
        Config::DspStereo,
        Config::Surface,
    ];

    /// The name (`nf`, `nf-mask`, `dsp`, `dsp-stereo`, `surface`).
    pub fn name(self) -> &'static str {
        match self {
            Config::Nf => "nf",
            Config::NfMask => "nf-mask",
            Config::Dsp => "dsp",
            Config::DspStereo => "dsp-stereo",
            Config::Surface => "surface",
        }
    }

    /// The configuration of a name.
    pub fn from_name(name: &str) -> Option<Config> {
        Config::ALL.into_iter().find(|c| c.name() == name)
    }

    /// The kind of model the configuration is meant for (NF for `nf*` and `surface`, DeepSDF
    /// for `dsp*`).
    pub fn model_kind(self) -> ModelKind {
        match self {
            Config::Dsp | Config::DspStereo => ModelKind::Deepsdf,
            _ => ModelKind::Nf,
        }
    }

    /// Whether the surface / SDF term reads the lidar points instead of the map points.
    pub fn uses_lidar(self) -> bool {
        self == Config::Dsp
    }
}

impl std::str::FromStr for Config {
    type Err = String;
    fn from_str(s: &str) -> Result<Config, String> {
        Config::from_name(s).ok_or_else(|| {
            format!(
                "unknown shape configuration {s:?} (expected one of {})",
                Config::ALL.map(|c| c.name()).join(", ")
            )
        })
    }
}

impl std::fmt::Display for Config {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Options of [`fit_object`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectFitOptions {
    /// Which terms run.
    pub config: Config,
    /// Maximum Gauss-Newton objective evaluations.
    pub max_iterations: usize,
    /// Huber threshold of the surface term (normalised SDF units; None: squares).
    pub surface_huber: Option<f64>,
    /// Weight of the latent prior (lambda_4); with `map_prior`, the weight of the first phase.
    pub prior_weight: f64,
    /// MAP prior weight (see [`FitOptions::map_prior`]).
    pub map_prior: bool,
    /// Relative decrease below which Gauss-Newton stops.
    pub tolerance: f64,
}

impl ObjectFitOptions {
    /// The defaults of a configuration.
    pub fn for_config(config: Config) -> ObjectFitOptions {
        ObjectFitOptions {
            config,
            max_iterations: 20,
            surface_huber: Some(0.02),
            prior_weight: 1e-6,
            map_prior: true,
            tolerance: FitOptions::default().tolerance,
        }
    }
}

impl Default for ObjectFitOptions {
    fn default() -> Self {
        ObjectFitOptions::for_config(Config::Nf)
    }
}

/// How a fit ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitStatus {
    /// Stopped by the convergence test.
    Converged,
    /// Stopped at `max_iterations`.
    MaxIterations,
    /// The objective became non-finite or the step could not decrease it from the start.
    Diverged,
    /// Numerical failure (no usable linearisation).
    Failed,
}

/// A view that did not contribute, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedView {
    /// The view's frame id.
    pub frame_id: u64,
    /// Index in [`ObjectProblem::views`].
    pub index: usize,
    /// Why (e.g. "empty mask", "box behind the camera").
    pub reason: String,
}

/// The terms of the objective at the final point (each already weighted; they sum to
/// [`ObjectFit::final_cost`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TermCosts {
    /// lambda_1 L_surf.
    pub surface: f64,
    /// lambda_2 L_mask (averaged over the views).
    pub mask: f64,
    /// lambda_3 L_depth (averaged over the views).
    pub depth: f64,
    /// lambda_4 ||w||^2 (NF) or lambda_4 ||z||^2 / sigma^2 (DeepSDF).
    pub prior: f64,
}

/// Result of [`fit_object`].
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectFit {
    /// The configuration that ran.
    pub config: Config,
    /// Latent w (NF) or z (DeepSDF).
    pub latent: Vec<f64>,
    /// Code z = G_phi(w) (equal to the latent for DeepSDF).
    pub code: Vec<f64>,
    /// Fitted `T_world_object`.
    pub t_world_object: Similarity,
    /// 7x7 Gauss-Newton information of the pose (row-major, tangent `(dt, dw, ds)` on the left
    /// in the world frame): the GN Hessian of the objective with the code marginalised out
    /// (Schur complement).
    pub information: [[f64; 7]; 7],
    /// Weighted terms at the final point.
    pub costs: TermCosts,
    /// Objective at the start.
    pub initial_cost: f64,
    /// Objective at the end.
    pub final_cost: f64,
    /// Objective evaluations.
    pub iterations: usize,
    /// How it ended.
    pub status: FitStatus,
    /// Views that did not contribute.
    pub skipped_views: Vec<SkippedView>,
    /// Input points dropped because a coordinate was not finite.
    pub dropped_points: usize,
}

/// Input that cannot be fitted at all.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid shape-fit input: {what}")]
pub struct InvalidInput {
    /// What is wrong.
    pub what: String,
}

fn invalid(what: impl Into<String>) -> InvalidInput {
    InvalidInput { what: what.into() }
}

/// Why a view cannot contribute, or None when it can (its geometry and data are checked
/// against the object's initial pose).
pub fn view_skip_reason(view: &View, t_world_object: &Similarity) -> Option<String> {
    let c = &view.camera;
    let cam_ok = [c.fx, c.fy, c.cx, c.cy].iter().all(|v| v.is_finite())
        && c.fx > 0.0
        && c.fy > 0.0
        && c.width > 0
        && c.height > 0;
    if !cam_ok {
        return Some(format!(
            "bad calibration (fx {}, fy {}, {}x{})",
            c.fx, c.fy, c.width, c.height
        ));
    }
    let tw = &view.t_world_camera;
    if !tw.is_valid() || (tw.scale - 1.0).abs() > 1e-6 {
        return Some("T_world_camera is not a finite rigid transform".into());
    }
    let b = &view.bbox;
    if ![b.x_min, b.y_min, b.x_max, b.y_max]
        .iter()
        .all(|v| v.is_finite())
        || b.x_max < b.x_min
        || b.y_max < b.y_min
    {
        return Some(format!(
            "bad box ({}, {}, {}, {})",
            b.x_min, b.y_min, b.x_max, b.y_max
        ));
    }
    if b.x_max < 0.0
        || b.y_max < 0.0
        || b.x_min > c.width as f64 - 1.0
        || b.y_min > c.height as f64 - 1.0
    {
        return Some(format!(
            "box ({:.0}, {:.0}, {:.0}, {:.0}) outside the {}x{} image",
            b.x_min, b.y_min, b.x_max, b.y_max, c.width, c.height
        ));
    }
    // The object's centre in the camera: behind (or at) the camera, no ray meets it.
    let centre = view
        .t_world_camera
        .inverse()
        .apply(t_world_object.translation);
    if centre[2] <= t_world_object.scale * 0.1 {
        return Some(format!(
            "box behind the camera (object centre at depth {:.2} m)",
            centre[2]
        ));
    }
    if let Some(m) = &view.mask {
        if m.data.len() != m.width as usize * m.height as usize {
            return Some(format!(
                "mask has {} pixels for a {}x{} window",
                m.data.len(),
                m.width,
                m.height
            ));
        }
        if m.area() == 0 {
            return Some("empty mask".into());
        }
    }
    None
}

/// Preallocated state for fitting objects with one model (reuse it across jobs: the fits
/// then allocate only for their result and when a job is larger than any before).
#[derive(Debug, Clone)]
pub struct ObjectFitter {
    fitter: Fitter,
    points: Vec<[f64; 3]>,
}

impl ObjectFitter {
    /// State for `model`, sized for `points` points (grows on demand).
    pub fn new(model: &ShapeModel, points: usize) -> ObjectFitter {
        ObjectFitter {
            fitter: Fitter::new(model, points.max(1)),
            points: Vec::with_capacity(points),
        }
    }

    /// Fits one object (see [`fit_object`]).
    pub fn fit(
        &mut self,
        model: &ShapeModel,
        problem: &ObjectProblem,
        opts: &ObjectFitOptions,
    ) -> Result<ObjectFit, InvalidInput> {
        let t0 = &problem.t_world_object;
        if !t0.is_valid() {
            return Err(invalid(
                "T_world_object is not finite or its scale is not positive",
            ));
        }
        if model.config.code_dim != CODE_DIM {
            return Err(invalid(format!(
                "model code dimension {} unsupported",
                model.config.code_dim
            )));
        }
        let mut latent = [0.0; CODE_DIM];
        if let Some(w) = &problem.init_latent {
            if w.len() != CODE_DIM {
                return Err(invalid(format!(
                    "warm-start latent has {} values, the model's code has {CODE_DIM}",
                    w.len()
                )));
            }
            if w.iter().any(|v| !v.is_finite()) {
                return Err(invalid("warm-start latent is not finite"));
            }
            latent.copy_from_slice(w);
        }
        let source = if opts.config.uses_lidar() {
            &problem.lidar_points
        } else {
            &problem.points
        };
        if opts.config.uses_lidar() && source.is_empty() {
            return Err(invalid("configuration dsp needs lidar points (none given)"));
        }
        self.points.clear();
        self.points.extend(
            source
                .iter()
                .filter(|p| p.iter().all(|v| v.is_finite()))
                .copied(),
        );
        let dropped_points = source.len() - self.points.len();
        let skipped_views: Vec<SkippedView> = problem
            .views
            .iter()
            .enumerate()
            .filter_map(|(index, v)| {
                view_skip_reason(v, t0).map(|reason| SkippedView {
                    frame_id: v.frame_id,
                    index,
                    reason,
                })
            })
            .collect();
        if self.points.is_empty() {
            return Err(invalid(format!(
                "no finite {} (of {}): the surface term has no data",
                if opts.config.uses_lidar() {
                    "lidar points"
                } else {
                    "points"
                },
                source.len()
            )));
        }
        if self.fitter.capacity() < self.points.len() {
            self.fitter = Fitter::new(model, self.points.len());
        }
        // The fitter's pose maps input points into the normalised frame: T_object_world.
        let fopts = FitOptions {
            optimise_pose: true,
            max_iterations: opts.max_iterations,
            prior_weight: opts.prior_weight,
            huber: opts.surface_huber,
            tolerance: opts.tolerance,
            map_prior: opts.map_prior,
            ..FitOptions::default()
        };
        let r = self
            .fitter
            .fit_gn(model, &self.points, &latent, &t0.inverse(), &fopts);
        let t_world_object = r.pose.inverse();
        let lin = self
            .fitter
            .linearise(model, &self.points, &r.latent, &r.pose, &fopts, true);
        let information = world_information(&lin.hess, &t_world_object);
        let prior_scale = match model.flow {
            Some(_) => 1.0,
            None => 1.0 / (model.config.code_sigma * model.config.code_sigma),
        };
        let prior = r.latent.iter().map(|v| v * v).sum::<f64>() * opts.prior_weight * prior_scale;
        let finite = r.cost.is_finite() && t_world_object.is_valid();
        let status = if !finite {
            FitStatus::Diverged
        } else if r.iterations >= opts.max_iterations {
            FitStatus::MaxIterations
        } else {
            FitStatus::Converged
        };
        Ok(ObjectFit {
            config: opts.config,
            latent: r.latent.to_vec(),
            code: r.code.to_vec(),
            t_world_object,
            information,
            costs: TermCosts {
                surface: lin.cost - prior,
                mask: 0.0,
                depth: 0.0,
                prior,
            },
            initial_cost: r.initial_cost,
            final_cost: lin.cost,
            iterations: r.iterations,
            status,
            skipped_views,
            dropped_points,
        })
    }
}

/// The pose information in the world-left tangent from the halved GN Hessian of a fit over
/// `T_object_world` (left increments in the normalised frame, latent first): code
/// marginalised by the Schur complement, doubled (the full Hessian of E), then mapped through
/// the adjoint: `T_wo Exp(-delta_f) = Exp(-Ad delta_f) T_wo`, so `H_w = Ad^-T H_f Ad^-1`.
fn world_information(
    hess: &[[f64; crate::fit::N_PARAMS]; crate::fit::N_PARAMS],
    t_world_object: &Similarity,
) -> [[f64; 7]; 7] {
    let d = CODE_DIM;
    // Schur complement H_pp - H_pc H_cc^-1 H_cp (H_cc gets a tiny ridge if singular).
    let mut hcc = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..d {
            hcc[i * d + j] = hess[i][j];
        }
        hcc[i * d + i] += 1e-12 * hess[i][i].abs() + 1e-300;
    }
    let mut hp = [[0.0; 7]; 7];
    for a in 0..7 {
        for b in 0..7 {
            hp[a][b] = hess[d + a][d + b];
        }
    }
    if let Some(l) = crate::linalg::cholesky(&mut hcc, d) {
        // X = H_cc^-1 H_cp column by column.
        let mut col = vec![0.0; d];
        for b in 0..7 {
            for i in 0..d {
                col[i] = hess[i][d + b];
            }
            crate::linalg::cholesky_solve_in_place(l, d, &mut col);
            for a in 0..7 {
                let s: f64 = (0..d).map(|i| hess[d + a][i] * col[i]).sum();
                hp[a][b] -= s;
            }
        }
    }
    let ad_inv = t_world_object.inverse().adjoint();
    let mut out = [[0.0; 7]; 7];
    for a in 0..7 {
        for b in 0..7 {
            let mut s = 0.0;
            for i in 0..7 {
                for j in 0..7 {
                    s += ad_inv[i][a] * hp[i][j] * ad_inv[j][b];
                }
            }
            out[a][b] = 2.0 * s;
        }
    }
    // Symmetrise (round-off).
    for a in 0..7 {
        for b in 0..a {
            let m = 0.5 * (out[a][b] + out[b][a]);
            out[a][b] = m;
            out[b][a] = m;
        }
    }
    out
}

/// Fits one object: code, 7-DoF pose, pose information (see the module docs). Allocates its
/// buffers; reuse an [`ObjectFitter`] for many jobs.
pub fn fit_object(
    model: &ShapeModel,
    problem: &ObjectProblem,
    opts: &ObjectFitOptions,
) -> Result<ObjectFit, InvalidInput> {
    let n = problem.points.len().max(problem.lidar_points.len());
    ObjectFitter::new(model, n).fit(model, problem, opts)
}
