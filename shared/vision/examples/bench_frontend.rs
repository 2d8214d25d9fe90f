//! `nfslam bench frontend` without the nfslam binary:
//! `cargo run --release -p nfslam-vision --example bench_frontend -- [--json] [--iterations N]`
//! (run from the repository root so the default paths resolve).
use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: nfslam_vision::cli::Args,
}

fn main() -> anyhow::Result<()> {
    nfslam_vision::cli::run(Cli::parse().args)
}
