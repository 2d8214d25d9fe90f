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
//!
//! At an occlusion boundary between two instances, a keypoint just inside the farther
//! vehicle's mask takes the nearer one's depth (its stereo window straddles the silhouette).
//! For a far, mostly hidden vehicle those few points are all it has, and they would place it
//! on the occluder. So a keypoint within `boundary_radius` pixels (times its octave's scale)
//! of another instance's mask whose depth lies in that instance's own depth window (from the
//! first pass) counts for that instance's surface, not this one's, and is left out.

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
    /// Occlusion boundaries: a keypoint within this many level-0 pixels (times its octave's
    /// scale) of another instance's mask, at that instance's depth, is left out.
    pub boundary_radius: f64,
}

impl Default for SegmentParams {
    fn default() -> Self {
        Self {
            depth_window: 5.0,
            max_depth: 45.0,
            camera_height: 1.65,
            boundary_radius: 5.0,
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
    // Candidate 3D points of every instance: (camera depth, world position, (map point,
    // keypoint)); every map point of its keypoints.
    type Cand = (f64, Vector3<f64>, (Option<PointId>, usize));
    let mut cands: Vec<Vec<Cand>> = vec![Vec::new(); instances.len()];
    let mut all: Vec<Vec<PointId>> = vec![Vec::new(); instances.len()];
    for (index, det) in instances.iter().enumerate() {
        if !valid_box(&det.bbox) {
            continue;
        }
        for &i in &per[index] {
            let kp = &k.keypoints[i];
            let mp = k.points[i].and_then(|p| map.points.get(&p).map(|m| (p, m.pos)));
            if let Some((p, _)) = mp {
                all[index].push(p);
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
                cands[index].push((z, pos, (mp.map(|m| m.0), i)));
            }
        }
    }
    let targets: Vec<Option<f64>> = (0..instances.len())
        .map(|i| ground_contact_depth(i, instances, camera, params).map(|z| z + 1.0))
        .collect();
    // First pass: each instance's depth window on its own.
    let first: Vec<Option<(f64, f64)>> = cands
        .iter()
        .zip(&targets)
        .map(|(c, t)| window_of(&depth_window(c, params.depth_window, *t)))
        .collect();
    let mut out = Vec::new();
    for (index, det) in instances.iter().enumerate() {
        if !valid_box(&det.bbox) {
            continue;
        }
        let kps = std::mem::take(&mut per[index]);
        // Keypoints at another instance's silhouette carrying its depth ("suspects") belong
        // to it, unless this instance's other points put its own surface at that depth too
        // (two vehicles touching in the image at about the same depth).
        let suspect: Vec<bool> = cands[index]
            .iter()
            .map(|c| {
                let kp = &k.keypoints[c.2.1];
                let r = params.boundary_radius * 1.2f64.powi(kp.octave as i32);
                instances.iter().enumerate().any(|(j, other)| {
                    j != index
                        && first[j].is_some_and(|(lo, hi)| c.0 >= lo - 0.5 && c.0 <= hi + 0.5)
                        && touches(other, kp.x as f64, kp.y as f64, r)
                })
            })
            .collect();
        let clean: Vec<Cand> = cands[index]
            .iter()
            .zip(&suspect)
            .filter(|(_, s)| !**s)
            .map(|(c, _)| *c)
            .collect();
        let surface = window_of(&depth_window(&clean, params.depth_window, targets[index]));
        let own: Vec<Cand> = cands[index]
            .iter()
            .zip(&suspect)
            .filter(|(c, s)| {
                !**s || surface.is_some_and(|(lo, hi)| c.0 >= lo - 0.5 && c.0 <= hi + 0.5)
            })
            .map(|(c, _)| *c)
            .collect();
        let mut all_points = std::mem::take(&mut all[index]);
        all_points.sort_unstable();
        all_points.dedup();
        let kept = depth_window(&own, params.depth_window, targets[index]);
        let mut points: Vec<PointId> = kept.iter().filter_map(|c| c.2.0).collect();
        points.sort_unstable();
        points.dedup();
        let positions: Vec<Vector3<f64>> = kept.iter().map(|c| c.1).collect();
        let mut depths: Vec<f64> = kept.iter().map(|c| c.0).collect();
        depths.sort_by(f64::total_cmp);
        let median_depth = (!depths.is_empty()).then(|| depths[depths.len() / 2]);
        let window = window_of(&kept);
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

/// Depth range `(min, max)` of candidates (`None` without any).
fn window_of<T>(c: &[(f64, Vector3<f64>, T)]) -> Option<(f64, f64)> {
    let lo = c.iter().map(|x| x.0).min_by(f64::total_cmp)?;
    let hi = c.iter().map(|x| x.0).max_by(f64::total_cmp)?;
    Some((lo, hi))
}

/// Whether detection `d` covers a pixel within `r` of `(x, y)`: the point itself or one of
/// eight around it at distance `r` (its mask when it has one, else its box).
fn touches(d: &Detection, x: f64, y: f64, r: f64) -> bool {
    if !valid_box(&d.bbox) {
        return false;
    }
    let h = r * std::f64::consts::FRAC_1_SQRT_2;
    [
        (0.0, 0.0),
        (r, 0.0),
        (-r, 0.0),
        (0.0, r),
        (0.0, -r),
        (h, h),
        (h, -h),
        (-h, h),
        (-h, -h),
    ]
    .iter()
    .any(|(dx, dy)| d.covers((x + dx) as f32, (y + dy) as f32))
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

    /// One keyframe at the origin with rectangular instance masks and keypoints
    /// `(x, y, depth, instance)`; returns the segmentation.
    fn segment_rects(rects: &[[u32; 4]], kps: &[(f32, f32, f32, u32)]) -> Vec<InstanceObservation> {
        use nfslam_geometry::Se3;
        use nfslam_slam::frame::{Grid, Keypoint};
        use nfslam_slam::map::KeyFrame;
        use nfslam_vision::rle::RleMask;
        let cam = StereoCamera::kitti_00();
        let keypoints: Vec<Keypoint> = kps
            .iter()
            .map(|&(x, y, depth, instance)| Keypoint {
                x,
                y,
                octave: 0,
                angle: 0.0,
                response: 1.0,
                descriptor: [0; 32],
                u_right: x - (cam.fx * cam.baseline / depth as f64) as f32,
                depth,
                instance,
            })
            .collect();
        let grid = Grid::new(&cam, &keypoints);
        let mut map = Map::default();
        let kf = map.add_keyframe(KeyFrame::new(0, 0, Se3::identity(), keypoints, grid));
        let (w, h) = (cam.width, cam.height);
        let dets: Vec<Detection> = rects
            .iter()
            .map(|r| {
                let mut bm = vec![0u8; (w * h) as usize];
                for y in r[1]..=r[3] {
                    for x in r[0]..=r[2] {
                        bm[(y * w + x) as usize] = 1;
                    }
                }
                Detection {
                    class_id: 1,
                    score: 1.0,
                    bbox: r.map(|v| v as f32),
                    mask: Some(RleMask::encode(w, h, &bm).unwrap()),
                    track_id: 0,
                }
            })
            .collect();
        segment_keyframe(&map, kf, &cam, &dets, &SegmentParams::default())
    }

    #[test]
    fn points_at_a_nearer_vehicles_silhouette_are_not_the_farther_ones() {
        // A near car (instance 1, 10 m) and, left of it and partly hidden, a far one
        // (instance 2, 30 m) whose keypoints at the shared edge took the near car's depth.
        // Both reach the image's bottom row: no ground-contact depth to steer the windows.
        let near = [600, 150, 700, 374];
        let far = [540, 160, 599, 374];
        let mut kps: Vec<(f32, f32, f32, u32)> = (0..20)
            .map(|i| (610.0 + 4.0 * i as f32, 160.0 + 4.0 * i as f32, 10.0, 1))
            .collect();
        let bleed: Vec<(f32, f32, f32, u32)> = (0..4)
            .map(|i| (597.0 + 0.5 * i as f32, 170.0 + 15.0 * i as f32, 10.3, 2))
            .collect();
        kps.extend(&bleed);
        // Only the bleeding points: the far car has no depth of its own.
        let segs = segment_rects(&[near, far], &kps);
        assert_eq!(segs[0].positions.len(), 20);
        assert!(segs[1].positions.is_empty(), "{:?}", segs[1].window);
        assert!(segs[1].centroid.is_none());
        assert_eq!(
            segs[1].keypoints.len(),
            4,
            "the keypoints stay the instance's"
        );
        // With points of its own, the far car keeps those and not the bleeding ones.
        kps.extend((0..6).map(|i| (550.0 + 5.0 * i as f32, 180.0 + 5.0 * i as f32, 30.0, 2)));
        let segs = segment_rects(&[near, far], &kps);
        assert_eq!(segs[1].positions.len(), 6);
        assert!((segs[1].median_depth.unwrap() - 30.0).abs() < 1e-3);
        // Two cars touching in the image at about the same depth keep their edge points.
        let mut same: Vec<(f32, f32, f32, u32)> = kps[..20].to_vec();
        same.extend(bleed.iter().map(|b| (b.0, b.1, 10.8, 2)));
        same.extend((0..6).map(|i| (550.0 + 5.0 * i as f32, 180.0 + 5.0 * i as f32, 11.5, 2)));
        let segs = segment_rects(&[near, far], &same);
        assert_eq!(segs[1].positions.len(), 10);
        // Away from any other mask nothing is left out.
        let alone: Vec<(f32, f32, f32, u32)> =
            bleed.iter().map(|b| (b.0 - 30.0, b.1, 10.3, 2)).collect();
        let segs = segment_rects(&[near, far], &[kps[..20].to_vec(), alone].concat());
        assert_eq!(segs[1].positions.len(), 4);
    }

    #[test]
    fn boxes_must_be_finite_and_not_inverted() {
        assert!(valid_box(&[1.0, 2.0, 3.0, 4.0]));
        assert!(!valid_box(&[3.0, 2.0, 1.0, 4.0]));
        assert!(!valid_box(&[1.0, 2.0, 1.0, 4.0]));
        assert!(!valid_box(&[f32::NAN, 2.0, 3.0, 4.0]));
    }
}
