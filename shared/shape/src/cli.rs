//! Command-line entry points the `nfslam` CLI wires in: `nfslam train shape` ([`TrainArgs`],
//! [`run`]), `nfslam bench shapes` ([`BenchArgs`], [`run_bench`]) and `nfslam fit shape`
//! ([`FitArgs`], [`run_fit`]).

use crate::data;
use crate::decoder::CODE_DIM;
use crate::model::{CONVENTIONS, ModelConfig, ModelKind, ShapeModel};
use crate::train::{DecoderTrainConfig, DecoderTrainer, FlowTrainConfig, ShapeSamples, train_flow};
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use nfslam_sim::vehicle::Split;
use std::path::PathBuf;

/// `nfslam train shape`: trains the NF-DeepSDF model, the DeepSDF baseline and the 64-d
/// DeepSDF model of the DSP-SLAM baseline (`--code-dims`).
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Output directory (gets `nf.*`, `deepsdf.*`, `deepsdf64.*`, `checkpoint*.*`,
    /// `recorded*.json`).
    #[arg(long, default_value = "target/shape-model")]
    pub out: PathBuf,
    /// Car CAD meshes to train on (`.ply` / `.obj`, repeatable): each directory's meshes are
    /// oriented, scaled, made solid and their outer surface sampled
    /// (`nfslam_mesh::prep::prepare_car`); meshes that cannot be used are skipped with their
    /// name and why (`OUT/manifest.json`).
    #[arg(long)]
    pub meshes: Vec<PathBuf>,
    /// `--meshes` are generic closed meshes used as they are (bounding-box normalization, ray
    /// parity), not car CAD meshes.
    #[arg(long)]
    pub generic_meshes: bool,
    /// Procedural training shapes (first N of the Train split); default 200 without
    /// `--meshes`, 0 with them (give both to mix).
    #[arg(long)]
    pub shapes: Option<usize>,
    /// Worker threads of the mesh preparation (the samples do not depend on it).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Samples per shape generated up front.
    #[arg(long, default_value_t = 8192)]
    pub samples: usize,
    /// Stage-1 steps.
    #[arg(long, default_value_t = 6000)]
    pub steps: usize,
    /// Decoder width.
    #[arg(long, default_value_t = 32)]
    pub width: usize,
    /// Shapes per batch.
    #[arg(long, default_value_t = 8)]
    pub batch_shapes: usize,
    /// Samples per shape per batch.
    #[arg(long, default_value_t = 1024)]
    pub batch_samples: usize,
    /// Stage-2 (flow) steps.
    #[arg(long, default_value_t = 600)]
    pub flow_steps: usize,
    /// Master seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Code dimensions to train, each its own stage-1 decoder on the same data: 16 gives the
    /// NF model and the 16-d DeepSDF baseline (`nf.*`, `deepsdf.*`), any other D a DeepSDF
    /// model `deepsdfD.*` (64: the DSP-SLAM baseline).
    #[arg(long, value_delimiter = ',', default_values_t = [16, 64])]
    pub code_dims: Vec<usize>,
    /// Checkpoint every N steps.
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: usize,
    /// Resume from `OUT/checkpoint.*` if it exists.
    #[arg(long)]
    pub resume: bool,
    /// Print a JSON summary.
    #[arg(long)]
    pub json: bool,
}

fn bar(len: u64, msg: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg:12} [{bar:40}] {pos}/{len} {per_sec} eta {eta} {prefix}",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    pb.set_message(msg.to_string());
    pb
}

/// Fixed probe points for the recorded SDF values of shipped weights.
pub fn probe_points() -> Vec<[f64; 3]> {
    (0..16)
        .map(|i| {
            let t = i as f64 * 0.7;
            [0.8 * t.sin(), 0.3 * (1.3 * t).cos(), 0.4 * (0.9 * t).sin()]
        })
        .collect()
}

