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
//! prior only). The objective and its residuals are documented in [`crate::objective`], the
//! rays in [`crate::rays`], the solvers in [`crate::solve`]; [`ObjectFitOptions::for_config`]
//! gives each configuration's weights (DSP-SLAM's from its KITTI configuration, see there).
//!
//! Bad input never panics: a view that cannot contribute (empty mask, box outside the image,
//! box behind the camera, non-finite values) is skipped and listed with its reason in
//! [`ObjectFit::skipped_views`]; input without any usable data (all points NaN, no usable
//! view, a non-finite pose) is an [`InvalidInput`] error naming what is wrong.

use crate::model::{ModelKind, ShapeModel};
use crate::objective::{Kernel, Objective, ObjectiveOptions, Sampling, Term};
use crate::pose::Similarity;
use crate::rays::{Ray, RayOptions, ViewSampling, view_rays};
use crate::solve::{Solved, Solver, SolverState, Stop};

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
    /// Pixels hidden by other, nearer instances (non-zero = hidden; None = none): unknown
    /// rather than outside, so no box ray there outside the mask (see [`crate::rays`]).
    pub occluded: Option<Mask>,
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
    /// Which configuration (decides which points feed the surface term).
    pub config: Config,
    /// Ray sampling.
    pub rays: RayOptions,
    /// Terms, weights, kernels, sigma, sampling mode.
    pub objective: ObjectiveOptions,
    /// Minimiser.
    pub solver: Solver,
    /// Iteration budget overriding the solver's own count (Levenberg-Marquardt objective
    /// evaluations, damped Gauss-Newton iterations or Adam steps); 0 = the solver's count
    /// (what [`ObjectFitOptions::for_config`] gives: 20 evaluations for `nf*` / `surface`, 10
    /// iterations for `dsp*`).
    pub max_iterations: usize,
    /// Coarse-to-fine rays: with a Levenberg-Marquardt solver, a stride k of 2 or more and
    /// at least 400 rays in the job, a warm-up fit of the same objective on a subset of about
    /// 1/k of the rays of each view (the box rays on the lattice `(i + 2 j) mod k = 0` of
    /// their stratified grid, every k-th depth ray; the per-view averages keep their
    /// weights, the surface points are all kept) runs first and the fit on every ray starts
    /// from its result; 0 or 1 = off. See [`ObjectFitter::run`].
    pub warmup_ray_stride: usize,
}

/// Rays below which the warm-up of [`ObjectFitOptions::warmup_ray_stride`] is not worth it.
const WARMUP_MIN_RAYS: usize = 400;

/// DSP-SLAM's joint-optimisation settings from its KITTI configuration
/// (`configs/config_kitti.json` of DSP-SLAM: `k1` rendering 1.0, `k2` SDF 100.0, `k3` code
/// 0.25, `k4` rotation 1e7, Huber `b1` 0.20 (rendering, metres) and `b2` 0.025 (SDF), 10
/// iterations, learning rate 1, scale damping 1, 50 samples per ray, cut-off 0.01;
/// `reconstruct/optimizer.py`: pose damping 1 added to the pose block; background rays: up to
/// 200 pixels of the box widened by 5 pixels outside the mask, foreground rays: up to 250
/// lidar points).
pub mod dsp {
    /// Rendering-term weight k1.
    pub const K1_RENDER: f64 = 1.0;
    /// SDF-term weight k2.
    pub const K2_SDF: f64 = 100.0;
    /// Code-prior weight k3 (on the raw `||z||^2`).
    pub const K3_CODE: f64 = 0.25;
    /// Rotation-prior weight k4.
    pub const K4_ROTATION: f64 = 1e7;
    /// Huber threshold of the rendering term (metres).
    pub const B1_RENDER: f64 = 0.20;
    /// Huber threshold of the SDF term.
    pub const B2_SDF: f64 = 0.025;
    /// Gauss-Newton iterations.
    pub const ITERATIONS: usize = 10;
    /// Samples per ray.
    pub const SAMPLES_PER_RAY: usize = 50;
    /// Cut-off of the occupancy (sigma).
    pub const CUT_OFF: f64 = 0.01;
    /// Background rays per view.
    pub const BACKGROUND_RAYS: usize = 200;
    /// Foreground (lidar / stereo) rays per view.
    pub const FOREGROUND_RAYS: usize = 250;
}

