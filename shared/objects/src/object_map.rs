//! The object map: the state machine the mapper service drives (paper III-B to III-D).
//!
//! Per keyframe ([`ObjectMap::on_keyframe`], after the tracker made it and ran local
//! mapping): segmentation of the keyframe's instances ([`crate::segment`]), association with
//! the objects ([`crate::association`]), new tentative objects for unmatched instances, for
//! every object that gained an observation its point set (map points inside its mask in at
//! least two keyframes, inside its box grown by `point_margin`) and, until it has a fit, its 3D
//! box ([`crate::init`]) on the ground ([`crate::ground`]); confirmation (seen in
//! `min_keyframes` keyframes with `min_points` points), merging of duplicates (two objects
//! never seen in the same keyframe whose boxes overlap), dropping of tentative objects unseen
//! for `drop_after` keyframes, and the shape jobs ([`crate::schedule`]).
//!
//! Between frames ([`ObjectMap::apply_result`]): a shape result of the object's outstanding job
//! becomes the object's fit and its node in the joint graph (`Map::objects`): the fitted pose,
//! re-expressed through its newest view's keyframe if local BA moved it since the job, and one
//! camera-object measurement per view ([`crate::information`]).
//!
//! Confirmed objects have a node without measurements (their box), so loop closing moves them
//! with their anchor keyframe too; fitted objects' nodes are moved by local and global BA.
//! [`ObjectMap::take_updates`] lists every object that changed since the last call.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Point3, Vector3};
use nfslam_geometry::{Se3, Sim3, StereoCamera};
use nfslam_slam::map::{KfId, Map, PointId};
use nfslam_slam::object_nodes::{ObjectMeasurement, ObjectNode};
use nfslam_vision::detection::Detection;
use nfslam_vision::rle::RleMask;

use crate::association::{
    AssociationParams, Candidate, Projected, Reference, associate, associate_by_projection,
    rect_overlap,
};
use crate::box3d::{Box3, normalisation_scale, overlap, project_box};
use crate::ground::{GroundParams, Plane, estimate_ground};
use crate::information::{InformationParams, calibrate, per_view_information, rigid_information};
use crate::init::{BoxView, ClassPrior, InitInputs, InitParams, init_box};
use crate::messages::{
    FitConfig, FitStatus, JobKey, ObjectId, ObjectState, ObjectUpdate, ShapeJob, ShapeResult,
    ShapeView,
};
use crate::schedule::{Scheduler, StaleResult};
use crate::segment::{InstanceObservation, SegmentParams, segment_keyframe, valid_box};

/// Settings of the object map.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectParams {
    /// Keyframes in an object's sub-graph (the Q most recent observing it).
    pub q: usize,
    /// Shape workers (jobs go to `object_id mod n_workers`).
    pub n_workers: u32,
    /// Keyframes after its job at which a result is due.
    pub apply_delay: u64,
    /// Shape configuration of the jobs.
    pub config: FitConfig,
    /// Gauss-Newton iteration cap of the jobs.
    pub max_iterations: u32,
    /// Detector classes that become objects (1 = car).
    pub classes: Vec<u16>,
    /// Lowest detector score used.
    pub min_score: f32,
    /// Instances whose centroid is farther from the camera are ignored, metres.
    pub max_range: f64,
    /// Consistent 3D points an unmatched instance needs to start an object.
    pub min_new_points: usize,
    /// Points an object needs to be confirmed and fitted.
    pub min_points: usize,
    /// Keyframes an object must be seen in to be confirmed.
    pub min_keyframes: usize,
    /// A tentative object unseen for this many keyframes is dropped.
    pub drop_after: u64,
    /// Bird's-eye IoU above which two objects never seen together are one (merged).
    pub merge_iou: f64,
    /// Margin around the box within which an object's points and depths are kept, metres.
    pub point_margin: f64,
    /// A fit whose dimensions leave the class prior's mean by more than this many standard
    /// deviations in any axis is rejected (implausible for the class: the fit's scale ran
    /// off; the object keeps its previous box).
    pub max_dimension_sigmas: f64,
    /// A view whose box has more than this fraction of its pixels hidden by nearer instances
    /// (their masks; their boxes without one) is left out of the shape job, as DSP-SLAM skips
    /// occluded detections: the hidden pixels are unknown to the mask term, so in a mostly
    /// hidden view nothing bounds the volume behind the occluder and the fit's scale can run
    /// into it. The job takes the Q most recent views within the bound (none: no job). 1.0
    /// keeps every view. 0.2: the box of a car partly behind a nearer one is its visible
    /// extent, so a car mostly hidden shows as a box only 20-30 % covered (kitti_like seed 1,
    /// car 19: 0.24 of its box, growing to 6.3-6.9 m with that view in).
    pub max_occluded_fraction: f64,
    /// Segmentation.
    pub segment: SegmentParams,
    /// Association.
    pub association: AssociationParams,
    /// Ground plane.
    pub ground: GroundParams,
    /// Box initialisation.
    pub init: InitParams,
    /// Fit information to camera-object measurements.
    pub information: InformationParams,
}

impl Default for ObjectParams {
    fn default() -> Self {
        Self {
            q: 5,
            n_workers: 2,
            apply_delay: 2,
            config: FitConfig::Nf,
            max_iterations: 20,
            classes: vec![1],
            min_score: 0.5,
            max_range: 40.0,
            min_new_points: 5,
            min_points: 8,
            min_keyframes: 2,
            drop_after: 4,
            merge_iou: 0.25,
            point_margin: 0.4,
            max_dimension_sigmas: 4.0,
            max_occluded_fraction: 0.2,
            segment: SegmentParams::default(),
            association: AssociationParams::default(),
            ground: GroundParams::default(),
            init: InitParams::default(),
            information: InformationParams::default(),
        }
    }
}

/// One observation of an object: which instance of which keyframe.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Index into the keyframe's instances.
    pub index: usize,
    /// Frame of the keyframe.
    pub frame_id: u64,
    /// The instance's box.
    pub bbox: [f32; 4],
    /// The instance's track id (0 = none).
    pub track_id: u32,
    /// Keypoints of the keyframe inside the instance.
    pub keypoints: Vec<usize>,
    /// Camera depth range of the instance's depth-consistent points in that keyframe.
    pub window: Option<(f64, f64)>,
}

/// A shape fit that was applied to an object.
#[derive(Clone, Debug, PartialEq)]
pub struct AppliedFit {
    /// Revision of its job.
    pub revision: u32,
    /// Latent w.
    pub code_w: Vec<f32>,
    /// Code z.
    pub code_z: Vec<f32>,
    /// Box of the mesh `(length, height, width)`.
    pub dimensions: Vector3<f64>,
    /// Mesh vertices (object frame).
    pub mesh_vertices: Vec<[f32; 3]>,
    /// Mesh triangles.
    pub mesh_triangles: Vec<[u32; 3]>,
    /// How the fit ended.
    pub status: FitStatus,
    /// Its final cost.
    pub final_cost: f64,
    /// Camera-object measurements it gave the joint graph.
    pub measurements: usize,
}

#[derive(Clone, Debug, PartialEq)]
struct PendingJob {
    revision: u32,
    /// Views' keyframes and their `T_cw` when the job was issued.
    views: Vec<(KfId, Se3)>,
    n_points: usize,
    /// The job as issued (sent again to a restarted worker, [`ObjectMap::resend`]).
    job: ShapeJob,
}

#[derive(Clone, Debug, PartialEq)]
struct PublishedState {
    state: ObjectState,
    pose: Sim3,
    dimensions: Vector3<f64>,
    observations: Vec<u64>,
    fit_revision: Option<u32>,
}

/// An object landmark.
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    /// Id.
    pub id: ObjectId,
    /// Detector class.
    pub class_id: u16,
    /// Life-cycle state.
    pub state: ObjectState,
    /// Observations by keyframe.
    pub observations: BTreeMap<KfId, Observation>,
    /// Keyframe count at creation.
    pub created_at: u64,
    /// Keyframe count of the last observation.
    pub last_seen: u64,
    /// The last 3D box initialisation.
    pub init_box: Option<Box3>,
    /// Its map points (inside its mask in at least two keyframes, inside its box).
    pub points: Vec<PointId>,
    /// The applied fit.
    pub fit: Option<AppliedFit>,
    last_track_id: u32,
    last_centroid: Option<Vector3<f64>>,
    pending: Option<PendingJob>,
    published: Option<PublishedState>,
    mesh_published: Option<u32>,
}

#[derive(Clone, Debug)]
struct KeyframeRecord {
    frame_id: u64,
    instances: Vec<Detection>,
    /// Median depth of each instance's consistent points.
    depths: Vec<Option<f64>>,
}

