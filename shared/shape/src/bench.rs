//! `nfslam bench shapes`: the paper's Tables I and II on held-out procedural shapes, or on a
//! directory of real car meshes (`--meshes DIR`, [`mesh_shape_inputs`]).
//!
//! Protocol: shapes from the Test split of the procedural family (never used in training),
//! everything in each shape's normalized frame. For meshes: prepared by
//! [`nfslam_mesh::prep::prepare_car`] (object frame, made solid), ground truth and complete
//! points from the outer surface, partial views ray cast against the mesh. Cases: complete (1000 area-uniform surface
//! points) and partial (50 points visible from each of 10 viewpoints evenly spread around the
//! vehicle at 20 degrees elevation, one fit per view, chamfer averaged over the views), each
//! clean and with isotropic Gaussian noise of sigma 1 % and 2 % of the object size (the
//! diagonal of the shape's bounding box). Every fit starts from the zero latent (w = 0 for NF,
//! z = 0 for DeepSDF). Chamfer (the paper's bidirectional d_CD, x 1000) is between 5000
//! samples of the marching-cubes mesh of the fitted code (resolution 32 over [-1, 1]^3 by default) and 5000
//! ground-truth surface samples. A fit whose mesh is empty counts as a failure and is scored
//! with the chamfer of a single point at the origin.

use crate::decoder::CODE_DIM;
use crate::fit::{FitOptions, Fitter, Similarity};
use crate::model::ShapeModel;
use nfslam_mesh::chamfer_bidirectional;
use nfslam_sim::vehicle::{Split, Vehicle, VehicleParams, split_seeds};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Bench settings.
#[derive(Debug, Clone, Serialize)]
pub struct BenchConfig {
    /// Held-out shapes (first N of the Test split).
    pub shapes: usize,
    /// Marching cubes resolution for the fitted meshes.
    pub resolution: usize,
    /// Samples per surface for the chamfer distance.
    pub chamfer_samples: usize,
    /// Fitting options shared by all rows (GN iterations, Adam iterations, prior, Huber).
    pub gn_iterations: usize,
    /// Adam steps.
    pub adam_iterations: usize,
    /// Prior weight lambda.
    pub prior_weight: f64,
    /// Huber threshold.
    pub huber: Option<f64>,
    /// Worker threads over shapes (changes fit times under load, never the chamfers).
    pub threads: usize,
    /// Run the Adam rows too (off: GN rows only, for quick parameter sweeps).
    pub adam: bool,
    /// Gauss-Newton convergence tolerance ([`FitOptions::tolerance`]).
    pub tolerance: f64,
    /// MAP prior weight, every row ([`FitOptions::map_prior`]; on by default).
    pub map_prior: bool,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig {
            shapes: 10,
            resolution: 32,
            chamfer_samples: 5000,
            gn_iterations: 20,
            adam_iterations: 100,
            prior_weight: 1e-6,
            huber: Some(0.02),
            threads: 1,
            adam: true,
            tolerance: FitOptions::default().tolerance,
            map_prior: true,
        }
    }
}

/// One row of a table.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// NF-GN, NF-Adam, DeepSDF-GN or DeepSDF-Adam.
    pub method: String,
    /// Median chamfer x 1000 over shapes.
    pub median: f64,
    /// Mean chamfer x 1000.
    pub mean: f64,
    /// Standard deviation of chamfer x 1000.
    pub std: f64,
    /// Median wall time of one fit (ms).
    pub median_fit_ms: f64,
    /// Median iterations of one fit.
    pub median_iterations: f64,
    /// Fits whose mesh was empty.
    pub failures: usize,
    /// Chamfer x 1000 of every shape (the report's `names` order), to see what drives mean
    /// and std.
    pub per_shape: Vec<f64>,
}

/// One table (a case).
#[derive(Debug, Clone, Serialize)]
pub struct Table {
    /// e.g. "complete, noise 1 %".
    pub case: String,
    /// Points per fit.
    pub points_per_fit: usize,
    /// Rows.
    pub rows: Vec<Row>,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// Settings.
    pub config: BenchConfig,
    /// Where the shapes came from.
    pub source: String,
    /// Shape names, in the order of every row's `per_shape`.
    pub names: Vec<String>,
    /// Meshes left out, with why.
    pub left_out: Vec<String>,
    /// Tables.
    pub tables: Vec<Table>,
    /// Fit times pooled over the cases of each point count (same run).
    pub timing: Vec<Timing>,
}

