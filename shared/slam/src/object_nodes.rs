//! Object pose nodes of the joint graph (paper III-D) and their camera-object measurements,
//! kept in the [`Map`](crate::map::Map) beside keyframes and points.
//!
//! An object node is the rigid part `T_wo` (object -> world) of an object's `T_world_object`;
//! its scale belongs to the shape fit and stays out of the graph. A measurement is the relative
//! pose `T_co` of the object seen from one keyframe, with its 6x6 information in the tangent of
//! [`CameraObjectFactor`]. The object library (`shared/objects`) writes nodes and measurements
//! when it applies a shape fit; local BA includes every node measured from a local keyframe
//! ([`add_object_factors`]; their other measuring keyframes join as fixed poses), global BA
//! every node, and loop closing moves each node with its anchor keyframe.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::Matrix6;
use nfslam_geometry::Se3;

use crate::graph::Robust;
use crate::graph::object::CameraObjectFactor;
use crate::graph::solver::Graph;
use crate::map::{KfId, Map};

/// Object id (assigned by the object library).
pub type ObjectId = u64;

/// chi2 of a 6-d residual at 95 % (the camera-object factor's robust threshold and gate).
pub const CHI2_6D_95: f64 = 12.592;

/// One camera-object measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectMeasurement {
    /// Measured `T_co` (object -> camera).
    pub t_co: Se3,
    /// Information of `Log(T_co^-1 T_cw T_wo)`, `[omega; upsilon]`.
    pub information: Matrix6<f64>,
}

/// An object pose node.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectNode {
    /// Rigid pose `T_wo` (object -> world).
    pub t_wo: Se3,
    /// Scale of `T_world_object` (metres per normalised unit), not optimised by the graph.
    pub scale: f64,
    /// Keyframe the node moves with when loop closing corrects the map.
    pub anchor: KfId,
    /// Measurements by keyframe.
    pub measurements: BTreeMap<KfId, ObjectMeasurement>,
    /// Write counter, set by [`Map::set_object`] (each write gets a new, larger value; pose
    /// moves by BA or loop closing keep it): tells a node rewritten since a snapshot of the map
    /// from one only moved there ([`Map::replace_with`]).
    pub revision: u64,
}

/// The object part of a BA problem.
#[derive(Clone, Debug, Default)]
pub struct ObjectBlock {
    /// Object of each object variable.
    pub object_ids: Vec<ObjectId>,
    /// Pose index of each object variable in the graph.
    pub vars: Vec<usize>,
    /// Index of the first camera-object factor (factors from here on are the block's).
    pub first_factor: usize,
}

/// Adds to `graph` every object node measured from a keyframe of `local` (with nodes and
/// measurements from `map.objects`): each measuring keyframe that is not yet a pose of the
/// graph joins as a fixed pose (appended to `pose_ids`), then one free pose per object and one
/// [`CameraObjectFactor`] per measurement (Huber at the 95 % chi2 of 6 dof). Call after the
/// point factors: factor indices from `first_factor` on are the block's.
pub fn add_object_factors(
    map: &Map,
    local: &BTreeSet<KfId>,
    graph: &mut Graph,
    pose_ids: &mut Vec<KfId>,
) -> ObjectBlock {
    let mut block = ObjectBlock {
        first_factor: graph.factors.len(),
        ..Default::default()
    };
    let included: Vec<ObjectId> = map
        .objects
        .iter()
        .filter(|(_, n)| {
            n.measurements
                .keys()
                .any(|k| local.contains(k) && map.keyframes.contains_key(k))
        })
        .map(|(&id, _)| id)
        .collect();
    if included.is_empty() {
        return block;
    }
    let mut index: BTreeMap<KfId, usize> =
        pose_ids.iter().enumerate().map(|(i, &k)| (k, i)).collect();
    for id in &included {
        for kf in map.objects[id].measurements.keys() {
            if let Some(k) = map.keyframes.get(kf)
                && !index.contains_key(kf)
            {
                index.insert(*kf, graph.values.poses.len());
                pose_ids.push(*kf);
                graph.values.poses.push(k.t_cw);
                graph.fixed_poses.push(true);
            }
        }
    }
    for id in &included {
        let node = &map.objects[id];
        let var = graph.values.poses.len();
        graph.values.poses.push(node.t_wo);
        graph.fixed_poses.push(false);
        block.object_ids.push(*id);
        block.vars.push(var);
        for (kf, m) in &node.measurements {
            let Some(&cam) = index.get(kf) else { continue };
            if let Some(f) = CameraObjectFactor::new(
                cam,
                var,
                &m.t_co,
                &m.information,
                Robust::Huber(CHI2_6D_95.sqrt()),
            ) {
                graph.add_factor(Box::new(f));
            }
        }
    }
    block
}

