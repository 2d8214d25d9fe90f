//! FrameFeatures (the message) to the tracker's input.
//!
//! Field mapping (`schemas/frame_features.fbs` -> `nfslam_slam::Keypoint`): `x`, `y`, `angle`,
//! `response`, `u_right`, `depth` (both -1 without a stereo match), `instance` and `octave`
//! copy over; keypoint `i` takes descriptor bytes `32 i .. 32 i + 32`; `size` is not used by
//! the tracker. The calibration travels with every FrameFeatures (the frontend copies the
//! StereoFrame's), so the mapper never needs the stereo frame itself.
//!
//! Instances (FrameFeatures v2): the forwarded detections decode to
//! [`nfslam_vision::Detection`]s in message order ([`Decoded::instances`]) and each keypoint's
//! `instance` (1 + index into them, 0 = none) copies over: the object map segments a
//! keyframe's keypoints by it. A keypoint naming an instance the message does not carry makes
//! the frame unusable (reported, not tracked).

use nfslam_geometry::StereoCamera;
use nfslam_msgs::{FrameFeatures, HeaderView, StereoCalibration};
use nfslam_slam::{FrameObservation, Keypoint};
use nfslam_vision::{Detection, RleMask};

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
    /// A keypoint names an instance the message does not carry, or an instance is malformed.
    #[error("frame {frame}: {what}")]
    Instances {
        /// Frame id.
        frame: u64,
        /// What is wrong (keypoint or instance index and field).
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
    /// The frame's forwarded detections, in message order (empty when the observation is an
    /// error).
    pub instances: Vec<Detection>,
}

