//! `nfslam-shape-worker`: wires the bus to `nfslam_objects::worker` (the multi-frame shape
//! fit of `nfslam-shape` and the marching-cubes mesh). Reads ShapeJob, fits the jobs that name
//! this worker (`worker == --index`, the mapper's `object_id mod n_workers`) and publishes one
//! ShapeResult per such job, in the order the jobs came, naming the job in its header's
//! `inputs` and copying its frame id and stamp. Jobs of other workers are neither fitted nor
//! named, so each worker replays alone (`nfslam replay RUN.mcap --service shape-worker`).
//!
//! The process is `shape-worker-<index>` everywhere: bus node, header `producer`, heartbeat
//! service name, log file; its messages are numbered in bus lane `index + 1`. It subscribes to
//! ShapeJob before its first heartbeat: a restarted worker's first heartbeat (a later
//! incarnation) is what makes the mapper send it the jobs its predecessor held. A job that cannot be fitted (a malformed message, or what the shape
//! library rejects: no points, NaN points, a degenerate box, every view behind the camera)
//! answers `InvalidInput` with the reason, logged and counted (`dropped` in the heartbeat);
//! the worker never exits on bad input. A job it already holds or answered is dropped unnamed.
//! Jobs are taken from the bus while a fit runs too ([`JOB_POLL`]), so the mapper never waits
//! in its publish on this worker's full buffer (tracking would wait for the fit).
//!
//! Models: the NF model for `nf`, `nf-mask`, `surface`, the DeepSDF baseline for `dsp`,
//! `dsp-stereo` (loaded by the first job that needs it). The `dsp` configuration (DSP-SLAM
//! with lidar) reads the scans of `--lidar DIR` (a KITTI-layout `velodyne/` with `calib.txt`
//! beside it): each view's scan inside the job's box (`nfslam_objects::lidar`). Without
//! `--lidar` a `dsp` job answers `InvalidInput`, as does one whose scan is missing or
//! unreadable (the reason names the file) or whose box holds no scan point (out of range).
//! A replay takes the same argument after `--`.

mod wire;

use anyhow::{Context, Result};
use clap::Parser;
use nfslam_bus::runtime::{Counters, Heartbeat, Shutdown};
use nfslam_bus::{Bus, MessageMeta, Publisher, RunWaiter, Subscriber};
use nfslam_msgs::markers::{ShapeJobTopic, ShapeResultTopic};
use nfslam_msgs::{InputRef, ServiceState, Topic, TopicId};
use nfslam_objects::lidar::LidarScans;
use nfslam_objects::messages::{FitConfig, FitStatus};
use nfslam_objects::worker::Worker;
use nfslam_shape::ShapeModel;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Duration;

/// A shape-worker process.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Run prefix shared by every process of the run.
    #[arg(long)]
    prefix: String,
    /// This worker's index: it fits the jobs whose `worker` field equals it.
    #[arg(long, default_value_t = 0)]
    index: u32,
    /// NF shape model (base path of `.json` + `.safetensors`). Default: the shipped model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// DeepSDF baseline model for `dsp` / `dsp-stereo`. Default: the shipped model.
    #[arg(long)]
    deepsdf_model: Option<PathBuf>,
    /// Lidar scans for `dsp` jobs: a KITTI-layout `velodyne/` directory (`NNNNNN.bin` by frame
    /// id) with the sequence's `calib.txt` (its `Tr`) beside it.
    #[arg(long)]
    lidar: Option<PathBuf>,
    /// Marching-cubes cells per axis over the normalised cube [-1, 1]^3.
    #[arg(long, default_value_t = nfslam_objects::worker::MESH_RESOLUTION)]
    mesh_resolution: usize,
}

fn main() {
    nfslam_bus::runtime::init_logging();
    let args = Args::parse();
    let name = format!("shape-worker-{}", args.index);
    if let Err(e) = run(args, &name) {
        tracing::error!("{name}: {e:#}");
        eprintln!("nfslam-shape-worker: {name}: error: {e:#}");
        std::process::exit(1);
    }
}

/// A job of this worker, copied out of shared memory (the sample goes back to the mapper at
/// once, so a queue of jobs never holds its publisher's memory).
struct Queued {
    seq: u64,
    frame_id: u64,
    stamp_ns: u64,
    bytes: Vec<u8>,
}

