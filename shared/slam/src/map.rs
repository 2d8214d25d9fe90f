//! The map: keyframes, map points, covisibility graph and spanning tree, in ordered containers.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use nalgebra::Vector3;
use nfslam_geometry::Se3;

use crate::frame::{Descriptor, Grid, Keypoint, ScalePyramid, hamming};
use crate::object_nodes::{ObjectId, ObjectNode};

/// Keyframe id (increasing in creation order).
pub type KfId = u64;
/// Map point id (increasing in creation order).
pub type PointId = u64;

/// A 3D map point.
#[derive(Clone, Debug)]
pub struct MapPoint {
    /// Position in world coordinates.
    pub pos: Vector3<f64>,
    /// Representative descriptor (the one with least median distance to the others).
    pub descriptor: Descriptor,
    /// Observations: keyframe and keypoint index.
    pub observations: BTreeMap<KfId, usize>,
    /// Mean viewing direction (unit, world frame).
    pub normal: Vector3<f64>,
    /// Smallest distance at which the point is expected to be detected.
    pub min_dist: f64,
    /// Largest distance at which the point is expected to be detected.
    pub max_dist: f64,
    /// Frames in which the point was predicted visible.
    pub visible: u32,
    /// Frames in which the point was matched.
    pub found: u32,
    /// Keyframe that created the point.
    pub first_kf: KfId,
}

impl MapPoint {
    /// `found / visible` (ORB-SLAM2's `GetFoundRatio`).
    pub fn found_ratio(&self) -> f64 {
        self.found as f64 / self.visible.max(1) as f64
    }

    /// Predicted pyramid level at distance `dist` (ORB-SLAM2's `PredictScale`).
    pub fn predict_scale(&self, dist: f64, pyr: &ScalePyramid) -> u8 {
        let ratio = self.max_dist / dist;
        let l = (ratio.ln() / pyr.log_factor()).ceil();
        l.clamp(0.0, (ScalePyramid::LEVELS - 1) as f64) as u8
    }
}

/// A keyframe.
#[derive(Clone, Debug)]
pub struct KeyFrame {
    /// Id.
    pub id: KfId,
    /// Frame it was made from.
    pub frame_id: u64,
    /// Capture stamp, nanoseconds.
    pub stamp_ns: u64,
    /// Pose `T_cw` (world to camera).
    pub t_cw: Se3,
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
    /// Map point associated with each keypoint.
    pub points: Vec<Option<PointId>>,
    /// Covisibility: other keyframe and number of shared points (edges with weight >= 15, or
    /// the single best one).
    pub covisibility: BTreeMap<KfId, u32>,
    /// Spanning-tree parent (`None` for the first keyframe).
    pub parent: Option<KfId>,
    /// Spanning-tree children.
    pub children: BTreeSet<KfId>,
    /// Feature grid.
    pub grid: Grid,
}

impl KeyFrame {
    /// A keyframe with no map points, covisibility or spanning-tree links yet (its id is
    /// assigned by [`Map::add_keyframe`]).
    pub fn new(
        frame_id: u64,
        stamp_ns: u64,
        t_cw: Se3,
        keypoints: Vec<Keypoint>,
        grid: Grid,
    ) -> Self {
        Self {
            id: 0,
            frame_id,
            stamp_ns,
            t_cw,
            points: vec![None; keypoints.len()],
            keypoints,
            covisibility: BTreeMap::new(),
            parent: None,
            children: BTreeSet::new(),
            grid,
        }
    }

    /// `T_world_camera`.
    pub fn pose_wc(&self) -> Se3 {
        self.t_cw.inverse()
    }

    /// Camera centre in world coordinates.
    pub fn center(&self) -> Vector3<f64> {
        self.t_cw.inverse().translation.vector
    }

    /// Covisible keyframes ordered by decreasing weight (ties by id).
    pub fn best_covisibles(&self, n: usize) -> Vec<KfId> {
        let mut v: Vec<(u32, KfId)> = self.covisibility.iter().map(|(&k, &w)| (w, k)).collect();
        v.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        v.into_iter().take(n).map(|x| x.1).collect()
    }

