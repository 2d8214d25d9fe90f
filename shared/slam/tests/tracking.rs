//! Tracking a synthetic street along the real KITTI 00 trajectory: never lost, and the
//! KITTI metric / ATE against the known trajectory.

use std::path::Path;

use nfslam_eval::{Trajectory, ate, kitti_odometry};
use nfslam_geometry::{Se3, StereoCamera};
use nfslam_slam::synthetic::{ObservationNoise, observe, street_world};
use nfslam_slam::{Tracker, TrackerParams, TrackingState};

fn kitti00(n: usize) -> Vec<Se3> {
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/realdata/kitti-poses/00.txt"
    );
    let mut v = Trajectory::read(Path::new(p)).unwrap().poses;
    v.truncate(n);
    v
}

fn run(n: usize) -> (Vec<Se3>, Vec<Se3>, usize, usize) {
    let cam = StereoCamera::kitti_00();
    let gt = kitti00(n);
    let world = street_world(&gt, 80, 1);
    let mut tracker = Tracker::new(TrackerParams::new(cam));
    let noise = ObservationNoise::default();
    let mut est = Vec::new();
    let mut lost = 0;
    for (i, pose) in gt.iter().enumerate() {
        let obs = observe(&world, &cam, pose, i as u64, &noise, 2);
        let r = tracker.track(&obs).unwrap();
        match r.pose_wc {
            Some(p) => est.push(p),
            None => {
                lost += 1;
                est.push(*est.last().unwrap_or(&Se3::identity()));
            }
        }
        assert_ne!(r.state, TrackingState::NotInitialized, "frame {i}");
    }
    (est, gt, lost, tracker.map.keyframes.len())
}

#[test]
fn synthetic_street_is_tracked_accurately() {
    let (est, gt, lost, kfs) = run(150);
    assert_eq!(lost, 0, "frames lost");
    let a = ate(&est, &gt, false).unwrap();
    let k = kitti_odometry(&est, &gt).unwrap();
    eprintln!(
        "ATE {:.3} m over {:.1} m ({:.3} %), t_rel {:.3} %, r_rel {:.4} deg/100m, {} keyframes",
        a.rmse,
        a.path_length,
        100.0 * a.rmse / a.path_length,
        k.t_rel_percent,
        k.r_rel_deg_per_100m,
        kfs
    );
    assert!(a.rmse < 0.005 * a.path_length, "ATE {} m", a.rmse);
    assert!(k.t_rel_percent < 1.0, "t_rel {}", k.t_rel_percent);
}

#[test]
fn same_input_gives_identical_output_and_a_consistent_map() {
    let cam = StereoCamera::kitti_00();
    let gt = kitti00(40);
    let world = street_world(&gt, 60, 3);
    let noise = ObservationNoise::default();
    let obs: Vec<_> = gt
        .iter()
        .enumerate()
        .map(|(i, p)| observe(&world, &cam, p, i as u64, &noise, 4))
        .collect();
    let run = || {
        let mut t = Tracker::new(TrackerParams::new(cam));
        let poses: Vec<_> = obs.iter().map(|o| t.track(o).unwrap().pose_wc).collect();
        (poses, t)
    };
    let (a, ta) = run();
    let (b, _) = run();
    assert_eq!(a, b, "two runs differ");
    let map = &ta.map;
    assert!(map.keyframes.len() >= 2);
    // Both directions of every association agree (fusion and culling keep them so), and
    // fusion did merge duplicates (every keypoint of this synthetic street has stereo depth,
    // so all get stereo points and two-view triangulation finds none to add here).
    map.check_consistency().unwrap();
    let st = ta.stats();
    assert!(st.fused_points > 0, "{st:?}");
    let first = *map.keyframes.keys().next().unwrap();
    for (id, kf) in &map.keyframes {
        // Spanning tree: every keyframe but the first has a live parent that lists it.
        if *id != first {
            let p = kf.parent.expect("parent");
            assert!(map.keyframes[&p].children.contains(id), "kf {id}");
        }
        // Covisibility is symmetric and points back-reference their observations.
        for (o, w) in &kf.covisibility {
            assert_eq!(
                map.keyframes[o].covisibility.get(id),
                Some(w),
                "kf {id} - {o}"
            );
        }
        for (i, p) in kf.points.iter().enumerate() {
            if let Some(p) = p {
                assert_eq!(map.points[p].observations.get(id), Some(&i));
            }
        }
    }
}

#[test]
fn bad_input_is_an_error_naming_frame_and_field() {
    let cam = StereoCamera::kitti_00();
    let gt = kitti00(1);
    let world = street_world(&gt, 20, 5);
    let mut obs = observe(&world, &cam, &gt[0], 7, &ObservationNoise::default(), 1);
    obs.keypoints[3].depth = f32::NAN;
    let mut t = Tracker::new(TrackerParams::new(cam));
    let e = t.track(&obs).unwrap_err().to_string();
    assert!(
        e.contains("frame 7") && e.contains("keypoint 3") && e.contains("depth"),
        "{e}"
    );
    obs.keypoints[3].depth = 5.0;
    obs.keypoints[4].octave = 9;
    let e = t.track(&obs).unwrap_err().to_string();
    assert!(e.contains("octave 9"), "{e}");
}

