//! Foxglove channels derived from NF-SLAM messages, so a recording opens in Foxglove as it is.
//!
//! One function per source topic: StereoFrame -> images, calibrations, stereo baseline;
//! CameraPose -> `/tf` world -> camera and `/trajectory`; MapUpdate -> `/map/points` (the
//! whole current point map, accumulated over updates) and `/map/keyframes`; Detections ->
//! `/camera/left/detections` (box outlines and labels over the left image); ObjectUpdate ->
//! `/objects` (SceneUpdate: boxes, meshes, ids) and, with CameraPose, `/camera/left/objects`
//! (the objects' boxes over the left image), see [`crate::foxglove_objects`]. Everything is
//! derived from message content only (no clock, no hash order), so derived channels are as
//! deterministic as the NF-SLAM channels.
//!
//! Frames: `world` (KITTI world, the first camera's frame), `camera_left`, `camera_right`
//! (KITTI camera axes: x right, y down, z forward). Timestamps are the source message's
//! capture stamp.

use foxglove::Encode;
use foxglove::messages as fg;
use nfslam_msgs::{self as msgs, HeaderView, TopicId};
use std::collections::BTreeMap;

/// Left rectified image: `foxglove.CompressedImage` (lossless PNG, the only copy of the
/// pixels: see [`crate::images`]) as the recorder writes it, or `foxglove.RawImage` mono8
/// from [`FoxgloveDeriver::with_images`].
pub const LEFT_IMAGE: &str = "/camera/left/image";
/// Right rectified image, as [`LEFT_IMAGE`].
pub const RIGHT_IMAGE: &str = "/camera/right/image";
/// Left camera calibration, `foxglove.CameraCalibration` (rectified: R = I, P = [K | 0]).
pub const LEFT_CALIBRATION: &str = "/camera/left/calibration";
/// Right camera calibration, `foxglove.CameraCalibration` (P = [K | (-fx b, 0, 0)], KITTI).
pub const RIGHT_CALIBRATION: &str = "/camera/right/calibration";
/// Frame transforms, `foxglove.FrameTransforms`: camera_left -> camera_right (the stereo
/// baseline, with every StereoFrame) and world -> camera_left (with every CameraPose).
pub const TF: &str = "/tf";
/// Camera trajectory so far, `foxglove.PosesInFrame` in `world` (decimated to at most
/// [`TRAJECTORY_MAX_POSES`] poses, always ending with the latest).
pub const TRAJECTORY: &str = "/trajectory";
/// Upper bound on the poses of one `/trajectory` message (bounds the file growth).
pub const TRAJECTORY_MAX_POSES: usize = 1000;
/// The current point map, `foxglove.PointCloud` in `world`, one message per MapUpdate:
/// every point known after the update (new and moved points replace their old position,
/// removed points leave), in id order, decimated to at most [`MAP_POINTS_MAX`] points by
/// keeping every k-th. Fields: `x`, `y`, `z` (float32), `instance` (uint32, 0 = background),
/// `observations` (uint32); 20 bytes per point.
pub const MAP_POINTS: &str = "/map/points";
/// Upper bound on the points of one `/map/points` message.
pub const MAP_POINTS_MAX: usize = 50_000;
/// Bytes per point of `/map/points`.
pub const MAP_POINT_STRIDE: u32 = 20;
/// Keyframe poses (`T_world_camera`), `foxglove.PosesInFrame` in `world`, in keyframe id
/// order, after every MapUpdate that adds or moves a keyframe (MapUpdate carries new
/// keyframes' poses as well, so KeyframeUpdate adds nothing here). MapUpdate v1 cannot
/// remove a keyframe, so culled keyframes stay listed.
pub const KEYFRAMES: &str = "/map/keyframes";

/// Detections of the left image, `foxglove.ImageAnnotations`: one line loop per box, coloured
/// by track id, and a `class:track` label at its top-left corner.
pub const LEFT_DETECTIONS: &str = "/camera/left/detections";

/// Every derived channel, in the order a reader should list them.
pub const CHANNELS: &[&str] = &[
    LEFT_IMAGE,
    LEFT_DETECTIONS,
    RIGHT_IMAGE,
    LEFT_CALIBRATION,
    RIGHT_CALIBRATION,
    TF,
    TRAJECTORY,
    MAP_POINTS,
    KEYFRAMES,
    crate::foxglove_objects::OBJECTS,
    crate::foxglove_objects::LEFT_OBJECTS,
];

