//! `nfslam run`: launches the process graph of a TOML launch config, supervises it (reaps
//! children, restarts by policy, watches heartbeats) and stops it in order: at end of data,
//! on SIGINT/SIGTERM, or when a service fails for good.

use crate::config::{
    LaunchConfig, RestartPolicy, ServiceSection, SourceKind, SourceSection, load_config,
};
use crate::graph::{self, ServiceSpec};
use crate::watchdog::Liveness;
use anyhow::{Context, Result, bail};
use nfslam_bus::runtime::Shutdown;
use nfslam_bus::{Bus, Subscriber};
use nfslam_msgs::markers::HealthTopic;
use nfslam_msgs::{ServiceState, TopicId};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::process::{Child, ExitStatus};
use std::time::{Duration, Instant};

/// Arguments of `nfslam run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Launch config (TOML). Default: deploy/default.toml, or the built-in copy of it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override the source kind: sim, kitti or mcap.
    #[arg(long)]
    pub source: Option<SourceKind>,
    /// Override the source path (KITTI directory or MCAP file).
    #[arg(long)]
    pub source_path: Option<PathBuf>,
    /// Publish at most this many frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Override the output directory.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    /// Override the run prefix ("auto" for a fresh one).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Override the rate: realtime, max or lockstep.
    #[arg(long)]
    pub rate: Option<String>,
    /// Print the run summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// What a run reports at the end.
#[derive(Debug, Serialize)]
pub struct RunSummary {
    /// The recording.
    pub recording: PathBuf,
    /// Run prefix used.
    pub prefix: String,
    /// Stale iceoryx2 nodes of dead processes removed at start.
    pub stale_nodes_removed: u64,
    /// Exit status per service ("ok", "exit N", "signal N").
    pub services: BTreeMap<String, String>,
    /// Restarts per service.
    pub restarts: BTreeMap<String, usize>,
    /// Frames the source published (from its last heartbeat).
    pub frames_published: u64,
    /// Messages the source could not deliver to a reader that stopped reading (dead reader).
    pub undelivered: u64,
    /// Wall time in seconds.
    pub seconds: f64,
    /// Whether every service ended cleanly.
    pub ok: bool,
    /// Where the time went: CPU per frame per service and stage, waiting, end-to-end
    /// latency (from the profiles the services wrote; `trace.json` beside the recording
    /// holds every span).
    pub profile: Option<nfslam_profile::RunProfile>,
    /// The objects of the run (from the recording), when it ran shape workers.
    pub objects: Option<nfslam_record::ObjectsSummary>,
}

struct Running {
    /// Process name: the service name, or `shape-worker-<k>` for the k-th shape worker.
    name: String,
    section: ServiceSection,
    spec: &'static ServiceSpec,
    args: Vec<String>,
    log: PathBuf,
    child: Option<Child>,
    status: Option<ExitStatus>,
    restarts: VecDeque<Instant>,
    total_restarts: usize,
    liveness: Liveness,
    stopping: bool,
}

fn describe(status: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(0), _) => "ok".into(),
        (Some(c), _) => format!("exit {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown".into(),
    }
}

/// The prepared source of a run.
struct PreparedSource {
    /// The player's source arguments.
    player_args: Vec<String>,
    /// Frames to publish, if known.
    frames: Option<usize>,
    /// Human description (recorded in the MCAP metadata).
    desc: String,
    /// The KITTI-layout sequence directory (sim and kitti sources).
    sequence_dir: Option<PathBuf>,
}

