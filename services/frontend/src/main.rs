//! `nfslam-frontend`: wires the bus to `nfslam-vision`. Reads StereoFrame and Detections,
//! matches them by frame id and publishes one FrameFeatures per frame, in frame order, whose
//! header names exactly the inputs it was computed from (the stereo frame, and the detections
//! when it had them).
//!
//! While a detector is part of the run, a frame waits for its detections (the detector
//! publishes one per frame), however long the detector takes: what a frame is given does not
//! depend on speed. It goes without them only when the source declares the frame's inputs
//! complete (`control/complete`, an MCAP source or `nfslam replay`), or, when no source does,
//! after `--detections-timeout-s` of a detector that is alive but silent (stalled); the wait
//! clock stops while no detector exists (a killed detector is restarted and resends). Frames
//! that went without are counted and named in their outputs, so replay is exact either way.
//! The frame's detections are forwarded in FrameFeatures v2 `instances` (`Keypoint.instance` is
//! 1 + an index into them).

use anyhow::{Context, Result};
use clap::Parser;
use nfslam_bus::runtime::{Counters, Heartbeat, Shutdown};
use nfslam_bus::{AckSubscriber, Bus, MessageMeta, Publisher, Received, RunWaiter, Subscriber};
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
    /// Seconds a stereo frame may wait for its detections from a detector that is alive but
    /// publishes nothing (stalled) before it is processed without them; unused when the source
    /// declares each frame's inputs complete. Which frames went without is recorded (the
    /// consumed inputs), so replay stays exact.
    #[arg(long, default_value_t = 5.0)]
    detections_timeout_s: f64,
    /// Stereo frames held while they wait for their detections (more stay queued in the bus,
    /// which holds the player back).
    #[arg(long, default_value_t = 4)]
    max_pending: usize,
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
    /// Sequence number of the stereo frame (named in the output).
    seq: u64,
    calibration: nfslam_msgs::StereoCalibration,
    left: nfslam_geometry::GreyImage,
    right: nfslam_geometry::GreyImage,
}

fn pending_of(
    msg: &Received<StereoFrameTopic>,
    frame_id: u64,
    stamp_ns: u64,
    seq: u64,
) -> Result<Pending> {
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
        seq,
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
    // Frames whose inputs the source declared complete (no wall-clock timeout then).
    let mut complete = if nfslam_bus::runtime::complete_inputs_declared() {
        Some(AckSubscriber::new(&bus, "complete")?)
    } else {
        None
    };
    let mut heartbeat = Heartbeat::new(&bus, "frontend")?;
    // A restarted front-end skips the frames its predecessors' recorded outputs answer (it
    // holds no state across frames, so there is nothing to rebuild).
    let done = match nfslam_bus::runtime::ResumeFrom::from_env() {
        Some(r) => {
            let plan = nfslam_record::resume::plan(
                &r.recording,
                "frontend",
                TopicId::FrameFeatures,
                bus.incarnation(),
                r.outputs,
            )?;
            heartbeat.set_resumed_outputs(plan.outputs);
            tracing::warn!(
                "restarted (incarnation {}): frames up to {:?} are done ({} recorded outputs)",
                bus.incarnation(),
                plan.last_frame,
                plan.outputs
            );
            plan.last_frame
        }
        None => None,
    };
    let mut frontend: Option<(Frontend, nfslam_msgs::StereoCalibration)> = None;
    let mut pending: VecDeque<Pending> = VecDeque::new();
    let mut detections: BTreeMap<u64, (u64, Vec<Detection>)> = BTreeMap::new();
    let mut counters = Counters::default();
    // The last frame processed: later copies of it or of earlier frames (a restarted player
    // or detector sends its predecessor's last frames again) are dropped.
    let mut last_done: Option<u64> = done;
    let mut seen_detector = false;
    // Since when the oldest pending frame waits for the detections of a living detector (a
    // wall-clock bound only: it never enters the results except by what the frame was given).
    let mut waiting_since: Option<(u64, Instant)> = None;
    let timeout = Duration::from_secs_f64(args.detections_timeout_s.max(0.0));
    let mut prof = nfslam_profile::Profiler::from_env("frontend");
    heartbeat.beat(ServiceState::Running, counters, "")?;
    loop {
        let stopping = shutdown.requested();
        // First what the source declared complete, then the inputs it covers (sent before).
        let complete_up_to = match complete.as_mut() {
            Some(c) => c.latest()?,
            None => None,
        };
        // Take what is queued, in a fixed order: frames (while few wait), then detections.
        while pending.len() < args.max_pending.max(1)
            && let Some((msg, header)) = frames.try_recv()?
        {
            if last_done.is_some_and(|d| header.frame_id <= d)
                || pending.iter().any(|p| p.frame_id == header.frame_id)
            {
                continue; // a copy of a frame already taken
            }
            let t = prof.now();
            pending.push_back(pending_of(
                &msg,
                header.frame_id,
                header.stamp_ns,
                header.seq,
            )?);
            prof.record("copy_images", header.frame_id, t);
        }
        while let Some((msg, header)) = dets.try_recv()? {
            if last_done.is_some_and(|d| header.frame_id <= d) {
                continue; // too late for its frame, or a copy
            }
            detections
                .entry(header.frame_id)
                .or_insert((header.seq, detections_of(&msg)?));
        }
        let mut detector_now = dets.publishers() > 0;
        seen_detector |= detector_now;
        while let Some(p) = pending.front() {
            let have = detections.contains_key(&p.frame_id);
            let declared = complete_up_to.is_some_and(|c| c >= p.frame_id);
            // The wall clock runs only while a detector exists and no source declares frames
            // complete: a dead detector is restarted and sends what it missed.
            let timed_out = if complete.is_none() && detector_now {
                let since = match waiting_since {
                    Some((id, t)) if id == p.frame_id => t,
                    _ => {
                        let now = Instant::now();
                        waiting_since = Some((p.frame_id, now));
                        now
                    }
                };
                // A killed detector's port stays registered until someone removes its dead
                // node: before giving up, remove them and look again, so the clock never runs
                // while the detector is dead or being restarted.
                since.elapsed() >= timeout && {
                    nfslam_bus::cleanup_dead_nodes_of(bus.prefix());
                    detector_now = dets.publishers() > 0;
                    if !detector_now {
                        waiting_since = None;
                    }
                    detector_now
                }
            } else {
                waiting_since = None;
                false
            };
            if seen_detector && !have && !declared && !timed_out && !stopping {
                break;
            }
            if seen_detector && !have && timed_out {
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
            let mut inputs = vec![InputRef::new(TopicId::StereoFrame, p.seq)];
            let given = detections.remove(&p.frame_id);
            let features = match &given {
                Some((seq, d)) => {
                    inputs.push(InputRef::new(TopicId::Detections, *seq));
                    f.process(p.frame_id, left, right, d)?
                }
                None if seen_detector => {
                    counters.dropped += 1;
                    f.process_without_detections(p.frame_id, left, right)?
                }
                None => f.process(p.frame_id, left, right, &[])?,
            };
            // Detections of frames already processed can no longer be used.
            detections.retain(|&k, _| k > p.frame_id);
            let t = prof.record("features", p.frame_id, t);
            let given = given.map(|(_, d)| d).unwrap_or_default();
            publish(&mut publisher, &p, &features, &given, calib, &inputs)?;
            prof.record("publish", p.frame_id, t);
            prof.frame_done();
            last_done = Some(p.frame_id);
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