/// Frame id of the world (KITTI: the first left camera).
pub const WORLD_FRAME: &str = "world";
/// Frame id of the left camera.
pub const LEFT_FRAME: &str = "camera_left";
/// Frame id of the right camera.
pub const RIGHT_FRAME: &str = "camera_right";

/// One encoded Foxglove message for a derived channel.
#[derive(Clone, Debug)]
pub struct DerivedMessage {
    /// Channel topic (one of [`CHANNELS`]).
    pub topic: &'static str,
    /// Its well-known schema.
    pub schema: foxglove::Schema,
    /// Message encoding (`protobuf`).
    pub message_encoding: String,
    /// Encoded message.
    pub data: Vec<u8>,
}

/// A map point as `/map/points` shows it.
#[derive(Clone, Copy, Debug, PartialEq)]
struct CloudPoint {
    position: [f32; 3],
    instance: u32,
    observations: u32,
}

/// Turns NF-SLAM messages into Foxglove messages; keeps the state some channels need
/// (the trajectory so far, the current point map and keyframe poses).
#[derive(Debug)]
pub struct FoxgloveDeriver {
    trajectory: Vec<fg::Pose>,
    images: bool,
    map_points: BTreeMap<u64, CloudPoint>,
    keyframes: BTreeMap<u64, msgs::Pose>,
    objects: crate::foxglove_objects::ObjectChannels,
}

impl Default for FoxgloveDeriver {
    fn default() -> Self {
        Self::with_images(true)
    }
}

/// Foxglove timestamp of a nanosecond stamp (saturating past year 2106).
pub fn timestamp(stamp_ns: u64) -> fg::Timestamp {
    let sec = stamp_ns / 1_000_000_000;
    let nsec = (stamp_ns % 1_000_000_000) as u32;
    match u32::try_from(sec) {
        Ok(sec) => fg::Timestamp::new(sec, nsec),
        Err(_) => fg::Timestamp::MAX,
    }
}

/// Appends the encoding of `msg` for channel `topic` to `out`.
pub(crate) fn encode<M: Encode>(
    topic: &'static str,
    msg: &M,
    out: &mut Vec<DerivedMessage>,
) -> Result<(), String> {
    let mut data = Vec::with_capacity(msg.encoded_len().unwrap_or(256));
    msg.encode(&mut data).map_err(|e| format!("{topic}: {e}"))?;
    let schema = M::get_schema().ok_or_else(|| format!("{topic}: no schema"))?;
    out.push(DerivedMessage {
        topic,
        schema,
        message_encoding: M::get_message_encoding(),
        data,
    });
    Ok(())
}

fn fg_pose(p: &msgs::Pose) -> fg::Pose {
    fg::Pose {
        position: Some(fg::Vector3 {
            x: p.tx(),
            y: p.ty(),
            z: p.tz(),
        }),
        orientation: Some(fg::Quaternion {
            x: p.qx(),
            y: p.qy(),
            z: p.qz(),
            w: p.qw(),
        }),
    }
}

