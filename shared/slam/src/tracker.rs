//! Stereo tracking and local mapping, after ORB-SLAM2's `Tracking` and `LocalMapping`.
//!
//! Per frame: initialisation from the first frame with enough stereo points; constant-velocity
//! prediction with search by projection from the last frame (radius doubled on failure);
//! fallback to descriptor matching against the reference keyframe; pose-only optimisation;
//! local-map tracking; keyframe decision. A new keyframe gets its stereo points and
//! covisibility edges at once; then local mapping runs: point association, recent-point
//! culling ([`crate::fusion::cull_recent_points`]), new points from two-view triangulation
//! with the covisible keyframes ([`crate::triangulate`]), fusion of duplicates with the first-
//! and second-order neighbours ([`crate::fusion`]), local BA (Schur, fixed outer keyframes)
//! and keyframe culling, followed by loop closing ([`crate::loop_closing`]).
//!
//! **Concurrent and deterministic.** With [`TrackerParams::mapping_delay`] = D > 0, local
//! mapping and loop closing of the keyframe made at frame f run on a thread, on a snapshot of
//! the map ([`Map::snapshot`]: entries are shared and copied on write), while the tracker
//! goes on tracking against the map as it was at f. The result replaces the tracker's map
//! before frame f + D is tracked (the tracker waits for the thread if it is not done), never
//! earlier or later, so every output depends on the inputs only, never on timing. While a
//! job is pending no keyframe is made (ORB-SLAM2's "local mapping idle" condition), and a
//! frame that needs relocalisation first takes the result (relocalisation searches the whole
//! keyframe database, which the job owns). The point counters tracking raises (`visible`,
//! `found`) are logged and applied when the next keyframe is made, so that local mapping
//! reads them as in the synchronous schedule. After taking a result the last frame's pose is
//! re-anchored on its reference keyframe (ORB-SLAM2's `UpdateLastFrame`), so local BA and
//! loop corrections reach the motion model. D = 0 runs everything inside [`Tracker::track`].
//!
//! The trajectory ([`Tracker::trajectory`]) stores every frame relative to its reference
//! keyframe, so local BA and loop corrections reach all past frames.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::thread::JoinHandle;

use nfslam_geometry::{CHI2_MONO_95, CHI2_STEREO_95, Se3, StereoCamera, StereoObservation};

use nfslam_geometry::lie::renormalize;

use crate::ba::bundle_adjust;
use crate::frame::{FrameObservation, Keypoint, ScalePyramid};
use crate::fusion::{FusionParams, cull_recent_points, search_in_neighbours};
use crate::graph::mono::MonoFactor;
use crate::graph::solver::{Graph, SolveError};
use crate::graph::stereo::StereoFactor;
use crate::graph::{Factor, Robust, Values};
use crate::map::{KeyFrame, KfId, Map, MapChanges, PointId};
use crate::matcher::{Frame, ProjectionQuery, search_by_descriptor, search_by_projection};
use crate::object_nodes::{ObjectBlock, add_object_factors, apply_object_block};
use crate::pose_opt::{PoseObservation, optimize_pose};
use crate::triangulate::{TriangulationParams, create_new_points};
use crate::vocab::{BowVector, KeyframeDatabase, Vocabulary};

/// Tracker settings (ORB-SLAM2 KITTI defaults).
#[derive(Clone, Copy, Debug)]
pub struct TrackerParams {
    /// Stereo camera.
    pub camera: StereoCamera,
    /// Close/far depth threshold in metres (ORB-SLAM2: 35 baselines).
    pub th_depth: f64,
    /// Stereo points needed to initialise.
    pub min_init_points: usize,
    /// Largest number of frames between keyframes (ORB-SLAM2: fps).
    pub max_frames: u64,
    /// Local keyframes used by local BA (best covisible of the new keyframe, plus itself).
    pub local_ba_keyframes: usize,
    /// Local keyframes used by local-map tracking.
    pub local_map_keyframes: usize,
    /// Inliers needed for local-map tracking to succeed.
    pub min_local_map_inliers: usize,
    /// New stereo points per keyframe beyond the close ones (ORB-SLAM2: 100, counting the
    /// keyframe's already tracked points too). 1000: scenes with few close points need the far
    /// ones (highway sim, no loop closing, ATE / length error: 100 gives 2.48 % / -6.0 %, 300
    /// 0.86 % / -2.5 %, 1000 0.49 % / -1.7 %, all 0.52 % / -1.8 %), while street scenes drift
    /// less with 100 (rendered loop without loop closing 0.051 m instead of 0.156 m, with it
    /// 0.078 m instead of 0.087 m; kitti-06 0.031 m instead of 0.053 m). A rule adapting to
    /// the close points (ORB-SLAM2 counts tracked points in the 100) is open. Figures above with
    /// ORB-SLAM2's centre-pixel SAD; with the zero-mean SAD (24 December) the highway gives ATE
    /// / length 0.96 % / -3.1 % (100), 0.72 % / -2.5 % (300), 0.23 % / -0.72 % (1000).
    pub min_new_points: usize,
    /// Whether loop closing runs after each keyframe.
    pub loop_closing: bool,
    /// Two-view triangulation of new points in local mapping (`None`: stereo points only).
    pub triangulation: Option<TriangulationParams>,
    /// Fusion of duplicate points with neighbouring keyframes in local mapping (`None`: off).
    pub fusion: Option<FusionParams>,
    /// LM iterations of the global BA after a loop closure (robust phase, after outlier
    /// removal).
    pub global_ba_iterations: (usize, usize),
    /// Frames after which the local mapping (and loop closing) of a new keyframe is applied:
    /// it runs on a thread meanwhile, and the tracker waits for it before tracking that
    /// frame if it is not done. 0: synchronous, inside the keyframe's own `track` call.
    pub mapping_delay: u64,
}