/// Fit-time summary of one point count, pooled over its three cases (clean, 1 %, 2 %): every
/// method's median wall time and evaluations per fit, measured in the same run.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    /// Points per fit (1000 complete, 50 partial).
    pub points_per_fit: usize,
    /// Fits pooled per method.
    pub fits: usize,
    /// Per method: name, median fit time (ms), median iterations (GN: objective
    /// evaluations; Adam: steps), and the median time relative to DeepSDF-Adam's.
    pub methods: Vec<(String, f64, f64, f64)>,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    use rand::RngExt;
    let (u1, u2): (f64, f64) = (rng.random(), rng.random());
    (-2.0 * (1.0 - u1).ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn stats(v: &[f64]) -> (f64, f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len().max(1) as f64;
    let med = if s.is_empty() {
        f64::NAN
    } else if s.len() % 2 == 1 {
        s[s.len() / 2]
    } else {
        0.5 * (s[s.len() / 2 - 1] + s[s.len() / 2])
    };
    let mean = s.iter().sum::<f64>() / n;
    let std = (s.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    (med, mean, std)
}

/// The cases: name, partial (10 views x 50 points) or complete (1000 points), noise sigma as a
/// fraction of the bounding-box diagonal.
pub const CASES: [(&str, bool, f64); 6] = [
    ("complete", false, 0.0),
    ("complete, noise 1 %", false, 0.01),
    ("complete, noise 2 %", false, 0.02),
    ("partial", true, 0.0),
    ("partial, noise 1 %", true, 0.01),
    ("partial, noise 2 %", true, 0.02),
];

/// The inputs of one held-out shape, all in its normalized frame.
#[derive(Debug, Clone)]
pub struct ShapeInputs {
    /// Name (the procedural seed, or the mesh file name).
    pub name: String,
    /// Seed of the shape's random draws (fitted mesh sampling).
    pub seed: u64,
    /// Dense ground-truth surface samples (the chamfer reference).
    pub gt: Vec<[f64; 3]>,
    /// Per case of [`CASES`], the point sets fitted (one for complete, one per view for
    /// partial).
    pub cases: Vec<Vec<Vec<[f64; 3]>>>,
}

/// The 10 viewing directions of the partial case: evenly spread around the vehicle at 20
/// degrees elevation (object frame: x forward, y down, z left; viewpoints above the ground).
pub fn view_directions() -> Vec<[f64; 3]> {
    (0..10)
        .map(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / 10.0;
            let el = 20f64.to_radians();
            [a.cos() * el.cos(), -el.sin(), a.sin() * el.cos()]
        })
        .collect()
}

/// The cases of [`CASES`] from a shape's ground truth, complete points and views (all
/// normalized): noise of each case's sigma times the ground truth's bounding-box diagonal.
fn make_inputs(
    name: String,
    seed: u64,
    gt: Vec<[f64; 3]>,
    complete: Vec<[f64; 3]>,
    views: Vec<Vec<[f64; 3]>>,
) -> ShapeInputs {
    let (lo, hi) = bounds(&gt);
    let size = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt();
    let cases = CASES
        .iter()
        .enumerate()
        .map(|(ci, (_, partial, noise))| {
            let sets: Vec<Vec<[f64; 3]>> = if *partial {
                views.clone()
            } else {
                vec![complete.clone()]
            };
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (ci as u64 * 7919));
            let sg = noise * size;
            sets.into_iter()
                .map(|s| {
                    s.into_iter()
                        .map(|p| {
                            [
                                p[0] + sg * gauss(&mut rng),
                                p[1] + sg * gauss(&mut rng),
                                p[2] + sg * gauss(&mut rng),
                            ]
                        })
                        .collect()
                })
                .collect()
        })
        .collect();
    ShapeInputs {
        name,
        seed,
        gt,
        cases,
    }
}

