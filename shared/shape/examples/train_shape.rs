//! Runs `nfslam train shape` without the CLI crate: `cargo run --release -p nfslam-shape
//! --example train_shape -- --out DIR [options]`.
use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: nfslam_shape::cli::TrainArgs,
}

fn main() -> anyhow::Result<()> {
    nfslam_shape::cli::run(Cli::parse().args)
}