impl ObjectFitOptions {
    /// The defaults of a configuration.
    ///
    /// NF configurations (`nf`, `nf-mask`, `surface`): Levenberg-Marquardt, at most 20
    /// evaluations, tolerance 3e-3; surface weight 1 with Cauchy 0.02 (Huber 0.02 for
    /// `surface`, see [`NF_SURFACE_CAUCHY`]); mask weight 0.01, depth
    /// weight 1e-3 (Huber 0.2 m) and prior 3e-5 for `nf`, mask weight 1 and prior 1e-3 for
    /// `nf-mask`, chosen on the Val split with `examples/tune_views.rs` (README of
    /// `shared/shape`); sigma 0.03; coarse pass of stride 2; `nf` with the warm-up on every
    /// 4th ray ([`ObjectFitOptions::warmup_ray_stride`]; off for `nf-mask` and `surface`).
    /// DSP-SLAM configurations (`dsp`, `dsp-stereo`): the values of [`dsp`], no warm-up.
    pub fn for_config(config: Config) -> ObjectFitOptions {
        let nf_obj = ObjectiveOptions {
            surface: Term {
                weight: 1.0,
                kernel: Kernel::Cauchy(NF_SURFACE_CAUCHY),
            },
            mask: Term {
                weight: NF_MASK_WEIGHT,
                kernel: Kernel::Squared,
            },
            depth: Term {
                weight: NF_DEPTH_WEIGHT,
                kernel: Kernel::Huber(0.2),
            },
            prior: NF_PRIOR,
            prior_raw: false,
            rotation: 0.0,
            sigma: 0.03,
            sampling: Sampling::Coarse { stride: 2 },
            lipschitz: 1.0,
            optimise_pose: true,
        };
        let lm = Solver::LevenbergMarquardt {
            max_evaluations: 20,
            tolerance: 3e-3,
            initial_damping: 1e-3,
        };
        let nf_rays = RayOptions::default();
        match config {
            Config::Nf => ObjectFitOptions {
                config,
                rays: nf_rays,
                objective: nf_obj,
                solver: lm,
                max_iterations: 0,
                warmup_ray_stride: NF_WARMUP_RAY_STRIDE,
            },
            Config::NfMask => ObjectFitOptions {
                config,
                rays: nf_rays,
                objective: ObjectiveOptions {
                    surface: Term::OFF,
                    depth: Term::OFF,
                    mask: Term {
                        weight: 1.0,
                        kernel: Kernel::Squared,
                    },
                    prior: NF_MASK_ONLY_PRIOR,
                    ..nf_obj
                },
                solver: lm,
                max_iterations: 0,
                // Off: on the Val split the mask-only fits (which use the whole budget of 20
                // evaluations) lost IoU at Q = 3 with it (0.655 -> 0.617).
                warmup_ray_stride: 0,
            },
            Config::Surface => ObjectFitOptions {
                config,
                rays: nf_rays,
                objective: ObjectiveOptions {
                    // Huber as before the Cauchy kernel of `nf` (measured on the graph's map
                    // points only; `fit shape` and the bench's surface row unchanged).
                    surface: Term {
                        weight: 1.0,
                        kernel: Kernel::Huber(0.02),
                    },
                    mask: Term::OFF,
                    depth: Term::OFF,
                    ..nf_obj
                },
                solver: lm,
                max_iterations: 0,
                warmup_ray_stride: 0,
            },
            Config::Dsp | Config::DspStereo => ObjectFitOptions {
                config,
                rays: RayOptions {
                    rays_per_view: dsp::BACKGROUND_RAYS,
                    samples_per_ray: dsp::SAMPLES_PER_RAY,
                    margin: 1.0,
                    max_depth_rays: dsp::FOREGROUND_RAYS,
                    background_only: true,
                    box_expand: 5.0,
                },
                objective: ObjectiveOptions {
                    surface: Term {
                        weight: dsp::K2_SDF,
                        kernel: Kernel::Huber(dsp::B2_SDF),
                    },
                    mask: Term::OFF,
                    depth: Term {
                        weight: dsp::K1_RENDER,
                        kernel: Kernel::Huber(dsp::B1_RENDER),
                    },
                    prior: dsp::K3_CODE,
                    prior_raw: true,
                    rotation: dsp::K4_ROTATION,
                    sigma: dsp::CUT_OFF,
                    sampling: Sampling::Band,
                    lipschitz: 1.0,
                    optimise_pose: true,
                },
                solver: Solver::DampedGaussNewton {
                    iterations: dsp::ITERATIONS,
                    pose_damping: 1.0,
                    scale_damping: 1.0,
                    learning_rate: 1.0,
                },
                max_iterations: 0,
                warmup_ray_stride: 0,
            },
        }
    }
}