    /// Number of associated points with at least `min_obs` observations, a stereo
    /// observation counting twice (ORB-SLAM2's `TrackedMapPoints`).
    pub fn tracked_points(&self, map: &Map, min_obs: usize) -> usize {
        self.points
            .iter()
            .flatten()
            .filter(|p| {
                map.points
                    .get(p)
                    .is_some_and(|mp| map.weighted_observations(mp) >= min_obs)
            })
            .count()
    }
}

/// Keyframes and map points.
///
/// Entries are shared (`Arc`) and copied on write, so that [`Map::snapshot`] costs one pointer
/// per entry: local mapping works on a snapshot while tracking reads the map
/// ([`crate::tracker`]), and only the entries it changes are copied.
#[derive(Clone, Debug, Default)]
pub struct Map {
    /// Keyframes by id (read through `Arc`; change them with [`Map::keyframe_mut`]).
    pub keyframes: BTreeMap<KfId, Arc<KeyFrame>>,
    /// Map points by id (read through `Arc`; change them with [`Map::point_mut`]).
    pub points: BTreeMap<PointId, Arc<MapPoint>>,
    /// Object pose nodes of the joint graph by id ([`crate::object_nodes`]).
    pub objects: BTreeMap<ObjectId, ObjectNode>,
    next_kf: KfId,
    next_point: PointId,
    object_revision: u64,
    changes: ChangeLog,
    /// Erased keyframes: their spanning-tree parent then and `T_kf_parent` (for trajectories).
    erased: BTreeMap<KfId, (KfId, Se3)>,
}

/// What changed in the map since the last [`Map::take_changes`] (sorted ids, deterministic).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MapChanges {
    /// Keyframes that are new or whose pose moved (local BA, loop correction, global BA).
    pub keyframes: Vec<KfId>,
    /// Points that are new or whose position moved.
    pub points: Vec<PointId>,
    /// Points removed (may include ids created and removed since the last call).
    pub removed_points: Vec<PointId>,
    /// Keyframes removed (culling; may include ids created and removed since the last call).
    pub removed_keyframes: Vec<KfId>,
    /// Whether a loop was closed since the last call.
    pub loop_closed: bool,
    /// Object nodes that are new or whose pose moved.
    pub objects: Vec<ObjectId>,
}

#[derive(Clone, Debug, Default)]
struct ChangeLog {
    keyframes: BTreeSet<KfId>,
    points: BTreeSet<PointId>,
    removed_points: BTreeSet<PointId>,
    removed_keyframes: BTreeSet<KfId>,
    loop_closed: bool,
    objects: BTreeSet<ObjectId>,
}

impl Map {
    /// Returns what changed since the last call and starts a new record.
    pub fn take_changes(&mut self) -> MapChanges {
        let c = std::mem::take(&mut self.changes);
        MapChanges {
            keyframes: c
                .keyframes
                .into_iter()
                .filter(|k| self.keyframes.contains_key(k))
                .collect(),
            points: c
                .points
                .into_iter()
                .filter(|p| self.points.contains_key(p))
                .collect(),
            removed_points: c.removed_points.into_iter().collect(),
            removed_keyframes: c.removed_keyframes.into_iter().collect(),
            loop_closed: c.loop_closed,
            objects: c
                .objects
                .into_iter()
                .filter(|o| self.objects.contains_key(o))
                .collect(),
        }
    }

    /// Inserts or replaces an object node (recorded as a change); it gets a new revision.
    pub fn set_object(&mut self, id: ObjectId, mut node: ObjectNode) {
        self.object_revision += 1;
        node.revision = self.object_revision;
        self.changes.objects.insert(id);
        self.objects.insert(id, node);
    }

    /// Removes an object node.
    pub fn remove_object(&mut self, id: ObjectId) -> Option<ObjectNode> {
        self.objects.remove(&id)
    }

