//! FrameFeatures (the message) to the tracker's input.
//!
//! Field mapping (`schemas/frame_features.fbs` -> `nfslam_slam::Keypoint`): `x`, `y`, `angle`,
//! `response`, `u_right`, `depth` (both -1 without a stereo match), `instance` and `octave`
//! copy over; keypoint `i` takes descriptor bytes `32 i .. 32 i + 32`; `size` is not used by
//! the tracker. The calibration travels with every FrameFeatures (the frontend copies the
//! StereoFrame's), so the mapper never needs the stereo frame itself.

use nfslam_geometry::StereoCamera;
use nfslam_msgs::{FrameFeatures, HeaderView, StereoCalibration};
use nfslam_slam::{FrameObservation, Keypoint};

/// What can be wrong with one FrameFeatures message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    /// The message carries no calibration.
    #[error(
        "frame {frame}: FrameFeatures without calibration (the frontend copies the StereoFrame's calibration into every FrameFeatures)"
    )]
    MissingCalibration {
        /// Frame id.
        frame: u64,
    },
    /// The calibration holds an impossible value.
    #[error("frame {frame}: invalid calibration: {what}")]
    BadCalibration {
        /// Frame id.
        frame: u64,
        /// What is wrong.
        what: String,
    },
    /// Descriptor bytes do not match the keypoints.
    #[error(
        "frame {frame}: {keypoints} keypoints but {descriptor_bytes} descriptor bytes (32 per keypoint expected)"
    )]
    Descriptors {
        /// Frame id.
        frame: u64,
        /// Keypoints in the message.
        keypoints: usize,
        /// Descriptor bytes in the message.
        descriptor_bytes: usize,
    },
}

/// One FrameFeatures message, decoded.
#[derive(Debug, Clone)]
pub struct Decoded {
    /// Frame id (header).
    pub frame_id: u64,
    /// Capture stamp in nanoseconds (header).
    pub stamp_ns: u64,
    /// The stereo camera of the message's calibration.
    pub camera: StereoCamera,
    /// The tracker input, or what is wrong with this frame's features (the frame is then
    /// reported as not tracked; the run goes on).
    pub observation: Result<FrameObservation, InputError>,
}

/// The stereo camera of a calibration, checked.
pub fn camera(c: &StereoCalibration, frame: u64) -> Result<StereoCamera, InputError> {
    let cam = nfslam_msgs::camera_from_calibration(c);
    let bad = |what: String| InputError::BadCalibration { frame, what };
    if cam.width == 0 || cam.height == 0 {
        return Err(bad(format!("image size {}x{}", cam.width, cam.height)));
    }
    for (v, name) in [(cam.fx, "fx"), (cam.fy, "fy"), (cam.baseline, "baseline")] {
        if !(v.is_finite() && v > 0.0) {
            return Err(bad(format!("{name} = {v} (must be finite and positive)")));
        }
    }
    for (v, name) in [(cam.cx, "cx"), (cam.cy, "cy")] {
        if !v.is_finite() {
            return Err(bad(format!("{name} = {v} (must be finite)")));
        }
    }
    Ok(cam)
}

/// The keypoints of a message with their descriptors.
pub fn keypoints(ff: &FrameFeatures<'_>, frame: u64) -> Result<Vec<Keypoint>, InputError> {
    let kps = ff.keypoints();
    let n = kps.map_or(0, |k| k.len());
    let desc = ff.descriptors().map(|d| d.bytes()).unwrap_or_default();
    if desc.len() != 32 * n {
        return Err(InputError::Descriptors {
            frame,
            keypoints: n,
            descriptor_bytes: desc.len(),
        });
    }
    Ok(kps
        .iter()
        .flat_map(|v| v.iter())
        .zip(desc.chunks_exact(32))
        .map(|(k, d)| Keypoint {
            x: k.x(),
            y: k.y(),
            octave: k.octave(),
            angle: k.angle(),
            response: k.response(),
            descriptor: d.try_into().expect("chunks of 32 bytes"),
            u_right: k.u_right(),
            depth: k.depth(),
            instance: k.instance(),
        })
        .collect())
}