/// NF: scale of the surface term's Cauchy kernel (normalised SDF units, about 5 cm on a
/// car). Map points of the service graph include outliers (background at the silhouette,
/// a neighbour's points: objects with 5 % or more of their points 0.1 m outside the true box
/// were fitted 21 % too long, median, against 3.5 %); Huber 0.02 let each pull with a
/// constant force. Refitting the last job of every object of the ten `eval tables`
/// sequences from the same start (paired): mean IoU procedural +0.027 (142 cars, 25 up and
/// 5 down by more than 0.05), real CAD meshes +0.000 (78); scale 0.01 +0.033 / -0.012,
/// 0.03 +0.014 / +0.003. On the clean points of `bench shapes --views` it costs a little
/// (Test, 20 shapes, median IoU Q = 1 / 3 / 5 0.820 / 0.857 / 0.880 -> 0.819 / 0.832 /
/// 0.876) and steadies Val (mean chamfer Q = 1 14.96 -> 6.91).
const NF_SURFACE_CAUCHY: f64 = 0.02;
/// NF: weight of the mask term relative to the surface term (tuned, see `for_config`).
const NF_MASK_WEIGHT: f64 = 0.01;
/// NF: weight of the depth term (metres^2).
const NF_DEPTH_WEIGHT: f64 = 1e-3;
/// NF: weight of the latent prior `||w||^2` (Val split: 3e-5 against 1e-5 raised the
/// median IoU at Q = 1 / 3 from 0.74 / 0.84 to 0.81 / 0.87, 0.88 -> 0.87 at Q = 5).
const NF_PRIOR: f64 = 3e-5;
/// `nf`: the warm-up fit's ray stride ([`ObjectFitOptions::warmup_ray_stride`]; on the Val
/// split, 30 shapes, Q = 5: median IoU 0.863 -> 0.866, median chamfer 1.94 -> 1.81, about
/// half the decoder rows; stride 2 saved less, 8 needed more evaluations on every ray).
const NF_WARMUP_RAY_STRIDE: usize = 4;
/// NF-SLAM* (mask term weight 1): weight of the latent prior.
const NF_MASK_ONLY_PRIOR: f64 = 1e-3;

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
    /// Measured depths dropped (not finite, not positive, outside the image or the box).
    pub dropped_depths: usize,
    /// Rays of the mask and depth terms.
    pub rays: usize,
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
    if let Some(m) = &view.occluded
        && m.data.len() != m.width as usize * m.height as usize
    {
        return Some(format!(
            "occlusion mask has {} pixels for a {}x{} window",
            m.data.len(),
            m.width,
            m.height
        ));
    }
    None
}