/// Runs `nfslam train shape`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let clock = std::time::Instant::now();
    // Data: the procedural shapes first, then the meshes of each directory in file order.
    let shapes = args
        .shapes
        .unwrap_or(if args.meshes.is_empty() { 200 } else { 0 });
    let mut data: Vec<ShapeSamples> = Vec::new();
    if shapes > 0 {
        let pb = bar(shapes as u64, "shapes");
        for s in nfslam_sim::vehicle::split_seeds(Split::Train, shapes) {
            data.push(data::procedural_shape_samples(s, args.samples, args.seed));
            pb.inc(1);
        }
        pb.finish();
    }
    let mut manifest = Vec::new();
    let mut skipped: Vec<String> = Vec::new();
    let mut mesh_count = 0;
    for (di, dir) in args.meshes.iter().enumerate() {
        let seed = args.seed ^ (0x6d65_7368 + di as u64);
        let (mut s, m, left) = if args.generic_meshes {
            generic_mesh_samples(dir, args.samples, seed)?
        } else {
            let spec = data::MeshDirSpec {
                dir: dir.clone(),
                threads: args.threads,
                ..Default::default()
            };
            let pb = bar(0, "meshes");
            let r = data::mesh_dir_samples(&spec, args.samples, seed, |d, n| {
                pb.set_length(n as u64);
                pb.set_position(d as u64);
            })?;
            pb.finish();
            r
        };
        mesh_count += s.len();
        data.append(&mut s);
        manifest.extend(m);
        skipped.extend(left);
    }
    for why in &skipped {
        eprintln!("warning: {why}");
    }
    if !args.meshes.is_empty() {
        let json = serde_json::json!({
            "directories": args.meshes.iter().map(|d| d.display().to_string()).collect::<Vec<_>>(),
            "used": mesh_count,
            "meshes": manifest,
            "skipped": skipped,
        });
        std::fs::write(
            args.out.join("manifest.json"),
            serde_json::to_string_pretty(&json)? + "\n",
        )
        .with_context(|| format!("writing {}", args.out.join("manifest.json").display()))?;
    }
    anyhow::ensure!(
        !data.is_empty(),
        "nothing to train on: {} procedural shapes and no usable mesh in {} ({} skipped: {})",
        shapes,
        args.meshes
            .iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
        skipped.len(),
        skipped.join("; ")
    );
    let data_secs = clock.elapsed().as_secs_f64();
    anyhow::ensure!(
        !args.code_dims.is_empty()
            && args
                .code_dims
                .iter()
                .all(|&d| (1..=crate::decoder::MAX_CODE_DIM).contains(&d)),
        "--code-dims {:?}: each must be in 1..={}",
        args.code_dims,
        crate::decoder::MAX_CODE_DIM
    );
    let mut parts = Vec::new();
    if shapes > 0 {
        parts.push(format!(
            "procedural family (nfslam-sim), Train split, first {shapes} shapes"
        ));
    }
    for d in &args.meshes {
        parts.push(format!("meshes in {}", d.display()));
    }
    let source = format!(
        "{}{}",
        parts.join(" + "),
        if args.meshes.is_empty() {
            String::new()
        } else {
            format!(" ({mesh_count} meshes used, {} skipped)", skipped.len())
        }
    );
    let command = format!(
        "nfslam train shape --shapes {shapes}{} --samples {} --steps {} --width {} --batch-shapes {} --batch-samples {} --flow-steps {} --seed {} --code-dims {}",
        args.meshes
            .iter()
            .map(|d| format!(" --meshes {}", d.display()))
            .collect::<String>()
            + if args.generic_meshes {
                " --generic-meshes"
            } else {
                ""
            },
        args.samples,
        args.steps,
        args.width,
        args.batch_shapes,
        args.batch_samples,
        args.flow_steps,
        args.seed,
        args.code_dims
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(",")
    );
    let probes = probe_points();
    let mut summary = Vec::new();
    for &cd in &args.code_dims {
        let t_dim = clock.elapsed().as_secs_f64();
        // Stage 1 at this code dimension.
        let (tr, config) = train_decoder(&args, &data, cd)?;
        let stage1_secs = clock.elapsed().as_secs_f64() - t_dim;
        let l1 = tr.mean_l1(&data);
        let codes = tr.codes.clone();
        let sigma = (codes.iter().flatten().map(|v| v * v).sum::<f64>()
            / (codes.len() * cd).max(1) as f64)
            .sqrt();
        let base = ModelConfig {
            format: "nfslam-shape/1".into(),
            kind: ModelKind::Deepsdf,
            width: args.width,
            code_dim: cd,
            n_layers: crate::decoder::N_LAYERS,
            skip_layer: crate::decoder::SKIP_LAYER,
            clamp: config.clamp,
            flow_layers: 0,
            flow_reflections: 0,
            flow_kernels: 0,
            code_sigma: sigma,
            conventions: CONVENTIONS.into(),
            training: serde_json::Value::Null,
        };
        if cd != CODE_DIM {
            // A DeepSDF model only (the flow is 16-d): `deepsdf{cd}.*`.
            let name = format!("deepsdf{cd}");
            let ds = ShapeModel {
                config: ModelConfig {
                    training: serde_json::json!({
                        "command": command,
                        "source": source,
                        "decoder": config,
                        "final_mean_clamped_l1": l1,
                        "stage1_seconds": stage1_secs,
                    }),
                    ..base
                },
                decoder: tr.decoder.clone(),
                flow: None,
                codes,
            };
            ds.save(&args.out.join(&name))?;
            let rec = serde_json::json!({
                "points": probes,
                "code_index": 0,
                "sdf": ds.decoder.sdf(&probes, &ds.codes[0]),
            });
            std::fs::write(
                args.out.join(format!("recorded_{name}.json")),
                serde_json::to_string_pretty(&rec)? + "\n",
            )?;
            summary.push(serde_json::json!({"model": name, "code_dim": cd, "stage1_s": stage1_secs, "mean_l1": l1, "code_sigma": sigma}));
            continue;
        }
        // Stage 2: the flow on the 16-d codes.
        let fcfg = FlowTrainConfig {
            steps: args.flow_steps,
            seed: args.seed ^ 0xf10,
            ..Default::default()
        };
        let pb = bar(args.flow_steps as u64, "flow");
        let codes16: Vec<[f64; CODE_DIM]> = codes
            .iter()
            .map(|c| c.as_slice().try_into().expect("16-d code"))
            .collect();
        let flow = train_flow(&codes16, &fcfg, |_, nll| {
            pb.inc(1);
            pb.set_prefix(format!("nll {nll:.3}"));
        });
        pb.finish();
        let (nll, _) = crate::train::flow_nll_and_grad(&flow, &codes16);
        let training = serde_json::json!({
            "command": command,
            "source": source,
            "decoder": config,
            "flow": fcfg,
            "final_mean_clamped_l1": l1,
            "final_flow_nll": nll,
            "stage1_seconds": stage1_secs,
        });
        let nf = ShapeModel {
            config: ModelConfig {
                kind: ModelKind::Nf,
                flow_layers: fcfg.layers,
                flow_reflections: fcfg.reflections,
                flow_kernels: fcfg.kernels,
                training: training.clone(),
                ..base.clone()
            },
            decoder: tr.decoder.clone(),
            flow: Some(flow),
            codes: codes.clone(),
        };
        nf.save(&args.out.join("nf"))?;
        let ds = ShapeModel {
            config: ModelConfig { training, ..base },
            decoder: tr.decoder.clone(),
            flow: None,
            codes,
        };
        ds.save(&args.out.join("deepsdf"))?;
        // Recorded values for the reproduction test.
        let rec = serde_json::json!({
            "points": probes,
            "code_index": 0,
            "sdf": nf.decoder.sdf(&probes, &nf.codes[0]),
            "w_of_code0": nf.flow.as_ref().map(|f| {
                let c0: &[f64; CODE_DIM] = nf.codes[0].as_slice().try_into().expect("16-d");
                f.inverse(c0).to_vec()
            }),
        });
        std::fs::write(
            args.out.join("recorded.json"),
            serde_json::to_string_pretty(&rec)? + "\n",
        )?;
        summary.push(serde_json::json!({"model": "nf+deepsdf", "code_dim": cd, "stage1_s": stage1_secs, "mean_l1": l1, "flow_nll": nll, "code_sigma": sigma}));
    }
    let total = clock.elapsed().as_secs_f64();
    if args.json {
        println!(
            "{}",
            serde_json::json!({"data_s": data_secs, "total_s": total, "models": summary})
        );
    } else {
        println!(
            "trained in {total:.0} s (data {data_secs:.0} s); wrote {}",
            args.out.display()
        );
        for m in &summary {
            println!("  {m}");
        }
    }
    Ok(())
}

