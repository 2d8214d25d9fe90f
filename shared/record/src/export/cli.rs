//! `nfslam export RUN.mcap --out DIR` (everything) and `nfslam export RUN.mcap traj --format
//! kitti|kitti-indexed|tum [--poses final|online] [--out FILE]` (one thing; stdout without
//! `--out`).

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
