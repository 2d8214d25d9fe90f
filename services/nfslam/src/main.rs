//! `nfslam`: launches, supervises, replays and inspects NF-SLAM runs; simulates, trains,
//! evaluates and benchmarks.

mod bench_graph;
mod bench_ipc;
mod config;
mod graph;
mod replay;
mod run;
mod sim_source;
mod watchdog;

use clap::{Parser, Subcommand};

/// NF-SLAM: object-level stereo SLAM with normalizing-flow shape priors.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    /// Log format on stderr and in the services' log files: plain text (colours only on a
    /// terminal) or one JSON object per line. Default: $NFSLAM_LOG_FORMAT, else plain.
    #[arg(long, global = true, value_enum)]
    log_format: Option<LogFormatArg>,
    #[command(subcommand)]
    command: Command,
}

/// `--log-format`.
#[derive(Clone, Copy, clap::ValueEnum)]
enum LogFormatArg {
    /// Human-readable lines.
    Plain,
    /// One JSON object per line.
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// Launch the process graph of a launch config and record the run to MCAP.
    Run(run::RunArgs),
    /// Re-run one service from its recorded inputs and compare its outputs byte for byte.
    Replay(replay::ReplayArgs),
    /// Summarise a recording: topics, schemas, counts, gaps, time span.
    Inspect(nfslam_record::cli::InspectArgs),
    /// Take results out of a recording: `--out DIR` for everything, or `traj` (KITTI, TUM).
    Export(nfslam_record::export::cli::Args),
    /// Write a finished copy of a recording the recorder did not finish (crash, full disk).
    Recover(nfslam_record::cli::RecoverArgs),
    /// Generate a synthetic street in KITTI layout (or, `sim shapes`, the shape dataset).
    Sim(nfslam_sim::cli::Args),
    /// Train models.
    #[command(subcommand)]
    Train(TrainCommand),
    /// Evaluate results against ground truth.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Fit models to data.
    #[command(subcommand)]
    Fit(FitCommand),
    /// Internal: the subscriber side of `nfslam bench ipc` (started by it).
    #[command(hide = true)]
    BenchIpcPeer(bench_ipc::PeerArgs),
}

#[derive(Subcommand)]
enum TrainCommand {
    /// Train the NF-DeepSDF shape model (auto-decoder, then the flow) and the DeepSDF baseline.
    Shape(nfslam_shape::cli::TrainArgs),
    /// Train the bag-of-words vocabulary (place recognition) from ORB descriptors of synthetic images.
    Vocab(nfslam_slam::vocab::cli::Args),
}

#[derive(Subcommand)]
enum FitCommand {
    /// Fit a vehicle's shape code and 7-DoF pose to a point cloud (PLY, XYZ, KITTI velodyne .bin with a 3D box); writes code, pose and a PLY mesh.
    Shape(nfslam_shape::cli::FitArgs),
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Trajectory accuracy: ATE (SE3/Sim3), RPE and the KITTI odometry metric.
    Traj(nfslam_eval::cli::Args),
    /// The mapper end to end on a synthetic sequence: render, front-end, track, evaluate.
    Sim(nfslam_slam::sim_eval::cli::Args),
    /// Objects of a recording against ground truth: 3D IoU, chamfer distances, pose errors, counts.
    Objects(nfslam_harness::cli::ObjectsArgs),
    /// The paper's Tables III/IV on synthetic sequences: generate, run every configuration, evaluate.
    Tables(nfslam_harness::tables::TablesArgs),
    /// Where the object IoU of an in-process run on a sim sequence is lost (box init, fits,
    /// oracle re-fits with the true box / cameras, data conditions).
    Diagnose(nfslam_harness::diagnose::DiagnoseArgs),
    /// Stereo disparity accuracy against the synthetic world's ground truth, by disparity bin.
    Disparity(nfslam_slam::sim_eval::cli::DisparityArgs),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Zero-copy bus vs a Unix-socket copy: latency, throughput, recorder cost.
    Ipc(bench_ipc::IpcArgs),
    /// Front-end on the real KITTI pair: ORB extraction vs OpenCV, stereo matching, whole frame.
    Frontend(nfslam_vision::cli::Args),
    /// Mapper: tracking per frame and local bundle adjustment.
    Slam(nfslam_slam::cli::Args),
    /// Shape fitting on held-out shapes: the paper's Tables I and II (`--views`: multi-view object fits, Tables III/IV).
    Shapes(nfslam_shape::cli::BenchArgs),
    /// Rendering of the synthetic world: time per stereo frame.
    Render(RenderArgs),
    /// The whole process graph at max rate: Hz, CPU per frame per service, latency, MB/s
    /// (`--objects`: also with two shape workers, at max and at realtime rate: frames
    /// dropped, tracking waits, shape-job latency from issue to applied).
    Graph(bench_graph::GraphArgs),
}

