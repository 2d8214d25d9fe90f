//! What every service process needs around the bus: a shutdown flag set by SIGINT/SIGTERM
//! and a once-per-second Health heartbeat for the supervisor, sent by a thread of its own.

use crate::activity::Activity;
use crate::bus::Bus;
use crate::error::BusError;
use crate::publisher::{MessageMeta, Publisher};
use nfslam_msgs::markers::HealthTopic;
use nfslam_msgs::{Health, HealthArgs, ServiceState};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Environment variable selecting the log format of every process (`plain` or `json`); the
/// launcher sets it for the services it starts, so a run logs in one format.
pub const LOG_FORMAT_ENV: &str = "NFSLAM_LOG_FORMAT";

/// How log lines are written.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LogFormat {
    /// Human-readable lines; ANSI colours only when stderr is a terminal (and `NO_COLOR` is
    /// unset), so log files hold plain text.
    #[default]
    Plain,
    /// One JSON object per line (`timestamp`, `level`, `target`, `fields`), for machines.
    Json,
}

impl LogFormat {
    /// The name used on the command line and in [`LOG_FORMAT_ENV`].
    pub fn as_str(self) -> &'static str {
        match self {
            LogFormat::Plain => "plain",
            LogFormat::Json => "json",
        }
    }

    /// Parses `plain` or `json`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "plain" => Some(LogFormat::Plain),
            "json" => Some(LogFormat::Json),
            _ => None,
        }
    }
}

static LOG_FORMAT: std::sync::OnceLock<LogFormat> = std::sync::OnceLock::new();

/// The format this process logs in (set by [`init_logging`]; plain before).
pub fn log_format() -> LogFormat {
    LOG_FORMAT.get().copied().unwrap_or_default()
}

/// Environment variable the launcher sets for a restarted service: the run's recording
/// (first segment), from which a stateful service rebuilds its state (see `nfslam_record::
/// resume`).
pub const RESUME_RECORDING_ENV: &str = "NFSLAM_RESUME_RECORDING";

/// Environment variable `nfslam replay` sets with [`RESUME_RECORDING_ENV`]: rebuild from
/// exactly this many of the predecessors' recorded final outputs (what the restarted service
/// used in the run, from its heartbeats), not from whatever the recording holds.
pub const RESUME_OUTPUTS_ENV: &str = "NFSLAM_RESUME_OUTPUTS";

/// Environment variable the launcher sets (to `1`) for a service restarted after its
/// predecessor exited with an error (not killed by a signal): the input it was working on made
/// it fail, so a service whose outputs are optional for its readers (the detector) skips that
/// one input instead of failing on it again. Services every frame depends on (front-end,
/// mapper) retry it, and fail for good if it fails again.
pub const RESUME_SKIP_FAILED_ENV: &str = "NFSLAM_RESUME_SKIP_FAILED";

/// Environment variable set (to `1`) when the source declares each frame's inputs complete
/// (`control/complete`: an MCAP source, `nfslam replay`): a service waiting for an optional
/// input of a frame then waits for that declaration instead of a wall-clock timeout, so what
/// it decides does not depend on timing.
pub const COMPLETE_INPUTS_ENV: &str = "NFSLAM_COMPLETE_INPUTS";

/// How a restarted service resumes (read from the environment the launcher or replay set).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ResumeFrom {
    /// The run's recording (first segment).
    pub recording: std::path::PathBuf,
    /// Rebuild from exactly this many predecessor final outputs (replay); `None`: from every
    /// one the recording holds now (a live restart).
    pub outputs: Option<u64>,
    /// Skip the first input the predecessor had not finished: it made the predecessor fail.
    pub skip_failed: bool,
}

impl ResumeFrom {
    /// The resume instructions of this process, if it is a restarted incarnation.
    pub fn from_env() -> Option<Self> {
        let incarnation = std::env::var(nfslam_msgs::INCARNATION_ENV)
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0);
        if incarnation == 0 {
            return None;
        }
        let recording = std::env::var_os(RESUME_RECORDING_ENV)?;
        let outputs = std::env::var(RESUME_OUTPUTS_ENV)
            .ok()
            .and_then(|v| v.parse::<u64>().ok());
        Some(Self {
            recording: recording.into(),
            outputs,
            skip_failed: std::env::var(RESUME_SKIP_FAILED_ENV).is_ok_and(|v| v == "1"),
        })
    }
}

/// Whether the source declares each frame's inputs complete ([`COMPLETE_INPUTS_ENV`]).
pub fn complete_inputs_declared() -> bool {
    std::env::var(COMPLETE_INPUTS_ENV).is_ok_and(|v| v == "1")
}

/// Logs to stderr with `tracing`, level from `RUST_LOG` (default `info`), format from
/// [`LOG_FORMAT_ENV`] (default plain); every process calls this (or [`init_logging_as`]) first.
pub fn init_logging() {
    init_logging_as(None);
}

