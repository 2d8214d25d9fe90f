//! The segmentation step of paper III-B: per keyframe, which keypoints and map points fall in
//! which instance mask, and the instance's depth-consistent 3D points.
//!
//! `Keypoint::instance` is 1 + the index into the keyframe's instances (FrameFeatures v2), so a
//! keyframe's keypoints partition into its instances. A mask's edge pixels and see-through
//! regions carry background keypoints, and an occluder in front (a pole, a tree) carries its
//! depth onto keypoints whose patches straddle it: the depth-consistent subset is one window
//! of `depth_window` metres of camera depth (the vehicle's own extent), the densest, unless the
//! ground under the box's bottom edge (Li et al.'s box-bottom cue: the ray through it meets the
//! road `camera_height` below the camera) points to another window holding enough points.

use nalgebra::{Point3, Vector3};
use nfslam_geometry::StereoCamera;
use nfslam_slam::map::{KfId, Map, PointId};
use nfslam_vision::detection::Detection;

/// Settings of the segmentation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SegmentParams {
    /// Width of the depth window of one vehicle, metres.
    pub depth_window: f64,
    /// Largest depth of a point used, metres (stereo depth is too coarse beyond).
    pub max_depth: f64,
    /// Camera height above the road, metres: the ground under a box's bottom edge gives the
    /// depth the vehicle's window should be near (KITTI and the sim: 1.65).
    pub camera_height: f64,
}

impl Default for SegmentParams {
    fn default() -> Self {
        Self {
            depth_window: 5.0,
            max_depth: 45.0,
            camera_height: 1.65,
        }
    }
}

/// One instance of one keyframe with what falls in its mask.
#[derive(Clone, Debug, PartialEq)]
pub struct InstanceObservation {
    /// Index into the keyframe's instances.
    pub index: usize,
    /// Detector class.
    pub class_id: u16,
    /// Detector score.
    pub score: f32,
    /// Box `[x_min, y_min, x_max, y_max]`, left-image pixels.
    pub bbox: [f32; 4],
    /// Detector track id (0 = none).
    pub track_id: u32,
    /// Keypoints inside the instance (ascending index).
    pub keypoints: Vec<usize>,
    /// Map points of those keypoints that are depth-consistent (ascending id, unique).
    pub points: Vec<PointId>,
    /// Every map point of those keypoints (ascending id, unique), consistent or not.
    pub all_points: Vec<PointId>,
    /// World positions of the depth-consistent 3D points (map points, else stereo
    /// back-projections of keypoints without a map point).
    pub positions: Vec<Vector3<f64>>,
    /// Median camera depth of the consistent points (`None` without any).
    pub median_depth: Option<f64>,
    /// Camera depth range `(min, max)` of the consistent points (`None` without any).
    pub window: Option<(f64, f64)>,
    /// Mean of `positions` (`None` without any).
    pub centroid: Option<Vector3<f64>>,
}

/// Whether a detection's box is usable: finite, not inverted, not empty.
pub fn valid_box(b: &[f32; 4]) -> bool {
    b.iter().all(|v| v.is_finite()) && b[2] > b[0] && b[3] > b[1]
}

/// Segments keyframe `kf` of the map by its instances. Instances with an unusable box are
/// skipped (the caller counts them); keypoints whose instance index is out of range are
/// ignored.
pub fn segment_keyframe(
    map: &Map,
    kf: KfId,
    camera: &StereoCamera,
    instances: &[Detection],
    params: &SegmentParams,
) -> Vec<InstanceObservation> {
    let Some(k) = map.keyframes.get(&kf) else {
        return Vec::new();
    };
    let t_cw = k.t_cw;
    let t_wc = t_cw.inverse();
    let mut per: Vec<Vec<usize>> = vec![Vec::new(); instances.len()];
    for (i, kp) in k.keypoints.iter().enumerate() {
        let inst = kp.instance as usize;
        if inst >= 1 && inst <= instances.len() {
            per[inst - 1].push(i);
        }
    }
    let mut out = Vec::new();
    for (index, det) in instances.iter().enumerate() {
        if !valid_box(&det.bbox) {
            continue;
        }
        let kps = std::mem::take(&mut per[index]);
        // Candidate 3D points with their camera depth.
        let mut cands: Vec<(f64, Vector3<f64>, Option<PointId>)> = Vec::new();
        let mut all_points = Vec::new();
        for &i in &kps {
            let kp = &k.keypoints[i];
            let mp = k.points[i].and_then(|p| map.points.get(&p).map(|m| (p, m.pos)));
            if let Some((p, _)) = mp {
                all_points.push(p);
            }
            let pos = match mp {
                Some((_, pos)) => Some(pos),
                None if kp.has_depth() => {
                    let pc = camera.backproject(kp.x as f64, kp.y as f64, kp.depth as f64);
                    Some((t_wc * Point3::from(pc)).coords)
                }
                None => None,
            };
            let Some(pos) = pos.filter(|p| p.iter().all(|v| v.is_finite())) else {
                continue;
            };
            let z = (t_cw * Point3::from(pos)).z;
            if z > 0.1 && z < params.max_depth {
                cands.push((z, pos, mp.map(|m| m.0)));
            }
        }
        all_points.sort_unstable();
        all_points.dedup();
        let target = ground_contact_depth(index, instances, camera, params).map(|z| z + 1.0);
        let kept = depth_window(&cands, params.depth_window, target);
        let mut points: Vec<PointId> = kept.iter().filter_map(|c| c.2).collect();
        points.sort_unstable();
        points.dedup();
        let positions: Vec<Vector3<f64>> = kept.iter().map(|c| c.1).collect();
        let mut depths: Vec<f64> = kept.iter().map(|c| c.0).collect();
        depths.sort_by(f64::total_cmp);
        let median_depth = (!depths.is_empty()).then(|| depths[depths.len() / 2]);
        let window = (!depths.is_empty()).then(|| (depths[0], depths[depths.len() - 1]));
        let centroid = (!positions.is_empty())
            .then(|| positions.iter().sum::<Vector3<f64>>() / positions.len() as f64);
        out.push(InstanceObservation {
            index,
            class_id: det.class_id,
            score: det.score,
            bbox: det.bbox,
            track_id: det.track_id,
            keypoints: kps,
            points,
            all_points,
            positions,
            median_depth,
            window,
            centroid,
        });
    }
    out
}