/// The bench's deterministic inputs for the shape of `seed` (Test split seeds).
pub fn shape_inputs(seed: u64, chamfer_samples: usize) -> ShapeInputs {
    let v = Vehicle::new(VehicleParams::sample(seed));
    let norm = v.normalization();
    let normalized = |pts: Vec<[f64; 3]>| -> Vec<[f64; 3]> {
        pts.iter().map(|p| norm.to_normalized(*p)).collect()
    };
    let gt = normalized(v.surface_points(chamfer_samples, seed ^ 0x67));
    let complete = normalized(v.surface_points(1000, seed ^ 0xc0));
    let views = view_directions()
        .into_iter()
        .enumerate()
        .map(|(k, dir)| normalized(v.partial_points(dir, 50, seed ^ (0x9a + k as u64))))
        .collect();
    make_inputs(format!("{seed:#x}"), seed, gt, complete, views)
}

/// The bench's deterministic inputs for a prepared real car: the same protocol, with the
/// ground truth and the complete points drawn from its outer surface and the partial views
/// ray cast against its mesh (hits on interior parts through open windows dropped, see
/// [`nfslam_mesh::prep::PreparedCar::partial_points`]).
pub fn mesh_shape_inputs(
    p: &nfslam_mesh::prep::PreparedCar,
    chamfer_samples: usize,
    seed: u64,
) -> ShapeInputs {
    let norm = crate::data::car_normalization(p);
    let normalized = |pts: Vec<[f64; 3]>| -> Vec<[f64; 3]> {
        pts.iter().map(|q| norm.to_normalized(*q)).collect()
    };
    let gt = normalized(p.surface_points(chamfer_samples, seed ^ 0x67));
    let complete = normalized(p.surface_points(1000, seed ^ 0xc0));
    let views = view_directions()
        .into_iter()
        .enumerate()
        .map(|(k, dir)| normalized(p.partial_points(dir, 50, seed ^ (0x9a + k as u64))))
        .collect();
    make_inputs(p.car.name.clone(), seed, gt, complete, views)
}

/// Runs the bench on the first `cfg.shapes` held-out procedural shapes (Test split) with the
/// NF and DeepSDF models; `progress(done, total)` after each shape.
pub fn run_shapes_bench(
    nf: &ShapeModel,
    deepsdf: &ShapeModel,
    cfg: &BenchConfig,
    progress: impl FnMut(usize, usize),
) -> BenchReport {
    let inputs: Vec<ShapeInputs> = split_seeds(Split::Test, cfg.shapes)
        .into_iter()
        .map(|s| shape_inputs(s, cfg.chamfer_samples))
        .collect();
    let mut r = run_shapes_bench_on(nf, deepsdf, cfg, &inputs, progress);
    r.source = format!("procedural family, Test split, first {} shapes", cfg.shapes);
    r
}