/// Counters of a tracker run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct TrackerStats {
    /// Loops closed.
    pub loops_closed: usize,
    /// Verified loops rejected because their correction is larger than the odometry can
    /// have drifted ([`crate::loop_closing::plausible_correction`]).
    pub loops_rejected: usize,
    /// Successful relocalisations.
    pub relocalisations: usize,
    /// Frames lost.
    pub lost_frames: usize,
    /// Points created by two-view triangulation.
    pub triangulated_points: usize,
    /// Duplicate points merged by fusion.
    pub fused_points: usize,
    /// Observations added to existing points by fusion.
    pub fusion_observations: usize,
}

impl TrackerParams {
    /// Defaults for a camera.
    pub fn new(camera: StereoCamera) -> Self {
        Self {
            camera,
            th_depth: 35.0 * camera.baseline,
            min_init_points: 500,
            max_frames: 10,
            local_ba_keyframes: 10,
            local_map_keyframes: 20,
            min_local_map_inliers: 30,
            min_new_points: 1000,
            loop_closing: true,
            triangulation: Some(TriangulationParams::default()),
            fusion: Some(FusionParams::default()),
            global_ba_iterations: (10, 20),
            mapping_delay: 3,
        }
    }
}

/// Tracking state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum TrackingState {
    /// Waiting for a frame with enough stereo points.
    NotInitialized,
    /// Tracking.
    Ok,
    /// Tracking failed for this frame.
    Lost,
}

/// What tracking one frame produced.
#[derive(Clone, Debug)]
pub struct FrameResult {
    /// Frame id.
    pub frame_id: u64,
    /// State after this frame.
    pub state: TrackingState,
    /// Estimated `T_world_camera` when tracked.
    pub pose_wc: Option<Se3>,
    /// Inliers after local-map tracking.
    pub inliers: usize,
    /// Keyframe created from this frame.
    pub keyframe: Option<KfId>,
}

/// Errors of tracking.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    /// A keypoint holds a non-finite value.
    #[error("frame {frame}: keypoint {index} has a non-finite {field}")]
    NonFinite {
        /// Frame id.
        frame: u64,
        /// Keypoint index.
        index: usize,
        /// Field name.
        field: &'static str,
    },
    /// A keypoint's octave is outside the 8-level pyramid.
    #[error("frame {frame}: keypoint {index} has octave {octave} (pyramid has 8 levels)")]
    Octave {
        /// Frame id.
        frame: u64,
        /// Keypoint index.
        index: usize,
        /// The octave.
        octave: u8,
    },
    /// Bundle adjustment failed.
    #[error("bundle adjustment: {0}")]
    Ba(#[from] SolveError),
    /// The essential-graph optimisation of a loop closure failed.
    #[error("loop closing: {0}")]
    PoseGraph(crate::pose_graph::PoseGraphError),
    /// The local-mapping thread panicked (a bug; the map is unusable).
    #[error("local mapping of keyframe {keyframe} panicked: {message}")]
    MappingPanicked {
        /// The keyframe being mapped.
        keyframe: KfId,
        /// The panic message.
        message: String,
    },
}

/// Local mapping (and loop closing) of one keyframe running on its thread.
struct PendingMapping {
    /// The keyframe.
    keyframe: KfId,
    /// The result is applied before the tracker's frame number `apply_at` is tracked.
    apply_at: u64,
    /// The thread: a mapping tracker owning the changed snapshot and the database.
    handle: JoinHandle<Result<Box<Tracker>, TrackError>>,
}

/// The tracker and its map.
pub struct Tracker {
    /// Settings.
    pub params: TrackerParams,
    /// The map.
    pub map: Map,
    /// Scale pyramid.
    pub pyramid: ScalePyramid,
    state: TrackingState,
    last: Option<Frame>,
    velocity: Option<Se3>,
    pub(crate) reference_kf: KfId,
    last_kf_frame: u64,
    recent_points: Vec<PointId>,
    frames: u64,
    /// Tracked frames: frame id, reference keyframe and `T_c_ref`.
    history: Vec<(u64, KfId, Se3)>,
    pub(crate) stats: TrackerStats,
    pub(crate) vocabulary: Arc<Vocabulary>,
    pub(crate) database: KeyframeDatabase,
    /// Bag-of-words vector and direct-index nodes of each keyframe.
    pub(crate) bow: BTreeMap<KfId, (BowVector, Vec<u32>)>,
    /// Loop candidate groups of the previous keyframe and their consistency.
    pub(crate) consistent_groups: Vec<(BTreeSet<KfId>, u32)>,
    /// The keyframe of the last closed loop.
    pub(crate) last_loop_kf: Option<KfId>,
    /// The keyframe being mapped on its thread.
    pending: Option<PendingMapping>,
    /// Point counters raised by tracking since the last keyframe: (point, found); `false`
    /// counts a `visible`, `true` a `found`.
    counter_log: Vec<(PointId, bool)>,
    /// Keyframes whose local mapping reached the map since [`Tracker::take_mapped_keyframes`].
    mapped: Vec<KfId>,
}

