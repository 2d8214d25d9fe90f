//! `nfslam bench shapes --views`: the multi-view object fits of the paper's Tables III/IV on
//! held-out procedural vehicles rendered by the simulator's rasteriser.
//!
//! **Scene** (per shape, seeded): a vehicle of the split parked on the ground (KITTI world
//! frame: x right, y down, z forward; ground 1.65 m below the cameras), 14-18 m ahead and
//! 3.5-5 m to the side, any yaw. Q = 1, 3, 5 keyframes of a camera driving forward (KITTI
//! intrinsics 1241x376, 2 m apart; Q = 1 and 3 use the first frames). Each view is
//! rasterised (`nfslam_sim::raster`): the instance mask is the vehicle's pixels, the box
//! their bounds. 200 keypoints per view at random mask pixels get the stereo noise model
//! (disparity `bf / z` plus Gaussian noise of `disparity_sigma` pixels, KITTI's
//! `bf = 386.1`): their back-projections are the map points (up to 1000 at Q = 5) and their
//! depths the views' measured depths. The lidar (configuration `dsp`): a 64-beam scanner
//! (elevations +2 to -24.8 degrees, 0.18 degree azimuth steps) at each keyframe, ray-cast
//! against the vehicle's exact SDF, 2 cm range noise, at most 250 points per frame (DSP-SLAM's
//! `num_lidar_max`).
//!
//! **Initial pose** (the same for every configuration): the true box moved by N(0, 0.3 m)
//! on the ground plane (N(0, 0.06 m) vertically), turned by N(0, 0.15 rad) of yaw and scaled by
//! `exp(N(0, 0.1))`: what a box initialiser from points gives.
//!
//! **Metrics**: 3D IoU (`nfslam_eval::objects::OrientedBox`: upright boxes, exact footprint
//! intersection) between the true box and the box of the fitted mesh (marching cubes of the
//! fitted code at `resolution`, its bounds in the fitted object frame, mapped by the fitted
//! pose); bidirectional chamfer (x 1000, the shape bench's unit) between 5000 samples of the
//! fitted mesh and 5000 of the true surface, both in the true shape's normalised frame. A fit
//! that fails (error, divergence, empty mesh) scores IoU 0 and the chamfer of the origin.
//! Fit times are the CPU time of the fitting thread (`/proc/thread-self/schedstat`; wall time
//! where it cannot be read), with the wall time beside them and the ratio to the `dsp-stereo`
//! row of the same run; the report gives the load average.

use crate::model::ShapeModel;
use crate::object::{Box2, Camera, Config, DepthSample, Mask, ObjectFitOptions, View};
use crate::objective::Sampling;
use crate::pose::Similarity;
use crate::solve::Solver;
use crate::{ObjectFitter, ObjectProblem};
use nfslam_eval::objects::OrientedBox;
use nfslam_mesh::chamfer_bidirectional;
use nfslam_sim::raster::{MeshObject, NO_OBJECT, View as RasterView, rasterise};
use nfslam_sim::vehicle::{Split, Vehicle, VehicleParams, split_seeds};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Settings of the views bench.
#[derive(Debug, Clone, Serialize)]
pub struct ViewsBenchConfig {
    /// Shapes (first N of the split).
    pub shapes: usize,
    /// Val (tuning) or Test (reported).
    pub split: String,
    /// View counts.
    pub views: Vec<usize>,
    /// Keypoints per view.
    pub points_per_view: usize,
    /// Stereo disparity noise (pixels).
    pub disparity_sigma: f64,
    /// Marching-cubes resolution of the fitted meshes.
    pub resolution: usize,
    /// Surface samples for the chamfer distance.
    pub chamfer_samples: usize,
    /// Rows (configuration names; `nf-adam` is `nf` minimised by Adam).
    pub rows: Vec<String>,
    /// Also time `nf` at the largest Q with every sample evaluated (the speed ratio).
    pub speed: bool,
}