/// Runs the bench on given shape inputs (any source); `cfg.shapes` is ignored (the report's
/// config gets the number of inputs).
pub fn run_shapes_bench_on(
    nf: &ShapeModel,
    deepsdf: &ShapeModel,
    cfg: &BenchConfig,
    inputs: &[ShapeInputs],
    mut progress: impl FnMut(usize, usize),
) -> BenchReport {
    let all_methods: [(&str, &ShapeModel, bool); 4] = [
        ("NF-GN", nf, true),
        ("NF-Adam", nf, false),
        ("DeepSDF-GN", deepsdf, true),
        ("DeepSDF-Adam", deepsdf, false),
    ];
    let methods: Vec<(&str, &ShapeModel, bool)> = all_methods
        .into_iter()
        .filter(|m| m.2 || cfg.adam)
        .collect();
    let nm = methods.len();
    let cases = CASES;
    let opts = FitOptions {
        max_iterations: cfg.gn_iterations,
        adam_iterations: cfg.adam_iterations,
        prior_weight: cfg.prior_weight,
        huber: cfg.huber,
        tolerance: cfg.tolerance,
        map_prior: cfg.map_prior,
        ..Default::default()
    };
    // Per shape: [case][method] -> (chamfer, fit times, iterations, failures).
    type ShapeOut = Vec<Vec<(f64, Vec<f64>, Vec<f64>, usize)>>;
    let eval_shape = |inputs: &ShapeInputs,
                      fitter_nf: &mut Fitter,
                      fitter_ds: &mut Fitter|
     -> ShapeOut {
        let seed = inputs.seed;
        let gt = &inputs.gt;
        let mut out: ShapeOut = Vec::new();
        for sets in &inputs.cases {
            let mut row = Vec::new();
            for (_, model, gn) in methods.iter() {
                let fitter = if model.flow.is_some() {
                    &mut *fitter_nf
                } else {
                    &mut *fitter_ds
                };
                let mut per_view = Vec::new();
                let mut times = Vec::new();
                let mut iters = Vec::new();
                let mut fails = 0;
                for pts in sets {
                    if pts.is_empty() {
                        continue;
                    }
                    let t0 = std::time::Instant::now();
                    let r = if *gn {
                        fitter.fit_gn(model, pts, &[0.0; CODE_DIM], &Similarity::identity(), &opts)
                    } else {
                        fitter.fit_adam(
                            model,
                            pts,
                            &[0.0; CODE_DIM],
                            &Similarity::identity(),
                            &opts,
                        )
                    };
                    times.push(t0.elapsed().as_secs_f64() * 1e3);
                    iters.push(r.iterations as f64);
                    let mesh = crate::mesh::decoder_mesh(model, &r.code, cfg.resolution);
                    let mut s = mesh.sample_surface(cfg.chamfer_samples, seed ^ 0x5a);
                    if s.is_empty() {
                        fails += 1;
                        s = vec![[0.0; 3]];
                    }
                    per_view.push(chamfer_bidirectional(&s, gt) * 1000.0);
                }
                let c = per_view.iter().sum::<f64>() / per_view.len().max(1) as f64;
                row.push((c, times, iters, fails));
            }
            out.push(row);
        }
        out
    };
    // Shapes are independent: spread them over threads; results are gathered by shape index,
    // so the chamfer figures do not depend on the thread count (fit times do).
    let threads = cfg.threads.max(1);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let per_shape: Vec<(usize, ShapeOut)> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let eval_shape = &eval_shape;
                let done = &done;
                sc.spawn(move || {
                    let mut fnf = Fitter::new(nf, 1000);
                    let mut fds = Fitter::new(deepsdf, 1000);
                    let mut res = Vec::new();
                    for si in (t..inputs.len()).step_by(threads) {
                        res.push((si, eval_shape(&inputs[si], &mut fnf, &mut fds)));
                        done.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                    res
                })
            })
            .collect();
        let mut all: Vec<(usize, ShapeOut)> = Vec::new();
        for h in handles {
            while !h.is_finished() {
                progress(
                    done.load(std::sync::atomic::Ordering::Relaxed),
                    inputs.len(),
                );
                std::thread::sleep(std::time::Duration::from_millis(200));
            }
            all.extend(h.join().expect("bench thread panicked"));
        }
        all.sort_by_key(|r| r.0);
        all
    });
    progress(inputs.len(), inputs.len());
    let mut ch = vec![vec![Vec::new(); nm]; cases.len()];
    let mut times = vec![vec![Vec::new(); nm]; cases.len()];
    let mut iters = vec![vec![Vec::new(); nm]; cases.len()];
    let mut fails = vec![vec![0usize; nm]; cases.len()];
    for (_, out) in &per_shape {
        for ci in 0..cases.len() {
            for mi in 0..nm {
                let (c, t, it, f) = &out[ci][mi];
                ch[ci][mi].push(*c);
                times[ci][mi].extend_from_slice(t);
                iters[ci][mi].extend_from_slice(it);
                fails[ci][mi] += f;
            }
        }
    }
    let tables = cases
        .iter()
        .enumerate()
        .map(|(ci, (name, partial, _))| Table {
            case: name.to_string(),
            points_per_fit: if *partial { 50 } else { 1000 },
            rows: methods
                .iter()
                .enumerate()
                .map(|(mi, (m, _, _))| {
                    let (median, mean, std) = stats(&ch[ci][mi]);
                    Row {
                        method: m.to_string(),
                        median,
                        mean,
                        std,
                        median_fit_ms: stats(&times[ci][mi]).0,
                        median_iterations: stats(&iters[ci][mi]).0,
                        failures: fails[ci][mi],
                        per_shape: ch[ci][mi].clone(),
                    }
                })
                .collect(),
        })
        .collect();
    let timing = [1000usize, 50]
        .iter()
        .map(|&npts| {
            let cis: Vec<usize> = (0..cases.len())
                .filter(|&ci| (if cases[ci].1 { 50 } else { 1000 }) == npts)
                .collect();
            let pooled = |mi: usize, v: &Vec<Vec<Vec<f64>>>| -> Vec<f64> {
                cis.iter()
                    .flat_map(|&ci| v[ci][mi].iter().cloned())
                    .collect()
            };
            let adam_ms = methods
                .iter()
                .position(|m| m.0 == "DeepSDF-Adam")
                .map(|mi| stats(&pooled(mi, &times)).0);
            Timing {
                points_per_fit: npts,
                fits: pooled(0, &times).len(),
                methods: methods
                    .iter()
                    .enumerate()
                    .map(|(mi, (m, _, _))| {
                        let ms = stats(&pooled(mi, &times)).0;
                        let ratio = adam_ms.map_or(f64::NAN, |a| ms / a);
                        (m.to_string(), ms, stats(&pooled(mi, &iters)).0, ratio)
                    })
                    .collect(),
            }
        })
        .collect();
    BenchReport {
        config: BenchConfig {
            shapes: inputs.len(),
            ..cfg.clone()
        },
        source: String::new(),
        names: inputs.iter().map(|i| i.name.clone()).collect(),
        left_out: Vec::new(),
        tables,
        timing,
    }
}

