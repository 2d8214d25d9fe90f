//! `nfslam eval sim [--preset kitti-like] [--frames N] [--json]`: renders (or reuses) a synthetic
//! sequence, runs the front-end and the tracker, and evaluates the trajectory; with loop
//! closing and, for comparison in the same run, without it.

use std::path::PathBuf;

use serde::Serialize;

use super::{
    RunReport, cached_observations, cached_observations_in, ensure_sequence, run_tracker_with,
    write_trajectory,
};

/// Arguments of `nfslam eval sim`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Simulator preset (small, kitti-like, loop).
    #[arg(long, default_value = "kitti-like")]
    pub preset: String,
    /// Frames (default: the preset's).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Seed of the simulated world.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Directory where sequences and extracted features are cached.
    #[arg(long, default_value = "target/sim-eval")]
    pub cache: PathBuf,
    /// Also run without loop closing and report both.
    #[arg(long)]
    pub compare_loop_closing: bool,
    /// Frames after which local mapping is applied (0: synchronous; default: the
    /// tracker's, 3).
    #[arg(long)]
    pub mapping_delay: Option<u64>,
    /// Run on this KITTI-layout directory with a `poses.txt` ground truth (real or rendered)
    /// instead of a preset; its features are cached in `--cache`.
    #[arg(long)]
    pub sequence: Option<PathBuf>,
    /// Override the tracker's far stereo points per keyframe (`TrackerParams::min_new_points`).
    #[arg(long)]
    pub min_new_points: Option<usize>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The output of `nfslam eval sim`.
#[derive(Debug, Serialize)]
pub struct Output {
    /// Preset.
    pub preset: String,
    /// Sequence directory.
    pub sequence: PathBuf,
    /// The run with loop closing (the system as shipped).
    pub run: RunReport,
    /// The same observations without loop closing, when asked for.
    pub without_loop_closing: Option<RunReport>,
}

fn bar(msg: &'static str) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(0);
    b.set_style(
        indicatif::ProgressStyle::with_template("{msg:10} {bar:40} {pos}/{len} {eta}")
            .expect("valid template"),
    );
    b.set_message(msg);
    b
}

/// Runs `nfslam eval sim`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let progress = |b: &indicatif::ProgressBar, i: usize, n: usize| {
        b.set_length(n as u64);
        b.set_position(i as u64);
    };
    let (dir, out_dir, seq, obs) = match &args.sequence {
        Some(dir) => {
            let name = dir
                .file_name()
                .map_or("sequence".into(), |n| n.to_string_lossy().into_owned());
            let out_dir = args.cache.join(format!("sequence-{name}"));
            std::fs::create_dir_all(&out_dir)?;
            let b = bar("features");
            let (seq, obs) =
                cached_observations_in(dir, &out_dir.join("observations.bin"), |i, n| {
                    progress(&b, i, n)
                })?;
            b.finish_and_clear();
            (dir.clone(), out_dir, seq, obs)
        }
        None => {
            let b = bar("render");
            let dir =
                ensure_sequence(&args.preset, args.frames, args.seed, &args.cache, |i, n| {
                    progress(&b, i, n)
                })?;
            b.finish_and_clear();
            let b = bar("features");
            let (seq, obs) = cached_observations(&dir, |i, n| progress(&b, i, n))?;
            b.finish_and_clear();
            (dir.clone(), dir, seq, obs)
        }
    };
    let gt = nfslam_kitti::read_poses(&dir.join("poses.txt"))?;
    let track = |lc: bool| -> anyhow::Result<RunReport> {
        let b = bar("tracking");
        let mut params = crate::tracker::TrackerParams::new(seq.camera);
        params.loop_closing = lc;
        if let Some(d) = args.mapping_delay {
            params.mapping_delay = d;
        }
        if let Some(n) = args.min_new_points {
            params.min_new_points = n;
        }
        let r = run_tracker_with(params, &obs, &gt, |i, n| progress(&b, i, n))?;
        b.finish_and_clear();
        let name = if lc {
            "estimate.txt"
        } else {
            "estimate_no_loop.txt"
        };
        write_trajectory(&out_dir.join(name), &r.estimate)?;
        Ok(r)
    };
    let run = track(true)?;
    let without = if args.compare_loop_closing {
        Some(track(false)?)
    } else {
        None
    };
    let out = Output {
        preset: if args.sequence.is_some() {
            "sequence".into()
        } else {
            args.preset
        },
        sequence: dir,
        run,
        without_loop_closing: without,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!("sequence {}", out.sequence.display());
    for r in std::iter::once(&out.run).chain(out.without_loop_closing.iter()) {
        println!(
            "loop closing {}, mapping delay {}: frames {} lost {} keyframes {} points {} loops {} (implausible rejected {}) relocalisations {}; ATE {:.3} m over {:.1} m ({:.3} %), length {:+.3} %, Sim3 scale {:.4}, t_rel {} %, r_rel {} deg/100m, tracking median {:.1} ms p99 {:.1} ms, keyframe frames {} median {:.1} ms p90 {:.1} ms",
            if r.loop_closing { "on" } else { "off" },
            r.mapping_delay,
            r.frames,
            r.lost_frames,
            r.keyframes,
            r.map_points,
            r.loops_closed,
            r.stats.loops_rejected,
            r.relocalisations,
            r.ate_rmse_m,
            r.path_length_m,
            r.ate_percent_of_path,
            r.length_error_percent,
            r.sim3_scale,
            r.t_rel_percent.map_or("-".into(), |v| format!("{v:.3}")),
            r.r_rel_deg_per_100m
                .map_or("-".into(), |v| format!("{v:.4}")),
            r.tracking_median_ms,
            r.tracking_p99_ms,
            r.keyframe_frames,
            r.keyframe_median_ms,
            r.keyframe_p90_ms
        );
    }
    Ok(())
}

