//! `nfslam-detector`: the reference detector process. For every StereoFrame it publishes one
//! Detections message with the same frame id, read from a detection source: a directory of
//! 16-bit instance PNGs (KITTI-MOTS `instances/` layout, which is also the sim's
//! `instance_0/`), a KITTI-MOTS txt file, or a directory of per-frame JSON box files.
//!
//! This is also the contract an external detector (Mask R-CNN, YOLO, in any language with an
//! iceoryx2 binding) implements: subscribe to `stereo_frame`, publish exactly one `detections`
//! per frame with the frame's `frame_id` (zero instances when nothing is seen), in frame order,
//! naming the consumed frame in `header.inputs`. The front-end waits a bounded number of frames
//! for it (see ARCHITECTURE.md, "Detections").

use anyhow::{Context, Result, bail};
use clap::Parser;
use nfslam_bus::runtime::{Counters, Heartbeat, Shutdown};
use nfslam_bus::{Bus, MessageMeta, Publisher, RunWaiter, Subscriber};
use nfslam_msgs::markers::{DetectionsTopic, StereoFrameTopic};
use nfslam_msgs::{
    Box2, Detections, DetectionsArgs, InputRef, Instance, InstanceArgs, ServiceState, TopicId,
};
use nfslam_vision::Detection;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The detector process.
#[derive(Parser, Debug)]
#[command(version, about)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["masks", "mots_txt", "boxes"])))]
struct Args {
    /// Run prefix shared by every process of the run.
    #[arg(long)]
    prefix: String,
    /// Directory of 16-bit instance PNGs named `000000.png`, ... (value `class*1000 + id`,
    /// 0 background, 10000 ignore): KITTI-MOTS `instances/<seq>` or the sim's `instance_0`.
    #[arg(long)]
    masks: Option<PathBuf>,
    /// KITTI-MOTS txt file (`frame track class height width rle` lines).
    #[arg(long)]
    mots_txt: Option<PathBuf>,
    /// Directory of per-frame JSON box files `000000.json`, ... in the format of
    /// `realdata/kitti-stereo-pair/cars.json` (`{"cars": [{"box": [x0, y0, x1, y1]}]}`).
    #[arg(long)]
    boxes: Option<PathBuf>,
    /// A frame whose file is missing from a `--masks`/`--boxes` directory: `empty` publishes
    /// zero instances (counted as dropped, warned), `error` stops the detector.
    #[arg(long, value_enum, default_value_t = Missing::Empty)]
    missing: Missing,
}

/// What to do about a frame without a detection file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Missing {
    /// Publish zero instances and count the frame.
    Empty,
    /// Stop with an error naming the file.
    Error,
}

/// Where detections come from.
enum Source {
    /// One file per frame: `dir/{frame:06}.{ext}`.
    PerFrame { dir: PathBuf, ext: &'static str },
    /// Every frame's detections, read at start.
    Table(BTreeMap<u64, Vec<Detection>>),
}

impl Source {
    fn open(args: &Args) -> Result<Self> {
        if let Some(dir) = &args.masks {
            return Self::per_frame(dir, "png");
        }
        if let Some(dir) = &args.boxes {
            return Self::per_frame(dir, "json");
        }
        let path = args.mots_txt.as_ref().expect("clap requires one source");
        Ok(Self::Table(nfslam_vision::detection::read_mots_txt(path)?))
    }

    /// A per-frame directory must exist and hold at least one such file.
    fn per_frame(dir: &Path, ext: &'static str) -> Result<Self> {
        let entries = std::fs::read_dir(dir)
            .with_context(|| format!("detection directory {} cannot be read", dir.display()))?;
        let any = entries
            .filter_map(|e| e.ok())
            .any(|e| e.path().extension().is_some_and(|x| x == ext));
        if !any {
            bail!(
                "detection directory {} holds no .{ext} files (expected 000000.{ext}, ...)",
                dir.display()
            );
        }
        Ok(Self::PerFrame {
            dir: dir.to_path_buf(),
            ext,
        })
    }

    /// The detections of one frame; `Ok(None)` when its file does not exist.
    fn frame(&self, frame_id: u64) -> Result<Option<Vec<Detection>>> {
        match self {
            Self::Table(t) => Ok(Some(t.get(&frame_id).cloned().unwrap_or_default())),
            Self::PerFrame { dir, ext } => {
                let path = dir.join(format!("{frame_id:06}.{ext}"));
                if !path.is_file() {
                    return Ok(None);
                }
                let dets = if *ext == "png" {
                    nfslam_vision::detection::read_mots_png(&path)?
                } else {
                    nfslam_vision::detection::read_box_json(&path)?
                };
                Ok(Some(dets))
            }
        }
    }

