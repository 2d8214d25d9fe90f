//! Association of a keyframe's instances with the object landmarks (paper III-B): one object
//! per physical vehicle.
//!
//! Evidence per (instance, object) pair, all computed from the current map:
//! - **shared map points, majority vote**: each depth-consistent map point of the instance
//!   votes for the object that holds it (the object in whose masks it was seen most often);
//!   an object needs `min_votes` votes and at least half of the instance's votes;
//! - **3D proximity**: the distance from the instance's 3D centroid to the object's box;
//! - **2D overlap**: the [`rect_overlap`] of the instance's 2D box with the object's box
//!   projected into the keyframe and clipped to the image;
//! - **detector track ids** when present: the same track id as the object's last observation
//!   relaxes the proximity gate (`track_near` instead of `near`) but never suffices alone:
//!   real detectors switch ids.
//!
//! A pair is admissible when the classes agree and either the vote test passes (and the
//! instance is within `max_vote_distance` of the object, so points fused across vehicles
//! cannot jump far), or it is within `near` (with a centroid of at least `min_near_positions`
//! points, [`AssociationParams::near_enough`]), or within `track_near` with the same track id.
//! The 2D overlap admits nothing in this pass; it only ranks.
//! Admissible pairs are taken greedily by score (votes, then proximity, 2D overlap and track
//! agreement; ties by object then instance index): each object takes at most one instance per
//! keyframe. The 2D term settles what the 3D evidence cannot: of two vehicles parked nose to
//! tail, the farther one's visible face lies within centimetres of both boxes, so its centroid
//! is as near to the wrong box as to its own; but its 2D box covers its own object's projection,
//! not the nearer vehicle's. A full overlap scores `overlap_weight` (by default 10, the whole
//! range of the proximity term), a vote 1.
//!
//! A second pass ([`associate_by_projection`]) takes the instances this 3D evidence leaves
//! unmatched, typically a car leaving the image at its border, whose mask is a sliver without
//! keypoints: the instance goes to the object whose box, projected into the keyframe and
//! clipped to the image, overlaps the instance's 2D box best (see [`rect_overlap`]: at least
//! `min_box_overlap`, and better than any other object's by `box_overlap_margin`), and whose
//! box is within `track_near` of the instance's centroid when it has one (so the 2D overlap
//! of a car behind another one in the line of sight does not count). Track ids play no part.

use std::collections::BTreeMap;

use nalgebra::Vector3;

use crate::messages::ObjectId;
use crate::segment::InstanceObservation;

/// Settings of the association.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AssociationParams {
    /// Votes an object needs.
    pub min_votes: usize,
    /// Instance centroid within this distance of the object's box: associated, metres.
    pub near: f64,
    /// The `near` test needs a centroid of at least this many positions: the mean of one or two
    /// points (often an occluder's edge inside the mask) does not place a vehicle.
    pub min_near_positions: usize,
    /// The same, with the same detector track id, metres.
    pub track_near: f64,
    /// Votes from an object farther than this are ignored, metres.
    pub max_vote_distance: f64,
    /// Projection pass: the least [`rect_overlap`] of an object's projected box.
    pub min_box_overlap: f64,
    /// Projection pass: the best object's overlap must beat every other's by this much.
    pub box_overlap_margin: f64,
    /// First pass: score of a full 2D overlap (scaled by the [`rect_overlap`]).
    pub overlap_weight: f64,
}

impl AssociationParams {
    /// The proximity test: a centroid of at least `min_near_positions` positions within `near`
    /// of the object (`d` metres).
    pub fn near_enough(&self, d: f64, positions: usize) -> bool {
        d <= self.near && positions >= self.min_near_positions
    }