fn bounds(p: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for q in p {
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    (lo, hi)
}

impl BenchReport {
    /// Markdown tables (chamfer x 1000; best median/mean/std of each table in bold).
    pub fn markdown(&self) -> String {
        let mut s = format!("\nShapes: {} ({}).\n", self.source, self.names.len());
        if !self.left_out.is_empty() {
            s += &format!("Left out ({}):\n", self.left_out.len());
            for w in &self.left_out {
                s += &format!("- {w}\n");
            }
        }
        s += "\n**Fit time** (median per fit over the clean, 1 % and 2 % cases, one run)\n\n";
        s += "| Points | Fits | Method | Median fit (ms) | Median iterations | vs DeepSDF-Adam |\n";
        s += "|---|---|---|---|---|---|\n";
        for t in &self.timing {
            for (m, ms, it, ratio) in &t.methods {
                s += &format!(
                    "| {} | {} | {m} | {ms:.2} | {it:.0} | {ratio:.3} |\n",
                    t.points_per_fit, t.fits
                );
            }
        }
        for t in &self.tables {
            s += &format!(
                "\n**{}** ({} points per fit, {} shapes)\n\n",
                t.case, t.points_per_fit, self.config.shapes
            );
            s += "| Method | Median | Mean | Std | Median fit (ms) | Median iterations | Failures |\n";
            s += "|---|---|---|---|---|---|---|\n";
            let best = |f: fn(&Row) -> f64| t.rows.iter().map(f).fold(f64::INFINITY, f64::min);
            let (bm, bmean, bstd) = (best(|r| r.median), best(|r| r.mean), best(|r| r.std));
            let fmt = |v: f64, b: f64| {
                if v == b {
                    format!("**{v:.4}**")
                } else {
                    format!("{v:.4}")
                }
            };
            for r in &t.rows {
                s += &format!(
                    "| {} | {} | {} | {} | {:.2} | {:.0} | {} |\n",
                    r.method,
                    fmt(r.median, bm),
                    fmt(r.mean, bmean),
                    fmt(r.std, bstd),
                    r.median_fit_ms,
                    r.median_iterations,
                    r.failures
                );
            }
        }
        s
    }

    /// CSV, one line per (case, method).
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "case,points_per_fit,method,median,mean,std,median_fit_ms,median_iterations,failures\n",
        );
        for t in &self.tables {
            for r in &t.rows {
                s += &format!(
                    "\"{}\",{},{},{:.6},{:.6},{:.6},{:.3},{},{}\n",
                    t.case,
                    t.points_per_fit,
                    r.method,
                    r.median,
                    r.mean,
                    r.std,
                    r.median_fit_ms,
                    r.median_iterations,
                    r.failures
                );
            }
        }
        s
    }
}
