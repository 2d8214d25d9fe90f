//! Point fusion between neighbouring keyframes and culling of recently created points
//! (ORB-SLAM2's `LocalMapping::SearchInNeighbors`, `ORBmatcher::Fuse` and
//! `LocalMapping::MapPointCulling`).
//!
//! New keyframes bring new points (stereo and triangulated) that often duplicate points the
//! neighbours already have: the keypoint was not matched during tracking, so a second point was
//! made for the same landmark. Fusion projects the new keyframe's points into its first- and
//! second-order covisible keyframes, and their points into it: a projection that lands on a
//! keypoint holding another point merges the two (the one with more observations stays), one
//! that lands on a free keypoint adds an observation. Culling removes recent points that
//! tracking rarely finds where they are predicted, or that too few keyframes observe.
//!
//! Deterministic: keyframes in covisibility order (weight, then id), points in keypoint order.

use std::collections::BTreeSet;

use nfslam_geometry::StereoCamera;

use crate::frame::{ScalePyramid, hamming};
use crate::map::{KfId, Map, PointId};
use crate::matcher::TH_LOW;

/// Settings of [`search_in_neighbours`] (ORB-SLAM2 defaults for stereo).
#[derive(Clone, Copy, Debug)]
pub struct FusionParams {
    /// First-order covisible keyframes (ORB-SLAM2: 10).
    pub neighbours: usize,
    /// Second-order keyframes taken from each first-order one (ORB-SLAM2: 5).
    pub second_order: usize,
    /// Search radius in pixels at level 0, scaled by the predicted octave (ORB-SLAM2: 3).
    pub radius: f64,
}

impl Default for FusionParams {
    fn default() -> Self {
        Self {
            neighbours: 10,
            second_order: 5,
            radius: 3.0,
        }
    }
}

/// What a fusion pass did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FuseStats {
    /// Duplicates merged (one point erased, its observations moved to the other).
    pub merged: usize,
    /// Observations added to free keypoints.
    pub added: usize,
}

impl std::ops::AddAssign for FuseStats {
    fn add_assign(&mut self, o: Self) {
        self.merged += o.merged;
        self.added += o.added;
    }
}

/// ORB-SLAM2 `Fuse`: projects each of `points` into keyframe `kf`; among the keypoints within
/// `radius` times the predicted octave's scale, on the predicted level or the one below, whose
/// reprojection error passes the chi-square gate (5.99 mono, 7.8 stereo with the right column),
/// the closest descriptor within [`TH_LOW`] is taken. If that keypoint holds another point the
/// two merge (the one with more observations, stereo counting twice, is kept; the projected one
/// on a tie), otherwise the point gains the observation. Points that `kf` already observes,
/// project behind it, outside the image, outside their scale-invariance distance or at more
/// than 60 degrees from their mean viewing direction are skipped.
pub fn fuse(
    map: &mut Map,
    kf: KfId,
    points: &[PointId],
    cam: &StereoCamera,
    pyr: &ScalePyramid,
    radius: f64,
) -> FuseStats {
    let mut stats = FuseStats::default();
    let mut cand = Vec::new();
    for &p in points {
        let Some(k) = map.keyframes.get(&kf) else {
            return stats;
        };
        let Some(mp) = map.points.get(&p) else {
            continue;
        };
        if mp.observations.contains_key(&kf) {
            continue;
        }
        let pc = k.t_cw.rotation * mp.pos + k.t_cw.translation.vector;
        let Some(z) = cam.project(&pc) else { continue };
        if !cam.contains(z.u_left, z.v) {
            continue;
        }
        let po = mp.pos - k.center();
        let dist = po.norm();
        if dist < 0.8 * mp.min_dist || dist > 1.2 * mp.max_dist {
            continue;
        }
        if po.dot(&mp.normal) < 0.5 * dist {
            continue;
        }
        let level = mp.predict_scale(dist, pyr);
        let r = radius * pyr.factor(level);
        k.grid.features_in_area(
            &k.keypoints,
            z.u_left,
            z.v,
            r,
            (level as i32 - 1, level as i32),
            &mut cand,
        );
        let mut best = (u32::MAX, usize::MAX);
        for &i in &cand {
            let kp = &k.keypoints[i];
            let (ex, ey) = (z.u_left - kp.x as f64, z.v - kp.y as f64);
            let inv_s2 = pyr.inv_sigma2[kp.octave as usize];
            if kp.has_depth() {
                let er = z.u_right - kp.u_right as f64;
                if (ex * ex + ey * ey + er * er) * inv_s2 > 7.8 {
                    continue;
                }
            } else if (ex * ex + ey * ey) * inv_s2 > 5.99 {
                continue;
            }
            let d = hamming(&mp.descriptor, &kp.descriptor);
            if d < best.0 || (d == best.0 && i < best.1) {
                best = (d, i);
            }
        }
        if best.0 > TH_LOW {
            continue;
        }
        let i = best.1;
        match k.points[i].filter(|q| map.points.contains_key(q)) {
            Some(q) => {
                let (wq, wp) = (
                    map.weighted_observations(&map.points[&q]),
                    map.weighted_observations(mp),
                );
                if wq > wp {
                    map.replace_point(p, q, pyr);
                } else {
                    map.replace_point(q, p, pyr);
                }
                stats.merged += 1;
            }
            None => {
                map.add_observation(p, kf, i);
                stats.added += 1;
            }
        }
    }
    stats
}

