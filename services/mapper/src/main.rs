//! `nfslam-mapper`: wires the bus to `nfslam-slam`. Reads FrameFeatures, tracks each frame
//! and publishes, per frame and in this order: a KeyframeUpdate when the frame became a
//! keyframe, a MapUpdate when the map changed (new keyframe, local BA, culling), and always
//! a CameraPose (the lockstep topic: once it is recorded the whole frame is done). Every
//! output's header names the FrameFeatures it was computed from and copies its frame id and
//! stamp, so the outputs depend on the inputs only. Local mapping and loop closing of a
//! keyframe run on a thread inside the tracker and reach the map (and a MapUpdate) a fixed
//! number of frames later (`TrackerParams::mapping_delay`), so the outputs still depend on the
//! inputs only; the local mapping of the last keyframe of a run is not published.
//!
//! **Objects** (`--shape-workers N`, N > 0): at each keyframe the object map
//! (`nfslam_objects`) associates the frame's forwarded instances and issues ShapeJobs (worker
//! `object_id mod N`), published after the frame's MapUpdate; ShapeResults are applied between
//! frames: with `--rate lockstep` exactly the due ones (the mapper holds the next frame until
//! they arrived, so a lockstep run depends on the sensor inputs only), at other rates whatever
//! has arrived (tracking never waits for a fit). The applied results are named, before the
//! FrameFeatures, in the `inputs` of the next frame's outputs, so `nfslam replay --service
//! mapper` feeds them at the same point. Changed objects go out as ObjectUpdates before the
//! frame's CameraPose. When a worker is restarted (killed, launched again by the launcher),
//! its first heartbeat of the new incarnation makes the mapper send it again, with the same
//! revisions, the jobs it held (`restarts`): right before the next frame is decided (so from
//! the state after the last processed frame), naming that heartbeat in the re-sent jobs and in
//! the next frame's outputs. Nothing depends on the wall clock; a duplicate result (the
//! predecessor answered before it died) is rejected as stale and named nowhere.
//!
//! Profile spans per frame: `wait` (for its features), `decode`, `hold` (lockstep only: the
//! frame held for its due shape results; never at other rates), `apply` (applying the
//! results taken before the frame, when there were any), `track`, `publish`.
//!
//! A frame with unusable features (NaN, bad octave, descriptor size) is logged with its frame
//! id, counted (`dropped` in the heartbeat) and reported as not tracked; an error that leaves
//! the map unusable (failed local BA, no or changed calibration) ends the process with a
//! message and exit status 1.

mod convert;
mod mapper;
mod objects_wire;
mod publish;
mod restarts;

use anyhow::{Context, Result};
use clap::Parser;
use nfslam_bus::runtime::{Counters, Heartbeat, Shutdown};
use nfslam_bus::{Bus, MessageMeta, Publisher, RunWaiter, Subscriber};
use nfslam_msgs::markers::{
    CameraPoseTopic, FrameFeaturesTopic, KeyframeUpdateTopic, MapUpdateTopic, ObjectUpdateTopic,
    ShapeJobTopic, ShapeResultTopic,
};
use nfslam_msgs::{InputRef, ServiceState, TopicId};
use nfslam_objects::{Applied, FitConfig, JobKey, ObjectParams, ResultQueue};
use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

/// The mapper process.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Run prefix shared by every process of the run.
    #[arg(long)]
    prefix: String,
    /// Shape workers of the run (jobs go to `object_id mod N`); 0 = no object pipeline.
    #[arg(long, default_value_t = 0)]
    shape_workers: u32,
    /// Shape-fit configuration of the jobs: nf, nf-mask, dsp, dsp-stereo or surface.
    #[arg(long, default_value = "nf")]
    shape_config: FitConfig,
    /// The run's rate (realtime, max, lockstep): lockstep applies exactly the due shape
    /// results before each frame, waiting for them; the others never wait.
    #[arg(long, default_value = "max")]
    rate: String,
}

fn main() {
    nfslam_bus::runtime::init_logging();
    if let Err(e) = run(Args::parse()) {
        tracing::error!("mapper: {e:#}");
        eprintln!("nfslam-mapper: error: {e:#}");
        std::process::exit(1);
    }
}