/// Preallocated state for fitting objects with one model (reuse it across jobs: the fits
/// then allocate only for their result and when a job is larger than any before).
///
/// [`ObjectFitter::fit`] is [`ObjectFitter::prepare`] (validation, rays, data),
/// [`ObjectFitter::run`] (the minimisation, which allocates nothing) and
/// [`ObjectFitter::result`].
#[derive(Debug, Clone)]
pub struct ObjectFitter {
    objective: Objective,
    /// The same objective on the warm-up's rays.
    warm: Objective,
    /// Whether the prepared job runs the warm-up.
    warm_on: bool,
    warm_rays: Vec<Ray>,
    warm_latent: Vec<f64>,
    state: SolverState,
    opts: ObjectFitOptions,
    points: Vec<[f64; 3]>,
    rays: Vec<Ray>,
    views: Vec<ViewSampling>,
    latent0: Vec<f64>,
    pose0: Similarity,
    skipped: Vec<SkippedView>,
    dropped_points: usize,
    dropped_depths: usize,
}

impl ObjectFitter {
    /// State for `model` with room for `points` input points (a capacity hint: every buffer
    /// grows with the first jobs that need more).
    pub fn new(model: &ShapeModel, points: usize) -> ObjectFitter {
        let opts = ObjectFitOptions::default();
        let objective = Objective::new(model, opts.objective);
        let np = objective.n_params();
        ObjectFitter {
            warm: objective.clone(),
            warm_on: false,
            warm_rays: Vec::new(),
            warm_latent: vec![0.0; model.code_dim()],
            objective,
            state: SolverState::new(np, model.code_dim()),
            opts,
            points: Vec::with_capacity(points),
            rays: Vec::new(),
            views: Vec::new(),
            latent0: vec![0.0; model.code_dim()],
            pose0: Similarity::identity(),
            skipped: Vec::new(),
            dropped_points: 0,
            dropped_depths: 0,
        }
    }

    /// Fits one object (see [`fit_object`]).
    pub fn fit(
        &mut self,
        model: &ShapeModel,
        problem: &ObjectProblem,
        opts: &ObjectFitOptions,
    ) -> Result<ObjectFit, InvalidInput> {
        self.prepare(model, problem, opts)?;
        let solved = self.run(model);
        Ok(self.result(&solved))
    }