/// The target keyframes of [`search_in_neighbours`]: the best `neighbours` covisible keyframes
/// of `kf`, then for each the best `second_order` of its own, without `kf` and repeats.
pub fn fusion_targets(map: &Map, kf: KfId, params: &FusionParams) -> Vec<KfId> {
    let Some(k) = map.keyframes.get(&kf) else {
        return Vec::new();
    };
    let first = k.best_covisibles(params.neighbours);
    let mut seen: BTreeSet<KfId> = first.iter().copied().collect();
    seen.insert(kf);
    let mut out = first.clone();
    for f in &first {
        for s in map.keyframes[f].best_covisibles(params.second_order) {
            if seen.insert(s) {
                out.push(s);
            }
        }
    }
    out
}

/// ORB-SLAM2 `SearchInNeighbors`: fuses the points of keyframe `kf` into its first- and
/// second-order covisible keyframes ([`fusion_targets`]), then the points of those keyframes
/// into `kf`; finally recomputes the descriptors and normals of `kf`'s points and its
/// covisibility edges.
pub fn search_in_neighbours(
    map: &mut Map,
    kf: KfId,
    cam: &StereoCamera,
    pyr: &ScalePyramid,
    params: &FusionParams,
) -> FuseStats {
    let targets = fusion_targets(map, kf, params);
    let mut stats = FuseStats::default();
    let own = |map: &Map| -> Vec<PointId> {
        map.keyframes[&kf]
            .points
            .iter()
            .flatten()
            .copied()
            .filter(|p| map.points.contains_key(p))
            .collect()
    };
    for &t in &targets {
        // Re-read: points of `kf` replaced in an earlier target are gone.
        let pts = own(map);
        stats += fuse(map, t, &pts, cam, pyr, params.radius);
    }
    let mut seen = BTreeSet::new();
    let mut cands = Vec::new();
    for t in &targets {
        let Some(k) = map.keyframes.get(t) else {
            continue;
        };
        for &p in k.points.iter().flatten() {
            if seen.insert(p)
                && map
                    .points
                    .get(&p)
                    .is_some_and(|mp| !mp.observations.contains_key(&kf))
            {
                cands.push(p);
            }
        }
    }
    stats += fuse(map, kf, &cands, cam, pyr, params.radius);
    for p in own(map) {
        map.update_point(p, pyr);
    }
    map.update_connections(kf);
    stats
}