    /// The score of an admissible pair: `votes` shared points, centroid `d` metres from the
    /// object, 2D `overlap` ([`rect_overlap`]) and whether the track ids agree.
    pub fn score(&self, votes: usize, d: f64, overlap: f64, track: bool) -> f64 {
        votes as f64
            + 5.0 * (self.track_near - d).max(0.0)
            + self.overlap_weight * overlap
            + if track { 3.0 } else { 0.0 }
    }
}

impl Default for AssociationParams {
    fn default() -> Self {
        Self {
            min_votes: 3,
            near: 0.8,
            min_near_positions: 5,
            track_near: 2.0,
            max_vote_distance: 3.0,
            min_box_overlap: 0.5,
            box_overlap_margin: 0.15,
            overlap_weight: 10.0,
        }
    }
}

/// What the association needs to know about an object.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidate {
    /// The object.
    pub id: ObjectId,
    /// Its class.
    pub class_id: u16,
    /// Distance from a world point to the object (its box; its last centroid if it has none).
    pub reference: Reference,
    /// Track id of its last observation (0 = none).
    pub last_track_id: u32,
    /// Its box projected into the keyframe and clipped to the image, `[u0, v0, u1, v1]`
    /// (`None`: no box, or not in front of the camera).
    pub rect: Option<[f64; 4]>,
}

/// The spatial extent of an object for the proximity test.
#[derive(Clone, Debug, PartialEq)]
pub enum Reference {
    /// An oriented box.
    Box(crate::box3d::Box3),
    /// A point (an object without a box yet).
    Point(Vector3<f64>),
}

impl Reference {
    /// Distance from a world point.
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        match self {
            Reference::Box(b) => b.distance(p),
            Reference::Point(c) => (p - c).norm(),
        }
    }
}

/// One decided pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    /// Index into the instances.
    pub instance: usize,
    /// The object.
    pub object: ObjectId,
    /// Votes it had.
    pub votes: usize,
    /// Distance of the instance centroid to the object, metres (infinite without a centroid).
    pub distance: f64,
}