/// Decodes one FrameFeatures. An error is a message the mapper cannot work with at all
/// (no or impossible calibration); a frame whose features are malformed decodes with an
/// `observation` error instead.
pub fn decode(ff: &FrameFeatures<'_>, header: &HeaderView) -> Result<Decoded, InputError> {
    let frame = header.frame_id;
    let calib = ff
        .calibration()
        .ok_or(InputError::MissingCalibration { frame })?;
    let camera = camera(calib, frame)?;
    let observation = keypoints(ff, frame).map(|keypoints| FrameObservation {
        frame_id: frame,
        stamp_ns: header.stamp_ns,
        keypoints,
    });
    Ok(Decoded {
        frame_id: frame,
        stamp_ns: header.stamp_ns,
        camera,
        observation,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nfslam_msgs::{FrameFeaturesArgs, Header, HeaderArgs, flatbuffers};

    /// A FrameFeatures buffer as the frontend builds it.
    pub(crate) fn frame_features(
        frame_id: u64,
        calib: Option<&StereoCalibration>,
        kps: &[Keypoint],
        descriptor_bytes: Option<usize>,
    ) -> Vec<u8> {
        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let producer = fbb.create_string("frontend");
        let header = Header::create(
            &mut fbb,
            &HeaderArgs {
                frame_id,
                stamp_ns: 1_000 + frame_id * 100_000_000,
                seq: frame_id,
                producer: Some(producer),
                inputs: None,
            },
        );
        let msg_kps: Vec<nfslam_msgs::Keypoint> = kps
            .iter()
            .map(|k| {
                nfslam_msgs::Keypoint::new(
                    k.x, k.y, k.angle, k.response, 31.0, k.u_right, k.depth, k.instance, k.octave,
                )
            })
            .collect();
        let mut desc: Vec<u8> = kps.iter().flat_map(|k| k.descriptor).collect();
        if let Some(n) = descriptor_bytes {
            desc.resize(n, 0);
        }
        let kp = fbb.create_vector(&msg_kps);
        let d = fbb.create_vector(&desc);
        let root = FrameFeatures::create(
            &mut fbb,
            &FrameFeaturesArgs {
                header: Some(header),
                calibration: calib,
                keypoints: Some(kp),
                descriptors: Some(d),
            },
        );
        fbb.finish(root, None);
        fbb.finished_data().to_vec()
    }

    fn keypoint(i: usize) -> Keypoint {
        let mut descriptor = [0u8; 32];
        for (j, b) in descriptor.iter_mut().enumerate() {
            *b = (i * 31 + j * 7) as u8;
        }
        Keypoint {
            x: 10.5 + i as f32,
            y: 20.25 + 2.0 * i as f32,
            octave: (i % 8) as u8,
            angle: 3.0 * i as f32,
            response: 0.5 + i as f32,
            descriptor,
            u_right: if i.is_multiple_of(2) {
                5.0 + i as f32
            } else {
                -1.0
            },
            depth: if i.is_multiple_of(2) { 12.0 } else { -1.0 },
            instance: (i % 3) as u32,
        }
    }

    fn decode_bytes(bytes: &[u8]) -> Result<Decoded, InputError> {
        let root = nfslam_msgs::root_as_frame_features(bytes).unwrap();
        let header = HeaderView::from_header(&root.header());
        decode(&root, &header)
    }

    #[test]
    fn every_field_reaches_the_tracker_input() {
        let cam = StereoCamera::kitti_00();
        let calib = nfslam_msgs::calibration_from_camera(&cam);
        let kps: Vec<Keypoint> = (0..5).map(keypoint).collect();
        let d = decode_bytes(&frame_features(7, Some(&calib), &kps, None)).unwrap();
        assert_eq!(d.frame_id, 7);
        assert_eq!(d.stamp_ns, 1_000 + 700_000_000);
        assert_eq!(d.camera, cam);
        let obs = d.observation.unwrap();
        assert_eq!(obs.frame_id, 7);
        assert_eq!(obs.stamp_ns, d.stamp_ns);
        assert_eq!(obs.keypoints, kps);
    }

    #[test]
    fn missing_or_impossible_calibration_is_an_error_naming_the_frame() {
        let kps: Vec<Keypoint> = (0..2).map(keypoint).collect();
        let e = decode_bytes(&frame_features(3, None, &kps, None)).unwrap_err();
        assert_eq!(e, InputError::MissingCalibration { frame: 3 });
        assert!(e.to_string().contains("frame 3"), "{e}");
        let mut cam = StereoCamera::kitti_00();
        cam.baseline = f64::NAN;
        let calib = nfslam_msgs::calibration_from_camera(&cam);
        let e = decode_bytes(&frame_features(4, Some(&calib), &kps, None)).unwrap_err();
        assert!(
            matches!(&e, InputError::BadCalibration { frame: 4, what } if what.contains("baseline")),
            "{e}"
        );
    }

    #[test]
    fn descriptor_length_mismatch_is_a_frame_error() {
        let calib = nfslam_msgs::calibration_from_camera(&StereoCamera::kitti_00());
        let kps: Vec<Keypoint> = (0..3).map(keypoint).collect();
        let d = decode_bytes(&frame_features(5, Some(&calib), &kps, Some(95))).unwrap();
        assert_eq!(
            d.observation.unwrap_err(),
            InputError::Descriptors {
                frame: 5,
                keypoints: 3,
                descriptor_bytes: 95
            }
        );
    }
}