    /// Validates the problem and sets up the points, the rays and the objective.
    pub fn prepare(
        &mut self,
        model: &ShapeModel,
        problem: &ObjectProblem,
        opts: &ObjectFitOptions,
    ) -> Result<(), InvalidInput> {
        let t0 = &problem.t_world_object;
        if !t0.is_valid() {
            return Err(invalid(
                "T_world_object is not finite or its scale is not positive",
            ));
        }
        let d = model.code_dim();
        if model.decoder.code_dim != d || (model.flow.is_some() && d != crate::decoder::CODE_DIM) {
            return Err(invalid(format!("model code dimension {d} inconsistent")));
        }
        self.latent0.clear();
        self.latent0.resize(d, 0.0);
        if let Some(w) = &problem.init_latent {
            if w.len() != d {
                return Err(invalid(format!(
                    "warm-start latent has {} values, the model's code has {d}",
                    w.len()
                )));
            }
            if w.iter().any(|v| !v.is_finite()) {
                return Err(invalid("warm-start latent is not finite"));
            }
            self.latent0.copy_from_slice(w);
        }
        let config = opts.config;
        let source = if config.uses_lidar() {
            &problem.lidar_points
        } else {
            &problem.points
        };
        if config.uses_lidar() && source.is_empty() {
            return Err(invalid("configuration dsp needs lidar points (none given)"));
        }
        self.points.clear();
        self.points.extend(
            source
                .iter()
                .filter(|p| p.iter().all(|v| v.is_finite()))
                .copied(),
        );
        self.dropped_points = source.len() - self.points.len();
        // Views: skip reasons, then rays.
        self.skipped.clear();
        self.rays.clear();
        self.views.clear();
        self.dropped_depths = 0;
        let needs_rays = opts.objective.mask.on() || opts.objective.depth.on();
        let mut down = [0.0; 3];
        for (index, v) in problem.views.iter().enumerate() {
            let skip = |reason: String| SkippedView {
                frame_id: v.frame_id,
                index,
                reason,
            };
            if let Some(reason) = view_skip_reason(v, t0) {
                self.skipped.push(skip(reason));
                self.views.push(ViewSampling {
                    d_min: 1.0,
                    d_step: 1.0,
                    d_far: 1.0,
                });
                continue;
            }
            let r = &v.t_world_camera.rotation;
            for k in 0..3 {
                down[k] += r[k][1];
            }
            if !needs_rays {
                self.views.push(ViewSampling {
                    d_min: 1.0,
                    d_step: 1.0,
                    d_far: 1.0,
                });
                continue;
            }
            // DSP-SLAM's foreground rays: the lidar points projected into the view.
            let lidar_view;
            let view = if config.uses_lidar() {
                lidar_view = View {
                    depths: lidar_depths(v, &self.points),
                    ..v.clone()
                };
                &lidar_view
            } else {
                v
            };
            if opts.objective.mask.on() && view.mask.is_none() && !opts.objective.depth.on() {
                self.skipped.push(skip("no mask".into()));
                self.views.push(ViewSampling {
                    d_min: 1.0,
                    d_step: 1.0,
                    d_far: 1.0,
                });
                continue;
            }
            match view_rays(
                view,
                index as u32,
                t0,
                &opts.rays,
                problem.seed,
                &mut self.rays,
            ) {
                Ok((sampling, dropped)) => {
                    self.views.push(sampling);
                    self.dropped_depths += dropped;
                }
                Err(reason) => {
                    self.skipped.push(skip(reason));
                    self.views.push(ViewSampling {
                        d_min: 1.0,
                        d_step: 1.0,
                        d_far: 1.0,
                    });
                }
            }
        }
        let n_down = (down[0] * down[0] + down[1] * down[1] + down[2] * down[2]).sqrt();
        let down = if n_down > 0.0 {
            [down[0] / n_down, down[1] / n_down, down[2] / n_down]
        } else {
            [0.0, 1.0, 0.0]
        };
        let has_surface = opts.objective.surface.on() && !self.points.is_empty();
        if !has_surface && self.rays.is_empty() {
            return Err(invalid(format!(
                "nothing to fit: {} finite {} of {} and no usable view rays ({} of {} views skipped)",
                self.points.len(),
                if config.uses_lidar() {
                    "lidar points"
                } else {
                    "points"
                },
                source.len(),
                self.skipped.len(),
                problem.views.len()
            )));
        }
        // (Re)build the objective when the options or the model's shape changed.
        if self.opts.objective != opts.objective || self.state.latent.len() != d {
            self.objective = Objective::new(model, opts.objective);
            self.warm = Objective::new(model, opts.objective);
            self.state = SolverState::new(self.objective.n_params(), d);
            self.warm_latent = vec![0.0; d];
        }
        self.opts = *opts;
        if opts.max_iterations > 0 {
            self.opts.solver = opts.solver.with_iterations(opts.max_iterations);
        }
        self.objective.set_data(
            &self.points,
            &self.rays,
            &self.views,
            opts.rays.samples_per_ray,
            down,
        );
        // The warm-up's rays: every k-th ray of each view (rays are stored view by view).
        let k = opts.warmup_ray_stride;
        self.warm_on = k >= 2
            && matches!(self.opts.solver, Solver::LevenbergMarquardt { .. })
            && self.rays.len() >= WARMUP_MIN_RAYS;
        if self.warm_on {
            self.warm_rays.clear();
            // Box rays come row by row of their grid (u increasing along a row): a lattice
            // (i + 2 j) mod k == 0 of the grid cells; depth rays every k-th.
            let (mut in_view, mut col, mut row) = (0usize, 0usize, 0usize);
            for (i, r) in self.rays.iter().enumerate() {
                let new_view = i == 0 || self.rays[i - 1].view != r.view;
                if new_view {
                    in_view = 0;
                    col = 0;
                    row = 0;
                } else if r.depth.is_none() && r.pixel[0] < self.rays[i - 1].pixel[0] {
                    col = 0;
                    row += 1;
                } else {
                    col += 1;
                }
                let pick = if r.depth.is_none() {
                    (col + 2 * row) % k == 0
                } else {
                    in_view % k == 0
                };
                if pick {
                    self.warm_rays.push(*r);
                }
                in_view += 1;
            }
            self.warm.set_data(
                &self.points,
                &self.warm_rays,
                &self.views,
                opts.rays.samples_per_ray,
                down,
            );
        }
        self.pose0 = t0.inverse();
        Ok(())
    }

