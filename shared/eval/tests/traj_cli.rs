//! `nfslam eval traj` end to end on files: the indexed KITTI format against the 12-column one,
//! Sim3 alignment of the relative metrics, a recording as the estimate, the plot.

use std::path::{Path, PathBuf};

use nalgebra::{Translation3, UnitQuaternion};
use nfslam_eval::cli::{Align, Args, Report, evaluate};
use nfslam_eval::{Trajectory, TrajectoryFormat, ate, kitti_odometry};
use nfslam_geometry::Se3;
use nfslam_msgs::markers::{CameraPoseTopic, KeyframeUpdateTopic, MapUpdateTopic};
use nfslam_msgs::{
    CameraPose, CameraPoseArgs, Header, HeaderArgs, KeyframePose, KeyframeUpdate,
    KeyframeUpdateArgs, MapUpdate, MapUpdateArgs, Topic, TrackingState, flatbuffers, pose_from_se3,
};
use nfslam_record::{RecordingWriter, RunInfo};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn tmp(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("eval-traj-cli");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// KITTI 07's first 700 ground-truth poses (about 480 m: KITTI segments up to 400 m).
fn ground_truth() -> Vec<Se3> {
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/realdata/kitti-poses/07.txt"
    );
    Trajectory::read(Path::new(p)).unwrap().poses[..700].to_vec()
}

/// An estimate that drifts: scale 1.03, a slow yaw drift and noise, in another world frame.
fn drifting(gt: &[Se3], scale: f64) -> Vec<Se3> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let world = Se3::from_parts(
        Translation3::new(3.0, -1.0, 2.0),
        UnitQuaternion::from_euler_angles(0.1, 0.4, -0.2),
    );
    let mut out = Vec::new();
    let mut acc = Se3::identity();
    for (i, w) in gt.windows(2).enumerate() {
        if i == 0 {
            out.push(world * gt[0]);
        }
        let mut d = w[0].inverse() * w[1];
        d.translation.vector *= scale;
        let yaw = UnitQuaternion::from_euler_angles(0.0, 2e-4 + 1e-4 * rng.random::<f64>(), 0.0);
        d.rotation = yaw * d.rotation;
        acc *= d;
        out.push(world * gt[0] * acc);
    }
    out
}

fn args(est: &Path, gt: Option<&Path>, align: Align) -> Args {
    Args {
        est: est.to_path_buf(),
        gt: gt.map(Path::to_path_buf),
        align,
        plot: None,
        json: false,
        rpe_delta: 1,
        max_dt: 0.02,
    }
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-9 * a.abs().max(1.0),
        "{what}: {a} vs {b}"
    );
}

fn same_figures(a: &Report, b: &Report) {
    assert_eq!(a.pairs, b.pairs);
    close(a.ate_se3.rmse, b.ate_se3.rmse, "ATE SE3");
    close(a.ate_sim3.rmse, b.ate_sim3.rmse, "ATE Sim3");
    close(a.ate_sim3.scale, b.ate_sim3.scale, "Sim3 scale");
    close(a.rpe.trans_rmse, b.rpe.trans_rmse, "RPE trans");
    close(a.rpe.rot_rmse_deg, b.rpe.rot_rmse_deg, "RPE rot");
    close(a.length_error_percent, b.length_error_percent, "length");
    let (ka, kb) = (a.kitti.as_ref().unwrap(), b.kitti.as_ref().unwrap());
    close(ka.t_rel_percent, kb.t_rel_percent, "t_rel");
    close(ka.r_rel_deg_per_100m, kb.r_rel_deg_per_100m, "r_rel");
    assert_eq!(ka.count, kb.count);
}

