//! `nfslam-player`: the source of a run. Publishes StereoFrames read from a KITTI odometry
//! directory (`image_0/`, `image_1/`, `calib.txt`, optional `times.txt`; or a raw drive) or republishes the recorded
//! inputs of an MCAP file byte for byte, at real time, as fast as backpressure allows, or in
//! lockstep (the next frame only after the recorder acknowledged the previous one).

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use nfslam_bus::runtime::{Counters, Heartbeat, Shutdown};
use nfslam_bus::{AckSubscriber, Bus, MessageMeta, Publisher, TopicOptions};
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
    /// A living reader whose buffer stays full this long is dropped from that message (and
    /// counted); 0: wait as long as it takes (a dead reader is removed at once).
    #[arg(long, default_value_t = 0.0)]
    delivery_timeout_s: f64,
    /// Lockstep: acknowledgement channel to wait on.
    #[arg(long, default_value = "recorded")]
    ack_channel: String,
    /// Lockstep (and `--end-ack`): give up when an acknowledgement takes longer than this;
    /// 0 (the default): wait as long as it takes. Under the launcher a hung downstream is
    /// the watchdog's call (every service beats while it waits or works; a mapper holding a
    /// frame for its due shape fits is slow, not dead), and a failed run stops the player.
    #[arg(long, default_value_t = 0.0)]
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
    activity: std::sync::Arc<nfslam_bus::Activity>,
    rate: Rate,
    start: Instant,
    first_stamp_ns: Option<u64>,
    acks: Option<AckSubscriber>,
    /// `None`: no timeout.
    ack_timeout: Option<Duration>,
    /// Asked while waiting for an acknowledgement: a stop request ends the wait.
    stop: Shutdown,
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
            let _waiting = self.activity.wait_guard();
            std::thread::sleep(due - now);
        }
    }

    fn after(&mut self, frame_id: u64) -> Result<()> {
        self.last_frame = Some(frame_id);
        if self.rate != Rate::Lockstep {
            return Ok(());
        }
        self.wait_ack(frame_id, "lockstep: frame")
    }

    /// End of data: waits until the last frame went through the graph (acknowledged by the
    /// recorder), so that no reader loses it when this process and its publishers exit.
    fn finish(&mut self) -> Result<()> {
        let Some(last) = self.last_frame else {
            return Ok(());
        };
        if self.rate == Rate::Lockstep || self.stop.requested() {
            return Ok(());
        }
        self.wait_ack(last, "end of data: the last frame")
    }

    /// Waits for the acknowledgement of `frame` (none to wait for without an ack channel); an
    /// error named `what` on timeout, none when a stop request ended the wait.
    fn wait_ack(&mut self, frame: u64, what: &str) -> Result<()> {
        let stop = &self.stop;
        if let Some(acks) = self.acks.as_mut()
            && !acks.wait_until(frame, self.ack_timeout, || stop.requested())?
            && !stop.requested()
        {
            bail!(
                "{what} {frame} was not acknowledged within {:.1} s (is the recorder alive?)",
                self.ack_timeout.map_or(0.0, |t| t.as_secs_f64())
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
    // A restarted player takes over after the last frame the recorder acknowledged (on disk):
    // later frames its predecessor may have sent are sent again, and readers drop the copies
    // of frames they already have.
    let resume_after = match acks.as_ref() {
        Some(_) if bus.incarnation() > 0 => {
            let mut a = AckSubscriber::new(&bus, &args.ack_channel)?;
            let last = a.last_sent(Duration::from_secs(5))?;
            tracing::warn!(
                "restarted (incarnation {}): continuing after frame {}",
                bus.incarnation(),
                last.map_or("-".to_string(), |f| f.to_string())
            );
            last
        }
        _ => None,
    };
    let mut pacer = Pacer {
        activity: std::sync::Arc::clone(bus.activity()),
        rate: args.rate,
        start: Instant::now(),
        first_stamp_ns: None,
        acks,
        ack_timeout: (args.ack_timeout_s > 0.0)
            .then(|| Duration::from_secs_f64(args.ack_timeout_s)),
        stop: shutdown.clone(),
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
            let first = resume_after.map_or(args.start, |f| (f as usize + 1).max(args.start));
            tracing::info!(
                "publishing frames {}..{end} of {} ({}x{}) at {:?}",
                args.start,
                seq.dir.display(),
                seq.camera.width,
                seq.camera.height,
                args.rate
            );
            heartbeat.beat(ServiceState::Running, counters, "")?;
            let mut readers = Readers(publisher.subscribers());
            for i in first..end {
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
                publisher.publish(&meta, |fbb, h| {
                    build::stereo_frame(fbb, h, &seq.camera, &left, &right)
                })?;
                let t = prof.record("publish", i as u64, t);
                readers.check(publisher.subscribers(), i as u64, &mut counters);
                counters.published += 1;
                pacer.after(i as u64)?;
                prof.record("wait", i as u64, t);
                prof.frame_done();
                heartbeat.tick(ServiceState::Running, counters)?;
            }
            // While the publisher is alive: readers that have not yet mapped its memory would
            // lose the last frames if it disappeared now.
            pacer.finish()?;
        }
        (None, Some(path)) => mcap_source::play(
            &bus,
            path,
            &args,
            &mut pacer,
            &shutdown,
            &mut counters,
            resume_after,
        )?,
        _ => bail!("give exactly one source: --kitti DIR or --mcap FILE"),
    }
    heartbeat.beat(ServiceState::Stopped, counters, "end of data")?;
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

/// Topic options with the configured delivery timeout (0: as long as it takes).
fn topic_options(args: &Args, info: &'static nfslam_msgs::TopicInfo) -> TopicOptions {
    let mut o = TopicOptions::for_topic(info);
    if args.delivery_timeout_s > 0.0 {
        o.delivery_timeout = Duration::from_secs_f64(args.delivery_timeout_s);
    }
    o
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

/// Seconds (times.txt) to nanoseconds.
fn stamp_ns(seconds: f64) -> Result<u64> {
    if !seconds.is_finite() || seconds < 0.0 {
        bail!("time {seconds} is not a finite non-negative number of seconds");
    }
    Ok((seconds * 1e9).round() as u64)
}

mod mcap_source {
    //! Republishing the recorded inputs of an MCAP file, byte for byte, frame by frame: each
    //! frame's stereo frame, then the detections the recorded front-end used for it (all of
    //! the frame's detections when the recording has no front-end output), then the frame's
    //! inputs are declared complete (`control/complete`), so that the services decide exactly
    //! as they did in the recorded run, whatever the timing.
    use super::*;
    use nfslam_bus::{AckPublisher, RawPublisher};
    use nfslam_msgs::TopicId;
    use nfslam_record::RecordedMessage;
    use std::collections::{BTreeMap, BTreeSet};

    /// The topics a player publishes, and so republishes from a recording.
    const INPUTS: [TopicId; 2] = [TopicId::StereoFrame, TopicId::Detections];

    /// One frame to republish: its stereo frame and detections, in order.
    struct Frame {
        id: u64,
        stamp_ns: u64,
        messages: Vec<RecordedMessage>,
    }

    /// Groups the recorded inputs by frame, in the order of the recorded stereo frames; a
    /// frame recorded twice (a restarted player) is played once, with the copy the front-end
    /// used.
    fn frames(all: Vec<RecordedMessage>) -> Vec<Frame> {
        // What the recorded front-end consumed, per frame.
        let mut used: BTreeMap<u64, BTreeSet<(u8, u64)>> = BTreeMap::new();
        let mut have_features = false;
        for m in all.iter().filter(|m| m.topic.id == TopicId::FrameFeatures) {
            have_features = true;
            let e = used.entry(m.header.frame_id).or_default();
            e.extend(m.header.inputs.iter().map(|(t, s)| (t.0, *s)));
        }
        let mut dets: BTreeMap<u64, Vec<RecordedMessage>> = BTreeMap::new();
        let mut stereo: Vec<RecordedMessage> = Vec::new();
        for m in all {
            match m.topic.id {
                TopicId::StereoFrame => stereo.push(m),
                TopicId::Detections => dets.entry(m.header.frame_id).or_default().push(m),
                _ => {}
            }
        }
        let mut out: Vec<Frame> = Vec::new();
        let mut seen = BTreeSet::new();
        for m in &stereo {
            let k = m.header.frame_id;
            if seen.contains(&k) {
                continue;
            }
            let consumed = used.get(&k);
            // The copy the front-end consumed, else the first.
            let chosen = stereo
                .iter()
                .filter(|s| s.header.frame_id == k)
                .find(|s| consumed.is_some_and(|c| c.contains(&(s.topic.id.0, s.header.seq))))
                .unwrap_or(m);
            seen.insert(k);
            let mut messages = vec![chosen.clone()];
            for d in dets.get(&k).into_iter().flatten() {
                let take = if have_features {
                    consumed.is_some_and(|c| c.contains(&(d.topic.id.0, d.header.seq)))
                } else {
                    messages.iter().all(|x| x.topic.id != TopicId::Detections)
                };
                if take {
                    messages.push(d.clone());
                }
            }
            out.push(Frame {
                id: k,
                stamp_ns: chosen.header.stamp_ns,
                messages,
            });
        }
        out
    }

    pub(super) fn play(
        bus: &Bus,
        path: &std::path::Path,
        args: &Args,
        pacer: &mut Pacer,
        shutdown: &Shutdown,
        counters: &mut Counters,
        resume_after: Option<u64>,
    ) -> Result<()> {
        let recording = nfslam_record::Recording::open(path)?;
        for w in recording.warnings() {
            tracing::warn!("{w}");
        }
        let all: Vec<_> = recording
            .messages()?
            .into_iter()
            .filter(|m| INPUTS.contains(&m.topic.id) || m.topic.id == TopicId::FrameFeatures)
            .collect();
        let frames = frames(all);
        if frames.is_empty() {
            bail!(
                "{}: the recording holds no stereo_frame messages to replay",
                path.display()
            );
        }
        let mut publishers: Vec<(TopicId, RawPublisher)> = Vec::new();
        for id in INPUTS {
            if frames
                .iter()
                .any(|f| f.messages.iter().any(|m| m.topic.id == id))
            {
                let info = nfslam_msgs::topic_by_id(id).expect("registered topic");
                publishers.push((
                    id,
                    RawPublisher::new(bus, info, &topic_options(args, info))?,
                ));
            }
        }
        let complete = AckPublisher::new(bus, "complete")?;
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
            "republishing the recorded inputs of {} frames of {}",
            frames.len(),
            path.display()
        );
        let mut played = 0usize;
        for f in &frames {
            if shutdown.requested() {
                tracing::warn!("stopped by signal after {played} frames");
                break;
            }
            if (f.id as usize) < args.start || resume_after.is_some_and(|r| f.id <= r) {
                continue;
            }
            if args.frames.is_some_and(|n| played >= n) {
                break;
            }
            pacer.before(f.stamp_ns);
            for m in &f.messages {
                let publisher = &mut publishers
                    .iter_mut()
                    .find(|(id, _)| *id == m.topic.id)
                    .expect("present")
                    .1;
                publisher.publish(&m.bytes)?;
            }
            // Everything the recorded run consumed for this frame is out.
            complete.ack(f.id)?;
            played += 1;
            counters.published += 1;
            pacer.after(f.id)?;
        }
        // Before the publishers drop (see the KITTI source).
        pacer.finish()
    }
}