    /// Minimises the prepared objective (no allocation).
    ///
    /// With the warm-up ([`ObjectFitOptions::warmup_ray_stride`]): Levenberg-Marquardt on
    /// the objective of about every k-th ray (at most half the evaluation budget, the
    /// solver's tolerance), then on every ray from its result with the rest of the budget. An
    /// evaluation of the warm-up costs about 1/k of the rays' share of one on every ray, and
    /// the large first steps (pose alignment, the coarse shape) are taken there; the fit on
    /// every ray polishes, so the result is a local minimum of the whole objective (not
    /// always the one reached without the warm-up: the objective is not convex). A
    /// warm-up that diverges is discarded (the fit then starts from the initial point). The
    /// result's iterations count both; its initial cost is the whole objective's at the
    /// start of the fit on every ray.
    pub fn run(&mut self, model: &ShapeModel) -> Solved {
        self.objective.reset_work();
        self.warm.reset_work();
        if let (
            true,
            Solver::LevenbergMarquardt {
                max_evaluations,
                tolerance,
                initial_damping,
            },
        ) = (self.warm_on, self.opts.solver)
            && max_evaluations >= 4
        {
            let warm = Solver::LevenbergMarquardt {
                max_evaluations: max_evaluations / 2,
                tolerance,
                initial_damping,
            };
            let w = self
                .state
                .solve(model, &mut self.warm, &self.latent0, &self.pose0, &warm);
            let usable = w.stop != Stop::Diverged
                && w.final_cost.is_finite()
                && w.final_cost <= w.initial_cost;
            let (pose, used) = if usable {
                self.warm_latent.copy_from_slice(&self.state.latent);
                (w.pose, w.iterations)
            } else {
                self.warm_latent.copy_from_slice(&self.latent0);
                (self.pose0, w.iterations)
            };
            let rest = Solver::LevenbergMarquardt {
                max_evaluations: max_evaluations - used,
                tolerance,
                initial_damping,
            };
            let mut s =
                self.state
                    .solve(model, &mut self.objective, &self.warm_latent, &pose, &rest);
            s.iterations += used;
            return s;
        }
        self.state.solve(
            model,
            &mut self.objective,
            &self.latent0,
            &self.pose0,
            &self.opts.solver,
        )
    }

    /// Decoder rows and Jacobian rows of the last [`ObjectFitter::run`], warm-up included
    /// (see [`Objective::work`]).
    pub fn work(&self) -> (usize, usize) {
        let (a, b) = self.objective.work();
        let (c, d) = self.warm.work();
        (a + c, b + d)
    }

