//! The object pipeline in one process (`nfslam eval tables --in-process`): the front-end with
//! the sequence's instance masks as detections, the tracker with concurrent local mapping, the
//! object map and a shape worker fitting every job at once, its result applied in lockstep
//! order (the due results before the next frame, the rest at the end, as the mapper drains
//! at end of data). The same libraries as the service graph, without IPC: for figures of the
//! object pipeline without starting processes (`eval diagnose` traces every job through it).
//!
//! The estimates are what a recorder would have kept: the last update of every object (mesh
//! carried over from earlier updates), every keyframe with its final pose, every frame's pose.
//! `dsp` reads the sequence's velodyne scans inside each job's box (`nfslam_objects::lidar`).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context as _, bail};
use nfslam_mesh::Mesh;
use nfslam_objects::{FitConfig, ObjectMap, ObjectParams, ObjectState, ResultQueue};
use nfslam_shape::ShapeModel;
use nfslam_slam::sim_eval::{observation_from_features, read_observations, write_observations};
use nfslam_slam::{FrameObservation, Tracker, TrackerParams};
use nfslam_vision::detection::{Detection, read_mots_png};
use nfslam_vision::frontend::{Frontend, FrontendConfig};

use crate::estimates::{EstObject, Estimates};

/// The fit configuration of a name (`nf`, `nf-mask`, `dsp`, `dsp-stereo`).
pub fn fit_config(name: &str) -> anyhow::Result<FitConfig> {
    Ok(match name {
        "nf" => FitConfig::Nf,
        "nf-mask" => FitConfig::NfMask,
        "dsp-stereo" => FitConfig::DspStereo,
        "dsp" => FitConfig::Dsp,
        other => bail!("unknown configuration {other:?}"),
    })
}

/// The shape model of a configuration: NF-DeepSDF for `nf*`, the 64-d DeepSDF of the
/// DSP-SLAM baseline for `dsp*`.
fn model_for(name: &str) -> anyhow::Result<ShapeModel> {
    let path = if name.starts_with("dsp") {
        ShapeModel::default_deepsdf64_path()
    } else {
        ShapeModel::default_nf_path()
    };
    ShapeModel::load(&path).with_context(|| format!("loading the shape model {}", path.display()))
}

/// A shape worker with the model of configuration `name`.
pub fn worker_for(name: &str) -> anyhow::Result<nfslam_objects::worker::Worker> {
    Ok(nfslam_objects::worker::Worker::new(model_for(name)?))
}

/// A shape worker of configuration `name` over the sequence in `dir`: `dsp` fits read the
/// sequence's `velodyne/` scans inside each job's box ([`nfslam_objects::lidar`]), as DSP-SLAM
/// with lidar; the other configurations fit the job alone.
pub struct SequenceWorker {
    worker: nfslam_objects::worker::Worker,
    lidar: Option<nfslam_objects::lidar::LidarScans>,
}

impl std::fmt::Debug for SequenceWorker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SequenceWorker")
            .field("lidar", &self.lidar.is_some())
            .finish()
    }
}

impl SequenceWorker {
    /// The worker of `config` for the sequence in `dir`.
    pub fn new(dir: &Path, config: &str) -> anyhow::Result<Self> {
        let lidar = if config == "dsp" {
            let v = dir.join("velodyne");
            Some(
                nfslam_objects::lidar::LidarScans::open(&v)
                    .map_err(|e| anyhow::anyhow!("the dsp configuration's lidar: {e}"))?,
            )
        } else {
            None
        };
        Ok(SequenceWorker {
            worker: worker_for(config)?,
            lidar,
        })
    }

    /// Whether an object's first job is fitted from both headings
    /// (`nfslam_objects::worker::Worker::both_headings`, default true).
    pub fn set_both_headings(&mut self, on: bool) {
        self.worker.both_headings = on;
    }

    /// Fits one job (a `dsp` job whose scans cannot be read answers `InvalidInput` naming the
    /// file).
    pub fn run(&mut self, job: &nfslam_objects::ShapeJob) -> nfslam_objects::ShapeResult {
        match &mut self.lidar {
            None => self.worker.run(job),
            Some(l) => match l.job_points(job) {
                Ok(p) => self.worker.run_with_lidar(job, p),
                Err(e) => {
                    let mut r = self.worker.run_with_lidar(job, Vec::new());
                    r.status = nfslam_objects::FitStatus::InvalidInput;
                    r.reason = e;
                    r
                }
            },
        }
    }
}