/// The forwarded instances of a message, checked: masks over the whole calibrated image,
/// finite boxes and scores.
pub fn instances(
    ff: &FrameFeatures<'_>,
    frame: u64,
    camera: &StereoCamera,
) -> Result<Vec<Detection>, InputError> {
    let bad = |what: String| InputError::Instances { frame, what };
    let mut out = Vec::new();
    for (i, inst) in ff.instances().iter().flat_map(|v| v.iter()).enumerate() {
        let b = inst.box_().copied().unwrap_or_default();
        let mask = match inst.mask_rle() {
            Some(runs) if !runs.is_empty() => Some(
                RleMask::from_runs(camera.width, camera.height, runs.iter().collect()).map_err(
                    |e| {
                        bad(format!(
                            "instance {i} (track {}): mask: {e}",
                            inst.track_id()
                        ))
                    },
                )?,
            ),
            _ => None,
        };
        let d = Detection {
            class_id: inst.class_id(),
            score: inst.score(),
            bbox: [b.x_min(), b.y_min(), b.x_max(), b.y_max()],
            mask,
            track_id: inst.track_id(),
        };
        d.validate()
            .map_err(|e| bad(format!("instance {i} (track {}): {e}", d.track_id)))?;
        out.push(d);
    }
    Ok(out)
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
    let mut found = Vec::new();
    let observation = keypoints(ff, frame).and_then(|keypoints| {
        let inst = instances(ff, frame, &camera)?;
        if let Some((i, k)) = keypoints
            .iter()
            .enumerate()
            .find(|(_, k)| k.instance as usize > inst.len())
        {
            return Err(InputError::Instances {
                frame,
                what: format!(
                    "keypoint {i}: instance {} but the message carries {} instances",
                    k.instance,
                    inst.len()
                ),
            });
        }
        found = inst;
        Ok(FrameObservation {
            frame_id: frame,
            stamp_ns: header.stamp_ns,
            keypoints,
        })
    });
    Ok(Decoded {
        frame_id: frame,
        stamp_ns: header.stamp_ns,
        camera,
        observation,
        instances: found,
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
        frame_features_with(frame_id, calib, kps, descriptor_bytes, &[])
    }

    /// As [`frame_features`], with forwarded instances `(track_id, box, mask runs)`.
    pub(crate) fn frame_features_with(
        frame_id: u64,
        calib: Option<&StereoCalibration>,
        kps: &[Keypoint],
        descriptor_bytes: Option<usize>,
        instances: &[(u32, [f32; 4], Vec<u32>)],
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
        let inst: Vec<_> = instances
            .iter()
            .map(|(track, b, runs)| {
                let mask = fbb.create_vector(runs);
                let b = nfslam_msgs::Box2::new(b[0], b[1], b[2], b[3]);
                nfslam_msgs::Instance::create(
                    &mut fbb,
                    &nfslam_msgs::InstanceArgs {
                        class_id: 1,
                        score: 1.0,
                        box_: Some(&b),
                        track_id: *track,
                        mask_rle: Some(mask),
                    },
                )
            })
            .collect();
        let inst = fbb.create_vector(&inst);
        let root = FrameFeatures::create(
            &mut fbb,
            &FrameFeaturesArgs {
                header: Some(header),
                calibration: calib,
                keypoints: Some(kp),
                descriptors: Some(d),
                instances: Some(inst),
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

    /// Two instances: track 40 with a mask over the image's first row, track 0 box only.
    fn two_instances(cam: &StereoCamera) -> Vec<(u32, [f32; 4], Vec<u32>)> {
        let n = cam.width * cam.height;
        vec![
            (
                40,
                [0.0, 0.0, 100.0, 0.0],
                vec![0, cam.width, n - cam.width],
            ),
            (0, [5.0, 5.0, 50.0, 60.0], vec![]),
        ]
    }

    #[test]
    fn every_field_reaches_the_tracker_input() {
        let cam = StereoCamera::kitti_00();
        let calib = nfslam_msgs::calibration_from_camera(&cam);
        let kps: Vec<Keypoint> = (0..5).map(keypoint).collect();
        let bytes = frame_features_with(7, Some(&calib), &kps, None, &two_instances(&cam));
        let d = decode_bytes(&bytes).unwrap();
        assert_eq!(d.frame_id, 7);
        assert_eq!(d.stamp_ns, 1_000 + 700_000_000);
        assert_eq!(d.camera, cam);
        assert_eq!(d.instances.len(), 2);
        assert_eq!(d.instances[0].track_id, 40);
        assert_eq!(
            d.instances[0].mask.as_ref().unwrap().area(),
            cam.width as u64
        );
        assert!(d.instances[1].mask.is_none());
        assert_eq!(d.instances[1].bbox, [5.0, 5.0, 50.0, 60.0]);
        let obs = d.observation.unwrap();
        assert_eq!(obs.frame_id, 7);
        assert_eq!(obs.stamp_ns, d.stamp_ns);
        assert_eq!(obs.keypoints, kps);
    }

    #[test]
    fn an_instance_index_past_the_instances_or_a_bad_mask_is_a_frame_error() {
        let cam = StereoCamera::kitti_00();
        let calib = nfslam_msgs::calibration_from_camera(&cam);
        let kps: Vec<Keypoint> = (0..5).map(keypoint).collect();
        // Keypoint 2 names instance 2, the message carries one.
        let one = &two_instances(&cam)[..1];
        let d = decode_bytes(&frame_features_with(8, Some(&calib), &kps, None, one)).unwrap();
        let e = d.observation.unwrap_err().to_string();
        assert!(
            e.contains("frame 8") && e.contains("keypoint 2") && e.contains("1 instances"),
            "{e}"
        );
        assert!(d.instances.is_empty());
        // A mask that does not cover the image.
        let mut bad = two_instances(&cam);
        bad[0].2 = vec![0, 10];
        let d = decode_bytes(&frame_features_with(9, Some(&calib), &kps, None, &bad)).unwrap();
        let e = d.observation.unwrap_err().to_string();
        assert!(
            e.contains("frame 9") && e.contains("instance 0") && e.contains("mask"),
            "{e}"
        );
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
