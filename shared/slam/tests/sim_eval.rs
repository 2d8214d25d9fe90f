//! End-to-end on rendered sequences (heavy: rendering takes about 0.2 s per frame, so these
//! are ignored by default). Run with
//! `cargo test --release -p nfslam-slam --test sim_eval -- --ignored --nocapture`;
//! sequences are cached in `target/sim-eval` of the workspace.

use std::path::PathBuf;

use nfslam_slam::sim_eval::{
    RunReport, cached_observations, ensure_sequence, run_tracker, run_tracker_delayed,
};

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
fn loop_preset_is_closed_and_lowers_the_ate() {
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
    // The odometry drifts little here (0.16 m over 349 m): closing must lower the error, and
    // keep it far below the 0.5 % of the KITTI targets (the earlier 2x ratio was a means).
    assert!(with.ate_rmse_m < without.ate_rmse_m);
    assert!(with.ate_percent_of_path < 0.05);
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

/// The motorway repeats (guard-rail posts every 4 m, dashes every 18 m, tree lines): places
/// 280 m apart pass the appearance and geometric checks, and only the plausibility gate on the
/// correction keeps such a false loop out (with synchronous mapping, where every frame becomes
/// a keyframe, one was accepted and ruined the run: ATE 28.6 % of the path). Both the default
/// mapping delay and synchronous mapping.
#[test]
#[ignore]
fn highway_closes_no_false_loop() {
    let dir = ensure_sequence("highway", None, 1, &cache(), |_, _| {}).unwrap();
    let (seq, obs) = cached_observations(&dir, |_, _| {}).unwrap();
    let gt = nfslam_kitti::read_poses(&dir.join("poses.txt")).unwrap();
    for delay in [None, Some(0)] {
        let r = run_tracker_delayed(seq.camera, &obs, &gt, true, delay, |_, _| {}).unwrap();
        eprintln!(
            "highway mapping delay {} {} length {:+.3} % rejected loops {}",
            r.mapping_delay,
            summary(&r),
            r.length_error_percent,
            r.stats.loops_rejected
        );
        assert_eq!(r.loops_closed, 0, "a loop closed on a straight motorway");
        assert_eq!(r.lost_frames, 0);
        assert!(r.ate_percent_of_path < 0.5);
    }
}

/// The front-end's stereo disparities against the rendered truth: the signed bias (median of
/// the matches within 1 px) is at most 0.05 px in every bin with enough matches, on the highway
/// and the street (30 frames each, every 10th: fewer frames leave the bias of the near bins to
/// a few surfaces; with 10 frames it read +0.06 / +0.09 px, with 30 +0.04 / +0.04). Over 30 px
/// (closer than 13 m: mostly the road right in front of the car, slanted so steeply that the
/// disparity changes by several pixels across an 11-row window) the unweighted window's errors
/// were bimodal at about +-0.7 px per octave and the bin read -0.066 px; the triangular row
/// weights of the SAD brought it to -0.040 px. The spread (1.4826 MAD) is at most 0.4 px below
/// 30 px and 0.6 px above (it was 0.50-0.56 px below 30 px on the highway with ORB-SLAM2's
/// centre-pixel SAD, whose noise on far points shortened the highway trajectory).
#[test]
#[ignore]
fn disparity_bias_is_at_most_005_px_in_every_bin() {
    for preset in ["highway", "kitti-like"] {
        let r =
            nfslam_slam::sim_eval::disparity::measure_preset(preset, 1, 30, 10, |_, _| {}).unwrap();
        for b in &r.bins {
            eprintln!(
                "{preset} {}-{} px: {} inliers, bias median {:+.4} mean {:+.4} px, MAD {:.3}",
                b.from_px, b.to_px, b.inliers, b.bias_median_px, b.bias_mean_px, b.mad_px
            );
        }
        let mut measured = 0;
        for b in r.bins.iter().filter(|b| b.inliers >= 100) {
            measured += 1;
            assert!(
                b.bias_median_px.abs() <= 0.05,
                "{preset}: bias {:+.4} px in the {}-{} px bin",
                b.bias_median_px,
                b.from_px,
                b.to_px
            );
            let spread = if b.from_px >= 30.0 { 0.6 } else { 0.4 };
            assert!(
                b.mad_px <= spread,
                "{preset}: spread {:.3} px in the {}-{} px bin",
                b.mad_px,
                b.from_px,
                b.to_px
            );
        }
        // The street has no 1-3 px matches to speak of; the motorway has all four bins.
        assert!(
            measured >= 3,
            "{preset}: only {measured} bins with 100 matches"
        );
    }
}
