//! `nfslam-frontend`: wires the bus to `nfslam-vision`. Reads StereoFrame and Detections,
//! matches them by frame id (a frame waits at most `--detections-wait-frames` newer frames
//! for its detections, or `--detections-timeout-s` seconds, then is processed without
//! densification and counted), and publishes
//! one FrameFeatures per frame naming the inputs it consumed, with the frame's detections
//! forwarded as `instances` (v2; `Keypoint.instance` is 1 + an index into them).

use anyhow::{Context, Result};
use clap::Parser;
use nfslam_bus::runtime::{Counters, Heartbeat, Shutdown};
use nfslam_bus::{Bus, MessageMeta, Publisher, Received, RunWaiter, Subscriber};
use nfslam_msgs::markers::{DetectionsTopic, FrameFeaturesTopic, StereoFrameTopic};
use nfslam_msgs::{
    FrameFeatures, FrameFeaturesArgs, InputRef, Keypoint, ServiceState, TopicId, build,
};
use nfslam_vision::{Detection, Frontend, FrontendConfig, RleMask, StereoFeatures};
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

/// The front-end process.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Run prefix shared by every process of the run.
    #[arg(long)]
    prefix: String,
    /// Frames a stereo frame may wait for its detections when a detector publishes.
    #[arg(long, default_value_t = 2)]
    detections_wait_frames: u64,
    /// Seconds a stereo frame may wait for its detections before it is processed without
    /// them (a detector that died or stalls; in lockstep no newer frame arrives to end the
    /// wait). Which frames went without is recorded (the consumed inputs), so replay stays
    /// exact.
    #[arg(long, default_value_t = 5.0)]
    detections_timeout_s: f64,
    /// Worker threads for left/right extraction (results never depend on it).
    #[arg(long, default_value_t = 2)]
    threads: usize,
}

fn main() {
    nfslam_bus::runtime::init_logging();
    if let Err(e) = run(Args::parse()) {
        tracing::error!("frontend: {e:#}");
        eprintln!("nfslam-frontend: error: {e:#}");
        std::process::exit(1);
    }
}

/// A stereo frame copied out of shared memory (samples are returned to the publisher at once,
/// so a waiting frame never holds the publisher's memory).
struct Pending {
    frame_id: u64,
    stamp_ns: u64,
    calibration: nfslam_msgs::StereoCalibration,
    left: nfslam_geometry::GreyImage,
    right: nfslam_geometry::GreyImage,
}

fn pending_of(msg: &Received<StereoFrameTopic>, frame_id: u64, stamp_ns: u64) -> Result<Pending> {
    let root = msg.root();
    let calibration = *root
        .calibration()
        .with_context(|| format!("frame {frame_id}: StereoFrame without calibration"))?;
    let left = build::grey_image(&root.left())
        .map_err(|e| anyhow::anyhow!("frame {frame_id}: left {e}"))?;
    let right = build::grey_image(&root.right())
        .map_err(|e| anyhow::anyhow!("frame {frame_id}: right {e}"))?;
    Ok(Pending {
        frame_id,
        stamp_ns,
        calibration,
        left,
        right,
    })
}

fn detections_of(msg: &Received<DetectionsTopic>) -> Result<Vec<Detection>> {
    let root = msg.root();
    let (w, h) = (root.width(), root.height());
    let mut out = Vec::new();
    for inst in root.instances().iter().flat_map(|v| v.iter()) {
        let b = inst.box_().copied().unwrap_or_default();
        let mask = match inst.mask_rle() {
            Some(runs) if !runs.is_empty() => Some(
                RleMask::from_runs(w, h, runs.iter().collect()).map_err(|e| {
                    anyhow::anyhow!("detections: bad mask of track {}: {e}", inst.track_id())
                })?,
            ),
            _ => None,
        };
        out.push(Detection {
            class_id: inst.class_id(),
            score: inst.score(),
            bbox: [b.x_min(), b.y_min(), b.x_max(), b.y_max()],
            mask,
            track_id: inst.track_id(),
        });
    }
    Ok(out)
}

/// The frame's detections as FrameFeatures v2 `instances`: every instance of the Detections
/// message, in its order, fields copied (an instance without mask keeps an empty mask), so
/// that `Keypoint.instance - 1` indexes this list.
fn forwarded_instances<'a, A: nfslam_msgs::flatbuffers::Allocator + 'a>(
    fbb: &mut nfslam_msgs::flatbuffers::FlatBufferBuilder<'a, A>,
    detections: &[Detection],
) -> nfslam_msgs::flatbuffers::WIPOffset<
    nfslam_msgs::flatbuffers::Vector<
        'a,
        nfslam_msgs::flatbuffers::ForwardsUOffset<nfslam_msgs::Instance<'a>>,
    >,
> {
    let instances: Vec<_> = detections
        .iter()
        .map(|d| {
            let mask = d.mask.as_ref().map(|m| fbb.create_vector(m.runs()));
            let b = nfslam_msgs::Box2::new(d.bbox[0], d.bbox[1], d.bbox[2], d.bbox[3]);
            nfslam_msgs::Instance::create(
                fbb,
                &nfslam_msgs::InstanceArgs {
                    class_id: d.class_id,
                    score: d.score,
                    box_: Some(&b),
                    track_id: d.track_id,
                    mask_rle: mask,
                },
            )
        })
        .collect();
    fbb.create_vector(&instances)
}