/// Samples of generic meshes (`--generic-meshes`): every readable mesh with triangles, in file
/// order; the others are skipped with their name and why.
fn generic_mesh_samples(
    dir: &std::path::Path,
    samples: usize,
    seed: u64,
) -> anyhow::Result<(
    Vec<ShapeSamples>,
    Vec<nfslam_mesh::prep::ManifestEntry>,
    Vec<String>,
)> {
    let files = data::mesh_files(dir)?;
    let mut out = Vec::new();
    let mut skipped = Vec::new();
    for (i, f) in files.iter().enumerate() {
        match nfslam_mesh::Mesh::read(f) {
            Ok(m) if m.triangles.is_empty() || m.area().is_nan() || m.area() <= 0.0 => {
                skipped.push(format!("{}: skipped: no triangles with area", f.display()))
            }
            Ok(m) => out.push(data::mesh_samples(&m, samples, seed ^ i as u64)),
            Err(e) => skipped.push(format!("{}: skipped: {e}", f.display())),
        }
    }
    Ok((out, Vec::new(), skipped))
}

/// Stage 1 at code dimension `cd` (resuming from `OUT/checkpoint[cd].*` with `--resume`):
/// the trained state and its configuration.
fn train_decoder(
    args: &TrainArgs,
    data: &[ShapeSamples],
    cd: usize,
) -> anyhow::Result<(DecoderTrainer, DecoderTrainConfig)> {
    let ck = if cd == CODE_DIM {
        args.out.join("checkpoint")
    } else {
        args.out.join(format!("checkpoint{cd}"))
    };
    let config = DecoderTrainConfig {
        width: args.width,
        code_dim: cd,
        steps: args.steps,
        shapes_per_batch: args.batch_shapes,
        samples_per_shape: args.batch_samples,
        seed: args.seed,
        ..Default::default()
    };
    let mut tr = if args.resume && ck.with_extension("json").exists() {
        let t = DecoderTrainer::load_checkpoint(&ck)?;
        anyhow::ensure!(
            t.config == config && t.codes.len() == data.len(),
            "{}: checkpoint was written with a different configuration",
            ck.with_extension("json").display()
        );
        t
    } else {
        DecoderTrainer::new(config.clone(), data.len())
    };
    let pb = bar(args.steps as u64, &format!("decoder {cd}-d"));
    pb.set_position(tr.step as u64);
    let mut avg = f64::NAN;
    while tr.step < args.steps {
        let l = tr.train_step(data);
        avg = if avg.is_nan() {
            l
        } else {
            0.98 * avg + 0.02 * l
        };
        pb.inc(1);
        if tr.step % 50 == 0 {
            pb.set_prefix(format!("loss {avg:.5}"));
        }
        if tr.step % args.checkpoint_every == 0 || tr.step == args.steps {
            tr.save_checkpoint(&ck)?;
        }
    }
    pb.finish();
    Ok((tr, config))
}