fn check_input(obs: &FrameObservation) -> Result<(), TrackError> {
    for (i, k) in obs.keypoints.iter().enumerate() {
        for (v, field) in [
            (k.x, "x"),
            (k.y, "y"),
            (k.angle, "angle"),
            (k.u_right, "u_right"),
            (k.depth, "depth"),
        ] {
            if !v.is_finite() {
                return Err(TrackError::NonFinite {
                    frame: obs.frame_id,
                    index: i,
                    field,
                });
            }
        }
        if k.octave as usize >= ScalePyramid::LEVELS {
            return Err(TrackError::Octave {
                frame: obs.frame_id,
                index: i,
                octave: k.octave,
            });
        }
    }
    Ok(())
}

fn stereo_obs(k: &Keypoint) -> StereoObservation {
    StereoObservation {
        u_left: k.x as f64,
        v: k.y as f64,
        u_right: if k.has_depth() {
            k.u_right as f64
        } else {
            -1.0
        },
    }
}

impl Tracker {
    /// A tracker with an empty map.
    pub fn new(params: TrackerParams) -> Self {
        Self {
            params,
            map: Map::default(),
            pyramid: ScalePyramid::default(),
            state: TrackingState::NotInitialized,
            last: None,
            velocity: None,
            reference_kf: 0,
            last_kf_frame: 0,
            recent_points: Vec::new(),
            frames: 0,
            history: Vec::new(),
            stats: TrackerStats::default(),
            vocabulary: Arc::new(Vocabulary::default_vocabulary()),
            database: KeyframeDatabase::default(),
            bow: BTreeMap::new(),
            consistent_groups: Vec::new(),
            last_loop_kf: None,
            pending: None,
            counter_log: Vec::new(),
            mapped: Vec::new(),
        }
    }

    /// Applies the pending local mapping (waiting for its thread) and the logged point
    /// counters. Call it after the last frame: until then the last keyframe's local mapping
    /// may still be running, and [`Tracker::trajectory`] and the map miss it.
    pub fn finish(&mut self) -> Result<(), TrackError> {
        self.take_mapping()?;
        self.apply_counters();
        Ok(())
    }

    /// The keyframes whose local mapping (and loop closing) has reached the map since the last
    /// call, in creation order: with `mapping_delay` D, a keyframe made at frame f is returned
    /// by the call after the frame that took its result (f + D, earlier before a
    /// relocalisation, or [`Tracker::finish`]); with D = 0 right after its own frame. The
    /// first keyframe (nothing to map) is returned after its frame. This is when the object
    /// map processes a keyframe (`nfslam_objects::ObjectMap::on_keyframe`): its local BA and
    /// triangulated points are in.
    pub fn take_mapped_keyframes(&mut self) -> Vec<KfId> {
        std::mem::take(&mut self.mapped)
    }

    /// Whether a keyframe's local mapping is still to be applied.
    pub fn mapping_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Applies the logged `visible`/`found` counters to the points that still exist.
    fn apply_counters(&mut self) {
        for (p, found) in std::mem::take(&mut self.counter_log) {
            if let Some(mp) = self.map.point_mut(p) {
                if found {
                    mp.found += 1;
                } else {
                    mp.visible += 1;
                }
            }
        }
    }

    /// A tracker for the mapping thread: a snapshot of the map, the database and the
    /// local-mapping state (moved out of `self` until the result is taken back).
    fn mapping_job(&mut self) -> Tracker {
        Tracker {
            params: self.params,
            map: self.map.snapshot(),
            pyramid: self.pyramid,
            state: self.state,
            last: None,
            velocity: None,
            reference_kf: self.reference_kf,
            last_kf_frame: self.last_kf_frame,
            recent_points: std::mem::take(&mut self.recent_points),
            frames: self.frames,
            history: Vec::new(),
            stats: TrackerStats::default(),
            vocabulary: Arc::clone(&self.vocabulary),
            database: std::mem::take(&mut self.database),
            bow: std::mem::take(&mut self.bow),
            consistent_groups: std::mem::take(&mut self.consistent_groups),
            last_loop_kf: self.last_loop_kf,
            pending: None,
            counter_log: Vec::new(),
            mapped: Vec::new(),
        }
    }

    /// Local mapping and loop closing of a new keyframe, on the tracker's own state.
    fn map_keyframe(&mut self, kf: KfId) -> Result<(), TrackError> {
        self.local_mapping(kf)?;
        if self.params.loop_closing {
            self.close_loops(kf)?;
        }
        Ok(())
    }

