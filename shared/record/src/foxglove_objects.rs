//! Foxglove channels of the object map, derived from ObjectUpdate (and, for the image boxes,
//! from CameraPose and the calibration of StereoFrame):
//!
//! - [`OBJECTS`] `/objects`, `foxglove.SceneUpdate` in `world`, one message per ObjectUpdate:
//!   an entity `object/<id>` with the object's box as a cube, its mesh as a triangle list
//!   (object frame, placed by the pose; the last mesh received is kept, since ObjectUpdate
//!   omits unchanged meshes) and its id as a text label above the box; a Removed object
//!   becomes a deletion of its entity.
//! - [`LEFT_OBJECTS`] `/camera/left/objects`, `foxglove.ImageAnnotations`, one message per
//!   tracked CameraPose once an object exists: the 12 edges of every current object's 3D box
//!   projected into the left image (a box with a corner behind the camera is left out), with
//!   its id at the top-left of the projection.
//!
//! State: the current objects (pose, box, mesh) in id order and the left calibration; no
//! clock, no hash order, so the channels are as deterministic as the NF-SLAM ones.

use crate::foxglove_channels::{DerivedMessage, WORLD_FRAME, timestamp};
use foxglove::messages as fg;
use nalgebra::{Point3, UnitQuaternion, Vector3};
use nfslam_msgs::{self as msgs, HeaderView};
use std::collections::BTreeMap;

/// Objects of the map, `foxglove.SceneUpdate` in `world`.
pub const OBJECTS: &str = "/objects";
/// The objects' 3D boxes drawn over the left image, `foxglove.ImageAnnotations`.
pub const LEFT_OBJECTS: &str = "/camera/left/objects";

/// An object as the channels draw it.
#[derive(Clone, Debug, PartialEq)]
struct Shown {
    class_id: u16,
    state: msgs::ObjectState,
    rotation: UnitQuaternion<f64>,
    centre: Vector3<f64>,
    dimensions: [f64; 3],
    vertices: Vec<fg::Point3>,
    triangles: Vec<u32>,
}

/// The object channels' state.
#[derive(Debug, Default)]
pub struct ObjectChannels {
    objects: BTreeMap<u64, Shown>,
    calibration: Option<msgs::StereoCalibration>,
}

/// Colour of an object by id (golden-ratio hue steps, as the detections' track colours).
fn colour(id: u64, alpha: f64) -> fg::Color {
    let h = ((id % 997) as f64 * 0.618_033_988_749_895).fract() * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    fg::Color { r, g, b, a: alpha }
}

