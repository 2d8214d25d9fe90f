//! `nfslam bench slam [--json]`: tracking and local BA timings plus trajectory accuracy on the
//! synthetic street along a KITTI trajectory.

use std::path::PathBuf;

use nfslam_eval::{Trajectory, TrajectoryFormat, ate, kitti_odometry};
use serde::Serialize;

use crate::bench::{BenchConfig, BenchReport, run as run_bench};

/// Arguments of `nfslam bench slam`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// KITTI pose file giving the camera path (default: the shared KITTI 00 ground truth).
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// Number of frames to run.
    #[arg(long, default_value_t = 500)]
    pub frames: usize,
    /// World points per metre of path (120 gives about 2000 features per frame).
    #[arg(long, default_value_t = 120)]
    pub points_per_metre: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Local BA repetitions.
    #[arg(long, default_value_t = 20)]
    pub ba_repeats: usize,
    /// Frames after which local mapping is applied (0: synchronous, inside the keyframe's
    /// frame).
    #[arg(long, default_value_t = 3)]
    pub mapping_delay: u64,
    /// Frames per second fed to the tracker, as a camera would (0: back to back).
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    /// Write the estimated trajectory (KITTI format) here.
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Accuracy of the run.
#[derive(Debug, Serialize)]
pub struct Accuracy {
    /// Ground-truth path length, metres.
    pub path_length_m: f64,
    /// ATE RMSE after SE3 alignment, metres.
    pub ate_rmse_m: f64,
    /// ATE as a percentage of the path length.
    pub ate_percent_of_path: f64,
    /// KITTI t_rel, percent (None below 100 m).
    pub t_rel_percent: Option<f64>,
    /// KITTI r_rel, degrees per 100 m.
    pub r_rel_deg_per_100m: Option<f64>,
}

/// The full output.
#[derive(Debug, Serialize)]
pub struct Output {
    /// Timing and map figures.
    pub bench: BenchReport,
    /// Accuracy against the ground truth.
    pub accuracy: Accuracy,
}

/// Runs `nfslam bench slam`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let path = args.poses.clone().unwrap_or_else(|| {
        PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/realdata/kitti-poses/00.txt"
        ))
    });
    let mut gt = Trajectory::read(&path)?.poses;
    gt.truncate(args.frames);
    anyhow::ensure!(gt.len() >= 3, "{}: fewer than 3 poses", path.display());
    let bar = indicatif::ProgressBar::new(gt.len() as u64);
    let cfg = BenchConfig {
        trajectory: gt.clone(),
        points_per_metre: args.points_per_metre,
        seed: args.seed,
        ba_repeats: args.ba_repeats,
        mapping_delay: args.mapping_delay,
        rate_hz: args.rate_hz,
    };
    let report = run_bench(&cfg, |i, _| bar.set_position(i as u64));
    bar.finish_and_clear();
    let a = ate(&report.estimate, &gt, false)?;
    let kitti = kitti_odometry(&report.estimate, &gt)
        .ok()
        .map(|k| (k.t_rel_percent, k.r_rel_deg_per_100m));
    if let Some(out) = &args.output {
        Trajectory::from_poses(report.estimate.clone()).write(out, TrajectoryFormat::Kitti)?;
    }
    let output = Output {
        accuracy: Accuracy {
            path_length_m: a.path_length,
            ate_rmse_m: a.rmse,
            ate_percent_of_path: 100.0 * a.rmse / a.path_length.max(1e-12),
            t_rel_percent: kitti.map(|k| k.0),
            r_rel_deg_per_100m: kitti.map(|k| k.1),
        },
        bench: report,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&output)?);
        return Ok(());
    }
    let b = &output.bench;
    println!(
        "frames {} lost {} features/frame {:.0} keyframes {} points {}",
        b.frames, b.lost, b.mean_features, b.keyframes, b.map_points
    );
    println!(
        "mapping delay {} frames at {} Hz: tracking every frame median {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        b.mapping_delay,
        b.rate_hz,
        b.tracking_all.median_ms,
        b.tracking_all.p99_ms,
        b.tracking_all.max_ms
    );
    println!(
        "tracking median {:.2} ms (p90 {:.2}); keyframe frames median {:.2} ms; local BA median {:.2} ms (poses, points, observations {:?})",
        b.tracking.median_ms,
        b.tracking.p90_ms,
        b.tracking_with_local_mapping.median_ms,
        b.local_ba.median_ms,
        b.local_ba_size
    );
    println!(
        "local BA (synthetic, poses/points/observations {:?}) median {:.2} ms",
        b.local_ba_synthetic_size, b.local_ba_synthetic.median_ms
    );
    let a = &output.accuracy;
    println!(
        "ATE {:.3} m over {:.1} m ({:.3} %), t_rel {:?} %, r_rel {:?} deg/100m",
        a.ate_rmse_m, a.path_length_m, a.ate_percent_of_path, a.t_rel_percent, a.r_rel_deg_per_100m
    );
    Ok(())
}