/// Prepares the source: generates the sim sequence if needed, and checks the directory.
fn source_args(config: &LaunchConfig, run_dir: &Path) -> Result<PreparedSource> {
    let src = &config.source;
    match src.kind {
        SourceKind::Kitti => {
            let dir = src
                .path
                .clone()
                .context("source kind kitti needs a path (--source-path DIR or [source] path)")?;
            let desc = format!("kitti:{}", dir.display());
            kitti_layout(dir, src.frames, src.nominal_rate_hz, desc)
        }
        SourceKind::Mcap => {
            let file = src
                .path
                .clone()
                .context("source kind mcap needs a path (--source-path FILE or [source] path)")?;
            let mut args = vec!["--mcap".into(), file.display().to_string()];
            if let Some(f) = src.frames {
                args.extend(["--frames".into(), f.to_string()]);
            }
            Ok(PreparedSource {
                player_args: args,
                frames: src.frames,
                desc: format!("mcap:{}", file.display()),
                sequence_dir: None,
            })
        }
        SourceKind::Sim => {
            let preset = src.preset.clone().unwrap_or_else(|| "small".into());
            let seed = src.seed.unwrap_or(1);
            let dir = run_dir.join(format!("sim-{preset}-{seed}"));
            crate::sim_source::generate(&dir, &preset, seed, src.frames)?;
            kitti_layout(dir, src.frames, None, format!("sim:{preset}:seed={seed}"))
        }
    }
}

/// A KITTI-layout sequence directory played by the player, at most `frames` of it.
fn kitti_layout(
    dir: PathBuf,
    frames: Option<usize>,
    nominal_rate_hz: Option<f64>,
    desc: String,
) -> Result<PreparedSource> {
    let opts = nfslam_kitti::OpenOptions {
        nominal_rate_hz: nominal_rate_hz
            .unwrap_or(nfslam_kitti::OpenOptions::default().nominal_rate_hz),
    };
    let seq = nfslam_kitti::OdometrySequence::open_with(&dir, &opts)?;
    let n = frames.map_or(seq.len, |f| f.min(seq.len));
    Ok(PreparedSource {
        player_args: vec![
            "--kitti".into(),
            dir.display().to_string(),
            "--frames".into(),
            n.to_string(),
            "--nominal-rate-hz".into(),
            opts.nominal_rate_hz.to_string(),
        ],
        frames: Some(n),
        desc,
        sequence_dir: Some(dir),
    })
}

/// The detector's source arguments: `[source] detections`, else the sequence's `instance_0/`.
fn detector_source(src: &SourceSection, sequence_dir: Option<&Path>) -> Result<Vec<String>> {
    let path = match (&src.detections, sequence_dir) {
        (Some(p), _) => p.clone(),
        (None, Some(dir)) if dir.join("instance_0").is_dir() => dir.join("instance_0"),
        (None, dir) => bail!(
            "the detector service needs detections: set [source] detections (instance PNG directory, KITTI-MOTS txt or JSON box directory){}",
            dir.map(|d| format!("; {} has no instance_0/", d.display()))
                .unwrap_or_default()
        ),
    };
    let flag = if path.is_file() {
        "--mots-txt"
    } else if path.is_dir() {
        let has_json = std::fs::read_dir(&path)
            .with_context(|| format!("cannot read detections directory {}", path.display()))?
            .filter_map(|e| e.ok())
            .any(|e| e.path().extension().is_some_and(|x| x == "json"));
        if has_json { "--boxes" } else { "--masks" }
    } else {
        bail!("[source] detections {} does not exist", path.display());
    };
    Ok(vec![flag.into(), path.display().to_string()])
}