/// Arguments of `nfslam eval disparity`.
#[derive(Debug, clap::Args)]
pub struct DisparityArgs {
    /// Simulator preset (small, kitti-like, loop, highway).
    #[arg(long, default_value = "highway")]
    pub preset: String,
    /// Frames to measure.
    #[arg(long, default_value_t = 10)]
    pub frames: usize,
    /// Measure every `step`-th frame of the preset's trajectory.
    #[arg(long, default_value_t = 10)]
    pub step: usize,
    /// Seed of the simulated world.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Also write every sample as CSV (frame,x,y,octave,d_est,d_true).
    #[arg(long)]
    pub samples: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `nfslam eval disparity`: the front-end's stereo disparities against the rendered
/// ground truth, binned by disparity ([`super::disparity`]).
pub fn run_disparity(args: DisparityArgs) -> anyhow::Result<()> {
    let b = bar("frames");
    let r = super::disparity::measure_preset(
        &args.preset,
        args.seed,
        args.frames,
        args.step,
        |i, n| {
            b.set_length(n as u64);
            b.set_position(i as u64);
        },
    )?;
    b.finish_and_clear();
    if let Some(p) = &args.samples {
        super::disparity::write_samples(p, &r)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!(
        "{} frames of {} (seed {}): {} stereo matches, {} without one true disparity (depth edge, sky), {} below 1 px",
        r.frames, args.preset, args.seed, r.matches, r.not_planar, r.below_bins
    );
    println!(
        "true disparity   matches  inliers  bias mean  bias median   std     MAD   depth bias"
    );
    for b in &r.bins {
        let range = if b.to_px.is_finite() {
            format!("{:>4.0}-{:<4.0} px", b.from_px, b.to_px)
        } else {
            format!("  >{:<5.0} px", b.from_px)
        };
        println!(
            "{range}  {:>8} {:>8}  {:>+9.4} {:>+11.4} {:>7.4} {:>7.4} {:>+9.3} %",
            b.matches,
            b.inliers,
            b.bias_mean_px,
            b.bias_median_px,
            b.std_px,
            b.mad_px,
            b.depth_bias_percent
        );
    }
    Ok(())
}
