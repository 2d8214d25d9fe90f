//! `nfslam eval traj EST GT [--json]`: ATE (SE3 and Sim3), RPE and the KITTI metric.

use std::path::PathBuf;

use anyhow::Context as _;
use serde::Serialize;

use crate::io::{Trajectory, associate};
use crate::metrics::{AteStats, KittiStats, RpeStats, ate, kitti_odometry, rpe};

/// Arguments of `nfslam eval traj`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Estimated trajectory (KITTI or TUM format, detected from the line width).
    pub est: PathBuf,
    /// Ground-truth trajectory (KITTI or TUM format).
    pub gt: PathBuf,
    /// Print the figures as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// RPE frame offset.
    #[arg(long, default_value_t = 1)]
    pub rpe_delta: usize,
    /// Largest stamp difference (seconds) when associating two TUM files.
    #[arg(long, default_value_t = 0.02)]
    pub max_dt: f64,
}

/// Every figure `nfslam eval traj` reports.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Estimated trajectory file.
    pub est: PathBuf,
    /// Ground-truth trajectory file.
    pub gt: PathBuf,
    /// Number of associated pose pairs.
    pub pairs: usize,
    /// ATE after SE3 alignment.
    pub ate_se3: AteStats,
    /// ATE after Sim3 alignment.
    pub ate_sim3: AteStats,
    /// RPE over `rpe_delta` frames.
    pub rpe: RpeStats,
    /// KITTI odometry metric; `None` when the path is shorter than 100 m.
    pub kitti: Option<KittiStats>,
}

/// Computes the report for two files.
pub fn evaluate(args: &Args) -> anyhow::Result<Report> {
    let est = Trajectory::read(&args.est)?;
    let gt = Trajectory::read(&args.gt)?;
    let (e, g) = associate(&est, &gt, args.max_dt)
        .with_context(|| format!("{} vs {}", args.est.display(), args.gt.display()))?;
    Ok(Report {
        est: args.est.clone(),
        gt: args.gt.clone(),
        pairs: e.len(),
        ate_se3: ate(&e, &g, false)?,
        ate_sim3: ate(&e, &g, true)?,
        rpe: rpe(&e, &g, args.rpe_delta)?,
        kitti: kitti_odometry(&e, &g).ok(),
    })
}

/// Runs `nfslam eval traj`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let r = evaluate(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!("pairs            {}", r.pairs);
    println!(
        "ATE (SE3)        rmse {:.4} m  mean {:.4}  median {:.4}  max {:.4}  ({:.3} % of {:.1} m)",
        r.ate_se3.rmse,
        r.ate_se3.mean,
        r.ate_se3.median,
        r.ate_se3.max,
        100.0 * r.ate_se3.rmse / r.ate_se3.path_length.max(1e-12),
        r.ate_se3.path_length
    );
    println!(
        "ATE (Sim3)       rmse {:.4} m  scale {:.6}",
        r.ate_sim3.rmse, r.ate_sim3.scale
    );
    println!(
        "RPE (d={})        trans rmse {:.4} m  rot rmse {:.4} deg",
        r.rpe.delta, r.rpe.trans_rmse, r.rpe.rot_rmse_deg
    );
    match &r.kitti {
        Some(k) => println!(
            "KITTI            t_rel {:.4} %  r_rel {:.4} deg/100m  ({} sub-sequences)",
            k.t_rel_percent, k.r_rel_deg_per_100m, k.count
        ),
        None => println!("KITTI            n/a (path shorter than 100 m)"),
    }
    Ok(())
}