    /// Sets the pose `T_wo` of an object node (recorded as a change).
    pub fn set_object_pose(&mut self, id: ObjectId, t_wo: Se3) {
        if let Some(n) = self.objects.get_mut(&id) {
            if n.t_wo != t_wo {
                self.changes.objects.insert(id);
            }
            n.t_wo = t_wo;
        }
    }

    /// A copy of the map sharing every entry with this one (one pointer per entry), with an
    /// empty change record: what the copy changes later is what it reports.
    pub fn snapshot(&self) -> Map {
        Map {
            keyframes: self.keyframes.clone(),
            points: self.points.clone(),
            next_kf: self.next_kf,
            objects: self.objects.clone(),
            next_point: self.next_point,
            object_revision: self.object_revision,
            changes: ChangeLog::default(),
            erased: self.erased.clone(),
        }
    }

    /// Replaces this map by `other` (a snapshot of it that local mapping changed), keeping
    /// the changes this map recorded since the snapshot was taken unreported.
    pub fn replace_with(&mut self, mut other: Map) {
        let mine = std::mem::take(&mut self.changes);
        other.changes.keyframes.extend(mine.keyframes);
        other.changes.points.extend(mine.points);
        other.changes.removed_points.extend(mine.removed_points);
        other
            .changes
            .removed_keyframes
            .extend(mine.removed_keyframes);
        other.changes.loop_closed |= mine.loop_closed;
        // Object nodes are written by the owner (the object library) while local mapping runs:
        // keep those writes, take local mapping's moves of the others.
        other.objects = self.merged_object_nodes(&other);
        other.object_revision = other.object_revision.max(self.object_revision);
        other.changes.objects.extend(mine.objects);
        *self = other;
    }

    /// The keyframe that stands for `kf` in this map: itself if it exists, else the nearest
    /// existing ancestor through the spanning-tree parents erased keyframes had.
    pub(crate) fn surviving_keyframe(&self, mut kf: KfId) -> Option<KfId> {
        for _ in 0..=self.erased.len() {
            if self.keyframes.contains_key(&kf) {
                return Some(kf);
            }
            kf = self.erased.get(&kf)?.0;
        }
        None
    }

    /// A keyframe to change (copied first if a snapshot shares it).
    pub fn keyframe_mut(&mut self, kf: KfId) -> Option<&mut KeyFrame> {
        self.keyframes.get_mut(&kf).map(Arc::make_mut)
    }

    /// A point to change (copied first if a snapshot shares it). Positions go through
    /// [`Map::set_point_pos`] so that they are reported as changes.
    pub fn point_mut(&mut self, p: PointId) -> Option<&mut MapPoint> {
        self.points.get_mut(&p).map(Arc::make_mut)
    }

    /// Sets the pose of a keyframe (recorded as a change).
    pub fn set_keyframe_pose(&mut self, kf: KfId, t_cw: Se3) {
        if let Some(k) = self.keyframes.get_mut(&kf)
            && k.t_cw != t_cw
        {
            self.changes.keyframes.insert(kf);
            Arc::make_mut(k).t_cw = t_cw;
        }
    }

    /// Sets the position of a point (recorded as a change).
    pub fn set_point_pos(&mut self, p: PointId, pos: Vector3<f64>) {
        if let Some(mp) = self.points.get_mut(&p)
            && mp.pos != pos
        {
            self.changes.points.insert(p);
            Arc::make_mut(mp).pos = pos;
        }
    }

    /// `T_cw` of a keyframe, also of an erased one (through the spanning-tree parents it had
    /// when erased, as ORB-SLAM2 does for its trajectory output).
    pub fn keyframe_pose_any(&self, kf: KfId) -> Option<Se3> {
        let mut rel = Se3::identity();
        let mut id = kf;
        loop {
            if let Some(k) = self.keyframes.get(&id) {
                return Some(rel * k.t_cw);
            }
            let (par, r) = self.erased.get(&id)?;
            rel *= r;
            id = *par;
        }
    }

    /// Records that a loop was closed (reported by the next [`Map::take_changes`]).
    pub fn mark_loop_closed(&mut self) {
        self.changes.loop_closed = true;
    }