    /// Waits for the pending local mapping, if any, and takes its result: the changed map,
    /// the database and the counters. The last frame drops points that were erased and is
    /// re-anchored on its reference keyframe.
    fn take_mapping(&mut self) -> Result<(), TrackError> {
        let Some(p) = self.pending.take() else {
            return Ok(());
        };
        let done = match p.handle.join() {
            Ok(r) => r?,
            Err(panic) => {
                let message = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                return Err(TrackError::MappingPanicked {
                    keyframe: p.keyframe,
                    message,
                });
            }
        };
        let done = *done;
        self.map.replace_with(done.map);
        self.mapped.push(p.keyframe);
        self.recent_points = done.recent_points;
        self.database = done.database;
        self.bow = done.bow;
        self.consistent_groups = done.consistent_groups;
        self.last_loop_kf = done.last_loop_kf;
        self.stats.loops_closed += done.stats.loops_closed;
        self.stats.loops_rejected += done.stats.loops_rejected;
        self.stats.triangulated_points += done.stats.triangulated_points;
        self.stats.fused_points += done.stats.fused_points;
        self.stats.fusion_observations += done.stats.fusion_observations;
        if !self.map.keyframes.contains_key(&self.reference_kf) {
            self.reference_kf = p.keyframe;
        }
        // The last frame: drop erased points; its pose follows its reference keyframe.
        if let Some(last) = self.last.as_mut() {
            for q in last.points.iter_mut() {
                if q.is_some_and(|id| !self.map.points.contains_key(&id)) {
                    *q = None;
                }
            }
            if let Some(&(_, r, t_cr)) = self.history.last()
                && let Some(t_rw) = self.map.keyframe_pose_any(r)
            {
                last.t_cw = renormalize(&(t_cr * t_rw));
            }
        }
        Ok(())
    }

    /// Camera trajectory of every tracked frame, `(frame id, T_world_camera)`, with the
    /// current keyframe poses (after local BA and loop correction): each frame is stored
    /// relative to its reference keyframe, as ORB-SLAM2 writes its trajectory.
    pub fn trajectory(&self) -> Vec<(u64, Se3)> {
        self.history
            .iter()
            .filter_map(|(f, kf, t_cr)| {
                let t_rw = self.map.keyframe_pose_any(*kf)?;
                Some((*f, (t_cr * t_rw).inverse()))
            })
            .collect()
    }

    fn record(&mut self, frame_id: u64, t_cw: &Se3) {
        if let Some(t_rw) = self.map.keyframe_pose_any(self.reference_kf) {
            self.history
                .push((frame_id, self.reference_kf, t_cw * t_rw.inverse()));
        }
    }

    /// What changed in the map since the last call (new or moved keyframes and points,
    /// removals, loop closures), sorted by id.
    pub fn take_changes(&mut self) -> MapChanges {
        self.map.take_changes()
    }

    /// Counters (loops closed, relocalisations, lost frames).
    pub fn stats(&self) -> TrackerStats {
        self.stats
    }

    /// Current state.
    pub fn state(&self) -> TrackingState {
        self.state
    }

