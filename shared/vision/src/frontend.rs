//! The front-end state machine: ORB on both images (two threads, results independent of the
//! thread count), semantic ROI densification in both images, stereo matching, and instance
//! tagging. One call per stereo frame; the output maps 1:1 onto the `FrameFeatures` message.

use nfslam_geometry::{GreyImage, StereoCamera};

use crate::VisionError;
use crate::detection::{CLASS_CAR, Detection};
use crate::orb::{Descriptor, OrbConfig, OrbExtractor, OrbFeatures, Roi, compute_descriptor};
use crate::pyramid::Pyramid;
use crate::stereo::{StereoMatches, compute_stereo_matches_threads};

/// Front-end settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FrontendConfig {
    /// ORB extraction and ROI densification settings.
    pub orb: OrbConfig,
    /// Whether to re-extract inside vehicle ROIs.
    pub densify: bool,
    /// Classes whose boxes are densified.
    pub roi_classes: Vec<u16>,
    /// Detections below this score are ignored for densification and tagging.
    pub min_score: f32,
    /// Pixels added around each box (both images).
    pub roi_margin: f32,
    /// The right-image ROI is the left box extended to the left by this fraction of its width
    /// (the object's disparity is unknown; for a vehicle wider than 1.1 baselines it is below
    /// half its box width), see the crate docs.
    pub right_roi_extension: f32,
    /// The right image is extracted with `n_features * right_features_factor` features (and
    /// ROI budgets scaled alike). The right keypoints only serve as match candidates, and the
    /// quadtree of each image picks its own corners, so a larger right budget lets more left
    /// keypoints find their counterpart; 1.0 is ORB-SLAM2.
    pub right_features_factor: f32,
    /// 1: everything on the calling thread; 2: left and right extraction in parallel.
    pub threads: usize,
}

impl Default for FrontendConfig {
    fn default() -> Self {
        Self {
            orb: OrbConfig::kitti(),
            densify: true,
            roi_classes: vec![CLASS_CAR],
            min_score: 0.5,
            roi_margin: 2.0,
            right_roi_extension: 0.5,
            right_features_factor: 2.0,
            threads: 2,
        }
    }
}

/// One left keypoint with its stereo match (the `FrameFeatures` row).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoFeature {
    /// Column, level-0 pixels.
    pub x: f32,
    /// Row, level-0 pixels.
    pub y: f32,
    /// Pyramid level.
    pub octave: u8,
    /// Orientation, degrees in `[0, 360)`.
    pub angle: f32,
    /// FAST score.
    pub response: f32,
    /// Patch diameter at level 0.
    pub size: f32,
    /// 256-bit ORB descriptor.
    pub descriptor: Descriptor,
    /// Right-image column, -1 when unmatched.
    pub u_right: f32,
    /// Depth in metres, -1 when unmatched.
    pub depth: f32,
    /// Track id of the detection whose mask (or box) holds the keypoint, 0 for none.
    pub instance_id: u32,
}

/// Per-frame counts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct FrameStats {
    /// Left keypoints (normal + ROI).
    pub n_left: usize,
    /// Right keypoints (normal + ROI).
    pub n_right: usize,
    /// Left keypoints from ROI densification.
    pub n_left_roi: usize,
    /// Right keypoints from ROI densification.
    pub n_right_roi: usize,
    /// Left keypoints with a stereo match.
    pub n_stereo: usize,
    /// ROIs densified.
    pub n_rois: usize,
    /// Left keypoints tagged with an instance id.
    pub n_tagged: usize,
    /// The frame had no detection message (missing or late): no densification.
    pub detections_missing: bool,
}

/// The front-end output for one stereo frame.
#[derive(Clone, Debug, PartialEq)]
pub struct StereoFeatures {
    /// Frame id (logical clock) of the stereo frame.
    pub frame_id: u64,
    /// Left keypoints, normal extraction first (by level), then ROI keypoints.
    pub features: Vec<StereoFeature>,
    /// Counts.
    pub stats: FrameStats,
}

