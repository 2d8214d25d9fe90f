//! Foxglove channels derived from NF-SLAM messages, so a recording opens in Foxglove as it is.
//!
//! One function per source topic; later issues add theirs here (MapUpdate -> `/map/points`
//! PointCloud, ObjectUpdate -> `/objects` SceneUpdate with boxes and meshes). Everything is
//! derived from message content only (no clock, no hash order), so derived channels are as
//! deterministic as the NF-SLAM channels.
//!
//! Frames: `world` (KITTI world, the first camera's frame), `camera_left`, `camera_right`
//! (KITTI camera axes: x right, y down, z forward). Timestamps are the source message's
//! capture stamp.

use foxglove::Encode;
use foxglove::messages as fg;
use nfslam_msgs::{self as msgs, HeaderView, TopicId};

/// Left rectified image, `foxglove.RawImage` mono8.
pub const LEFT_IMAGE: &str = "/camera/left/image";
/// Right rectified image, `foxglove.RawImage` mono8.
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

/// Every derived channel, in the order a reader should list them.
pub const CHANNELS: &[&str] = &[
    LEFT_IMAGE,
    RIGHT_IMAGE,
    LEFT_CALIBRATION,
    RIGHT_CALIBRATION,
    TF,
    TRAJECTORY,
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

/// Turns NF-SLAM messages into Foxglove messages; keeps the state some channels need
/// (the trajectory so far).
#[derive(Debug)]
pub struct FoxgloveDeriver {
    trajectory: Vec<fg::Pose>,
    images: bool,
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

fn encode<M: Encode>(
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
                self.camera_pose(&m, header, out)
            }
            // Later issues: MapUpdate -> PointCloud, ObjectUpdate -> SceneUpdate (boxes,
            // meshes), Detections -> ImageAnnotations. Add one function per topic below.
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

    fn encode_vec<M: Encode>(m: &M) -> Vec<u8> {
        let mut v = Vec::new();
        m.encode(&mut v).unwrap();
        v
    }
}