/// `nfslam bench shapes`: Tables I/II analogues on held-out procedural shapes or car meshes.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// NF model base path (default: the shipped `shared/shape/weights/nf`).
    #[arg(long)]
    pub nf: Option<PathBuf>,
    /// DeepSDF baseline base path (default: the shipped `shared/shape/weights/deepsdf`).
    #[arg(long)]
    pub deepsdf: Option<PathBuf>,
    /// Held-out shapes.
    #[arg(long, default_value_t = 10)]
    pub shapes: usize,
    /// Marching cubes resolution.
    #[arg(long, default_value_t = 32)]
    pub resolution: usize,
    /// Adam iterations.
    #[arg(long, default_value_t = 100)]
    pub adam_iterations: usize,
    /// Worker threads over shapes (chamfers are identical for any count; fit times are not).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Prior weight lambda of every fit.
    #[arg(long, default_value_t = 1e-6)]
    pub prior_weight: f64,
    /// Gauss-Newton convergence tolerance (relative decrease of the objective).
    #[arg(long, default_value_t = crate::fit::FitOptions::default().tolerance)]
    pub tolerance: f64,
    /// Gauss-Newton evaluation cap per fit.
    #[arg(long, default_value_t = crate::fit::FitOptions::default().max_iterations)]
    pub gn_iterations: usize,
    /// Keep --prior-weight fixed (the session-2 protocol) instead of the MAP weight lambda =
    /// sigma_r^2 / N set after a first convergence with --prior-weight.
    #[arg(long)]
    pub fixed_prior: bool,
    /// Gauss-Newton rows only (quick sweeps).
    #[arg(long)]
    pub gn_only: bool,
    /// The multi-view bench instead (`bench_views`: rendered views, Q = 1, 3, 5, one row per
    /// configuration with 3D IoU and chamfer; writes `views.md`, `views.csv`).
    #[arg(long)]
    pub views: bool,
    /// `--views`: the 64-d DeepSDF model of the `dsp*` rows (default: the shipped
    /// `shared/shape/weights/deepsdf64`).
    #[arg(long)]
    pub deepsdf64: Option<PathBuf>,
    /// `--views`: the split of the shapes (`test`, or `val` for tuning).
    #[arg(long, default_value = "test")]
    pub split: String,
    /// `--views`: the rows (configuration names, `nf-adam` for `nf` minimised by Adam).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "nf,nf-mask,surface,dsp,dsp-stereo,nf-adam"
    )]
    pub rows: Vec<String>,
    /// `--views`: skip the speed comparison of the sampling modes.
    #[arg(long)]
    pub no_speed: bool,
    /// Car CAD meshes to bench on instead of the procedural Test split (all meshes of each
    /// directory, repeatable; held out from training): prepared as for training, ground truth
    /// and complete points on the outer surface, partial views ray cast against the mesh.
    /// Meshes that cannot be used are left out with their name and why.
    #[arg(long)]
    pub meshes: Vec<PathBuf>,
    /// Write Markdown and CSV here (`shapes.md`, `shapes.csv`).
    #[arg(long, default_value = "target/bench-shapes")]
    pub out: PathBuf,
    /// Print the report as JSON instead of Markdown.
    #[arg(long)]
    pub json: bool,
}