impl Default for ViewsBenchConfig {
    fn default() -> Self {
        ViewsBenchConfig {
            shapes: 20,
            split: "test".into(),
            views: vec![1, 3, 5],
            points_per_view: 200,
            disparity_sigma: 0.3,
            resolution: 32,
            chamfer_samples: 5000,
            rows: ["nf", "nf-mask", "surface", "dsp", "dsp-stereo", "nf-adam"]
                .map(String::from)
                .to_vec(),
            speed: true,
        }
    }
}

/// One row: a configuration at a view count.
#[derive(Debug, Clone, Serialize)]
pub struct ViewsRow {
    /// Row name.
    pub config: String,
    /// Views.
    pub q: usize,
    /// Median / mean / std 3D IoU.
    pub iou: [f64; 3],
    /// Median / mean / std chamfer x 1000.
    pub chamfer: [f64; 3],
    /// Median fit time (ms; CPU time of the thread, see [`Scored::ms`]).
    pub median_ms: f64,
    /// Median wall time of the fits (ms).
    pub median_wall_ms: f64,
    /// Median iterations.
    pub median_iterations: f64,
    /// Fits that failed (error, divergence or empty mesh).
    pub failures: usize,
    /// Median fit time over the median fit time of the baseline row at the same Q
    /// ([`ViewsReport::baseline`], measured in the same run).
    pub time_ratio: f64,
    /// Per-shape IoU.
    pub per_shape_iou: Vec<f64>,
    /// Per-shape chamfer x 1000.
    pub per_shape_chamfer: Vec<f64>,
}

/// The speed comparison of one configuration at one view count.
#[derive(Debug, Clone, Serialize)]
pub struct SpeedRow {
    /// Sampling mode.
    pub sampling: String,
    /// Median fit time (ms; CPU time of the thread, see [`Scored::ms`]).
    pub median_ms: f64,
    /// Median objective evaluations.
    pub median_iterations: f64,
    /// Median decoder rows evaluated (forward) per fit.
    pub decoder_rows: f64,
    /// Median Jacobian rows (forward and backward) per fit.
    pub jacobian_rows: f64,
    /// Median time relative to `All`.
    pub ratio: f64,
    /// Median IoU (the modes give almost the same fits).
    pub median_iou: f64,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct ViewsReport {
    /// Settings.
    pub config: ViewsBenchConfig,
    /// Rows.
    pub rows: Vec<ViewsRow>,
    /// The row whose fit time the others are divided by (`dsp-stereo` when it ran, else the
    /// first row).
    pub baseline: String,
    /// Speed rows (nf at the largest Q).
    pub speed: Vec<SpeedRow>,
    /// Rays and points of the speed job (medians).
    pub speed_job: (f64, f64),
    /// The 1-minute load average at the start and at the end (`/proc/loadavg`; NaN where it
    /// cannot be read): the fit times are only comparable within one run.
    pub load_average: [f64; 2],
}

/// The 1-minute load average (NaN where `/proc/loadavg` cannot be read).
pub fn load_average() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(f64::NAN)
}

