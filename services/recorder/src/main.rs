//! `nfslam-recorder`: subscribes to every topic of a run and writes one MCAP file.
//!
//! Thin wiring only: the format lives in `nfslam-record`, the transport in `nfslam-bus`.
//! Loop: sleep on the run-wide wake event, drain every subscriber in registry order, write
//! each message; a chunk is closed (and synced) whenever the drain owes acknowledgements of the
//! lockstep topic, and at least once per second, so an acknowledged frame is on disk and a
//! crash loses at most the last second; heartbeat from its own thread; on SIGINT/SIGTERM drain
//! what is still queued, finish the file and exit.
//!
//! A restarted recorder (incarnation k > 0) writes segment k of the same recording
//! (`run.k.mcap`), continues its predecessors' sequence checks, and asks every publisher for
//! the messages it kept (the bus's history): what its predecessor had received but not yet put
//! into a closed chunk is recorded again, and what its predecessor did record is skipped.
//!
//! Exit status 0 when clean, 2 when sequence gaps were seen, 3 when the disk filled up (the
//! file is closed at its last complete chunk; the launcher does not restart it), 1 on other
//! errors.

use anyhow::Context as _;
use clap::Parser;
use nfslam_bus::runtime::{Counters, Heartbeat};
use nfslam_bus::{AckPublisher, Bus, RawSubscriber, RunWaiter, TopicOptions};
use nfslam_msgs::{ServiceState, TOPICS, TopicInfo, topic_by_name};
use nfslam_record::{GapTracker, Recording, RecordingWriter, RunInfo, WriterOptions, segment_path};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Records every topic of a run into one MCAP file.
#[derive(Debug, Parser)]
#[command(name = "nfslam-recorder", version)]
struct Args {
    /// Run prefix of the bus.
    #[arg(long)]
    prefix: String,
    /// Output MCAP file (the first segment; a restarted recorder writes `<stem>.<k>.mcap`).
    #[arg(long)]
    out: PathBuf,
    /// Acknowledge every recorded message of this topic on the `recorded` control channel
    /// (lockstep playback waits for it), once it is in a closed, synced chunk.
    #[arg(long)]
    lockstep_topic: Option<String>,
    /// Description of the source, written into the run metadata.
    #[arg(long, default_value = "")]
    source_desc: String,
    /// Launch configuration text or name, written into the run metadata.
    #[arg(long, default_value = "")]
    config: String,
    /// Leave out the Foxglove image channels (they store every image a second time).
    #[arg(long)]
    no_foxglove_images: bool,
    /// Subscriber buffer per topic (messages).
    #[arg(long, default_value_t = nfslam_bus::MAX_READER_BUFFER)]
    buffer: usize,
    /// Close the open chunk once it is this many seconds old (the data a crash can lose).
    #[arg(long, default_value_t = 1.0)]
    chunk_age_s: f64,
    /// Do not fsync closed chunks (faster, but a power loss may lose acknowledged frames).
    #[arg(long)]
    no_sync: bool,
    /// Disk space kept in reserve (MiB) to close the file cleanly when the disk fills up.
    #[arg(long, default_value_t = 1)]
    reserve_mib: u64,
}

/// Exit status when the recording is complete but has sequence gaps.
const EXIT_GAPS: i32 = 2;
/// Exit status when the disk filled up: the file is closed at its last complete chunk.
const EXIT_DISK_FULL: i32 = 3;

fn main() {
    nfslam_bus::runtime::init_logging();
    let args = Args::parse();
    match run(args) {
        Ok(0) => {}
        Ok(code) => std::process::exit(code),
        Err(e) => {
            tracing::error!("{e:#}");
            std::process::exit(1);
        }
    }
}

struct Port {
    info: &'static TopicInfo,
    sub: RawSubscriber,
}

/// What the earlier segments of this recording hold: per (topic, producer) the last sequence
/// number recorded, and the sequence checks continued from them.
#[derive(Default)]
struct Earlier {
    last_seq: BTreeMap<(String, String), u64>,
    gaps: GapTracker,
    messages: u64,
}

fn earlier_segments(first: &Path, incarnation: u64) -> anyhow::Result<Earlier> {
    let mut e = Earlier::default();
    let files: Vec<PathBuf> = (0..incarnation as u32)
        .map(|k| segment_path(first, k))
        .filter(|p| p.is_file())
        .collect();
    if files.is_empty() {
        return Ok(e);
    }
    let rec = Recording::open_files(&files)?;
    for w in rec.warnings() {
        tracing::warn!("{w}");
    }
    rec.for_each_message(|m| {
        e.gaps
            .observe(m.topic.name, &m.header.producer, m.header.seq);
        let k = (m.topic.name.to_string(), m.header.producer.clone());
        let last = e.last_seq.entry(k).or_insert(0);
        *last = (*last).max(m.header.seq);
        e.messages += 1;
        Ok(())
    })?;
    Ok(e)
}