/// Runs `nfslam bench shapes`.
pub fn run_bench(args: BenchArgs) -> anyhow::Result<()> {
    let nf = ShapeModel::load(&args.nf.clone().unwrap_or_else(ShapeModel::default_nf_path))?;
    if args.views {
        let dsp = ShapeModel::load(
            &args
                .deepsdf64
                .clone()
                .unwrap_or_else(ShapeModel::default_deepsdf64_path),
        )?;
        let cfg = crate::bench_views::ViewsBenchConfig {
            shapes: args.shapes,
            split: args.split.clone(),
            resolution: args.resolution,
            rows: args.rows.clone(),
            speed: !args.no_speed,
            ..Default::default()
        };
        let pb = bar(args.shapes as u64, "shapes");
        let report =
            crate::bench_views::run_views_bench(&nf, &dsp, &cfg, |d, _| pb.set_position(d as u64))
                .map_err(anyhow::Error::msg)?;
        pb.finish();
        std::fs::create_dir_all(&args.out)
            .with_context(|| format!("creating {}", args.out.display()))?;
        std::fs::write(args.out.join("views.md"), report.markdown())?;
        std::fs::write(args.out.join("views.csv"), report.csv())?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&report)?);
        } else {
            println!("{}", report.markdown());
        }
        return Ok(());
    }
    let ds = ShapeModel::load(
        &args
            .deepsdf
            .clone()
            .unwrap_or_else(ShapeModel::default_deepsdf_path),
    )?;
    let cfg = crate::bench::BenchConfig {
        shapes: args.shapes,
        resolution: args.resolution,
        adam_iterations: args.adam_iterations,
        threads: args.threads,
        prior_weight: args.prior_weight,
        adam: !args.gn_only,
        tolerance: args.tolerance,
        gn_iterations: args.gn_iterations,
        map_prior: !args.fixed_prior,
        ..Default::default()
    };
    let report = if args.meshes.is_empty() {
        let pb = bar(args.shapes as u64, "shapes");
        let r = crate::bench::run_shapes_bench(&nf, &ds, &cfg, |d, _| pb.set_position(d as u64));
        pb.finish();
        r
    } else {
        let mut inputs = Vec::new();
        let mut left_out = Vec::new();
        for dir in &args.meshes {
            let spec = data::MeshDirSpec {
                dir: dir.clone(),
                threads: args.threads.max(2),
                ..Default::default()
            };
            let pb = bar(0, "meshes");
            let prepared = data::map_mesh_dir(
                &spec,
                |i, p| {
                    crate::bench::mesh_shape_inputs(
                        p,
                        cfg.chamfer_samples,
                        0x6d65_7368 ^ (i as u64).wrapping_mul(0x9e37_79b9),
                    )
                },
                |d, n| {
                    pb.set_length(n as u64);
                    pb.set_position(d as u64);
                },
            )?;
            pb.finish();
            for r in prepared {
                match r {
                    data::Prepared::Used(v, _) => inputs.push(v),
                    data::Prepared::NotSolid(e) => {
                        left_out.push(format!("{}: left out: {}", e.file, e.warnings.join("; ")))
                    }
                    data::Prepared::Skipped(why) => left_out.push(format!("left out: {why}")),
                }
            }
        }
        for why in &left_out {
            eprintln!("warning: {why}");
        }
        anyhow::ensure!(
            !inputs.is_empty(),
            "no usable mesh in {} ({} left out: {})",
            args.meshes
                .iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            left_out.len(),
            left_out.join("; ")
        );
        let pb = bar(inputs.len() as u64, "shapes");
        let mut r = crate::bench::run_shapes_bench_on(&nf, &ds, &cfg, &inputs, |d, _| {
            pb.set_position(d as u64)
        });
        pb.finish();
        r.source = format!(
            "car meshes in {} (outer surface; partial views ray cast)",
            args.meshes
                .iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
        r.left_out = left_out;
        r
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    std::fs::write(args.out.join("shapes.md"), report.markdown())?;
    std::fs::write(args.out.join("shapes.csv"), report.csv())?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{}", report.markdown());
    }
    Ok(())
}