/// A consumer that applies every `take_changes` to its own copy ends with exactly the map's
/// keyframe poses and point positions, and two runs report identical changes.
#[test]
fn map_changes_replicate_the_map_and_are_deterministic() {
    use std::collections::BTreeMap;
    let cam = StereoCamera::kitti_00();
    let gt = kitti00(40);
    let world = street_world(&gt, 60, 3);
    let noise = ObservationNoise::default();
    let obs: Vec<_> = gt
        .iter()
        .enumerate()
        .map(|(i, p)| observe(&world, &cam, p, i as u64, &noise, 4))
        .collect();
    let run = || {
        let mut t = Tracker::new(TrackerParams::new(cam));
        let mut kfs: BTreeMap<u64, Se3> = BTreeMap::new();
        let mut pts: BTreeMap<u64, nalgebra::Vector3<f64>> = BTreeMap::new();
        let mut log = Vec::new();
        for o in &obs {
            t.track(o).unwrap();
            let c = t.take_changes();
            assert!(c.keyframes.windows(2).all(|w| w[0] < w[1]), "sorted");
            assert!(c.points.windows(2).all(|w| w[0] < w[1]), "sorted");
            for k in &c.removed_keyframes {
                kfs.remove(k);
            }
            for p in &c.removed_points {
                pts.remove(p);
            }
            for k in &c.keyframes {
                kfs.insert(*k, t.map.keyframes[k].t_cw);
            }
            for p in &c.points {
                pts.insert(*p, t.map.points[p].pos);
            }
            log.push(c);
        }
        // Nothing happened since the last call.
        let c = t.take_changes();
        assert!(c.keyframes.is_empty() && c.points.is_empty() && c.removed_points.is_empty());
        let live_kfs: BTreeMap<u64, Se3> =
            t.map.keyframes.iter().map(|(k, v)| (*k, v.t_cw)).collect();
        let live_pts: BTreeMap<u64, _> = t.map.points.iter().map(|(k, v)| (*k, v.pos)).collect();
        assert_eq!(kfs, live_kfs, "replicated keyframes");
        assert_eq!(pts, live_pts, "replicated points");
        log
    };
    let a = run();
    let b = run();
    assert!(a.iter().filter(|c| !c.keyframes.is_empty()).count() >= 2);
    assert_eq!(a, b, "two runs report different changes");
}

/// A circle driven 1.5 times through a synthetic street with loop closing on (place
/// recognition and geometric verification run on the revisit): two runs give identical poses
/// and map changes, and the trajectory stays accurate. (The synthetic street makes too few
/// keyframes on the revisit for the 3-keyframe consistency check, so closing itself is checked
/// on the rendered `loop` sequence: `loop_preset_is_closed_and_lowers_the_ate_2x` in
/// `tests/sim_eval.rs`, ignored by default.)
#[test]
fn circle_with_loop_closing_is_deterministic() {
    use nfslam_slam::MapChanges;
    let cam = StereoCamera::kitti_00();
    let r = 25.0;
    let n = (1.5 * std::f64::consts::TAU * r) as usize;
    let gt: Vec<Se3> = (0..n)
        .map(|i| {
            let a = i as f64 / r;
            Se3::from_parts(
                nalgebra::Translation3::new(r * (1.0 - a.cos()), 0.0, r * a.sin()),
                nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::y_axis(), a),
            )
        })
        .collect();
    let world = street_world(&gt, 60, 11);
    let noise = ObservationNoise::default();
    let obs: Vec<_> = gt
        .iter()
        .enumerate()
        .map(|(i, p)| observe(&world, &cam, p, i as u64, &noise, 12))
        .collect();
    let run = || {
        let mut t = Tracker::new(TrackerParams::new(cam));
        let mut changes: Vec<MapChanges> = Vec::new();
        for o in &obs {
            let res = t.track(o).unwrap();
            assert_eq!(res.state, TrackingState::Ok, "frame {}", o.frame_id);
            changes.push(t.take_changes());
        }
        let est: Vec<Se3> = t.trajectory().into_iter().map(|x| x.1).collect();
        (est, changes)
    };
    let (a, ca) = run();
    let (b, cb) = run();
    assert_eq!(a.len(), n);
    assert_eq!(a, b, "poses differ between runs");
    assert_eq!(ca, cb, "map changes differ between runs");
    let e = ate(&a, &gt, false).unwrap();
    assert!(e.rmse < 0.005 * e.path_length, "ATE {} m", e.rmse);
}

