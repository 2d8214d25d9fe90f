//! Stand-alone `sim` command (the same as `nfslam sim`), for development.

use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: nfslam_sim::cli::Args,
}

fn main() -> anyhow::Result<()> {
    nfslam_sim::cli::run(Cli::parse().args)
}