impl KeyframeRecord {
    /// Whether instance `j` is nearer than an instance at median depth `mine`: both depths
    /// known and `j`'s at least 0.5 m in front.
    fn nearer(&self, j: usize, mine: Option<f64>) -> bool {
        match (self.depths.get(j).copied().flatten(), mine) {
            (Some(dj), Some(dm)) => dj < dm - 0.5,
            _ => false,
        }
    }

    /// The pixels of instance `index`'s box covered by nearer instances (their masks, their
    /// boxes when they have none), over the whole `width x height` image (None when no
    /// nearer instance reaches into the box), and the fraction of the box's pixels they
    /// cover (0 for an unusable box).
    fn occlusion(&self, index: usize, width: u32, height: u32) -> (Option<RleMask>, f64) {
        let Some(me) = self.instances.get(index) else {
            return (None, 0.0);
        };
        let b = me.bbox;
        if !valid_box(&b) || width == 0 || height == 0 {
            return (None, 0.0);
        }
        let x0 = b[0].max(0.0).floor() as u32;
        let y0 = b[1].max(0.0).floor() as u32;
        let x1 = (b[2].ceil() as u32).min(width - 1);
        let y1 = (b[3].ceil() as u32).min(height - 1);
        if x1 < x0 || y1 < y0 {
            return (None, 0.0);
        }
        let mine = self.depths.get(index).copied().flatten();
        let mut bitmap: Vec<u8> = Vec::new();
        for (j, other) in self.instances.iter().enumerate() {
            let ob = other.bbox;
            if j == index
                || !valid_box(&ob)
                || !self.nearer(j, mine)
                || ob[2] < x0 as f32 - 0.5
                || ob[0] > x1 as f32 + 0.5
                || ob[3] < y0 as f32 - 0.5
                || ob[1] > y1 as f32 + 0.5
            {
                continue;
            }
            if bitmap.is_empty() {
                bitmap = vec![0; width as usize * height as usize];
            }
            for y in y0..=y1 {
                for x in x0..=x1 {
                    if other.covers(x as f32, y as f32) {
                        bitmap[y as usize * width as usize + x as usize] = 1;
                    }
                }
            }
        }
        let hidden = bitmap.iter().filter(|&&p| p != 0).count();
        if hidden == 0 {
            return (None, 0.0);
        }
        let area = (x1 - x0 + 1) as f64 * (y1 - y0 + 1) as f64;
        (
            RleMask::encode(width, height, &bitmap).ok(),
            hidden as f64 / area,
        )
    }
}

/// Counters of the object map.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ObjectStats {
    /// Keyframes processed.
    pub keyframes: u64,
    /// Instances seen (all classes).
    pub instances: u64,
    /// Instances skipped as unusable (bad box or mask); see the keyframe report's reasons.
    pub invalid_instances: u64,
    /// Instances associated with an existing object.
    pub associated: u64,
    /// Of those, instances associated by their projected box only (no 3D evidence).
    pub projected: u64,
    /// Earlier instances a newly confirmed object claimed (not in `associated`).
    pub back_associated: u64,
    /// Objects created (tentative).
    pub created: u64,
    /// Objects confirmed.
    pub confirmed: u64,
    /// Objects merged into another.
    pub merged: u64,
    /// Tentative objects dropped.
    pub dropped: u64,
    /// Shape jobs issued.
    pub jobs: u64,
    /// Results applied as fits.
    pub fits_applied: u64,
    /// Results whose fit was not usable (Diverged, InvalidInput, Failed, or bad values).
    pub fits_rejected: u64,
    /// Results that answered no outstanding job.
    pub stale_results: u64,
}

/// What one keyframe did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KeyframeReport {
    /// Jobs to publish.
    pub jobs: Vec<ShapeJob>,
    /// Unusable instances: (index, reason).
    pub invalid: Vec<(usize, String)>,
    /// Objects created.
    pub created: Vec<ObjectId>,
    /// Objects merged: (removed, into).
    pub merged: Vec<(ObjectId, ObjectId)>,
    /// Tentative objects dropped.
    pub dropped: Vec<ObjectId>,
}

/// What applying a result did.
#[derive(Clone, Debug, PartialEq)]
pub enum Applied {
    /// The fit became the object's.
    Fitted {
        /// Camera-object measurements added to the joint graph.
        measurements: usize,
    },
    /// The result answered the job but its fit is not used (status or values); the object
    /// keeps its previous state.
    Rejected {
        /// Why.
        reason: String,
    },
}

/// Errors of the object map.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ObjectError {
    /// The keyframe is not in the map.
    #[error("keyframe {0} is not in the map")]
    UnknownKeyframe(KfId),
    /// The keyframe was already processed.
    #[error("keyframe {0} was already processed")]
    Repeated(KfId),
    /// A result answered no outstanding job.
    #[error("shape result: {0}")]
    Stale(#[from] StaleResult),
}

/// The object map.
#[derive(Clone, Debug)]
pub struct ObjectMap {
    params: ObjectParams,
    scheduler: Scheduler,
    objects: BTreeMap<ObjectId, Object>,
    next_id: ObjectId,
    records: BTreeMap<KfId, KeyframeRecord>,
    camera: Option<StereoCamera>,
    stats: ObjectStats,
    /// Removed objects whose Removed update is still to be published.
    removed: BTreeMap<ObjectId, Object>,
    /// Inputs of every box initialisation since the last [`ObjectMap::take_init_inputs`]
    /// (None: not kept).
    init_capture: Option<Vec<(ObjectId, KfId, InitInputs)>>,
}

/// Slack around an observation's depth window within which a map point still counts as
/// depth-consistent in that keyframe (local BA moves points), metres.
const WINDOW_SLACK: f64 = 0.5;

/// Point hits of an object: map point -> number of its observations whose mask holds it at a
/// depth consistent with that observation (inside its depth window).
fn point_hits(obj: &Object, map: &Map) -> BTreeMap<PointId, u32> {
    let mut hits: BTreeMap<PointId, u32> = BTreeMap::new();
    for (kf, o) in &obj.observations {
        let (Some(k), Some((lo, hi))) = (map.keyframes.get(kf), o.window) else {
            continue;
        };
        let mut seen = BTreeSet::new();
        for &i in &o.keypoints {
            let Some(Some(p)) = k.points.get(i) else {
                continue;
            };
            let Some(mp) = map.points.get(p) else {
                continue;
            };
            let z = (k.t_cw * Point3::from(mp.pos)).z;
            if z >= lo - WINDOW_SLACK && z <= hi + WINDOW_SLACK && seen.insert(*p) {
                *hits.entry(*p).or_default() += 1;
            }
        }
    }
    hits
}

impl ObjectMap {
    /// An empty object map.
    pub fn new(params: ObjectParams) -> Self {
        Self {
            scheduler: Scheduler::new(params.n_workers, params.apply_delay),
            params,
            objects: BTreeMap::new(),
            next_id: 0,
            records: BTreeMap::new(),
            camera: None,
            stats: ObjectStats::default(),
            removed: BTreeMap::new(),
            init_capture: None,
        }
    }

    /// Keeps (true) or stops keeping the inputs of every 3D box initialisation, for offline
    /// evaluation of [`crate::init`] (diagnostics; the objects are the same either way).
    pub fn capture_init_inputs(&mut self, on: bool) {
        self.init_capture = on.then(Vec::new);
    }

    /// The box initialisations' inputs kept since the last call: (object, the object's newest
    /// keyframe at the time, inputs); empty when not kept.
    pub fn take_init_inputs(&mut self) -> Vec<(ObjectId, KfId, InitInputs)> {
        self.init_capture
            .as_mut()
            .map(std::mem::take)
            .unwrap_or_default()
    }

    /// Settings.
    pub fn params(&self) -> &ObjectParams {
        &self.params
    }

    /// Counters.
    pub fn stats(&self) -> ObjectStats {
        self.stats
    }

    /// The live objects (tentative ones included), by id.
    pub fn objects(&self) -> &BTreeMap<ObjectId, Object> {
        &self.objects
    }

    /// The job schedule.
    pub fn scheduler(&self) -> &Scheduler {
        &self.scheduler
    }

    /// Outstanding jobs that are due (lockstep applies exactly these before the next frame).
    pub fn due(&self) -> Vec<JobKey> {
        self.scheduler.due()
    }

    /// The outstanding jobs of `worker`, as issued, in job order: what a restarted worker is
    /// sent again (their results are applied as if the first sending had answered).
    pub fn resend(&self, worker: u32) -> Vec<ShapeJob> {
        self.objects
            .values()
            .filter_map(|o| o.pending.as_ref())
            .filter(|p| p.job.worker == worker)
            .map(|p| p.job.clone())
            .collect()
    }

    /// Every outstanding job.
    pub fn outstanding(&self) -> Vec<JobKey> {
        self.scheduler.outstanding_jobs()
    }