    /// Observation count of a point with stereo observations counted twice (ORB-SLAM2).
    pub fn weighted_observations(&self, mp: &MapPoint) -> usize {
        mp.observations
            .iter()
            .map(|(kf, &i)| 1 + self.keyframes[kf].keypoints[i].has_depth() as usize)
            .sum()
    }

    /// Inserts a keyframe (its `id` is assigned) and returns the id.
    pub fn add_keyframe(&mut self, mut kf: KeyFrame) -> KfId {
        kf.id = self.next_kf;
        self.next_kf += 1;
        let id = kf.id;
        self.keyframes.insert(id, Arc::new(kf));
        self.changes.keyframes.insert(id);
        id
    }

    /// Creates a point observed by keypoint `idx` of keyframe `kf`.
    pub fn add_point(
        &mut self,
        pos: Vector3<f64>,
        kf: KfId,
        idx: usize,
        pyr: &ScalePyramid,
    ) -> PointId {
        let id = self.next_point;
        self.next_point += 1;
        self.changes.points.insert(id);
        let k = &self.keyframes[&kf];
        let mut obs = BTreeMap::new();
        obs.insert(kf, idx);
        self.points.insert(
            id,
            Arc::new(MapPoint {
                pos,
                descriptor: k.keypoints[idx].descriptor,
                observations: obs,
                normal: Vector3::z(),
                min_dist: 0.0,
                max_dist: f64::INFINITY,
                visible: 1,
                found: 1,
                first_kf: kf,
            }),
        );
        self.keyframes
            .get_mut(&kf)
            .map(Arc::make_mut)
            .unwrap()
            .points[idx] = Some(id);
        self.update_point(id, pyr);
        id
    }

    /// Adds an observation of point `p` by keypoint `idx` of keyframe `kf`. Keeps the two
    /// sides consistent: a previous observation of `p` in `kf` (another keypoint) and a
    /// previous point of the keypoint lose that association.
    pub fn add_observation(&mut self, p: PointId, kf: KfId, idx: usize) {
        let Some(mp) = self.points.get_mut(&p).map(Arc::make_mut) else {
            return;
        };
        let before = mp.observations.insert(kf, idx);
        let k = self.keyframes.get_mut(&kf).map(Arc::make_mut).unwrap();
        if let Some(b) = before
            && b != idx
            && k.points[b] == Some(p)
        {
            k.points[b] = None;
        }
        let prev = k.points[idx].replace(p);
        if let Some(q) = prev
            && q != p
            && let Some(mq) = self.points.get_mut(&q)
            && mq.observations.get(&kf) == Some(&idx)
        {
            let mq = Arc::make_mut(mq);
            mq.observations.remove(&kf);
            if mq.observations.is_empty() {
                self.erase_point(q);
            }
        }
    }

    /// Removes the observation of `p` in `kf`; the point is erased when fewer than 2
    /// observations remain (ORB-SLAM2 `EraseObservation`).
    pub fn erase_observation(&mut self, p: PointId, kf: KfId) {
        let Some(mp) = self.points.get_mut(&p).map(Arc::make_mut) else {
            return;
        };
        if let Some(idx) = mp.observations.remove(&kf)
            && let Some(k) = self.keyframes.get_mut(&kf).map(Arc::make_mut)
        {
            k.points[idx] = None;
        }
        if mp.observations.len() < 2 {
            self.erase_point(p);
        }
    }

    /// Removes a point and every reference to it.
    pub fn erase_point(&mut self, p: PointId) {
        if let Some(mp) = self.points.remove(&p) {
            self.changes.removed_points.insert(p);
            for (&kf, &idx) in &mp.observations {
                if let Some(k) = self.keyframes.get_mut(&kf)
                    && k.points[idx] == Some(p)
                {
                    Arc::make_mut(k).points[idx] = None;
                }
            }
        }
    }

