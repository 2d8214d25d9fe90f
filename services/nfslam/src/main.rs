//! `nfslam`: launches, supervises, replays and inspects NF-SLAM runs; simulates, trains,
//! evaluates and benchmarks.

use clap::{Parser, Subcommand};

/// NF-SLAM: object-level stereo SLAM with normalizing-flow shape priors.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {}
}