    /// The current box of an object: its node's pose in the joint graph with the fit's (or the
    /// initialisation's) dimensions; the initialisation before it has a node.
    pub fn current_box(&self, id: ObjectId, map: &Map) -> Option<Box3> {
        let obj = self.objects.get(&id).or_else(|| self.removed.get(&id))?;
        let dims = obj
            .fit
            .as_ref()
            .map(|f| f.dimensions)
            .or(obj.init_box.map(|b| b.dimensions))?;
        match map.objects.get(&id) {
            Some(n) => Some(Box3 {
                center: n.t_wo.translation.vector,
                rotation: n.t_wo.rotation,
                dimensions: dims,
            }),
            None => obj.init_box,
        }
    }

    /// The current `T_world_object` of an object (the fit's scale once fitted).
    pub fn current_pose(&self, id: ObjectId, map: &Map) -> Option<Sim3> {
        let b = self.current_box(id, map)?;
        let scale = match (map.objects.get(&id), &self.objects.get(&id)?.fit) {
            (Some(n), Some(_)) => n.scale,
            _ => normalisation_scale(&b.dimensions),
        };
        Some(Sim3::from_parts(b.center.into(), b.rotation, scale))
    }

    /// Processes keyframe `kf` (already in `map`, local mapping done) with its frame's
    /// instances (FrameFeatures v2, in order: `Keypoint::instance` indexes them).
    pub fn on_keyframe(
        &mut self,
        map: &mut Map,
        camera: &StereoCamera,
        kf: KfId,
        instances: &[Detection],
    ) -> Result<KeyframeReport, ObjectError> {
        let Some(k) = map.keyframes.get(&kf) else {
            return Err(ObjectError::UnknownKeyframe(kf));
        };
        if self.records.contains_key(&kf)
            || self
                .objects
                .values()
                .any(|o| o.observations.contains_key(&kf))
        {
            return Err(ObjectError::Repeated(kf));
        }
        let frame_id = k.frame_id;
        let cam_center = k.center();
        let t_cw = k.t_cw;
        let camera = *self.camera.get_or_insert(*camera);
        self.scheduler.begin_keyframe();
        self.stats.keyframes += 1;
        let seq = self.scheduler.keyframes();
        let mut report = KeyframeReport::default();
        // Instances: unusable ones are reported; masks of the wrong size are dropped (the box
        // still counts). Indices stay aligned with the keypoints' instance ids.
        let mut insts: Vec<Detection> = instances.to_vec();
        for (i, d) in insts.iter_mut().enumerate() {
            self.stats.instances += 1;
            if !valid_box(&d.bbox) || !d.score.is_finite() {
                self.stats.invalid_instances += 1;
                report.invalid.push((
                    i,
                    format!(
                        "frame {frame_id} instance {i}: unusable box {:?} or score {}",
                        d.bbox, d.score
                    ),
                ));
                continue;
            }
            if let Some(m) = &d.mask
                && (m.width() != camera.width || m.height() != camera.height)
            {
                self.stats.invalid_instances += 1;
                report.invalid.push((
                    i,
                    format!(
                        "frame {frame_id} instance {i}: mask is {}x{}, the image {}x{}; box only",
                        m.width(),
                        m.height(),
                        camera.width,
                        camera.height
                    ),
                ));
                d.mask = None;
            }
        }
        let segs = segment_keyframe(map, kf, &camera, &insts, &self.params.segment);
        let mut depths = vec![None; insts.len()];
        for s in &segs {
            depths[s.index] = s.median_depth;
        }
        self.records.insert(
            kf,
            KeyframeRecord {
                frame_id,
                instances: insts,
                depths,
            },
        );
        // Instances without depth-consistent points stay: the projection pass may place them.
        let segs: Vec<InstanceObservation> = segs
            .into_iter()
            .filter(|s| {
                self.params.classes.contains(&s.class_id)
                    && s.score >= self.params.min_score
                    && s.centroid
                        .is_none_or(|c| (c - cam_center).norm() <= self.params.max_range)
            })
            .collect();
        // Point ownership from the current map.
        let mut owner_hits: BTreeMap<PointId, (u32, ObjectId)> = BTreeMap::new();
        for (id, obj) in &self.objects {
            for (p, h) in point_hits(obj, map) {
                let e = owner_hits.entry(p).or_insert((0, *id));
                if h > e.0 {
                    *e = (h, *id);
                }
            }
        }
        let owner: BTreeMap<PointId, ObjectId> =
            owner_hits.into_iter().map(|(p, (_, o))| (p, o)).collect();
        // Each object's box (its last centroid if it has none) and, for a box in range, its
        // projection into the keyframe clipped to the image: both passes use them.
        let candidates: Vec<Candidate> = self
            .objects
            .values()
            .filter_map(|o| {
                let b = self.current_box(o.id, map);
                let rect = b
                    .as_ref()
                    .filter(|b| (b.center - cam_center).norm() <= self.params.max_range)
                    .and_then(|b| clipped_projection(b, &t_cw, &camera));
                let reference = match b {
                    Some(b) => Reference::Box(b),
                    None => Reference::Point(o.last_centroid?),
                };
                Some(Candidate {
                    id: o.id,
                    class_id: o.class_id,
                    reference,
                    last_track_id: o.last_track_id,
                    rect,
                })
            })
            .collect();
        let (mut matches, mut unmatched) = associate(
            &segs,
            &candidates,
            &owner,
            camera.width as f64,
            &self.params.association,
        );
        // Projection pass: unmatched instances against the boxes of the objects not matched.
        let matched: BTreeSet<ObjectId> = matches.iter().map(|m| m.object).collect();
        let projected: Vec<Projected> = candidates
            .iter()
            .filter(|c| !matched.contains(&c.id))
            .filter_map(|c| {
                Some(Projected {
                    id: c.id,
                    class_id: c.class_id,
                    rect: c.rect?,
                    reference: c.reference.clone(),
                })
            })
            .collect();
        let by_box = associate_by_projection(
            &segs,
            &unmatched,
            &projected,
            camera.width as f64,
            &self.params.association,
        );
        self.stats.projected += by_box.len() as u64;
        unmatched.retain(|i| !by_box.iter().any(|m| m.instance == *i));
        matches.extend(by_box);
        matches.sort_by_key(|m| m.instance);
        let mut gained: BTreeSet<ObjectId> = BTreeSet::new();
        for m in &matches {
            let s = &segs[m.instance];
            let obj = self.objects.get_mut(&m.object).expect("candidate exists");
            obj.observations.insert(kf, observation(s, frame_id));
            obj.last_seen = seq;
            obj.last_track_id = s.track_id;
            if s.centroid.is_some() {
                obj.last_centroid = s.centroid;
            }
            gained.insert(m.object);
            self.stats.associated += 1;
        }
        for &i in &unmatched {
            let s = &segs[i];
            if s.positions.len() < self.params.min_new_points {
                continue;
            }
            let id = self.next_id;
            self.next_id += 1;
            let mut observations = BTreeMap::new();
            observations.insert(kf, observation(s, frame_id));
            self.objects.insert(
                id,
                Object {
                    id,
                    class_id: s.class_id,
                    state: ObjectState::Tentative,
                    observations,
                    created_at: seq,
                    last_seen: seq,
                    init_box: None,
                    points: Vec::new(),
                    fit: None,
                    last_track_id: s.track_id,
                    last_centroid: s.centroid,
                    pending: None,
                    published: None,
                    mesh_published: None,
                },
            );
            self.stats.created += 1;
            report.created.push(id);
            gained.insert(id);
        }
        let seg_of: BTreeMap<ObjectId, &InstanceObservation> = matches
            .iter()
            .map(|m| (m.object, &segs[m.instance]))
            .chain(
                report
                    .created
                    .iter()
                    .zip(
                        unmatched
                            .iter()
                            .filter(|&&i| segs[i].positions.len() >= self.params.min_new_points),
                    )
                    .map(|(&id, &i)| (id, &segs[i])),
            )
            .collect();
        let confirmed_before: BTreeSet<ObjectId> = self
            .objects
            .values()
            .filter(|o| o.state == ObjectState::Confirmed)
            .map(|o| o.id)
            .collect();
        for &id in &gained {
            self.refresh(id, map, &camera, seg_of.get(&id).copied());
        }
        // Merge duplicates: an object that gained an observation against every other.
        let touched: Vec<ObjectId> = gained.iter().copied().collect();
        for a in touched {
            if !self.objects.contains_key(&a) {
                continue;
            }
            let others: Vec<ObjectId> = self.objects.keys().copied().filter(|&b| b != a).collect();
            for b in others {
                if !self.objects.contains_key(&a) || !self.objects.contains_key(&b) {
                    continue;
                }
                if self.duplicates(a, b, map) {
                    let (keep, gone) = (a.min(b), a.max(b));
                    self.merge(keep, gone, map);
                    self.refresh(keep, map, &camera, None);
                    report.merged.push((gone, keep));
                    gained.insert(keep);
                }
            }
        }
        // Objects confirmed now claim what earlier keyframes saw of them (see
        // `back_associate`).
        let newly: Vec<ObjectId> = self
            .objects
            .values()
            .filter(|o| o.state == ObjectState::Confirmed && !confirmed_before.contains(&o.id))
            .map(|o| o.id)
            .collect();
        for id in newly {
            if self.back_associate(id, map, &camera) > 0 {
                self.refresh(id, map, &camera, None);
            }
        }
        // Drop tentative objects unseen for too long.
        let stale: Vec<ObjectId> = self
            .objects
            .values()
            .filter(|o| {
                o.state == ObjectState::Tentative && seq - o.last_seen >= self.params.drop_after
            })
            .map(|o| o.id)
            .collect();
        for id in stale {
            self.objects.remove(&id);
            self.scheduler.forget(id);
            map.remove_object(id);
            self.stats.dropped += 1;
            report.dropped.push(id);
        }
        // Jobs: objects that gained observations, and dirty ones whose job came back.
        let mut want: BTreeSet<ObjectId> = gained
            .iter()
            .copied()
            .filter(|id| self.objects.contains_key(id))
            .collect();
        want.extend(self.scheduler.dirty_idle());
        for id in want {
            let Some(o) = self.objects.get(&id) else {
                continue;
            };
            if o.state == ObjectState::Tentative || o.points.len() < self.params.min_points {
                continue;
            }
            let Some((revision, worker)) = self.scheduler.request(id) else {
                continue;
            };
            match self.build_job(id, revision, worker, map, &camera) {
                Some(job) => {
                    self.stats.jobs += 1;
                    report.jobs.push(job);
                }
                None => {
                    // Nothing to fit after all (no usable view): not outstanding.
                    let _ = self.scheduler.accept(JobKey {
                        object_id: id,
                        revision,
                    });
                }
            }
        }
        self.prune_records(map, kf);
        Ok(report)
    }

