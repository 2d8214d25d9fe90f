//! `nfslam`: launches, supervises, replays and inspects NF-SLAM runs; simulates, trains,
//! evaluates and benchmarks.

mod bench_ipc;
mod graph;
mod replay;
mod run;
mod sim_source;

use clap::{Parser, Subcommand};

/// NF-SLAM: object-level stereo SLAM with normalizing-flow shape priors.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Launch the process graph of a launch config and record the run to MCAP.
    Run(run::RunArgs),
    /// Re-run one service from its recorded inputs and compare its outputs byte for byte.
    Replay(replay::ReplayArgs),
    /// Summarise a recording: topics, schemas, counts, gaps, time span.
    Inspect(nfslam_record::cli::InspectArgs),
    /// Generate a synthetic street in KITTI layout (or, `sim shapes`, the shape dataset).
    Sim(nfslam_sim::cli::Args),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Internal: the subscriber side of `nfslam bench ipc` (started by it).
    #[command(hide = true)]
    BenchIpcPeer(bench_ipc::PeerArgs),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Zero-copy bus vs a Unix-socket copy: latency, throughput, recorder cost.
    Ipc(bench_ipc::IpcArgs),
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(a) => run::run(a),
        Command::Replay(a) => replay::run(a),
        Command::Inspect(a) => nfslam_record::cli::inspect(a),
        Command::Sim(a) => nfslam_sim::cli::run(a),
        Command::Bench(BenchCommand::Ipc(a)) => bench_ipc::run(a),
        Command::BenchIpcPeer(a) => bench_ipc::peer(a),
    };
    if let Err(e) = result {
        eprintln!("nfslam: error: {e:#}");
        std::process::exit(1);
    }
}