/// Associates instances (of one keyframe, an image `width` pixels wide) with candidates.
/// `owner` maps a map point to the object that holds it. Returns the matches (sorted by
/// instance) and the indices of unmatched instances.
pub fn associate(
    instances: &[InstanceObservation],
    candidates: &[Candidate],
    owner: &BTreeMap<u64, ObjectId>,
    width: f64,
    params: &AssociationParams,
) -> (Vec<Match>, Vec<usize>) {
    let by_id: BTreeMap<ObjectId, &Candidate> = candidates.iter().map(|c| (c.id, c)).collect();
    // (score, object, instance, votes, distance); higher score first.
    let mut pairs: Vec<(f64, ObjectId, usize, usize, f64)> = Vec::new();
    for (ii, inst) in instances.iter().enumerate() {
        let mut votes: BTreeMap<ObjectId, usize> = BTreeMap::new();
        for p in &inst.points {
            if let Some(o) = owner.get(p) {
                *votes.entry(*o).or_default() += 1;
            }
        }
        let total: usize = votes.values().sum();
        for c in candidates {
            if c.class_id != inst.class_id {
                continue;
            }
            let v = votes.get(&c.id).copied().unwrap_or(0);
            let d = inst
                .centroid
                .map_or(f64::INFINITY, |x| c.reference.distance(&x));
            let track = inst.track_id != 0 && inst.track_id == c.last_track_id;
            let by_votes = v >= params.min_votes && 2 * v >= total && d <= params.max_vote_distance;
            let by_near = params.near_enough(d, inst.positions.len());
            let by_track = track && d <= params.track_near;
            if !(by_votes || by_near || by_track) {
                continue;
            }
            let overlap = c.rect.map_or(0.0, |r| {
                rect_overlap(&inst.bbox.map(|x| x as f64), &r, width)
            });
            let score = params.score(v, d, overlap, track);
            pairs.push((score, c.id, ii, v, d));
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut taken_obj = std::collections::BTreeSet::new();
    let mut taken_inst = vec![false; instances.len()];
    let mut matches = Vec::new();
    for (_, o, ii, v, d) in pairs {
        if taken_inst[ii] || !by_id.contains_key(&o) || !taken_obj.insert(o) {
            continue;
        }
        taken_inst[ii] = true;
        matches.push(Match {
            instance: ii,
            object: o,
            votes: v,
            distance: d,
        });
    }
    matches.sort_by_key(|m| m.instance);
    let unmatched = (0..instances.len()).filter(|&i| !taken_inst[i]).collect();
    (matches, unmatched)
}

/// An object's box as seen from a keyframe, for [`associate_by_projection`].
#[derive(Clone, Debug, PartialEq)]
pub struct Projected {
    /// The object.
    pub id: ObjectId,
    /// Its class.
    pub class_id: u16,
    /// Its box projected into the keyframe and clipped to the image, `[u0, v0, u1, v1]`.
    pub rect: [f64; 4],
    /// Its box in the world, for the centroid test.
    pub reference: Reference,
}

/// Overlap of a detection box `det` with an object's clipped projected box `proj`, both
/// `[u0, v0, u1, v1]` in an image `width` pixels wide: their intersection over union; for a
/// detection at the left or right image border and a projection reaching the same border (a
/// vehicle leaving the image: a sliver of it is left, and its near end, close to the camera,
/// projects much taller than the visible part), the fraction of the detection inside the
/// projection, provided the detection is at least a third of the projection's height.
pub fn rect_overlap(det: &[f64; 4], proj: &[f64; 4], width: f64) -> f64 {
    let area = |r: &[f64; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let i = [
        det[0].max(proj[0]),
        det[1].max(proj[1]),
        det[2].min(proj[2]),
        det[3].min(proj[3]),
    ];
    let inter = area(&i);
    let union = area(det) + area(proj) - inter;
    let iou = if union > 0.0 { inter / union } else { 0.0 };
    let at_left = |r: &[f64; 4]| r[0] <= 1.0;
    let at_right = |r: &[f64; 4]| r[2] >= width - 2.0;
    let border = (at_left(det) && at_left(proj)) || (at_right(det) && at_right(proj));
    let tall_enough = 3.0 * (det[3] - det[1]) >= proj[3] - proj[1];
    if border && tall_enough && area(det) > 0.0 {
        iou.max(inter / area(det))
    } else {
        iou
    }
}

/// The projection pass (see the module doc): associates `which` (indices into `instances`,
/// left unmatched by [`associate`]) with `objects` (those not matched in this keyframe) by
/// the 2D overlap of their projected boxes, in an image `width` pixels wide. Returns the
/// matches, sorted by instance.
pub fn associate_by_projection(
    instances: &[InstanceObservation],
    which: &[usize],
    objects: &[Projected],
    width: f64,
    params: &AssociationParams,
) -> Vec<Match> {
    // (overlap, object, instance, distance) of each instance's unambiguous best object.
    let mut pairs: Vec<(f64, ObjectId, usize, f64)> = Vec::new();
    for &ii in which {
        let inst = &instances[ii];
        let det = inst.bbox.map(|v| v as f64);
        let mut scored: Vec<(f64, ObjectId, f64)> = objects
            .iter()
            .filter(|o| o.class_id == inst.class_id)
            .map(|o| {
                let d = inst
                    .centroid
                    .map_or(f64::INFINITY, |c| o.reference.distance(&c));
                (rect_overlap(&det, &o.rect, width), o.id, d)
            })
            .collect();
        scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let Some(&(best, id, d)) = scored.first() else {
            continue;
        };
        let runner_up = scored.get(1).map_or(0.0, |x| x.0);
        let consistent = inst.centroid.is_none() || d <= params.track_near;
        if best >= params.min_box_overlap
            && best - runner_up >= params.box_overlap_margin
            && consistent
        {
            pairs.push((best, id, ii, d));
        }
    }
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut taken_obj = std::collections::BTreeSet::new();
    let mut out = Vec::new();
    for (_, o, ii, d) in pairs {
        if !taken_obj.insert(o) {
            continue;
        }
        out.push(Match {
            instance: ii,
            object: o,
            votes: 0,
            distance: d,
        });
    }
    out.sort_by_key(|m| m.instance);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::box3d::Box3;

    /// Image width of the tests.
    const W: f64 = 1241.0;

    fn inst(points: Vec<u64>, centroid: [f64; 3], track: u32) -> InstanceObservation {
        InstanceObservation {
            index: 0,
            class_id: 1,
            score: 1.0,
            bbox: [0.0, 0.0, 10.0, 10.0],
            track_id: track,
            keypoints: vec![],
            all_points: points.clone(),
            points,
            positions: vec![Vector3::from(centroid); 8],
            median_depth: Some(10.0),
            window: Some((9.0, 11.0)),
            centroid: Some(Vector3::from(centroid)),
        }
    }

    fn car_box(x: f64) -> Reference {
        Reference::Box(
            Box3::from_axes(
                Vector3::new(x, 0.8, 10.0),
                Vector3::x(),
                Vector3::y(),
                Vector3::new(4.0, 1.5, 1.8),
            )
            .unwrap(),
        )
    }

    fn cand(id: ObjectId, x: f64, track: u32) -> Candidate {
        Candidate {
            id,
            class_id: 1,
            reference: car_box(x),
            last_track_id: track,
            rect: None,
        }
    }

    #[test]
    fn votes_proximity_and_track_ids_each_play_their_part() {
        // Two parked cars 5 m apart (boxes 1 m apart), objects 1 and 2.
        let cands = vec![cand(1, 0.0, 7), cand(2, 5.0, 8)];
        let mut owner = BTreeMap::new();
        for p in 0..10 {
            owner.insert(p, 1);
        }
        for p in 10..20 {
            owner.insert(p, 2);
        }
        let p = AssociationParams::default();
        // Majority of votes for object 2 although the centroid is between the cars.
        let a = inst(vec![3, 11, 12, 13, 14, 15], [2.5, 0.8, 10.0], 0);
        // No shared points, but inside object 1's box.
        let b = inst(vec![100, 101], [0.5, 0.9, 10.2], 0);
        let (m, un) = associate(&[a.clone(), b.clone()], &cands, &owner, W, &p);
        assert_eq!(
            m.iter().map(|x| (x.instance, x.object)).collect::<Vec<_>>(),
            vec![(0, 2), (1, 1)]
        );
        assert!(un.is_empty());
        // Track ids alone never associate: far away with object 1's track id.
        let far = inst(vec![200], [0.0, 0.8, 30.0], 7);
        let (m, un) = associate(&[far], &cands, &owner, W, &p);
        assert!(m.is_empty() && un == vec![0]);
        // A switched track id (object 2's) next to object 1 still goes to object 1.
        let switched = inst(vec![201], [0.3, 0.8, 11.2], 8);
        let (m, _) = associate(&[switched], &cands, &owner, W, &p);
        assert_eq!(m[0].object, 1);
        // Near enough for the track gate only: associated with the track id, not without.
        let edge = inst(vec![202], [-3.3, 0.8, 10.0], 7);
        let (m, _) = associate(std::slice::from_ref(&edge), &cands, &owner, W, &p);
        assert_eq!(m.len(), 1);
        let mut no_track = edge;
        no_track.track_id = 0;
        assert!(associate(&[no_track], &cands, &owner, W, &p).0.is_empty());
        // A centroid of two points (an occluder's edge inside the mask) inside object 1's box
        // does not take the instance, the same centroid from eight points does; with the
        // instance's track id (object 2's, 1.3 m from its box) it goes to object 2.
        let mut thin = inst(vec![203], [1.7, 0.8, 10.0], 0);
        thin.positions.truncate(2);
        assert!(
            associate(std::slice::from_ref(&thin), &cands, &owner, W, &p)
                .0
                .is_empty()
        );
        thin.track_id = 8;
        let (m, _) = associate(std::slice::from_ref(&thin), &cands, &owner, W, &p);
        assert_eq!(m.len(), 1);
        assert_eq!(m[0].object, 2);
        // Votes from an object far away (points fused across vehicles) are ignored.
        let jump = inst(vec![11, 12, 13, 14], [5.0, 0.8, 20.0], 0);
        assert!(associate(&[jump], &cands, &owner, W, &p).0.is_empty());
        // Each object takes one instance per keyframe: the better one.
        let (m, un) = associate(&[b.clone(), b], &cands, &owner, W, &p);
        assert_eq!(m.len(), 1);
        assert_eq!(un.len(), 1);
        // Classes must agree.
        let mut ped = a;
        ped.class_id = 2;
        assert!(associate(&[ped], &cands, &owner, W, &p).0.is_empty());
    }

    #[test]
    fn two_cars_nose_to_tail_are_told_apart_by_their_projections() {
        use crate::box3d::project_box;
        use nfslam_geometry::{Se3, StereoCamera};
        // Two cars parked nose to tail along the line of sight, 0.4 m apart: A (object 1)
        // spans z 8..12 m, B (object 2) z 12.4..16.4 m, both 4 m to the right.
        let cam = StereoCamera::kitti_00();
        let t_cw = Se3::identity();
        let car = |z: f64| {
            Box3::from_axes(
                Vector3::new(4.0, 0.8, z),
                Vector3::z(),
                Vector3::y(),
                Vector3::new(4.0, 1.5, 1.8),
            )
            .unwrap()
        };
        let (a, b) = (car(10.0), car(14.4));
        let (ra, rb) = (
            project_box(&a, &t_cw, &cam).unwrap(),
            project_box(&b, &t_cw, &cam).unwrap(),
        );
        let w = cam.width as f64;
        let cands: Vec<Candidate> = [(1, &a, ra), (2, &b, rb)]
            .into_iter()
            .map(|(id, bx, r)| Candidate {
                id,
                class_id: 1,
                reference: Reference::Box(*bx),
                last_track_id: 0,
                rect: Some(r),
            })
            .collect();
        // B's instance: the part of its projection left of A's (A hides the rest); its
        // centroid, from points at the gap, is 5 cm inside A's box and 0.45 m from B's.
        let mut ib = inst(vec![], [4.0, 0.8, 11.95], 0);
        ib.bbox = [rb[0], rb[1], ra[0], rb[3]].map(|x| x as f32);
        // A's instance: all of A's projection; its centroid 0.3 m short of A's near face.
        let mut ia = inst(vec![], [4.0, 0.8, 7.7], 0);
        ia.bbox = ra.map(|x| x as f32);
        let (da, db) = (
            a.distance(&Vector3::new(4.0, 0.8, 11.95)),
            b.distance(&Vector3::new(4.0, 0.8, 11.95)),
        );
        assert!(da == 0.0 && (db - 0.45).abs() < 1e-9, "{da} {db}");
        // B's box covers a third of B's projection and none of A's.
        let det_b = ib.bbox.map(|x| x as f64);
        assert!(rect_overlap(&det_b, &rb, w) > 0.3 && rect_overlap(&det_b, &ra, w) < 0.01);
        let instances = [ib, ia];
        let owner = BTreeMap::new();
        let pairs = |p: &AssociationParams| {
            let (m, un) = associate(&instances, &cands, &owner, w, p);
            (
                m.iter().map(|x| (x.instance, x.object)).collect::<Vec<_>>(),
                un,
            )
        };
        // By 3D proximity alone, B's instance takes A's object and A's instance is left over.
        let no_2d = AssociationParams {
            overlap_weight: 0.0,
            ..Default::default()
        };
        assert_eq!(pairs(&no_2d), (vec![(0, 1)], vec![1]));
        // With the 2D overlap each instance goes to the object whose projection it covers.
        assert_eq!(
            pairs(&AssociationParams::default()),
            (vec![(0, 2), (1, 1)], vec![])
        );
        // The 2D overlap only ranks: it admits no pair the 3D evidence does not.
        let mut far = instances[0].clone();
        far.centroid = Some(Vector3::new(4.0, 0.8, 30.0));
        assert!(
            associate(&[far], &cands, &owner, w, &AssociationParams::default())
                .0
                .is_empty()
        );
    }

    #[test]
    fn a_sliver_at_the_border_goes_to_the_object_leaving_there() {
        let w = 1241.0;
        // A car leaving at the left border: 11 px of it left, its near end projects taller.
        let det = [0.0, 284.0, 11.0, 366.0];
        let proj = [0.0, 210.0, 14.8, 375.0];
        let iou = rect_overlap(&det, &[200.0, 210.0, 214.8, 375.0], w);
        assert!(rect_iou_plain(&det, &proj) < 0.5 && iou == 0.0);
        assert_eq!(rect_overlap(&det, &proj, w), 1.0);
        // Not at the same border, or far too short for the projection: plain IoU.
        let inner = [300.0, 284.0, 311.0, 366.0];
        let inner_proj = [300.0, 210.0, 314.8, 375.0];
        assert!(
            (rect_overlap(&inner, &inner_proj, w) - rect_iou_plain(&inner, &inner_proj)).abs()
                < 1e-12
        );
        let short = [0.0, 300.0, 11.0, 340.0];
        assert!(rect_overlap(&short, &proj, w) < 0.5);

        let p = AssociationParams::default();
        let mut sliver = inst(vec![], [0.0; 3], 0);
        sliver.bbox = [0.0, 284.0, 11.0, 366.0];
        sliver.centroid = None;
        let object = |id, rect, x| Projected {
            id,
            class_id: 1,
            rect,
            reference: car_box(x),
        };
        let leaving = object(4, proj, 0.0);
        let elsewhere = object(5, [600.0, 180.0, 700.0, 240.0], 20.0);
        let m = associate_by_projection(
            std::slice::from_ref(&sliver),
            &[0],
            &[elsewhere.clone(), leaving.clone()],
            w,
            &p,
        );
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].instance, m[0].object, m[0].votes), (0, 4, 0));
        // Two objects overlapping it alike: ambiguous, left alone.
        let twin = object(6, [0.0, 212.0, 15.0, 374.0], 0.5);
        assert!(
            associate_by_projection(
                std::slice::from_ref(&sliver),
                &[0],
                &[leaving.clone(), twin],
                w,
                &p
            )
            .is_empty()
        );
        // 3D evidence against it (its centroid far from the box): left alone.
        let mut far = sliver.clone();
        far.centroid = Some(Vector3::new(0.0, 0.8, 25.0));
        assert!(
            associate_by_projection(&[far], &[0], std::slice::from_ref(&leaving), w, &p).is_empty()
        );
        // Only the listed instances are considered; classes must agree.
        assert!(
            associate_by_projection(
                std::slice::from_ref(&sliver),
                &[],
                std::slice::from_ref(&leaving),
                w,
                &p
            )
            .is_empty()
        );
        sliver.class_id = 2;
        assert!(associate_by_projection(&[sliver], &[0], &[leaving], w, &p).is_empty());
    }

    /// Plain IoU of two rectangles, written out independently of `rect_overlap`.
    fn rect_iou_plain(a: &[f64; 4], b: &[f64; 4]) -> f64 {
        let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
        let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
        let i = iw * ih;
        let aa = (a[2] - a[0]) * (a[3] - a[1]);
        let ab = (b[2] - b[0]) * (b[3] - b[1]);
        i / (aa + ab - i)
    }
}