    /// Tracks one frame.
    pub fn track(&mut self, obs: &FrameObservation) -> Result<FrameResult, TrackError> {
        check_input(obs)?;
        self.frames += 1;
        if self
            .pending
            .as_ref()
            .is_some_and(|p| self.frames >= p.apply_at)
        {
            self.take_mapping()?;
        }
        let cam = self.params.camera;
        if self.state == TrackingState::NotInitialized {
            let n = obs.keypoints.iter().filter(|k| k.has_depth()).count();
            if n < self.params.min_init_points {
                return Ok(FrameResult {
                    frame_id: obs.frame_id,
                    state: self.state,
                    pose_wc: None,
                    inliers: 0,
                    keyframe: None,
                });
            }
            let frame = Frame::new(&cam, obs.keypoints.clone(), Se3::identity());
            let kf = self.insert_keyframe(&frame, obs, true);
            self.add_to_database(kf);
            // Nothing to map for the first keyframe.
            self.mapped.push(kf);
            // The keyframe's points become the last frame's associations.
            let mut f = frame;
            f.points = self.map.keyframes[&kf].points.clone();
            self.last = Some(f);
            self.state = TrackingState::Ok;
            self.reference_kf = kf;
            self.last_kf_frame = obs.frame_id;
            self.record(obs.frame_id, &Se3::identity());
            return Ok(FrameResult {
                frame_id: obs.frame_id,
                state: self.state,
                pose_wc: Some(Se3::identity()),
                inliers: n,
                keyframe: Some(kf),
            });
        }
        let last = self
            .last
            .take()
            .expect("initialised tracker has a last frame");
        let mut frame = Frame::new(&cam, obs.keypoints.clone(), last.t_cw);
        let mut ok = false;
        if let Some(v) = self.velocity {
            ok = self.track_motion_model(&mut frame, &last, v);
        }
        if !ok {
            frame.t_cw = last.t_cw;
            frame.points.iter_mut().for_each(|p| *p = None);
            ok = self.track_reference_keyframe(&mut frame);
        }
        if !ok {
            // Relocalisation searches the whole database, which a pending job owns.
            self.take_mapping()?;
            frame.t_cw = last.t_cw;
            frame.points.iter_mut().for_each(|p| *p = None);
            ok = self.relocalise(&mut frame);
        }
        let mut inliers = 0;
        if ok {
            inliers = self.track_local_map(&mut frame);
            ok = inliers >= self.params.min_local_map_inliers;
        }
        let mut keyframe = None;
        if ok {
            self.state = TrackingState::Ok;
            self.velocity = Some(renormalize(&(frame.t_cw * last.t_cw.inverse())));
            // Outliers leave the frame before it becomes the last frame.
            for i in 0..frame.points.len() {
                if frame.outlier[i] {
                    frame.points[i] = None;
                    frame.outlier[i] = false;
                }
            }
            if self.pending.is_none() && self.need_new_keyframe(&frame, inliers, obs.frame_id) {
                self.apply_counters();
                let kf = self.insert_keyframe(&frame, obs, false);
                // The bag-of-words nodes first: triangulation matches within them.
                self.add_to_database(kf);
                self.map.update_connections(kf);
                if self.params.mapping_delay == 0 {
                    self.map_keyframe(kf)?;
                    self.mapped.push(kf);
                    frame.t_cw = self.map.keyframes[&kf].t_cw;
                } else {
                    let mut job = self.mapping_job();
                    let handle = std::thread::Builder::new()
                        .name(format!("local-mapping-{kf}"))
                        .spawn(move || job.map_keyframe(kf).map(|()| Box::new(job)))
                        .expect("spawning the local-mapping thread");
                    self.pending = Some(PendingMapping {
                        keyframe: kf,
                        apply_at: self.frames + self.params.mapping_delay,
                        handle,
                    });
                }
                frame.points = self.map.keyframes[&kf].points.clone();
                self.reference_kf = kf;
                self.last_kf_frame = obs.frame_id;
                keyframe = Some(kf);
            }
            // Drop associations to points erased by local mapping.
            for p in frame.points.iter_mut() {
                if p.is_some_and(|id| !self.map.points.contains_key(&id)) {
                    *p = None;
                }
            }
            let pose = frame.t_cw.inverse();
            self.record(obs.frame_id, &frame.t_cw);
            self.last = Some(frame);
            Ok(FrameResult {
                frame_id: obs.frame_id,
                state: self.state,
                pose_wc: Some(pose),
                inliers,
                keyframe,
            })
        } else {
            self.state = TrackingState::Lost;
            self.stats.lost_frames += 1;
            self.velocity = None;
            // Keep the last good frame so that the next frame can try again from it.
            self.last = Some(last);
            Ok(FrameResult {
                frame_id: obs.frame_id,
                state: self.state,
                pose_wc: None,
                inliers,
                keyframe: None,
            })
        }
    }

    fn pose_observations(&self, frame: &Frame) -> (Vec<PoseObservation>, Vec<usize>) {
        let mut obs = Vec::new();
        let mut idx = Vec::new();
        for (i, p) in frame.points.iter().enumerate() {
            let Some(id) = p else { continue };
            let Some(mp) = self.map.points.get(id) else {
                continue;
            };
            let k = &frame.keypoints[i];
            obs.push(PoseObservation {
                point: mp.pos,
                obs: stereo_obs(k),
                inv_sigma2: self.pyramid.inv_sigma2[k.octave as usize],
            });
            idx.push(i);
        }
        (obs, idx)
    }

    /// Pose optimisation; outliers are flagged in the frame. Returns the inlier count.
    pub(crate) fn optimize_frame(&self, frame: &mut Frame, discard_outliers: bool) -> usize {
        let (obs, idx) = self.pose_observations(frame);
        let r = optimize_pose(&self.params.camera, &frame.t_cw, &obs, None);
        frame.t_cw = r.t_cw;
        for (k, &i) in idx.iter().enumerate() {
            frame.outlier[i] = r.outlier[k];
            if discard_outliers && r.outlier[k] {
                frame.points[i] = None;
                frame.outlier[i] = false;
            }
        }
        r.inliers
    }

    fn track_motion_model(&self, frame: &mut Frame, last: &Frame, velocity: Se3) -> bool {
        frame.t_cw = renormalize(&(velocity * last.t_cw));
        let cam = self.params.camera;
        // Current camera centre in the last camera frame (ORB-SLAM2 `tlc`).
        let center_cur = frame.t_cw.inverse().translation.vector;
        let t_lc = last.t_cw.rotation * center_cur + last.t_cw.translation.vector;
        let forward = t_lc.z > cam.baseline;
        let backward = -t_lc.z > cam.baseline;
        let make = |th: f64| -> Vec<ProjectionQuery> {
            last.points
                .iter()
                .enumerate()
                .filter(|(i, _)| !last.outlier[*i])
                .filter_map(|(i, p)| {
                    let mp = self.map.points.get(p.as_ref()?)?;
                    let k = &last.keypoints[i];
                    let o = k.octave as i32;
                    let (lo, hi) = if forward {
                        (o, 7)
                    } else if backward {
                        (0, o)
                    } else {
                        (o - 1, o + 1)
                    };
                    Some(ProjectionQuery {
                        id: p.unwrap(),
                        pos: mp.pos,
                        descriptor: mp.descriptor,
                        min_level: lo,
                        max_level: hi,
                        radius: th * self.pyramid.factor(k.octave),
                        angle: Some(k.angle),
                    })
                })
                .collect()
        };
        let mut n = search_by_projection(&cam, frame, &make(7.0), 1.0, true);
        if n < 20 {
            frame.points.iter_mut().for_each(|p| *p = None);
            n = search_by_projection(&cam, frame, &make(14.0), 1.0, true);
        }
        if n < 20 {
            return false;
        }
        self.optimize_frame(frame, true) >= 10
    }