#[test]
fn indexed_file_gives_the_figures_of_the_12_column_file() {
    let gt = ground_truth();
    let est = drifting(&gt, 1.03);
    let gt_path = tmp("gt.txt");
    Trajectory::from_poses(gt.clone())
        .write(&gt_path, TrajectoryFormat::Kitti)
        .unwrap();
    let plain = tmp("est12.txt");
    Trajectory::from_poses(est.clone())
        .write(&plain, TrajectoryFormat::Kitti)
        .unwrap();
    // The same poses with their frame index, shuffled, plus frames the ground truth lacks.
    let mut order: Vec<usize> = (0..est.len()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for i in (1..order.len()).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let mut frames: Vec<u64> = order.iter().map(|&i| i as u64).collect();
    let mut poses: Vec<Se3> = order.iter().map(|&i| est[i]).collect();
    for k in 0..5 {
        frames.push(5000 + k);
        poses.push(Se3::translation(1e3, 0.0, 0.0));
    }
    let indexed = tmp("est13.txt");
    let t = Trajectory {
        stamps: None,
        frames: Some(frames),
        poses,
    };
    t.write(&indexed, TrajectoryFormat::KittiIndexed).unwrap();
    let line = std::fs::read_to_string(&indexed).unwrap();
    assert_eq!(line.lines().next().unwrap().split_whitespace().count(), 13);

    let a = evaluate(&args(&plain, Some(&gt_path), Align::Se3)).unwrap();
    let b = evaluate(&args(&indexed, Some(&gt_path), Align::Se3)).unwrap();
    assert_eq!(b.est_format, TrajectoryFormat::KittiIndexed);
    assert_eq!((b.unmatched_est, b.unmatched_gt), (5, 0));
    same_figures(&a, &b);
    // The drift is visible: 3 % too long.
    assert!(
        (a.length_error_percent - 3.0).abs() < 0.3,
        "{}",
        a.length_error_percent
    );

    // A subset of frames (every third missing) is evaluated on the frames both have, in
    // frame order: the same as the library on the explicitly paired poses.
    let keep: Vec<usize> = (0..est.len()).filter(|i| i % 3 != 1).collect();
    let sub = tmp("est13-sub.txt");
    Trajectory {
        stamps: None,
        frames: Some(keep.iter().rev().map(|&i| i as u64).collect()),
        poses: keep.iter().rev().map(|&i| est[i]).collect(),
    }
    .write(&sub, TrajectoryFormat::KittiIndexed)
    .unwrap();
    let c = evaluate(&args(&sub, Some(&gt_path), Align::Se3)).unwrap();
    assert_eq!(
        (c.pairs, c.unmatched_gt),
        (keep.len(), est.len() - keep.len())
    );
    let read = |p: &Path| Trajectory::read(p).unwrap();
    let (est_all, gt_all) = (read(&plain).poses, read(&gt_path).poses);
    let e: Vec<Se3> = keep.iter().map(|&i| est_all[i]).collect();
    let g: Vec<Se3> = keep.iter().map(|&i| gt_all[i]).collect();
    close(
        c.ate_se3.rmse,
        ate(&e, &g, false).unwrap().rmse,
        "subset ATE",
    );
    close(
        c.kitti.unwrap().t_rel_percent,
        kitti_odometry(&e, &g).unwrap().t_rel_percent,
        "subset t_rel",
    );
}

#[test]
fn sim3_alignment_removes_a_pure_scale_error() {
    let gt = ground_truth();
    // Rigidly moved and scaled by 0.8: a scale-free estimate (monocular).
    let world = Se3::from_parts(
        Translation3::new(-5.0, 0.3, 9.0),
        UnitQuaternion::from_euler_angles(0.0, 1.0, 0.0),
    );
    let est: Vec<Se3> = gt
        .iter()
        .map(|p| {
            let mut q = world * *p;
            q.translation.vector =
                world.rotation * (0.8 * p.translation.vector) + world.translation.vector;
            q
        })
        .collect();
    let gt_path = tmp("gt-sim3.txt");
    let est_path = tmp("est-sim3.txt");
    Trajectory::from_poses(gt)
        .write(&gt_path, TrajectoryFormat::Kitti)
        .unwrap();
    Trajectory::from_poses(est)
        .write(&est_path, TrajectoryFormat::Kitti)
        .unwrap();
    let se3 = evaluate(&args(&est_path, Some(&gt_path), Align::Se3)).unwrap();
    let sim3 = evaluate(&args(&est_path, Some(&gt_path), Align::Sim3)).unwrap();
    // 20 % of each segment's chord (shorter than its length on curves).
    let t = se3.kitti.unwrap().t_rel_percent;
    assert!(t > 10.0 && t <= 20.0 + 1e-9, "{t}");
    assert!(sim3.kitti.unwrap().t_rel_percent < 1e-4);
    close(sim3.ate_sim3.scale, 1.25, "scale");
    assert!(sim3.length_error_percent.abs() < 1e-6);
    assert!((se3.length_error_percent + 20.0).abs() < 1e-6);
}

fn header<'a>(
    fbb: &mut flatbuffers::FlatBufferBuilder<'a>,
    seq: u64,
    frame_id: u64,
) -> flatbuffers::WIPOffset<Header<'a>> {
    let producer = fbb.create_string("mapper");
    Header::create(
        fbb,
        &HeaderArgs {
            frame_id,
            stamp_ns: frame_id * 100_000_000,
            seq,
            producer: Some(producer),
            inputs: None,
        },
    )
}

/// The shift a map update at frame 14 applies to keyframe 0 (as a loop correction would).
fn shift() -> Se3 {
    Se3::translation(0.0, 1.0, 0.5)
}

