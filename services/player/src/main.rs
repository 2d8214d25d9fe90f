//! `nfslam-player`: the source of a run. Publishes StereoFrames read from a KITTI odometry
//! directory (`image_0/`, `image_1/`, `calib.txt`, optional `times.txt`; or a raw drive) or republishes the recorded
//! inputs of an MCAP file byte for byte, at real time, as fast as backpressure allows, or in
//! lockstep (the next frame only after the recorder acknowledged the previous one).

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use nfslam_bus::runtime::{Counters, Heartbeat, Shutdown};
use nfslam_bus::{AckSubscriber, Bus, BusError, MessageMeta, Publisher, TopicOptions};
use nfslam_kitti::{OdometrySequence, OpenOptions, Timestamps};
use nfslam_msgs::markers::StereoFrameTopic;
use nfslam_msgs::{ServiceState, Topic, build};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Publishing rate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Rate {
    /// Follow the capture stamps (times.txt).
    Realtime,
    /// As fast as the readers' buffers allow (backpressure).
    Max,
    /// One frame at a time: wait for the acknowledgement of frame k before frame k+1.
    Lockstep,
}

/// Publishes the stereo frames of a run.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Run prefix shared by every process of the run.
    #[arg(long)]
    prefix: String,
    /// KITTI odometry sequence directory.
    #[arg(long, conflicts_with = "mcap")]
    kitti: Option<PathBuf>,
    /// MCAP recording whose inputs (stereo_frame, detections) are republished verbatim.
    #[arg(long)]
    mcap: Option<PathBuf>,
    /// Publishing rate.
    #[arg(long, value_enum, default_value_t = Rate::Max)]
    rate: Rate,
    /// Frame rate assumed when the KITTI directory has no timestamp file (Hz).
    #[arg(long, default_value_t = 10.0)]
    nominal_rate_hz: f64,
    /// First frame to publish.
    #[arg(long, default_value_t = 0)]
    start: usize,
    /// Number of frames to publish (default: all).
    #[arg(long)]
    frames: Option<usize>,
    /// Wait until this many subscribers read stereo_frame before the first frame.
    #[arg(long, default_value_t = 1)]
    wait_subscribers: usize,
    /// Give up waiting for subscribers after this many seconds.
    #[arg(long, default_value_t = 30.0)]
    wait_timeout_s: f64,
    /// A reader whose buffer stays full this long is dropped from that message (and reported).
    #[arg(long, default_value_t = 10.0)]
    delivery_timeout_s: f64,
    /// Lockstep: acknowledgement channel to wait on.
    #[arg(long, default_value = "recorded")]
    ack_channel: String,
    /// Lockstep: give up when an acknowledgement takes longer than this.
    #[arg(long, default_value_t = 60.0)]
    ack_timeout_s: f64,
    /// In every rate, wait at end of data until the last frame is acknowledged on the ack
    /// channel before exiting: a reader that has not yet connected to this process's
    /// publishers would otherwise lose the last frames when the publishers disappear.
    #[arg(long)]
    end_ack: bool,
    /// After the end-of-data heartbeat, stay (publishers alive) until SIGTERM or this many
    /// seconds: the launcher stops the graph when it reads that heartbeat, and a reader that
    /// has not yet mapped this process's memory still gets everything it was sent.
    #[arg(long, default_value_t = 0.0)]
    linger_s: f64,
}

fn main() {
    nfslam_bus::runtime::init_logging();
    if let Err(e) = run(Args::parse()) {
        tracing::error!("player: {e:#}");
        eprintln!("nfslam-player: error: {e:#}");
        std::process::exit(1);
    }
}

/// Pacing and acknowledgements shared by both sources.
struct Pacer {
    rate: Rate,
    start: Instant,
    first_stamp_ns: Option<u64>,
    acks: Option<AckSubscriber>,
    ack_timeout: Duration,
    /// Beats while lockstep waits for a frame to go through the graph (a frame can take long
    /// when the mapper waits for its due shape fits).
    heartbeat: Heartbeat,
    /// Last frame id published (for the end-of-data acknowledgement).
    last_frame: Option<u64>,
}

impl Pacer {
    fn before(&mut self, stamp_ns: u64) {
        if self.rate != Rate::Realtime {
            return;
        }
        let first = *self.first_stamp_ns.get_or_insert(stamp_ns);
        let due = self.start + Duration::from_nanos(stamp_ns.saturating_sub(first));
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
    }

    fn after(&mut self, frame_id: u64, counters: Counters) -> Result<()> {
        self.last_frame = Some(frame_id);
        if self.rate != Rate::Lockstep {
            return Ok(());
        }
        let Some(acks) = self.acks.as_mut() else {
            return Ok(());
        };
        let start = Instant::now();
        loop {
            let left = self.ack_timeout.saturating_sub(start.elapsed());
            if acks.wait_for(frame_id, left.min(Duration::from_millis(500)))? {
                return Ok(());
            }
            if start.elapsed() >= self.ack_timeout {
                bail!(
                    "lockstep: frame {frame_id} was not acknowledged within {:.1} s (is the recorder alive?)",
                    self.ack_timeout.as_secs_f64()
                );
            }
            self.heartbeat.tick(ServiceState::Running, counters)?;
        }
    }