    fn track_reference_keyframe(&self, frame: &mut Frame) -> bool {
        let Some(kf) = self.map.keyframes.get(&self.reference_kf) else {
            return false;
        };
        let n = search_by_descriptor(frame, &kf.keypoints, &kf.points, &self.pyramid);
        if n < 15 {
            return false;
        }
        self.optimize_frame(frame, true) >= 10
    }

    /// Local keyframes of a frame: those sharing its points (most shared first), then their
    /// best covisible neighbours, up to `cap`.
    fn local_keyframes(&self, points: &[Option<PointId>], cap: usize) -> Vec<KfId> {
        let mut counts: BTreeMap<KfId, u32> = BTreeMap::new();
        for id in points.iter().flatten() {
            if let Some(mp) = self.map.points.get(id) {
                for &kf in mp.observations.keys() {
                    *counts.entry(kf).or_default() += 1;
                }
            }
        }
        let mut v: Vec<(u32, KfId)> = counts.iter().map(|(&k, &c)| (c, k)).collect();
        v.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut out: Vec<KfId> = v.iter().map(|x| x.1).take(cap).collect();
        let mut set: BTreeSet<KfId> = out.iter().copied().collect();
        let mut i = 0;
        while out.len() < cap && i < out.len() {
            for n in self.map.keyframes[&out[i]].best_covisibles(10) {
                if out.len() < cap && set.insert(n) {
                    out.push(n);
                }
            }
            i += 1;
        }
        out
    }

    fn track_local_map(&mut self, frame: &mut Frame) -> usize {
        let cam = self.params.camera;
        let local = self.local_keyframes(&frame.points, self.params.local_map_keyframes);
        if let Some(&best) = local.first() {
            self.reference_kf = best;
        }
        let already: BTreeSet<PointId> = frame.points.iter().flatten().copied().collect();
        for id in &already {
            if self.map.points.contains_key(id) {
                self.counter_log.push((*id, false));
            }
        }
        let mut local_points = BTreeSet::new();
        for kf in &local {
            for id in self.map.keyframes[kf].points.iter().flatten() {
                if !already.contains(id) {
                    local_points.insert(*id);
                }
            }
        }
        let center = frame.t_cw.inverse().translation.vector;
        let mut queries = Vec::new();
        for id in local_points {
            let Some(mp) = self.map.points.get(&id) else {
                continue;
            };
            let pc = frame.t_cw.rotation * mp.pos + frame.t_cw.translation.vector;
            let Some(z) = cam.project(&pc) else { continue };
            if !cam.contains(z.u_left, z.v) {
                continue;
            }
            let po = mp.pos - center;
            let dist = po.norm();
            if dist < 0.8 * mp.min_dist || dist > 1.2 * mp.max_dist {
                continue;
            }
            let view_cos = po.dot(&mp.normal) / dist;
            if view_cos < 0.5 {
                continue;
            }
            self.counter_log.push((id, false));
            let level = mp.predict_scale(dist, &self.pyramid);
            let r = if view_cos > 0.998 { 2.5 } else { 4.0 };
            queries.push(ProjectionQuery {
                id,
                pos: mp.pos,
                descriptor: mp.descriptor,
                min_level: level as i32 - 1,
                max_level: level as i32,
                radius: r * self.pyramid.factor(level),
                angle: None,
            });
        }
        search_by_projection(&cam, frame, &queries, 0.8, false);
        let inliers = self.optimize_frame(frame, false);
        for (i, p) in frame.points.iter().enumerate() {
            if let Some(id) = p
                && !frame.outlier[i]
                && self.map.points.contains_key(id)
            {
                self.counter_log.push((*id, true));
            }
        }
        inliers
    }

    fn need_new_keyframe(&self, frame: &Frame, inliers: usize, frame_id: u64) -> bool {
        let n_kfs = self.map.keyframes.len();
        let min_obs = if n_kfs <= 2 { 2 } else { 3 };
        let ref_matches = self
            .map
            .keyframes
            .get(&self.reference_kf)
            .map_or(0, |k| k.tracked_points(&self.map, min_obs));
        let (mut tracked_close, mut non_tracked_close) = (0, 0);
        for (i, k) in frame.keypoints.iter().enumerate() {
            if k.has_depth() && (k.depth as f64) < self.params.th_depth {
                if frame.points[i].is_some() && !frame.outlier[i] {
                    tracked_close += 1;
                } else {
                    non_tracked_close += 1;
                }
            }
        }
        let need_close = tracked_close < 100 && non_tracked_close > 70;
        let th_ref_ratio = if n_kfs < 2 { 0.4 } else { 0.75 };
        let c1a = frame_id >= self.last_kf_frame + self.params.max_frames;
        // Local mapping is idle (c1b): the caller makes no keyframe while a job is pending.
        let c1b = true;
        let c2 =
            ((inliers as f64) < ref_matches as f64 * th_ref_ratio || need_close) && inliers > 15;
        (c1a || c1b) && c2
    }