/// Front-end observations and detections of a sequence (observations cached in the sequence
/// directory, `observations-masks.bin`: they do not depend on the configuration).
fn observations(
    dir: &Path,
) -> anyhow::Result<(
    nfslam_geometry::StereoCamera,
    Vec<FrameObservation>,
    Vec<Vec<Detection>>,
)> {
    let seq = nfslam_kitti::OdometrySequence::open(dir)
        .with_context(|| format!("opening {}", dir.display()))?;
    let dets: Vec<Vec<Detection>> = (0..seq.len)
        .map(|i| {
            let p = dir.join(format!("instance_0/{i:06}.png"));
            read_mots_png(&p).with_context(|| p.display().to_string())
        })
        .collect::<anyhow::Result<_>>()?;
    let cache = dir.join("observations-masks.bin");
    let mut obs = match read_observations(&cache) {
        Ok(o) if o.len() == seq.len => o,
        _ => {
            let mut fe = Frontend::new(FrontendConfig::default(), seq.camera)?;
            let mut out = Vec::with_capacity(seq.len);
            for (i, d) in dets.iter().enumerate() {
                let (l, r) = seq.load_stereo(i)?;
                let f = fe.process(i as u64, &l, &r, d)?;
                out.push(observation_from_features(
                    &f,
                    (seq.times[i] * 1e9).round() as u64,
                ));
            }
            write_observations(&cache, &out)?;
            out
        }
    };
    // Keypoint instances are 1 + the index into the frame's detections; a front-end that
    // tagged track ids instead is translated.
    for (o, d) in obs.iter_mut().zip(&dets) {
        for k in o.keypoints.iter_mut() {
            if k.instance as usize > d.len() {
                k.instance = d
                    .iter()
                    .position(|x| x.track_id == k.instance)
                    .map_or(0, |i| i as u32 + 1);
            }
        }
    }
    Ok((seq.camera, obs, dets))
}

/// Runs the object pipeline of configuration `config` over the sequence in `dir`.
pub fn run_in_process(dir: &Path, config: &str) -> anyhow::Result<Estimates> {
    Ok(run_in_process_traced(dir, config, true)?.0)
}

/// Every shape job of a run with the result the worker gave it, in issue order.
pub type JobTrace = Vec<(nfslam_objects::ShapeJob, nfslam_objects::ShapeResult)>;

/// [`run_in_process`], also returning every job and its result (what `nfslam eval diagnose`
/// re-fits with oracle inputs); `both_headings`: [`SequenceWorker::set_both_headings`].
pub fn run_in_process_traced(
    dir: &Path,
    config: &str,
    both_headings: bool,
) -> anyhow::Result<(Estimates, JobTrace)> {
    let fit = fit_config(config)?;
    let mut trace = JobTrace::new();
    let (camera, obs, dets) = observations(dir)?;
    let mut worker = SequenceWorker::new(dir, config)?;
    worker.set_both_headings(both_headings);
    let mut tracker = Tracker::new(TrackerParams::new(camera));
    let mut objects = ObjectMap::new(ObjectParams {
        config: fit,
        ..ObjectParams::default()
    });
    let mut queue = ResultQueue::new();
    let mut last: BTreeMap<u64, nfslam_objects::ObjectUpdate> = BTreeMap::new();
    let keep = |updates: Vec<nfslam_objects::ObjectUpdate>,
                last: &mut BTreeMap<u64, nfslam_objects::ObjectUpdate>| {
        for mut u in updates {
            if u.mesh_vertices.is_empty()
                && let Some(prev) = last.get(&u.object_id)
            {
                u.mesh_vertices = prev.mesh_vertices.clone();
                u.mesh_triangles = prev.mesh_triangles.clone();
            }
            last.insert(u.object_id, u);
        }
    };
    // Keyframes go to the object map once their local mapping is in (the mapper's call
    // order, `Tracker::take_mapped_keyframes`); the last step is the tracker's finish.
    let mut waiting: BTreeMap<u64, usize> = BTreeMap::new();
    for step in 0..=obs.len() {
        for r in queue.take_ready(true, &objects.due()) {
            objects.apply_result(&mut tracker.map, &r)?;
        }
        if let Some(o) = obs.get(step) {
            let r = tracker
                .track(o)
                .with_context(|| format!("{}: frame {step}", dir.display()))?;
            if let Some(kf) = r.keyframe {
                waiting.insert(kf, step);
            }
        } else {
            tracker.finish()?;
        }
        for kf in tracker.take_mapped_keyframes() {
            let Some(i) = waiting.remove(&kf) else {
                continue;
            };
            let rep = objects.on_keyframe(&mut tracker.map, &camera, kf, &dets[i])?;
            for job in &rep.jobs {
                let r = worker.run(job);
                trace.push((job.clone(), r.clone()));
                queue.push(r);
            }
        }
        keep(objects.take_updates(&tracker.map), &mut last);
    }
    for r in queue.take_ready(false, &[]) {
        objects.apply_result(&mut tracker.map, &r)?;
    }
    keep(objects.take_updates(&tracker.map), &mut last);
    let mut est = Estimates::default();
    for (id, k) in &tracker.map.keyframes {
        est.keyframes.insert(*id, (k.frame_id, k.t_cw.inverse()));
    }
    est.camera_poses = tracker.trajectory().into_iter().collect();
    for (id, u) in last {
        if u.state == ObjectState::Removed {
            est.removed += 1;
            continue;
        }
        est.objects.push(EstObject {
            id,
            class_id: u.class_id,
            pose: u.pose.isometry,
            scale: u.pose.scaling(),
            dimensions: [u.dimensions.x, u.dimensions.y, u.dimensions.z],
            mesh: Mesh {
                vertices: u
                    .mesh_vertices
                    .iter()
                    .map(|v| [v[0] as f64, v[1] as f64, v[2] as f64])
                    .collect(),
                normals: Vec::new(),
                triangles: u.mesh_triangles.clone(),
            },
            observations: u.observations.clone(),
            last_frame: obs.len().saturating_sub(1) as u64,
            updates: 1,
        });
    }
    Ok((est, trace))
}
