//! Place recognition, relocalisation and loop closing (ORB-SLAM2's `KeyFrameDatabase`,
//! `Tracking::Relocalization` and `LoopClosing`), run synchronously inside
//! [`Tracker::track`](crate::Tracker::track).
//!
//! Loop closing after each keyframe: bag-of-words candidates scoring above the keyframe's worst
//! covisible neighbour, not connected to it; covisibility consistency over 3 consecutive
//! keyframes; descriptor matches between the two keyframes' map points and an SE3 RANSAC on
//! their 3D positions (stereo, so the scale is known), refined by pose optimisation against the
//! loop keyframe's neighbourhood; a plausibility gate: the correction the loop implies for the
//! current keyframe must be one the stereo odometry can have drifted over the distance
//! travelled since the loop keyframe ([`plausible_correction`]: a repetitive motorway passes
//! every check above with places hundreds of metres apart), and no detection in the 10
//! keyframes after a closed loop (ORB-SLAM2); correction of the current neighbourhood, point fusion, an
//! essential-graph optimisation ([`crate::pose_graph`]) and a global bundle adjustment. Object
//! nodes of the joint graph move with their anchor keyframes at both corrections and join the
//! global BA with their camera-object factors.
//!
//! Relocalisation when lost: bag-of-words candidates, descriptor matches to their map points,
//! RANSAC over the stereo 3D-3D matches (3-point Umeyama), pose optimisation, then search by
//! projection in the candidate's neighbourhood.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::Vector3;
use nfslam_geometry::Se3;
use nfslam_geometry::lie::renormalize;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::ba::bundle_adjust;
use crate::frame::{Keypoint, hamming};
use crate::map::{KfId, PointId};
use crate::matcher::{Frame, ProjectionQuery, TH_LOW, search_by_projection};
use crate::object_nodes::move_with_anchors;
use crate::pose_graph::{PoseEdge, optimize as optimize_pose_graph};
use crate::tracker::{LocalProblem, TrackError, Tracker};
use crate::vocab::{BowVector, score};

/// Consecutive keyframes whose candidates must agree (ORB-SLAM2: 3).
const CONSISTENCY: u32 = 3;
/// Frames between a keyframe and a loop candidate at least.
const MIN_LOOP_FRAME_GAP: u64 = 100;
/// Keyframes after a closed loop before the next detection (ORB-SLAM2: 10).
const MIN_KEYFRAMES_AFTER_LOOP: u64 = 10;

/// Plausibility of a loop correction: stereo odometry has metric scale, so the position error
/// accumulated between the loop keyframe and the current one grows at most by a small
/// fraction of the distance travelled between them (ORB-SLAM2 stereo on KITTI drifts about
/// 1 %). A verified loop whose correction moves the current keyframe by more than
/// `LOOP_MAX_DRIFT_FRACTION * travelled + LOOP_MAX_DRIFT_M`, or turns it by more than
/// `LOOP_MAX_TURN_DEG + LOOP_MAX_TURN_DEG_PER_M * travelled`, is a place that merely looks
/// the same (a repetitive motorway: guard-rail posts every 4 m, dashes every 18 m) and is
/// rejected.
pub const LOOP_MAX_DRIFT_FRACTION: f64 = 0.05;
/// Position correction always allowed, metres (see [`LOOP_MAX_DRIFT_FRACTION`]).
pub const LOOP_MAX_DRIFT_M: f64 = 1.0;
/// Rotation correction always allowed, degrees (see [`LOOP_MAX_DRIFT_FRACTION`]).
pub const LOOP_MAX_TURN_DEG: f64 = 3.0;
/// Rotation correction allowed per metre travelled, degrees (3 degrees per 100 m).
pub const LOOP_MAX_TURN_DEG_PER_M: f64 = 0.03;

/// Whether a loop correction of `drift_m` metres and `turn_deg` degrees is plausible after
/// `travelled_m` metres of odometry (see [`LOOP_MAX_DRIFT_FRACTION`]).
pub fn plausible_correction(drift_m: f64, turn_deg: f64, travelled_m: f64) -> bool {
    drift_m <= LOOP_MAX_DRIFT_FRACTION * travelled_m + LOOP_MAX_DRIFT_M
        && turn_deg <= LOOP_MAX_TURN_DEG + LOOP_MAX_TURN_DEG_PER_M * travelled_m
}