/// A mapper run: keyframes at frames 0, 4, 8, 12 (ids 0-3); at frame 9 a map update moves
/// keyframes 0-2 to their ground-truth poses (as local BA would), at frame 13 keyframe 1 is
/// culled, at frame 14 keyframe 0 moves by [`shift`]. Published poses are the ground truth
/// plus an offset growing with the frame; frame 2 is lost.
fn mapper_recording(path: &Path, gt: &[Se3]) -> Vec<Se3> {
    let mut w = RecordingWriter::create(
        path,
        &RunInfo {
            source: "test".into(),
            config: String::new(),
        },
    )
    .unwrap();
    let drift = |f: usize| Se3::translation(0.05 * f as f64, 0.0, 0.0);
    let mut published = Vec::new();
    let (mut seq_kf, mut seq_map, mut seq_pose) = (0, 0, 0);
    let mut kf_frames = Vec::new();
    for (f, g) in gt.iter().enumerate() {
        let est = drift(f) * g;
        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        if f % 4 == 0 {
            kf_frames.push(f);
            let h = header(&mut fbb, seq_kf, f as u64);
            let pose = pose_from_se3(&est);
            let root = KeyframeUpdate::create(
                &mut fbb,
                &KeyframeUpdateArgs {
                    header: Some(h),
                    keyframe_id: (f / 4) as u64,
                    keyframe_frame_id: f as u64,
                    pose: Some(&pose),
                    ..Default::default()
                },
            );
            fbb.finish(root, None);
            w.write(KeyframeUpdateTopic::INFO, fbb.finished_data())
                .unwrap();
            seq_kf += 1;
            fbb = flatbuffers::FlatBufferBuilder::new();
        }
        if f == 9 || f == 13 || f == 14 {
            let h = header(&mut fbb, seq_map, f as u64);
            let kfs: Vec<KeyframePose> = match f {
                9 => kf_frames
                    .iter()
                    .map(|&k| KeyframePose::new((k / 4) as u64, k as u64, &pose_from_se3(&gt[k])))
                    .collect(),
                14 => vec![KeyframePose::new(0, 0, &pose_from_se3(&(shift() * gt[0])))],
                _ => Vec::new(),
            };
            let kfs = fbb.create_vector(&kfs);
            let removed = fbb.create_vector(&if f == 13 { vec![1u64] } else { vec![] });
            let root = MapUpdate::create(
                &mut fbb,
                &MapUpdateArgs {
                    header: Some(h),
                    keyframes: Some(kfs),
                    removed_keyframes: Some(removed),
                    ..Default::default()
                },
            );
            fbb.finish(root, None);
            w.write(MapUpdateTopic::INFO, fbb.finished_data()).unwrap();
            seq_map += 1;
            fbb = flatbuffers::FlatBufferBuilder::new();
        }
        let h = header(&mut fbb, seq_pose, f as u64);
        let tracked = f != 2;
        let pose = pose_from_se3(&est);
        let root = CameraPose::create(
            &mut fbb,
            &CameraPoseArgs {
                header: Some(h),
                pose: tracked.then_some(&pose),
                state: if tracked {
                    TrackingState::Ok
                } else {
                    TrackingState::Lost
                },
                is_keyframe: f % 4 == 0,
                tracked_points: 100,
            },
        );
        fbb.finish(root, None);
        w.write(CameraPoseTopic::INFO, fbb.finished_data()).unwrap();
        seq_pose += 1;
        published.push(est);
    }
    w.finish().unwrap();
    published
}

#[test]
fn a_recording_is_read_with_its_final_trajectory() {
    let gt: Vec<Se3> = ground_truth()[..16].to_vec();
    let rec = tmp("run.mcap");
    let published = mapper_recording(&rec, &gt);
    let t = Trajectory::read(&rec).unwrap();
    // Frame 2 was lost: 15 poses, with frame ids and stamps.
    assert_eq!(t.len(), 15);
    assert_eq!(t.frames.as_ref().unwrap()[2], 3);
    assert_eq!(t.stamps.as_ref().unwrap()[2], 0.3);
    // Frames 0-8 were tracked before the update of frame 9 moved their keyframes to the
    // ground truth: frame f sits at gt_k * published_k^-1 published_f for its keyframe k.
    // Frames 0-3 follow keyframe 0's shift at frame 14; so do frames 4-7, whose keyframe 1
    // was culled at frame 13 and handed them to keyframe 0. Frames 9-15 were tracked against
    // the moved keyframes and keep what was published.
    for (i, &f) in t.frames.as_ref().unwrap().iter().enumerate() {
        let f = f as usize;
        let k = f / 4 * 4;
        let rel = published[k].inverse() * published[f];
        let want = match f {
            0..=7 => shift() * gt[k] * rel,
            8 => gt[8],
            _ => published[f],
        };
        let got = t.poses[i];
        assert!(
            (got.translation.vector - want.translation.vector).norm() < 1e-9,
            "frame {f}: {:?} vs {:?}",
            got.translation.vector,
            want.translation.vector
        );
    }
    let gt_path = tmp("gt16.txt");
    Trajectory::from_poses(gt.clone())
        .write(&gt_path, TrajectoryFormat::Kitti)
        .unwrap();
    let mut a = args(&rec, Some(&gt_path), Align::Se3);
    a.plot = Some(tmp("run.png"));
    let r = evaluate(&a).unwrap();
    assert_eq!(r.est_format, TrajectoryFormat::Recording);
    assert_eq!((r.pairs, r.unmatched_gt), (15, 1));
    assert!(r.plot.unwrap().is_file());
    // Without a ground truth, a recording of an unknown source says what to give.
    let e = evaluate(&args(&rec, None, Align::Se3)).unwrap_err();
    assert!(e.to_string().contains("give it"), "{e}");
}