    fn describe(&self, frame_id: u64) -> String {
        match self {
            Self::Table(_) => format!("frame {frame_id}"),
            Self::PerFrame { dir, ext } => dir
                .join(format!("{frame_id:06}.{ext}"))
                .display()
                .to_string(),
        }
    }
}

fn main() {
    nfslam_bus::runtime::init_logging();
    if let Err(e) = run(Args::parse()) {
        tracing::error!("detector: {e:#}");
        eprintln!("nfslam-detector: error: {e:#}");
        std::process::exit(1);
    }
}

/// Checks that the detections fit the image they belong to.
fn check_size(dets: &[Detection], width: u32, height: u32, what: &str) -> Result<()> {
    for d in dets {
        if let Some(m) = &d.mask
            && (m.width() != width || m.height() != height)
        {
            bail!(
                "{what}: instance map is {}x{}, but the stereo frame is {width}x{height}",
                m.width(),
                m.height()
            );
        }
        let [x0, y0, x1, y1] = d.bbox;
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            bail!("{what}: track {} has a non-finite box", d.track_id);
        }
    }
    Ok(())
}

fn publish(
    publisher: &mut Publisher<DetectionsTopic>,
    meta: &MessageMeta<'_>,
    dets: &[Detection],
    width: u32,
    height: u32,
) -> Result<()> {
    publisher.publish(meta, |fbb, header| {
        let mut instances = Vec::with_capacity(dets.len());
        for d in dets {
            let mask = d.mask.as_ref().map(|m| fbb.create_vector(m.runs()));
            let b = Box2::new(d.bbox[0], d.bbox[1], d.bbox[2], d.bbox[3]);
            instances.push(Instance::create(
                fbb,
                &InstanceArgs {
                    class_id: d.class_id,
                    score: d.score,
                    box_: Some(&b),
                    track_id: d.track_id,
                    mask_rle: mask,
                },
            ));
        }
        let instances = fbb.create_vector(&instances);
        Detections::create(
            fbb,
            &DetectionsArgs {
                header: Some(header),
                width,
                height,
                instances: Some(instances),
            },
        )
    })?;
    Ok(())
}

fn run(args: Args) -> Result<()> {
    let source = Source::open(&args)?;
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let bus = Bus::new(&args.prefix, "detector")?;
    let frames = Subscriber::<StereoFrameTopic>::with_defaults(&bus)?;
    let waiter = RunWaiter::new(&bus)?;
    let mut heartbeat = Heartbeat::new(&bus, "detector")?;
    let mut counters = Counters::default();
    let mut prof = nfslam_profile::Profiler::from_env("detector");
    // A restarted detector skips the frames its predecessors' recorded detections answer.
    let mut skip_failed = false;
    let mut last_frame: Option<u64> = match nfslam_bus::runtime::ResumeFrom::from_env() {
        Some(r) => {
            skip_failed = r.skip_failed;
            let plan = nfslam_record::resume::plan(
                &r.recording,
                "detector",
                TopicId::Detections,
                bus.incarnation(),
                r.outputs,
            )?;
            heartbeat.set_resumed_outputs(plan.outputs);
            plan.last_frame
        }
        None => None,
    };
    // The publisher joins only now: a front-end waiting for detections stops its wall clock
    // while no detector publishes, so a restart's resume (reading the recording, slow under
    // load) never makes a frame go without its detections.
    let mut publisher = Publisher::<DetectionsTopic>::with_defaults(&bus, "detector")?;
    heartbeat.beat(ServiceState::Running, counters, "")?;
    loop {
        let stopping = shutdown.requested();
        while let Some((msg, header)) = frames.try_recv()? {
            if last_frame.is_some_and(|f| header.frame_id <= f) {
                continue; // done already (a restarted player's second copy, or resumed)
            }
            last_frame = Some(header.frame_id);
            if std::mem::take(&mut skip_failed) {
                tracing::warn!(
                    "frame {}: skipped, it made the previous incarnation fail",
                    header.frame_id
                );
                counters.dropped += 1;
                continue;
            }
            let t = prof.now();
            let root = msg.root();
            let (width, height) = (root.left().width(), root.left().height());
            let frame_id = header.frame_id;
            counters.processed += 1;
            let dets = match source.frame(frame_id)? {
                Some(d) => d,
                None if args.missing == Missing::Error => {
                    bail!(
                        "{}: no detection file for frame {frame_id}",
                        source.describe(frame_id)
                    )
                }
                None => {
                    if counters.dropped == 0 {
                        tracing::warn!(
                            "{} does not exist: publishing no detections for frame {frame_id} (later missing frames are only counted)",
                            source.describe(frame_id)
                        );
                    }
                    counters.dropped += 1;
                    Vec::new()
                }
            };
            check_size(&dets, width, height, &source.describe(frame_id))?;
            let t = prof.record("read_masks", frame_id, t);
            let inputs = [InputRef::new(TopicId::StereoFrame, header.seq)];
            let meta = MessageMeta {
                frame_id,
                stamp_ns: header.stamp_ns,
                inputs: &inputs,
            };
            publish(&mut publisher, &meta, &dets, width, height)?;
            prof.record("publish", frame_id, t);
            prof.frame_done();
            counters.published += 1;
        }
        heartbeat.tick(ServiceState::Running, counters)?;
        if stopping {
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
        "published detections of {} frames ({} without a detection file)",
        counters.published,
        counters.dropped
    );
    Ok(())
}