/// The mapper's publishers.
struct Outputs {
    poses: Publisher<CameraPoseTopic>,
    keyframes: Publisher<KeyframeUpdateTopic>,
    maps: Publisher<MapUpdateTopic>,
    jobs: Publisher<ShapeJobTopic>,
    objects: Publisher<ObjectUpdateTopic>,
}

impl Outputs {
    /// Publishes what one frame produced; returns the number of messages.
    fn publish(&mut self, out: &mapper::Outputs, inputs: &[InputRef]) -> Result<u64> {
        let meta = MessageMeta {
            frame_id: out.frame_id,
            stamp_ns: out.stamp_ns,
            inputs,
        };
        let mut n = 0;
        if let Some(k) = &out.keyframe {
            self.keyframes
                .publish(&meta, |fbb, h| publish::keyframe_update(fbb, h, k))?;
            n += 1;
        }
        if let Some(m) = &out.map {
            self.maps
                .publish(&meta, |fbb, h| publish::map_update(fbb, h, m))?;
            n += 1;
        }
        for j in &out.jobs {
            self.jobs
                .publish(&meta, |fbb, h| objects_wire::shape_job(fbb, h, j))?;
            n += 1;
        }
        for u in &out.objects {
            self.objects
                .publish(&meta, |fbb, h| objects_wire::object_update(fbb, h, u))?;
            n += 1;
        }
        self.poses
            .publish(&meta, |fbb, h| publish::camera_pose(fbb, h, &out.pose))?;
        Ok(n + 1)
    }
}

/// A frame waiting to be processed (in lockstep, for its due shape results).
struct PendingFrame {
    decoded: Result<convert::Decoded, convert::InputError>,
    seq: u64,
    frame_id: u64,
}

/// Shape results received and not yet applied, with their producer sequence numbers.
#[derive(Default)]
struct Results {
    queue: ResultQueue,
    seq: BTreeMap<JobKey, u64>,
}

