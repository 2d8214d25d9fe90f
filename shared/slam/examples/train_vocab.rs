//! `cargo run --release -p nfslam-slam --example train_vocab`: `nfslam train vocab` without the
//! CLI binary.

use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: nfslam_slam::vocab::cli::Args,
}

fn main() -> anyhow::Result<()> {
    nfslam_slam::vocab::cli::run(Cli::parse().args)
}