/// Descriptor matches between keypoints `a` and keypoints `b` that share a direct-index node:
/// best below [`TH_LOW`], ratio 0.75; each `b` keypoint at most once. Returns `(ia, ib)` pairs.
pub fn match_by_words(
    a: &[Keypoint],
    a_nodes: &[u32],
    a_use: &dyn Fn(usize) -> bool,
    b: &[Keypoint],
    b_nodes: &[u32],
    b_use: &dyn Fn(usize) -> bool,
) -> Vec<(usize, usize)> {
    let mut by_node: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for (i, &n) in b_nodes.iter().enumerate() {
        if b_use(i) {
            by_node.entry(n).or_default().push(i);
        }
    }
    let mut taken: BTreeMap<usize, (u32, usize)> = BTreeMap::new();
    for (ia, &n) in a_nodes.iter().enumerate() {
        if !a_use(ia) {
            continue;
        }
        let Some(list) = by_node.get(&n) else {
            continue;
        };
        let (mut best, mut best2, mut bi) = (u32::MAX, u32::MAX, usize::MAX);
        for &ib in list {
            let d = hamming(&a[ia].descriptor, &b[ib].descriptor);
            if d < best {
                best2 = best;
                best = d;
                bi = ib;
            } else if d < best2 {
                best2 = d;
            }
        }
        if best <= TH_LOW && (best as f64) < 0.75 * best2 as f64 {
            match taken.get(&bi) {
                Some(&(d, _)) if d <= best => {}
                _ => {
                    taken.insert(bi, (best, ia));
                }
            }
        }
    }
    let mut v: Vec<(usize, usize)> = taken.into_iter().map(|(ib, (_, ia))| (ia, ib)).collect();
    v.sort_unstable();
    v
}

/// RANSAC for `T` with `dst = T src` from 3D pairs (3-point Umeyama hypotheses, seeded).
/// `inlier(T, k)` classifies pair `k`. Returns the refined transform and its inliers.
pub fn ransac_se3(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    inlier: &dyn Fn(&Se3, usize) -> bool,
    iterations: usize,
    seed: u64,
) -> Option<(Se3, Vec<usize>)> {
    let n = src.len();
    if n < 3 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let to_se3 = |a: &nfslam_eval::Alignment| {
        renormalize(&Se3::from_parts(
            a.translation.into(),
            nalgebra::UnitQuaternion::from_rotation_matrix(&a.rotation),
        ))
    };
    let mut best: Option<(Se3, Vec<usize>)> = None;
    for _ in 0..iterations {
        let i = rng.random_range(0..n);
        let mut j = rng.random_range(0..n);
        let mut k = rng.random_range(0..n);
        if n >= 3 {
            while j == i {
                j = rng.random_range(0..n);
            }
            while k == i || k == j {
                k = rng.random_range(0..n);
            }
        }
        let s = [src[i], src[j], src[k]];
        let d = [dst[i], dst[j], dst[k]];
        let Ok(a) = nfslam_eval::umeyama(&s, &d, false) else {
            continue;
        };
        let t = to_se3(&a);
        let inl: Vec<usize> = (0..n).filter(|&m| inlier(&t, m)).collect();
        if best.as_ref().is_none_or(|b| inl.len() > b.1.len()) {
            best = Some((t, inl));
        }
    }
    let (t, inl) = best?;
    if inl.len() < 3 {
        return None;
    }
    let s: Vec<_> = inl.iter().map(|&m| src[m]).collect();
    let d: Vec<_> = inl.iter().map(|&m| dst[m]).collect();
    let refined = nfslam_eval::umeyama(&s, &d, false).ok().map(|a| to_se3(&a));
    let t = refined.unwrap_or(t);
    let inl: Vec<usize> = (0..n).filter(|&m| inlier(&t, m)).collect();
    Some((t, inl))
}

impl Tracker {
    /// Bag-of-words vector and direct-index nodes of a keyframe (computed once).
    pub(crate) fn add_to_database(&mut self, kf: KfId) {
        let descs: Vec<_> = self.map.keyframes[&kf]
            .keypoints
            .iter()
            .map(|k| k.descriptor)
            .collect();
        let (v, nodes) = self.vocabulary.transform(&descs);
        self.database.add(kf, v.clone());
        self.bow.insert(kf, (v, nodes));
    }

