//! `nfslam export RUN.mcap --out DIR` (everything) and one thing: `nfslam export RUN.mcap traj
//! --format kitti|kitti-indexed|tum [--poses final|online] [--out FILE]`, `... objects --out
//! DIR` (`object_<id>.ply` per fitted object), `... labels [--out FILE]` (KITTI tracking
//! labels); stdout without `--out`.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;

use super::traj::{PoseSource, TrajFormat, describe, recorded_trajectory};
use crate::Recording;

/// Arguments of `nfslam export`.
#[derive(Debug, clap::Args)]
#[command(subcommand_negates_reqs = true)]
pub struct Args {
    /// The recording (MCAP file written by the recorder).
    pub recording: PathBuf,
    /// Directory for everything the recording holds (without a subcommand).
    #[arg(long, required = true)]
    pub out: Option<PathBuf>,
    /// Export one thing only.
    #[command(subcommand)]
    pub what: Option<What>,
}

/// What `nfslam export` writes when given a subcommand.
#[derive(Debug, clap::Subcommand)]
pub enum What {
    /// The camera trajectory.
    Traj(TrajArgs),
    /// One PLY mesh per fitted object (`object_<id>.ply`, world frame, metres).
    Objects(ObjectsArgs),
    /// The objects as KITTI tracking labels (`label_02` layout, left-camera coordinates).
    Labels(LabelsArgs),
}

/// Arguments of `nfslam export RUN.mcap objects`.
#[derive(Debug, clap::Args)]
pub struct ObjectsArgs {
    /// Output directory (created if needed).
    #[arg(long)]
    pub out: PathBuf,
}

/// Arguments of `nfslam export RUN.mcap labels`.
#[derive(Debug, clap::Args)]
pub struct LabelsArgs {
    /// Output file (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `--poses`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PosesArg {
    /// After local BA and loop closing: each frame re-anchored on its keyframe's last pose.
    Final,
    /// As published while tracking.
    Online,
}

/// Arguments of `nfslam export RUN.mcap traj`.
#[derive(Debug, clap::Args)]
pub struct TrajArgs {
    /// File format.
    #[arg(long, value_enum, default_value = "kitti")]
    pub format: TrajFormat,
    /// Which poses.
    #[arg(long, value_enum, default_value = "final")]
    pub poses: PosesArg,
    /// Output file (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs `nfslam export`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let rec = Recording::open(&args.recording)?;
    match args.what {
        None => {
            let dir = args
                .out
                .context("--out DIR is needed without a subcommand")?;
            let written = super::export_all(&rec, &dir)?;
            if written.is_empty() {
                eprintln!(
                    "{}: nothing to export (no camera poses recorded)",
                    args.recording.display()
                );
            }
            for w in written {
                println!("{}: {}", w.path.display(), w.what);
            }
            Ok(())
        }
        Some(What::Objects(o)) => {
            let objects = super::objects::recorded_objects(&rec)?;
            if objects.is_empty() {
                anyhow::bail!(
                    "{}: no object_update messages: the run had no shape workers, or found no object",
                    args.recording.display()
                );
            }
            let (written, unmeshed) = super::export_objects(&objects, &o.out)?;
            for w in &written {
                println!("{}: {}", w.path.display(), w.what);
            }
            if unmeshed > 0 {
                eprintln!(
                    "{unmeshed} of {} objects have no mesh yet (not fitted) and were left out",
                    objects.len()
                );
            }
            Ok(())
        }
        Some(What::Labels(l)) => {
            let objects = super::objects::recorded_objects(&rec)?;
            if objects.is_empty() {
                anyhow::bail!(
                    "{}: no object_update messages: the run had no shape workers, or found no object",
                    args.recording.display()
                );
            }
            let camera = super::recorded_camera(&rec)?.with_context(|| {
                format!(
                    "{}: no calibration (no frame_features or stereo_frame message)",
                    args.recording.display()
                )
            })?;
            let traj = recorded_trajectory(&rec, PoseSource::Final)?;
            let labels = super::labels::labels(&objects, &traj.frames, &camera);
            let text = super::labels::to_text(&labels);
            let what = format!(
                "KITTI tracking labels: {} boxes of {} objects over {} frames",
                labels.len(),
                objects.len(),
                traj.tracked()
            );
            match &l.out {
                Some(path) => {
                    std::fs::write(path, &text)
                        .with_context(|| format!("writing {}", path.display()))?;
                    eprintln!("{}: {what}", path.display());
                }
                None => {
                    std::io::stdout().lock().write_all(text.as_bytes())?;
                    eprintln!("{what}");
                }
            }
            Ok(())
        }
        Some(What::Traj(t)) => {
            let source = match t.poses {
                PosesArg::Final => PoseSource::Final,
                PosesArg::Online => PoseSource::Online,
            };
            let traj = recorded_trajectory(&rec, source)?;
            if traj.frames.is_empty() {
                anyhow::bail!(
                    "{}: no camera_pose messages: the run had no mapper, or it published nothing",
                    args.recording.display()
                );
            }
            if traj.restarts > 0 {
                eprintln!(
                    "warning: {}: the mapper restarted {} time(s); poses after a restart are in that map's own frame",
                    args.recording.display(),
                    traj.restarts
                );
            }
            let (text, filled, rows) = traj.to_text(t.format);
            match &t.out {
                Some(path) => {
                    std::fs::write(path, &text)
                        .with_context(|| format!("writing {}", path.display()))?;
                    eprintln!("{}: {}", path.display(), describe(t.format, rows, filled));
                }
                None => {
                    std::io::stdout().lock().write_all(text.as_bytes())?;
                    eprintln!("{}", describe(t.format, rows, filled));
                }
            }
            Ok(())
        }
    }
}