    /// Makes a keyframe from the frame (its inlier associations) and adds stereo points: all of
    /// them at initialisation, otherwise the closest unassociated ones (at least 100, then all
    /// closer than `th_depth`).
    fn insert_keyframe(&mut self, frame: &Frame, obs: &FrameObservation, initial: bool) -> KfId {
        let kf = self.map.add_keyframe(KeyFrame::new(
            obs.frame_id,
            obs.stamp_ns,
            frame.t_cw,
            frame.keypoints.clone(),
            frame.grid.clone(),
        ));
        let t_wc = frame.t_cw.inverse();
        let cam = self.params.camera;
        let mut by_depth: Vec<(f32, usize)> = frame
            .keypoints
            .iter()
            .enumerate()
            .filter(|(i, k)| k.has_depth() && frame.points[*i].is_none())
            .map(|(i, k)| (k.depth, i))
            .collect();
        by_depth.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        // Existing associations first (so the keyframe observes them).
        for (i, p) in frame.points.iter().enumerate() {
            if let Some(id) = p
                && !frame.outlier[i]
                && self.map.points.contains_key(id)
            {
                self.map.add_observation(*id, kf, i);
            }
        }
        for (created, (depth, i)) in by_depth.into_iter().enumerate() {
            if !initial
                && depth as f64 > self.params.th_depth
                && created > self.params.min_new_points
            {
                break;
            }
            let k = &frame.keypoints[i];
            let pc = cam.backproject(k.x as f64, k.y as f64, depth as f64);
            let pw = (t_wc * nalgebra::Point3::from(pc)).coords;
            let id = self.map.add_point(pw, kf, i, &self.pyramid);
            self.recent_points.push(id);
        }
        kf
    }

    /// Local mapping for a new keyframe.
    fn local_mapping(&mut self, kf: KfId) -> Result<(), TrackError> {
        let pts: Vec<PointId> = self.map.keyframes[&kf]
            .points
            .iter()
            .flatten()
            .copied()
            .collect();
        for p in pts {
            self.map.update_point(p, &self.pyramid);
        }
        self.map.update_connections(kf);
        self.recent_points = cull_recent_points(&mut self.map, &self.recent_points, kf, 3);
        if let Some(tp) = self.params.triangulation {
            let new = create_new_points(
                &mut self.map,
                kf,
                &self.params.camera,
                &self.pyramid,
                &tp,
                Some(&self.bow),
            );
            self.stats.triangulated_points += new.len();
            if !new.is_empty() {
                self.recent_points.extend(new);
                self.map.update_connections(kf);
            }
        }
        if let Some(fp) = self.params.fusion {
            let f =
                search_in_neighbours(&mut self.map, kf, &self.params.camera, &self.pyramid, &fp);
            self.stats.fused_points += f.merged;
            self.stats.fusion_observations += f.added;
        }
        self.local_bundle_adjustment(kf)?;
        self.cull_keyframes(kf);
        Ok(())
    }

    /// Local BA over the keyframe and its best covisible keyframes; keyframes that see the
    /// local points but are not local are fixed; the first keyframe is always fixed.
    fn local_bundle_adjustment(&mut self, kf: KfId) -> Result<(), TrackError> {
        let mut local = vec![kf];
        local.extend(self.map.keyframes[&kf].best_covisibles(self.params.local_ba_keyframes - 1));
        local.sort_unstable();
        let mut problem =
            LocalProblem::build(&self.map, &local, &self.pyramid, &self.params.camera);
        let report = bundle_adjust(&mut problem.graph, (5, 10))?;
        self.apply_problem(&problem, &report.outliers);
        Ok(())
    }

    /// Writes an optimised problem back: free poses, points, and outlier observations erased.
    pub(crate) fn apply_problem(&mut self, problem: &LocalProblem, outliers: &[usize]) {
        // Outlier observations leave the map (camera-object factors stay: the next fit
        // replaces them).
        let mut erase: Vec<(PointId, KfId)> = outliers
            .iter()
            .filter_map(|&f| problem.factor_obs.get(f).copied())
            .collect();
        erase.sort_unstable();
        for (i, &id) in problem.pose_ids.iter().enumerate() {
            if !problem.graph.fixed_poses[i] {
                self.map
                    .set_keyframe_pose(id, problem.graph.values.poses[i]);
            }
        }
        for (j, &id) in problem.point_ids.iter().enumerate() {
            self.map.set_point_pos(id, problem.graph.values.points[j]);
        }
        apply_object_block(&mut self.map, &problem.graph, &problem.objects);
        for (p, k) in erase {
            self.map.erase_observation(p, k);
        }
        for &id in &problem.point_ids {
            self.map.update_point(id, &self.pyramid);
        }
    }

