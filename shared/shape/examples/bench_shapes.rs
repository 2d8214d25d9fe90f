//! Runs `nfslam bench shapes` without the CLI crate: `cargo run --release -p nfslam-shape
//! --example bench_shapes -- [options]`.
use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: nfslam_shape::cli::BenchArgs,
}

fn main() -> anyhow::Result<()> {
    nfslam_shape::cli::run_bench(Cli::parse().args)
}
