//! `nfslam sim`: generate a sequence in KITTI layout, or (`nfslam sim shapes`) the shape dataset.

use std::path::PathBuf;

use clap::{Args as ClapArgs, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use crate::output::{CarMeshes, Drive, ShapesConfig, SimConfig, export_shapes, generate};
use crate::vehicle::Split;

/// Arguments of `nfslam sim`.
#[derive(Debug, ClapArgs)]
#[command(args_conflicts_with_subcommands = true)]
pub struct Args {
    /// Subcommand (`shapes`); without one, a sequence is generated.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Seed of the world, trajectory and noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number of frames (default: the preset's).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Output directory (KITTI odometry layout).
    #[arg(long, default_value = "sim-out")]
    pub out: PathBuf,
    /// Preset: small (40 frames), kitti-like (300), loop (400, closed loop), highway (300, motorway at 25-30 m/s).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Drive along the camera poses of a KITTI poses file instead of a procedural road.
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// Sensor noise sigma in grey levels.
    #[arg(long)]
    pub noise: Option<f64>,
    /// Skip the velodyne scans.
    #[arg(long)]
    pub no_lidar: bool,
    /// Place real CAD cars from this directory (`.ply` / `.obj`, any axes and units) among the
    /// procedural ones: rendered, masked, labelled and scanned like them, GT meshes written.
    #[arg(long)]
    pub car_meshes: Option<PathBuf>,
    /// Share of the main road's parking slots given a CAD car (with --car-meshes).
    #[arg(long, default_value_t = 0.35)]
    pub car_mesh_share: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Subcommands of `nfslam sim`.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Export the procedural vehicle dataset (params, meshes, DeepSDF samples).
    Shapes(ShapesArgs),
}

/// Data split names on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum SplitArg {
    /// Training shapes.
    Train,
    /// Validation shapes.
    Val,
    /// Test shapes.
    Test,
}

/// Arguments of `nfslam sim shapes`.
#[derive(Debug, ClapArgs)]
pub struct ShapesArgs {
    /// Seed of the sample noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number of shapes.
    #[arg(long, default_value_t = 100)]
    pub count: usize,
    /// Output directory.
    #[arg(long, default_value = "shapes-out")]
    pub out: PathBuf,
    /// Split.
    #[arg(long, value_enum, default_value = "train")]
    pub split: SplitArg,
    /// Marching-cubes resolution.
    #[arg(long, default_value_t = 96)]
    pub resolution: usize,
    /// DeepSDF samples per shape (0 = none).
    #[arg(long, default_value_t = 16384)]
    pub samples: usize,
}

fn bar(total: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(total as u64);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({eta})")
            .expect("progress template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Runs `nfslam sim`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(Command::Shapes(s)) = args.command {
        let cfg = ShapesConfig {
            split: match s.split {
                SplitArg::Train => Split::Train,
                SplitArg::Val => Split::Val,
                SplitArg::Test => Split::Test,
            },
            count: s.count,
            resolution: s.resolution,
            samples: s.samples,
            seed: s.seed,
        };
        let pb = bar(s.count, "shapes");
        export_shapes(&cfg, &s.out, |d, _| pb.set_position(d as u64))?;
        pb.finish();
        return Ok(());
    }
    let mut cfg = SimConfig::preset(&args.preset, args.seed)?;
    if let Some(f) = args.frames {
        cfg.frames = f;
    }
    if let Some(n) = args.noise {
        cfg.noise = n;
    }
    cfg.lidar = !args.no_lidar;
    cfg.car_meshes = args.car_meshes.clone().map(|dir| CarMeshes {
        dir,
        share: args.car_mesh_share,
    });
    if let Some(p) = &args.poses {
        let poses = nfslam_kitti::read_poses(p)?;
        if args.frames.is_none() {
            cfg.frames = poses.len();
        }
        cfg.drive = Drive::Poses(poses);
    }
    let pb = bar(cfg.frames, "sim");
    let summary = generate(&cfg, &args.out, |d, t| {
        pb.set_length(t as u64);
        pb.set_position(d as u64);
    })?;
    pb.finish();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} frames, {} cars, {} labels written to {}",
            summary.frames,
            summary.cars,
            summary.labels,
            args.out.display()
        );
        if let Some(m) = &summary.car_meshes {
            println!(
                "{} CAD cars placed ({} usable models, {} skipped)",
                m.placed,
                m.usable.len(),
                m.skipped.len()
            );
            for (name, why) in &m.skipped {
                println!("  skipped {name}: {why}");
            }
        }
    }
    Ok(())
}