/// One rendered scene.
pub struct Scene {
    /// The vehicle.
    pub vehicle: Vehicle,
    /// True `T_world_object`.
    pub t_world_object: Similarity,
    /// Initial `T_world_object` of the fits.
    pub init: Similarity,
    /// The keyframes (all of them; a Q-view fit takes the first Q).
    pub views: Vec<View>,
    /// Map points per view (world).
    pub points: Vec<Vec<[f64; 3]>>,
    /// Lidar points per view (world).
    pub lidar: Vec<Vec<[f64; 3]>>,
    /// True surface samples in the normalised frame.
    pub truth: Vec<[f64; 3]>,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random(), rng.random());
    (-2.0 * (1.0 - u1).ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// KITTI's left camera.
pub fn kitti_camera() -> Camera {
    Camera {
        fx: 718.856,
        fy: 718.856,
        cx: 607.1928,
        cy: 185.2157,
        width: 1241,
        height: 376,
    }
}

/// KITTI's `fx * baseline`.
pub const KITTI_BF: f64 = 386.1448;

/// The rotation about the vertical (y down) with the object x axis at `(cos yaw, 0, -sin
/// yaw)` (KITTI's `rotation_y`).
fn yaw_rotation(yaw: f64) -> [[f64; 3]; 3] {
    let (s, c) = yaw.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

/// Builds the scene of one shape (see the module docs).
pub fn scene(seed: u64, n_views: usize, cfg: &ViewsBenchConfig) -> Scene {
    let vehicle = Vehicle::new(VehicleParams::sample(seed));
    let norm = vehicle.normalization();
    let half = vehicle.half_extents();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5ce7e);
    let side = if rng.random::<f64>() < 0.5 { -1.0 } else { 1.0 };
    let centre = [
        side * (3.5 + 1.5 * rng.random::<f64>()),
        1.65 - half[1],
        14.0 + 4.0 * rng.random::<f64>(),
    ];
    let yaw = std::f64::consts::TAU * rng.random::<f64>();
    let t_world_object = Similarity {
        scale: norm.scale,
        rotation: yaw_rotation(yaw),
        translation: centre,
    };
    let init = Similarity {
        scale: norm.scale * (0.1 * gauss(&mut rng)).exp(),
        rotation: yaw_rotation(yaw + 0.15 * gauss(&mut rng)),
        translation: [
            centre[0] + 0.3 * gauss(&mut rng),
            centre[1] + 0.06 * gauss(&mut rng),
            centre[2] + 0.3 * gauss(&mut rng),
        ],
    };
    // Render geometry: the vehicle's mesh in the world.
    let mesh = vehicle.mesh(64);
    let r = &t_world_object.rotation;
    let mut obj = MeshObject::new(0);
    for (i, p) in mesh.vertices.iter().enumerate() {
        let w = [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + centre[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + centre[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + centre[2],
        ];
        let n = mesh.normals.get(i).copied().unwrap_or([0.0, 0.0, 1.0]);
        obj.vertex(w, n, [0.0; 3]);
    }
    obj.tris = mesh.triangles.clone();
    obj.finish();
    let cam = kitti_camera();
    let mut views = Vec::new();
    let mut points = Vec::new();
    let mut lidar = Vec::new();
    for k in 0..n_views {
        let cz = 2.0 * k as f64;
        let rv = RasterView {
            r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            t: [0.0, 0.0, -cz],
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
            width: cam.width as usize,
            height: cam.height as usize,
            near: 0.3,
            far: 100.0,
        };
        let g = rasterise(std::slice::from_ref(&obj), &rv);
        let (w, h) = (g.width, g.height);
        let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
        let mut inside = Vec::new();
        for y in 0..h {
            for x in 0..w {
                if g.object[y * w + x] != NO_OBJECT {
                    x0 = x0.min(x);
                    y0 = y0.min(y);
                    x1 = x1.max(x);
                    y1 = y1.max(y);
                    inside.push((x, y));
                }
            }
        }
        let t_wc = Similarity {
            scale: 1.0,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0, 0.0, cz],
        };
        let (mask, bbox) = if inside.is_empty() {
            (
                None,
                Box2 {
                    x_min: 0.0,
                    y_min: 0.0,
                    x_max: 0.0,
                    y_max: 0.0,
                },
            )
        } else {
            let m = Mask::from_fn(
                x0 as u32,
                y0 as u32,
                (x1 - x0 + 1) as u32,
                (y1 - y0 + 1) as u32,
                |x, y| g.object[y as usize * w + x as usize] != NO_OBJECT,
            );
            (
                Some(m),
                Box2 {
                    x_min: x0 as f64,
                    y_min: y0 as f64,
                    x_max: x1 as f64,
                    y_max: y1 as f64,
                },
            )
        };
        // Keypoints with stereo depth.
        let mut depths = Vec::new();
        let mut pts = Vec::new();
        for _ in 0..cfg.points_per_view.min(inside.len()) {
            let (x, y) = inside[rng.random_range(0..inside.len())];
            let z = g.depth[y * w + x] as f64;
            let disp = KITTI_BF / z + cfg.disparity_sigma * gauss(&mut rng);
            if disp <= 0.5 {
                continue;
            }
            let zm = KITTI_BF / disp;
            let (u, v) = (x as f64, y as f64);
            depths.push(DepthSample { u, v, depth: zm });
            pts.push(t_wc.apply([(u - cam.cx) * zm / cam.fx, (v - cam.cy) * zm / cam.fy, zm]));
        }
        views.push(View {
            frame_id: k as u64,
            t_world_camera: t_wc,
            camera: cam,
            bbox,
            mask,
            occluded: None,
            depths,
        });
        points.push(pts);
        lidar.push(lidar_scan(
            &vehicle,
            &t_world_object,
            [0.0, -0.08, cz - 0.27],
            &mut rng,
        ));
    }
    let truth = vehicle
        .surface_points(cfg.chamfer_samples, seed ^ 0x67)
        .iter()
        .map(|p| norm.to_normalized(*p))
        .collect();
    Scene {
        vehicle,
        t_world_object,
        init,
        views,
        points,
        lidar,
        truth,
    }
}

/// A 64-beam lidar at `origin` (world; axes as the camera's) ray-cast against the vehicle:
/// at most 250 points (evenly subsampled), 2 cm range noise.
fn lidar_scan(
    v: &Vehicle,
    t_wo: &Similarity,
    origin: [f64; 3],
    rng: &mut ChaCha8Rng,
) -> Vec<[f64; 3]> {
    let r = &t_wo.rotation;
    let c = t_wo.translation;
    // Ray in the object frame (metres): R^T (x - c).
    let to_obj = |x: [f64; 3]| -> [f64; 3] {
        let d = [x[0] - c[0], x[1] - c[1], x[2] - c[2]];
        [
            r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
            r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
            r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
        ]
    };
    let rot = |d: [f64; 3]| -> [f64; 3] {
        [
            r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2],
            r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2],
            r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2],
        ]
    };
    let rad = t_wo.scale;
    let to_c = [c[0] - origin[0], c[1] - origin[1], c[2] - origin[2]];
    let dist = (to_c[0] * to_c[0] + to_c[1] * to_c[1] + to_c[2] * to_c[2]).sqrt();
    let az_c = to_c[0].atan2(to_c[2]);
    let half = (rad / dist).min(1.0).asin() + 0.01;
    let o_obj = to_obj(origin);
    let mut out = Vec::new();
    let step = 0.18f64.to_radians();
    for b in 0..64 {
        let el = (2.0 - 26.8 * b as f64 / 63.0).to_radians();
        let mut az = az_c - half;
        while az <= az_c + half {
            let dir = [az.sin() * el.cos(), -el.sin(), az.cos() * el.cos()];
            if let Some(t) = v.raycast(o_obj, rot(dir), dist + 2.0 * rad) {
                let t = t + 0.02 * gauss(rng);
                out.push([
                    origin[0] + t * dir[0],
                    origin[1] + t * dir[1],
                    origin[2] + t * dir[2],
                ]);
            }
            az += step;
        }
    }
    if out.len() > 250 {
        let n = out.len();
        out = (0..250).map(|k| out[k * (n - 1) / 249]).collect();
    }
    out
}