    /// Replaces point `old` by `new` (ORB-SLAM2 `MapPoint::Replace`): every observation of
    /// `old` moves to `new`, except in keyframes that already observe `new` (there the keypoint
    /// loses its point); the visible/found counters add up, `old` is erased and `new`'s
    /// normal, distances and descriptor are recomputed. Does nothing if either is missing or
    /// they are the same point.
    pub fn replace_point(&mut self, old: PointId, new: PointId, pyr: &ScalePyramid) {
        if old == new || !self.points.contains_key(&new) {
            return;
        }
        let Some(mp) = self.points.get(&old) else {
            return;
        };
        let obs: Vec<(KfId, usize)> = mp.observations.iter().map(|(&k, &i)| (k, i)).collect();
        let (visible, found) = (mp.visible, mp.found);
        for (k, i) in obs {
            if self.points[&new].observations.contains_key(&k) {
                if let Some(kf) = self.keyframes.get_mut(&k)
                    && kf.points[i] == Some(old)
                {
                    Arc::make_mut(kf).points[i] = None;
                }
            } else {
                self.add_observation(new, k, i);
            }
        }
        let n = self.points.get_mut(&new).map(Arc::make_mut).unwrap();
        n.visible += visible;
        n.found += found;
        self.erase_point(old);
        self.update_point(new, pyr);
    }

    /// Checks that observations and keyframe associations agree: every keypoint's point
    /// exists and lists that keypoint, every observation names an existing keyframe whose
    /// keypoint holds the point. Returns the first inconsistency found.
    pub fn check_consistency(&self) -> Result<(), String> {
        for (&kf, k) in &self.keyframes {
            for (i, p) in k.points.iter().enumerate() {
                let Some(p) = p else { continue };
                match self.points.get(p) {
                    None => return Err(format!("keyframe {kf} keypoint {i}: point {p} missing")),
                    Some(mp) if mp.observations.get(&kf) != Some(&i) => {
                        return Err(format!(
                            "keyframe {kf} keypoint {i} holds point {p}, whose observation in \
                             {kf} is {:?}",
                            mp.observations.get(&kf)
                        ));
                    }
                    Some(_) => {}
                }
            }
        }
        for (&p, mp) in &self.points {
            for (&kf, &i) in &mp.observations {
                let held = self
                    .keyframes
                    .get(&kf)
                    .and_then(|k| k.points.get(i).copied());
                if held != Some(Some(p)) {
                    return Err(format!(
                        "point {p} observed by keyframe {kf} keypoint {i}, which holds {held:?}"
                    ));
                }
            }
        }
        Ok(())
    }

    /// Recomputes normal, distance bounds and representative descriptor of a point.
    pub fn update_point(&mut self, p: PointId, pyr: &ScalePyramid) {
        let Some(mp) = self.points.get(&p) else {
            return;
        };
        let mut normal = Vector3::zeros();
        let mut descs = Vec::with_capacity(mp.observations.len());
        for (kf, &idx) in &mp.observations {
            let k = &self.keyframes[kf];
            let d = mp.pos - k.center();
            normal += d / d.norm().max(1e-12);
            descs.push(k.keypoints[idx].descriptor);
        }
        let first = mp
            .observations
            .keys()
            .next()
            .copied()
            .unwrap_or(mp.first_kf);
        let k = &self.keyframes[&first];
        let idx = mp.observations[&first];
        let dist = (mp.pos - k.center()).norm();
        let level = k.keypoints[idx].octave;
        let max_dist = dist * pyr.factor(level);
        let min_dist = max_dist / pyr.factors[ScalePyramid::LEVELS - 1];
        // Distinctive descriptor: least median distance to the others (each pair once).
        let n = descs.len();
        let mut dist = vec![0u32; n * n];
        for i in 0..n {
            for j in i + 1..n {
                let d = hamming(&descs[i], &descs[j]);
                dist[i * n + j] = d;
                dist[j * n + i] = d;
            }
        }
        let mut best = (u32::MAX, 0);
        for i in 0..n {
            let row = &mut dist[i * n..(i + 1) * n];
            let (_, med, _) = row.select_nth_unstable((n - 1) / 2);
            if *med < best.0 {
                best = (*med, i);
            }
        }
        let desc = descs[best.1];
        let mp = self.points.get_mut(&p).map(Arc::make_mut).unwrap();
        mp.normal = normal.normalize();
        mp.max_dist = max_dist;
        mp.min_dist = min_dist;
        mp.descriptor = desc;
    }