fn run(args: Args) -> anyhow::Result<i32> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("install signal handler")?;
    }
    let lockstep = match &args.lockstep_topic {
        Some(name) => Some(
            topic_by_name(name)
                .with_context(|| format!("--lockstep-topic {name}: no such topic"))?,
        ),
        None => None,
    };

    let bus = Bus::new(&args.prefix, "recorder")?;
    let incarnation = bus.incarnation();
    let out = segment_path(&args.out, incarnation as u32);
    let earlier = earlier_segments(&args.out, incarnation)?;
    if incarnation > 0 {
        tracing::warn!(
            "restarted (incarnation {incarnation}): continuing in {} after {} messages in earlier segments",
            out.display(),
            earlier.messages
        );
    }
    let mut ports = Vec::with_capacity(TOPICS.len());
    for &info in TOPICS {
        let mut opts = TopicOptions {
            subscriber_buffer: args.buffer,
            ..TopicOptions::for_topic(info)
        };
        if incarnation > 0 {
            // What the publishers kept covers what the predecessor had not yet recorded.
            opts.history = opts.subscriber_buffer;
        }
        let sub = match RawSubscriber::new(&bus, info, &opts) {
            Ok(sub) => sub,
            // The service's maximum buffer is fixed by the process that created it; fall back
            // to the topic default (backpressure still guarantees no loss, publishers wait).
            Err(e)
                if e.to_string()
                    .contains("DoesNotSupportRequestedMinBufferSize") =>
            {
                let fallback = TopicOptions {
                    history: opts
                        .history
                        .min(TopicOptions::for_topic(info).subscriber_buffer),
                    ..TopicOptions::for_topic(info)
                };
                tracing::warn!(
                    topic = info.name,
                    "the running service does not allow a {}-message buffer; using {}",
                    opts.subscriber_buffer,
                    fallback.subscriber_buffer
                );
                RawSubscriber::new(&bus, info, &fallback)
                    .with_context(|| format!("subscribe to {}", info.name))?
            }
            Err(e) => return Err(e).with_context(|| format!("subscribe to {}", info.name)),
        };
        ports.push(Port { info, sub });
    }
    let waiter = RunWaiter::new(&bus)?;
    let mut heartbeat = Heartbeat::new(&bus, "recorder")?;
    let ack = match lockstep {
        Some(_) => Some(AckPublisher::new(&bus, "recorded")?),
        None => None,
    };

    let run = RunInfo {
        source: args.source_desc.clone(),
        config: args.config.clone(),
    };
    let opts = WriterOptions {
        foxglove_images: !args.no_foxglove_images,
        max_chunk_age: Some(Duration::from_secs_f64(args.chunk_age_s.max(0.0))),
        sync: !args.no_sync,
        reserve_bytes: args.reserve_mib << 20,
        ..WriterOptions::default()
    };
    let writer = RecordingWriter::create_with(&out, &run, &opts)?;
    tracing::info!(
        prefix = %args.prefix,
        out = %out.display(),
        lockstep = lockstep.map(|t| t.name).unwrap_or("-"),
        "recording {} topics",
        ports.len()
    );
    heartbeat.beat(ServiceState::Running, Counters::default(), "")?;

    let mut state = Recorder {
        writer,
        continued: incarnation > 0,
        earlier,
        heartbeat,
        ack,
        lockstep,
        owed: None,
        skipped: 0,
        reported_gaps: 0,
        reported_restarts: 0,
        prof: nfslam_profile::Profiler::from_env("recorder"),
    };
    let looped = state.record(&stop, &ports, &waiter);
    let gaps = state.gaps();
    let Recorder {
        writer,
        mut heartbeat,
        mut prof,
        ..
    } = state;
    if let Err(e) = &looped
        && let Some(re) = e.downcast_ref::<nfslam_record::RecordError>()
        && re.is_disk_full()
    {
        let written = writer.durable_messages();
        let len = writer.close_after_failure()?;
        let msg = format!(
            "disk full while writing {}: closed the file at its last complete chunk ({written} messages, {len} bytes); free space and start a new run",
            out.display()
        );
        let _ = heartbeat.beat(ServiceState::Failed, Counters::default(), &msg);
        tracing::error!("{msg}");
        return Ok(EXIT_DISK_FULL);
    }
    // Finish the file even when the loop failed, so what was recorded stays readable.
    let t = prof.now();
    let finished = writer.finish();
    prof.record("finish", u64::MAX, t);
    if let Err(e) = prof.write() {
        tracing::warn!("cannot write the profile: {e}");
    }
    looped?;
    let stats = finished?;
    tracing::info!(
        messages = stats.messages,
        foxglove = stats.foxglove_messages,
        chunks = stats.chunks,
        bytes = stats.file_bytes,
        "finished {}",
        stats.path.display()
    );
    if gaps.is_empty() {
        Ok(0)
    } else {
        for g in &gaps {
            tracing::error!(topic = %g.topic, producer = %g.producer, "recording has a sequence gap: {g}");
        }
        tracing::error!(
            "{} sequence gap(s): the recording is incomplete",
            gaps.len()
        );
        Ok(EXIT_GAPS)
    }
}

