//! `nfslam eval traj EST [GT] [--align se3|sim3] [--plot FILE] [--json]`: ATE (SE3 and Sim3),
//! RPE and the KITTI metric of an estimated trajectory (a KITTI, KITTI-indexed or TUM file, or
//! a recording) against ground truth (a file; for a recording of a KITTI directory, its
//! `poses.txt` by default).

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use serde::Serialize;

use crate::io::{Association, Trajectory, TrajectoryFormat, associate_pairs};
use crate::metrics::{AteStats, KittiStats, RpeStats, ate, kitti_odometry, rpe};

/// `--align`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Align {
    /// Rigid: relative metrics as they are.
    Se3,
    /// Similarity: the estimate is scaled by the Sim3 (Umeyama) scale first, for scale-free
    /// estimates (monocular) or to separate scale error from the rest.
    Sim3,
}

/// Arguments of `nfslam eval traj`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Estimated trajectory: KITTI (12 values per line), KITTI with a frame index (13), TUM (8),
    /// or an NF-SLAM recording (its final trajectory).
    pub est: PathBuf,
    /// Ground-truth trajectory (same formats). Optional for a recording of a KITTI directory
    /// or of the sim: the sequence's `poses.txt`.
    pub gt: Option<PathBuf>,
    /// Alignment applied to the estimate before the relative metrics (KITTI t_rel / r_rel and
    /// RPE); ATE is reported with both.
    #[arg(long, value_enum, default_value = "se3")]
    pub align: Align,
    /// Write a top view (ground truth, and the estimate aligned as for ATE with `--align`,
    /// coloured by its error) to this PNG file.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Print the figures as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// RPE frame offset.
    #[arg(long, default_value_t = 1)]
    pub rpe_delta: usize,
    /// Largest stamp difference (seconds) when associating by stamps (TUM files).
    #[arg(long, default_value_t = 0.02)]
    pub max_dt: f64,
}

/// Every figure `nfslam eval traj` reports.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Estimated trajectory file.
    pub est: PathBuf,
    /// Its format.
    pub est_format: TrajectoryFormat,
    /// Ground-truth trajectory file.
    pub gt: PathBuf,
    /// How poses were paired.
    pub association: Association,
    /// Number of associated pose pairs.
    pub pairs: usize,
    /// Estimated poses without ground truth (left out).
    pub unmatched_est: usize,
    /// Ground-truth poses without an estimate (left out).
    pub unmatched_gt: usize,
    /// Alignment used for the relative metrics.
    pub align: Align,
    /// ATE after SE3 alignment.
    pub ate_se3: AteStats,
    /// ATE after Sim3 alignment.
    pub ate_sim3: AteStats,
    /// ATE RMSE as a percentage of the ground-truth path length, after the `--align`
    /// alignment.
    pub ate_percent_of_path: f64,
    /// Length of the estimated path (after `--align`) against the ground truth's, minus one,
    /// percent.
    pub length_error_percent: f64,
    /// RPE over `rpe_delta` frames.
    pub rpe: RpeStats,
    /// KITTI odometry metric; `None` when the path is shorter than 100 m.
    pub kitti: Option<KittiStats>,
    /// The plot written, if any.
    pub plot: Option<PathBuf>,
}

/// Ground truth of a recording: `poses.txt` of the KITTI directory it played (run metadata
/// `kitti:DIR`), or of the sequence the launcher rendered next to it (`sim:PRESET:seed=S`).
fn recording_ground_truth(est: &Path) -> anyhow::Result<PathBuf> {
    let rec = nfslam_record::Recording::open(est)?;
    let source = rec.run_info().map(|r| r.source).unwrap_or_default();
    let dir = if let Some(dir) = source.strip_prefix("kitti:") {
        PathBuf::from(dir)
    } else if let Some(rest) = source.strip_prefix("sim:") {
        let (preset, seed) = rest.split_once(":seed=").unwrap_or((rest, "1"));
        est.parent()
            .unwrap_or(Path::new("."))
            .join(format!("sim-{preset}-{seed}"))
    } else {
        anyhow::bail!(
            "{}: recorded from {source:?}, which has no known ground truth; give it: nfslam eval traj {} GT",
            est.display(),
            est.display()
        );
    };
    let gt = dir.join("poses.txt");
    if !gt.is_file() {
        anyhow::bail!(
            "{}: recorded from {source:?}, but {} does not exist; give the ground truth: nfslam eval traj {} GT",
            est.display(),
            gt.display(),
            est.display()
        );
    }
    Ok(gt)
}

