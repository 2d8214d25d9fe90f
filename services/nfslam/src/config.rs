//! Launch configs (`deploy/*.toml`): the TOML schema and its checks. Parsing names the file
//! and what is wrong; it never panics on any input (fuzzed: `fuzz/fuzz_targets/launch_config.rs`).

use super::graph;
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The launch config shipped as `deploy/default.toml`, used when no config file is found.
const DEFAULT_CONFIG: &str = include_str!("../../../deploy/default.toml");

/// Where the frames come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// A synthetic street generated on the fly.
    Sim,
    /// A KITTI odometry sequence directory.
    Kitti,
    /// The recorded inputs of an MCAP file.
    Mcap,
}

/// A launch config (`deploy/*.toml`).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LaunchConfig {
    /// Run-wide settings.
    pub run: RunSection,
    /// The source of frames.
    pub source: SourceSection,
    /// Restart limits.
    #[serde(default)]
    pub restart: RestartSection,
    /// The object pipeline.
    #[serde(default)]
    pub objects: ObjectsSection,
    /// The services to run.
    pub service: Vec<ServiceSection>,
}

/// `[run]`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Run name (output subdirectory).
    pub name: String,
    /// Topic prefix, or "auto".
    #[serde(default = "auto")]
    pub prefix: String,
    /// Output directory.
    pub out_dir: PathBuf,
    /// realtime | max | lockstep.
    #[serde(default = "lockstep")]
    pub rate: String,
    /// Topic whose recording the player waits for in lockstep.
    #[serde(default = "stereo_frame")]
    pub lockstep_topic: String,
    /// Seconds without any heartbeat before a service counts as hung and is killed. Every
    /// service beats from a thread of its own once per second, also while it waits for input
    /// or for a reader (backpressure): only a frozen process goes silent.
    #[serde(default = "fifteen")]
    pub heartbeat_timeout_s: f64,
    /// Seconds a service may report itself busy without any progress (no input taken, no
    /// message sent) before it counts as stuck and is killed. Waiting for input or for a
    /// reader never counts.
    #[serde(default = "stall_default")]
    pub stall_timeout_s: f64,
    /// Shape workers: a `[[service]] name = "shape-worker"` section starts this many
    /// processes `shape-worker-0`, ... (`object_id mod shape_workers` picks a job's worker);
    /// 0 (or no such section) runs without the object pipeline.
    #[serde(default)]
    pub shape_workers: usize,
    /// Seconds a publisher waits for a living reader with a full buffer before dropping that
    /// reader's copy (counted as undelivered); 0: as long as it takes (the default: a stuck
    /// reader of the graph is killed by the watchdog, a dead one is removed at once).
    #[serde(default)]
    pub delivery_timeout_s: f64,
    /// Hold a CPU wake-up latency request (Linux PM QoS, µs) for the run: idle CPUs answer a
    /// reader's wake-up within this bound (0: they poll instead of halting). Lowers the bus
    /// latency several-fold on virtual machines and deep C-states at the cost of idle power;
    /// needs write access to /dev/cpu_dma_latency (a warning, not an error, without it).
    #[serde(default)]
    pub cpu_latency_us: Option<u32>,
}

/// `[objects]`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectsSection {
    /// Shape-fit configuration of the jobs: nf (default) | nf-mask | dsp | dsp-stereo |
    /// surface.
    #[serde(default)]
    pub config: Option<String>,
    /// Lidar scans for `dsp` (a KITTI-layout `velodyne/` with `calib.txt` beside it), passed
    /// to every shape worker as `--lidar`. Without it `dsp` jobs answer `InvalidInput`.
    #[serde(default)]
    pub lidar: Option<PathBuf>,
}

fn stall_default() -> f64 {
    120.0
}

fn auto() -> String {
    "auto".into()
}
fn lockstep() -> String {
    "lockstep".into()
}
fn stereo_frame() -> String {
    "stereo_frame".into()
}
fn fifteen() -> f64 {
    15.0
}

/// `[source]`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceSection {
    /// sim | kitti | mcap.
    pub kind: SourceKind,
    /// Sim preset.
    #[serde(default)]
    pub preset: Option<String>,
    /// Sim seed.
    #[serde(default)]
    pub seed: Option<u64>,
    /// KITTI directory or MCAP file.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Publish at most this many frames.
    #[serde(default)]
    pub frames: Option<usize>,
    /// Detections for the detector service: a directory of instance PNGs (KITTI-MOTS
    /// layout), a KITTI-MOTS txt file, or a directory of per-frame JSON box files. Default:
    /// the sequence's `instance_0/` (the sim writes one).
    #[serde(default)]
    pub detections: Option<PathBuf>,
    /// Frame rate assumed for a KITTI directory without a timestamp file (Hz; default 10,
    /// KITTI's rate). The player says in its log when it is used.
    #[serde(default)]
    pub nominal_rate_hz: Option<f64>,
}

