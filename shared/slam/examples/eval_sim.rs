//! `cargo run --release -p nfslam-slam --example eval_sim -- --preset kitti-like --frames 500`:
//! the `nfslam eval sim` command without the CLI binary.

use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: nfslam_slam::sim_eval::cli::Args,
}

fn main() -> anyhow::Result<()> {
    nfslam_slam::sim_eval::cli::run(Cli::parse().args)
}
