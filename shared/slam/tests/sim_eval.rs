//! End-to-end on rendered sequences (heavy: rendering takes about 0.2 s per frame, so these
//! are ignored by default). Run with
//! `cargo test --release -p nfslam-slam --test sim_eval -- --ignored --nocapture`;
//! sequences are cached in `target/sim-eval` of the workspace.

use std::path::PathBuf;

use nfslam_slam::sim_eval::{RunReport, cached_observations, ensure_sequence, run_tracker};

/// The figures of a run without the trajectory.
fn summary(r: &RunReport) -> String {
    format!(
        "loop closing {}: lost {} keyframes {} points {} loops {} ATE {:.4} m over {:.1} m ({:.4} %) t_rel {:?} % tracking median {:.2} ms keyframe frames {} median {:.1} ms p90 {:.1} ms",
        r.loop_closing,
        r.lost_frames,
        r.keyframes,
        r.map_points,
        r.loops_closed,
        r.ate_rmse_m,
        r.path_length_m,
        r.ate_percent_of_path,
        r.t_rel_percent,
        r.tracking_median_ms,
        r.keyframe_frames,
        r.keyframe_median_ms,
        r.keyframe_p90_ms
    )
}

fn cache() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../target/sim-eval"
    ))
}

#[test]
#[ignore]
fn kitti_like_500_frames_meets_the_targets() {
    let dir = ensure_sequence("kitti-like", Some(500), 1, &cache(), |_, _| {}).unwrap();
    let (seq, obs) = cached_observations(&dir, |_, _| {}).unwrap();
    let gt = nfslam_kitti::read_poses(&dir.join("poses.txt")).unwrap();
    let r = run_tracker(seq.camera, &obs, &gt, true, |_, _| {}).unwrap();
    eprintln!("kitti-like 500 {}", summary(&r));
    assert_eq!(r.lost_frames, 0);
    assert!(r.t_rel_percent.unwrap() <= 1.0);
    assert!(r.ate_percent_of_path < 0.5);
}

#[test]
#[ignore]
fn loop_preset_is_closed_and_lowers_the_ate_2x() {
    let dir = ensure_sequence("loop", None, 1, &cache(), |_, _| {}).unwrap();
    let (seq, obs) = cached_observations(&dir, |_, _| {}).unwrap();
    let gt = nfslam_kitti::read_poses(&dir.join("poses.txt")).unwrap();
    let with = run_tracker(seq.camera, &obs, &gt, true, |_, _| {}).unwrap();
    let again = run_tracker(seq.camera, &obs, &gt, true, |_, _| {}).unwrap();
    let without = run_tracker(seq.camera, &obs, &gt, false, |_, _| {}).unwrap();
    eprintln!(
        "loop with {}\nloop without {}",
        summary(&with),
        summary(&without)
    );
    assert_eq!(with.estimate, again.estimate, "two runs differ");
    assert!(with.loops_closed >= 1);
    assert_eq!(with.lost_frames, 0);
    assert!(with.ate_rmse_m * 2.0 <= without.ate_rmse_m);
}

#[test]
#[ignore]
fn small_preset_as_in_ci() {
    let dir = ensure_sequence("small", None, 1, &cache(), |_, _| {}).unwrap();
    let (seq, obs) = cached_observations(&dir, |_, _| {}).unwrap();
    let gt = nfslam_kitti::read_poses(&dir.join("poses.txt")).unwrap();
    let r = run_tracker(seq.camera, &obs, &gt, true, |_, _| {}).unwrap();
    eprintln!("small {}", summary(&r));
    assert_eq!(r.lost_frames, 0);
    assert!(r.ate_percent_of_path < 0.5);
}