/// `nfslam fit shape`: fits a vehicle to a point cloud (lidar users, or to check a fit by
/// hand) and writes its code, pose and mesh.
#[derive(Debug, Clone, clap::Args)]
pub struct FitArgs {
    /// The cloud: `.ply` (vertices), `.xyz` / `.txt` (x y z per line) or a KITTI velodyne
    /// `.bin`.
    pub input: PathBuf,
    /// The vehicle's 3D box in the cloud's frame (7 comma-separated numbers, e.g. `--box
    /// -4.2,1.0,-0.9,4.1,1.7,1.5,0.3`; see `--frame`); without it the
    /// cloud is taken as the vehicle in its object frame and the box is its bounds.
    #[arg(
        long = "box",
        value_delimiter = ',',
        num_args = 1,
        allow_hyphen_values = true
    )]
    pub bbox: Option<Vec<f64>>,
    /// Frame of the cloud and the box: `velodyne` (x forward, y left, z up; box `x,y,z,l,w,h,
    /// yaw` with the centre and the yaw about z), `camera` (KITTI camera; box as a label_02
    /// line: `x,y,z,h,w,l,ry` with the bottom centre), `object` (x forward, y down, z left;
    /// box `x,y,z,l,h,w,0`). Default: velodyne for `.bin`, object otherwise.
    #[arg(long, value_enum)]
    pub frame: Option<crate::pointcloud::CloudFrame>,
    /// Configuration (`surface` fits points only; the others need views).
    #[arg(long, default_value = "surface")]
    pub config: crate::object::Config,
    /// Model base path (default: the shipped NF model, or the 64-d DeepSDF for `dsp*`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Points inside the box widened by this factor (and 0.2 m) are fitted.
    #[arg(long, default_value_t = 1.1)]
    pub margin: f64,
    /// At most this many points (evenly subsampled).
    #[arg(long, default_value_t = 1000)]
    pub max_points: usize,
    /// Marching-cubes resolution of the mesh.
    #[arg(long, default_value_t = 64)]
    pub resolution: usize,
    /// Output directory (`fit.json`, `mesh.ply` in the cloud's frame, `mesh_object.ply` in the
    /// object frame, metres).
    #[arg(long, default_value = "target/fit-shape")]
    pub out: PathBuf,
}

