//! The mapper's state machine over its inputs: decoded FrameFeatures (and shape results) in,
//! the contents of CameraPose, KeyframeUpdate, MapUpdate, ShapeJob and ObjectUpdate out. No
//! IPC here (see `main.rs`), no clock: the same inputs in the same order give the same
//! outputs. The object pipeline is `nfslam_objects::ObjectMap`, driven per keyframe (after
//! tracking made it) with the frame's forwarded instances; results are applied between frames
//! ([`Mapper::apply_result`]), when `main.rs` decides (see `nfslam_objects::schedule`).

use std::collections::BTreeSet;

use nfslam_geometry::{Se3, StereoCamera};
use nfslam_msgs::{self as msgs, KeyframePose, MapPoint, Vec3};
use nfslam_slam::map::{KfId, Map, MapChanges, PointId};
use nfslam_slam::tracker::TrackError;
use nfslam_slam::{Tracker, TrackerParams, TrackingState};

use crate::convert::{Decoded, InputError};
use nfslam_objects::{
    Applied, JobKey, ObjectError, ObjectMap, ObjectParams, ObjectUpdate, ShapeJob, ShapeResult,
};

/// Errors after which the mapper cannot go on (the process exits non-zero and the launcher's
/// restart policy decides).
#[derive(Debug, thiserror::Error)]
pub enum FatalError {
    /// The message cannot be used at all (no calibration).
    #[error(transparent)]
    Input(#[from] InputError),
    /// The calibration changed during the run (the map is built for one camera).
    #[error(
        "frame {frame}: the calibration changed during the run (was {was:?}, now {now:?}); the map is built for one camera"
    )]
    CameraChanged {
        /// Frame id.
        frame: u64,
        /// Calibration of the first frame.
        was: StereoCamera,
        /// Calibration of this frame.
        now: StereoCamera,
    },
    /// Local mapping failed: the map is no longer consistent.
    #[error("frame {frame}: local mapping failed, the map is unusable: {source}")]
    Map {
        /// Frame id.
        frame: u64,
        /// The tracker's error.
        source: TrackError,
    },
}

/// Contents of one CameraPose.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseOut {
    /// `T_world_camera` when the frame was tracked.
    pub pose_wc: Option<Se3>,
    /// Tracking state after the frame.
    pub state: msgs::TrackingState,
    /// Whether the frame became a keyframe.
    pub is_keyframe: bool,
    /// Inliers of the final pose optimisation.
    pub tracked_points: u32,
}

/// Contents of one KeyframeUpdate (a new keyframe).
#[derive(Clone, Debug, PartialEq)]
pub struct KeyframeOut {
    /// Keyframe id.
    pub id: KfId,
    /// Frame it was made from.
    pub frame_id: u64,
    /// `T_world_camera` as tracked (local mapping, which runs beside tracking, moves it
    /// later: MapUpdate).
    pub pose_wc: Se3,
    /// Covisible keyframes when made (from its tracked and stereo points), most shared
    /// points first (ties by id).
    pub covisible: Vec<KfId>,
    /// Map points it observes, ascending.
    pub point_ids: Vec<PointId>,
}

/// Contents of one MapUpdate: what changed since the previous one.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MapOut {
    /// New keyframes and keyframes whose pose moved, ascending id.
    pub keyframes: Vec<KeyframePose>,
    /// New points and points that moved or changed observation count, ascending id.
    pub points: Vec<MapPoint>,
    /// Points removed from the map, ascending.
    pub removed_points: Vec<PointId>,
    /// Keyframes removed from the map (culled), ascending (MapUpdate v2 `removed_keyframes`).
    pub removed_keyframes: Vec<KfId>,
    /// Whether a loop closure moved the map.
    pub loop_closed: bool,
}

impl MapOut {
    /// Whether nothing changed.
    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
            && self.points.is_empty()
            && self.removed_points.is_empty()
            && self.removed_keyframes.is_empty()
            && !self.loop_closed
    }
}