/// Arguments of `nfslam bench render`.
#[derive(clap::Args)]
struct RenderArgs {
    /// Frames to render.
    #[arg(long, default_value_t = 10)]
    frames: usize,
    /// World seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn bench_render(a: RenderArgs) -> anyhow::Result<()> {
    let r = nfslam_sim::bench::render_bench(a.frames, a.seed);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{} stereo frames 1241x376: median {:.3} s (min {:.3}, max {:.3}); world build {:.2} s",
            r.frames, r.median_stereo_s, r.min_stereo_s, r.max_stereo_s, r.world_build_s
        );
    }
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    nfslam_bus::runtime::init_logging_as(cli.log_format.map(|f| match f {
        LogFormatArg::Plain => nfslam_bus::runtime::LogFormat::Plain,
        LogFormatArg::Json => nfslam_bus::runtime::LogFormat::Json,
    }));
    let result = match cli.command {
        Command::Run(a) => run::run(a),
        Command::Replay(a) => replay::run(a),
        Command::Inspect(a) => nfslam_record::cli::inspect(a),
        Command::Export(a) => nfslam_record::export::cli::run(a),
        Command::Recover(a) => nfslam_record::cli::recover(a),
        Command::Sim(a) => nfslam_sim::cli::run(a),
        Command::Train(TrainCommand::Shape(a)) => nfslam_shape::cli::run(a),
        Command::Train(TrainCommand::Vocab(a)) => nfslam_slam::vocab::cli::run(a),
        Command::Eval(EvalCommand::Traj(a)) => nfslam_eval::cli::run(a),
        Command::Eval(EvalCommand::Sim(a)) => nfslam_slam::sim_eval::cli::run(a),
        Command::Eval(EvalCommand::Objects(a)) => nfslam_harness::cli::run_objects(a),
        Command::Eval(EvalCommand::Tables(a)) => nfslam_harness::tables::run(a),
        Command::Eval(EvalCommand::Diagnose(a)) => nfslam_harness::diagnose::run(a),
        Command::Eval(EvalCommand::Disparity(a)) => nfslam_slam::sim_eval::cli::run_disparity(a),
        Command::Bench(BenchCommand::Ipc(a)) => bench_ipc::run(a),
        Command::Bench(BenchCommand::Frontend(a)) => nfslam_vision::cli::run(a),
        Command::Bench(BenchCommand::Slam(a)) => nfslam_slam::cli::run(a),
        Command::Bench(BenchCommand::Shapes(a)) => nfslam_shape::cli::run_bench(a),
        Command::Bench(BenchCommand::Render(a)) => bench_render(a),
        Command::Bench(BenchCommand::Graph(a)) => bench_graph::run(a),
        Command::Fit(FitCommand::Shape(a)) => nfslam_shape::cli::run_fit(a),
        Command::BenchIpcPeer(a) => bench_ipc::peer(a),
    };
    if let Err(e) = result {
        if is_broken_pipe(&e) {
            // The reader went away (`| head`): what it wanted is written; exit quietly.
            std::process::exit(0);
        }
        eprintln!("nfslam: error: {e:#}");
        std::process::exit(1);
    }
}

/// Whether an error comes from writing to a closed pipe.
fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