    /// Removes an erased keyframe from the database.
    pub(crate) fn remove_from_database(&mut self, kf: KfId) {
        self.database.erase(kf);
        self.bow.remove(&kf);
    }

    /// Candidates of a bag-of-words vector: keyframes sharing at least 80 % of the most shared
    /// word count and scoring at least `min_score`, grouped with their 10 best covisibles; the
    /// groups scoring at least 75 % of the best group give their best keyframe. Sorted by id.
    fn bow_candidates(
        &self,
        v: &BowVector,
        exclude: &dyn Fn(KfId) -> bool,
        min_score: f64,
    ) -> Vec<(KfId, f64)> {
        let shared = self.database.sharing_words(v, exclude);
        let Some(max_common) = shared.iter().map(|x| x.1).max() else {
            return Vec::new();
        };
        let min_common = (0.8 * max_common as f64) as u32;
        let mut scores: BTreeMap<KfId, f64> = BTreeMap::new();
        for &(kf, c) in &shared {
            if c < min_common {
                continue;
            }
            let Some(w) = self.database.vector(kf) else {
                continue;
            };
            let s = score(v, w);
            if s >= min_score {
                scores.insert(kf, s);
            }
        }
        let mut groups: Vec<(f64, KfId, f64)> = Vec::new();
        for (&kf, &s) in &scores {
            let Some(k) = self.map.keyframes.get(&kf) else {
                continue;
            };
            let (mut acc, mut best, mut best_kf) = (s, s, kf);
            for n in k.best_covisibles(10) {
                if let Some(&sn) = scores.get(&n) {
                    acc += sn;
                    if sn > best {
                        best = sn;
                        best_kf = n;
                    }
                }
            }
            groups.push((acc, best_kf, best));
        }
        let best_acc = groups.iter().map(|g| g.0).fold(0.0, f64::max);
        let mut out: BTreeMap<KfId, f64> = BTreeMap::new();
        for (acc, kf, s) in groups {
            if acc >= 0.75 * best_acc {
                out.insert(kf, s);
            }
        }
        out.into_iter().collect()
    }

    /// ORB-SLAM2 `DetectLoop`: consistent candidates of the new keyframe.
    fn detect_loop(&mut self, kf: KfId) -> Vec<KfId> {
        let Some((v, _)) = self.bow.get(&kf).cloned() else {
            return Vec::new();
        };
        let k = &self.map.keyframes[&kf];
        let connected: BTreeSet<KfId> = k.covisibility.keys().copied().collect();
        let mut min_score = 1.0f64;
        for c in &connected {
            if let Some(w) = self.database.vector(*c) {
                min_score = min_score.min(score(&v, w));
            }
        }
        if connected.is_empty() {
            return Vec::new();
        }
        let frame = k.frame_id;
        let keyframes = &self.map.keyframes;
        let exclude = |c: KfId| {
            c == kf
                || connected.contains(&c)
                || keyframes
                    .get(&c)
                    .is_none_or(|x| x.frame_id + MIN_LOOP_FRAME_GAP > frame)
        };
        let cands = self.bow_candidates(&v, &exclude, min_score);
        // Covisibility consistency.
        let mut new_groups: Vec<(BTreeSet<KfId>, u32)> = Vec::new();
        let mut enough = Vec::new();
        for (c, _) in cands {
            let mut group: BTreeSet<KfId> = self.map.keyframes[&c]
                .covisibility
                .keys()
                .copied()
                .collect();
            group.insert(c);
            let mut consistency = 0;
            for (g, n) in &self.consistent_groups {
                if !g.is_disjoint(&group) {
                    consistency = consistency.max(n + 1);
                }
            }
            if consistency >= CONSISTENCY {
                enough.push(c);
            }
            new_groups.push((group, consistency));
        }
        self.consistent_groups = new_groups;
        enough
    }

