//! `nfslam eval sim [--preset kitti-like] [--frames N] [--json]`: renders (or reuses) a synthetic
//! sequence, runs the front-end and the tracker, and evaluates the trajectory; with loop
//! closing and, for comparison in the same run, without it.

use std::path::PathBuf;

use serde::Serialize;

use super::{
    RunReport, cached_observations, ensure_sequence, run_tracker_delayed, write_trajectory,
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
    let b = bar("render");
    let dir = ensure_sequence(&args.preset, args.frames, args.seed, &args.cache, |i, n| {
        b.set_length(n as u64);
        b.set_position(i as u64);
    })?;
    b.finish_and_clear();
    let b = bar("features");
    let (seq, obs) = cached_observations(&dir, |i, n| {
        b.set_length(n as u64);
        b.set_position(i as u64);
    })?;
    b.finish_and_clear();
    let gt = nfslam_kitti::read_poses(&dir.join("poses.txt"))?;
    let track = |lc: bool| -> anyhow::Result<RunReport> {
        let b = bar("tracking");
        let r = run_tracker_delayed(seq.camera, &obs, &gt, lc, args.mapping_delay, |i, n| {
            b.set_length(n as u64);
            b.set_position(i as u64);
        })?;
        b.finish_and_clear();
        let name = if lc {
            "estimate.txt"
        } else {
            "estimate_no_loop.txt"
        };
        write_trajectory(&dir.join(name), &r.estimate)?;
        Ok(r)
    };
    let run = track(true)?;
    let without = if args.compare_loop_closing {
        Some(track(false)?)
    } else {
        None
    };
    let out = Output {
        preset: args.preset,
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
            "loop closing {}, mapping delay {}: frames {} lost {} keyframes {} points {} loops {} relocalisations {}; ATE {:.3} m over {:.1} m ({:.3} %), t_rel {} %, r_rel {} deg/100m, tracking median {:.1} ms p99 {:.1} ms, keyframe frames {} median {:.1} ms p90 {:.1} ms",
            if r.loop_closing { "on" } else { "off" },
            r.mapping_delay,
            r.frames,
            r.lost_frames,
            r.keyframes,
            r.map_points,
            r.loops_closed,
            r.relocalisations,
            r.ate_rmse_m,
            r.path_length_m,
            r.ate_percent_of_path,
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