fn run(args: Args) -> Result<()> {
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    if !["realtime", "max", "lockstep"].contains(&args.rate.as_str()) {
        anyhow::bail!(
            "--rate must be realtime, max or lockstep, not {:?}",
            args.rate
        );
    }
    let lockstep = args.rate == "lockstep";
    let bus = Bus::new(&args.prefix, "mapper")?;
    let features = Subscriber::<FrameFeaturesTopic>::with_defaults(&bus)?;
    let results_sub = if args.shape_workers > 0 {
        Some(Subscriber::<ShapeResultTopic>::with_defaults(&bus)?)
    } else {
        None
    };
    let mut outputs = Outputs {
        poses: Publisher::with_defaults(&bus, "mapper")?,
        keyframes: Publisher::with_defaults(&bus, "mapper")?,
        maps: Publisher::with_defaults(&bus, "mapper")?,
        jobs: Publisher::with_defaults(&bus, "mapper")?,
        objects: Publisher::with_defaults(&bus, "mapper")?,
    };
    let waiter = RunWaiter::new(&bus)?;
    let mut heartbeat = Heartbeat::new(&bus, "mapper")?;
    let params = (args.shape_workers > 0).then(|| ObjectParams {
        n_workers: args.shape_workers,
        config: args.shape_config,
        ..ObjectParams::default()
    });
    let mut mapper = mapper::Mapper::with_objects(params);
    let mut counters = Counters::default();
    let mut prof = nfslam_profile::Profiler::from_env("mapper");
    let mut pending: VecDeque<PendingFrame> = VecDeque::new();
    let mut results = Results::default();
    // Restarted workers (their heartbeats), and the heartbeats acted upon since the last
    // frame (named in the next frame's outputs).
    let watch = if args.shape_workers > 0 {
        Some(restarts::RestartWatch::start(
            &args.prefix,
            "mapper",
            args.shape_workers,
        )?)
    } else {
        None
    };
    let mut carried: Vec<InputRef> = Vec::new();
    // Frame id and stamp of the last processed frame (the meta of re-sent jobs).
    let mut last_frame = (0u64, 0u64);
    let (mut applied, mut rejected, mut stale, mut resent) = (0u64, 0u64, 0u64, 0u64);
    // A restarted mapper rebuilds its map by re-running, without publishing, the frames its
    // predecessors finished (their recorded camera poses) and the shape results they applied,
    // in the order they consumed them, then takes over: the camera poses are those of an
    // uninterrupted run. `done_frame`: frames up to it are done.
    let mut done_frame: Option<u64> = None;
    if let Some(r) = nfslam_bus::runtime::ResumeFrom::from_env() {
        let plan = nfslam_record::resume::plan(
            &r.recording,
            "mapper",
            TopicId::CameraPose,
            bus.incarnation(),
            r.outputs,
        )?;
        for m in &plan.rebuild {
            match m.topic.id {
                TopicId::FrameFeatures => {
                    let root = nfslam_msgs::root_as_frame_features(&m.bytes)?;
                    let decoded = convert::decode(&root, &m.header);
                    let out = mapper.process(decoded?)?;
                    last_frame = (out.frame_id, out.stamp_ns);
                    bus.activity().step();
                }
                TopicId::ShapeResult => {
                    let root = nfslam_msgs::root_as_shape_result(&m.bytes)?;
                    let r = objects_wire::shape_result(&root).map_err(anyhow::Error::msg)?;
                    // A stale duplicate was named nowhere; an error here is one anyway.
                    let _ = mapper.apply_result(&r);
                }
                _ => {}
            }
        }
        heartbeat.set_resumed_outputs(plan.outputs);
        done_frame = plan.last_frame;
        tracing::warn!(
            "restarted (incarnation {}): rebuilt the map from {} recorded frames (up to frame {:?})",
            bus.incarnation(),
            plan.outputs,
            plan.last_frame
        );
    }
    heartbeat.beat(ServiceState::Running, counters, "")?;
    let mut waited = prof.now();
    // Lockstep: the frame held for its due shape results, since when.
    let mut held: Option<(u64, std::time::Instant)> = None;
    loop {
        let stopping = shutdown.requested();
        while let Some((msg, header)) = features.try_recv()? {
            if done_frame.is_some_and(|f| header.frame_id <= f) {
                // A frame already done (rebuilt, or a restarted front-end's second copy).
                continue;
            }
            done_frame = Some(header.frame_id);
            let t = prof.record("wait", header.frame_id, waited);
            let decoded = convert::decode(&msg.root(), &header);
            // The features are copied out: return the sample before tracking.
            drop(msg);
            waited = prof.record("decode", header.frame_id, t);
            pending.push_back(PendingFrame {
                decoded,
                seq: header.seq,
                frame_id: header.frame_id,
            });
        }
        loop {
            // Results published before a frame are visible once it is: read them again
            // right before deciding on the frame.
            if let Some(sub) = &results_sub {
                while let Some((msg, header)) = sub.try_recv()? {
                    match objects_wire::shape_result(&msg.root()) {
                        Ok(r) => {
                            results.seq.insert(r.key(), header.seq);
                            results.queue.push(r);
                        }
                        Err(e) => {
                            tracing::warn!("{e}: rejected");
                            counters.dropped += 1;
                        }
                    }
                }
            }
            // Restarted workers get the jobs they held, from the state after the last frame.
            if let (Some(w), Some(objects)) = (&watch, mapper.objects()) {
                for r in w.sync()? {
                    let jobs = objects.resend(r.worker);
                    tracing::warn!(
                        "shape-worker-{} restarted (incarnation {}): sending its {} outstanding job(s) again",
                        r.worker,
                        r.incarnation,
                        jobs.len()
                    );
                    if jobs.is_empty() {
                        continue;
                    }
                    let health = InputRef::new(TopicId::Health, r.health_seq);
                    for (i, job) in jobs.iter().enumerate() {
                        let named = [health];
                        let meta = MessageMeta {
                            frame_id: last_frame.0,
                            stamp_ns: last_frame.1,
                            inputs: if i == 0 { &named } else { &[] },
                        };
                        outputs
                            .jobs
                            .publish(&meta, |fbb, h| objects_wire::shape_job(fbb, h, job))?;
                        counters.published += 1;
                        resent += 1;
                    }
                    carried.push(health);
                }
            }
            let Some(front) = pending.front() else {
                break;
            };
            let due = mapper.due();
            if lockstep && !results.queue.has_all(&due) {
                // Wait for the due results (the loop below re-sends lost jobs); the time the
                // frame is held goes into the profile as `hold`.
                if held.is_none_or(|(f, _)| f != front.frame_id) {
                    held = Some((front.frame_id, prof.now()));
                }
                break;
            }
            let frame_id = front.frame_id;
            if let Some((f, since)) = held.take()
                && f == frame_id
            {
                prof.record("hold", f, since);
            }
            let mut inputs = std::mem::take(&mut carried);
            let t_apply = prof.now();
            let ready = results.queue.take_ready(lockstep, &due);
            let any_ready = !ready.is_empty();
            for r in ready {
                let key = r.key();
                match mapper.apply_result(&r) {
                    Ok(a) => {
                        if let Some(seq) = results.seq.remove(&key) {
                            inputs.push(InputRef::new(TopicId::ShapeResult, seq));
                        }
                        match a {
                            Applied::Fitted { measurements } => {
                                applied += 1;
                                tracing::debug!(
                                    "object {} revision {}: fit applied before frame {frame_id} ({measurements} camera-object measurements)",
                                    key.object_id,
                                    key.revision
                                );
                            }
                            Applied::Rejected { reason } => {
                                rejected += 1;
                                tracing::warn!(
                                    "object {} revision {}: fit not used: {reason}",
                                    key.object_id,
                                    key.revision
                                );
                            }
                        }
                    }
                    Err(e) => {
                        results.seq.remove(&key);
                        stale += 1;
                        tracing::debug!("{e} (a duplicate after a re-sent job): ignored");
                    }
                }
            }
            if any_ready {
                prof.record("apply", frame_id, t_apply);
            }
            let f = pending.pop_front().expect("front exists");
            let t = prof.now();
            let out = match f
                .decoded
                .map_err(mapper::FatalError::from)
                .and_then(|d| mapper.process(d))
            {
                Ok(out) => out,
                Err(e) => {
                    let text = e.to_string();
                    let _ = heartbeat.beat(ServiceState::Failed, counters, &text);
                    return Err(e.into());
                }
            };
            if let Some(why) = &out.frame_error {
                tracing::warn!("frame not tracked: {why}");
                counters.dropped += 1;
            }
            counters.processed += 1;
            let t = prof.record("track", f.frame_id, t);
            inputs.push(InputRef::new(TopicId::FrameFeatures, f.seq));
            last_frame = (out.frame_id, out.stamp_ns);
            counters.published += outputs.publish(&out, &inputs)?;
            waited = prof.record("publish", f.frame_id, t);
            prof.frame_done();
        }
        heartbeat.tick(ServiceState::Running, counters)?;
        if stopping {
            break;
        }
        waiter.wait(Duration::from_millis(100))?;
    }
    heartbeat.beat(ServiceState::Stopped, counters, "")?;
    if let Err(e) = prof.write() {
        tracing::warn!("cannot write the profile: {e}");
    }
    let s = mapper.stats();
    let (kfs, points) = mapper
        .tracker()
        .map_or((0, 0), |t| (t.map.keyframes.len(), t.map.points.len()));
    tracing::info!(
        "processed {} frames ({} detector instances, {} unusable): {} tracked, {} lost, {} with unusable features; {} keyframes made, map holds {kfs} keyframes and {points} points",
        s.frames,
        s.instances,
        s.invalid_instances,
        s.tracked,
        s.lost,
        s.frame_errors,
        s.keyframes
    );
    if let Some(o) = mapper.objects() {
        let st = o.stats();
        tracing::info!(
            "objects: {} created, {} confirmed, {} merged, {} dropped; {} shape jobs ({resent} re-sent), {applied} fits applied, {rejected} not used, {stale} stale results; {} live objects",
            st.created,
            st.confirmed,
            st.merged,
            st.dropped,
            st.jobs,
            o.objects().len()
        );
    }
    Ok(())
}