impl StereoFeatures {
    /// FNV-1a digest of every field of every feature (bit patterns of floats): equal digests
    /// for byte-identical outputs.
    pub fn digest(&self) -> u64 {
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= b as u64;
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        eat(&self.frame_id.to_le_bytes());
        for f in &self.features {
            eat(&f.x.to_bits().to_le_bytes());
            eat(&f.y.to_bits().to_le_bytes());
            eat(&[f.octave]);
            eat(&f.angle.to_bits().to_le_bytes());
            eat(&f.response.to_bits().to_le_bytes());
            eat(&f.size.to_bits().to_le_bytes());
            eat(&f.descriptor);
            eat(&f.u_right.to_bits().to_le_bytes());
            eat(&f.depth.to_bits().to_le_bytes());
            eat(&f.instance_id.to_le_bytes());
        }
        h
    }
}

/// Running counters over the frames processed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct FrontendCounters {
    /// Frames processed.
    pub frames: u64,
    /// Frames processed without detections (missing or late), hence without densification.
    pub frames_without_detections: u64,
}

/// Everything one image side produces.
pub struct SideOutput {
    /// The pyramid (for stereo refinement).
    pub pyramid: Pyramid,
    /// Keypoints and descriptors.
    pub features: OrbFeatures,
    /// How many came from ROIs.
    pub n_roi: usize,
}

/// Extracts one image: normal ORB, then ROI densification, descriptors for all.
pub fn extract_side(extractor: &OrbExtractor, img: &GreyImage, rois: &[Roi]) -> SideOutput {
    let (pyramid, kps, n_roi) = detect_side(extractor, img, rois);
    let features = extractor.describe(&pyramid, kps);
    SideOutput {
        pyramid,
        features,
        n_roi,
    }
}

/// [`extract_side`] without the descriptors: the pyramid, the keypoints (normal, then ROI) and
/// how many came from ROIs.
fn detect_side(
    extractor: &OrbExtractor,
    img: &GreyImage,
    rois: &[Roi],
) -> (Pyramid, Vec<crate::orb::KeyPoint>, usize) {
    let pyramid = extractor.pyramid(img);
    let maps = extractor.score_maps(&pyramid);
    let mut kps = extractor.detect_with_maps(&pyramid, &maps);
    let roi_kps = if rois.is_empty() {
        Vec::new()
    } else {
        extractor.detect_rois_with_maps(&pyramid, &maps, rois, &kps)
    };
    let n_roi = roi_kps.len();
    kps.extend(roi_kps);
    (pyramid, kps, n_roi)
}

/// Both sides on two threads. The right side (the larger budget) is the longer one, so its
/// descriptors are split: the left thread, done with its side, computes the first half.
/// Every descriptor is a pure function of its keypoint and level, so the split changes nothing.
fn extract_two_threads(
    ex: &OrbExtractor,
    exr: &OrbExtractor,
    left: &GreyImage,
    right: &GreyImage,
    rois_l: &[Roi],
    rois_r: &[Roi],
) -> (SideOutput, SideOutput) {
    let (l, (pyramid, kps, n_roi)) = std::thread::scope(|s| {
        let h = s.spawn(|| detect_side(exr, right, rois_r));
        let l = extract_side(ex, left, rois_l);
        (l, h.join().expect("right extraction thread panicked"))
    });
    let (a, b) = kps.split_at(kps.len() / 2);
    let describe = |kps: &[crate::orb::KeyPoint]| -> Vec<Descriptor> {
        kps.iter()
            .map(|kp| compute_descriptor(&pyramid.blurred[kp.octave as usize], kp))
            .collect()
    };
    let descriptors = std::thread::scope(|s| {
        let h = s.spawn(|| describe(b));
        let mut d = describe(a);
        d.extend(h.join().expect("descriptor thread panicked"));
        d
    });
    let features = OrbFeatures {
        keypoints: kps,
        descriptors,
    };
    (
        l,
        SideOutput {
            pyramid,
            features,
            n_roi,
        },
    )
}