/// ORB-SLAM2 `MapPointCulling` for the keyframe `current`: a recent point is erased when
/// tracking found it in fewer than a quarter of the frames where it was predicted visible, or
/// when two keyframes after its creation at most `th_obs` observations see it (stereo ones
/// counting twice; ORB-SLAM2: 3 for stereo). Points three keyframes old leave the recent list.
/// Returns the points that stay recent, in order.
pub fn cull_recent_points(
    map: &mut Map,
    recent: &[PointId],
    current: KfId,
    th_obs: usize,
) -> Vec<PointId> {
    let mut keep = Vec::new();
    for &p in recent {
        let Some(mp) = map.points.get(&p) else {
            continue;
        };
        let age = current.saturating_sub(mp.first_kf);
        let weighted = map.weighted_observations(mp);
        if mp.found_ratio() < 0.25 || (age >= 2 && weighted <= th_obs) {
            map.erase_point(p);
        } else if age < 3 {
            keep.push(p);
        }
    }
    keep
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
    use nfslam_geometry::Se3;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::frame::{Descriptor, Grid, Keypoint};
    use crate::map::KeyFrame;

    fn keypoint(cam: &StereoCamera, t_cw: &Se3, pw: &Vector3<f64>, d: Descriptor) -> Keypoint {
        let pc = t_cw * Point3::from(*pw);
        let z = cam.project(&pc.coords).unwrap();
        Keypoint {
            x: z.u_left as f32,
            y: z.v as f32,
            octave: 0,
            angle: 0.0,
            response: 1.0,
            descriptor: d,
            u_right: z.u_right as f32,
            depth: pc.z as f32,
            instance: 0,
        }
    }

    fn keyframe(cam: &StereoCamera, t_cw: Se3, kps: Vec<Keypoint>) -> KeyFrame {
        let grid = Grid::new(cam, &kps);
        KeyFrame::new(0, 0, t_cw, kps, grid)
    }

    /// Three keyframes 0.5 m apart along the optical axis seeing the same `n` landmarks
    /// (keypoint `i` of every keyframe is landmark `i`, with stereo depth). Landmarks are
    /// mapped once, observed by all three keyframes, except the last `dup` ones: keyframes 0
    /// and 1 share one point for each, and keyframe 2 made its own (a duplicate) for it.
    struct Scene {
        map: Map,
        truth: Vec<Vector3<f64>>,
        dups: Vec<(PointId, PointId)>,
    }

    fn scene(n: usize, dup: usize) -> Scene {
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let poses: Vec<Se3> = (0..3)
            .map(|k| {
                Se3::from_parts(
                    Translation3::new(0.05 * k as f64, 0.0, 0.5 * k as f64),
                    UnitQuaternion::from_euler_angles(0.0, 0.01 * k as f64, 0.0),
                )
                .inverse()
            })
            .collect();
        let mut truth = Vec::new();
        let mut descs = Vec::new();
        while truth.len() < n {
            let z = rng.random_range(6.0..30.0);
            let p = Vector3::new(
                rng.random_range(-0.4..0.4) * z,
                rng.random_range(-0.15..0.15) * z,
                z + 2.0,
            );
            // Keep landmarks well apart in the image so that each projection has one candidate.
            let uv = |q: &Vector3<f64>| cam.project(q).map(|z| (z.u_left, z.v));
            let (u, v) = uv(&p).unwrap();
            if truth
                .iter()
                .any(|q| uv(q).is_some_and(|(a, b)| (a - u).hypot(b - v) < 12.0))
            {
                continue;
            }
            let mut d = [0u8; 32];
            for b in d.iter_mut() {
                *b = rng.random_range(0..=255);
            }
            truth.push(p);
            descs.push(d);
        }
        let mut map = Map::default();
        let kfs: Vec<KfId> = poses
            .iter()
            .map(|t| {
                let kps = truth
                    .iter()
                    .zip(&descs)
                    .map(|(p, d)| keypoint(&cam, t, p, *d))
                    .collect();
                map.add_keyframe(keyframe(&cam, *t, kps))
            })
            .collect();
        let mut dups = Vec::new();
        for (i, p) in truth.iter().enumerate() {
            // A small error so that positions differ between the duplicates.
            let id = map.add_point(*p + Vector3::new(0.01, 0.0, 0.0), kfs[0], i, &pyr);
            map.add_observation(id, kfs[1], i);
            if i < n - dup {
                map.add_observation(id, kfs[2], i);
            } else {
                let d = map.add_point(*p - Vector3::new(0.01, 0.0, 0.0), kfs[2], i, &pyr);
                dups.push((id, d));
            }
            map.update_point(id, &pyr);
        }
        for &k in &kfs {
            map.update_connections(k);
        }
        Scene { map, truth, dups }
    }

    #[test]
    fn fusion_merges_duplicates_and_keeps_observations_consistent() {
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let mut s = scene(200, 30);
        s.map.check_consistency().unwrap();
        let before = s.map.points.len();
        assert_eq!(before, 230);
        let stats = search_in_neighbours(&mut s.map, 2, &cam, &pyr, &FusionParams::default());
        s.map.check_consistency().unwrap();
        // Every duplicate merged into the point with more observations (the one of keyframes
        // 0 and 1), which now has all three observations.
        assert_eq!(stats.merged, 30, "{stats:?}");
        assert_eq!(stats.added, 0, "{stats:?}");
        assert_eq!(s.map.points.len(), 200);
        for &(kept, gone) in &s.dups {
            assert!(!s.map.points.contains_key(&gone));
            let mp = &s.map.points[&kept];
            let obs: Vec<(KfId, usize)> = mp.observations.iter().map(|(&k, &i)| (k, i)).collect();
            let i = obs[0].1;
            assert_eq!(obs, vec![(0, i), (1, i), (2, i)]);
            assert!((mp.pos - s.truth[i]).norm() < 0.02);
        }
        // One point per landmark: each keypoint of each keyframe holds the landmark's point.
        for k in s.map.keyframes.values() {
            let ids: BTreeSet<PointId> = k.points.iter().flatten().copied().collect();
            assert_eq!(ids.len(), 200);
        }
        // Covisibility of the new keyframe counts the merged points.
        assert_eq!(s.map.keyframes[&2].covisibility.get(&0), Some(&200));
        // The change log names the erased duplicates.
        let ch = s.map.take_changes();
        for &(_, gone) in &s.dups {
            assert!(ch.removed_points.contains(&gone));
        }
        // A second pass finds nothing left to do.
        let again = search_in_neighbours(&mut s.map, 2, &cam, &pyr, &FusionParams::default());
        assert_eq!(again, FuseStats::default());
    }

    #[test]
    fn fusion_adds_missing_observations() {
        // Keyframe 2 sees landmark i but its keypoint was never associated: fusion adds the
        // observation instead of a new point.
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let mut s = scene(120, 20);
        for &(_, d) in &s.dups {
            s.map.erase_point(d);
        }
        s.map.check_consistency().unwrap();
        let stats = search_in_neighbours(&mut s.map, 2, &cam, &pyr, &FusionParams::default());
        s.map.check_consistency().unwrap();
        assert_eq!(
            stats,
            FuseStats {
                merged: 0,
                added: 20
            }
        );
        for &(kept, _) in &s.dups {
            assert_eq!(s.map.points[&kept].observations.len(), 3);
        }
    }

    #[test]
    fn fusion_ignores_a_point_with_a_wrong_descriptor_or_position() {
        let cam = StereoCamera::kitti_00();
        let pyr = ScalePyramid::default();
        let mut s = scene(100, 2);
        let (a, b) = (s.dups[0], s.dups[1]);
        // The first duplicate's keypoint in keyframe 2 gets an unrelated descriptor (all
        // observations of a point disagree with it); the second is moved 1 m sideways.
        let i = s.map.points[&a.1].observations[&2];
        s.map.keyframe_mut(2).unwrap().keypoints[i].descriptor = [0x55; 32];
        s.map.update_point(a.1, &pyr);
        let mut far = (*s.map.points[&b.0]).clone();
        far.pos.x += 1.0;
        s.map.set_point_pos(b.0, far.pos);
        s.map.set_point_pos(b.1, far.pos);
        let stats = search_in_neighbours(&mut s.map, 2, &cam, &pyr, &FusionParams::default());
        s.map.check_consistency().unwrap();
        assert_eq!(stats.merged, 0, "{stats:?}");
        assert!(s.map.points.contains_key(&a.1) && s.map.points.contains_key(&b.1));
    }

    #[test]
    fn culling_removes_points_seen_once_or_rarely_found() {
        let pyr = ScalePyramid::default();
        let mut s = scene(50, 0);
        // A new point seen by keyframe 0 only (one stereo observation, weight 2).
        let k0 = &s.map.keyframes[&0];
        let mut kp = k0.keypoints[0];
        kp.x += 300.0;
        let kf = s.map.keyframe_mut(0).unwrap();
        kf.keypoints.push(kp);
        kf.points.push(None);
        let once = s.map.add_point(Vector3::new(3.0, 0.0, 20.0), 0, 50, &pyr);
        // A well observed point found in only 1 of 5 predicted frames.
        let rare = s.map.keyframes[&0].points[1].unwrap();
        s.map.point_mut(rare).unwrap().visible = 5;
        let good = s.map.keyframes[&0].points[2].unwrap();
        let recent = vec![once, rare, good];
        // One keyframe later the single observation is still allowed.
        let r1 = cull_recent_points(&mut s.map, &recent, 1, 3);
        assert_eq!(r1, vec![once, good]);
        assert!(!s.map.points.contains_key(&rare));
        // Two keyframes after creation it is removed; the good point stays.
        let r2 = cull_recent_points(&mut s.map, &r1, 2, 3);
        assert_eq!(r2, vec![good]);
        assert!(!s.map.points.contains_key(&once));
        assert!(s.map.points.contains_key(&good));
        s.map.check_consistency().unwrap();
        // Three keyframes old: it leaves the recent list but stays in the map.
        let r3 = cull_recent_points(&mut s.map, &r2, 3, 3);
        assert!(r3.is_empty());
        assert!(s.map.points.contains_key(&good));
    }
}