/// [`init_logging`] with an explicit format (a command-line flag), which wins over
/// [`LOG_FORMAT_ENV`]; an unknown value of the variable is reported once and ignored.
pub fn init_logging_as(format: Option<LogFormat>) {
    use std::io::IsTerminal as _;
    let env = std::env::var(LOG_FORMAT_ENV).ok();
    let from_env = env.as_deref().and_then(LogFormat::parse);
    let format = format.or(from_env).unwrap_or_default();
    let _ = LOG_FORMAT.set(format);
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let ansi = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Plain => builder.with_ansi(ansi).try_init(),
        LogFormat::Json => builder.json().with_ansi(false).try_init(),
    };
    if let Some(v) = env
        && from_env.is_none()
    {
        tracing::warn!(
            "{LOG_FORMAT_ENV}={v:?} is neither plain nor json; logging {}",
            format.as_str()
        );
    }
}

/// Set once SIGINT or SIGTERM arrived: finish what is queued, then exit.
#[derive(Clone, Debug)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// Registers SIGINT and SIGTERM handlers that set the flag.
    pub fn install() -> std::io::Result<Self> {
        let flag = Arc::new(AtomicBool::new(false));
        signal_hook::flag::register(signal_hook::consts::SIGINT, flag.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGTERM, flag.clone())?;
        Ok(Self(flag))
    }

    /// Whether a shutdown was requested.
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// Requests a shutdown from inside the process.
    pub fn request(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// A CPU wake-up latency request (Linux PM QoS, `/dev/cpu_dma_latency`) held while this value
/// lives: the kernel keeps idle CPUs out of sleep states slower to leave than `us`
/// microseconds (0: the idle loop polls instead of halting). Readers still sleep on their
/// events; what changes is how fast an idle CPU answers the wake-up, which on a virtual machine
/// or a deep C-state is most of the cross-process latency. This is what latency-oriented
/// deployments do (tuned's `latency-performance`); it costs idle power. The kernel drops the
/// request when the process exits, however it exits.
#[derive(Debug)]
pub struct CpuLatencyRequest {
    _file: std::fs::File,
    /// The requested latency in microseconds.
    pub us: u32,
}

impl CpuLatencyRequest {
    /// Path of the PM QoS device.
    pub const DEVICE: &'static str = "/dev/cpu_dma_latency";

    /// Opens the device and requests `us` microseconds (needs write access, usually root).
    pub fn hold(us: u32) -> std::io::Result<Self> {
        use std::io::Write;
        let mut file = std::fs::OpenOptions::new().write(true).open(Self::DEVICE)?;
        file.write_all(&(us as i32).to_ne_bytes())?;
        Ok(Self { _file: file, us })
    }
}

/// Counters a service reports in its heartbeat.
#[derive(Clone, Copy, Debug, Default)]
pub struct Counters {
    /// Inputs processed.
    pub processed: u64,
    /// Messages published.
    pub published: u64,
    /// Inputs dropped or lost.
    pub dropped: u64,
}

/// What the next heartbeat says, set by the main loop.
#[derive(Clone, Debug)]
struct Beat {
    state: ServiceState,
    counters: Counters,
    message: String,
    resumed_outputs: i64,
}

enum Request {
    /// Publish now, then answer.
    Now(mpsc::Sender<Result<(), String>>),
    Stop,
}

/// Publishes a Health message once per second from a thread of its own, so that a service
/// keeps beating while its main loop waits for input or for a reader (backpressure). The
/// heartbeat carries the main loop's [`Activity`] and progress: the launcher's watchdog kills
/// a service whose beats stop (frozen process) or that stays busy without progress, never one
/// that waits (ARCHITECTURE.md, "Liveness").
pub struct Heartbeat {
    service: String,
    beat: Arc<Mutex<Beat>>,
    requests: mpsc::Sender<Request>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl std::fmt::Debug for Heartbeat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Heartbeat")
            .field("service", &self.service)
            .finish()
    }
}