/// Runs the graph to completion.
pub fn run(args: RunArgs) -> Result<()> {
    let started = Instant::now();
    let (mut config, _text) = load_config(args.config.as_deref())?;
    if let Some(k) = args.source {
        config.source.kind = k;
    }
    if let Some(p) = &args.source_path {
        config.source.path = Some(p.clone());
    }
    if let Some(f) = args.frames {
        config.source.frames = Some(f);
    }
    if let Some(d) = &args.out_dir {
        config.run.out_dir = d.clone();
    }
    if let Some(p) = &args.prefix {
        config.run.prefix = p.clone();
    }
    if let Some(r) = &args.rate {
        if !["realtime", "max", "lockstep"].contains(&r.as_str()) {
            bail!("--rate must be realtime, max or lockstep, not {r:?}");
        }
        config.run.rate = r.clone();
    }
    if config.source.kind == SourceKind::Mcap && config.service.iter().any(|s| s.name == "detector")
    {
        // The player republishes the recording's detections (if it has any): a second
        // producer would change what the front-end sees.
        tracing::info!(
            "source mcap: the detector is not started (the recorded detections are replayed)"
        );
        config.service.retain(|s| s.name != "detector");
    }
    if config.run.rate == "lockstep" && !config.service.iter().any(|s| s.name == "recorder") {
        bail!(
            "rate lockstep needs the recorder in the graph (it acknowledges each frame); use --rate max or add [[service]] name = \"recorder\""
        );
    }
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let _qos = config.run.cpu_latency_us.and_then(|us| {
        match nfslam_bus::runtime::CpuLatencyRequest::hold(us) {
            Ok(q) => {
                tracing::info!("holding a {us} us CPU wake-up latency request for the run");
                Some(q)
            }
            Err(e) => {
                tracing::warn!(
                    "cpu_latency_us = {us}: cannot write {} ({e}); running with the default idle policy",
                    nfslam_bus::runtime::CpuLatencyRequest::DEVICE
                );
                None
            }
        }
    });

    // Stale shared memory of runs whose processes all died without cleaning up (kill -9).
    // Runs still going are left alone, even their dead nodes (their launchers handle them).
    let (removed, failed) = nfslam_bus::cleanup_dead_runs();
    let stale = removed.len() as u64;
    if stale > 0 || failed > 0 {
        tracing::info!(
            "removed stale iceoryx2 resources of {stale} dead node(s) of dead runs ({failed} could not be removed): {}",
            removed
                .iter()
                .map(|n| if n.is_empty() {
                    "(unnamed)"
                } else {
                    n.as_str()
                })
                .collect::<Vec<_>>()
                .join(", ")
        );
    }

    let run_dir = config.run.out_dir.join(&config.run.name);
    let log_dir = run_dir.join("logs");
    std::fs::create_dir_all(&log_dir)
        .with_context(|| format!("cannot create {}", log_dir.display()))?;
    let recording = run_dir.join("run.mcap");
    let prefix = if config.run.prefix == "auto" {
        format!("nfslam-{}-{}", config.run.name, std::process::id())
    } else {
        config.run.prefix.clone()
    };
    let PreparedSource {
        player_args: player_source,
        frames: total_frames,
        desc: source_desc,
        sequence_dir,
    } = source_args(&config, &run_dir)?;
    let has_recorder = config.service.iter().any(|s| s.name == "recorder");
    let profile_dir = run_dir.join("profile");
    let _ = std::fs::remove_dir_all(&profile_dir);
    graph::set_profile_dir(profile_dir.clone());
    // The launcher's own CPU from here on (preparing a sim source renders it first).
    let launcher_cpu_start = nfslam_profile::process_cpu_seconds().map_or(0.0, |(u, s)| u + s);
    // An MCAP source declares each frame's inputs complete (it knows what the recording holds):
    // services then never decide by a wall-clock timeout.
    let mut base_env: Vec<(String, String)> = Vec::new();
    if config.source.kind == SourceKind::Mcap {
        base_env.push((nfslam_bus::runtime::COMPLETE_INPUTS_ENV.into(), "1".into()));
    }
    // A restarted service rebuilds its state from the run's recording.
    let mut resume_env = base_env.clone();
    if has_recorder {
        resume_env.push((
            nfslam_bus::runtime::RESUME_RECORDING_ENV.into(),
            recording.display().to_string(),
        ));
    }

    if nfslam_bus::run_is_alive(&prefix) {
        bail!(
            "prefix {prefix} is in use by a run that is still going: two runs with one prefix would see each other's topics; use prefix = \"auto\" or another prefix"
        );
    }
    let bus = Bus::new(&prefix, "launcher")?;
    let health = Subscriber::<HealthTopic>::with_defaults(&bus)?;

    // Order services by graph stage: start downstream (readers) first, the source last.
    let workers = if config.service.iter().any(|s| s.name == "shape-worker") {
        config.run.shape_workers
    } else {
        0
    };
    let mut services: Vec<Running> = Vec::new();
    for (section, index) in config.service.iter().flat_map(|s| {
        let n = if s.name == "shape-worker" { workers } else { 1 };
        (0..n).map(move |k| (s, (s.name == "shape-worker").then_some(k)))
    }) {
        let spec = graph::spec(&section.name).expect("validated");
        let name = index.map_or_else(|| spec.name.to_string(), |k| format!("{}-{k}", spec.name));
        let mut a = vec!["--prefix".to_string(), prefix.clone()];
        match spec.name {
            "mapper" => {
                a.extend(["--shape-workers".into(), workers.to_string()]);
                a.extend(["--rate".into(), config.run.rate.clone()]);
                if let Some(c) = &config.objects.config {
                    a.extend(["--shape-config".into(), c.clone()]);
                }
            }
            "shape-worker" => {
                a.extend(["--index".into(), index.unwrap_or(0).to_string()]);
                if let Some(dir) = &config.objects.lidar {
                    // The worker's own check (directory, calib.txt with Tr), before anything runs.
                    nfslam_objects::lidar::LidarScans::open(dir)
                        .map_err(|e| anyhow::anyhow!("[objects] lidar: {e}"))?;
                    a.extend(["--lidar".into(), dir.display().to_string()]);
                }
            }
            "player" => {
                a.extend(player_source.iter().cloned());
                a.extend(["--rate".into(), config.run.rate.clone()]);
                let readers = config
                    .service
                    .iter()
                    .filter(|s| {
                        graph::reads(
                            graph::spec(&s.name).expect("validated"),
                            TopicId::StereoFrame,
                        )
                    })
                    .count();
                a.extend(["--wait-subscribers".into(), readers.to_string()]);
                a.extend([
                    "--delivery-timeout-s".into(),
                    config.run.delivery_timeout_s.to_string(),
                ]);
                if has_recorder {
                    // Every rate: exit only once the last frame has gone through the graph.
                    a.push("--end-ack".into());
                }
                // Stay until the launcher has read the end-of-data heartbeat (it then stops
                // the graph), so that no reader misses the player's last messages.
                a.extend(["--linger-s".into(), "30".into()]);
            }
            "detector" => {
                let own = ["--masks", "--mots-txt", "--boxes"];
                if !section.args.iter().any(|x| own.contains(&x.as_str())) {
                    a.extend(detector_source(&config.source, sequence_dir.as_deref())?);
                }
            }
            "recorder" => {
                a.extend(["--out".into(), recording.display().to_string()]);
                a.extend(["--source-desc".into(), source_desc.clone()]);
                // Acknowledgements in every rate: lockstep paces on them, the other rates
                // wait for the last one at end of data.
                a.extend(["--lockstep-topic".into(), config.run.lockstep_topic.clone()]);
            }
            _ => {}
        }
        a.extend(section.args.iter().cloned());
        services.push(Running {
            log: log_dir.join(format!("{name}.log")),
            name,
            section: section.clone(),
            spec,
            args: a,
            child: None,
            status: None,
            restarts: VecDeque::new(),
            total_restarts: 0,
            liveness: Liveness::new(Instant::now()),
            stopping: false,
        });
    }
    services.sort_by_key(|s| std::cmp::Reverse(s.spec.stage));
    for s in &services {
        let _ = std::fs::remove_file(&s.log);
    }
    tracing::info!(
        "run {} (prefix {prefix}): {} -> {}",
        config.run.name,
        source_desc,
        recording.display()
    );
    // Downstream first, one stage at a time: each service must report ready (its first
    // heartbeat, sent once it has subscribed) before the next starts, so that no exchange
    // (heartbeats included) happens before the recorder listens.
    let ready_timeout = crate::watchdog::STARTUP_TIMEOUT;
    let mut stages: Vec<u8> = services
        .iter()
        .filter(|s| s.name != "player")
        .map(|s| s.spec.stage)
        .collect();
    stages.sort_unstable_by(|a, b| b.cmp(a));
    stages.dedup();
    for stage in stages {
        for s in services
            .iter_mut()
            .filter(|s| s.spec.stage == stage && s.name != "player")
        {
            s.child = Some(graph::spawn_with(s.spec, &s.args, &s.log, 0, &base_env)?);
            tracing::debug!("started {} ({})", s.name, s.args.join(" "));
        }
        let mut waiting: Vec<String> = services
            .iter()
            .filter(|s| s.spec.stage == stage && s.name != "player")
            .map(|s| s.name.clone())
            .collect();
        let since = Instant::now();
        while !waiting.is_empty() {
            if let Some((msg, _)) = health.recv_timeout(Duration::from_millis(200))? {
                // Ready: its first beat after start-up (it beats Running once subscribed).
                if msg.root().state() != ServiceState::Starting {
                    let name = msg.root().service().unwrap_or_default().to_string();
                    waiting.retain(|w| *w != name);
                }
            }
            for s in services.iter_mut() {
                if let Some(st) = s.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                    bail!(
                        "{} exited during start-up ({}); last log lines ({}):\n{}",
                        s.name,
                        describe(&st),
                        s.log.display(),
                        graph::log_tail(&s.log, 12)
                    );
                }
            }
            if since.elapsed() > ready_timeout || shutdown.requested() {
                for s in services.iter().filter_map(|s| s.child.as_ref()) {
                    graph::terminate(s);
                }
                bail!(
                    "{} did not report ready within {:.0} s",
                    waiting.join(", "),
                    ready_timeout.as_secs_f64()
                );
            }
        }
    }
    for s in services.iter_mut().filter(|s| s.name == "player") {
        s.child = Some(graph::spawn_with(s.spec, &s.args, &s.log, 0, &base_env)?);
        tracing::debug!("started {} ({})", s.name, s.args.join(" "));
    }
    // Supervision starts: every service but the player reported ready (its first beat), so
    // the heartbeat timeout applies to it from now on; the player, just started, has the
    // start-up allowance. (Giving the allowance to all let a service frozen within its
    // first second of supervision go unnoticed for a minute.)
    for s in services.iter_mut() {
        if s.name == "player" {
            s.liveness.reset(Instant::now());
        } else {
            s.liveness.running_since(Instant::now());
        }
    }

    let bar = indicatif::ProgressBar::new(total_frames.unwrap_or(0) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} {msg} [{bar:30}] {pos}/{len} frames {elapsed}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_message(format!("{} ", config.run.name));
    let heartbeat_timeout = Duration::from_secs_f64(config.run.heartbeat_timeout_s);
    let stall_timeout = Duration::from_secs_f64(config.run.stall_timeout_s);
    let window = Duration::from_secs_f64(config.restart.window_s);
    let mut frames_published = 0u64;
    let mut undelivered = 0u64;
    let mut failure: Option<String> = None;
    let mut draining = false;

    // Supervision loop.
    loop {
        // Heartbeats: mark services alive; track the source's progress.
        while let Some((msg, _)) = health.try_recv()? {
            let root = msg.root();
            let name = root.service().unwrap_or_default().to_string();
            if let Some(s) = services.iter_mut().find(|s| s.name == name) {
                // A beat of the current incarnation (a killed one's last beats may be queued).
                let current = root.pid() == s.child.as_ref().map_or(0, |c| c.id());
                if current {
                    s.liveness.beat(&root, Instant::now());
                }
            }
            if name == "player" {
                frames_published = root.published();
                undelivered = root.dropped() + root.undelivered();
                bar.set_position(frames_published);
                if root.state() == ServiceState::Stopped && !draining {
                    tracing::debug!("player reported end of data");
                    draining = true;
                }
            }
        }
        if shutdown.requested() && !draining {
            tracing::warn!("signal received: stopping the graph");
            draining = true;
            failure.get_or_insert_with(|| "stopped by signal".into());
        }
        let mut any_running = false;
        for s in services.iter_mut() {
            let Some(child) = s.child.as_mut() else {
                continue;
            };
            match child.try_wait()? {
                None => {
                    any_running = true;
                    let now = Instant::now();
                    if !s.stopping
                        && let Some(why) = s.liveness.verdict(
                            now,
                            heartbeat_timeout,
                            crate::watchdog::STARTUP_TIMEOUT,
                            stall_timeout,
                        )
                    {
                        tracing::error!("{} {why}: killing it", s.name);
                        let _ = child.kill();
                        s.liveness.reset(now);
                    } else if let Some(w) = s.liveness.blocked_warning(now) {
                        tracing::warn!("{} {w}", s.name);
                    }
                }
                Some(status) => {
                    s.child = None;
                    s.status = Some(status);
                    if status.success() {
                        tracing::info!("{} finished", s.name);
                        if s.name == "player" && !draining {
                            draining = true; // end of data
                        }
                        continue;
                    }
                    if s.stopping && s.name != "recorder" {
                        continue;
                    }
                    let now = Instant::now();
                    while s
                        .restarts
                        .front()
                        .is_some_and(|t| now.duration_since(*t) > window)
                    {
                        s.restarts.pop_front();
                    }
                    let why = describe(&status);
                    // Exit status 3: a failure a restart cannot cure (e.g. the recorder's disk
                    // is full); the run stops with the service's error.
                    let fatal = status.code() == Some(graph::EXIT_FATAL);
                    if s.section.restart == RestartPolicy::OnFailure
                        && !draining
                        && !fatal
                        && s.restarts.len() < config.restart.max_restarts
                    {
                        tracing::warn!(
                            "{} failed ({why}); restarting ({} of {} per {:.0} s); last log lines ({}):\n{}",
                            s.name,
                            s.restarts.len() + 1,
                            config.restart.max_restarts,
                            window.as_secs_f64(),
                            s.log.display(),
                            graph::log_tail(&s.log, 3)
                        );
                        s.restarts.push_back(now);
                        s.total_restarts += 1;
                        // Killed (a signal): the unfinished input is retried. Failed with an
                        // error: that input made it fail, the new incarnation skips it.
                        let mut env = resume_env.clone();
                        if status.code().is_some() {
                            env.push((
                                nfslam_bus::runtime::RESUME_SKIP_FAILED_ENV.into(),
                                "1".into(),
                            ));
                        }
                        s.child = Some(graph::spawn_with(
                            s.spec,
                            &s.args,
                            &s.log,
                            s.total_restarts as u64,
                            &env,
                        )?);
                        s.liveness.reset(Instant::now());
                        any_running = true;
                    } else {
                        let msg = format!(
                            "{} failed ({why}); last log lines ({}):\n{}",
                            s.name,
                            s.log.display(),
                            graph::log_tail(&s.log, 12)
                        );
                        tracing::error!("{msg}");
                        failure.get_or_insert(msg);
                        draining = true;
                    }
                }
            }
        }
        if draining {
            // Stop in graph order: the first stage still running gets SIGTERM, drains its
            // inputs and exits; the next stage follows once it is gone.
            let mut order: Vec<usize> = (0..services.len()).collect();
            order.sort_by_key(|&i| services[i].spec.stage);
            for i in order {
                let s = &mut services[i];
                if let Some(child) = s.child.as_ref() {
                    if !s.stopping {
                        s.stopping = true;
                        tracing::debug!("stopping {}", s.name);
                        graph::terminate(child);
                    }
                    break;
                }
            }
        }
        if !any_running && services.iter().all(|s| s.child.is_none()) {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    bar.finish_and_clear();
    // The source's last heartbeat (final counters) may still be queued.
    while let Some((msg, _)) = health.try_recv()? {
        let root = msg.root();
        if root.service() == Some("player") {
            frames_published = root.published();
            undelivered = root.dropped() + root.undelivered();
        }
    }

    let mut statuses = BTreeMap::new();
    let mut restarts = BTreeMap::new();
    let mut ok = failure.is_none();
    for s in &services {
        let st = s
            .status
            .as_ref()
            .map_or("not started".to_string(), describe);
        if st != "ok" {
            ok = false;
        }
        statuses.insert(s.name.clone(), st);
        restarts.insert(s.name.clone(), s.total_restarts);
    }
    let seconds = started.elapsed().as_secs_f64();
    let profile = run_profile(&profile_dir, &run_dir, frames_published, launcher_cpu_start);
    let objects = if workers > 0 && recording.is_file() {
        match nfslam_record::Recording::open(&recording).and_then(|r| r.summary()) {
            Ok(s) => Some(s.objects),
            Err(e) => {
                tracing::warn!("cannot count the objects of {}: {e}", recording.display());
                None
            }
        }
    } else {
        None
    };
    let summary = RunSummary {
        recording: recording.clone(),
        prefix,
        stale_nodes_removed: stale,
        services: statuses,
        restarts,
        frames_published,
        undelivered,
        seconds,
        ok,
        profile,
        objects,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "run {}: {} frames in {:.1} s -> {}",
            config.run.name,
            summary.frames_published,
            summary.seconds,
            recording.display()
        );
        for (name, st) in &summary.services {
            println!("  {name:<10} {st}");
        }
        if let Some(p) = &summary.profile {
            print!("{}", p.to_text());
            println!(
                "  trace (Perfetto / chrome://tracing): {}",
                run_dir.join("trace.json").display()
            );
        }
        if let Some(o) = &summary.objects {
            print!("{}", o.to_text());
        }
        if summary.undelivered > 0 {
            println!(
                "  warning: {} message(s) could not be delivered to a reader that stopped reading (see logs/player.log)",
                summary.undelivered
            );
        }
        println!("summarise it with: nfslam inspect {}", recording.display());
    }
    if let Some(f) = failure {
        bail!("run {} failed: {f}", config.run.name);
    }
    if !ok {
        bail!(
            "run {} ended with failed services (see {})",
            config.run.name,
            log_dir.display()
        );
    }
    Ok(())
}