/// How often the worker takes the jobs that arrive while a fit runs. The mapper publishes a
/// frame's jobs together and the job topic's reader buffer holds 8, so the mapper waits at
/// most this long on a worker that is fitting, and only after a burst of more than 8 jobs.
const JOB_POLL: Duration = Duration::from_millis(10);

/// Takes every job waiting in the bus into `queue`: those of worker `index` that this
/// process neither holds nor answered. Another worker's job, or one held or answered already
/// (the mapper re-sends a worker's jobs when it restarts: only the restarted one fits them),
/// is passed over.
fn take_jobs(
    jobs: &Subscriber<ShapeJobTopic>,
    index: u32,
    queue: &mut VecDeque<Queued>,
    seen: &mut std::collections::BTreeSet<(u64, u32)>,
) -> Result<()> {
    while let Some((msg, header)) = jobs.try_recv()? {
        let root = msg.root();
        if root.worker() != index || !seen.insert((root.object_id(), root.revision())) {
            continue;
        }
        queue.push_back(Queued {
            seq: header.seq,
            frame_id: header.frame_id,
            stamp_ns: header.stamp_ns,
            bytes: msg.bytes().to_vec(),
        });
    }
    Ok(())
}

/// The two workers (NF, DeepSDF), each made when a job first needs it.
struct Workers {
    nf_path: PathBuf,
    deepsdf_path: PathBuf,
    mesh_resolution: usize,
    nf: Option<Worker>,
    deepsdf: Option<Result<Worker, String>>,
}

impl Workers {
    fn get(&mut self, config: FitConfig) -> Result<&mut Worker, String> {
        let res = self.mesh_resolution;
        let load = |p: &PathBuf| {
            ShapeModel::load(p)
                .map(|m| {
                    let mut w = Worker::new(m);
                    w.mesh_resolution = res;
                    w
                })
                .map_err(|e| format!("the shape model {} cannot be loaded: {e}", p.display()))
        };
        if matches!(config, FitConfig::Dsp | FitConfig::DspStereo) {
            let path = self.deepsdf_path.clone();
            return self
                .deepsdf
                .get_or_insert_with(|| load(&path))
                .as_mut()
                .map_err(|e| e.clone());
        }
        match &mut self.nf {
            Some(w) => Ok(w),
            None => unreachable!("the NF worker is made at start-up"),
        }
    }
}