fn stats(v: &[f64]) -> [f64; 3] {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    if s.is_empty() {
        return [f64::NAN; 3];
    }
    let n = s.len() as f64;
    let med = if s.len() % 2 == 1 {
        s[s.len() / 2]
    } else {
        0.5 * (s[s.len() / 2 - 1] + s[s.len() / 2])
    };
    let mean = s.iter().sum::<f64>() / n;
    let std = (s.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    [med, mean, std]
}

/// The options of a row name (`nf-adam`: `nf` minimised by Adam, 100 steps).
pub fn row_options(name: &str) -> Option<ObjectFitOptions> {
    if name == "nf-adam" {
        let mut o = ObjectFitOptions::for_config(Config::Nf);
        o.solver = Solver::Adam {
            steps: 100,
            learning_rate: 0.02,
        };
        return Some(o);
    }
    Config::from_name(name).map(ObjectFitOptions::for_config)
}

/// Outcome of one fit against the truth.
#[derive(Debug, Clone, Copy)]
pub struct Scored {
    /// 3D IoU.
    pub iou: f64,
    /// Bidirectional chamfer x 1000.
    pub chamfer: f64,
    /// Fit time (ms): CPU time of the fitting thread where `/proc/thread-self/schedstat` can
    /// be read (what one core spends, robust to the machine's load), wall time otherwise.
    pub ms: f64,
    /// Wall time of the fit (ms).
    pub wall_ms: f64,
    /// Iterations.
    pub iterations: usize,
    /// Failed.
    pub failed: bool,
    /// Decoder rows and Jacobian rows of the fit.
    pub work: (usize, usize),
    /// Rays and points of the job.
    pub job: (usize, usize),
}

/// CPU time of the calling thread (ms) from `/proc/thread-self/schedstat` (Linux), or None.
pub fn thread_cpu_ms() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-6)
}