/// `[restart]`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestartSection {
    /// Restarts allowed per window.
    pub max_restarts: usize,
    /// Window in seconds.
    pub window_s: f64,
}

impl Default for RestartSection {
    fn default() -> Self {
        Self {
            max_restarts: 3,
            window_s: 60.0,
        }
    }
}

/// Restart policy of one service.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// A failure ends the run.
    Never,
    /// Restart after a failure, within the `[restart]` limits.
    OnFailure,
}

/// `[[service]]`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceSection {
    /// Service name (see `graph::SERVICES`).
    pub name: String,
    /// Restart policy.
    #[serde(default = "never")]
    pub restart: RestartPolicy,
    /// Extra command-line arguments.
    #[serde(default)]
    pub args: Vec<String>,
}

fn never() -> RestartPolicy {
    RestartPolicy::Never
}

/// Reads a launch config, naming the file in errors.
pub fn load_config(path: Option<&Path>) -> Result<(LaunchConfig, String)> {
    let (text, origin) = match path {
        Some(p) => (
            std::fs::read_to_string(p)
                .with_context(|| format!("cannot read launch config {}", p.display()))?,
            p.display().to_string(),
        ),
        None => {
            let p = Path::new("deploy/default.toml");
            match std::fs::read_to_string(p) {
                Ok(t) => (t, p.display().to_string()),
                Err(_) => (
                    DEFAULT_CONFIG.to_string(),
                    "built-in deploy/default.toml".to_string(),
                ),
            }
        }
    };
    let config = parse_config(&text, &origin)?;
    Ok((config, text))
}

/// Parses and checks the text of a launch config; `origin` names it in errors.
pub fn parse_config(text: &str, origin: &str) -> Result<LaunchConfig> {
    let config: LaunchConfig =
        toml::from_str(text).with_context(|| format!("invalid launch config {origin}"))?;
    let seconds = [
        (
            "run.heartbeat_timeout_s",
            config.run.heartbeat_timeout_s,
            true,
        ),
        ("run.stall_timeout_s", config.run.stall_timeout_s, true),
        (
            "run.delivery_timeout_s",
            config.run.delivery_timeout_s,
            false,
        ),
        ("restart.window_s", config.restart.window_s, true),
    ];
    for (key, v, positive) in seconds {
        // Also bounds what Duration::from_secs_f64 accepts.
        if !v.is_finite() || v < 0.0 || (positive && v == 0.0) || v > 1e9 {
            bail!(
                "launch config {origin}: {key} must be a {} number of seconds up to 1e9, not {v}",
                if positive { "positive" } else { "non-negative" }
            );
        }
    }
    if config.run.name.is_empty()
        || config.run.name.contains(['/', '\\'])
        || config.run.name == ".."
    {
        bail!(
            "launch config {origin}: run.name {:?} must be a plain directory name",
            config.run.name
        );
    }
    for s in &config.service {
        if graph::spec(&s.name).is_none() {
            bail!(
                "launch config {origin}: unknown service {:?} (known: {})",
                s.name,
                graph::SERVICES
                    .iter()
                    .map(|s| s.name)
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    if !config.service.iter().any(|s| s.name == "player") {
        bail!("launch config {origin}: the graph needs a player (the source)");
    }
    if !["realtime", "max", "lockstep"].contains(&config.run.rate.as_str()) {
        bail!(
            "launch config {origin}: rate must be realtime, max or lockstep, not {:?}",
            config.run.rate
        );
    }
    check_lockstep_topic(&config, origin)?;
    Ok(config)
}

/// The acknowledged topic must be one a service of the graph publishes, or the player would
/// wait for acknowledgements that never come.
fn check_lockstep_topic(config: &LaunchConfig, origin: &str) -> Result<()> {
    let name = &config.run.lockstep_topic;
    let Some(info) = nfslam_msgs::topic_by_name(name) else {
        bail!("launch config {origin}: lockstep_topic {name:?} is not a topic");
    };
    let produced = config
        .service
        .iter()
        .any(|s| graph::spec(&s.name).is_some_and(|spec| spec.outputs.contains(&info.id)));
    if !produced {
        bail!(
            "launch config {origin}: lockstep_topic {name:?} is published by no service of the graph ({})",
            config
                .service
                .iter()
                .map(|s| s.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}