/// Everything one frame produces, in publishing order: keyframe, map, pose.
#[derive(Clone, Debug)]
pub struct Outputs {
    /// Frame id (copied from the input header).
    pub frame_id: u64,
    /// Capture stamp (copied from the input header).
    pub stamp_ns: u64,
    /// A new keyframe.
    pub keyframe: Option<KeyframeOut>,
    /// Map changes.
    pub map: Option<MapOut>,
    /// Shape jobs issued at this frame's keyframe.
    pub jobs: Vec<ShapeJob>,
    /// Objects that changed with this frame (or with the results applied before it).
    pub objects: Vec<ObjectUpdate>,
    /// The frame's pose.
    pub pose: PoseOut,
    /// Why the frame was not tracked, when its features were unusable.
    pub frame_error: Option<String>,
}

/// Run statistics, for the log.
#[derive(Clone, Copy, Debug, Default)]
pub struct Stats {
    /// Frames processed.
    pub frames: u64,
    /// Frames tracked.
    pub tracked: u64,
    /// Frames lost.
    pub lost: u64,
    /// Frames rejected for bad features.
    pub frame_errors: u64,
    /// Keyframes created.
    pub keyframes: u64,
    /// Detector instances received with the frames (FrameFeatures v2 `instances`).
    pub instances: u64,
    /// Instances the object map found unusable (bad box or mask).
    pub invalid_instances: u64,
}

/// The ids the subscribers know, so that a removal is only announced for a point or
/// keyframe that was published (the tracker also reports ids created and removed between
/// two updates).
#[derive(Debug, Default)]
struct Published {
    keyframes: BTreeSet<KfId>,
    points: BTreeSet<PointId>,
}

/// The instance of a map point: that of the keypoint which created it (its first keyframe's
/// observation), else of its oldest remaining observation.
pub fn point_instance(map: &Map, id: PointId) -> u32 {
    let Some(mp) = map.points.get(&id) else {
        return 0;
    };
    let obs = mp
        .observations
        .get_key_value(&mp.first_kf)
        .or_else(|| mp.observations.iter().next());
    obs.and_then(|(kf, &i)| map.keyframes.get(kf).map(|k| k.keypoints[i].instance))
        .unwrap_or(0)
}

impl Published {
    /// The MapUpdate contents for the tracker's changes (and records what was published).
    fn update(&mut self, map: &Map, c: &MapChanges) -> MapOut {
        let mut out = MapOut {
            loop_closed: c.loop_closed,
            ..MapOut::default()
        };
        for id in &c.keyframes {
            if let Some(kf) = map.keyframes.get(id) {
                self.keyframes.insert(*id);
                let pose = msgs::pose_from_se3(&kf.pose_wc());
                out.keyframes
                    .push(KeyframePose::new(*id, kf.frame_id, &pose));
            }
        }
        for id in &c.points {
            if let Some(mp) = map.points.get(id) {
                self.points.insert(*id);
                out.points.push(MapPoint::new(
                    *id,
                    &Vec3::new(mp.pos.x, mp.pos.y, mp.pos.z),
                    point_instance(map, *id),
                    mp.observations.len() as u32,
                ));
            }
        }
        out.removed_points = c
            .removed_points
            .iter()
            .filter(|p| !map.points.contains_key(p) && self.points.remove(p))
            .copied()
            .collect();
        out.removed_keyframes = c
            .removed_keyframes
            .iter()
            .filter(|k| !map.keyframes.contains_key(k) && self.keyframes.remove(k))
            .copied()
            .collect();
        out
    }
}

/// The mapper: a tracker created from the first frame's calibration, plus what was published.
#[derive(Default)]
pub struct Mapper {
    tracker: Option<Tracker>,
    /// The object map (None: no shape workers, no object pipeline).
    objects: Option<ObjectMap>,
    /// Instances of the keyframes whose local mapping is not in yet (the object map takes a
    /// keyframe once it is: `Tracker::take_mapped_keyframes`).
    kf_instances: std::collections::BTreeMap<KfId, Vec<nfslam_vision::Detection>>,
    published: Published,
    stats: Stats,
}

impl std::fmt::Debug for Mapper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mapper")
            .field("stats", &self.stats)
            .finish()
    }
}

fn state_msg(s: TrackingState) -> msgs::TrackingState {
    match s {
        TrackingState::NotInitialized => msgs::TrackingState::NotInitialized,
        TrackingState::Ok => msgs::TrackingState::Ok,
        TrackingState::Lost => msgs::TrackingState::Lost,
    }
}