fn fg_pose(r: &UnitQuaternion<f64>, t: &Vector3<f64>) -> fg::Pose {
    fg::Pose {
        position: Some(fg::Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        orientation: Some(fg::Quaternion {
            x: r.i,
            y: r.j,
            z: r.k,
            w: r.w,
        }),
    }
}

/// The 8 corners of a box (object frame, metres), as `(+-l/2, +-h/2, +-w/2)` with bit 0 the
/// x sign, bit 1 the y sign and bit 2 the z sign.
fn corners(d: [f64; 3]) -> [Vector3<f64>; 8] {
    std::array::from_fn(|i| {
        let s = |bit: usize| if i >> bit & 1 == 1 { 0.5 } else { -0.5 };
        Vector3::new(s(0) * d[0], s(1) * d[1], s(2) * d[2])
    })
}

/// Corner pairs of the 12 box edges (indices of [`corners`]: edges join corners differing in
/// one bit).
const EDGES: [(usize, usize); 12] = [
    (0, 1),
    (2, 3),
    (4, 5),
    (6, 7),
    (0, 2),
    (1, 3),
    (4, 6),
    (5, 7),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];

impl ObjectChannels {
    /// No objects yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Objects currently shown.
    pub fn len(&self) -> usize {
        self.objects.len()
    }

    /// Whether no object is shown.
    pub fn is_empty(&self) -> bool {
        self.objects.is_empty()
    }

    /// Remembers the left calibration (from StereoFrame) for the image boxes.
    pub fn calibration(&mut self, c: &msgs::StereoCalibration) {
        self.calibration = Some(*c);
    }

    /// ObjectUpdate: updates the object and writes its `/objects` SceneUpdate.
    pub fn object_update(
        &mut self,
        m: &msgs::ObjectUpdate<'_>,
        header: &HeaderView,
        out: &mut Vec<DerivedMessage>,
    ) -> Result<(), String> {
        let id = m.object_id();
        let t = Some(timestamp(header.stamp_ns));
        let entity_id = format!("object/{id}");
        if m.state() == msgs::ObjectState::Removed {
            self.objects.remove(&id);
            let update = fg::SceneUpdate {
                deletions: vec![fg::SceneEntityDeletion {
                    timestamp: t,
                    r#type: fg::scene_entity_deletion::Type::MatchingId as i32,
                    id: entity_id,
                }],
                entities: Vec::new(),
            };
            return crate::foxglove_channels::encode(OBJECTS, &update, out);
        }
        let Some(p) = m.pose() else {
            return Err(format!("object_update of object {id}: no pose"));
        };
        let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            p.qw(),
            p.qx(),
            p.qy(),
            p.qz(),
        ));
        let centre = Vector3::new(p.tx(), p.ty(), p.tz());
        let dimensions = m.dimensions().map_or([0.0; 3], |d| [d.x(), d.y(), d.z()]);
        let (mut vertices, mut triangles) = (Vec::new(), Vec::new());
        if let Some(v) = m.mesh_vertices().filter(|v| !v.is_empty()) {
            vertices = v
                .iter()
                .map(|q| fg::Point3 {
                    x: f64::from(q.x()),
                    y: f64::from(q.y()),
                    z: f64::from(q.z()),
                })
                .collect();
            triangles = m
                .mesh_triangles()
                .map(|t| t.iter().collect())
                .unwrap_or_default();
            let n = vertices.len() as u32;
            if !triangles.len().is_multiple_of(3) || triangles.iter().any(|&i| i >= n) {
                return Err(format!(
                    "object_update of object {id}: {} triangle indices for {n} vertices (not triples of vertex indices)",
                    triangles.len()
                ));
            }
        } else if let Some(old) = self.objects.get(&id) {
            vertices = old.vertices.clone();
            triangles = old.triangles.clone();
        }
        let shown = Shown {
            class_id: m.class_id(),
            state: m.state(),
            rotation,
            centre,
            dimensions,
            vertices,
            triangles,
        };
        let update = fg::SceneUpdate {
            deletions: Vec::new(),
            entities: vec![scene_entity(id, &shown, t)],
        };
        self.objects.insert(id, shown);
        crate::foxglove_channels::encode(OBJECTS, &update, out)
    }

    /// CameraPose: the current objects' boxes over the left image at this pose.
    pub fn camera_pose(
        &self,
        m: &msgs::CameraPose<'_>,
        header: &HeaderView,
        out: &mut Vec<DerivedMessage>,
    ) -> Result<(), String> {
        let (Some(p), Some(c)) = (m.pose(), self.calibration.as_ref()) else {
            return Ok(());
        };
        if self.objects.is_empty() {
            return Ok(());
        }
        let t_wc = msgs::se3_from_pose(p);
        let t_cw = t_wc.inverse();
        let t = Some(timestamp(header.stamp_ns));
        let mut points = Vec::new();
        let mut texts = Vec::new();
        for (&id, o) in &self.objects {
            let pix: Option<Vec<fg::Point2>> = corners(o.dimensions)
                .iter()
                .map(|q| {
                    let w = o.rotation * q + o.centre;
                    let x = t_cw * Point3::from(w);
                    (x.z > 0.1).then(|| fg::Point2 {
                        x: c.fx() * x.x / x.z + c.cx(),
                        y: c.fy() * x.y / x.z + c.cy(),
                    })
                })
                .collect();
            let Some(pix) = pix else { continue };
            let colour = colour(id, 1.0);
            points.push(fg::PointsAnnotation {
                timestamp: t,
                r#type: fg::points_annotation::Type::LineList as i32,
                points: EDGES.iter().flat_map(|&(a, b)| [pix[a], pix[b]]).collect(),
                outline_color: Some(colour),
                outline_colors: Vec::new(),
                fill_color: None,
                thickness: 2.0,
                metadata: Vec::new(),
            });
            let (x0, y0) = pix
                .iter()
                .fold((f64::INFINITY, f64::INFINITY), |(x, y), p| {
                    (x.min(p.x), y.min(p.y))
                });
            texts.push(fg::TextAnnotation {
                timestamp: t,
                position: Some(fg::Point2 { x: x0, y: y0 }),
                text: format!("object {id}"),
                font_size: 12.0,
                text_color: Some(fg::Color {
                    r: 0.0,
                    g: 0.0,
                    b: 0.0,
                    a: 1.0,
                }),
                background_color: Some(colour),
                metadata: Vec::new(),
            });
        }
        crate::foxglove_channels::encode(
            LEFT_OBJECTS,
            &fg::ImageAnnotations {
                timestamp: t,
                circles: Vec::new(),
                points,
                texts,
                metadata: Vec::new(),
            },
            out,
        )
    }
}