/// Kidnapped camera: after 150 tracked frames the camera jumps back to frame 10's place; motion
/// model and reference keyframe fail there, relocalisation (bag-of-words candidates, 3D-3D
/// RANSAC, pose optimisation) recovers the pose.
#[test]
fn kidnapped_camera_is_relocalised() {
    let cam = StereoCamera::kitti_00();
    let gt = kitti00(150);
    let world = street_world(&gt, 80, 1);
    let noise = ObservationNoise::default();
    let mut t = Tracker::new(TrackerParams::new(cam));
    for (i, p) in gt.iter().enumerate() {
        let r = t
            .track(&observe(&world, &cam, p, i as u64, &noise, 2))
            .unwrap();
        assert_eq!(r.state, TrackingState::Ok, "frame {i}");
    }
    assert_eq!(t.stats().relocalisations, 0);
    let back = observe(&world, &cam, &gt[10], 150, &noise, 3);
    let r = t.track(&back).unwrap();
    assert_eq!(r.state, TrackingState::Ok);
    assert_eq!(t.stats().relocalisations, 1);
    // Compare in the tracker's frame: its world is the first camera, as is the ground truth's.
    let est = r.pose_wc.unwrap();
    let d = (est.translation.vector - gt[10].translation.vector).norm();
    assert!(d < 0.3, "relocalised {d} m from the truth");
}

/// Local mapping on its thread: its result is applied at a fixed later frame, so the outputs
/// are the same whether the tracker had to wait for it (frames back to back) or it was long
/// done (frames paced like a camera), and the accuracy stays that of the synchronous schedule
/// (mapping delay 0, local mapping inside the keyframe's frame).
#[test]
fn concurrent_local_mapping_does_not_depend_on_timing() {
    use nfslam_slam::MapChanges;
    let cam = StereoCamera::kitti_00();
    let gt = kitti00(80);
    let world = street_world(&gt, 80, 1);
    let noise = ObservationNoise::default();
    let obs: Vec<_> = gt
        .iter()
        .enumerate()
        .map(|(i, p)| observe(&world, &cam, p, i as u64, &noise, 2))
        .collect();
    let run = |delay: u64, pause: std::time::Duration| {
        let mut params = TrackerParams::new(cam);
        params.mapping_delay = delay;
        let mut t = Tracker::new(params);
        let mut poses = Vec::new();
        let mut changes: Vec<MapChanges> = Vec::new();
        for o in &obs {
            let r = t.track(o).unwrap();
            assert_eq!(r.state, TrackingState::Ok, "frame {}", o.frame_id);
            poses.push(r.pose_wc.unwrap());
            changes.push(t.take_changes());
            std::thread::sleep(pause);
        }
        t.finish().unwrap();
        assert!(!t.mapping_pending());
        t.map.check_consistency().unwrap();
        let traj: Vec<Se3> = t.trajectory().into_iter().map(|x| x.1).collect();
        (poses, changes, traj, t.stats())
    };
    let back_to_back = run(3, std::time::Duration::ZERO);
    let paced = run(3, std::time::Duration::from_millis(40));
    assert_eq!(back_to_back.0, paced.0, "per-frame poses depend on timing");
    assert_eq!(back_to_back.1, paced.1, "map changes depend on timing");
    assert_eq!(back_to_back.2, paced.2, "trajectories depend on timing");
    assert!(back_to_back.3.fused_points > 0, "{:?}", back_to_back.3);
    let sync = run(0, std::time::Duration::ZERO);
    for (name, traj) in [("concurrent", &back_to_back.2), ("synchronous", &sync.2)] {
        let a = ate(traj, &gt, false).unwrap();
        eprintln!("{name}: ATE {:.4} m over {:.1} m", a.rmse, a.path_length);
        assert!(a.rmse < 0.005 * a.path_length, "{name}: ATE {} m", a.rmse);
    }
}

/// `take_mapped_keyframes` reports each keyframe once, in creation order, once its local
/// mapping is in the map: with mapping_delay D = 3 at the call after frame f + 3 (f the
/// keyframe's frame; earlier only for a relocalisation), with D = 0 right after frame f.
#[test]
fn mapped_keyframes_are_reported_once_their_local_mapping_is_in() {
    let cam = StereoCamera::kitti_00();
    let gt = kitti00(60);
    let world = street_world(&gt, 80, 1);
    let noise = ObservationNoise::default();
    for delay in [0u64, 3] {
        let mut params = TrackerParams::new(cam);
        params.mapping_delay = delay;
        let mut t = Tracker::new(params);
        let (mut made, mut mapped) = (Vec::new(), Vec::new());
        for (i, pose) in gt.iter().enumerate() {
            let r = t
                .track(&observe(&world, &cam, pose, i as u64, &noise, 2))
                .unwrap();
            if let Some(kf) = r.keyframe {
                made.push((kf, i as u64));
            }
            for kf in t.take_mapped_keyframes() {
                let f = made.iter().find(|m| m.0 == kf).expect("a made keyframe").1;
                let expected = if kf == made[0].0 { f } else { f + delay };
                assert_eq!(
                    i as u64, expected,
                    "delay {delay}: keyframe {kf} of frame {f}"
                );
                assert!(!t.mapping_pending() || delay > 0);
                mapped.push(kf);
            }
        }
        t.finish().unwrap();
        mapped.extend(t.take_mapped_keyframes());
        assert!(made.len() >= 4, "keyframes made: {}", made.len());
        assert_eq!(
            mapped,
            made.iter().map(|m| m.0).collect::<Vec<_>>(),
            "delay {delay}: every keyframe once, in order"
        );
        assert!(t.take_mapped_keyframes().is_empty());
    }
}
