//! Command-line entry points the `nfslam` CLI wires in: `nfslam train shape` ([`TrainArgs`],
//! [`run`]) and `nfslam bench shapes` ([`BenchArgs`], [`run_bench`]).

use crate::data;
use crate::decoder::CODE_DIM;
use crate::model::{CONVENTIONS, ModelConfig, ModelKind, ShapeModel};
use crate::train::{DecoderTrainConfig, DecoderTrainer, FlowTrainConfig, ShapeSamples, train_flow};
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use nfslam_sim::vehicle::Split;
use std::path::PathBuf;

/// `nfslam train shape`: trains the NF-DeepSDF model and the DeepSDF baseline.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Output directory (gets `nf.*`, `deepsdf.*`, `checkpoint.*`, `recorded.json`).
    #[arg(long, default_value = "target/shape-model")]
    pub out: PathBuf,
    /// Train on a directory of user meshes (.obj/.ply) instead of the procedural family.
    #[arg(long)]
    pub meshes: Option<PathBuf>,
    /// Procedural training shapes (first N of the Train split).
    #[arg(long, default_value_t = 200)]
    pub shapes: usize,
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
    // Data.
    let data: Vec<ShapeSamples> = match &args.meshes {
        Some(dir) => {
            let files = data::mesh_files(dir)?;
            anyhow::ensure!(
                !files.is_empty(),
                "{}: no .obj or .ply files",
                dir.display()
            );
            let pb = bar(files.len() as u64, "meshes");
            let mut out = Vec::new();
            for (i, f) in files.iter().enumerate() {
                let m = nfslam_mesh::Mesh::read(f)?;
                anyhow::ensure!(
                    !m.triangles.is_empty(),
                    "{}: mesh has no triangles",
                    f.display()
                );
                out.push(data::mesh_samples(&m, args.samples, args.seed ^ i as u64));
                pb.inc(1);
            }
            pb.finish();
            out
        }
        None => {
            let pb = bar(args.shapes as u64, "shapes");
            let seeds = nfslam_sim::vehicle::split_seeds(Split::Train, args.shapes);
            let out = seeds
                .iter()
                .map(|&s| {
                    let r = data::procedural_shape_samples(s, args.samples, args.seed);
                    pb.inc(1);
                    r
                })
                .collect();
            pb.finish();
            out
        }
    };
    let data_secs = clock.elapsed().as_secs_f64();
    // Stage 1.
    let ck = args.out.join("checkpoint");
    let config = DecoderTrainConfig {
        width: args.width,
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
    let pb = bar(args.steps as u64, "decoder");
    pb.set_position(tr.step as u64);
    let mut avg = f64::NAN;
    while tr.step < args.steps {
        let l = tr.train_step(&data);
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
    let stage1_secs = clock.elapsed().as_secs_f64() - data_secs;
    let l1 = tr.mean_l1(&data);
    // Stage 2.
    let fcfg = FlowTrainConfig {
        steps: args.flow_steps,
        seed: args.seed ^ 0xf10,
        ..Default::default()
    };
    let pb = bar(args.flow_steps as u64, "flow");
    let codes = tr.codes.clone();
    let flow = train_flow(&codes, &fcfg, |_, nll| {
        pb.inc(1);
        pb.set_prefix(format!("nll {nll:.3}"));
    });
    pb.finish();
    let (nll, _) = crate::train::flow_nll_and_grad(&flow, &codes);
    let sigma = (codes.iter().flatten().map(|v| v * v).sum::<f64>()
        / (codes.len() * CODE_DIM).max(1) as f64)
        .sqrt();
    let source = match &args.meshes {
        Some(d) => format!("meshes in {}", d.display()),
        None => format!(
            "procedural family (nfslam-sim), Train split, first {} shapes",
            args.shapes
        ),
    };
    let training = serde_json::json!({
        "command": format!(
            "nfslam train shape --shapes {} --samples {} --steps {} --width {} --batch-shapes {} --batch-samples {} --flow-steps {} --seed {}",
            args.shapes, args.samples, args.steps, args.width, args.batch_shapes, args.batch_samples, args.flow_steps, args.seed
        ),
        "source": source,
        "decoder": config,
        "flow": fcfg,
        "final_mean_clamped_l1": l1,
        "final_flow_nll": nll,
    });
    let base = ModelConfig {
        format: "nfslam-shape/1".into(),
        kind: ModelKind::Nf,
        width: args.width,
        code_dim: CODE_DIM,
        n_layers: crate::decoder::N_LAYERS,
        skip_layer: crate::decoder::SKIP_LAYER,
        clamp: config.clamp,
        flow_layers: fcfg.layers,
        flow_reflections: fcfg.reflections,
        flow_kernels: fcfg.kernels,
        code_sigma: sigma,
        conventions: CONVENTIONS.into(),
        training,
    };
    let nf = ShapeModel {
        config: base.clone(),
        decoder: tr.decoder.clone(),
        flow: Some(flow),
        codes: codes.clone(),
    };
    nf.save(&args.out.join("nf"))?;
    let ds = ShapeModel {
        config: ModelConfig {
            kind: ModelKind::Deepsdf,
            flow_layers: 0,
            flow_reflections: 0,
            flow_kernels: 0,
            ..base
        },
        decoder: tr.decoder.clone(),
        flow: None,
        codes,
    };
    ds.save(&args.out.join("deepsdf"))?;
    // Recorded values for the reproduction test.
    let probes = probe_points();
    let rec = serde_json::json!({
        "points": probes,
        "code_index": 0,
        "sdf": nf.decoder.sdf(&probes, &nf.codes[0]),
        "w_of_code0": nf.flow.as_ref().map(|f| f.inverse(&nf.codes[0]).to_vec()),
    });
    std::fs::write(
        args.out.join("recorded.json"),
        serde_json::to_string_pretty(&rec)? + "\n",
    )?;
    let total = clock.elapsed().as_secs_f64();
    if args.json {
        println!(
            "{}",
            serde_json::json!({"data_s": data_secs, "stage1_s": stage1_secs, "total_s": total, "mean_l1": l1, "flow_nll": nll, "code_sigma": sigma})
        );
    } else {
        println!(
            "trained in {total:.0} s (data {data_secs:.0} s, decoder {stage1_s:.0} s); mean clamped L1 {l1:.5}, flow NLL {nll:.3}, code sigma {sigma:.4}; wrote {}",
            args.out.display(),
            stage1_s = stage1_secs
        );
    }
    Ok(())
}

/// `nfslam bench shapes`: Tables I/II analogues on held-out procedural shapes.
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
    let pb = bar(args.shapes as u64, "shapes");
    let report = crate::bench::run_shapes_bench(&nf, &ds, &cfg, |d, _| pb.set_position(d as u64));
    pb.finish();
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