/// Computes the report (and writes the plot when asked).
pub fn evaluate(args: &Args) -> anyhow::Result<Report> {
    let (est, est_format) = Trajectory::read_with_format(&args.est)?;
    let gt_path = match &args.gt {
        Some(p) => p.clone(),
        None if est_format == TrajectoryFormat::Recording => recording_ground_truth(&args.est)?,
        None => anyhow::bail!(
            "{}: give the ground truth (only a recording of a KITTI directory finds its own)",
            args.est.display()
        ),
    };
    let gt = Trajectory::read(&gt_path)?;
    let pairs = associate_pairs(&est, &gt, args.max_dt)
        .with_context(|| format!("{} vs {}", args.est.display(), gt_path.display()))?;
    let (e, g) = (&pairs.est, &pairs.gt);
    let ate_se3 = ate(e, g, false)?;
    let ate_sim3 = ate(e, g, true)?;
    let chosen = match args.align {
        Align::Se3 => &ate_se3,
        Align::Sim3 => &ate_sim3,
    };
    let a = chosen.alignment.expect("ate returns its alignment");
    let aligned: Vec<_> = e.iter().map(|p| a.apply_pose(p)).collect();
    let est_len = crate::metrics::path_length(&aligned);
    let length_error_percent = 100.0 * (est_len / chosen.path_length.max(1e-12) - 1.0);
    let ate_percent_of_path = 100.0 * chosen.rmse / chosen.path_length.max(1e-12);
    let plot = match &args.plot {
        Some(p) => {
            let title = format!(
                "ATE {:.3} M = {:.2} % OF {:.0} M ({}), LENGTH {:+.2} %",
                chosen.rmse,
                ate_percent_of_path,
                chosen.path_length,
                match args.align {
                    Align::Se3 => "SE3",
                    Align::Sim3 => "SIM3",
                },
                length_error_percent
            );
            let gp: Vec<_> = g.iter().map(|p| p.translation.vector).collect();
            let ep: Vec<_> = aligned.iter().map(|p| p.translation.vector).collect();
            crate::plot::plot_top_view(p, &gp, &ep, &title)?;
            Some(p.clone())
        }
        None => None,
    };
    Ok(Report {
        est: args.est.clone(),
        est_format,
        gt: gt_path,
        association: pairs.how,
        pairs: e.len(),
        unmatched_est: pairs.unmatched_est,
        unmatched_gt: pairs.unmatched_gt,
        align: args.align,
        rpe: rpe(&aligned, g, args.rpe_delta)?,
        kitti: kitti_odometry(&aligned, g).ok(),
        ate_se3,
        ate_sim3,
        ate_percent_of_path,
        length_error_percent,
        plot,
    })
}

/// Runs `nfslam eval traj`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let r = evaluate(&args)?;
    // Written through a checked writer: a closed pipe (`| head`) is an error the caller sees
    // (`nfslam` exits quietly on it), never a panic of `println!`.
    let mut out = std::io::stdout().lock();
    if args.json {
        writeln!(out, "{}", serde_json::to_string_pretty(&r)?)?;
        return Ok(());
    }
    writeln!(
        out,
        "pairs            {} ({:?}; {} estimated and {} ground-truth poses left out)",
        r.pairs, r.association, r.unmatched_est, r.unmatched_gt
    )?;
    writeln!(
        out,
        "ATE (SE3)        rmse {:.4} m  mean {:.4}  median {:.4}  max {:.4}  ({:.3} % of {:.1} m)",
        r.ate_se3.rmse,
        r.ate_se3.mean,
        r.ate_se3.median,
        r.ate_se3.max,
        100.0 * r.ate_se3.rmse / r.ate_se3.path_length.max(1e-12),
        r.ate_se3.path_length
    )?;
    writeln!(
        out,
        "ATE (Sim3)       rmse {:.4} m  scale {:.6}  ({:.3} % of the path)",
        r.ate_sim3.rmse,
        r.ate_sim3.scale,
        100.0 * r.ate_sim3.rmse / r.ate_sim3.path_length.max(1e-12)
    )?;
    let align = match r.align {
        Align::Se3 => "SE3",
        Align::Sim3 => "Sim3",
    };
    writeln!(
        out,
        "length           {:+.3} % ({align}-aligned estimate against the ground truth)",
        r.length_error_percent
    )?;
    writeln!(
        out,
        "RPE (d={}, {align})  trans rmse {:.4} m  rot rmse {:.4} deg",
        r.rpe.delta, r.rpe.trans_rmse, r.rpe.rot_rmse_deg
    )?;
    match &r.kitti {
        Some(k) => writeln!(
            out,
            "KITTI ({align})     t_rel {:.4} %  r_rel {:.4} deg/100m  ({} sub-sequences)",
            k.t_rel_percent, k.r_rel_deg_per_100m, k.count
        )?,
        None => writeln!(out, "KITTI            n/a (path shorter than 100 m)")?,
    }
    if let Some(p) = &r.plot {
        writeln!(out, "plot             {}", p.display())?;
    }
    Ok(())
}