fn scene_entity(id: u64, o: &Shown, t: Option<fg::Timestamp>) -> fg::SceneEntity {
    let pose = fg_pose(&o.rotation, &o.centre);
    let d = o.dimensions;
    let mut triangles = Vec::new();
    if !o.triangles.is_empty() {
        triangles.push(fg::TriangleListPrimitive {
            pose: Some(pose),
            points: o.vertices.clone(),
            color: Some(colour(id, 0.9)),
            colors: Vec::new(),
            indices: o.triangles.clone(),
        });
    }
    // The label floats above the box (object y points down).
    let label = o.rotation * Vector3::new(0.0, -0.5 * d[1] - 0.3, 0.0) + o.centre;
    let state = match o.state {
        msgs::ObjectState::Tentative => "tentative",
        msgs::ObjectState::Confirmed => "confirmed",
        msgs::ObjectState::Fitted => "fitted",
        _ => "removed",
    };
    fg::SceneEntity {
        timestamp: t,
        frame_id: WORLD_FRAME.into(),
        id: format!("object/{id}"),
        lifetime: None,
        frame_locked: false,
        metadata: vec![
            fg::KeyValuePair {
                key: "class_id".into(),
                value: o.class_id.to_string(),
            },
            fg::KeyValuePair {
                key: "state".into(),
                value: state.into(),
            },
        ],
        arrows: Vec::new(),
        cubes: vec![fg::CubePrimitive {
            pose: Some(pose),
            size: Some(fg::Vector3 {
                x: d[0],
                y: d[1],
                z: d[2],
            }),
            color: Some(colour(id, 0.25)),
        }],
        spheres: Vec::new(),
        cylinders: Vec::new(),
        lines: Vec::new(),
        triangles,
        texts: vec![fg::TextPrimitive {
            pose: Some(fg_pose(&o.rotation, &label)),
            billboard: true,
            font_size: 14.0,
            scale_invariant: true,
            color: Some(colour(id, 1.0)),
            text: format!("object {id}"),
        }],
        models: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use foxglove::Decode;
    use msgs::flatbuffers::FlatBufferBuilder;

    fn header(frame_id: u64) -> HeaderView {
        HeaderView {
            frame_id,
            stamp_ns: 1_000_000_000 + frame_id,
            seq: frame_id,
            producer: "mapper".into(),
            inputs: vec![],
        }
    }

    /// An ObjectUpdate at `centre`, yawed by `yaw` about the world y axis, with a one-triangle
    /// mesh when `mesh` (object frame).
    fn update(
        id: u64,
        state: msgs::ObjectState,
        centre: [f64; 3],
        yaw: f64,
        mesh: bool,
    ) -> Vec<u8> {
        let q = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw);
        let pose = msgs::Sim3Pose::new(q.i, q.j, q.k, q.w, centre[0], centre[1], centre[2], 2.6);
        let dims = msgs::Vec3::new(4.0, 1.5, 1.8);
        let (v, t): (Vec<msgs::Vec3f>, Vec<u32>) = if mesh {
            (
                vec![
                    msgs::Vec3f::new(2.0, 0.0, 0.0),
                    msgs::Vec3f::new(0.0, -0.75, 0.0),
                    msgs::Vec3f::new(0.0, 0.0, 0.9),
                ],
                vec![0, 1, 2],
            )
        } else {
            (vec![], vec![])
        };
        crate::test_objects::TestUpdate {
            id,
            state,
            pose,
            dims,
            vertices: v,
            triangles: t,
            observations: None,
            fit_revision: 1,
        }
        .bytes()
    }

    fn derive(c: &mut ObjectChannels, bytes: &[u8]) -> fg::SceneUpdate {
        let m = msgs::flatbuffers::root::<msgs::ObjectUpdate>(bytes).unwrap();
        let mut out = Vec::new();
        c.object_update(&m, &header(3), &mut out).unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].topic, OBJECTS);
        assert_eq!(out[0].schema.name, "foxglove.SceneUpdate");
        fg::SceneUpdate::decode(&out[0].data[..]).unwrap()
    }

    #[test]
    fn object_updates_become_scene_entities_keeping_the_last_mesh() {
        let mut c = ObjectChannels::new();
        let s = derive(
            &mut c,
            &update(7, msgs::ObjectState::Fitted, [1.0, 0.5, 12.0], 0.3, true),
        );
        let e = &s.entities[0];
        assert_eq!(
            (e.id.as_str(), e.frame_id.as_str()),
            ("object/7", WORLD_FRAME)
        );
        let cube = &e.cubes[0];
        let size = cube.size.unwrap();
        assert_eq!((size.x, size.y, size.z), (4.0, 1.5, 1.8));
        let p = cube.pose.unwrap().position.unwrap();
        assert_eq!((p.x, p.y, p.z), (1.0, 0.5, 12.0));
        assert_eq!(e.triangles.len(), 1);
        assert_eq!(e.triangles[0].points.len(), 3);
        assert_eq!(e.triangles[0].indices, vec![0, 1, 2]);
        assert_eq!(e.texts[0].text, "object 7");
        // The next update moves the object and carries no mesh: the mesh is kept.
        let s = derive(
            &mut c,
            &update(7, msgs::ObjectState::Fitted, [1.0, 0.5, 13.0], 0.3, false),
        );
        assert_eq!(s.entities[0].triangles[0].points.len(), 3);
        let p = s.entities[0].triangles[0].pose.unwrap().position.unwrap();
        assert_eq!(p.z, 13.0);
        // Removed: a deletion of the entity.
        let s = derive(
            &mut c,
            &update(7, msgs::ObjectState::Removed, [0.0; 3], 0.0, false),
        );
        assert!(s.entities.is_empty());
        assert_eq!(s.deletions[0].id, "object/7");
        assert!(c.is_empty());
    }

    #[test]
    fn image_boxes_are_the_projected_box_edges() {
        let mut c = ObjectChannels::new();
        let calib = msgs::StereoCalibration::new(1241, 376, 700.0, 700.0, 620.0, 190.0, 0.54);
        c.calibration(&calib);
        derive(
            &mut c,
            &update(
                2,
                msgs::ObjectState::Confirmed,
                [0.0, 0.0, 10.0],
                0.0,
                false,
            ),
        );
        // Camera at the world origin, looking along +z.
        let mut fbb = FlatBufferBuilder::new();
        let producer = fbb.create_string("mapper");
        let h = msgs::Header::create(
            &mut fbb,
            &msgs::HeaderArgs {
                frame_id: 4,
                stamp_ns: 0,
                seq: 4,
                producer: Some(producer),
                inputs: None,
            },
        );
        let pose = msgs::Pose::new(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0);
        let root = msgs::CameraPose::create(
            &mut fbb,
            &msgs::CameraPoseArgs {
                header: Some(h),
                pose: Some(&pose),
                state: msgs::TrackingState::Ok,
                is_keyframe: false,
                tracked_points: 0,
            },
        );
        fbb.finish(root, None);
        let m = msgs::flatbuffers::root::<msgs::CameraPose>(fbb.finished_data()).unwrap();
        let mut out = Vec::new();
        c.camera_pose(&m, &header(4), &mut out).unwrap();
        assert_eq!(out[0].topic, LEFT_OBJECTS);
        let a = fg::ImageAnnotations::decode(&out[0].data[..]).unwrap();
        let lines = &a.points[0];
        assert_eq!(lines.points.len(), 24, "12 edges");
        // Independent projection of the near top-left corner (-2, -0.75, -0.9) at z = 10 - 0.9.
        let (x, y, z) = (-2.0, -0.75, 10.0 - 0.9);
        let (u, v) = (700.0 * x / z + 620.0, 700.0 * y / z + 190.0);
        assert!(
            lines
                .points
                .iter()
                .any(|p| (p.x - u).abs() < 1e-9 && (p.y - v).abs() < 1e-9),
            "corner ({u}, {v}) not drawn"
        );
        assert_eq!(a.texts[0].text, "object 2");
    }
}