/// Fits one scene with the first `q` views and scores it.
pub fn fit_and_score(
    model: &ShapeModel,
    fitter: &mut ObjectFitter,
    sc: &Scene,
    q: usize,
    opts: &ObjectFitOptions,
    cfg: &ViewsBenchConfig,
    seed: u64,
) -> Scored {
    let problem = ObjectProblem {
        points: sc.points[..q].iter().flatten().copied().collect(),
        lidar_points: sc.lidar[..q].iter().flatten().copied().collect(),
        views: sc.views[..q].to_vec(),
        t_world_object: sc.init,
        init_latent: None,
        seed,
    };
    let cpu0 = thread_cpu_ms();
    let t0 = std::time::Instant::now();
    let fit = fitter.fit(model, &problem, opts);
    let wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    let ms = match (cpu0, thread_cpu_ms()) {
        (Some(a), Some(b)) => b - a,
        _ => wall_ms,
    };
    let work = fitter.work();
    let fail = Scored {
        iou: 0.0,
        chamfer: chamfer_bidirectional(&[[0.0; 3]], &sc.truth) * 1000.0,
        ms,
        wall_ms,
        iterations: 0,
        failed: true,
        work,
        job: (0, problem.points.len()),
    };
    let Ok(fit) = fit else {
        return fail;
    };
    let job = (fit.rays, problem.points.len());
    if fit.status == crate::object::FitStatus::Diverged {
        return Scored {
            iterations: fit.iterations,
            job,
            ..fail
        };
    }
    let mesh = crate::mesh::decoder_mesh(model, &fit.code, cfg.resolution);
    if mesh.triangles.is_empty() {
        return Scored {
            iterations: fit.iterations,
            job,
            ..fail
        };
    }
    let (lo, hi) = mesh.bounds();
    let t = &fit.t_world_object;
    let centre = t.apply([
        0.5 * (lo[0] + hi[0]),
        0.5 * (lo[1] + hi[1]),
        0.5 * (lo[2] + hi[2]),
    ]);
    let r = &t.rotation;
    let fitted = OrientedBox {
        center: centre,
        yaw: (-r[2][0]).atan2(r[0][0]),
        dimensions: [
            t.scale * (hi[0] - lo[0]),
            t.scale * (hi[1] - lo[1]),
            t.scale * (hi[2] - lo[2]),
        ],
    };
    let g = &sc.t_world_object;
    let h = sc.vehicle.half_extents();
    let truth = OrientedBox {
        center: g.translation,
        yaw: (-g.rotation[2][0]).atan2(g.rotation[0][0]),
        dimensions: [2.0 * h[0], 2.0 * h[1], 2.0 * h[2]],
    };
    let to_truth = g.inverse().compose(t);
    let samples: Vec<[f64; 3]> = mesh
        .sample_surface(cfg.chamfer_samples, seed ^ 0x5a)
        .iter()
        .map(|p| to_truth.apply(*p))
        .collect();
    Scored {
        iou: truth.iou(&fitted),
        chamfer: chamfer_bidirectional(&samples, &sc.truth) * 1000.0,
        ms,
        wall_ms,
        iterations: fit.iterations,
        failed: false,
        work,
        job,
    }
}