/// The recording loop's state.
struct Recorder {
    writer: RecordingWriter,
    /// A restarted recorder: sequence checks continue those of the earlier segments.
    continued: bool,
    earlier: Earlier,
    heartbeat: Heartbeat,
    ack: Option<AckPublisher>,
    lockstep: Option<&'static TopicInfo>,
    /// Highest lockstep frame written but not yet acknowledged (not yet in a closed chunk).
    owed: Option<u64>,
    /// Messages skipped because an earlier segment holds them.
    skipped: u64,
    reported_gaps: usize,
    reported_restarts: usize,
    /// Per-stage times of the run's profile.
    prof: nfslam_profile::Profiler,
}

impl Recorder {
    /// Writes one received message, unless an earlier segment already holds it.
    fn take(
        &mut self,
        info: &'static TopicInfo,
        bytes: &[u8],
        frame_id: u64,
        seq: u64,
        producer: &str,
    ) -> anyhow::Result<()> {
        let key = (info.name.to_string(), producer.to_string());
        if self
            .earlier
            .last_seq
            .get(&key)
            .is_some_and(|&last| seq <= last)
        {
            self.skipped += 1;
            return Ok(());
        }
        if self.continued {
            // Continue the sequence checks of the earlier segments.
            self.earlier.gaps.observe(info.name, producer, seq);
        }
        let t = self.prof.now();
        self.writer.write(info, bytes)?;
        self.prof.record(info.name, frame_id, t);
        if self.lockstep.is_some_and(|t| std::ptr::eq(t, info)) {
            self.owed = Some(self.owed.map_or(frame_id, |f| f.max(frame_id)));
        }
        Ok(())
    }

    /// Sequence gaps of the whole recording so far.
    fn gaps(&self) -> Vec<nfslam_record::Gap> {
        if self.continued {
            self.earlier.gaps.gaps().to_vec()
        } else {
            self.writer.gaps().to_vec()
        }
    }

    /// Takes everything queued on every port, in registry order; true if anything was taken.
    fn drain_once(&mut self, ports: &[Port]) -> anyhow::Result<bool> {
        let mut any = false;
        for p in ports {
            while let Some((msg, header)) = p.sub.try_recv()? {
                any = true;
                self.take(
                    p.info,
                    msg.bytes(),
                    header.frame_id,
                    header.seq,
                    &header.producer,
                )?;
            }
        }
        Ok(any)
    }

    /// The recording loop: returns when a signal asked to stop (after a final drain) or on error.
    fn record(
        &mut self,
        stop: &AtomicBool,
        ports: &[Port],
        waiter: &RunWaiter,
    ) -> anyhow::Result<()> {
        let mut state = ServiceState::Running;
        loop {
            let stopping = stop.load(Ordering::Relaxed);
            if stopping {
                state = ServiceState::Draining;
            }
            // Drain every topic in registry order until nothing is left.
            while self.drain_once(ports)? {}
            // Acknowledge only what is on disk: the queues are empty, close the chunk.
            if let Some(frame) = self.owed.take() {
                self.writer.flush_chunk()?;
                if let Some(ack) = &self.ack {
                    ack.ack(frame)?;
                }
            } else {
                self.writer.flush_if_due()?;
            }
            let gaps = self.gaps();
            for g in &gaps[self.reported_gaps.min(gaps.len())..] {
                tracing::error!(topic = %g.topic, producer = %g.producer, "sequence gap: {g}");
            }
            self.reported_gaps = gaps.len();
            for r in &self.writer.restarts()[self.reported_restarts..] {
                tracing::warn!(topic = %r.topic, producer = %r.producer, "{r}");
            }
            self.reported_restarts = self.writer.restarts().len();
            let counters = Counters {
                processed: self.writer.messages(),
                published: 0,
                dropped: gaps.iter().map(|g| g.missing()).sum::<u64>(),
            };
            self.heartbeat.tick(state, counters)?;
            if stopping {
                self.heartbeat
                    .beat(state, counters, &format!("{} gaps", gaps.len()))?;
                // One last drain picks up the final heartbeat and anything that raced the signal.
                self.drain_once(ports)?;
                if self.skipped > 0 {
                    tracing::info!(
                        "{} re-sent message(s) were already in earlier segments",
                        self.skipped
                    );
                }
                break;
            }
            let t = self.prof.now();
            let waited = waiter.wait(Duration::from_millis(100));
            self.prof.record("wait", u64::MAX, t);
            match waited {
                Ok(_) => {}
                // A signal interrupted the sleep: the loop head sees the stop flag.
                Err(e) if e.to_string().contains("Interrupt") => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }
}