    /// ORB-SLAM2 `KeyFrameCulling`: a covisible keyframe whose close points are 90 % seen by at
    /// least 3 other keyframes at the same or a finer scale is removed.
    fn cull_keyframes(&mut self, current: KfId) {
        let first = *self.map.keyframes.keys().next().unwrap();
        let cands = self.map.keyframes[&current].best_covisibles(usize::MAX);
        for c in cands {
            if c == first || c == current || c == self.reference_kf {
                continue;
            }
            let Some(k) = self.map.keyframes.get(&c) else {
                continue;
            };
            let (mut total, mut redundant) = (0, 0);
            for (i, p) in k.points.iter().enumerate() {
                let Some(id) = p else { continue };
                let kp = &k.keypoints[i];
                if !kp.has_depth() || kp.depth as f64 > self.params.th_depth {
                    continue;
                }
                total += 1;
                let Some(mp) = self.map.points.get(id) else {
                    continue;
                };
                if mp.observations.len() > 3 {
                    let mut n = 0;
                    for (&o, &oi) in &mp.observations {
                        if o == c {
                            continue;
                        }
                        if self.map.keyframes[&o].keypoints[oi].octave <= kp.octave + 1 {
                            n += 1;
                            if n >= 3 {
                                break;
                            }
                        }
                    }
                    if n >= 3 {
                        redundant += 1;
                    }
                }
            }
            if total > 0 && redundant as f64 > 0.9 * total as f64 {
                self.map.erase_keyframe(c);
                self.remove_from_database(c);
            }
        }
    }
}

/// A local BA problem built from the map.
pub struct LocalProblem {
    /// The graph (poses: local then fixed keyframes; points: local points).
    pub graph: Graph,
    /// Keyframe id of each pose.
    pub pose_ids: Vec<KfId>,
    /// Map point id of each point.
    pub point_ids: Vec<PointId>,
    /// (point, keyframe) of each point factor (the camera-object factors follow them).
    pub factor_obs: Vec<(PointId, KfId)>,
    /// Object pose nodes and camera-object factors of the joint graph.
    pub objects: ObjectBlock,
}

impl LocalProblem {
    /// Builds the local BA of `local` keyframes: every point they see, every keyframe that sees
    /// those points (non-local ones and the map's first keyframe fixed), and every object node
    /// measured from a local keyframe ([`add_object_factors`]).
    pub fn build(map: &Map, local: &[KfId], pyr: &ScalePyramid, cam: &StereoCamera) -> Self {
        let first = map.keyframes.keys().next().copied();
        let local_set: BTreeSet<KfId> = local.iter().copied().collect();
        let mut points = BTreeSet::new();
        for kf in local {
            points.extend(map.keyframes[kf].points.iter().flatten().copied());
        }
        let point_ids: Vec<PointId> = points
            .iter()
            .copied()
            .filter(|p| map.points.contains_key(p))
            .collect();
        let mut fixed = BTreeSet::new();
        for p in &point_ids {
            for kf in map.points[p].observations.keys() {
                if !local_set.contains(kf) {
                    fixed.insert(*kf);
                }
            }
        }
        let pose_ids: Vec<KfId> = local.iter().copied().chain(fixed.iter().copied()).collect();
        let pose_index: BTreeMap<KfId, usize> =
            pose_ids.iter().enumerate().map(|(i, &k)| (k, i)).collect();
        let values = Values {
            poses: pose_ids.iter().map(|k| map.keyframes[k].t_cw).collect(),
            points: point_ids.iter().map(|p| map.points[p].pos).collect(),
        };
        let mut graph = Graph::new(values);
        for (i, k) in pose_ids.iter().enumerate() {
            graph.fixed_poses[i] = !local_set.contains(k) || Some(*k) == first;
        }
        let mut factor_obs = Vec::new();
        for (j, p) in point_ids.iter().enumerate() {
            for (kf, &idx) in &map.points[p].observations {
                let kp = &map.keyframes[kf].keypoints[idx];
                let sigma = pyr.factor(kp.octave);
                let f: Box<dyn Factor> = if kp.has_depth() {
                    Box::new(StereoFactor::new(
                        pose_index[kf],
                        j,
                        *cam,
                        stereo_obs(kp),
                        sigma,
                        Robust::Huber(CHI2_STEREO_95.sqrt()),
                    ))
                } else {
                    Box::new(MonoFactor::new(
                        pose_index[kf],
                        j,
                        *cam,
                        [kp.x as f64, kp.y as f64],
                        sigma,
                        Robust::Huber(CHI2_MONO_95.sqrt()),
                    ))
                };
                graph.add_factor(f);
                factor_obs.push((*p, *kf));
            }
        }
        let mut pose_ids = pose_ids;
        let objects = add_object_factors(map, &local_set, &mut graph, &mut pose_ids);
        Self {
            graph,
            pose_ids,
            point_ids,
            factor_obs,
            objects,
        }
    }
}