    /// Loop closing for a new keyframe; returns whether a loop was closed.
    pub(crate) fn close_loops(&mut self, kf: KfId) -> Result<bool, TrackError> {
        if self
            .last_loop_kf
            .is_some_and(|l| kf < l + MIN_KEYFRAMES_AFTER_LOOP)
        {
            return Ok(false);
        }
        let cands = self.detect_loop(kf);
        for c in cands {
            let Some((t_cw, matches)) = self.verify_loop(kf, c) else {
                continue;
            };
            let (drift, turn, travelled) = self.loop_correction(kf, c, &t_cw);
            if !plausible_correction(drift, turn, travelled) {
                self.stats.loops_rejected += 1;
                continue;
            }
            self.correct_loop(kf, c, t_cw, &matches)?;
            self.consistent_groups.clear();
            self.stats.loops_closed += 1;
            self.last_loop_kf = Some(kf);
            self.map.mark_loop_closed();
            return Ok(true);
        }
        Ok(false)
    }

    /// The correction a verified loop implies for keyframe `kf`: how far (metres) and how much
    /// (degrees) `t_cw_corrected` moves and turns it, and the distance travelled along the
    /// keyframes from `cand` to `kf` (metres, current estimates).
    fn loop_correction(&self, kf: KfId, cand: KfId, t_cw_corrected: &Se3) -> (f64, f64, f64) {
        let a = &self.map.keyframes[&kf];
        let corrected_center = t_cw_corrected.inverse().translation.vector;
        let drift = (corrected_center - a.center()).norm();
        let turn = t_cw_corrected
            .rotation
            .angle_to(&a.t_cw.rotation)
            .to_degrees();
        let (lo, hi) = (cand.min(kf), cand.max(kf));
        let centers: Vec<Vector3<f64>> = self
            .map
            .keyframes
            .range(lo..=hi)
            .map(|(_, k)| k.center())
            .collect();
        let travelled = centers.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
        (drift, turn, travelled)
    }