fn run(args: Args, name: &str) -> Result<()> {
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    if !(4..=256).contains(&args.mesh_resolution) {
        anyhow::bail!(
            "--mesh-resolution {}: must be within 4..=256 cells per axis",
            args.mesh_resolution
        );
    }
    let nf_path = args
        .model
        .clone()
        .unwrap_or_else(ShapeModel::default_nf_path);
    let nf = ShapeModel::load(&nf_path)
        .with_context(|| format!("loading the NF shape model {}", nf_path.display()))?;
    let mut nf = Worker::new(nf);
    nf.mesh_resolution = args.mesh_resolution;
    let mut workers = Workers {
        nf_path,
        deepsdf_path: args
            .deepsdf_model
            .clone()
            .unwrap_or_else(ShapeModel::default_deepsdf_path),
        mesh_resolution: args.mesh_resolution,
        nf: Some(nf),
        deepsdf: None,
    };
    tracing::debug!("{name}: NF model {}", workers.nf_path.display());
    let mut lidar = match &args.lidar {
        Some(dir) => Some(
            LidarScans::open(dir).map_err(|e| anyhow::anyhow!("--lidar {}: {e}", dir.display()))?,
        ),
        None => None,
    };
    // Lane index + 1: the workers' results and heartbeats are numbered apart, so the
    // mapper's input references to them stay unambiguous.
    let bus = Bus::with_lane(&args.prefix, name, u64::from(args.index) + 1)?;
    let jobs = Subscriber::<ShapeJobTopic>::with_defaults(&bus)?;
    let mut results = Publisher::<ShapeResultTopic>::with_defaults(&bus, name)?;
    let waiter = RunWaiter::new(&bus)?;
    let mut heartbeat = Heartbeat::new(&bus, name)?;
    // Spans per job (`fit`, `publish`) and the waits between: `nfslam run` counts the
    // workers' CPU with the other services'.
    let mut prof = nfslam_profile::Profiler::from_env(name);
    let mut counters = Counters::default();
    let mut queue: VecDeque<Queued> = VecDeque::new();
    let mut seen: std::collections::BTreeSet<(u64, u32)> = Default::default();
    let (mut fitted, mut invalid) = (0u64, 0u64);
    heartbeat.beat(ServiceState::Running, counters, "")?;
    loop {
        let stopping = shutdown.requested();
        // Take every queued job first, then fit one.
        take_jobs(&jobs, args.index, &mut queue, &mut seen)?;
        if let Some(q) = queue.pop_front() {
            let m = ShapeJobTopic::root(&q.bytes).context("re-reading a verified ShapeJob")?;
            let inputs = [InputRef::new(TopicId::ShapeJob, q.seq)];
            let meta = MessageMeta {
                frame_id: q.frame_id,
                stamp_ns: q.stamp_ns,
                inputs: &inputs,
            };
            // The fit runs beside the heartbeat (a fit can outlast the launcher's heartbeat
            // timeout on a loaded machine).
            let t = prof.now();
            let answer = std::thread::scope(|scope| -> Result<Result<_, String>> {
                let (done_tx, done_rx) = std::sync::mpsc::channel();
                let (workers, lidar, m) = (&mut workers, &mut lidar, &m);
                let fit = scope.spawn(move || {
                    let r = wire::job_of(m).and_then(|job| {
                        let w = workers.get(job.config)?;
                        match (job.config, lidar.as_mut()) {
                            (FitConfig::Dsp, Some(scans)) => {
                                let points = scans.job_points(&job).map_err(|e| {
                                    format!(
                                        "object {} revision {}: lidar: {e}",
                                        job.object_id, job.revision
                                    )
                                })?;
                                if points.is_empty() {
                                    return Err(format!(
                                        "object {} revision {}: lidar: no scan point inside the object's box in its {} views",
                                        job.object_id,
                                        job.revision,
                                        job.views.len()
                                    ));
                                }
                                Ok(w.run_with_lidar(&job, points))
                            }
                            _ => Ok(w.run(&job)),
                        }
                    });
                    // The receiver outlives the scope's threads; a send cannot fail here.
                    let _ = done_tx.send(());
                    r
                });
                // Beat while the fit runs, and go on the moment it ends (no polling delay).
                // Meanwhile take the jobs that come (every worker reads every job): a full
                // buffer would hold the mapper in its publish, i.e. tracking would wait for
                // this fit.
                while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                    done_rx.recv_timeout(JOB_POLL)
                {
                    take_jobs(&jobs, args.index, &mut queue, &mut seen)?;
                    heartbeat.tick(ServiceState::Running, counters)?;
                }
                fit.join()
                    .map_err(|_| anyhow::anyhow!("the shape fit panicked"))
            })?;
            let t = prof.record("fit", q.frame_id, t);
            let (status, what) = match &answer {
                Ok(r) => {
                    results.publish(&meta, |fbb, h| wire::shape_result(fbb, h, r))?;
                    (r.status, r.reason.clone())
                }
                Err(reason) => {
                    let u = wire::undecodable(&m, reason.clone());
                    results.publish(&meta, |fbb, h| wire::undecodable_result(fbb, h, &u))?;
                    (FitStatus::InvalidInput, reason.clone())
                }
            };
            prof.record("publish", q.frame_id, t);
            prof.frame_done();
            counters.processed += 1;
            counters.published += 1;
            if status.usable() {
                fitted += 1;
                tracing::debug!(
                    "object {} revision {} (frame {}): {status:?}",
                    m.object_id(),
                    m.revision(),
                    q.frame_id
                );
            } else {
                invalid += 1;
                counters.dropped += 1;
                tracing::warn!(
                    "object {} revision {} (frame {}): {status:?}: {what}",
                    m.object_id(),
                    m.revision(),
                    q.frame_id
                );
            }
        }
        heartbeat.tick(ServiceState::Running, counters)?;
        if !queue.is_empty() {
            continue;
        }
        if stopping {
            break;
        }
        let t = prof.now();
        waiter.wait(Duration::from_millis(100))?;
        prof.record(nfslam_profile::profiler::WAIT, u64::MAX, t);
    }
    heartbeat.beat(ServiceState::Stopped, counters, "")?;
    if let Err(e) = prof.write() {
        tracing::warn!("cannot write the profile: {e}");
    }
    tracing::info!(
        "{name}: answered {} jobs: {fitted} fitted, {invalid} invalid, diverged or failed",
        counters.processed
    );
    Ok(())
}