    /// The result of a [`ObjectFitter::run`].
    pub fn result(&self, solved: &Solved) -> ObjectFit {
        let t_world_object = solved.pose.inverse();
        let d = self.state.latent.len();
        let information = if self.opts.objective.optimise_pose {
            world_information(&self.state.lin.hess, d, &t_world_object)
        } else {
            [[0.0; 7]; 7]
        };
        let finite = solved.final_cost.is_finite() && t_world_object.is_valid();
        let increased = solved.final_cost > solved.initial_cost;
        let status = match solved.stop {
            _ if !finite => FitStatus::Diverged,
            Stop::Diverged => FitStatus::Diverged,
            _ if increased => FitStatus::Diverged,
            Stop::Converged | Stop::Stalled => FitStatus::Converged,
            Stop::MaxIterations => FitStatus::MaxIterations,
        };
        let c = solved.costs;
        ObjectFit {
            config: self.opts.config,
            latent: self.state.latent.clone(),
            code: self.state.code.clone(),
            t_world_object,
            information,
            costs: TermCosts {
                surface: c.surface,
                mask: c.mask,
                depth: c.depth,
                prior: c.prior,
            },
            initial_cost: solved.initial_cost,
            final_cost: solved.final_cost,
            iterations: solved.iterations,
            status,
            skipped_views: self.skipped.clone(),
            dropped_points: self.dropped_points,
            dropped_depths: self.dropped_depths,
            rays: self.rays.len(),
        }
    }

    /// The objective (for diagnostics: the decoder rows of its last evaluation).
    pub fn objective(&self) -> &Objective {
        &self.objective
    }
}

/// Depth samples of `points` (world) seen in `view`: in front of the camera and inside the
/// box (DSP-SLAM's foreground rays, with the lidar depth).
fn lidar_depths(view: &View, points: &[[f64; 3]]) -> Vec<DepthSample> {
    let t_cw = view.t_world_camera.inverse();
    let c = &view.camera;
    let b = &view.bbox;
    points
        .iter()
        .filter_map(|p| {
            let x = t_cw.apply(*p);
            if x[2] <= 0.1 {
                return None;
            }
            let u = c.fx * x[0] / x[2] + c.cx;
            let v = c.fy * x[1] / x[2] + c.cy;
            let inside = u >= b.x_min - 0.5
                && u <= b.x_max + 0.5
                && v >= b.y_min - 0.5
                && v <= b.y_max + 0.5;
            inside.then_some(DepthSample { u, v, depth: x[2] })
        })
        .collect()
}

/// The pose information in the world-left tangent from the halved GN Hessian (`np x np`,
/// latent first, then the pose of `T_object_world` with left increments in the normalised
/// frame): code marginalised by the Schur complement, doubled (the full Hessian of E), then
/// mapped through the adjoint: `T_wo Exp(-delta_f) = Exp(-Ad delta_f) T_wo`, so
/// `H_w = Ad^-T H_f Ad^-1`.
fn world_information(hess: &[f64], d: usize, t_world_object: &Similarity) -> [[f64; 7]; 7] {
    let np = d + 7;
    debug_assert_eq!(hess.len(), np * np);
    let h = |a: usize, b: usize| hess[a * np + b];
    // Schur complement H_pp - H_pc H_cc^-1 H_cp (H_cc gets a tiny ridge if singular).
    let mut hcc = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..d {
            hcc[i * d + j] = h(i, j);
        }
        hcc[i * d + i] += 1e-12 * h(i, i).abs() + 1e-300;
    }
    let mut hp = [[0.0; 7]; 7];
    for a in 0..7 {
        for b in 0..7 {
            hp[a][b] = h(d + a, d + b);
        }
    }
    if let Some(l) = crate::linalg::cholesky(&mut hcc, d) {
        // X = H_cc^-1 H_cp column by column.
        let mut col = vec![0.0; d];
        for b in 0..7 {
            for i in 0..d {
                col[i] = h(i, d + b);
            }
            crate::linalg::cholesky_solve_in_place(l, d, &mut col);
            for a in 0..7 {
                let s: f64 = (0..d).map(|i| h(d + a, i) * col[i]).sum();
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
    ObjectFitter::new(model, problem.points.len().max(problem.lidar_points.len()))
        .fit(model, problem, opts)
}