    /// End of data: waits until the last frame went through the graph (acknowledged by the
    /// recorder), so that no reader loses it when this process and its publishers exit.
    fn finish(&mut self, shutdown: &Shutdown) -> Result<()> {
        let (Some(acks), Some(last)) = (self.acks.as_mut(), self.last_frame) else {
            return Ok(());
        };
        if self.rate == Rate::Lockstep || shutdown.requested() {
            return Ok(());
        }
        if !acks.wait_for(last, self.ack_timeout)? && !shutdown.requested() {
            bail!(
                "end of data: the last frame {last} was not acknowledged within {:.1} s (is the recorder alive?)",
                self.ack_timeout.as_secs_f64()
            );
        }
        Ok(())
    }
}

fn run(args: Args) -> Result<()> {
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let bus = Bus::new(&args.prefix, "player")?;
    let mut heartbeat = Heartbeat::new(&bus, "player")?;
    heartbeat.beat(ServiceState::Starting, Counters::default(), "")?;
    let acks = if args.rate == Rate::Lockstep || args.end_ack {
        Some(AckSubscriber::new(&bus, &args.ack_channel)?)
    } else {
        None
    };
    let mut pacer = Pacer {
        rate: args.rate,
        start: Instant::now(),
        first_stamp_ns: None,
        acks,
        ack_timeout: Duration::from_secs_f64(args.ack_timeout_s),
        heartbeat,
        last_frame: None,
    };
    let wait = Duration::from_secs_f64(args.wait_timeout_s);
    let mut counters = Counters::default();
    let mut prof = nfslam_profile::Profiler::from_env("player");
    match (&args.kitti, &args.mcap) {
        (Some(dir), None) => {
            let seq = OdometrySequence::open_with(
                dir,
                &OpenOptions {
                    nominal_rate_hz: args.nominal_rate_hz,
                },
            )?;
            if let Timestamps::Nominal { rate_hz } = seq.timestamps {
                tracing::warn!(
                    "{}: no timestamp file; frames are stamped at the nominal {rate_hz} Hz ([source] nominal_rate_hz)",
                    seq.dir.display()
                );
            }
            let mut publisher = Publisher::<StereoFrameTopic>::new(
                &bus,
                "player",
                &topic_options(&args, StereoFrameTopic::INFO),
            )?;
            if !publisher.wait_for_subscribers(args.wait_subscribers, wait) {
                bail!(
                    "only {} of {} subscribers joined stereo_frame within {:.0} s",
                    publisher.subscribers(),
                    args.wait_subscribers,
                    wait.as_secs_f64()
                );
            }
            let end = args
                .frames
                .map_or(seq.len, |n| (args.start + n).min(seq.len));
            tracing::info!(
                "publishing frames {}..{end} of {} ({}x{}) at {:?}",
                args.start,
                seq.dir.display(),
                seq.camera.width,
                seq.camera.height,
                args.rate
            );
            pacer.heartbeat.beat(ServiceState::Running, counters, "")?;
            let mut readers = Readers(publisher.subscribers());
            for i in args.start..end {
                if shutdown.requested() {
                    tracing::warn!("stopped by signal after {} frames", counters.published);
                    break;
                }
                let t = prof.now();
                let (left, right) = seq.load_stereo(i)?;
                prof.record("load_png", i as u64, t);
                let stamp_ns = stamp_ns(seq.times[i]).with_context(|| match &seq.timestamps {
                    Timestamps::File(p) => format!("{}: bad time for frame {i}", p.display()),
                    Timestamps::Nominal { rate_hz } => {
                        format!("bad nominal time for frame {i} at {rate_hz} Hz")
                    }
                })?;
                pacer.before(stamp_ns);
                let meta = MessageMeta {
                    frame_id: i as u64,
                    stamp_ns,
                    inputs: &[],
                };
                let t = prof.now();
                let sent = publisher.publish(&meta, |fbb, h| {
                    build::stereo_frame(fbb, h, &seq.camera, &left, &right)
                });
                let t = prof.record("publish", i as u64, t);
                delivered(sent.map(|_| ()), &mut counters)?;
                readers.check(publisher.subscribers(), i as u64, &mut counters);
                counters.published += 1;
                pacer.after(i as u64, counters)?;
                prof.record("wait", i as u64, t);
                prof.frame_done();
                pacer.heartbeat.tick(ServiceState::Running, counters)?;
            }
            // While the publisher is alive: readers that have not yet mapped its memory would
            // lose the last frames if it disappeared now.
            pacer.finish(&shutdown)?;
        }
        (None, Some(path)) => {
            mcap_source::play(&bus, path, &args, &mut pacer, &shutdown, &mut counters)?
        }
        _ => bail!("give exactly one source: --kitti DIR or --mcap FILE"),
    }
    pacer
        .heartbeat
        .beat(ServiceState::Stopped, counters, "end of data")?;
    if let Err(e) = prof.write() {
        tracing::warn!("cannot write the profile: {e}");
    }
    tracing::info!("published {} frames", counters.published);
    let linger = Instant::now();
    while !shutdown.requested() && linger.elapsed().as_secs_f64() < args.linger_s {
        // Not on the data path: a signal flag checked every 10 ms.
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(())
}

/// Topic options with the configured delivery timeout.
fn topic_options(args: &Args, info: &'static nfslam_msgs::TopicInfo) -> TopicOptions {
    TopicOptions {
        delivery_timeout: Duration::from_secs_f64(args.delivery_timeout_s),
        ..TopicOptions::for_topic(info)
    }
}

/// Watches the number of readers: one that disappears mid-run (crashed, killed) misses every
/// later frame, so it is reported and counted like an undelivered message.
struct Readers(usize);

impl Readers {
    fn check(&mut self, now: usize, frame_id: u64, counters: &mut Counters) {
        if now < self.0 {
            counters.dropped += (self.0 - now) as u64;
            tracing::error!(
                "{} stereo_frame reader(s) disappeared: frame {frame_id} and later were not delivered to them ({} -> {now} readers); continuing with the others",
                self.0 - now,
                self.0
            );
        }
        self.0 = now;
    }
}

/// A message one reader did not take within the delivery timeout is reported and counted;
/// the dead reader's resources are removed so that later messages do not wait for it.
fn delivered(result: Result<(), BusError>, counters: &mut Counters) -> Result<()> {
    match result {
        Ok(()) => Ok(()),
        Err(e @ BusError::Undelivered { .. }) => {
            counters.dropped += 1;
            let (cleaned, _) = nfslam_bus::cleanup_dead_nodes();
            tracing::error!(
                "{e}; removed {cleaned} dead reader node(s), continuing with the others"
            );
            Ok(())
        }
        Err(e) => Err(e.into()),
    }
}

/// Seconds (times.txt) to nanoseconds.
fn stamp_ns(seconds: f64) -> Result<u64> {
    if !seconds.is_finite() || seconds < 0.0 {
        bail!("time {seconds} is not a finite non-negative number of seconds");
    }
    Ok((seconds * 1e9).round() as u64)
}

mod mcap_source {
    //! Republishing the recorded inputs of an MCAP file, byte for byte.
    use super::*;
    use nfslam_bus::RawPublisher;
    use nfslam_msgs::TopicId;

    /// The topics a player publishes, and so republishes from a recording.
    const INPUTS: [TopicId; 2] = [TopicId::StereoFrame, TopicId::Detections];

    pub(super) fn play(
        bus: &Bus,
        path: &std::path::Path,
        args: &Args,
        pacer: &mut Pacer,
        shutdown: &Shutdown,
        counters: &mut Counters,
    ) -> Result<()> {
        let recording = nfslam_record::Recording::open(path)?;
        let messages: Vec<_> = recording
            .messages()?
            .into_iter()
            .filter(|m| INPUTS.contains(&m.topic.id))
            .collect();
        if !messages.iter().any(|m| m.topic.id == TopicId::StereoFrame) {
            bail!(
                "{}: the recording holds no stereo_frame messages to replay",
                path.display()
            );
        }
        let mut publishers: Vec<(TopicId, RawPublisher)> = Vec::new();
        for id in INPUTS {
            if messages.iter().any(|m| m.topic.id == id) {
                let info = nfslam_msgs::topic_by_id(id).expect("registered topic");
                publishers.push((
                    id,
                    RawPublisher::new(bus, info, &topic_options(args, info))?,
                ));
            }
        }
        let wait = Duration::from_secs_f64(args.wait_timeout_s);
        let frames_pub = &publishers
            .iter()
            .find(|(id, _)| *id == TopicId::StereoFrame)
            .expect("present")
            .1;
        if !frames_pub.wait_for_subscribers(args.wait_subscribers, wait) {
            bail!(
                "only {} of {} subscribers joined stereo_frame within {:.0} s",
                frames_pub.subscribers(),
                args.wait_subscribers,
                wait.as_secs_f64()
            );
        }
        tracing::info!(
            "republishing {} recorded input messages of {}",
            messages.len(),
            path.display()
        );
        let mut frames = 0usize;
        for m in &messages {
            if shutdown.requested() {
                tracing::warn!("stopped by signal after {frames} frames");
                break;
            }
            let is_frame = m.topic.id == TopicId::StereoFrame;
            if is_frame {
                if (m.header.frame_id as usize) < args.start {
                    continue;
                }
                if args.frames.is_some_and(|n| frames >= n) {
                    break;
                }
                pacer.before(m.header.stamp_ns);
            }
            let publisher = &mut publishers
                .iter_mut()
                .find(|(id, _)| *id == m.topic.id)
                .expect("present")
                .1;
            delivered(publisher.publish(&m.bytes), counters)?;
            if is_frame {
                frames += 1;
                counters.published += 1;
                pacer.after(m.header.frame_id, *counters)?;
                pacer.heartbeat.tick(ServiceState::Running, *counters)?;
            }
        }
        // Before the publishers drop (see the KITTI source).
        pacer.finish(shutdown)
    }
}