fn publish(
    publisher: &mut Publisher<FrameFeaturesTopic>,
    p: &Pending,
    features: &StereoFeatures,
    detections: &[Detection],
    calibration: &nfslam_msgs::StereoCalibration,
    inputs: &[InputRef],
) -> Result<()> {
    let keypoints: Vec<Keypoint> = features
        .features
        .iter()
        .map(|f| {
            Keypoint::new(
                f.x, f.y, f.angle, f.response, f.size, f.u_right, f.depth, f.instance, f.octave,
            )
        })
        .collect();
    let descriptors: Vec<u8> = features
        .features
        .iter()
        .flat_map(|f| f.descriptor.iter().copied())
        .collect();
    let meta = MessageMeta {
        frame_id: p.frame_id,
        stamp_ns: p.stamp_ns,
        inputs,
    };
    publisher.publish(&meta, |fbb, header| {
        let kp = fbb.create_vector(&keypoints);
        let desc = fbb.create_vector(&descriptors);
        let instances = forwarded_instances(fbb, detections);
        FrameFeatures::create(
            fbb,
            &FrameFeaturesArgs {
                header: Some(header),
                calibration: Some(calibration),
                keypoints: Some(kp),
                descriptors: Some(desc),
                instances: Some(instances),
            },
        )
    })?;
    Ok(())
}

fn run(args: Args) -> Result<()> {
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let bus = Bus::new(&args.prefix, "frontend")?;
    let frames = Subscriber::<StereoFrameTopic>::with_defaults(&bus)?;
    let dets = Subscriber::<DetectionsTopic>::with_defaults(&bus)?;
    let mut publisher = Publisher::<FrameFeaturesTopic>::with_defaults(&bus, "frontend")?;
    let waiter = RunWaiter::new(&bus)?;
    let mut heartbeat = Heartbeat::new(&bus, "frontend")?;
    let mut frontend: Option<(Frontend, nfslam_msgs::StereoCalibration)> = None;
    let mut pending: VecDeque<Pending> = VecDeque::new();
    let mut detections: BTreeMap<u64, Vec<Detection>> = BTreeMap::new();
    let mut consumed: Vec<InputRef> = Vec::new();
    let mut counters = Counters::default();
    let mut newest = 0u64;
    // Since when the oldest pending frame waits for its detections (a wall-clock bound on
    // the wait only: it never enters the results except by what the frame was given).
    let mut waiting_since: Option<(u64, Instant)> = None;
    let timeout = Duration::from_secs_f64(args.detections_timeout_s.max(0.0));
    let mut prof = nfslam_profile::Profiler::from_env("frontend");
    heartbeat.beat(ServiceState::Running, counters, "")?;
    loop {
        let stopping = shutdown.requested();
        // Take everything queued, in a fixed order: frames, then detections.
        while let Some((msg, header)) = frames.try_recv()? {
            let t = prof.now();
            consumed.push(InputRef::new(TopicId::StereoFrame, header.seq));
            newest = newest.max(header.frame_id);
            pending.push_back(pending_of(&msg, header.frame_id, header.stamp_ns)?);
            prof.record("copy_images", header.frame_id, t);
        }
        while let Some((msg, header)) = dets.try_recv()? {
            consumed.push(InputRef::new(TopicId::Detections, header.seq));
            detections.insert(header.frame_id, detections_of(&msg)?);
        }
        let detector = dets.publishers() > 0;
        while let Some(p) = pending.front() {
            let have = detections.contains_key(&p.frame_id);
            let waited_enough = newest.saturating_sub(p.frame_id) >= args.detections_wait_frames;
            let since = match waiting_since {
                Some((id, t)) if id == p.frame_id => t,
                _ => {
                    let now = Instant::now();
                    waiting_since = Some((p.frame_id, now));
                    now
                }
            };
            let timed_out = since.elapsed() >= timeout;
            if detector && !have && !waited_enough && !timed_out && !stopping {
                break;
            }
            if detector && !have && timed_out {
                tracing::warn!(
                    "frame {}: no detections after {:.1} s; processing it without them",
                    p.frame_id,
                    timeout.as_secs_f64()
                );
            }
            let p = pending.pop_front().expect("front exists");
            let t = prof.now();
            let (left, right) = (&p.left, &p.right);
            if frontend.is_none() {
                let camera = nfslam_msgs::camera_from_calibration(&p.calibration);
                let mut f = Frontend::new(FrontendConfig::default(), camera)?;
                f.set_threads(args.threads);
                frontend = Some((f, p.calibration));
            }
            let (f, calib) = frontend.as_mut().expect("created");
            let given = detections.remove(&p.frame_id);
            let features = match &given {
                Some(d) => f.process(p.frame_id, left, right, d)?,
                None if detector => {
                    counters.dropped += 1;
                    f.process_without_detections(p.frame_id, left, right)?
                }
                None => f.process(p.frame_id, left, right, &[])?,
            };
            // Detections of frames already processed can no longer be used.
            detections.retain(|&k, _| k > p.frame_id);
            let t = prof.record("features", p.frame_id, t);
            let given = given.unwrap_or_default();
            publish(&mut publisher, &p, &features, &given, calib, &consumed)?;
            prof.record("publish", p.frame_id, t);
            prof.frame_done();
            consumed.clear();
            counters.processed += 1;
            counters.published += 1;
        }
        heartbeat.tick(ServiceState::Running, counters)?;
        if stopping && pending.is_empty() {
            break;
        }
        let t = prof.now();
        waiter.wait(Duration::from_millis(100))?;
        prof.record("wait", u64::MAX, t);
    }
    heartbeat.beat(ServiceState::Stopped, counters, "")?;
    if let Err(e) = prof.write() {
        tracing::warn!("cannot write the profile: {e}");
    }
    tracing::info!(
        "processed {} frames ({} without their detections)",
        counters.processed,
        counters.dropped
    );
    Ok(())
}
