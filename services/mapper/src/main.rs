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
//! A frame with unusable features (NaN, bad octave, descriptor size) is logged with its frame
//! id, counted (`dropped` in the heartbeat) and reported as not tracked; an error that leaves
//! the map unusable (failed local BA, no or changed calibration) ends the process with a
//! message and exit status 1.

mod convert;
mod mapper;
mod publish;

use anyhow::{Context, Result};
use clap::Parser;
use nfslam_bus::runtime::{Counters, Heartbeat, Shutdown};
use nfslam_bus::{Bus, MessageMeta, Publisher, RunWaiter, Subscriber};
use nfslam_msgs::markers::{
    CameraPoseTopic, FrameFeaturesTopic, KeyframeUpdateTopic, MapUpdateTopic,
};
use nfslam_msgs::{InputRef, ServiceState, TopicId};
use std::time::Duration;

/// The mapper process.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Run prefix shared by every process of the run.
    #[arg(long)]
    prefix: String,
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
}

impl Outputs {
    /// Publishes what one frame produced; returns the number of messages.
    fn publish(&mut self, out: &mapper::Outputs, input: InputRef) -> Result<u64> {
        let inputs = [input];
        let meta = MessageMeta {
            frame_id: out.frame_id,
            stamp_ns: out.stamp_ns,
            inputs: &inputs,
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
        self.poses
            .publish(&meta, |fbb, h| publish::camera_pose(fbb, h, &out.pose))?;
        Ok(n + 1)
    }
}

fn run(args: Args) -> Result<()> {
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let bus = Bus::new(&args.prefix, "mapper")?;
    let features = Subscriber::<FrameFeaturesTopic>::with_defaults(&bus)?;
    let mut outputs = Outputs {
        poses: Publisher::with_defaults(&bus, "mapper")?,
        keyframes: Publisher::with_defaults(&bus, "mapper")?,
        maps: Publisher::with_defaults(&bus, "mapper")?,
    };
    let waiter = RunWaiter::new(&bus)?;
    let mut heartbeat = Heartbeat::new(&bus, "mapper")?;
    let mut mapper = mapper::Mapper::new();
    let mut counters = Counters::default();
    let mut prof = nfslam_profile::Profiler::from_env("mapper");
    // A restarted mapper rebuilds its map by re-running, without publishing, the frames its
    // predecessors finished (their recorded camera poses), then takes over: the camera poses
    // are those of an uninterrupted run.
    let mut last_frame: Option<u64> = None;
    if let Some(r) = nfslam_bus::runtime::ResumeFrom::from_env() {
        let plan = nfslam_record::resume::plan(
            &r.recording,
            "mapper",
            TopicId::CameraPose,
            bus.incarnation(),
            r.outputs,
        )?;
        for m in plan
            .rebuild
            .iter()
            .filter(|m| m.topic.id == TopicId::FrameFeatures)
        {
            let root = nfslam_msgs::root_as_frame_features(&m.bytes)?;
            let decoded = convert::decode(&root, &m.header);
            mapper.process(decoded?)?;
            bus.activity().step();
        }
        heartbeat.set_resumed_outputs(plan.outputs);
        last_frame = plan.last_frame;
        tracing::warn!(
            "restarted (incarnation {}): rebuilt the map from {} recorded frames (up to frame {:?})",
            bus.incarnation(),
            plan.outputs,
            plan.last_frame
        );
    }
    heartbeat.beat(ServiceState::Running, counters, "")?;
    let mut waited = prof.now();
    loop {
        let stopping = shutdown.requested();
        while let Some((msg, header)) = features.try_recv()? {
            if last_frame.is_some_and(|f| header.frame_id <= f) {
                // A frame already done (rebuilt, or a restarted front-end's second copy).
                continue;
            }
            last_frame = Some(header.frame_id);
            let t = prof.record("wait", header.frame_id, waited);
            let decoded = convert::decode(&msg.root(), &header);
            // The features are copied out: return the sample before tracking.
            drop(msg);
            let t = prof.record("decode", header.frame_id, t);
            let out = match decoded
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
            let t = prof.record("track", header.frame_id, t);
            counters.published +=
                outputs.publish(&out, InputRef::new(TopicId::FrameFeatures, header.seq))?;
            waited = prof.record("publish", header.frame_id, t);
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
        "processed {} frames ({} detector instances): {} tracked, {} lost, {} with unusable features; {} keyframes made, map holds {kfs} keyframes and {points} points",
        s.frames,
        s.instances,
        s.tracked,
        s.lost,
        s.frame_errors,
        s.keyframes
    );
    Ok(())
}