/// Writes the optimised object poses of a block back into the map.
pub fn apply_object_block(map: &mut Map, graph: &Graph, block: &ObjectBlock) {
    for (id, &var) in block.object_ids.iter().zip(&block.vars) {
        map.set_object_pose(*id, graph.values.poses[var]);
    }
}

impl Map {
    /// The object nodes after replacing this map by `other`, a snapshot of it that local
    /// mapping or loop closing changed concurrently (they only move nodes, drop measurements
    /// of culled keyframes and move anchors), keeping what this map's owner wrote meanwhile:
    /// a node rewritten here since the snapshot (another revision) or added here stays as
    /// written relative to its anchor keyframe (moved with it), with its measurements of keyframes `other` culled dropped and its anchor
    /// moved to the surviving ancestor; a node removed here stays removed; every other node
    /// is `other`'s. Used by [`Map::replace_with`], so fits applied while local mapping ran
    /// are not lost.
    pub(crate) fn merged_object_nodes(&self, other: &Map) -> BTreeMap<ObjectId, ObjectNode> {
        self.objects
            .iter()
            .map(|(id, mine)| {
                if let Some(theirs) = other.objects.get(id)
                    && theirs.revision == mine.revision
                {
                    return (*id, theirs.clone());
                }
                let mut n = mine.clone();
                // Written against this map's keyframe poses: follow the anchor's move.
                if let (Some(before), Some(after)) = (
                    self.keyframes.get(&n.anchor),
                    other.keyframes.get(&n.anchor),
                ) && before.t_cw != after.t_cw
                {
                    n.t_wo = nfslam_geometry::lie::renormalize(
                        &(after.t_cw.inverse() * before.t_cw * n.t_wo),
                    );
                }
                n.measurements
                    .retain(|k, _| other.keyframes.contains_key(k));
                if !other.keyframes.contains_key(&n.anchor) {
                    n.anchor = other
                        .surviving_keyframe(n.anchor)
                        .or_else(|| n.measurements.keys().next().copied())
                        .unwrap_or(n.anchor);
                }
                (*id, n)
            })
            .collect()
    }
}