/// Runs `nfslam fit shape`.
pub fn run_fit(args: FitArgs) -> anyhow::Result<()> {
    use crate::pointcloud::{CloudFrame, box_pose, crop_to_box, read_points};
    let all = read_points(&args.input).map_err(anyhow::Error::msg)?;
    let is_bin = args
        .input
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("bin"));
    let frame = args.frame.unwrap_or(if is_bin {
        CloudFrame::Velodyne
    } else {
        CloudFrame::Object
    });
    let finite: Vec<[f64; 3]> = all
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .copied()
        .collect();
    anyhow::ensure!(
        !finite.is_empty(),
        "{}: no finite points (of {})",
        args.input.display(),
        all.len()
    );
    let bbox: [f64; 7] = match &args.bbox {
        Some(b) => b.as_slice().try_into().map_err(|_| {
            anyhow::anyhow!(
                "--box takes 7 comma-separated numbers, got {}: {b:?}",
                b.len()
            )
        })?,
        None => {
            anyhow::ensure!(
                frame == CloudFrame::Object,
                "--box is needed for a {frame:?} cloud (the vehicle is only part of it)"
            );
            let mut lo = [f64::INFINITY; 3];
            let mut hi = [f64::NEG_INFINITY; 3];
            for p in &finite {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
            [
                0.5 * (lo[0] + hi[0]),
                0.5 * (lo[1] + hi[1]),
                0.5 * (lo[2] + hi[2]),
                hi[0] - lo[0],
                hi[1] - lo[1],
                hi[2] - lo[2],
                0.0,
            ]
        }
    };
    let (t_wo, half) = box_pose(frame, &bbox)
        .ok_or_else(|| anyhow::anyhow!("--box {bbox:?}: not a box with positive dimensions"))?;
    let mut pts = crop_to_box(&finite, &t_wo, half, args.margin, 0.2);
    anyhow::ensure!(
        !pts.is_empty(),
        "{}: none of its {} points lies in the box",
        args.input.display(),
        finite.len()
    );
    if pts.len() > args.max_points.max(1) {
        let (n, m) = (pts.len(), args.max_points.max(1));
        pts = (0..m).map(|k| pts[k * n / m]).collect();
    }
    let model_path = args.model.clone().unwrap_or_else(|| {
        if args.config.model_kind() == ModelKind::Deepsdf {
            ShapeModel::default_deepsdf64_path()
        } else {
            ShapeModel::default_nf_path()
        }
    });
    let model = ShapeModel::load(&model_path)?;
    let problem = crate::object::ObjectProblem {
        points: pts.clone(),
        lidar_points: pts.clone(),
        t_world_object: t_wo,
        ..Default::default()
    };
    let opts = crate::object::ObjectFitOptions::for_config(args.config);
    let fit = crate::object::fit_object(&model, &problem, &opts)
        .with_context(|| format!("fitting {}", args.input.display()))?;
    let mesh = crate::mesh::decoder_mesh(&model, &fit.code, args.resolution);
    anyhow::ensure!(
        !mesh.triangles.is_empty(),
        "the fitted code has no surface (status {:?}, cost {:.3e})",
        fit.status,
        fit.final_cost
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let t = &fit.t_world_object;
    let mut in_cloud = mesh.clone();
    for v in &mut in_cloud.vertices {
        *v = t.apply(*v);
    }
    in_cloud.normals.clear();
    in_cloud.write_ply(&args.out.join("mesh.ply"))?;
    let mut in_object = mesh.clone();
    for v in &mut in_object.vertices {
        *v = [v[0] * t.scale, v[1] * t.scale, v[2] * t.scale];
    }
    in_object.write_ply(&args.out.join("mesh_object.ply"))?;
    let (lo, hi) = in_object.bounds();
    let json = serde_json::json!({
        "input": args.input.display().to_string(),
        "frame": format!("{frame:?}").to_lowercase(),
        "config": fit.config.name(),
        "model": model_path.display().to_string(),
        "points_fitted": pts.len(),
        "latent": fit.latent,
        "code": fit.code,
        "t_world_object": {
            "rotation": t.rotation,
            "translation": t.translation,
            "scale": t.scale,
            "convention": "x_cloud = scale * R q + t, q in the normalised object frame (x forward, y down, z left)",
        },
        "mesh_box_object_frame": {"min": lo, "max": hi},
        "status": format!("{:?}", fit.status),
        "iterations": fit.iterations,
        "initial_cost": fit.initial_cost,
        "final_cost": fit.final_cost,
        "costs": {"surface": fit.costs.surface, "prior": fit.costs.prior},
    });
    std::fs::write(
        args.out.join("fit.json"),
        serde_json::to_string_pretty(&json)? + "\n",
    )?;
    println!(
        "{}: {} points fitted ({:?}, {} evaluations, cost {:.3e} -> {:.3e}); wrote {}",
        args.input.display(),
        pts.len(),
        fit.status,
        fit.iterations,
        fit.initial_cost,
        fit.final_cost,
        args.out.display()
    );
    Ok(())
}