    /// A newly confirmed object's earlier sightings: the instances of the kept keyframes it
    /// has no observation in (typically before its first one, when a partly hidden vehicle had
    /// too few depth-consistent points to start an object), that no object holds, are
    /// segmented again against the current map (local mapping has added points since) and the
    /// best one per keyframe joins the object when the association's vote test passes against
    /// the object's points or its centroid is within `near` of the object's box, ranked as in
    /// the first association pass (votes, proximity, 2D overlap with the object's box projected
    /// into that keyframe). Returns how many observations were added.
    fn back_associate(&mut self, id: ObjectId, map: &Map, camera: &StereoCamera) -> usize {
        let Some(b) = self.current_box(id, map) else {
            return 0;
        };
        let assigned: BTreeSet<(KfId, usize)> = self
            .objects
            .values()
            .flat_map(|o| o.observations.iter().map(|(k, ob)| (*k, ob.index)))
            .collect();
        let obj = &self.objects[&id];
        let mine: BTreeSet<PointId> = obj.points.iter().copied().collect();
        let a = &self.params.association;
        let mut found: Vec<(KfId, InstanceObservation, u64)> = Vec::new();
        for (kf, rec) in &self.records {
            if obj.observations.contains_key(kf) || !map.keyframes.contains_key(kf) {
                continue;
            }
            let segs = segment_keyframe(map, *kf, camera, &rec.instances, &self.params.segment);
            let rect = clipped_projection(&b, &map.keyframes[kf].t_cw, camera);
            let best = segs
                .into_iter()
                .filter(|s| {
                    s.class_id == obj.class_id
                        && s.score >= self.params.min_score
                        && !assigned.contains(&(*kf, s.index))
                })
                .filter_map(|s| {
                    let votes = s.points.iter().filter(|p| mine.contains(p)).count();
                    let d = s.centroid.map_or(f64::INFINITY, |c| b.distance(&c));
                    let by_votes = votes >= a.min_votes
                        && 2 * votes >= s.points.len()
                        && d <= a.max_vote_distance;
                    let by_near = a.near_enough(d, s.positions.len());
                    let overlap = rect.map_or(0.0, |r| {
                        rect_overlap(&s.bbox.map(|x| x as f64), &r, camera.width as f64)
                    });
                    (by_votes || by_near).then(|| (a.score(votes, d, overlap, false), s))
                })
                .max_by(|x, y| x.0.total_cmp(&y.0).then(y.1.index.cmp(&x.1.index)));
            if let Some((_, s)) = best {
                found.push((*kf, s, rec.frame_id));
            }
        }
        let n = found.len();
        let obj = self.objects.get_mut(&id).unwrap();
        for (kf, s, frame_id) in found {
            obj.observations.insert(kf, observation(&s, frame_id));
        }
        self.stats.back_associated += n as u64;
        n
    }

    /// Recomputes an object's points and (before its first fit) its box; confirms it.
    fn refresh(
        &mut self,
        id: ObjectId,
        map: &mut Map,
        camera: &StereoCamera,
        latest: Option<&InstanceObservation>,
    ) {
        let q = self.params.q.max(1);
        let Some(obj) = self.objects.get(&id) else {
            return;
        };
        let hits = point_hits(obj, map);
        let mut cand: Vec<PointId> = hits
            .iter()
            .filter(|(_, h)| **h >= 2)
            .map(|(p, _)| *p)
            .collect();
        let fitted = obj.fit.is_some();
        let views = self.box_views(obj, map, camera, q);
        let newest = obj
            .observations
            .keys()
            .rev()
            .find(|k| map.keyframes.contains_key(k))
            .copied();
        let mut new_box = obj.init_box;
        if !fitted && let Some(newest) = newest {
            // Points for the box: the object's points, or the newest instance's consistent
            // points while it has too few.
            let mut pts: Vec<Vector3<f64>> = cand.iter().map(|p| map.points[p].pos).collect();
            if pts.len() < self.params.min_points
                && let Some(s) = latest
            {
                pts = s.positions.clone();
            }
            pts = robust_footprint(&pts, 3.5);
            let t_wc = map.keyframes[&newest].pose_wc();
            let prior_plane = Plane::below_camera(&t_wc, self.params.ground.camera_height);
            let center = if pts.is_empty() {
                t_wc.translation.vector
            } else {
                pts.iter().sum::<Vector3<f64>>() / pts.len() as f64
            };
            let background = self.background_points(obj, map, q);
            let (ground, _) =
                estimate_ground(&background, &center, &prior_plane, &self.params.ground);
            let hint = t_wc.rotation * Vector3::z();
            let prior = ClassPrior::for_class(obj.class_id);
            if let Ok(r) = init_box(&pts, &views, &ground, &prior, &hint, &self.params.init) {
                new_box = Some(r.bbox);
            }
            if let Some(c) = self.init_capture.as_mut() {
                c.push((
                    id,
                    newest,
                    InitInputs {
                        points: pts,
                        views: views.clone(),
                        ground,
                        prior,
                        heading_hint: hint,
                    },
                ));
            }
        }
        let reference = if fitted {
            self.current_box(id, map)
        } else {
            new_box
        };
        if let Some(b) = reference {
            cand.retain(|p| b.contains(&map.points[p].pos, self.params.point_margin));
            // A vehicle passing close is often seen well in only one keyframe: complete a
            // short point set with the newest instance's depth-consistent points in the box.
            if cand.len() < self.params.min_points
                && let Some(s) = latest
            {
                let mut set: BTreeSet<PointId> = cand.iter().copied().collect();
                set.extend(s.points.iter().copied().filter(|p| {
                    map.points
                        .get(p)
                        .is_some_and(|mp| b.contains(&mp.pos, self.params.point_margin))
                }));
                cand = set.into_iter().collect();
            }
        }
        let obj = self.objects.get_mut(&id).unwrap();
        obj.points = cand;
        obj.init_box = new_box;
        if obj.state == ObjectState::Tentative
            && obj.observations.len() >= self.params.min_keyframes
            && obj.points.len() >= self.params.min_points
            && obj.init_box.is_some()
        {
            obj.state = ObjectState::Confirmed;
            self.stats.confirmed += 1;
        }
        // Confirmed objects without a fit: their node is the box (moved by loop closing).
        if obj.state == ObjectState::Confirmed
            && obj.fit.is_none()
            && let (Some(b), Some(anchor)) = (obj.init_box, newest)
        {
            map.set_object(
                id,
                ObjectNode {
                    t_wo: b.pose(),
                    scale: normalisation_scale(&b.dimensions),
                    anchor,
                    measurements: BTreeMap::new(),
                    revision: 0,
                },
            );
        }
    }