/// The front-end: `Frontend::new(config, camera)`, then `process` per stereo frame.
pub struct Frontend {
    config: FrontendConfig,
    camera: StereoCamera,
    extractor: OrbExtractor,
    right_extractor: OrbExtractor,
    counters: FrontendCounters,
}

impl Frontend {
    /// A front-end for a rectified stereo camera; invalid settings are an error.
    pub fn new(config: FrontendConfig, camera: StereoCamera) -> Result<Self, VisionError> {
        let extractor = OrbExtractor::new(config.orb.clone())?;
        let f = config.right_features_factor;
        if !(f.is_finite() && (0.1..=10.0).contains(&f)) {
            return Err(VisionError::Config(format!(
                "right_features_factor must be in [0.1, 10], got {f}"
            )));
        }
        let mut right_orb = config.orb.clone();
        right_orb.n_features = (config.orb.n_features as f32 * f).round() as usize;
        right_orb.roi_density_per_kpx *= f;
        right_orb.roi_min_features = (config.orb.roi_min_features as f32 * f).round() as usize;
        right_orb.roi_max_features = (config.orb.roi_max_features as f32 * f).round() as usize;
        let right_extractor = OrbExtractor::new(right_orb)?;
        if camera.width < 2 * 19 || camera.height < 2 * 19 {
            return Err(VisionError::Config(format!(
                "camera image {}x{} is too small for ORB (at least 38x38)",
                camera.width, camera.height
            )));
        }
        if !(camera.baseline > 0.0 && camera.fx > 0.0) {
            return Err(VisionError::Config(format!(
                "camera needs positive fx and baseline, got fx {} baseline {}",
                camera.fx, camera.baseline
            )));
        }
        if config.threads == 0 {
            return Err(VisionError::Config("threads must be >= 1".into()));
        }
        Ok(Self {
            config,
            camera,
            extractor,
            right_extractor,
            counters: FrontendCounters::default(),
        })
    }

    /// The settings.
    pub fn config(&self) -> &FrontendConfig {
        &self.config
    }

    /// The extractor.
    pub fn extractor(&self) -> &OrbExtractor {
        &self.extractor
    }

    /// The extractor of the right image (`right_features_factor` times the budgets).
    pub fn right_extractor(&self) -> &OrbExtractor {
        &self.right_extractor
    }

    /// Running counters.
    pub fn counters(&self) -> FrontendCounters {
        self.counters
    }

    /// Sets the thread count (1 or 2 are meaningful); results do not depend on it.
    pub fn set_threads(&mut self, threads: usize) {
        self.config.threads = threads.max(1);
    }

    /// The ROIs (left, right) the detections ask for.
    pub fn rois(&self, detections: &[Detection]) -> (Vec<Roi>, Vec<Roi>) {
        let mut left = Vec::new();
        let mut right = Vec::new();
        if !self.config.densify {
            return (left, right);
        }
        let m = self.config.roi_margin;
        for d in detections {
            if !self.config.roi_classes.contains(&d.class_id)
                || d.score < self.config.min_score
                || d.validate().is_err()
            {
                continue;
            }
            let [x0, y0, x1, y1] = d.bbox;
            left.push(Roi {
                x_min: x0 - m,
                y_min: y0 - m,
                x_max: x1 + m,
                y_max: y1 + m,
            });
            let ext = self.config.right_roi_extension * (x1 - x0);
            right.push(Roi {
                x_min: x0 - ext - m,
                y_min: y0 - m,
                x_max: x1 + m,
                y_max: y1 + m,
            });
        }
        (left, right)
    }