/// Sums up the profiles the services wrote and writes `trace.json` into the run directory;
/// `None` (with a warning) when there are none or they cannot be read.
fn run_profile(
    dir: &Path,
    run_dir: &Path,
    frames: u64,
    launcher_cpu_start: f64,
) -> Option<nfslam_profile::RunProfile> {
    let profiles = match nfslam_profile::read_profiles(dir) {
        Ok(p) if !p.is_empty() => p,
        Ok(_) => return None,
        Err(e) => {
            tracing::warn!("no time profile: {e}");
            return None;
        }
    };
    let trace = nfslam_profile::trace::chrome_trace(&profiles);
    let path = run_dir.join("trace.json");
    if let Err(e) = std::fs::write(&path, trace.to_string()) {
        tracing::warn!("cannot write {}: {e}", path.display());
    }
    let launcher =
        nfslam_profile::process_cpu_seconds().map_or(0.0, |(u, s)| u + s) - launcher_cpu_start;
    let mut p = nfslam_profile::RunProfile::new(&profiles, frames, launcher);
    let seconds = p.wall_s;
    p.services.push(nfslam_profile::ServiceProfile {
        service: "launcher".into(),
        processes: 1,
        cpu_s: launcher,
        cpu_ms_per_frame: launcher * 1000.0 / frames.max(1) as f64,
        core_share: if seconds > 0.0 {
            launcher / seconds
        } else {
            0.0
        },
        stages: Vec::new(),
    });
    Some(p)
}