    /// The 2D evidence of an object's Q newest views for the box fit.
    fn box_views(&self, obj: &Object, map: &Map, camera: &StereoCamera, q: usize) -> Vec<BoxView> {
        let mut out = Vec::new();
        for (kf, o) in obj.observations.iter().rev() {
            if out.len() >= q {
                break;
            }
            // Views placed by their projected box alone (slivers at the image border) leave
            // the box alone: their edges bound the visible part, not the vehicle.
            let (Some(k), Some(_)) = (map.keyframes.get(kf), o.window) else {
                continue;
            };
            let b = o.bbox.map(|v| v as f64);
            let mut edges = BoxView::untruncated_edges(&b, camera, 2.0);
            if let Some(rec) = self.records.get(kf) {
                let mine = rec.depths.get(o.index).copied().flatten();
                for (j, other) in rec.instances.iter().enumerate() {
                    if j == o.index || !valid_box(&other.bbox) {
                        continue;
                    }
                    let ob = other.bbox.map(|v| v as f64);
                    if !rec.nearer(j, mine) {
                        continue;
                    }
                    let tol = 3.0;
                    let v_overlap = ob[3] > b[1] && ob[1] < b[3];
                    let h_overlap = ob[2] > b[0] && ob[0] < b[2];
                    let touches = |x: f64, lo: f64, hi: f64| x >= lo - tol && x <= hi + tol;
                    if v_overlap && touches(b[0], ob[0], ob[2]) {
                        edges[0] = false;
                    }
                    if v_overlap && touches(b[2], ob[0], ob[2]) {
                        edges[2] = false;
                    }
                    if h_overlap && touches(b[1], ob[1], ob[3]) {
                        edges[1] = false;
                    }
                    if h_overlap && touches(b[3], ob[1], ob[3]) {
                        edges[3] = false;
                    }
                }
            }
            out.push(BoxView {
                t_cw: k.t_cw,
                camera: *camera,
                bbox: b,
                edges,
            });
        }
        out
    }

    /// Map points of an object's Q newest keyframes that lie in no instance mask.
    fn background_points(&self, obj: &Object, map: &Map, q: usize) -> Vec<Vector3<f64>> {
        let mut seen = BTreeSet::new();
        let mut out = Vec::new();
        for kf in obj.observations.keys().rev().take(q) {
            let Some(k) = map.keyframes.get(kf) else {
                continue;
            };
            for (i, kp) in k.keypoints.iter().enumerate() {
                if kp.instance != 0 {
                    continue;
                }
                if let Some(Some(p)) = k.points.get(i)
                    && seen.insert(*p)
                    && let Some(mp) = map.points.get(p)
                {
                    out.push(mp.pos);
                }
            }
        }
        out
    }

    /// Whether two objects are one vehicle: same class, never seen in the same keyframe, and
    /// their boxes overlap (bird's-eye IoU above `merge_iou`, or one's centre inside the other).
    fn duplicates(&self, a: ObjectId, b: ObjectId, map: &Map) -> bool {
        let (oa, ob) = (&self.objects[&a], &self.objects[&b]);
        if oa.class_id != ob.class_id {
            return false;
        }
        if oa
            .observations
            .keys()
            .any(|k| ob.observations.contains_key(k))
        {
            return false;
        }
        let (Some(ba), Some(bb)) = (self.current_box(a, map), self.current_box(b, map)) else {
            return false;
        };
        let down = ba.rotation * Vector3::y();
        let (bev, _) = overlap(&ba, &bb, &down);
        bev > self.params.merge_iou || ba.contains(&bb.center, 0.0) || bb.contains(&ba.center, 0.0)
    }

    /// Merges object `gone` into `keep`.
    fn merge(&mut self, keep: ObjectId, gone: ObjectId, map: &mut Map) {
        let Some(g) = self.objects.remove(&gone) else {
            return;
        };
        self.scheduler.forget(gone);
        let gone_node = map.remove_object(gone);
        self.stats.merged += 1;
        let k = self.objects.get_mut(&keep).unwrap();
        for (kf, o) in &g.observations {
            k.observations.entry(*kf).or_insert_with(|| o.clone());
        }
        if g.last_seen > k.last_seen {
            k.last_seen = g.last_seen;
            k.last_track_id = g.last_track_id;
            k.last_centroid = g.last_centroid;
        }
        k.state = k.state.max(g.state).min(ObjectState::Fitted);
        if k.fit.is_none() && g.fit.is_some() {
            k.fit = g.fit.clone();
            if let Some(n) = gone_node {
                map.set_object(keep, n);
            }
        }
        let mut pts: BTreeSet<PointId> = k.points.iter().copied().collect();
        pts.extend(g.points.iter().copied());
        k.points = pts.into_iter().collect();
        if g.published.is_some() {
            self.removed.insert(gone, g);
        }
    }

    fn prune_records(&mut self, map: &Map, current: KfId) {
        let q = self.params.q.max(1);
        let mut keep: BTreeSet<KfId> = BTreeSet::new();
        keep.insert(current);
        // The newest 2 Q keyframes, for the back-association of objects confirmed later.
        keep.extend(self.records.keys().rev().take(2 * q));
        for o in self.objects.values() {
            keep.extend(
                o.observations
                    .keys()
                    .rev()
                    .filter(|k| map.keyframes.contains_key(k))
                    .take(q),
            );
            if let Some(p) = &o.pending {
                keep.extend(p.views.iter().map(|v| v.0));
            }
        }
        self.records.retain(|k, _| keep.contains(k));
    }

    fn build_job(
        &mut self,
        id: ObjectId,
        revision: u32,
        worker: u32,
        map: &Map,
        camera: &StereoCamera,
    ) -> Option<ShapeJob> {
        let q = self.params.q.max(1);
        let bbox = self.current_box(id, map)?;
        let init_pose = self.current_pose(id, map)?;
        let obj = &self.objects[&id];
        // The Q most recent views not mostly hidden by nearer instances, with their
        // occluders.
        let max_hidden = self.params.max_occluded_fraction;
        let mut chosen: Vec<(&KfId, &Observation, &Detection, Option<RleMask>)> = obj
            .observations
            .iter()
            .rev()
            .filter(|(k, _)| map.keyframes.contains_key(k))
            .filter_map(|(k, o)| {
                let rec = self.records.get(k)?;
                let det = rec.instances.get(o.index)?;
                let (occluders, hidden) = rec.occlusion(o.index, camera.width, camera.height);
                (hidden <= max_hidden).then_some((k, o, det, occluders))
            })
            .take(q)
            .collect();
        chosen.reverse();
        let mut views = Vec::new();
        let mut pending_views = Vec::new();
        for (kf, o, det, occluders) in chosen {
            let k = &map.keyframes[kf];
            let rec = &self.records[kf];
            let t_wc = k.pose_wc();
            let mut depths = Vec::new();
            for &i in &o.keypoints {
                let kp = &k.keypoints[i];
                if !kp.has_depth() {
                    continue;
                }
                let pc = camera.backproject(kp.x as f64, kp.y as f64, kp.depth as f64);
                let pw = (t_wc * Point3::from(pc)).coords;
                if bbox.contains(&pw, self.params.point_margin) {
                    depths.push([kp.x, kp.y, kp.depth]);
                }
            }
            views.push(ShapeView {
                frame_id: rec.frame_id,
                pose_wc: t_wc,
                camera: *camera,
                bbox: det.bbox,
                mask: det.mask.clone(),
                occluders: det.mask.as_ref().and(occluders),
                depths,
            });
            pending_views.push((*kf, k.t_cw));
        }
        if views.is_empty() {
            return None;
        }
        // Points erased since the object's last refresh (culled or fused by local mapping)
        // are left out.
        let points: Vec<Vector3<f64>> = obj
            .points
            .iter()
            .filter_map(|p| map.points.get(p).map(|mp| mp.pos))
            .collect();
        let job = ShapeJob {
            object_id: id,
            revision,
            worker,
            config: self.params.config,
            class_id: obj.class_id,
            init_pose,
            dimensions: bbox.dimensions,
            init_code: obj
                .fit
                .as_ref()
                .map(|f| f.code_w.clone())
                .unwrap_or_default(),
            points,
            views,
            max_iterations: self.params.max_iterations,
            seed: id.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ revision as u64,
        };
        let n_points = job.points.len();
        self.objects.get_mut(&id).unwrap().pending = Some(PendingJob {
            revision,
            views: pending_views,
            n_points,
            job: job.clone(),
        });
        Some(job)
    }

