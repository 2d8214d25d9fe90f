//! Runs `nfslam bench slam` without the CLI crate:
//! `cargo run --release -p nfslam-slam --example bench_slam -- --frames 500`.

use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: nfslam_slam::cli::Args,
}

fn main() -> anyhow::Result<()> {
    nfslam_slam::cli::run(Cli::parse().args)
}