/// Runs the bench: `nf` is the NF model (for `nf*`, `surface`), `dsp` the DeepSDF model of
/// the DSP-SLAM rows; `progress(done, total)` after each shape.
pub fn run_views_bench(
    nf: &ShapeModel,
    dsp: &ShapeModel,
    cfg: &ViewsBenchConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<ViewsReport, String> {
    let split = match cfg.split.as_str() {
        "test" => Split::Test,
        "val" => Split::Val,
        s => return Err(format!("unknown split {s:?} (test or val)")),
    };
    let mut row_opts = Vec::new();
    for name in &cfg.rows {
        let o = row_options(name).ok_or_else(|| format!("unknown row {name:?}"))?;
        row_opts.push((name.clone(), o));
    }
    let load_start = load_average();
    let seeds = split_seeds(split, cfg.shapes);
    let qmax = cfg.views.iter().copied().max().unwrap_or(1);
    let mut fnf = ObjectFitter::new(nf, 1000);
    let mut fds = ObjectFitter::new(dsp, 1000);
    // [row][q] -> scores.
    let mut scores = vec![vec![Vec::new(); cfg.views.len()]; row_opts.len()];
    let speed_modes = [
        ("coarse (default)", None),
        ("band", Some(Sampling::Band)),
        ("all", Some(Sampling::All)),
    ];
    let mut speed: Vec<Vec<Scored>> = vec![Vec::new(); speed_modes.len()];
    for (si, &seed) in seeds.iter().enumerate() {
        let sc = scene(seed, qmax, cfg);
        for (ri, (_, o)) in row_opts.iter().enumerate() {
            let (model, fitter) = if o.config.model_kind() == crate::model::ModelKind::Nf {
                (nf, &mut fnf)
            } else {
                (dsp, &mut fds)
            };
            for (qi, &q) in cfg.views.iter().enumerate() {
                scores[ri][qi].push(fit_and_score(model, fitter, &sc, q, o, cfg, seed));
            }
        }
        if cfg.speed {
            for (mi, (_, mode)) in speed_modes.iter().enumerate() {
                let mut o = ObjectFitOptions::for_config(Config::Nf);
                if let Some(m) = mode {
                    o.objective.sampling = *m;
                }
                speed[mi].push(fit_and_score(nf, &mut fnf, &sc, qmax, &o, cfg, seed));
            }
        }
        progress(si + 1, seeds.len());
    }
    let mut rows = Vec::new();
    for (ri, (name, _)) in row_opts.iter().enumerate() {
        for (qi, &q) in cfg.views.iter().enumerate() {
            let s = &scores[ri][qi];
            let iou: Vec<f64> = s.iter().map(|x| x.iou).collect();
            let ch: Vec<f64> = s.iter().map(|x| x.chamfer).collect();
            rows.push(ViewsRow {
                config: name.clone(),
                q,
                iou: stats(&iou),
                chamfer: stats(&ch),
                median_ms: stats(&s.iter().map(|x| x.ms).collect::<Vec<_>>())[0],
                median_wall_ms: stats(&s.iter().map(|x| x.wall_ms).collect::<Vec<_>>())[0],
                median_iterations: stats(
                    &s.iter().map(|x| x.iterations as f64).collect::<Vec<_>>(),
                )[0],
                failures: s.iter().filter(|x| x.failed).count(),
                time_ratio: f64::NAN,
                per_shape_iou: iou,
                per_shape_chamfer: ch,
            });
        }
    }
    let baseline = row_opts
        .iter()
        .find(|(n, _)| n == "dsp-stereo")
        .or(row_opts.first())
        .map(|(n, _)| n.clone())
        .unwrap_or_default();
    let base_ms: Vec<(usize, f64)> = rows
        .iter()
        .filter(|r| r.config == baseline)
        .map(|r| (r.q, r.median_ms))
        .collect();
    for r in &mut rows {
        if let Some((_, b)) = base_ms.iter().find(|(q, _)| *q == r.q) {
            r.time_ratio = r.median_ms / b;
        }
    }
    let med = |v: &[Scored], f: fn(&Scored) -> f64| stats(&v.iter().map(f).collect::<Vec<_>>())[0];
    let all_ms = if cfg.speed {
        med(&speed[2], |x| x.ms)
    } else {
        1.0
    };
    let speed_rows = if cfg.speed {
        speed_modes
            .iter()
            .zip(&speed)
            .map(|((name, _), v)| SpeedRow {
                sampling: name.to_string(),
                median_ms: med(v, |x| x.ms),
                median_iterations: med(v, |x| x.iterations as f64),
                decoder_rows: med(v, |x| x.work.0 as f64),
                jacobian_rows: med(v, |x| x.work.1 as f64),
                ratio: med(v, |x| x.ms) / all_ms,
                median_iou: med(v, |x| x.iou),
            })
            .collect()
    } else {
        Vec::new()
    };
    let speed_job = if cfg.speed {
        (
            med(&speed[0], |x| x.job.0 as f64),
            med(&speed[0], |x| x.job.1 as f64),
        )
    } else {
        (0.0, 0.0)
    };
    Ok(ViewsReport {
        config: cfg.clone(),
        rows,
        baseline,
        speed: speed_rows,
        speed_job,
        load_average: [load_start, load_average()],
    })
}

impl ViewsReport {
    /// Markdown tables.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "**Multi-view fits** ({} {} shapes, {} keypoints per view, disparity noise {} px; one thread, load average {:.1} -> {:.1})\n\n",
            self.config.shapes,
            self.config.split,
            self.config.points_per_view,
            self.config.disparity_sigma,
            self.load_average[0],
            self.load_average[1]
        );
        s += &format!(
            "| Config | Q | IoU median | IoU mean | IoU std | Chamfer median | Chamfer mean | Chamfer std | Median fit CPU (ms) | Median fit wall (ms) | Time vs {} | Median iterations | Failures |\n",
            self.baseline
        );
        s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
        for r in &self.rows {
            s += &format!(
                "| {} | {} | {:.4} | {:.4} | {:.4} | {:.3} | {:.3} | {:.3} | {:.1} | {:.1} | {:.2} | {:.0} | {} |\n",
                r.config,
                r.q,
                r.iou[0],
                r.iou[1],
                r.iou[2],
                r.chamfer[0],
                r.chamfer[1],
                r.chamfer[2],
                r.median_ms,
                r.median_wall_ms,
                r.time_ratio,
                r.median_iterations,
                r.failures
            );
        }
        if !self.speed.is_empty() {
            s += &format!(
                "\n**Speed** (`nf`, Q = {}, median {:.0} rays and {:.0} points per job, one thread)\n\n",
                self.config.views.iter().max().unwrap_or(&0),
                self.speed_job.0,
                self.speed_job.1
            );
            s += "| Sampling | Median fit CPU (ms) | Median evaluations | Decoder rows / fit | Jacobian rows / fit | vs all | Median IoU |\n";
            s += "|---|---|---|---|---|---|---|\n";
            for r in &self.speed {
                s += &format!(
                    "| {} | {:.1} | {:.0} | {:.0} | {:.0} | {:.3} | {:.4} |\n",
                    r.sampling,
                    r.median_ms,
                    r.median_iterations,
                    r.decoder_rows,
                    r.jacobian_rows,
                    r.ratio,
                    r.median_iou
                );
            }
        }
        s
    }

    /// CSV, one line per row.
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "config,q,iou_median,iou_mean,iou_std,chamfer_median,chamfer_mean,chamfer_std,median_cpu_ms,median_wall_ms,time_ratio,median_iterations,failures\n",
        );
        for r in &self.rows {
            s += &format!(
                "{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.3},{:.3},{:.4},{},{}\n",
                r.config,
                r.q,
                r.iou[0],
                r.iou[1],
                r.iou[2],
                r.chamfer[0],
                r.chamfer[1],
                r.chamfer[2],
                r.median_ms,
                r.median_wall_ms,
                r.time_ratio,
                r.median_iterations,
                r.failures
            );
        }
        s
    }
}