impl Mapper {
    /// A mapper before its first frame, without object pipeline.
    #[cfg(test)]
    pub fn new() -> Self {
        Self::default()
    }

    /// A mapper with the object pipeline (`None`: without).
    pub fn with_objects(params: Option<ObjectParams>) -> Self {
        Self {
            objects: params.map(ObjectMap::new),
            ..Self::default()
        }
    }

    /// The object map, when the pipeline runs.
    pub fn objects(&self) -> Option<&ObjectMap> {
        self.objects.as_ref()
    }

    /// Outstanding jobs that are due before the next frame (empty without objects).
    pub fn due(&self) -> Vec<JobKey> {
        self.objects.as_ref().map_or_else(Vec::new, |o| o.due())
    }

    /// Applies a shape result between frames (see `nfslam_objects::ObjectMap::apply_result`).
    pub fn apply_result(&mut self, r: &ShapeResult) -> Result<Applied, ObjectError> {
        match (self.objects.as_mut(), self.tracker.as_mut()) {
            (Some(o), Some(t)) => o.apply_result(&mut t.map, r),
            _ => Err(ObjectError::Stale(
                nfslam_objects::StaleResult::NotOutstanding {
                    object: r.object_id,
                    revision: r.revision,
                },
            )),
        }
    }

    /// Statistics so far.
    pub fn stats(&self) -> Stats {
        self.stats
    }

    /// The tracker, once the first frame arrived.
    pub fn tracker(&self) -> Option<&Tracker> {
        self.tracker.as_ref()
    }

