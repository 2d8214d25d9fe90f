//! `nfslam-recorder`: subscribes to every topic of a run and writes one MCAP file.
//!
//! Thin wiring only: the format lives in `nfslam-record`, the transport in `nfslam-bus`.
//! Loop: sleep on the run-wide wake event, drain every subscriber in registry order, write
//! each message; heartbeat once per second; on SIGINT/SIGTERM drain what is still queued,
//! finish the file and exit. Exit status 0 when clean, 2 when sequence gaps were seen.

use anyhow::Context as _;
use clap::Parser;
use nfslam_bus::{
    AckPublisher, Bus, MessageMeta, Publisher, RawSubscriber, RunWaiter, TopicOptions,
};
use nfslam_msgs::markers::HealthTopic;
use nfslam_msgs::{Health, HealthArgs, ServiceState, TOPICS, TopicInfo, topic_by_name};
use nfslam_record::{RecordingWriter, RunInfo, WriterOptions};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Records every topic of a run into one MCAP file.
#[derive(Debug, Parser)]
#[command(name = "nfslam-recorder", version)]
struct Args {
    /// Run prefix of the bus.
    #[arg(long)]
    prefix: String,
    /// Output MCAP file.
    #[arg(long)]
    out: PathBuf,
    /// Acknowledge every recorded message of this topic on the `recorded` control channel
    /// (lockstep playback waits for it).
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
}

/// Exit status when the recording is complete but has sequence gaps.
const EXIT_GAPS: i32 = 2;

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
    let mut ports = Vec::with_capacity(TOPICS.len());
    for &info in TOPICS {
        let opts = TopicOptions {
            subscriber_buffer: args.buffer,
            ..TopicOptions::for_topic(info)
        };
        let sub = match RawSubscriber::new(&bus, info, &opts) {
            Ok(sub) => sub,
            // The service's maximum buffer is fixed by the process that created it; fall back
            // to the topic default (backpressure still guarantees no loss, publishers wait).
            Err(e)
                if e.to_string()
                    .contains("DoesNotSupportRequestedMinBufferSize") =>
            {
                let fallback = TopicOptions::for_topic(info);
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
    let mut health = Publisher::<HealthTopic>::with_defaults(&bus, "recorder")?;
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
        ..WriterOptions::default()
    };
    let mut writer = RecordingWriter::create_with(&args.out, &run, &opts)?;
    tracing::info!(
        prefix = %args.prefix,
        out = %args.out.display(),
        lockstep = lockstep.map(|t| t.name).unwrap_or("-"),
        "recording {} topics",
        ports.len()
    );

    let mut prof = nfslam_profile::Profiler::from_env("recorder");
    let looped = record(
        &stop,
        &ports,
        &waiter,
        &mut health,
        ack.as_ref(),
        lockstep,
        &mut writer,
        &mut prof,
    );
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
    if stats.gaps.is_empty() {
        Ok(0)
    } else {
        for g in &stats.gaps {
            tracing::error!(topic = %g.topic, producer = %g.producer, "recording has a sequence gap: {g}");
        }
        tracing::error!(
            "{} sequence gap(s): the recording is incomplete",
            stats.gaps.len()
        );
        Ok(EXIT_GAPS)
    }
}

/// The recording loop: returns when a signal asked to stop (after a final drain) or on error.
#[allow(clippy::too_many_arguments)]
fn record(
    stop: &AtomicBool,
    ports: &[Port],
    waiter: &RunWaiter,
    health: &mut Publisher<HealthTopic>,
    ack: Option<&AckPublisher>,
    lockstep: Option<&'static TopicInfo>,
    writer: &mut RecordingWriter,
    prof: &mut nfslam_profile::Profiler,
) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut last_beat: Option<Instant> = None;
    let mut reported_gaps = 0usize;
    let mut reported_restarts = 0usize;
    let mut state = ServiceState::Running;
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        if stopping {
            state = ServiceState::Draining;
        }
        // Drain every topic in registry order until nothing is left.
        loop {
            let mut any = false;
            for p in ports {
                while let Some((msg, header)) = p.sub.try_recv()? {
                    any = true;
                    let t = prof.now();
                    writer.write(p.info, msg.bytes())?;
                    drop(msg);
                    prof.record(p.info.name, header.frame_id, t);
                    if lockstep.is_some_and(|t| std::ptr::eq(t, p.info))
                        && let Some(ack) = ack
                    {
                        ack.ack(header.frame_id)?;
                    }
                }
            }
            if !any {
                break;
            }
        }
        for g in &writer.gaps()[reported_gaps..] {
            tracing::error!(topic = %g.topic, producer = %g.producer, "sequence gap: {g}");
        }
        reported_gaps = writer.gaps().len();
        for r in &writer.restarts()[reported_restarts..] {
            tracing::warn!(topic = %r.topic, producer = %r.producer, "{r}");
        }
        reported_restarts = writer.restarts().len();

        if last_beat.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) || stopping {
            let published = health.next_seq();
            let processed = writer.messages();
            let dropped = writer.gaps().iter().map(|g| g.missing()).sum::<u64>();
            let message = format!("{} gaps", writer.gaps().len());
            let meta = MessageMeta {
                frame_id: 0,
                // Stamps of heartbeats: monotonic time since the recorder started.
                stamp_ns: started.elapsed().as_nanos() as u64,
                inputs: &[],
            };
            let beat = health.publish(&meta, |fbb, h| {
                let service = fbb.create_string("recorder");
                let message = fbb.create_string(&message);
                Health::create(
                    fbb,
                    &HealthArgs {
                        header: Some(h),
                        service: Some(service),
                        pid: std::process::id(),
                        state,
                        processed,
                        published,
                        dropped,
                        message: Some(message),
                    },
                )
            });
            if let Err(e) = beat {
                // A stuck health reader must not stop the recording.
                tracing::warn!("heartbeat not delivered: {e}");
            }
            last_beat = Some(Instant::now());
        }
        if stopping {
            // One last drain picks up the final heartbeat and anything that raced the signal.
            for p in ports {
                while let Some((msg, _)) = p.sub.try_recv()? {
                    writer.write(p.info, msg.bytes())?;
                }
            }
            break;
        }
        let t = prof.now();
        let waited = waiter.wait(Duration::from_millis(100));
        prof.record("wait", u64::MAX, t);
        match waited {
            Ok(_) => {}
            // A signal interrupted the sleep: the loop head sees the stop flag.
            Err(e) if e.to_string().contains("Interrupt") => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}