/// The beating thread: its own node (`<prefix>/<service>.heartbeat`) and Health publisher.
fn beat_loop(
    publisher: &mut Publisher<HealthTopic>,
    service: &str,
    beat: &Mutex<Beat>,
    activity: &Activity,
    requests: &mpsc::Receiver<Request>,
    period: Duration,
) {
    let started = Instant::now();
    let publish = |publisher: &mut Publisher<HealthTopic>| -> Result<(), BusError> {
        let b = beat
            .lock()
            .map(|b| b.clone())
            .map_err(|_| BusError::Domain {
                reason: "heartbeat state poisoned".into(),
            })?;
        let a = activity.snapshot();
        let meta = MessageMeta {
            frame_id: 0,
            // Stamps of heartbeats: monotonic time since the heartbeat started.
            stamp_ns: started.elapsed().as_nanos() as u64,
            inputs: &[],
        };
        publisher.publish(&meta, |fbb, header| {
            let service = fbb.create_string(service);
            let message = fbb.create_string(&b.message);
            let blocked_on = fbb.create_string(a.blocked_on);
            Health::create(
                fbb,
                &HealthArgs {
                    header: Some(header),
                    service: Some(service),
                    pid: std::process::id(),
                    state: b.state,
                    processed: b.counters.processed,
                    published: b.counters.published,
                    dropped: b.counters.dropped,
                    message: Some(message),
                    activity: a.kind,
                    activity_ms: a.for_ms,
                    progress: a.progress,
                    blocked_on: Some(blocked_on),
                    undelivered: a.undelivered,
                    resumed_outputs: b.resumed_outputs,
                },
            )
        })?;
        Ok(())
    };
    // The next beat is due one period after the previous one *started*: a publish held up by
    // a frozen reader of health (up to the topic's delivery timeout, after which its copy is
    // dropped) does not stretch the cadence the watchdog sees to period + timeout.
    let mut next = Instant::now();
    loop {
        let wait = next.saturating_duration_since(Instant::now());
        match requests.recv_timeout(wait) {
            Ok(Request::Now(answer)) => {
                let started = Instant::now();
                let _ = answer.send(publish(publisher).map_err(|e| e.to_string()));
                next = started + period;
            }
            Ok(Request::Stop) | Err(mpsc::RecvTimeoutError::Disconnected) => return,
            Err(mpsc::RecvTimeoutError::Timeout) => {
                let started = Instant::now();
                if let Err(e) = publish(publisher) {
                    tracing::warn!("heartbeat not sent: {e}");
                }
                next = started + period;
            }
        }
    }
}

impl Heartbeat {
    /// Heartbeat of `service` in the run of `bus`, once per second, reporting `bus`'s activity.
    pub fn new(bus: &Bus, service: &str) -> Result<Self, BusError> {
        let beat = Arc::new(Mutex::new(Beat {
            state: ServiceState::Starting,
            counters: Counters::default(),
            message: String::new(),
            resumed_outputs: -1,
        }));
        let (tx, rx) = mpsc::channel();
        let (ready_tx, ready_rx) = mpsc::channel();
        let prefix = bus.prefix().to_string();
        let name = service.to_string();
        let activity = Arc::clone(bus.activity());
        // The heartbeat's own connection numbers in the process's lane, so the heartbeats of
        // processes of one kind (the shape workers) never share sequence numbers.
        let lane = bus.lane();
        let shared = Arc::clone(&beat);
        let thread = std::thread::Builder::new()
            .name("heartbeat".into())
            .spawn(move || {
                let setup =
                    Bus::with_lane(&prefix, &format!("{name}.heartbeat"), lane).and_then(|b| {
                        Publisher::<HealthTopic>::with_defaults(&b, &name).map(|p| (b, p))
                    });
                let (_bus, mut publisher) = match setup {
                    Ok(x) => {
                        let _ = ready_tx.send(Ok(()));
                        x
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                beat_loop(
                    &mut publisher,
                    &name,
                    &shared,
                    &activity,
                    &rx,
                    Duration::from_secs(1),
                );
            })
            .map_err(|e| BusError::Domain {
                reason: format!("cannot start the heartbeat thread: {e}"),
            })?;
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(e),
            Err(_) => {
                return Err(BusError::Domain {
                    reason: "the heartbeat thread ended during start-up".into(),
                });
            }
        }
        Ok(Self {
            service: service.to_string(),
            beat,
            requests: tx,
            thread: Some(thread),
        })
    }

    fn set(&self, state: ServiceState, c: Counters, message: Option<&str>) {
        if let Ok(mut b) = self.beat.lock() {
            b.state = state;
            b.counters = c;
            if let Some(m) = message {
                b.message = m.to_string();
            }
        }
    }

    /// Updates what the next beat reports (the thread beats once per second).
    pub fn tick(&mut self, state: ServiceState, c: Counters) -> Result<(), BusError> {
        self.set(state, c, None);
        Ok(())
    }

    /// Records that this incarnation rebuilt its state by re-running the inputs of the first
    /// `outputs` recorded final outputs of its predecessors (reported in every later beat and
    /// so recorded: replay restarts the service the same way).
    pub fn set_resumed_outputs(&mut self, outputs: u64) {
        if let Ok(mut b) = self.beat.lock() {
            b.resumed_outputs = outputs as i64;
        }
    }

    /// Publishes now (state changes, final counters) and waits until the beat is sent.
    pub fn beat(
        &mut self,
        state: ServiceState,
        c: Counters,
        message: &str,
    ) -> Result<(), BusError> {
        self.set(state, c, Some(message));
        let (tx, rx) = mpsc::channel();
        let gone = || BusError::Domain {
            reason: "the heartbeat thread is gone".into(),
        };
        self.requests.send(Request::Now(tx)).map_err(|_| gone())?;
        match rx.recv_timeout(Duration::from_secs(5)) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(reason)) => {
                tracing::warn!("heartbeat not sent: {reason}");
                Ok(())
            }
            Err(_) => Err(gone()),
        }
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        let _ = self.requests.send(Request::Stop);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