    /// Processes one frame.
    pub fn process(&mut self, input: Decoded) -> Result<Outputs, FatalError> {
        let frame = input.frame_id;
        if let Some(t) = &self.tracker
            && t.params.camera != input.camera
        {
            return Err(FatalError::CameraChanged {
                frame,
                was: t.params.camera,
                now: input.camera,
            });
        }
        let tracker = self
            .tracker
            .get_or_insert_with(|| Tracker::new(TrackerParams::new(input.camera)));
        self.stats.frames += 1;
        self.stats.instances += input.instances.len() as u64;
        let mut out = Outputs {
            frame_id: frame,
            stamp_ns: input.stamp_ns,
            keyframe: None,
            map: None,
            jobs: Vec::new(),
            objects: Vec::new(),
            pose: PoseOut {
                pose_wc: None,
                state: msgs::TrackingState::Lost,
                is_keyframe: false,
                tracked_points: 0,
            },
            frame_error: None,
        };
        let not_tracked = |t: &Tracker| match t.state() {
            TrackingState::NotInitialized => msgs::TrackingState::NotInitialized,
            _ => msgs::TrackingState::Lost,
        };
        let obs = match input.observation {
            Ok(o) => o,
            Err(e) => {
                self.stats.frame_errors += 1;
                out.pose.state = not_tracked(tracker);
                out.frame_error = Some(e.to_string());
                return Ok(out);
            }
        };
        let result = match tracker.track(&obs) {
            Ok(r) => r,
            // Bad values in this frame's features: rejected before the tracker changed.
            Err(e @ (TrackError::NonFinite { .. } | TrackError::Octave { .. })) => {
                self.stats.frame_errors += 1;
                out.pose.state = not_tracked(tracker);
                out.frame_error = Some(e.to_string());
                return Ok(out);
            }
            // Local BA or loop closing failed half-way: the map is no longer consistent.
            Err(e) => return Err(FatalError::Map { frame, source: e }),
        };
        out.pose = PoseOut {
            pose_wc: result.pose_wc,
            state: state_msg(result.state),
            is_keyframe: result.keyframe.is_some(),
            tracked_points: result.inliers as u32,
        };
        match result.state {
            TrackingState::Ok => self.stats.tracked += 1,
            TrackingState::Lost => self.stats.lost += 1,
            TrackingState::NotInitialized => {}
        }
        if let (Some(_), Some(kf)) = (self.objects.as_ref(), result.keyframe) {
            self.kf_instances.insert(kf, input.instances.clone());
        }
        let mapped = tracker.take_mapped_keyframes();
        for kf in mapped {
            let (Some(objects), Some(instances)) =
                (self.objects.as_mut(), self.kf_instances.remove(&kf))
            else {
                continue;
            };
            match objects.on_keyframe(&mut tracker.map, &input.camera, kf, &instances) {
                Ok(rep) => {
                    for (i, why) in &rep.invalid {
                        tracing::warn!("frame {frame}: instance {i} not used: {why}");
                    }
                    self.stats.invalid_instances += rep.invalid.len() as u64;
                    out.jobs.extend(rep.jobs);
                }
                // A keyframe culled before its local mapping was in: the object map skips it
                // (the map itself is untouched).
                Err(e) => tracing::warn!("frame {frame}: object map: {e}"),
            }
        }
        if let Some(objects) = self.objects.as_mut() {
            out.objects = objects.take_updates(&tracker.map);
        }
        let map_changes = tracker.take_changes();
        let map = &tracker.map;
        if let Some(kf_id) = result.keyframe {
            self.stats.keyframes += 1;
            if let Some(kf) = map.keyframes.get(&kf_id) {
                let mut point_ids: Vec<PointId> = kf
                    .points
                    .iter()
                    .flatten()
                    .filter(|p| map.points.contains_key(p))
                    .copied()
                    .collect();
                point_ids.sort_unstable();
                point_ids.dedup();
                out.keyframe = Some(KeyframeOut {
                    id: kf_id,
                    frame_id: kf.frame_id,
                    pose_wc: kf.pose_wc(),
                    covisible: kf.best_covisibles(usize::MAX),
                    point_ids,
                });
            }
        }
        let changes = self.published.update(map, &map_changes);
        if !changes.removed_keyframes.is_empty() {
            tracing::debug!(
                "frame {frame}: keyframes culled {:?}",
                changes.removed_keyframes
            );
        }
        if !changes.is_empty() {
            out.map = Some(changes);
        }
        Ok(out)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nfslam_slam::synthetic::{ObservationNoise, observe, street_world};
    use std::collections::BTreeMap;

    /// A straight drive, 1 m per frame.
    pub(crate) fn drive(n: usize) -> Vec<Se3> {
        (0..n)
            .map(|i| Se3::translation(0.0, 0.0, i as f64))
            .collect()
    }

    pub(crate) fn inputs(n: usize) -> Vec<Decoded> {
        let cam = StereoCamera::kitti_00();
        let gt = drive(n);
        let world = street_world(&gt, 80, 3);
        let noise = ObservationNoise::default();
        gt.iter()
            .enumerate()
            .map(|(i, p)| {
                let obs = observe(&world, &cam, p, i as u64, &noise, 2);
                Decoded {
                    frame_id: i as u64,
                    stamp_ns: i as u64 * 100_000_000,
                    camera: cam,
                    instances: Vec::new(),
                    observation: Ok(obs),
                }
            })
            .collect()
    }

    /// The subscribers' view of the map, rebuilt from MapUpdates only.
    #[derive(Default)]
    struct View {
        keyframes: BTreeMap<KfId, [f64; 3]>,
        points: BTreeMap<PointId, ([f64; 3], u32, u32)>,
    }

    impl View {
        fn apply(&mut self, m: &MapOut) {
            for k in &m.keyframes {
                let p = k.pose();
                self.keyframes.insert(k.id(), [p.tx(), p.ty(), p.tz()]);
            }
            for p in &m.points {
                let q = p.position();
                self.points.insert(
                    p.id(),
                    ([q.x(), q.y(), q.z()], p.instance(), p.observations()),
                );
            }
            for r in &m.removed_points {
                assert!(self.points.remove(r).is_some(), "removed unknown point {r}");
            }
            for r in &m.removed_keyframes {
                assert!(
                    self.keyframes.remove(r).is_some(),
                    "removed unknown keyframe {r}"
                );
            }
        }
    }

    #[test]
    fn map_updates_rebuild_the_map_exactly_and_poses_follow_the_drive() {
        let n = 30;
        let gt = drive(n);
        let mut mapper = Mapper::new();
        let mut view = View::default();
        let mut keyframes = 0;
        for (i, input) in inputs(n).into_iter().enumerate() {
            let out = mapper.process(input).unwrap();
            assert_eq!(out.frame_id, i as u64);
            assert_eq!(out.pose.state, msgs::TrackingState::Ok, "frame {i}");
            let p = out.pose.pose_wc.expect("tracked");
            let err = (p.translation.vector - gt[i].translation.vector).norm();
            assert!(err < 0.1, "frame {i}: position error {err} m");
            assert_eq!(out.pose.is_keyframe, out.keyframe.is_some());
            if let Some(kf) = &out.keyframe {
                keyframes += 1;
                assert_eq!(kf.frame_id, i as u64);
                assert!(out.map.is_some(), "a keyframe changes the map");
                assert!(!kf.point_ids.is_empty());
                assert!(kf.point_ids.windows(2).all(|w| w[0] < w[1]));
            }
            if let Some(m) = &out.map {
                assert!(m.keyframes.windows(2).all(|w| w[0].id() < w[1].id()));
                assert!(m.points.windows(2).all(|w| w[0].id() < w[1].id()));
                view.apply(m);
            }
            // The subscribers' view equals the tracker's map after every frame.
            let map = &mapper.tracker().unwrap().map;
            assert_eq!(
                view.points.keys().collect::<Vec<_>>(),
                map.points.keys().collect::<Vec<_>>(),
                "frame {i}"
            );
            for (id, mp) in &map.points {
                assert_eq!(
                    view.points[id].0,
                    [mp.pos.x, mp.pos.y, mp.pos.z],
                    "point {id}"
                );
            }
            if let Some(m) = &out.map {
                for p in &m.points {
                    assert_eq!(p.instance(), point_instance(map, p.id()));
                    assert_eq!(
                        p.observations() as usize,
                        map.points[&p.id()].observations.len()
                    );
                }
            }
            assert_eq!(
                view.keyframes.keys().collect::<Vec<_>>(),
                map.keyframes.keys().collect::<Vec<_>>()
            );
            for (id, kf) in &map.keyframes {
                let c = kf.center();
                assert_eq!(view.keyframes[id], [c.x, c.y, c.z]);
            }
        }
        assert!(keyframes >= 2, "only {keyframes} keyframes in {n} m");
        let s = mapper.stats();
        assert_eq!(
            (s.frames, s.tracked, s.lost, s.frame_errors),
            (30, 30, 0, 0)
        );
    }

    #[test]
    fn bad_frames_are_counted_and_reported_not_fatal() {
        let mut mapper = Mapper::new();
        let mut frames = inputs(4);
        // Frame 1: NaN keypoint; frame 2: unusable descriptors.
        frames[1].observation.as_mut().unwrap().keypoints[3].x = f32::NAN;
        frames[2].observation = Err(InputError::Descriptors {
            frame: 2,
            keypoints: 1,
            descriptor_bytes: 3,
        });
        let outs: Vec<Outputs> = frames
            .into_iter()
            .map(|f| mapper.process(f).unwrap())
            .collect();
        assert_eq!(outs[0].pose.state, msgs::TrackingState::Ok);
        for o in &outs[1..3] {
            assert_eq!(o.pose.state, msgs::TrackingState::Lost);
            assert!(o.pose.pose_wc.is_none() && o.keyframe.is_none() && o.map.is_none());
        }
        let e1 = outs[1].frame_error.as_deref().unwrap();
        assert!(
            e1.contains("frame 1") && e1.contains("non-finite x"),
            "{e1}"
        );
        assert!(
            outs[2]
                .frame_error
                .as_deref()
                .unwrap()
                .contains("descriptor")
        );
        // Tracking resumes on the next good frame.
        assert_eq!(outs[3].pose.state, msgs::TrackingState::Ok);
        assert_eq!(mapper.stats().frame_errors, 2);
    }

    #[test]
    fn a_calibration_change_is_fatal() {
        let mut mapper = Mapper::new();
        let mut frames = inputs(2);
        frames[1].camera.fx += 1.0;
        let mut it = frames.into_iter();
        mapper.process(it.next().unwrap()).unwrap();
        let e = mapper.process(it.next().unwrap()).unwrap_err();
        assert!(
            matches!(e, FatalError::CameraChanged { frame: 1, .. }),
            "{e}"
        );
    }
}
