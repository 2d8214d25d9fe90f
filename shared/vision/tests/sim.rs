//! Densification gain on the synthetic world (paper, section III-C): keypoints, stereo matches
//! and accurately triangulated points on the cars, with and without ROI densification, with
//! the cars' ground-truth instance masks as detections and the true depth as reference.

use nfslam_geometry::StereoCamera;
use nfslam_sim::render::{RenderConfig, render_stereo};
use nfslam_sim::trajectory::{DriveKind, procedural};
use nfslam_sim::world::{WorldConfig, build};
use nfslam_vision::FrontendConfig;
use nfslam_vision::bench::{MaskCounts, MaskedFrame, sequence_densification_gain};
use nfslam_vision::detection::detections_from_instance_map;

#[test]
fn densification_at_least_doubles_points_on_synthetic_cars() {
    let cam = StereoCamera::kitti_00();
    let traj = procedural(3, 30, DriveKind::Street);
    let world = build(
        &traj.path,
        &WorldConfig {
            seed: 3,
            car_resolution: 32,
            ..WorldConfig::default()
        },
    );
    let rcfg = RenderConfig {
        noise: 1.5,
        seed: 3,
        ..RenderConfig::default()
    };
    let frames = [5usize, 15, 25].map(|f| {
        let (l, r) = render_stereo(&world, &cam, &traj.poses[f], &rcfg, f as u64);
        let ids = l.mots().data;
        let detections = detections_from_instance_map(cam.width, cam.height, &ids)?;
        Ok(MaskedFrame {
            left: l.image,
            right: r.image,
            detections,
            true_depth: Some(l.depth),
        })
    });
    let g = sequence_densification_gain(&FrontendConfig::default(), cam, frames, || {}).unwrap();
    println!("{g:#?}");
    assert_eq!(g.frames, 3);
    assert!(g.cars >= 3, "too few cars to measure: {}", g.cars);
    assert!(g.without.keypoints_on_cars >= 50, "{:?}", g.without);
    assert!(
        g.keypoint_gain >= 2.0,
        "keypoints on cars x{:.2}",
        g.keypoint_gain
    );
    assert!(
        g.stereo_gain >= 2.0,
        "stereo matches on cars x{:.2}",
        g.stereo_gain
    );
    assert!(
        g.accurate_gain >= 2.0,
        "accurate points on cars x{:.2}",
        g.accurate_gain
    );
    // The added points are real: as large a share of the triangulated car points has the true
    // depth (within 5 %) as without densification.
    let acc = |c: &MaskCounts| c.accurate_on_cars as f64 / c.stereo_on_cars as f64;
    assert!(acc(&g.with) >= 0.6, "accuracy {:.2}", acc(&g.with));
    assert!(
        acc(&g.with) >= acc(&g.without) - 0.05,
        "{:.2} vs {:.2}",
        acc(&g.with),
        acc(&g.without)
    );
    // And they go to the cars: most of the keypoints added in the boxes lie on the masks.
    let added = g.with.keypoints - g.without.keypoints;
    let added_on_cars = g.with.keypoints_on_cars - g.without.keypoints_on_cars;
    assert!(
        added_on_cars as f64 >= 0.6 * added as f64,
        "{added_on_cars} of {added} added keypoints on the masks"
    );
}