    /// Rebuilds the covisibility edges of `kf` (and the reverse edges), and gives it a
    /// spanning-tree parent (the most covisible keyframe) if it has none.
    pub fn update_connections(&mut self, kf: KfId) {
        let mut counts: BTreeMap<KfId, u32> = BTreeMap::new();
        for p in self.keyframes[&kf].points.iter().flatten() {
            if let Some(mp) = self.points.get(p) {
                for &other in mp.observations.keys() {
                    if other != kf {
                        *counts.entry(other).or_default() += 1;
                    }
                }
            }
        }
        let Some((&best_kf, &best_w)) =
            counts.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
        else {
            return;
        };
        let mut edges: BTreeMap<KfId, u32> = counts
            .iter()
            .filter(|x| *x.1 >= 15)
            .map(|(&k, &w)| (k, w))
            .collect();
        if edges.is_empty() {
            edges.insert(best_kf, best_w);
        }
        // Drop stale reverse edges, then add the new ones.
        let old: Vec<KfId> = self.keyframes[&kf].covisibility.keys().copied().collect();
        for o in old {
            if let Some(k) = self.keyframes.get_mut(&o).map(Arc::make_mut) {
                k.covisibility.remove(&kf);
            }
        }
        for (&o, &w) in &edges {
            if let Some(k) = self.keyframes.get_mut(&o).map(Arc::make_mut) {
                k.covisibility.insert(kf, w);
            }
        }
        let me = self.keyframes.get_mut(&kf).map(Arc::make_mut).unwrap();
        me.covisibility = edges;
        if me.parent.is_none() && kf != *self.keyframes.keys().next().unwrap() {
            self.keyframes
                .get_mut(&kf)
                .map(Arc::make_mut)
                .unwrap()
                .parent = Some(best_kf);
            self.keyframes
                .get_mut(&best_kf)
                .map(Arc::make_mut)
                .unwrap()
                .children
                .insert(kf);
        }
    }

    /// Removes a keyframe: its observations, its covisibility edges; its children are
    /// re-parented to its parent (a simplification of ORB-SLAM2's spanning-tree repair).
    pub fn erase_keyframe(&mut self, kf: KfId) {
        let Some(k) = self.keyframes.get(&kf) else {
            return;
        };
        let pts: Vec<PointId> = k.points.iter().flatten().copied().collect();
        let covis: Vec<KfId> = k.covisibility.keys().copied().collect();
        let parent = k.parent;
        let children: Vec<KfId> = k.children.iter().copied().collect();
        if let Some(par) = parent
            && let Some(pk) = self.keyframes.get(&par)
        {
            let rel = k.t_cw * pk.t_cw.inverse();
            self.erased.insert(kf, (par, rel));
        }
        for p in pts {
            self.erase_observation(p, kf);
        }
        for o in covis {
            if let Some(x) = self.keyframes.get_mut(&o).map(Arc::make_mut) {
                x.covisibility.remove(&kf);
            }
        }
        if let Some(par) = parent {
            if let Some(pk) = self.keyframes.get_mut(&par).map(Arc::make_mut) {
                pk.children.remove(&kf);
                pk.children.extend(children.iter().copied());
            }
            for c in &children {
                if let Some(ck) = self.keyframes.get_mut(c).map(Arc::make_mut) {
                    ck.parent = Some(par);
                }
            }
        }
        self.keyframes.remove(&kf);
        self.changes.removed_keyframes.insert(kf);
        // Object nodes lose the keyframe's measurement; one anchored there moves to the
        // parent (or its oldest remaining measuring keyframe).
        for n in self.objects.values_mut() {
            n.measurements.remove(&kf);
            if n.anchor == kf {
                n.anchor = parent
                    .filter(|p| self.keyframes.contains_key(p))
                    .or_else(|| n.measurements.keys().next().copied())
                    .unwrap_or(n.anchor);
            }
        }
    }
}