/// Depth along the camera z of the ground under the bottom centre of instance `index`'s box:
/// the ray through that pixel meets the plane `camera_height` below the camera. `None` when the
/// bottom edge is at the image border (truncated), is covered by another instance's box that
/// reaches lower (a nearer vehicle hides the contact), or the ray does not meet the ground.
pub fn ground_contact_depth(
    index: usize,
    instances: &[Detection],
    camera: &StereoCamera,
    params: &SegmentParams,
) -> Option<f64> {
    let b = instances.get(index)?.bbox;
    let (u, v) = (0.5 * (b[0] + b[2]) as f64, b[3] as f64);
    if v >= camera.height as f64 - 3.0 {
        return None;
    }
    let hidden = instances.iter().enumerate().any(|(j, o)| {
        j != index
            && valid_box(&o.bbox)
            && (o.bbox[0] as f64) <= u
            && (o.bbox[2] as f64) >= u
            && (o.bbox[1] as f64) <= v
            && (o.bbox[3] as f64) > v + 2.0
    });
    if hidden {
        return None;
    }
    let dy = (v - camera.cy) / camera.fy;
    if dy <= 0.01 {
        return None;
    }
    let z = params.camera_height / dy;
    (z.is_finite() && z < params.max_depth).then_some(z)
}

/// The candidates of one depth window of `width` metres: the densest (the nearest on ties);
/// with a `target` depth, among the windows holding at least 30 % of the densest one's count
/// (and 3), the one whose centre is nearest the target. Original order kept.
fn depth_window<T: Clone>(
    cands: &[(f64, Vector3<f64>, T)],
    width: f64,
    target: Option<f64>,
) -> Vec<(f64, Vector3<f64>, T)> {
    if cands.is_empty() {
        return Vec::new();
    }
    let mut z: Vec<f64> = cands.iter().map(|c| c.0).collect();
    z.sort_by(f64::total_cmp);
    // (start depth, count, centre) of every window starting at a candidate.
    let mut windows = Vec::with_capacity(z.len());
    let mut hi = 0;
    for lo in 0..z.len() {
        while hi < z.len() && z[hi] <= z[lo] + width {
            hi += 1;
        }
        windows.push((z[lo], hi - lo, 0.5 * (z[lo] + z[hi - 1])));
    }
    let best = windows.iter().map(|w| w.1).max().unwrap_or(0);
    // The densest window; the first (nearest) of equally dense ones.
    let mut pick_lo = windows.iter().find(|w| w.1 == best).map_or(z[0], |w| w.0);
    if let Some(t) = target {
        let need = 3.max((0.3 * best as f64).ceil() as usize);
        let mut pick: Option<(f64, usize, f64)> = None;
        for w in &windows {
            if w.1 < need {
                continue;
            }
            let d = (w.2 - t).abs();
            if pick.is_none_or(|p| d < (p.2 - t).abs() - 1e-9) {
                pick = Some(*w);
            }
        }
        if let Some(p) = pick {
            pick_lo = p.0;
        }
    }
    cands
        .iter()
        .filter(|c| c.0 >= pick_lo && c.0 <= pick_lo + width)
        .cloned()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn densest_window_drops_background_behind_the_vehicle() {
        let p = Vector3::zeros();
        let mut c: Vec<(f64, Vector3<f64>, u32)> =
            (0..20).map(|i| (10.0 + 0.2 * i as f64, p, i)).collect();
        c.push((30.0, p, 100));
        c.push((31.0, p, 101));
        c.push((2.0, p, 102));
        let kept = depth_window(&c, 5.0, None);
        assert_eq!(kept.len(), 20);
        assert!(kept.iter().all(|k| k.2 < 100));
        assert!(depth_window::<u32>(&[], 5.0, None).is_empty());
        // A denser cluster in front (an occluding pole's edge) loses to the cluster at the
        // ground-contact depth of the box, when that holds enough points.
        let mut d: Vec<(f64, Vector3<f64>, u32)> =
            (0..30).map(|i| (14.0 + 0.03 * i as f64, p, i)).collect();
        d.extend((0..15).map(|i| (24.0 + 0.2 * i as f64, p, 100 + i)));
        assert!(depth_window(&d, 5.0, None).iter().all(|k| k.2 < 100));
        let kept = depth_window(&d, 5.0, Some(25.3));
        assert_eq!(kept.len(), 15);
        assert!(kept.iter().all(|k| k.2 >= 100));
        // Too few points at the target: the densest window stays.
        d.truncate(32);
        assert!(depth_window(&d, 5.0, Some(25.3)).iter().all(|k| k.2 < 100));
    }

    #[test]
    fn boxes_must_be_finite_and_not_inverted() {
        assert!(valid_box(&[1.0, 2.0, 3.0, 4.0]));
        assert!(!valid_box(&[3.0, 2.0, 1.0, 4.0]));
        assert!(!valid_box(&[1.0, 2.0, 1.0, 4.0]));
        assert!(!valid_box(&[f32::NAN, 2.0, 3.0, 4.0]));
    }
}
