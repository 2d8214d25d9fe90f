//! The services the launcher knows: their binaries, the topics they read, and the order in
//! which a run starts and stops them.

use nfslam_msgs::TopicId;

/// Static description of one service process.
#[derive(Debug)]
pub struct ServiceSpec {
    /// Service name in launch configs and headers (`producer`).
    pub name: &'static str,
    /// Binary name, found next to the `nfslam` executable.
    pub binary: &'static str,
    /// Topics it subscribes to (`None` = every topic).
    pub inputs: Option<&'static [TopicId]>,
    /// Topics it publishes.
    pub outputs: &'static [TopicId],
    /// Position in the graph, upstream first: stopping follows this order, starting the
    /// reverse, so that readers exist before writers and drain after them.
    pub stage: u8,
}

/// Every service of the system (the object pipeline adds its own entries).
pub static SERVICES: &[ServiceSpec] = &[
    ServiceSpec {
        name: "player",
        binary: "nfslam-player",
        inputs: Some(&[]),
        outputs: &[TopicId::StereoFrame, TopicId::Detections],
        stage: 0,
    },
    ServiceSpec {
        name: "detector",
        binary: "nfslam-detector",
        inputs: Some(&[TopicId::StereoFrame]),
        outputs: &[TopicId::Detections],
        stage: 1,
    },
    ServiceSpec {
        name: "frontend",
        binary: "nfslam-frontend",
        inputs: Some(&[TopicId::StereoFrame, TopicId::Detections]),
        outputs: &[TopicId::FrameFeatures],
        stage: 2,
    },
    ServiceSpec {
        name: "mapper",
        binary: "nfslam-mapper",
        // Health: the first heartbeat of a restarted shape worker (its jobs are sent again).
        inputs: Some(&[
            TopicId::FrameFeatures,
            TopicId::ShapeResult,
            TopicId::Health,
        ]),
        outputs: &[
            TopicId::CameraPose,
            TopicId::KeyframeUpdate,
            TopicId::MapUpdate,
            TopicId::ShapeJob,
            TopicId::ObjectUpdate,
        ],
        stage: 4,
    },
    // `[run] shape_workers` processes `shape-worker-<k>` (the launcher names them).
    ServiceSpec {
        name: "shape-worker",
        binary: "nfslam-shape-worker",
        inputs: Some(&[TopicId::ShapeJob]),
        outputs: &[TopicId::ShapeResult],
        stage: 5,
    },
    ServiceSpec {
        name: "recorder",
        binary: "nfslam-recorder",
        inputs: None,
        outputs: &[],
        stage: 9,
    },
];

/// The spec of a service by name.
pub fn spec(name: &str) -> Option<&'static ServiceSpec> {
    SERVICES.iter().find(|s| s.name == name)
}

/// Whether a service reads a topic.
pub fn reads(spec: &ServiceSpec, topic: TopicId) -> bool {
    spec.inputs.is_none_or(|t| t.contains(&topic))
}

/// Path of a service binary: next to the running `nfslam` executable.
pub fn binary_path(spec: &ServiceSpec) -> anyhow::Result<std::path::PathBuf> {
    let exe = std::env::current_exe()?;
    let dir = exe
        .parent()
        .ok_or_else(|| anyhow::anyhow!("cannot locate the directory of {}", exe.display()))?;
    let path = dir.join(spec.binary);
    if !path.is_file() {
        anyhow::bail!(
            "service binary {} not found next to nfslam in {} (build every binary: cargo build --release --bins)",
            spec.binary,
            dir.display()
        );
    }
    Ok(path)
}

/// Exit status of a service whose failure a restart cannot cure (the recorder on a full disk):
/// the launcher does not restart it and stops the run with its error.
pub const EXIT_FATAL: i32 = 3;

/// Starts a service with its output appended to `log`, in its own process group: a terminal
/// Ctrl-C reaches only the launcher, which then stops the graph in order. `incarnation` is 0
/// for the first start and the restart count after that (`NFSLAM_INCARNATION`: the service's
/// sequence numbers continue in a new range instead of repeating).
/// Directory the services started by [`spawn`] write their profiles to (`nfslam run` sets
/// it once per run; unset, services record nothing).
static PROFILE_DIR: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();

/// Makes every service started later write its time profile into `dir`
/// (`nfslam_profile::PROFILE_DIR_ENV`); the first call wins.
pub fn set_profile_dir(dir: std::path::PathBuf) {
    let _ = PROFILE_DIR.set(dir);
}

pub fn spawn(
    spec: &ServiceSpec,
    args: &[String],
    log: &std::path::Path,
    incarnation: u64,
) -> anyhow::Result<std::process::Child> {
    spawn_with(spec, args, log, incarnation, &[])
}

/// [`spawn`] with extra environment variables (resume, input completion).
pub fn spawn_with(
    spec: &ServiceSpec,
    args: &[String],
    log: &std::path::Path,
    incarnation: u64,
    env: &[(String, String)],
) -> anyhow::Result<std::process::Child> {
    use anyhow::Context;
    let bin = binary_path(spec)?;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("cannot open log {}", log.display()))?;
    let mut cmd = std::process::Command::new(&bin);
    cmd.args(args)
        .envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        .env(nfslam_msgs::INCARNATION_ENV, incarnation.to_string())
        .envs(
            PROFILE_DIR
                .get()
                .map(|d| (nfslam_profile::PROFILE_DIR_ENV, d)),
        )
        .env(
            nfslam_bus::runtime::LOG_FORMAT_ENV,
            nfslam_bus::runtime::log_format().as_str(),
        )
        .stdin(std::process::Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file);
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    cmd.spawn()
        .with_context(|| format!("cannot start {}", bin.display()))
}

/// The last `lines` lines of a service log (empty if it cannot be read).
pub fn log_tail(path: &std::path::Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// Asks a service to drain and exit (SIGTERM).
pub fn terminate(child: &std::process::Child) {
    let pid = nix::unistd::Pid::from_raw(child.id() as i32);
    let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
}
