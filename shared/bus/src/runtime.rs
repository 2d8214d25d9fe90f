//! What every service process needs around the bus: a shutdown flag set by SIGINT/SIGTERM
//! and a once-per-second Health heartbeat for the supervisor.

use crate::bus::Bus;
use crate::error::BusError;
use crate::publisher::{MessageMeta, Publisher};
use nfslam_msgs::markers::HealthTopic;
use nfslam_msgs::{Health, HealthArgs, ServiceState};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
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

/// Publishes a Health message at most once per period.
pub struct Heartbeat {
    publisher: Publisher<HealthTopic>,
    service: String,
    period: Duration,
    last: Option<Instant>,
}

impl std::fmt::Debug for Heartbeat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Heartbeat")
            .field("service", &self.service)
            .finish()
    }
}

impl Heartbeat {
    /// Heartbeat of `service`, once per second.
    pub fn new(bus: &Bus, service: &str) -> Result<Self, BusError> {
        Ok(Self {
            publisher: Publisher::with_defaults(bus, service)?,
            service: service.to_string(),
            period: Duration::from_secs(1),
            last: None,
        })
    }

    /// Publishes when a period has passed since the last beat.
    pub fn tick(&mut self, state: ServiceState, c: Counters) -> Result<(), BusError> {
        if self.last.is_some_and(|t| t.elapsed() < self.period) {
            return Ok(());
        }
        self.beat(state, c, "")
    }

    /// Publishes now (state changes, final counters).
    pub fn beat(
        &mut self,
        state: ServiceState,
        c: Counters,
        message: &str,
    ) -> Result<(), BusError> {
        self.last = Some(Instant::now());
        let service = self.service.clone();
        self.publisher
            .publish(&MessageMeta::default(), |fbb, header| {
                let service = fbb.create_string(&service);
                let message = fbb.create_string(message);
                Health::create(
                    fbb,
                    &HealthArgs {
                        header: Some(header),
                        service: Some(service),
                        pid: std::process::id(),
                        state,
                        processed: c.processed,
                        published: c.published,
                        dropped: c.dropped,
                        message: Some(message),
                    },
                )
            })?;
        Ok(())
    }
}