/// Moves every node anchored at a keyframe of `corrections` by that keyframe's correction:
/// `corrections[kf] = (T_cw before, T_cw after)`, so `T_wo <- T_cw_after^-1 T_cw_before T_wo`
/// (the node keeps its pose relative to the anchor, as points keep theirs).
pub fn move_with_anchors(map: &mut Map, corrections: &BTreeMap<KfId, (Se3, Se3)>) {
    let moved: Vec<(ObjectId, Se3)> = map
        .objects
        .iter()
        .filter_map(|(&id, n)| {
            let (before, after) = corrections.get(&n.anchor)?;
            Some((id, after.inverse() * before * n.t_wo))
        })
        .collect();
    for (id, t) in moved {
        map.set_object_pose(id, nfslam_geometry::lie::renormalize(&t));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ba::bundle_adjust;
    use crate::synthetic::{ObservationNoise, observe, street_world};
    use crate::tracker::LocalProblem;
    use crate::{Tracker, TrackerParams};
    use nalgebra::Vector6;
    use nfslam_geometry::StereoCamera;
    use nfslam_geometry::lie::{se3_exp, se3_log};

    /// A tracker after a straight 1 m-per-frame drive through the synthetic street.
    fn tracked(n: usize) -> Tracker {
        let cam = StereoCamera::kitti_00();
        let gt: Vec<Se3> = (0..n)
            .map(|i| Se3::translation(0.0, 0.0, i as f64))
            .collect();
        let world = street_world(&gt, 80, 3);
        let mut t = Tracker::new(TrackerParams::new(cam));
        for (i, p) in gt.iter().enumerate() {
            let obs = observe(&world, &cam, p, i as u64, &ObservationNoise::default(), 2);
            t.track(&obs).unwrap();
        }
        t
    }

    fn node_from(map: &Map, t_wo: Se3, kfs: &[KfId], info: Matrix6<f64>) -> ObjectNode {
        ObjectNode {
            t_wo,
            scale: 2.6,
            anchor: kfs[0],
            measurements: kfs
                .iter()
                .map(|k| {
                    (
                        *k,
                        ObjectMeasurement {
                            t_co: map.keyframes[k].t_cw * t_wo,
                            information: info,
                        },
                    )
                })
                .collect(),
            revision: 0,
        }
    }

    #[test]
    fn local_ba_pulls_an_object_node_onto_its_measurements_without_moving_the_cameras() {
        let mut t = tracked(25);
        let kfs: Vec<KfId> = t.map.keyframes.keys().copied().collect();
        assert!(kfs.len() >= 3);
        let truth = Se3::translation(4.0, 0.8, 18.0);
        // Rotation sigma 0.1 rad, translation sigma 0.5 m: the node starts 1-2 sigma off.
        let info = Matrix6::from_diagonal(&Vector6::new(100.0, 100.0, 100.0, 4.0, 4.0, 4.0));
        let mut node = node_from(&t.map, truth, &kfs[kfs.len() - 3..], info);
        node.t_wo = se3_exp(&Vector6::new(0.0, 0.05, 0.0, 0.5, 0.0, -0.3)) * truth;
        t.map.set_object(7, node);
        let before: Vec<Se3> = kfs.iter().map(|k| t.map.keyframes[k].t_cw).collect();
        let local: Vec<KfId> = kfs[kfs.len() - 2..].to_vec();
        let problem = LocalProblem::build(&t.map, &local, &t.pyramid, &t.params.camera);
        // The object's third measuring keyframe joined as a fixed pose.
        assert_eq!(problem.objects.object_ids, vec![7]);
        assert_eq!(
            problem.graph.factors.len() - problem.objects.first_factor,
            3
        );
        let mut problem = problem;
        let report = bundle_adjust(&mut problem.graph, (5, 10)).unwrap();
        assert!(
            report
                .outliers
                .iter()
                .all(|&f| f < problem.objects.first_factor),
            "a camera-object factor was rejected"
        );
        t.apply_problem(&problem, &report.outliers);
        // The node agrees with its measurements from the (optimised) cameras.
        let n = &t.map.objects[&7];
        for (k, m) in &n.measurements {
            let e = se3_log(&(m.t_co.inverse() * t.map.keyframes[k].t_cw * n.t_wo));
            assert!(e.norm() < 1e-2, "keyframe {k}: residual {e}");
        }
        // Exact measurements: the cameras did not move because of them (only their own BA).
        for (k, b) in kfs.iter().zip(&before) {
            let d = se3_log(&(t.map.keyframes[k].t_cw * b.inverse())).norm();
            assert!(d < 1e-2, "keyframe {k} moved {d}");
        }
        assert!(t.map.take_changes().objects.contains(&7));
        // Global BA (every keyframe local) includes it too.
        let all: Vec<KfId> = t.map.keyframes.keys().copied().collect();
        let g = LocalProblem::build(&t.map, &all, &t.pyramid, &t.params.camera);
        assert_eq!(g.objects.object_ids, vec![7]);
        // A node measured only outside the local window stays out.
        let far = LocalProblem::build(&t.map, &kfs[..1], &t.pyramid, &t.params.camera);
        if !t.map.objects[&7].measurements.contains_key(&kfs[0]) {
            assert!(far.objects.object_ids.is_empty());
        }
    }

    #[test]
    fn erased_keyframes_lose_their_measurements_and_anchors_move_on() {
        let mut t = tracked(25);
        let kfs: Vec<KfId> = t.map.keyframes.keys().copied().collect();
        let pick = [kfs[kfs.len() - 2], kfs[kfs.len() - 1]];
        let node = node_from(
            &t.map,
            Se3::translation(3.0, 0.8, 20.0),
            &pick,
            Matrix6::identity(),
        );
        t.map.set_object(1, node);
        t.map.erase_keyframe(pick[0]);
        let n = &t.map.objects[&1];
        assert_eq!(
            n.measurements.keys().copied().collect::<Vec<_>>(),
            vec![pick[1]]
        );
        assert!(
            t.map.keyframes.contains_key(&n.anchor),
            "anchor {}",
            n.anchor
        );
        assert_ne!(n.anchor, pick[0]);
    }

    #[test]
    fn nodes_keep_their_pose_relative_to_a_corrected_anchor() {
        let mut map = Map::default();
        map.objects.insert(
            3,
            ObjectNode {
                t_wo: Se3::translation(5.0, 1.0, 10.0),
                scale: 2.5,
                anchor: 4,
                measurements: BTreeMap::new(),
                revision: 0,
            },
        );
        map.objects.insert(
            5,
            ObjectNode {
                t_wo: Se3::translation(1.0, 1.0, 1.0),
                scale: 2.5,
                anchor: 9,
                measurements: BTreeMap::new(),
                revision: 0,
            },
        );
        let before = se3_exp(&Vector6::new(0.0, 0.1, 0.0, 0.0, 0.0, -8.0));
        let after = se3_exp(&Vector6::new(0.0, 0.15, 0.0, 0.3, 0.0, -8.5));
        let mut corr = BTreeMap::new();
        corr.insert(4, (before, after));
        move_with_anchors(&mut map, &corr);
        let rel_before = before * Se3::translation(5.0, 1.0, 10.0);
        let rel_after = after * map.objects[&3].t_wo;
        assert!(se3_log(&(rel_after * rel_before.inverse())).norm() < 1e-12);
        assert_eq!(map.objects[&5].t_wo, Se3::translation(1.0, 1.0, 1.0));
        assert_eq!(map.take_changes().objects, vec![3]);
    }

    #[test]
    fn a_concurrent_snapshot_moves_nodes_but_never_undoes_writes_made_meanwhile() {
        let node = |x: f64| ObjectNode {
            t_wo: Se3::translation(x, 1.0, 10.0),
            scale: 2.5,
            anchor: 0,
            measurements: BTreeMap::new(),
            revision: 0,
        };
        let mut map = Map::default();
        for id in 0..4 {
            map.set_object(id, node(id as f64));
        }
        let mut job = map.snapshot();
        // Local mapping moves every node.
        for id in 0..4 {
            job.set_object_pose(id, Se3::translation(id as f64 + 0.5, 1.0, 10.0));
        }
        let _ = map.take_changes();
        // Meanwhile the owner rewrites node 1 (a new fit), removes node 2, adds node 9.
        map.set_object(1, node(7.0));
        map.remove_object(2);
        map.set_object(9, node(9.0));
        map.replace_with(job);
        assert_eq!(map.take_changes().objects, vec![0, 1, 3, 9]);
        let x = |id: ObjectId| map.objects[&id].t_wo.translation.vector.x;
        assert_eq!(x(0), 0.5, "moved by local mapping");
        assert_eq!(x(1), 7.0, "the new fit stays");
        assert!(!map.objects.contains_key(&2), "removed stays removed");
        assert_eq!(x(3), 3.5);
        assert_eq!(x(9), 9.0);
    }
}
