//! `nfslam inspect` without the nfslam CLI: `cargo run -p nfslam-record --example inspect -- RUN.mcap [--json]`.

use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: nfslam_record::cli::InspectArgs,
}

fn main() -> anyhow::Result<()> {
    nfslam_record::cli::inspect(Cli::parse().args)
}