    /// Processes a frame whose detection message is missing or late: no densification, counted.
    pub fn process_without_detections(
        &mut self,
        frame_id: u64,
        left: &GreyImage,
        right: &GreyImage,
    ) -> Result<StereoFeatures, VisionError> {
        self.counters.frames_without_detections += 1;
        let mut out = self.process(frame_id, left, right, &[])?;
        out.stats.detections_missing = true;
        Ok(out)
    }

    /// Processes one rectified stereo frame with the detections of its left image.
    pub fn process(
        &mut self,
        frame_id: u64,
        left: &GreyImage,
        right: &GreyImage,
        detections: &[Detection],
    ) -> Result<StereoFeatures, VisionError> {
        for (name, img) in [("left", left), ("right", right)] {
            if img.width != self.camera.width || img.height != self.camera.height {
                return Err(VisionError::Input(format!(
                    "frame {frame_id}: {name} image is {}x{}, the camera is {}x{}",
                    img.width, img.height, self.camera.width, self.camera.height
                )));
            }
            if img.data.len() < img.stride as usize * img.height as usize || img.stride < img.width
            {
                return Err(VisionError::Input(format!(
                    "frame {frame_id}: {name} image buffer has {} bytes for stride {} x height {}",
                    img.data.len(),
                    img.stride,
                    img.height
                )));
            }
        }
        self.counters.frames += 1;
        let (rois_l, rois_r) = self.rois(detections);
        let ex = &self.extractor;
        let exr = &self.right_extractor;
        let (l, r) = if self.config.threads >= 2 {
            extract_two_threads(ex, exr, left, right, &rois_l, &rois_r)
        } else {
            (
                extract_side(ex, left, &rois_l),
                extract_side(exr, right, &rois_r),
            )
        };
        let matches = compute_stereo_matches_threads(
            &l.features,
            &l.pyramid,
            &r.features,
            &r.pyramid,
            ex.scales(),
            self.camera.bf() as f32,
            self.camera.baseline as f32,
            self.config.threads.min(2),
        );
        Ok(self.assemble(frame_id, &l, &r, &matches, detections, rois_l.len()))
    }

    fn assemble(
        &self,
        frame_id: u64,
        l: &SideOutput,
        r: &SideOutput,
        m: &StereoMatches,
        detections: &[Detection],
        n_rois: usize,
    ) -> StereoFeatures {
        let taggers: Vec<&Detection> = detections
            .iter()
            .filter(|d| d.track_id != 0 && d.score >= self.config.min_score && d.validate().is_ok())
            .collect();
        let mut features = Vec::with_capacity(l.features.keypoints.len());
        let mut n_tagged = 0;
        for (i, kp) in l.features.keypoints.iter().enumerate() {
            // Smallest covering box wins (the nearer object when boxes overlap), then order.
            let mut best: Option<(f32, u32)> = None;
            for d in &taggers {
                if d.covers(kp.x, kp.y) {
                    let area = (d.bbox[2] - d.bbox[0]) * (d.bbox[3] - d.bbox[1]);
                    if best.is_none_or(|(a, _)| area < a) {
                        best = Some((area, d.track_id));
                    }
                }
            }
            let instance_id = best.map_or(0, |(_, id)| id);
            n_tagged += (instance_id != 0) as usize;
            features.push(StereoFeature {
                x: kp.x,
                y: kp.y,
                octave: kp.octave,
                angle: kp.angle,
                response: kp.response,
                size: kp.size,
                descriptor: l.features.descriptors[i],
                u_right: m.u_right[i],
                depth: m.depth[i],
                instance_id,
            });
        }
        StereoFeatures {
            frame_id,
            stats: FrameStats {
                n_left: l.features.keypoints.len(),
                n_right: r.features.keypoints.len(),
                n_left_roi: l.n_roi,
                n_right_roi: r.n_roi,
                n_stereo: m.n_matched(),
                n_rois,
                n_tagged,
                detections_missing: false,
            },
            features,
        }
    }
}
