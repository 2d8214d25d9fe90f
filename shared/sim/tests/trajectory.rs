//! Procedural and KITTI-pose drives.

use nfslam_sim::trajectory::*;

const POSES_07: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/realdata/kitti-poses/07.txt"
);

#[test]
fn street_drive_has_road_speeds_and_level_camera() {
    let t = procedural(3, 300, DriveKind::Street);
    assert_eq!(t.poses.len(), 300);
    assert!(t.poses[0].translation.vector.norm() < 1e-9);
    assert!(t.poses[0].rotation.angle() < 1e-9);
    let mut turned: f64 = 0.0;
    for w in t.poses.windows(2) {
        let step = (w[1].translation.vector - w[0].translation.vector).norm();
        assert!((0.29..=1.51).contains(&step), "step {step} m per 0.1 s");
        // Level: the camera's y axis stays the world's down axis, height stays 1.65 m.
        let down = w[1].rotation * nalgebra::Vector3::y();
        assert!((down.y - 1.0).abs() < 1e-9);
        assert!(w[1].translation.vector.y.abs() < 1e-9);
        turned = turned.max((w[1].rotation.inverse() * w[0].rotation).angle());
    }
    assert!(turned > 0.005, "the drive never turns");
    // The camera is LANE_OFFSET right of the centreline, CAMERA_HEIGHT above it.
    for (p, s) in t.poses.iter().zip(&t.s).step_by(37) {
        let (g, _) = t.path.at(*s, LANE_OFFSET);
        let c = p.translation.vector;
        assert!((c.x - g[0]).abs() < 1e-6 && (c.z - g[2]).abs() < 1e-6);
        assert!((g[1] - c.y - CAMERA_HEIGHT).abs() < 1e-9);
    }
}

#[test]
fn loop_drive_comes_back_to_its_start() {
    let t = procedural(1, 400, DriveKind::Loop);
    let start = t.poses[0].translation.vector;
    let (i, d) = t.poses[200..]
        .iter()
        .enumerate()
        .map(|(i, p)| (i + 200, (p.translation.vector - start).norm()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    assert!(d < 0.5, "closest return {d} m at frame {i}");
    // Heading at the return matches the start (same direction of travel).
    let r = t.poses[0].rotation.inverse() * t.poses[i].rotation;
    assert!(r.angle() < 0.05, "heading differs by {}", r.angle());
}

#[test]
fn kitti_poses_drive_follows_the_real_path() {
    let poses = nfslam_kitti::read_poses(std::path::Path::new(POSES_07)).unwrap();
    let t = from_poses(poses[..400].to_vec());
    for p in t.poses.iter().step_by(25) {
        let c = p.translation.vector;
        let d = t
            .path
            .points
            .iter()
            .map(|g| (g[0] - c.x).hypot(g[2] - c.z))
            .fold(f64::INFINITY, f64::min);
        assert!(
            (d - LANE_OFFSET).abs() < 0.3,
            "camera {d} m from the centreline"
        );
    }
    // Samples are PATH_STEP apart.
    for w in t.path.points.windows(2) {
        let d = (w[1][0] - w[0][0]).hypot(w[1][2] - w[0][2]);
        assert!((d - PATH_STEP).abs() < 0.05, "{d}");
    }
}