    /// Geometric verification: returns the corrected `T_cw` of `kf` and its matches
    /// `(keypoint, loop point)` to the loop neighbourhood.
    fn verify_loop(&self, kf: KfId, cand: KfId) -> Option<(Se3, Vec<(usize, PointId)>)> {
        let a = &self.map.keyframes[&kf];
        let b = &self.map.keyframes[&cand];
        let (_, an) = self.bow.get(&kf)?;
        let (_, bn) = self.bow.get(&cand)?;
        let a_ok = |i: usize| a.points[i].is_some_and(|p| self.map.points.contains_key(&p));
        let b_ok = |i: usize| b.points[i].is_some_and(|p| self.map.points.contains_key(&p));
        let m = match_by_words(&a.keypoints, an, &a_ok, &b.keypoints, bn, &b_ok);
        if m.len() < 20 {
            return None;
        }
        // 3D-3D: points in each keyframe's camera frame; T = T_ab maps b-camera to a-camera.
        let cam_pt = |t: &Se3, p: &Vector3<f64>| t.rotation * p + t.translation.vector;
        let src: Vec<Vector3<f64>> = m
            .iter()
            .map(|&(_, ib)| cam_pt(&b.t_cw, &self.map.points[&b.points[ib].unwrap()].pos))
            .collect();
        let dst: Vec<Vector3<f64>> = m
            .iter()
            .map(|&(ia, _)| cam_pt(&a.t_cw, &self.map.points[&a.points[ia].unwrap()].pos))
            .collect();
        let cam = self.params.camera;
        let pyr = self.pyramid;
        let inlier = |t: &Se3, k: usize| {
            let (ia, ib) = m[k];
            // Reprojection of b's point into a and of a's point into b.
            let pa = t.rotation * src[k] + t.translation.vector;
            let tinv = t.inverse();
            let pb = tinv.rotation * dst[k] + tinv.translation.vector;
            let ok = |p: &Vector3<f64>, kp: &Keypoint| {
                cam.project(p).is_some_and(|z| {
                    let du = z.u_left - kp.x as f64;
                    let dv = z.v - kp.y as f64;
                    du * du + dv * dv < 9.21 * pyr.factor(kp.octave).powi(2)
                })
            };
            ok(&pa, &a.keypoints[ia]) && ok(&pb, &b.keypoints[ib])
        };
        let (t_ab, inl) = ransac_se3(&src, &dst, &inlier, 300, kf ^ (cand << 32))?;
        if inl.len() < 20 {
            return None;
        }
        // Corrected pose of kf: T_aw = T_ab T_bw.
        let mut t_cw = renormalize(&(t_ab * b.t_cw));
        // Refine against the loop neighbourhood.
        let mut group = vec![cand];
        group.extend(b.best_covisibles(10));
        let mut frame = Frame::new(&cam, a.keypoints.clone(), t_cw);
        let mut seen = BTreeSet::new();
        let mut queries = Vec::new();
        for g in &group {
            let Some(k) = self.map.keyframes.get(g) else {
                continue;
            };
            for p in k.points.iter().flatten() {
                if !seen.insert(*p) {
                    continue;
                }
                let Some(mp) = self.map.points.get(p) else {
                    continue;
                };
                queries.push(ProjectionQuery {
                    id: *p,
                    pos: mp.pos,
                    descriptor: mp.descriptor,
                    min_level: 0,
                    max_level: 7,
                    radius: 10.0,
                    angle: None,
                });
            }
        }
        for _ in 0..2 {
            frame.points.iter_mut().for_each(|p| *p = None);
            frame.t_cw = t_cw;
            search_by_projection(&cam, &mut frame, &queries, 0.8, false);
            let inl = self.optimize_frame(&mut frame, true);
            t_cw = frame.t_cw;
            if inl < 40 {
                return None;
            }
            for q in queries.iter_mut() {
                q.radius = 4.0;
            }
        }
        let matches: Vec<(usize, PointId)> = frame
            .points
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.map(|p| (i, p)))
            .collect();
        if matches.len() < 40 {
            return None;
        }
        Some((t_cw, matches))
    }

    /// Replaces point `old` by `new` in every keyframe that observes `old`
    /// ([`crate::map::Map::replace_point`]).
    fn replace_point(&mut self, old: PointId, new: PointId) {
        self.map.replace_point(old, new, &self.pyramid);
    }

    /// ORB-SLAM2 `CorrectLoop`, SE3 version.
    fn correct_loop(
        &mut self,
        kf: KfId,
        loop_kf: KfId,
        t_cw_corrected: Se3,
        matches: &[(usize, PointId)],
    ) -> Result<(), TrackError> {
        let old_poses: BTreeMap<KfId, Se3> = self
            .map
            .keyframes
            .iter()
            .map(|(&k, v)| (k, v.t_cw))
            .collect();
        let t_cw_old = old_poses[&kf];
        let mut connected = vec![kf];
        connected.extend(self.map.keyframes[&kf].covisibility.keys().copied());
        connected.sort_unstable();
        // Corrected poses of the neighbourhood, and its points moved along.
        let mut corrected: BTreeMap<KfId, Se3> = BTreeMap::new();
        for &c in &connected {
            let t_ic = old_poses[&c] * t_cw_old.inverse();
            corrected.insert(c, renormalize(&(t_ic * t_cw_corrected)));
        }
        let mut moved = BTreeSet::new();
        for &c in &connected {
            let pts: Vec<PointId> = self.map.keyframes[&c]
                .points
                .iter()
                .flatten()
                .copied()
                .collect();
            let delta = corrected[&c].inverse() * old_poses[&c];
            for p in pts {
                if moved.insert(p)
                    && let Some(mp) = self.map.points.get(&p)
                {
                    let np = (delta * nalgebra::Point3::from(mp.pos)).coords;
                    self.map.set_point_pos(p, np);
                }
            }
        }
        // Object nodes anchored in the neighbourhood move with it.
        let corrections: BTreeMap<KfId, (Se3, Se3)> = corrected
            .iter()
            .map(|(&c, t)| (c, (old_poses[&c], *t)))
            .collect();
        move_with_anchors(&mut self.map, &corrections);
        for (&c, t) in &corrected {
            self.map.set_keyframe_pose(c, *t);
        }
        // Fuse: the current keyframe's matches take the loop points.
        for &(i, lp) in matches {
            if !self.map.points.contains_key(&lp) {
                continue;
            }
            match self.map.keyframes[&kf].points[i] {
                Some(p) if p != lp => self.replace_point(p, lp),
                Some(_) => {}
                None => {
                    if !self.map.points[&lp].observations.contains_key(&kf) {
                        self.map.add_observation(lp, kf, i);
                    }
                }
            }
        }
        // Fuse the loop neighbourhood's points into the other connected keyframes.
        let mut loop_group = vec![loop_kf];
        loop_group.extend(self.map.keyframes[&loop_kf].best_covisibles(10));
        let loop_points: BTreeSet<PointId> = loop_group
            .iter()
            .filter_map(|g| self.map.keyframes.get(g))
            .flat_map(|k| k.points.iter().flatten().copied())
            .collect();
        for &c in &connected {
            if c != kf {
                self.fuse_into(c, &loop_points);
            }
        }
        // Loop links: new covisibility edges between the neighbourhood and the loop side.
        let before: BTreeMap<KfId, BTreeSet<KfId>> = connected
            .iter()
            .map(|c| {
                (
                    *c,
                    self.map.keyframes[c].covisibility.keys().copied().collect(),
                )
            })
            .collect();
        for &c in &connected {
            if self.map.keyframes.contains_key(&c) {
                self.map.update_connections(c);
            }
        }
        let mut loop_edges: BTreeSet<(KfId, KfId)> = BTreeSet::new();
        loop_edges.insert((kf.min(loop_kf), kf.max(loop_kf)));
        let connected_set: BTreeSet<KfId> = connected.iter().copied().collect();
        for &c in &connected {
            let Some(k) = self.map.keyframes.get(&c) else {
                continue;
            };
            for &o in k.covisibility.keys() {
                if !before[&c].contains(&o) && !connected_set.contains(&o) {
                    loop_edges.insert((c.min(o), c.max(o)));
                }
            }
        }
        self.essential_graph(loop_kf, &old_poses, &corrected, &loop_edges)?;
        self.global_bundle_adjustment()?;
        Ok(())
    }

    /// ORB-SLAM2 `Fuse`: each point of `points` projected into keyframe `c`; the best keypoint
    /// within 3 octave-scaled pixels and [`TH_LOW`] takes it (replacing its point, if any).
    fn fuse_into(&mut self, c: KfId, points: &BTreeSet<PointId>) {
        let cam = self.params.camera;
        let Some(k) = self.map.keyframes.get(&c) else {
            return;
        };
        let t = k.t_cw;
        let center = k.center();
        let mut cand = Vec::new();
        let mut todo: Vec<(usize, PointId)> = Vec::new();
        let mut used = BTreeSet::new();
        for &p in points {
            let Some(mp) = self.map.points.get(&p) else {
                continue;
            };
            if mp.observations.contains_key(&c) {
                continue;
            }
            let pc = t.rotation * mp.pos + t.translation.vector;
            let Some(z) = cam.project(&pc) else { continue };
            if !cam.contains(z.u_left, z.v) {
                continue;
            }
            let dist = (mp.pos - center).norm();
            if dist < 0.8 * mp.min_dist || dist > 1.2 * mp.max_dist {
                continue;
            }
            let level = mp.predict_scale(dist, &self.pyramid);
            let r = 3.0 * self.pyramid.factor(level);
            k.grid.features_in_area(
                &k.keypoints,
                z.u_left,
                z.v,
                r,
                (level as i32 - 1, level as i32 + 1),
                &mut cand,
            );
            let mut best = (u32::MAX, usize::MAX);
            for &i in &cand {
                let kp = &k.keypoints[i];
                if kp.has_depth() && (z.u_right - kp.u_right as f64).abs() > r {
                    continue;
                }
                let d = hamming(&mp.descriptor, &kp.descriptor);
                if d < best.0 {
                    best = (d, i);
                }
            }
            if best.0 <= TH_LOW && used.insert(best.1) {
                todo.push((best.1, p));
            }
        }
        for (i, p) in todo {
            if !self.map.points.contains_key(&p) {
                continue;
            }
            match self.map.keyframes[&c].points[i] {
                Some(q) if q != p => {
                    if self.map.points.contains_key(&q) {
                        self.replace_point(q, p);
                    } else {
                        self.map.add_observation(p, c, i);
                    }
                }
                Some(_) => {}
                None => self.map.add_observation(p, c, i),
            }
        }
    }

    /// Essential-graph optimisation: spanning tree, loop edges and strong covisibility (>= 100)
    /// edges; the loop keyframe fixed; points follow their reference keyframe.
    fn essential_graph(
        &mut self,
        loop_kf: KfId,
        old_poses: &BTreeMap<KfId, Se3>,
        corrected: &BTreeMap<KfId, Se3>,
        loop_edges: &BTreeSet<(KfId, KfId)>,
    ) -> Result<(), TrackError> {
        let ids: Vec<KfId> = self.map.keyframes.keys().copied().collect();
        let index: BTreeMap<KfId, usize> = ids.iter().enumerate().map(|(i, &k)| (k, i)).collect();
        let mut poses: Vec<Se3> = ids.iter().map(|k| self.map.keyframes[k].t_cw).collect();
        let before = poses.clone();
        let first = ids[0];
        let fixed: Vec<bool> = ids.iter().map(|&k| k == loop_kf || k == first).collect();
        // Edge measurements from the uncorrected poses (ORB-SLAM2 `NonCorrectedSim3`).
        let meas = |i: KfId, j: KfId| old_poses[&i] * old_poses[&j].inverse();
        let mut edges = Vec::new();
        let mut done: BTreeSet<(KfId, KfId)> = BTreeSet::new();
        for &(a, b) in loop_edges {
            if let (Some(&ia), Some(&ib)) = (index.get(&a), index.get(&b)) {
                edges.push(PoseEdge {
                    i: ia,
                    j: ib,
                    z: poses[ia] * poses[ib].inverse(),
                    weight: 1.0,
                });
                done.insert((a, b));
            }
        }
        for &k in &ids {
            let kf = &self.map.keyframes[&k];
            let mut add = |o: KfId| {
                let key = (k.min(o), k.max(o));
                if index.contains_key(&o) && done.insert(key) {
                    edges.push(PoseEdge {
                        i: index[&key.0],
                        j: index[&key.1],
                        z: meas(key.0, key.1),
                        weight: 1.0,
                    });
                }
            };
            if let Some(p) = kf.parent {
                add(p);
            }
            for (&o, &w) in &kf.covisibility {
                if w >= 100 {
                    add(o);
                }
            }
        }
        let _ = corrected;
        optimize_pose_graph(&mut poses, &fixed, &edges, 20).map_err(TrackError::PoseGraph)?;
        // Points follow their reference keyframe (the first that observes them).
        let pts: Vec<(PointId, KfId)> = self
            .map
            .points
            .iter()
            .filter_map(|(&p, mp)| mp.observations.keys().next().map(|&k| (p, k)))
            .collect();
        for (p, r) in pts {
            let i = index[&r];
            let delta = poses[i].inverse() * before[i];
            let pos = self.map.points[&p].pos;
            self.map
                .set_point_pos(p, (delta * nalgebra::Point3::from(pos)).coords);
        }
        // Object nodes follow their anchor keyframe.
        let corrections: BTreeMap<KfId, (Se3, Se3)> = ids
            .iter()
            .enumerate()
            .map(|(i, &k)| (k, (before[i], poses[i])))
            .collect();
        move_with_anchors(&mut self.map, &corrections);
        for (i, &k) in ids.iter().enumerate() {
            self.map.set_keyframe_pose(k, poses[i]);
        }
        Ok(())
    }

    /// Global BA over every keyframe and point (the first keyframe fixed).
    pub(crate) fn global_bundle_adjustment(&mut self) -> Result<(), TrackError> {
        let all: Vec<KfId> = self.map.keyframes.keys().copied().collect();
        let mut problem = LocalProblem::build(&self.map, &all, &self.pyramid, &self.params.camera);
        let report = bundle_adjust(&mut problem.graph, self.params.global_ba_iterations)?;
        self.apply_problem(&problem, &report.outliers);
        Ok(())
    }

    /// Relocalisation of a lost frame; returns whether the frame's pose was recovered (the
    /// frame then carries its matches and pose).
    pub(crate) fn relocalise(&mut self, frame: &mut Frame) -> bool {
        let descs: Vec<_> = frame.keypoints.iter().map(|k| k.descriptor).collect();
        let (v, nodes) = self.vocabulary.transform(&descs);
        let cands = self.bow_candidates(&v, &|_| false, 0.0);
        let mut ranked: Vec<(f64, KfId)> = cands.iter().map(|&(k, s)| (s, k)).collect();
        ranked.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let cam = self.params.camera;
        for &(_, c) in ranked.iter().take(5) {
            let Some(k) = self.map.keyframes.get(&c) else {
                continue;
            };
            let Some((_, kn)) = self.bow.get(&c) else {
                continue;
            };
            let k_ok = |i: usize| k.points[i].is_some_and(|p| self.map.points.contains_key(&p));
            let f_ok = |i: usize| frame.keypoints[i].has_depth();
            let m = match_by_words(&frame.keypoints, &nodes, &f_ok, &k.keypoints, kn, &k_ok);
            if m.len() < 15 {
                continue;
            }
            // T_cw maps world points to the frame's stereo points.
            let src: Vec<Vector3<f64>> = m
                .iter()
                .map(|&(_, ik)| self.map.points[&k.points[ik].unwrap()].pos)
                .collect();
            let dst: Vec<Vector3<f64>> = m
                .iter()
                .map(|&(i, _)| {
                    let kp = &frame.keypoints[i];
                    cam.backproject(kp.x as f64, kp.y as f64, kp.depth as f64)
                })
                .collect();
            let pyr = self.pyramid;
            let inlier = |t: &Se3, j: usize| {
                let p = t.rotation * src[j] + t.translation.vector;
                let kp = &frame.keypoints[m[j].0];
                cam.project(&p).is_some_and(|z| {
                    let du = z.u_left - kp.x as f64;
                    let dv = z.v - kp.y as f64;
                    du * du + dv * dv < 5.991 * pyr.factor(kp.octave).powi(2)
                })
            };
            let Some((t_cw, inl)) = ransac_se3(&src, &dst, &inlier, 200, c) else {
                continue;
            };
            if inl.len() < 10 {
                continue;
            }
            frame.points.iter_mut().for_each(|p| *p = None);
            frame.outlier.iter_mut().for_each(|o| *o = false);
            for &j in &inl {
                frame.points[m[j].0] = k.points[m[j].1];
            }
            frame.t_cw = t_cw;
            let mut n = self.optimize_frame(frame, true);
            if n < 10 {
                continue;
            }
            if n < 50 {
                // Search the candidate's points by projection for more matches.
                let queries: Vec<ProjectionQuery> = k
                    .points
                    .iter()
                    .flatten()
                    .filter_map(|p| {
                        let mp = self.map.points.get(p)?;
                        Some(ProjectionQuery {
                            id: *p,
                            pos: mp.pos,
                            descriptor: mp.descriptor,
                            min_level: 0,
                            max_level: 7,
                            radius: 10.0,
                            angle: None,
                        })
                    })
                    .collect();
                search_by_projection(&cam, frame, &queries, 0.9, false);
                n = self.optimize_frame(frame, true);
            }
            if n >= 50 {
                self.reference_kf = c;
                self.stats.relocalisations += 1;
                return true;
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nfslam_geometry::lie::se3_exp;

    #[test]
    fn a_correction_as_long_as_the_path_is_implausible() {
        // A motorway place 280 m back that looks the same: the correction is the distance.
        assert!(!plausible_correction(280.0, 0.2, 280.0));
        // 1 % drift over 350 m, and a few degrees over a long loop: plausible.
        assert!(plausible_correction(3.5, 1.0, 350.0));
        assert!(plausible_correction(0.5, 2.5, 10.0));
        assert!(plausible_correction(20.0, 20.0, 1000.0));
        // Turned by 10 degrees after 100 m of straight odometry: implausible.
        assert!(!plausible_correction(0.5, 10.0, 100.0));
    }

    #[test]
    fn ransac_recovers_a_rigid_motion_among_outliers() {
        let t = se3_exp(&nalgebra::Vector6::new(0.1, -0.2, 0.05, 1.0, 2.0, -0.5));
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for i in 0..100 {
            let p = Vector3::new(
                rng.random_range(-5.0..5.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(5.0..30.0),
            );
            src.push(p);
            if i % 3 == 0 {
                dst.push(p + Vector3::new(3.0, -2.0, 1.0) * rng.random_range(0.5..2.0));
            } else {
                dst.push((t * nalgebra::Point3::from(p)).coords);
            }
        }
        let (est, inl) = ransac_se3(
            &src,
            &dst,
            &|e: &Se3, k| ((e * nalgebra::Point3::from(src[k])).coords - dst[k]).norm() < 0.05,
            100,
            1,
        )
        .unwrap();
        assert_eq!(inl.len(), 66);
        assert!((est.translation.vector - t.translation.vector).norm() < 1e-9);
        assert!(est.rotation.angle_to(&t.rotation) < 1e-9);
    }
}
