//! The objects of a recording as KITTI tracking labels (`label_02/SSSS.txt` layout): one line
//! per object per frame, the object's 3D box in that frame's left-camera coordinates.
//!
//! Frames: every tracked frame of the final trajectory ([`super::traj::PoseSource::Final`]).
//! Objects: those of [`super::objects::recorded_objects`] that the map had by that frame (its
//! first update at or before it), with their final box (after the joint graph), when the box
//! is in front of the camera and some of it projects into the image. Columns: frame, track id
//! (the object id), type (class 1 `Car`, 2 `Pedestrian`, other `Misc`), truncated (the share
//! of box corners outside the image, 0..1), occluded 3 (unknown: the map does not know what
//! hides an object), alpha, the 2D box (the projected corners, clipped to the image),
//! dimensions (height, width, length), location (bottom centre of the box in the camera
//! frame) and rotation_y, as `nfslam_kitti::TrackingLabel` writes them (no score column).

use nalgebra::Point3;
use nfslam_geometry::{Se3, StereoCamera};
use nfslam_kitti::TrackingLabel;

use super::objects::RecordedObject;
use super::traj::FramePose;

/// KITTI type name of a detector class.
pub fn kitti_type(class_id: u16) -> &'static str {
    match class_id {
        1 => "Car",
        2 => "Pedestrian",
        _ => "Misc",
    }
}