    /// Applies a shape result (between frames; see [`crate::schedule`] for when). A result that
    /// answers no outstanding job is an error and changes nothing; one whose fit is unusable
    /// is [`Applied::Rejected`] with the reason (counted).
    pub fn apply_result(&mut self, map: &mut Map, r: &ShapeResult) -> Result<Applied, ObjectError> {
        if let Err(e) = self.scheduler.accept(r.key()) {
            self.stats.stale_results += 1;
            return Err(e.into());
        }
        let Some(obj) = self.objects.get_mut(&r.object_id) else {
            self.stats.stale_results += 1;
            return Err(StaleResult::NotOutstanding {
                object: r.object_id,
                revision: r.revision,
            }
            .into());
        };
        let pending = obj.pending.take().filter(|p| p.revision == r.revision);
        let reject = |stats: &mut ObjectStats, reason: String| {
            stats.fits_rejected += 1;
            Ok(Applied::Rejected { reason })
        };
        if !r.status.usable() {
            let reason = format!(
                "object {} revision {}: fit {:?}{}{}",
                r.object_id,
                r.revision,
                r.status,
                if r.reason.is_empty() { "" } else { ": " },
                r.reason
            );
            return reject(&mut self.stats, reason);
        }
        let pose_ok = r
            .pose
            .isometry
            .translation
            .vector
            .iter()
            .all(|v| v.is_finite())
            && r.pose
                .isometry
                .rotation
                .coords
                .iter()
                .all(|v| v.is_finite())
            && r.pose.scaling().is_finite()
            && r.pose.scaling() > 0.0;
        let dims_ok = r.dimensions.iter().all(|v| v.is_finite() && *v > 0.0);
        if !pose_ok || !dims_ok {
            return reject(
                &mut self.stats,
                format!(
                    "object {} revision {}: non-finite or non-positive pose or dimensions",
                    r.object_id, r.revision
                ),
            );
        }
        let prior = ClassPrior::for_class(obj.class_id);
        let k = self.params.max_dimension_sigmas;
        if (0..3).any(|a| (r.dimensions[a] - prior.mean[a]).abs() > k * prior.sigma[a]) {
            return reject(
                &mut self.stats,
                format!(
                    "object {} revision {}: fitted dimensions {:.2} x {:.2} x {:.2} m leave the \
                     class prior {:.2} x {:.2} x {:.2} m by more than {k} sigma",
                    r.object_id,
                    r.revision,
                    r.dimensions.x,
                    r.dimensions.y,
                    r.dimensions.z,
                    prior.mean.x,
                    prior.mean.y,
                    prior.mean.z
                ),
            );
        }
        let Some(pending) = pending else {
            return reject(
                &mut self.stats,
                format!(
                    "object {} revision {}: no record of its job",
                    r.object_id, r.revision
                ),
            );
        };
        let t_wo_fit = r.pose.isometry;
        // Re-expressed through the newest view's keyframe if local BA moved it since.
        let anchor = pending
            .views
            .iter()
            .rev()
            .find(|(k, _)| map.keyframes.contains_key(k))
            .copied();
        let (anchor_kf, t_wo_now) = match anchor {
            Some((k, t_cw_job)) => (
                k,
                nfslam_geometry::lie::renormalize(
                    &(map.keyframes[&k].t_cw.inverse() * t_cw_job * t_wo_fit),
                ),
            ),
            None => match obj.observations.keys().next_back() {
                Some(&k) => (k, t_wo_fit),
                None => {
                    return reject(
                        &mut self.stats,
                        format!("object {} has no keyframe left", r.object_id),
                    );
                }
            },
        };
        let live: Vec<(KfId, Se3)> = pending
            .views
            .iter()
            .filter(|(k, _)| map.keyframes.contains_key(k))
            .copied()
            .collect();
        let mut measurements = BTreeMap::new();
        let info = rigid_information(&r.information, &t_wo_fit.translation.vector)
            .and_then(|i| calibrate(&i, pending.n_points, r.final_cost, &self.params.information));
        if let Some(info) = info {
            let per = per_view_information(&info, &t_wo_fit, live.len());
            for (k, t_cw_job) in &live {
                measurements.insert(
                    *k,
                    ObjectMeasurement {
                        t_co: t_cw_job * t_wo_fit,
                        information: per,
                    },
                );
            }
        }
        let n_meas = measurements.len();
        map.set_object(
            r.object_id,
            ObjectNode {
                t_wo: t_wo_now,
                scale: r.pose.scaling(),
                anchor: anchor_kf,
                measurements,
                revision: 0,
            },
        );
        obj.fit = Some(AppliedFit {
            revision: r.revision,
            code_w: r.code_w.clone(),
            code_z: r.code_z.clone(),
            dimensions: r.dimensions,
            mesh_vertices: r.mesh_vertices.clone(),
            mesh_triangles: r.mesh_triangles.clone(),
            status: r.status,
            final_cost: r.final_cost,
            measurements: n_meas,
        });
        obj.state = ObjectState::Fitted;
        self.stats.fits_applied += 1;
        Ok(Applied::Fitted {
            measurements: n_meas,
        })
    }

    /// Every published object that changed since the last call (and the Removed update of
    /// every published object that was merged away), by id. Tentative objects are internal
    /// and never published.
    pub fn take_updates(&mut self, map: &Map) -> Vec<ObjectUpdate> {
        let mut out = Vec::new();
        let removed = std::mem::take(&mut self.removed);
        let mut ids: Vec<ObjectId> = self
            .objects
            .values()
            .filter(|o| o.state != ObjectState::Tentative)
            .map(|o| o.id)
            .collect();
        ids.extend(removed.keys().copied());
        ids.sort_unstable();
        for id in ids {
            if let Some(g) = removed.get(&id) {
                let last = g.published.clone().expect("removed objects were published");
                out.push(ObjectUpdate {
                    object_id: id,
                    class_id: g.class_id,
                    state: ObjectState::Removed,
                    pose: last.pose,
                    dimensions: last.dimensions,
                    code_w: Vec::new(),
                    mesh_vertices: Vec::new(),
                    mesh_triangles: Vec::new(),
                    observations: last.observations,
                    fit_revision: last.fit_revision,
                });
                continue;
            }
            let (Some(pose), Some(b)) = (self.current_pose(id, map), self.current_box(id, map))
            else {
                continue;
            };
            let obj = &self.objects[&id];
            let observations: Vec<u64> = obj
                .observations
                .keys()
                .filter(|k| map.keyframes.contains_key(k))
                .copied()
                .collect();
            let now = PublishedState {
                state: obj.state,
                pose,
                dimensions: b.dimensions,
                observations,
                fit_revision: obj.fit.as_ref().map(|f| f.revision),
            };
            if obj.published.as_ref() == Some(&now) {
                continue;
            }
            let mesh_new = obj
                .fit
                .as_ref()
                .is_some_and(|f| Some(f.revision) != obj.mesh_published);
            let (mv, mt) = match (&obj.fit, mesh_new) {
                (Some(f), true) => (f.mesh_vertices.clone(), f.mesh_triangles.clone()),
                _ => (Vec::new(), Vec::new()),
            };
            out.push(ObjectUpdate {
                object_id: id,
                class_id: obj.class_id,
                state: now.state,
                pose: now.pose,
                dimensions: now.dimensions,
                code_w: obj
                    .fit
                    .as_ref()
                    .map(|f| f.code_w.clone())
                    .unwrap_or_default(),
                mesh_vertices: mv,
                mesh_triangles: mt,
                observations: now.observations.clone(),
                fit_revision: now.fit_revision,
            });
            let obj = self.objects.get_mut(&id).unwrap();
            if mesh_new {
                obj.mesh_published = obj.fit.as_ref().map(|f| f.revision);
            }
            obj.published = Some(now);
        }
        out
    }
}

/// A box projected into a keyframe and clipped to the image, `[u0, v0, u1, v1]` (`None` when
/// not wholly in front of the camera or outside the image).
fn clipped_projection(b: &Box3, t_cw: &Se3, camera: &StereoCamera) -> Option<[f64; 4]> {
    let (w, h) = (camera.width as f64 - 1.0, camera.height as f64 - 1.0);
    let r = project_box(b, t_cw, camera)?;
    let r = [r[0].max(0.0), r[1].max(0.0), r[2].min(w), r[3].min(h)];
    (r[2] > r[0] && r[3] > r[1]).then_some(r)
}

fn observation(s: &InstanceObservation, frame_id: u64) -> Observation {
    Observation {
        index: s.index,
        frame_id,
        bbox: s.bbox,
        track_id: s.track_id,
        keypoints: s.keypoints.clone(),
        window: s.window,
    }
}