/// Foxglove calibration of one rectified camera of a stereo pair: `tx` is P's fourth column
/// entry of the first row (0 for the left camera, `-fx * baseline` for the right one, as in
/// KITTI's P1).
pub fn calibration(
    c: &msgs::StereoCalibration,
    frame_id: &str,
    stamp_ns: u64,
    tx: f64,
) -> fg::CameraCalibration {
    let (fx, fy, cx, cy) = (c.fx(), c.fy(), c.cx(), c.cy());
    fg::CameraCalibration {
        timestamp: Some(timestamp(stamp_ns)),
        frame_id: frame_id.to_string(),
        width: c.width(),
        height: c.height(),
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![fx, 0.0, cx, tx, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
}

fn raw_image(img: &msgs::Image<'_>, frame_id: &str, stamp_ns: u64) -> fg::RawImage {
    let data = img.data().map(|d| d.bytes()).unwrap_or_default();
    fg::RawImage {
        timestamp: Some(timestamp(stamp_ns)),
        frame_id: frame_id.to_string(),
        width: img.width(),
        height: img.height(),
        encoding: "mono8".into(),
        step: img.stride(),
        data: foxglove::bytes::Bytes::copy_from_slice(data),
    }
}

/// A fixed, well-spread colour per track id (golden-ratio hue steps).
fn track_colour(track: u32) -> fg::Color {
    let h = (f64::from(track % 997) * 0.618_033_988_749_895).fract() * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    fg::Color { r, g, b, a: 1.0 }
}

/// Detections: a line loop around every box and a `class:track` label (pixel coordinates of
/// the left image; Foxglove pairs it with `/camera/left/image` by timestamp).
fn detections(m: &msgs::Detections<'_>, stamp_ns: u64) -> fg::ImageAnnotations {
    let t = Some(timestamp(stamp_ns));
    let mut points = Vec::new();
    let mut texts = Vec::new();
    for inst in m.instances().iter().flat_map(|v| v.iter()) {
        let Some(b) = inst.box_() else { continue };
        let (x0, y0, x1, y1) = (
            f64::from(b.x_min()),
            f64::from(b.y_min()),
            f64::from(b.x_max()),
            f64::from(b.y_max()),
        );
        let colour = track_colour(inst.track_id());
        points.push(fg::PointsAnnotation {
            timestamp: t,
            r#type: fg::points_annotation::Type::LineLoop as i32,
            points: [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
                .into_iter()
                .map(|(x, y)| fg::Point2 { x, y })
                .collect(),
            outline_color: Some(colour),
            outline_colors: Vec::new(),
            fill_color: None,
            thickness: 2.0,
            metadata: Vec::new(),
        });
        texts.push(fg::TextAnnotation {
            timestamp: t,
            position: Some(fg::Point2 { x: x0, y: y0 }),
            text: format!("{}:{}", inst.class_id(), inst.track_id()),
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
    fg::ImageAnnotations {
        timestamp: t,
        circles: Vec::new(),
        points,
        texts,
        metadata: Vec::new(),
    }
}

impl FoxgloveDeriver {
    /// A deriver with no history, writing every channel.
    pub fn new() -> Self {
        Self::default()
    }

    /// A deriver that writes the image channels only when `images` is true.
    pub fn with_images(images: bool) -> Self {
        Self {
            trajectory: Vec::new(),
            images,
            map_points: BTreeMap::new(),
            keyframes: BTreeMap::new(),
            objects: Default::default(),
        }
    }

    /// Appends the Foxglove messages derived from one verified NF-SLAM message to `out`.
    pub fn derive(
        &mut self,
        topic: TopicId,
        bytes: &[u8],
        header: &HeaderView,
        out: &mut Vec<DerivedMessage>,
    ) -> Result<(), String> {
        match topic {
            TopicId::StereoFrame => {
                let m = flatbuffers_root::<msgs::StereoFrame>(bytes)?;
                self.stereo_frame(&m, header, out)
            }
            TopicId::CameraPose => {
                let m = flatbuffers_root::<msgs::CameraPose>(bytes)?;
                self.camera_pose(&m, header, out)?;
                self.objects.camera_pose(&m, header, out)
            }
            TopicId::ObjectUpdate => {
                let m = flatbuffers_root::<msgs::ObjectUpdate>(bytes)?;
                self.objects.object_update(&m, header, out)
            }
            TopicId::MapUpdate => {
                let m = flatbuffers_root::<msgs::MapUpdate>(bytes)?;
                self.map_update(&m, header, out)
            }
            TopicId::Detections => {
                let m = flatbuffers_root::<msgs::Detections>(bytes)?;
                encode(LEFT_DETECTIONS, &detections(&m, header.stamp_ns), out)
            }
            _ => Ok(()),
        }
    }

    /// StereoFrame: both images, both calibrations and the static stereo baseline.
    pub fn stereo_frame(
        &mut self,
        m: &msgs::StereoFrame<'_>,
        header: &HeaderView,
        out: &mut Vec<DerivedMessage>,
    ) -> Result<(), String> {
        let t = header.stamp_ns;
        if self.images {
            encode(LEFT_IMAGE, &raw_image(&m.left(), LEFT_FRAME, t), out)?;
            encode(RIGHT_IMAGE, &raw_image(&m.right(), RIGHT_FRAME, t), out)?;
        }
        if let Some(c) = m.calibration() {
            self.objects.calibration(c);
            encode(LEFT_CALIBRATION, &calibration(c, LEFT_FRAME, t, 0.0), out)?;
            let tx = -c.fx() * c.baseline();
            encode(RIGHT_CALIBRATION, &calibration(c, RIGHT_FRAME, t, tx), out)?;
            let baseline = fg::FrameTransform {
                timestamp: Some(timestamp(t)),
                parent_frame_id: LEFT_FRAME.into(),
                child_frame_id: RIGHT_FRAME.into(),
                // The right camera sits `baseline` metres along the left camera's +x.
                translation: Some(fg::Vector3 {
                    x: c.baseline(),
                    y: 0.0,
                    z: 0.0,
                }),
                rotation: Some(fg::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
            };
            encode(
                TF,
                &fg::FrameTransforms {
                    transforms: vec![baseline],
                },
                out,
            )?;
        }
        Ok(())
    }

    /// CameraPose: world -> camera_left transform and the trajectory so far.
    pub fn camera_pose(
        &mut self,
        m: &msgs::CameraPose<'_>,
        header: &HeaderView,
        out: &mut Vec<DerivedMessage>,
    ) -> Result<(), String> {
        let Some(p) = m.pose() else {
            return Ok(());
        };
        let t = header.stamp_ns;
        let pose = fg_pose(p);
        let tf = fg::FrameTransform {
            timestamp: Some(timestamp(t)),
            parent_frame_id: WORLD_FRAME.into(),
            child_frame_id: LEFT_FRAME.into(),
            translation: pose.position,
            rotation: pose.orientation,
        };
        encode(
            TF,
            &fg::FrameTransforms {
                transforms: vec![tf],
            },
            out,
        )?;
        self.trajectory.push(pose);
        let n = self.trajectory.len();
        let stride = n.div_ceil(TRAJECTORY_MAX_POSES).max(1);
        let mut poses: Vec<fg::Pose> = self.trajectory.iter().step_by(stride).cloned().collect();
        if !(n - 1).is_multiple_of(stride) {
            poses.push(self.trajectory[n - 1]);
        }
        encode(
            TRAJECTORY,
            &fg::PosesInFrame {
                timestamp: Some(timestamp(t)),
                frame_id: WORLD_FRAME.into(),
                poses,
            },
            out,
        )
    }

    /// MapUpdate: applies the changes to the accumulated map, then writes the whole current
    /// point map (`/map/points`) and, when a keyframe was added or moved, the keyframe poses
    /// (`/map/keyframes`).
    pub fn map_update(
        &mut self,
        m: &msgs::MapUpdate<'_>,
        header: &HeaderView,
        out: &mut Vec<DerivedMessage>,
    ) -> Result<(), String> {
        let t = header.stamp_ns;
        let mut keyframes_changed = false;
        for k in m.keyframes().iter().flat_map(|v| v.iter()) {
            let old = self.keyframes.insert(k.id(), *k.pose());
            keyframes_changed |= old.as_ref() != Some(k.pose());
        }
        for p in m.points().iter().flat_map(|v| v.iter()) {
            let q = p.position();
            self.map_points.insert(
                p.id(),
                CloudPoint {
                    position: [q.x() as f32, q.y() as f32, q.z() as f32],
                    instance: p.instance(),
                    observations: p.observations(),
                },
            );
        }
        for id in m.removed_points().iter().flat_map(|v| v.iter()) {
            self.map_points.remove(&id);
        }
        for id in m.removed_keyframes().iter().flat_map(|v| v.iter()) {
            keyframes_changed |= self.keyframes.remove(&id).is_some();
        }
        encode(MAP_POINTS, &self.point_cloud(t), out)?;
        if keyframes_changed {
            encode(
                KEYFRAMES,
                &fg::PosesInFrame {
                    timestamp: Some(timestamp(t)),
                    frame_id: WORLD_FRAME.into(),
                    poses: self.keyframes.values().map(fg_pose).collect(),
                },
                out,
            )?;
        }
        Ok(())
    }

    /// Points currently in the map (before decimation).
    pub fn map_point_count(&self) -> usize {
        self.map_points.len()
    }

    fn point_cloud(&self, stamp_ns: u64) -> fg::PointCloud {
        use fg::packed_element_field::NumericType;
        let n = self.map_points.len();
        let stride = n.div_ceil(MAP_POINTS_MAX).max(1);
        let mut data = Vec::with_capacity(n.div_ceil(stride) * MAP_POINT_STRIDE as usize);
        for p in self.map_points.values().step_by(stride) {
            for c in p.position {
                data.extend_from_slice(&c.to_le_bytes());
            }
            data.extend_from_slice(&p.instance.to_le_bytes());
            data.extend_from_slice(&p.observations.to_le_bytes());
        }
        let field = |name: &str, offset: u32, ty: NumericType| fg::PackedElementField {
            name: name.into(),
            offset,
            r#type: ty as i32,
        };
        fg::PointCloud {
            timestamp: Some(timestamp(stamp_ns)),
            frame_id: WORLD_FRAME.into(),
            pose: Some(fg::Pose {
                position: Some(fg::Vector3 {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                }),
                orientation: Some(fg::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
            }),
            point_stride: MAP_POINT_STRIDE,
            fields: vec![
                field("x", 0, NumericType::Float32),
                field("y", 4, NumericType::Float32),
                field("z", 8, NumericType::Float32),
                field("instance", 12, NumericType::Uint32),
                field("observations", 16, NumericType::Uint32),
            ],
            data: foxglove::bytes::Bytes::from(data),
        }
    }
}

fn flatbuffers_root<'a, T>(bytes: &'a [u8]) -> Result<T::Inner, String>
where
    T: msgs::flatbuffers::Follow<'a> + msgs::flatbuffers::Verifiable + 'a,
{
    msgs::flatbuffers::root::<T>(bytes).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use foxglove::Decode;

    #[test]
    fn timestamps_split_nanoseconds() {
        let t = timestamp(12_345_678_901);
        assert_eq!((t.sec(), t.nsec()), (12, 345_678_901));
        assert_eq!(timestamp(u64::MAX), fg::Timestamp::MAX);
    }

    #[test]
    fn right_projection_matrix_maps_points_to_their_disparity() {
        // P_right * X must give the left projection shifted by the disparity fx b / z.
        let cam =
            nfslam_msgs::StereoCalibration::new(1241, 376, 718.856, 718.856, 607.19, 185.2, 0.537);
        let c = calibration(&cam, RIGHT_FRAME, 0, -cam.fx() * cam.baseline());
        let decoded = fg::CameraCalibration::decode(&encode_vec(&c)[..]).unwrap();
        let (x, y, z) = (1.5, -0.3, 12.0);
        let p = &decoded.p;
        let u = (p[0] * x + p[1] * y + p[2] * z + p[3]) / (p[8] * x + p[9] * y + p[10] * z + p[11]);
        let u_left = cam.fx() * x / z + cam.cx();
        assert!((u_left - u - cam.fx() * cam.baseline() / z).abs() < 1e-9);
    }

    /// Detections become one closed outline per box, at the box's corners, with a label.
    #[test]
    fn detections_become_box_outlines_with_labels() {
        let mut fbb = msgs::flatbuffers::FlatBufferBuilder::new();
        let h = header_table(&mut fbb, 5);
        let boxes = [
            (10.0, 20.0, 110.0, 70.0, 1003u32),
            (300.0, 5.0, 340.0, 45.0, 2001),
        ];
        let mut instances = Vec::new();
        for (x0, y0, x1, y1, track) in boxes {
            let b = msgs::Box2::new(x0, y0, x1, y1);
            instances.push(msgs::Instance::create(
                &mut fbb,
                &msgs::InstanceArgs {
                    class_id: (track / 1000) as u16,
                    score: 1.0,
                    box_: Some(&b),
                    track_id: track,
                    mask_rle: None,
                },
            ));
        }
        let instances = fbb.create_vector(&instances);
        let root = msgs::Detections::create(
            &mut fbb,
            &msgs::DetectionsArgs {
                header: Some(h),
                width: 1241,
                height: 376,
                instances: Some(instances),
            },
        );
        fbb.finish(root, None);
        let mut out = Vec::new();
        FoxgloveDeriver::new()
            .derive(
                TopicId::Detections,
                fbb.finished_data(),
                &header_view(5),
                &mut out,
            )
            .unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].topic, LEFT_DETECTIONS);
        let a = fg::ImageAnnotations::decode(&out[0].data[..]).unwrap();
        assert_eq!(a.points.len(), 2);
        assert_eq!(a.texts.len(), 2);
        for (p, (x0, y0, x1, y1, track)) in a.points.iter().zip(boxes) {
            assert_eq!(p.r#type, fg::points_annotation::Type::LineLoop as i32);
            let corners: Vec<(f64, f64)> = p.points.iter().map(|q| (q.x, q.y)).collect();
            let (x0, y0, x1, y1) = (x0 as f64, y0 as f64, x1 as f64, y1 as f64);
            assert_eq!(corners, vec![(x0, y0), (x1, y0), (x1, y1), (x0, y1)]);
            assert!(
                a.texts
                    .iter()
                    .any(|t| t.text == format!("{}:{track}", track / 1000))
            );
        }
        assert_ne!(a.points[0].outline_color, a.points[1].outline_color);
    }

    fn header_table<'a>(
        fbb: &mut msgs::flatbuffers::FlatBufferBuilder<'a>,
        frame_id: u64,
    ) -> msgs::flatbuffers::WIPOffset<msgs::Header<'a>> {
        let producer = fbb.create_string("detector");
        let inputs = fbb.create_vector::<msgs::InputRef>(&[]);
        msgs::Header::create(
            fbb,
            &msgs::HeaderArgs {
                frame_id,
                stamp_ns: 0,
                seq: frame_id,
                producer: Some(producer),
                inputs: Some(inputs),
            },
        )
    }

    fn header_view(frame_id: u64) -> HeaderView {
        HeaderView {
            frame_id,
            stamp_ns: 5_000_000_000 + frame_id * 100_000_000,
            seq: frame_id,
            producer: "mapper".into(),
            inputs: vec![(TopicId::FrameFeatures, frame_id)],
        }
    }

    fn map_update_bytes(
        frame_id: u64,
        keyframes: &[msgs::KeyframePose],
        points: &[msgs::MapPoint],
        removed: &[u64],
        removed_keyframes: &[u64],
    ) -> Vec<u8> {
        let mut fbb = msgs::flatbuffers::FlatBufferBuilder::new();
        let producer = fbb.create_string("mapper");
        let h = msgs::Header::create(
            &mut fbb,
            &msgs::HeaderArgs {
                frame_id,
                stamp_ns: header_view(frame_id).stamp_ns,
                seq: frame_id,
                producer: Some(producer),
                inputs: None,
            },
        );
        let k = fbb.create_vector(keyframes);
        let p = fbb.create_vector(points);
        let r = fbb.create_vector(removed);
        let rk = fbb.create_vector(removed_keyframes);
        let root = msgs::MapUpdate::create(
            &mut fbb,
            &msgs::MapUpdateArgs {
                header: Some(h),
                keyframes: Some(k),
                points: Some(p),
                removed_points: Some(r),
                loop_closed: false,
                removed_keyframes: Some(rk),
            },
        );
        fbb.finish(root, None);
        fbb.finished_data().to_vec()
    }

    fn point(id: u64, x: f64, instance: u32, observations: u32) -> msgs::MapPoint {
        msgs::MapPoint::new(
            id,
            &msgs::Vec3::new(x, -0.5 * x, 2.0 + x),
            instance,
            observations,
        )
    }

    /// Decodes a `/map/points` message into (x, y, z, instance, observations) per point,
    /// reading the layout from the message's own field list.
    fn decode_cloud(d: &DerivedMessage) -> Vec<([f32; 3], u32, u32)> {
        assert_eq!(d.topic, MAP_POINTS);
        assert_eq!(d.schema.name, "foxglove.PointCloud");
        let c = fg::PointCloud::decode(&d.data[..]).unwrap();
        assert_eq!(c.frame_id, WORLD_FRAME);
        let off = |name: &str| {
            c.fields
                .iter()
                .find(|f| f.name == name)
                .unwrap_or_else(|| panic!("field {name}"))
                .offset as usize
        };
        let stride = c.point_stride as usize;
        assert_eq!(c.data.len() % stride, 0);
        let f = |b: &[u8], o: usize| f32::from_le_bytes(b[o..o + 4].try_into().unwrap());
        let u = |b: &[u8], o: usize| u32::from_le_bytes(b[o..o + 4].try_into().unwrap());
        c.data
            .chunks_exact(stride)
            .map(|b| {
                (
                    [f(b, off("x")), f(b, off("y")), f(b, off("z"))],
                    u(b, off("instance")),
                    u(b, off("observations")),
                )
            })
            .collect()
    }

    fn derive_map(
        d: &mut FoxgloveDeriver,
        frame: u64,
        keyframes: &[msgs::KeyframePose],
        points: &[msgs::MapPoint],
        removed: &[u64],
    ) -> Vec<DerivedMessage> {
        let bytes = map_update_bytes(frame, keyframes, points, removed, &[]);
        let mut out = Vec::new();
        d.derive(TopicId::MapUpdate, &bytes, &header_view(frame), &mut out)
            .unwrap();
        out
    }

    #[test]
    fn map_points_show_the_whole_current_map_across_updates() {
        let mut d = FoxgloveDeriver::new();
        // Independent bookkeeping of what the map holds.
        let mut expect: BTreeMap<u64, msgs::MapPoint> = BTreeMap::new();
        let updates: Vec<(Vec<msgs::MapPoint>, Vec<u64>)> = vec![
            ((0..10).map(|i| point(i, i as f64, 0, 2)).collect(), vec![]),
            // Points 2 and 3 move (and gain observations), 10..14 are new, 5 and 7 leave.
            (
                vec![point(2, 20.0, 0, 3), point(3, 30.0, 4, 5)]
                    .into_iter()
                    .chain((10..15).map(|i| point(i, i as f64, 7, 2)))
                    .collect(),
                vec![5, 7],
            ),
            (vec![], vec![0, 14]),
        ];
        for (k, (points, removed)) in updates.iter().enumerate() {
            for p in points {
                expect.insert(p.id(), *p);
            }
            for r in removed {
                expect.remove(r);
            }
            let out = derive_map(&mut d, k as u64, &[], points, removed);
            assert_eq!(out.len(), 1, "no keyframe changed: points only");
            let t = fg::PointCloud::decode(&out[0].data[..]).unwrap().timestamp;
            assert_eq!(t, Some(timestamp(header_view(k as u64).stamp_ns)));
            let got = decode_cloud(&out[0]);
            let want: Vec<([f32; 3], u32, u32)> = expect
                .values()
                .map(|p| {
                    let q = p.position();
                    (
                        [q.x() as f32, q.y() as f32, q.z() as f32],
                        p.instance(),
                        p.observations(),
                    )
                })
                .collect();
            assert_eq!(got, want, "update {k}");
            assert_eq!(d.map_point_count(), expect.len());
        }
        assert_eq!(d.map_point_count(), 10 + 5 - 2 - 2);
    }

    #[test]
    fn huge_maps_are_decimated_deterministically() {
        let n = 2 * MAP_POINTS_MAX as u64 + 7;
        let points: Vec<msgs::MapPoint> = (0..n).map(|i| point(i, i as f64 * 1e-3, 1, 2)).collect();
        let mut a = FoxgloveDeriver::new();
        let mut b = FoxgloveDeriver::new();
        let out_a = derive_map(&mut a, 0, &[], &points, &[]);
        let out_b = derive_map(&mut b, 0, &[], &points, &[]);
        assert_eq!(out_a[0].data, out_b[0].data, "same map, same bytes");
        let got = decode_cloud(&out_a[0]);
        assert!(got.len() <= MAP_POINTS_MAX, "{} points", got.len());
        assert!(got.len() >= MAP_POINTS_MAX * 2 / 3, "{} points", got.len());
        // Every third point by id (stride 3 for 2 MAX + 7 points).
        for (k, p) in got.iter().enumerate() {
            let x = (3 * k) as f64 * 1e-3;
            assert_eq!(p.0, [x as f32, (-0.5 * x) as f32, (2.0 + x) as f32]);
        }
    }

    #[test]
    fn keyframe_poses_follow_map_updates() {
        let mut d = FoxgloveDeriver::new();
        let pose = |tz: f64| msgs::Pose::new(0.0, 0.0, 0.0, 1.0, 0.5, 0.0, tz);
        let kf = |id: u64, tz: f64| msgs::KeyframePose::new(id, 10 * id, &pose(tz));
        let out = derive_map(
            &mut d,
            0,
            &[kf(0, 0.0), kf(1, 4.0)],
            &[point(0, 1.0, 0, 2)],
            &[],
        );
        let decode = |out: &[DerivedMessage]| {
            let m = out
                .iter()
                .find(|m| m.topic == KEYFRAMES)
                .expect("keyframes");
            assert_eq!(m.schema.name, "foxglove.PosesInFrame");
            let p = fg::PosesInFrame::decode(&m.data[..]).unwrap();
            assert_eq!(p.frame_id, WORLD_FRAME);
            p.poses
                .iter()
                .map(|q| q.position.unwrap().z)
                .collect::<Vec<_>>()
        };
        assert_eq!(decode(&out), vec![0.0, 4.0]);
        // Local BA moves keyframe 1, keyframe 2 is new.
        let out = derive_map(&mut d, 1, &[kf(1, 4.25), kf(2, 8.0)], &[], &[]);
        assert_eq!(decode(&out), vec![0.0, 4.25, 8.0]);
        // The same poses again: nothing new for /map/keyframes.
        let out = derive_map(&mut d, 2, &[kf(2, 8.0)], &[], &[]);
        assert!(out.iter().all(|m| m.topic != KEYFRAMES));
        // Keyframe 1 is culled (MapUpdate v2): it leaves the channel.
        let bytes = map_update_bytes(3, &[], &[], &[], &[1]);
        let mut out = Vec::new();
        d.derive(TopicId::MapUpdate, &bytes, &header_view(3), &mut out)
            .unwrap();
        assert_eq!(decode(&out), vec![0.0, 8.0]);
    }

    #[test]
    fn camera_pose_gives_world_to_camera_transform_and_trajectory() {
        let mut d = FoxgloveDeriver::new();
        let mut last = Vec::new();
        for k in 0..3u64 {
            let mut fbb = msgs::flatbuffers::FlatBufferBuilder::new();
            let producer = fbb.create_string("mapper");
            let h = msgs::Header::create(
                &mut fbb,
                &msgs::HeaderArgs {
                    frame_id: k,
                    stamp_ns: header_view(k).stamp_ns,
                    seq: k,
                    producer: Some(producer),
                    inputs: None,
                },
            );
            // A quarter turn about y (yaw) and a translation.
            let s = std::f64::consts::FRAC_1_SQRT_2;
            let pose = msgs::Pose::new(0.0, s, 0.0, s, 1.0, 0.0, 2.0 * k as f64);
            let root = msgs::CameraPose::create(
                &mut fbb,
                &msgs::CameraPoseArgs {
                    header: Some(h),
                    pose: Some(&pose),
                    state: msgs::TrackingState::Ok,
                    is_keyframe: false,
                    tracked_points: 10,
                },
            );
            fbb.finish(root, None);
            let mut out = Vec::new();
            d.derive(
                TopicId::CameraPose,
                fbb.finished_data(),
                &header_view(k),
                &mut out,
            )
            .unwrap();
            let tf = out.iter().find(|m| m.topic == TF).unwrap();
            let t = fg::FrameTransforms::decode(&tf.data[..]).unwrap();
            let t = &t.transforms[0];
            assert_eq!(
                (t.parent_frame_id.as_str(), t.child_frame_id.as_str()),
                (WORLD_FRAME, LEFT_FRAME)
            );
            let tr = t.translation.unwrap();
            assert_eq!((tr.x, tr.y, tr.z), (1.0, 0.0, 2.0 * k as f64));
            assert_eq!(t.rotation.unwrap().y, s);
            last = out;
        }
        let traj = last.iter().find(|m| m.topic == TRAJECTORY).unwrap();
        let p = fg::PosesInFrame::decode(&traj.data[..]).unwrap();
        let z: Vec<f64> = p.poses.iter().map(|q| q.position.unwrap().z).collect();
        assert_eq!(z, vec![0.0, 2.0, 4.0]);
    }

    fn encode_vec<M: Encode>(m: &M) -> Vec<u8> {
        let mut v = Vec::new();
        m.encode(&mut v).unwrap();
        v
    }
}