fn wrap(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a < -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// The label of one object seen from a camera at `pose_wc`, if it is in view.
pub fn label_of(
    o: &RecordedObject,
    frame: u64,
    pose_wc: &Se3,
    camera: &StereoCamera,
) -> Option<TrackingLabel> {
    let t_co = pose_wc.inverse() * o.pose_wo;
    let [l, h, w] = o.dimensions;
    let mut corners = Vec::with_capacity(8);
    for sx in [-0.5, 0.5] {
        for sy in [-0.5, 0.5] {
            for sz in [-0.5, 0.5] {
                corners.push(t_co * Point3::new(sx * l, sy * h, sz * w));
            }
        }
    }
    if corners.iter().any(|p| p.z <= 0.1) {
        return None; // (partly) behind the camera: no meaningful projection
    }
    let (mut bb, mut inside) = (
        [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ],
        0,
    );
    for p in &corners {
        let u = camera.fx * p.x / p.z + camera.cx;
        let v = camera.fy * p.y / p.z + camera.cy;
        bb = [bb[0].min(u), bb[1].min(v), bb[2].max(u), bb[3].max(v)];
        inside += usize::from(camera.contains(u, v));
    }
    let (wi, hi) = (camera.width as f64 - 1.0, camera.height as f64 - 1.0);
    if bb[2] < 0.0 || bb[3] < 0.0 || bb[0] > wi || bb[1] > hi {
        return None; // entirely outside the image
    }
    let r = t_co.rotation.to_rotation_matrix();
    let m = r.matrix();
    let rotation_y = m[(0, 2)].atan2(m[(0, 0)]);
    let bottom = t_co * Point3::new(0.0, 0.5 * h, 0.0);
    Some(TrackingLabel {
        frame: frame as u32,
        track_id: o.object_id as i32,
        kind: kitti_type(o.class_id).to_string(),
        truncated: ((1.0 - inside as f64 / 8.0) * 100.0).round() / 100.0,
        occluded: 3,
        alpha: wrap(rotation_y - bottom.x.atan2(bottom.z)),
        bbox: [
            bb[0].clamp(0.0, wi),
            bb[1].clamp(0.0, hi),
            bb[2].clamp(0.0, wi),
            bb[3].clamp(0.0, hi),
        ],
        dimensions: [h, w, l],
        location: [bottom.x, bottom.y, bottom.z],
        rotation_y,
        score: None,
    })
}

/// Every label of a run: per tracked frame (ascending), its objects in view (ascending id).
pub fn labels(
    objects: &[RecordedObject],
    frames: &[FramePose],
    camera: &StereoCamera,
) -> Vec<TrackingLabel> {
    let mut out = Vec::new();
    for f in frames {
        let Some(pose) = &f.pose_wc else { continue };
        for o in objects.iter().filter(|o| o.first_frame <= f.frame_id) {
            out.extend(label_of(o, f.frame_id, pose, camera));
        }
    }
    out
}

/// The labels as the text of a `label_02` file.
pub fn to_text(labels: &[TrackingLabel]) -> String {
    let mut s = String::new();
    for l in labels {
        s.push_str(&l.to_line());
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn object(id: u64, centre: [f64; 3], yaw: f64, first_frame: u64) -> RecordedObject {
        RecordedObject {
            object_id: id,
            class_id: 1,
            fitted: true,
            pose_wo: Se3::from_parts(
                Translation3::new(centre[0], centre[1], centre[2]),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw),
            ),
            dimensions: [4.4, 1.5, 1.8],
            vertices: Vec::new(),
            triangles: Vec::new(),
            fit_revision: 1,
            first_frame,
        }
    }

    #[test]
    fn a_box_in_front_gives_its_kitti_label_and_boxes_out_of_view_none() {
        let cam = StereoCamera::kitti_00();
        let o = object(7, [2.0, 1.0, 15.0], 0.3, 0);
        let at_origin = Se3::identity();
        let l = label_of(&o, 4, &at_origin, &cam).expect("in view");
        assert_eq!((l.frame, l.track_id, l.kind.as_str()), (4, 7, "Car"));
        assert_eq!(l.dimensions, [1.5, 1.8, 4.4]);
        // Bottom centre: half the height below the centre (y down).
        for (a, b) in l.location.iter().zip([2.0, 1.75, 15.0]) {
            assert!((a - b).abs() < 1e-12, "{:?}", l.location);
        }
        // KITTI's R_y(ry) = [[c, 0, s], [0, 1, 0], [-s, 0, c]] is the rotation about y by ry.
        assert!((l.rotation_y - 0.3).abs() < 1e-12);
        assert!((l.alpha - (0.3 - 2.0f64.atan2(15.0))).abs() < 1e-12);
        // The 2D box bounds the projection of the box's corners (here all inside).
        let u = |x: f64, z: f64| cam.fx * x / z + cam.cx;
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        let mut us = Vec::new();
        for dx in [-2.2, 2.2] {
            for dz in [-0.9, 0.9] {
                let (x, z) = (2.0 + c * dx + s * dz, 15.0 - s * dx + c * dz);
                us.push(u(x, z));
            }
        }
        let umin = us.iter().copied().fold(f64::INFINITY, f64::min);
        assert!((l.bbox[0] - umin).abs() < 1e-9, "{} vs {umin}", l.bbox[0]);
        assert_eq!(l.truncated, 0.0);
        // The camera moved past it: no label. Far to the side: none either.
        let past = Se3::from_parts(
            Translation3::new(0.0, 0.0, 30.0),
            UnitQuaternion::identity(),
        );
        assert!(label_of(&o, 5, &past, &cam).is_none());
        let aside = object(8, [60.0, 1.0, 10.0], 0.0, 0);
        assert!(label_of(&aside, 5, &at_origin, &cam).is_none());
    }

    #[test]
    fn labels_follow_the_frames_and_skip_objects_not_yet_mapped() {
        let cam = StereoCamera::kitti_00();
        let objects = [
            object(0, [1.0, 1.0, 20.0], 0.0, 0),
            object(3, [-2.0, 1.0, 25.0], 0.1, 2),
        ];
        let frames: Vec<FramePose> = (0..4)
            .map(|i| FramePose {
                frame_id: i,
                stamp_ns: i * 100_000_000,
                pose_wc: (i != 1).then(|| {
                    Se3::from_parts(
                        Translation3::new(0.0, 0.0, i as f64),
                        UnitQuaternion::identity(),
                    )
                }),
            })
            .collect();
        let l = labels(&objects, &frames, &cam);
        let rows: Vec<(u32, i32)> = l.iter().map(|l| (l.frame, l.track_id)).collect();
        assert_eq!(rows, vec![(0, 0), (2, 0), (2, 3), (3, 0), (3, 3)]);
        // Moving 3 m forward brings object 0 3 m closer.
        assert!((l[3].location[2] - 17.0).abs() < 1e-12);
        let text = to_text(&l);
        assert_eq!(text.lines().count(), 5);
        let back = nfslam_kitti::TrackingLabel::parse(
            std::path::Path::new("x"),
            1,
            text.lines().next().unwrap(),
        )
        .unwrap();
        assert_eq!(back, l[0]);
    }
}