/// Points within `radius` of their coordinate-wise median: drops the few background points a
/// mask edge lets through.
fn robust_footprint(pts: &[Vector3<f64>], radius: f64) -> Vec<Vector3<f64>> {
    if pts.len() < 3 {
        return pts.to_vec();
    }
    let med = |k: usize| {
        let mut v: Vec<f64> = pts.iter().map(|p| p[k]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let m = Vector3::new(med(0), med(1), med(2));
    pts.iter()
        .filter(|p| (*p - m).norm() <= radius)
        .copied()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::box3d::project_box;
    use nfslam_slam::frame::{Grid, Keypoint, ScalePyramid};
    use nfslam_slam::map::KeyFrame;
    use nfslam_vision::rle::RleMask;

    /// A keyframe's pose and the world points it sees: (index, position, on the car).
    type Frame = (Se3, Vec<(usize, Vector3<f64>, bool)>);

    struct World {
        map: Map,
        cam: StereoCamera,
        truth: Box3,
        /// Per keyframe to come: pose and the world points it sees (index, position, car?).
        frames: Vec<Frame>,
        ids: BTreeMap<usize, PointId>,
    }

    /// A car parked 4 m to the right, its left side and rear sampled as surface points, a road
    /// 1.65 m below the camera; keyframes every 3 m.
    fn world() -> World {
        let cam = StereoCamera::kitti_00();
        let truth = Box3::from_axes(
            Vector3::new(4.0, 1.65 - 0.75, 20.0),
            Vector3::z(),
            Vector3::y(),
            Vector3::new(4.5, 1.5, 1.8),
        )
        .unwrap();
        let mut pts: Vec<(Vector3<f64>, bool)> = Vec::new();
        for i in 0..9 {
            for j in 0..5 {
                // Left side (x = 3.1) and rear (z = 17.75).
                pts.push((
                    Vector3::new(3.1, 0.3 + 0.25 * j as f64, 18.0 + 0.5 * i as f64),
                    true,
                ));
                if i < 4 {
                    pts.push((
                        Vector3::new(3.3 + 0.4 * i as f64, 0.3 + 0.25 * j as f64, 17.75),
                        true,
                    ));
                }
            }
        }
        for i in 0..13 {
            for j in 0..36 {
                pts.push((Vector3::new(-6.0 + i as f64, 1.65, 5.0 + j as f64), false));
            }
        }
        let frames = (0..6)
            .map(|k| {
                let t_wc = Se3::translation(0.0, 0.0, 3.0 * k as f64);
                let t_cw = t_wc.inverse();
                let seen = pts
                    .iter()
                    .enumerate()
                    .filter_map(|(i, (p, car))| {
                        let c = t_cw * Point3::from(*p);
                        let z = cam.project(&c.coords)?;
                        (cam.contains(z.u_left, z.v) && c.z < 45.0).then_some((i, *p, *car))
                    })
                    .collect();
                (t_wc, seen)
            })
            .collect();
        World {
            map: Map::default(),
            cam,
            truth,
            frames,
            ids: BTreeMap::new(),
        }
    }

    impl World {
        /// Adds keyframe `k` with its points and returns it with its detection.
        fn keyframe(&mut self, k: usize) -> (KfId, Vec<Detection>) {
            let (t_wc, seen) = self.frames[k].clone();
            let t_cw = t_wc.inverse();
            let mut kps = Vec::new();
            for (i, p, car) in &seen {
                let c = t_cw * Point3::from(*p);
                let z = self.cam.project(&c.coords).unwrap();
                let mut descriptor = [0u8; 32];
                descriptor[..8].copy_from_slice(&(*i as u64).to_le_bytes());
                kps.push(Keypoint {
                    x: z.u_left as f32,
                    y: z.v as f32,
                    octave: 0,
                    angle: 0.0,
                    response: 1.0,
                    descriptor,
                    u_right: z.u_right as f32,
                    depth: c.z as f32,
                    instance: u32::from(*car),
                });
            }
            let grid = Grid::new(&self.cam, &kps);
            let kf = self
                .map
                .add_keyframe(KeyFrame::new(k as u64 * 3, 0, t_cw, kps, grid));
            let pyr = ScalePyramid::default();
            for (idx, (i, p, _)) in seen.iter().enumerate() {
                match self.ids.get(i) {
                    Some(&pid) => self.map.add_observation(pid, kf, idx),
                    None => {
                        let pid = self.map.add_point(*p, kf, idx, &pyr);
                        self.ids.insert(*i, pid);
                    }
                }
            }
            self.map.update_connections(kf);
            let r = project_box(&self.truth, &t_cw, &self.cam).unwrap();
            let (w, h) = (self.cam.width, self.cam.height);
            let bbox = [
                r[0].max(0.0) as f32,
                r[1].max(0.0) as f32,
                r[2].min(w as f64 - 1.0) as f32,
                r[3].min(h as f64 - 1.0) as f32,
            ];
            let mut bm = vec![0u8; (w * h) as usize];
            for y in bbox[1] as u32..=bbox[3] as u32 {
                for x in bbox[0] as u32..=bbox[2] as u32 {
                    bm[(y * w + x) as usize] = 1;
                }
            }
            let det = Detection {
                class_id: 1,
                score: 1.0,
                bbox,
                mask: Some(RleMask::encode(w, h, &bm).unwrap()),
                track_id: 1001,
            };
            (kf, vec![det])
        }
    }

    fn result_for(job: &ShapeJob, truth: &Box3, status: FitStatus) -> ShapeResult {
        let mut information = [0.0; 49];
        for i in 0..7 {
            information[i * 8] = if i < 3 { 50.0 } else { 20.0 };
        }
        ShapeResult {
            object_id: job.object_id,
            revision: job.revision,
            worker: job.worker,
            config: job.config,
            code_w: vec![0.5; 16],
            code_z: vec![0.25; 16],
            pose: truth.t_world_object(),
            information,
            dimensions: truth.dimensions,
            mesh_vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            mesh_triangles: vec![[0, 1, 2]],
            initial_cost: 1.0,
            final_cost: 0.01,
            cost_surface: 0.01,
            cost_mask: 0.0,
            cost_depth: 0.0,
            cost_prior: 0.0,
            iterations: 5,
            status,
            reason: if status.usable() {
                String::new()
            } else {
                "no points".into()
            },
        }
    }

    #[test]
    fn an_object_is_confirmed_fitted_refitted_and_published() {
        let mut w = world();
        let mut om = ObjectMap::new(ObjectParams::default());
        let cam = w.cam;
        // Keyframe 0: a tentative object, nothing published, no job.
        let (kf, d) = w.keyframe(0);
        let r = om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap();
        assert_eq!(r.created, vec![0]);
        assert!(r.jobs.is_empty());
        assert!(om.take_updates(&w.map).is_empty());
        assert_eq!(om.objects()[&0].state, ObjectState::Tentative);
        // Keyframe 1: confirmed, its first job.
        let (kf, d) = w.keyframe(1);
        let r = om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap();
        assert!(r.created.is_empty(), "associated, not a new object");
        assert_eq!(om.objects()[&0].state, ObjectState::Confirmed);
        assert_eq!(r.jobs.len(), 1);
        let job = r.jobs[0].clone();
        assert_eq!((job.object_id, job.revision, job.worker), (0, 0, 0));
        assert_eq!(job.views.len(), 2);
        assert!(job.points.len() >= 8, "{} points", job.points.len());
        assert!(
            job.views
                .iter()
                .all(|v| v.mask.is_some() && !v.depths.is_empty())
        );
        assert!(job.init_code.is_empty());
        // The initial box is close to the truth and the job carries it.
        let b = om.current_box(0, &w.map).unwrap();
        let (_, iou) = overlap(&b, &w.truth, &Vector3::y());
        assert!(iou > 0.6, "initial IoU {iou}: {b:?}");
        assert!((job.init_pose.scaling() - normalisation_scale(&b.dimensions)).abs() < 1e-12);
        let u = om.take_updates(&w.map);
        assert_eq!(u.len(), 1);
        assert_eq!(u[0].state, ObjectState::Confirmed);
        assert!(u[0].mesh_vertices.is_empty() && u[0].fit_revision.is_none());
        assert!(om.take_updates(&w.map).is_empty(), "nothing changed");
        // Keyframe 2: new observations while the job is out: no second job.
        let (kf, d) = w.keyframe(2);
        let r = om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap();
        assert!(r.jobs.is_empty());
        assert!(om.due().is_empty(), "issued at keyframe 2, due at 4");
        let (kf, d) = w.keyframe(3);
        om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap();
        assert_eq!(om.due(), vec![job.key()]);
        // A restarted worker 0 gets the job again, as issued; worker 1 holds none.
        let again = om.resend(0);
        assert_eq!(again.len(), 1);
        assert_eq!(again[0].key(), job.key());
        assert_eq!(again[0].points, job.points);
        assert_eq!(again[0].seed, job.seed);
        assert!(om.resend(1).is_empty());
        // The result: fitted, a node with one measurement per view in the joint graph.
        let res = result_for(&job, &w.truth, FitStatus::Converged);
        let a = om.apply_result(&mut w.map, &res).unwrap();
        assert_eq!(a, Applied::Fitted { measurements: 2 });
        assert!(om.resend(0).is_empty(), "answered jobs are not resent");
        let node = &w.map.objects[&0];
        assert_eq!(node.measurements.len(), 2);
        assert!((node.scale - res.pose.scaling()).abs() < 1e-12);
        assert!((node.t_wo.translation.vector - w.truth.center).norm() < 1e-9);
        let u = om.take_updates(&w.map);
        assert_eq!(u.len(), 1);
        assert_eq!(u[0].state, ObjectState::Fitted);
        assert_eq!(u[0].fit_revision, Some(0));
        assert_eq!(u[0].mesh_triangles, vec![[0, 1, 2]]);
        // The same result again is stale.
        assert!(matches!(
            om.apply_result(&mut w.map, &res),
            Err(ObjectError::Stale(_))
        ));
        // Keyframe 4: the dirty object gets its second job, warm started.
        let (kf, d) = w.keyframe(4);
        let r = om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap();
        assert_eq!(r.jobs.len(), 1);
        let job2 = r.jobs[0].clone();
        assert_eq!(job2.revision, 1);
        assert_eq!(job2.init_code, vec![0.5; 16]);
        assert_eq!(job2.views.len(), 5);
        // An unusable result is rejected with its reason; the object keeps its fit.
        let bad = result_for(&job2, &w.truth, FitStatus::InvalidInput);
        match om.apply_result(&mut w.map, &bad).unwrap() {
            Applied::Rejected { reason } => assert!(reason.contains("no points"), "{reason}"),
            other => panic!("{other:?}"),
        }
        assert_eq!(om.objects()[&0].state, ObjectState::Fitted);
        assert_eq!(om.objects()[&0].fit.as_ref().unwrap().revision, 0);
        let s = om.stats();
        assert_eq!(
            (s.jobs, s.fits_applied, s.fits_rejected, s.stale_results),
            (2, 1, 1, 1)
        );
        // The mesh is not sent again while unchanged.
        let (kf, d) = w.keyframe(5);
        let r = om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap();
        for u in om.take_updates(&w.map) {
            assert!(u.mesh_vertices.is_empty());
        }
        // A fit whose scale ran off (an 8.6 m car) is rejected; the object keeps its fit.
        assert_eq!(r.jobs.len(), 1);
        let mut big = result_for(&r.jobs[0], &w.truth, FitStatus::Converged);
        big.dimensions = Vector3::new(8.6, 2.6, 3.4);
        match om.apply_result(&mut w.map, &big).unwrap() {
            Applied::Rejected { reason } => assert!(reason.contains("class prior"), "{reason}"),
            other => panic!("{other:?}"),
        }
        assert_eq!(om.objects()[&0].fit.as_ref().unwrap().revision, 0);
        assert_eq!(om.stats().fits_rejected, 2);
        // Deterministic: a second run gives the same objects, jobs and updates.
        let mut w2 = world();
        let mut om2 = ObjectMap::new(ObjectParams::default());
        let mut jobs = Vec::new();
        for k in 0..2 {
            let (kf, d) = w2.keyframe(k);
            jobs.extend(om2.on_keyframe(&mut w2.map, &cam, kf, &d).unwrap().jobs);
        }
        assert_eq!(jobs, vec![job]);
    }

    #[test]
    fn bad_instances_and_keyframes_are_reported_not_fatal() {
        let mut w = world();
        let mut om = ObjectMap::new(ObjectParams::default());
        let cam = w.cam;
        let (kf, mut d) = w.keyframe(0);
        // A NaN box, an inverted box and a mask of the wrong size next to the good instance.
        let mut nan = d[0].clone();
        nan.bbox[0] = f32::NAN;
        let mut inverted = d[0].clone();
        inverted.bbox = [50.0, 50.0, 10.0, 60.0];
        let mut small = d[0].clone();
        small.mask = Some(RleMask::encode(4, 4, &[0; 16]).unwrap());
        d.extend([nan, inverted, small]);
        let r = om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap();
        assert_eq!(r.invalid.len(), 3, "{:?}", r.invalid);
        assert!(
            r.invalid[0].1.contains("frame 0 instance 1"),
            "{}",
            r.invalid[0].1
        );
        assert!(r.invalid[2].1.contains("mask is 4x4"), "{}", r.invalid[2].1);
        assert_eq!(
            r.created,
            vec![0],
            "the good instance still makes its object"
        );
        assert_eq!(
            om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap_err(),
            ObjectError::Repeated(kf)
        );
        assert_eq!(
            om.on_keyframe(&mut w.map, &cam, 99, &d).unwrap_err(),
            ObjectError::UnknownKeyframe(99)
        );
        // No instances at all, and instances whose keypoints are missing: no objects, no panic.
        let (kf, _) = w.keyframe(1);
        let r = om.on_keyframe(&mut w.map, &cam, kf, &[]).unwrap();
        assert!(r.jobs.is_empty() && r.created.is_empty());
    }

    #[test]
    fn unseen_tentative_objects_are_dropped() {
        let mut w = world();
        let p = ObjectParams {
            drop_after: 2,
            ..Default::default()
        };
        let mut om = ObjectMap::new(p);
        let cam = w.cam;
        let (kf, d) = w.keyframe(0);
        om.on_keyframe(&mut w.map, &cam, kf, &d).unwrap();
        assert_eq!(om.objects().len(), 1);
        let (kf, _) = w.keyframe(1);
        om.on_keyframe(&mut w.map, &cam, kf, &[]).unwrap();
        let (kf, _) = w.keyframe(2);
        let r = om.on_keyframe(&mut w.map, &cam, kf, &[]).unwrap();
        assert_eq!(r.dropped, vec![0]);
        assert!(om.objects().is_empty());
        assert!(om.take_updates(&w.map).is_empty(), "never published");
    }

    /// Keyframe record of a 1241x376 image with a far car (box x 100-199, y 100-149, 5000
    /// pixels, depth 20 m) and, at `near_depth`, a car whose mask covers the columns
    /// `100..100 + hidden_cols` of its box; also a car behind it (30 m) over the whole box.
    fn occluded_record(hidden_cols: u32, near_depth: f64) -> KeyframeRecord {
        let (w, h) = (1241u32, 376u32);
        let mask_of = |f: &dyn Fn(u32, u32) -> bool| {
            let bitmap: Vec<u8> = (0..w * h).map(|i| f(i % w, i / w) as u8).collect();
            RleMask::encode(w, h, &bitmap).unwrap()
        };
        let det = |bbox: [f32; 4], mask: RleMask| Detection {
            class_id: 1,
            score: 1.0,
            bbox,
            mask: Some(mask),
            track_id: 1,
        };
        let inside =
            |x: u32, y: u32, x0: u32, x1: u32| (x0..=x1).contains(&x) && (100..150).contains(&y);
        KeyframeRecord {
            frame_id: 7,
            instances: vec![
                det(
                    [100.0, 100.0, 199.0, 149.0],
                    mask_of(&|x, y| inside(x, y, 110, 190)),
                ),
                det(
                    [40.0, 90.0, 99.0 + hidden_cols as f32, 160.0],
                    mask_of(&|x, y| {
                        (40..100 + hidden_cols).contains(&x) && (90..=160).contains(&y)
                    }),
                ),
                det(
                    [90.0, 90.0, 210.0, 160.0],
                    mask_of(&|x, y| inside(x, y, 90, 210)),
                ),
            ],
            depths: vec![Some(20.0), Some(near_depth), Some(30.0)],
        }
    }

    #[test]
    fn occluded_fraction_counts_only_nearer_instances_over_the_box() {
        // 60 of 100 columns hidden by a car 10 m nearer: 3000 of 5000 pixels, over the bound.
        let (mask, f) = occluded_record(60, 10.0).occlusion(0, 1241, 376);
        assert!((f - 0.6).abs() < 1e-12, "{f}");
        assert!(f > ObjectParams::default().max_occluded_fraction);
        let mask = mask.unwrap();
        assert!(mask.contains(159, 120) && !mask.contains(160, 120) && !mask.contains(50, 120));
        // 15 columns: 0.15, kept.
        let (_, f) = occluded_record(15, 10.0).occlusion(0, 1241, 376);
        assert!((f - 0.15).abs() < 1e-12, "{f}");
        assert!(f <= ObjectParams::default().max_occluded_fraction);
        // The same car only 0.3 m nearer does not occlude (nor does the one behind).
        let (mask, f) = occluded_record(60, 19.7).occlusion(0, 1241, 376);
        assert!(mask.is_none() && f == 0.0);
        // The far car hides nothing of the nearer one: it is behind.
        let (_, f) = occluded_record(60, 10.0).occlusion(1, 1241, 376);
        assert_eq!(f, 0.0);
    }
}
