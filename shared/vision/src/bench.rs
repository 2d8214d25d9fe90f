//! Measurements on a real stereo pair: timing (`nfslam bench frontend`) and the densification
//! gain of the paper's front-end (keypoints, stereo matches and close points on the cars, with
//! and without ROI densification). Timing uses the wall clock, measurement only.

use std::path::Path;
use std::time::Instant;

use nfslam_geometry::{GreyImage, StereoCamera};

use crate::detection::Detection;
use crate::frontend::{Frontend, FrontendConfig, StereoFeatures};
use crate::orb::{OrbExtractor, OrbFeatures};
use crate::pyramid::{Pyramid, gaussian_blur_7x7};
use crate::stereo::compute_stereo_matches;

/// CPU time of the calling thread in nanoseconds (`CLOCK_THREAD_CPUTIME_ID`), or `None` where
/// unavailable. Unlike wall time it does not count time spent waiting for a core, which matters
/// on a shared machine.
pub fn thread_cpu_ns() -> Option<u64> {
    let t = nix::time::clock_gettime(nix::time::ClockId::CLOCK_THREAD_CPUTIME_ID).ok()?;
    Some(t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64)
}

/// Runs `f` and returns its result with the calling thread's CPU time in milliseconds (NaN where
/// unavailable). Measurement only: nothing computed depends on it.
pub fn cpu_ms<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let c0 = thread_cpu_ns();
    let out = f();
    let c = match (c0, thread_cpu_ns()) {
        (Some(a), Some(b)) => (b - a) as f64 * 1e-6,
        _ => f64::NAN,
    };
    (out, c)
}

/// Times `f` once: (wall ms, thread CPU ms or NaN).
pub fn time_once<T>(f: impl FnOnce() -> T) -> (f64, f64, T) {
    let c0 = thread_cpu_ns();
    let t = Instant::now();
    let out = f();
    let wall = t.elapsed().as_secs_f64() * 1e3;
    let cpu = match (c0, thread_cpu_ns()) {
        (Some(a), Some(b)) => (b - a) as f64 * 1e-6,
        _ => f64::NAN,
    };
    (wall, cpu, out)
}

/// Median of a sample (milliseconds); 0 for an empty one.
pub fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Counts on the detection boxes of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct BoxCounts {
    /// Left keypoints inside any box.
    pub keypoints_in_boxes: usize,
    /// Of those, with a stereo match.
    pub stereo_in_boxes: usize,
    /// Of those, closer than 40 baselines (what ORB-SLAM2 triangulates directly as map points).
    pub close_in_boxes: usize,
    /// All left keypoints.
    pub keypoints: usize,
    /// All stereo matches.
    pub stereo: usize,
}

/// Counts of `features` on the boxes of `detections`.
pub fn box_counts(
    features: &StereoFeatures,
    detections: &[Detection],
    camera: &StereoCamera,
) -> BoxCounts {
    let close = (40.0 * camera.baseline) as f32;
    let mut c = BoxCounts {
        keypoints: features.features.len(),
        stereo: features.stats.n_stereo,
        ..Default::default()
    };
    for f in &features.features {
        let inside = detections
            .iter()
            .any(|d| f.x >= d.bbox[0] && f.x <= d.bbox[2] && f.y >= d.bbox[1] && f.y <= d.bbox[3]);
        if inside {
            c.keypoints_in_boxes += 1;
            if f.depth > 0.0 {
                c.stereo_in_boxes += 1;
                if f.depth < close {
                    c.close_in_boxes += 1;
                }
            }
        }
    }
    c
}

/// The densification gain on one stereo frame.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct DensificationGain {
    /// Plain ORB-SLAM2 extraction.
    pub without: BoxCounts,
    /// With ROI densification.
    pub with: BoxCounts,
}

/// Runs the front-end with and without densification on one frame.
pub fn densification_gain(
    config: &FrontendConfig,
    camera: StereoCamera,
    left: &GreyImage,
    right: &GreyImage,
    detections: &[Detection],
) -> Result<DensificationGain, crate::VisionError> {
    let mut on = config.clone();
    on.densify = true;
    let mut off = config.clone();
    off.densify = false;
    let a = Frontend::new(off, camera)?.process(0, left, right, detections)?;
    let b = Frontend::new(on, camera)?.process(0, left, right, detections)?;
    Ok(DensificationGain {
        without: box_counts(&a, detections, &camera),
        with: box_counts(&b, detections, &camera),
    })
}

/// Timing of our front-end on one stereo pair (medians in milliseconds).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct FrontendTiming {
    /// Iterations per measurement.
    pub iterations: usize,
    /// ORB extraction of the left image, one thread (pyramid, FAST, quadtree, orientation,
    /// blur, descriptors).
    pub extract_ms: f64,
    /// The same, thread CPU time (robust to other processes on the machine).
    pub extract_cpu_ms: f64,
    /// Keypoints of that extraction.
    pub extract_keypoints: usize,
    /// Stereo matching alone (features precomputed).
    pub stereo_ms: f64,
    /// The same, thread CPU time.
    pub stereo_cpu_ms: f64,
    /// Whole front-end per stereo frame, 2 threads, with densification on the given boxes.
    pub frontend_ms: f64,
    /// Whole front-end per stereo frame, 1 thread, with densification.
    pub frontend_1thread_ms: f64,
    /// The same, thread CPU time: the total work per stereo frame, robust to machine load.
    pub frontend_1thread_cpu_ms: f64,
    /// Whole front-end per stereo frame, 2 threads, without densification.
    pub frontend_plain_ms: f64,
    /// Stereo matches of the full front-end.
    pub stereo_matches: usize,
    /// The 2-thread runs' schedule (thread CPU by phase), medians field by field.
    pub schedule: crate::frontend::ScheduleProfile,
}

/// Field-by-field medians of schedule profiles.
pub fn median_profile(v: &[crate::frontend::ScheduleProfile]) -> crate::frontend::ScheduleProfile {
    let m = |f: &dyn Fn(&crate::frontend::ScheduleProfile) -> f64| {
        let mut x: Vec<f64> = v.iter().map(f).collect();
        median(&mut x)
    };
    crate::frontend::ScheduleProfile {
        threads: v.first().map_or(0, |p| p.threads),
        pyramid_cpu_ms: [m(&|p| p.pyramid_cpu_ms[0]), m(&|p| p.pyramid_cpu_ms[1])],
        levels_cpu_ms: [m(&|p| p.levels_cpu_ms[0]), m(&|p| p.levels_cpu_ms[1])],
        assembly_cpu_ms: [m(&|p| p.assembly_cpu_ms[0]), m(&|p| p.assembly_cpu_ms[1])],
        stereo_cpu_ms: [m(&|p| p.stereo_cpu_ms[0]), m(&|p| p.stereo_cpu_ms[1])],
        serial_cpu_ms: m(&|p| p.serial_cpu_ms),
        total_cpu_ms: m(&|p| p.total_cpu_ms),
        critical_path_ms: m(&|p| p.critical_path_ms),
    }
}

/// Times extraction, stereo matching and the whole front-end; `progress` is called once per
/// finished iteration.
pub fn time_frontend(
    config: &FrontendConfig,
    camera: StereoCamera,
    left: &GreyImage,
    right: &GreyImage,
    detections: &[Detection],
    iterations: usize,
    mut progress: impl FnMut(),
) -> Result<FrontendTiming, crate::VisionError> {
    let iterations = iterations.max(1);
    let ex = OrbExtractor::new(config.orb.clone())?;
    let mut t_ext = Vec::new();
    let mut c_ext = Vec::new();
    let mut n_ext = 0;
    for _ in 0..iterations {
        let (wall, cpu, f) = time_once(|| ex.extract(left));
        t_ext.push(wall);
        c_ext.push(cpu);
        n_ext = f.keypoints.len();
        progress();
    }
    let pl = ex.pyramid(left);
    let pr = ex.pyramid(right);
    let fl = ex.describe(&pl, ex.detect(&pl));
    let fr = ex.describe(&pr, ex.detect(&pr));
    let mut t_st = Vec::new();
    let mut c_st = Vec::new();
    for _ in 0..iterations {
        let (wall, cpu, m) = time_once(|| {
            compute_stereo_matches(
                &fl,
                &pl,
                &fr,
                &pr,
                ex.scales(),
                camera.bf() as f32,
                camera.baseline as f32,
            )
        });
        t_st.push(wall);
        c_st.push(cpu);
        std::hint::black_box(m);
        progress();
    }
    // The three configurations alternate frame by frame, so that a change of machine load
    // during the run hits them alike.
    let variants = [(2usize, true), (1, true), (2, false)];
    let mut fes = Vec::new();
    for &(threads, densify) in &variants {
        let mut c = config.clone();
        c.threads = threads;
        c.densify = densify;
        fes.push(Frontend::new(c, camera)?);
    }
    let mut walls = vec![Vec::new(); variants.len()];
    let mut cpus = vec![Vec::new(); variants.len()];
    let mut profiles = Vec::new();
    let mut stereo_matches = 0;
    for i in 0..iterations {
        for (k, fe) in fes.iter_mut().enumerate() {
            let (wall, cpu, out) = time_once(|| fe.process(i as u64, left, right, detections));
            walls[k].push(wall);
            cpus[k].push(cpu);
            let n = out?.stats.n_stereo;
            if k == 0 {
                stereo_matches = n;
                profiles.push(fe.last_profile());
            }
            progress();
        }
    }
    let frontend_ms = median(&mut walls[0]);
    let frontend_1thread_ms = median(&mut walls[1]);
    let frontend_1thread_cpu_ms = median(&mut cpus[1]);
    let frontend_plain_ms = median(&mut walls[2]);
    Ok(FrontendTiming {
        iterations,
        extract_ms: median(&mut t_ext),
        extract_cpu_ms: median(&mut c_ext),
        extract_keypoints: n_ext,
        stereo_ms: median(&mut t_st),
        stereo_cpu_ms: median(&mut c_st),
        frontend_ms,
        frontend_1thread_ms,
        frontend_1thread_cpu_ms,
        frontend_plain_ms,
        stereo_matches,
        schedule: median_profile(&profiles),
    })
}

/// OpenCV's ORB timed by `scripts/bench_orb_opencv.py` (one thread).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OpencvTiming {
    /// Median `detectAndCompute` time, milliseconds.
    pub median_ms: f64,
    /// Median thread CPU time (`time.thread_time`), milliseconds.
    pub median_cpu_ms: f64,
    /// Keypoints returned.
    pub n_keypoints: usize,
    /// OpenCV version.
    pub opencv_version: String,
    /// Every wall-time sample, milliseconds.
    #[serde(default)]
    pub samples_ms: Vec<f64>,
    /// Every thread-CPU-time sample, milliseconds.
    #[serde(default)]
    pub samples_cpu_ms: Vec<f64>,
}

/// Our extraction and OpenCV's timed in alternating rounds (so that a change of machine load
/// during the run affects both alike), samples pooled over the rounds.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ExtractionComparison {
    /// Rounds (each: our iterations, then one OpenCV subprocess with as many).
    pub rounds: usize,
    /// Iterations per round and side.
    pub iterations_per_round: usize,
    /// Our median wall time, milliseconds.
    pub ours_ms: f64,
    /// Our median thread CPU time.
    pub ours_cpu_ms: f64,
    /// Our keypoints.
    pub ours_keypoints: usize,
    /// OpenCV's median wall time.
    pub opencv_ms: f64,
    /// OpenCV's median thread CPU time.
    pub opencv_cpu_ms: f64,
    /// OpenCV's keypoints.
    pub opencv_keypoints: usize,
    /// OpenCV version.
    pub opencv_version: String,
    /// `ours_ms / opencv_ms`.
    pub ratio: f64,
    /// `ours_cpu_ms / opencv_cpu_ms`.
    pub ratio_cpu: f64,
}

/// Alternates `rounds` rounds of our extraction of `image` (one thread) and of OpenCV's ORB
/// (`scripts/bench_orb_opencv.py`, same feature count).
#[allow(clippy::too_many_arguments)]
pub fn compare_extraction(
    config: &FrontendConfig,
    image: &GreyImage,
    python: &str,
    script: &Path,
    image_path: &Path,
    rounds: usize,
    iterations_per_round: usize,
    mut progress: impl FnMut(),
) -> anyhow::Result<ExtractionComparison> {
    let ex = OrbExtractor::new(config.orb.clone())?;
    let (rounds, per) = (rounds.max(1), iterations_per_round.max(1));
    let (mut ow, mut oc, mut cw, mut cc) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut nk, mut ck, mut version) = (0, 0, String::new());
    for _ in 0..rounds {
        for _ in 0..per {
            let (wall, cpu, f) = time_once(|| ex.extract(image));
            ow.push(wall);
            oc.push(cpu);
            nk = f.keypoints.len();
        }
        let cv = time_opencv(python, script, image_path, config.orb.n_features, per)?;
        if cv.samples_ms.is_empty() {
            cw.push(cv.median_ms);
            cc.push(cv.median_cpu_ms);
        } else {
            cw.extend_from_slice(&cv.samples_ms);
            cc.extend_from_slice(&cv.samples_cpu_ms);
        }
        ck = cv.n_keypoints;
        version = cv.opencv_version;
        progress();
    }
    let (ours_ms, ours_cpu_ms) = (median(&mut ow), median(&mut oc));
    let (opencv_ms, opencv_cpu_ms) = (median(&mut cw), median(&mut cc));
    Ok(ExtractionComparison {
        rounds,
        iterations_per_round: per,
        ours_ms,
        ours_cpu_ms,
        ours_keypoints: nk,
        opencv_ms,
        opencv_cpu_ms,
        opencv_keypoints: ck,
        opencv_version: version,
        ratio: ours_ms / opencv_ms,
        ratio_cpu: ours_cpu_ms / opencv_cpu_ms,
    })
}

/// Runs the OpenCV benchmark script as a subprocess.
pub fn time_opencv(
    python: &str,
    script: &Path,
    image: &Path,
    n_features: usize,
    iterations: usize,
) -> anyhow::Result<OpencvTiming> {
    let out = std::process::Command::new(python)
        .arg(script)
        .arg("--image")
        .arg(image)
        .arg("--features")
        .arg(n_features.to_string())
        .arg("--iterations")
        .arg(iterations.to_string())
        .output()
        .map_err(|e| anyhow::anyhow!("running {python} {}: {e}", script.display()))?;
    if !out.status.success() {
        anyhow::bail!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.trim())
        .map_err(|e| anyhow::anyhow!("{}: bad JSON output {text:?}: {e}", script.display()))
}

/// Time of each stage of the front-end's work on one image (milliseconds, thread CPU time when
/// available, else wall time), as [`crate::frontend::extract_side`] runs them.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct SideStages {
    /// Pyramid levels (bilinear resize).
    pub pyramid_ms: f64,
    /// Gaussian blur of every level.
    pub blur_ms: f64,
    /// FAST score maps of every level.
    pub fast_ms: f64,
    /// Cells (non-maximum suppression, two thresholds) and quadtree distribution.
    pub octree_ms: f64,
    /// Intensity-centroid orientation of the kept corners.
    pub orientation_ms: f64,
    /// ROI densification (cells, quadtree and orientation inside the ROIs).
    pub roi_ms: f64,
    /// Steered rBRIEF descriptors of all keypoints.
    pub descriptors_ms: f64,
    /// Sum of the stages.
    pub total_ms: f64,
}

/// Per-stage medians of the front-end on one stereo frame, one thread.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StageTiming {
    /// Iterations per median.
    pub iterations: usize,
    /// Left image.
    pub left: SideStages,
    /// Right image (`right_features_factor` times the budget).
    pub right: SideStages,
    /// Stereo matching.
    pub stereo_ms: f64,
    /// Everything (left + right + stereo), the 1-thread work per stereo frame.
    pub total_ms: f64,
}

fn stage_ms<T>(f: impl FnOnce() -> T) -> (f64, T) {
    let (wall, cpu, out) = time_once(f);
    (if cpu.is_finite() { cpu } else { wall }, out)
}

fn side_stages(
    ex: &OrbExtractor,
    img: &GreyImage,
    rois: &[crate::orb::Roi],
) -> (SideStages, Pyramid, OrbFeatures) {
    let mut s = SideStages::default();
    let (t, levels) = stage_ms(|| Pyramid::build_levels(img, ex.scales()));
    s.pyramid_ms = t;
    let (t, blurred) = stage_ms(|| levels.iter().map(gaussian_blur_7x7).collect::<Vec<_>>());
    s.blur_ms = t;
    let pyr = Pyramid { levels, blurred };
    let (t, maps) = stage_ms(|| ex.score_maps(&pyr));
    s.fast_ms = t;
    let (t, corners) = stage_ms(|| ex.select_corners(&pyr, &maps));
    s.octree_ms = t;
    let (t, mut kps) = stage_ms(|| ex.orient(&pyr, &corners));
    s.orientation_ms = t;
    let (t, roi) = stage_ms(|| ex.detect_rois_with_maps(&pyr, &maps, rois, &kps));
    s.roi_ms = t;
    kps.extend(roi);
    let (t, feats) = stage_ms(|| ex.describe(&pyr, kps));
    s.descriptors_ms = t;
    s.total_ms = s.pyramid_ms
        + s.blur_ms
        + s.fast_ms
        + s.octree_ms
        + s.orientation_ms
        + s.roi_ms
        + s.descriptors_ms;
    (s, pyr, feats)
}

/// Per-stage timing of the front-end's work on one stereo frame (one thread, densification
/// on `detections`), medians over `iterations`; the stages compose to exactly what
/// [`Frontend::process`] computes (checked by the tests).
pub fn stage_timing(
    config: &FrontendConfig,
    camera: StereoCamera,
    left: &GreyImage,
    right: &GreyImage,
    detections: &[Detection],
    iterations: usize,
    mut progress: impl FnMut(),
) -> Result<StageTiming, crate::VisionError> {
    let fe = Frontend::new(config.clone(), camera)?;
    let (rois_l, rois_r) = fe.rois(detections);
    let mut samples: Vec<(SideStages, SideStages, f64)> = Vec::new();
    for _ in 0..iterations.max(1) {
        let (sl, pl, fl) = side_stages(fe.extractor(), left, &rois_l);
        let (sr, pr, fr) = side_stages(fe.right_extractor(), right, &rois_r);
        let (t, m) = stage_ms(|| {
            compute_stereo_matches(
                &fl,
                &pl,
                &fr,
                &pr,
                fe.extractor().scales(),
                camera.bf() as f32,
                camera.baseline as f32,
            )
        });
        std::hint::black_box(m);
        samples.push((sl, sr, t));
        progress();
    }
    let med = |f: &dyn Fn(&(SideStages, SideStages, f64)) -> f64| -> f64 {
        let mut v: Vec<f64> = samples.iter().map(f).collect();
        median(&mut v)
    };
    let side = |pick: &dyn Fn(&(SideStages, SideStages, f64)) -> SideStages| SideStages {
        pyramid_ms: med(&|s| pick(s).pyramid_ms),
        blur_ms: med(&|s| pick(s).blur_ms),
        fast_ms: med(&|s| pick(s).fast_ms),
        octree_ms: med(&|s| pick(s).octree_ms),
        orientation_ms: med(&|s| pick(s).orientation_ms),
        roi_ms: med(&|s| pick(s).roi_ms),
        descriptors_ms: med(&|s| pick(s).descriptors_ms),
        total_ms: med(&|s| pick(s).total_ms),
    };
    Ok(StageTiming {
        iterations: samples.len(),
        left: side(&|s| s.0),
        right: side(&|s| s.1),
        stereo_ms: med(&|s| s.2),
        total_ms: med(&|s| s.0.total_ms + s.1.total_ms + s.2),
    })
}

/// Counts on the cars of one frame, by the ground-truth instance masks (a keypoint is on a
/// car when the front-end tagged it with an instance id, i.e. it lies inside a mask).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct MaskCounts {
    /// Left keypoints on cars.
    pub keypoints_on_cars: usize,
    /// Of those, with a stereo match (triangulated).
    pub stereo_on_cars: usize,
    /// Of those, closer than 40 baselines (what ORB-SLAM2 triangulates directly as map points).
    pub close_on_cars: usize,
    /// Of the stereo ones, with a depth within 5 % of the true depth at the keypoint (only
    /// when the true depth is known).
    pub accurate_on_cars: usize,
    /// All left keypoints.
    pub keypoints: usize,
    /// All stereo matches.
    pub stereo: usize,
}

impl MaskCounts {
    fn add(&mut self, o: &MaskCounts) {
        self.keypoints_on_cars += o.keypoints_on_cars;
        self.stereo_on_cars += o.stereo_on_cars;
        self.close_on_cars += o.close_on_cars;
        self.accurate_on_cars += o.accurate_on_cars;
        self.keypoints += o.keypoints;
        self.stereo += o.stereo;
    }
}

/// Counts of `features` on the instance masks; `true_depth` (row-major, `camera.width` wide,
/// metres) adds the accuracy count.
pub fn mask_counts(
    features: &StereoFeatures,
    camera: &StereoCamera,
    true_depth: Option<&[f32]>,
) -> MaskCounts {
    let close = (40.0 * camera.baseline) as f32;
    let w = camera.width as usize;
    let mut c = MaskCounts {
        keypoints: features.features.len(),
        stereo: features.stats.n_stereo,
        ..Default::default()
    };
    for f in features.features.iter().filter(|f| f.instance != 0) {
        c.keypoints_on_cars += 1;
        if f.depth <= 0.0 {
            continue;
        }
        c.stereo_on_cars += 1;
        c.close_on_cars += (f.depth < close) as usize;
        if let Some(z) = true_depth.and_then(|d| {
            d.get(f.y.round() as usize * w + f.x.round() as usize)
                .copied()
        }) {
            c.accurate_on_cars += ((f.depth - z).abs() <= 0.05 * z) as usize;
        }
    }
    c
}

/// One synthetic stereo frame with its instance-mask detections (and true depth if known).
pub struct MaskedFrame {
    /// Left image.
    pub left: GreyImage,
    /// Right image.
    pub right: GreyImage,
    /// Detections from the instance masks of the left image.
    pub detections: Vec<Detection>,
    /// True depth of the left image (row-major), when known.
    pub true_depth: Option<Vec<f32>>,
}

/// The densification gain summed over a sequence of frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct SequenceGain {
    /// Frames measured.
    pub frames: usize,
    /// Frames with at least one car detection.
    pub frames_with_cars: usize,
    /// Car detections (masks) over all frames.
    pub cars: usize,
    /// Plain ORB-SLAM2 extraction, summed.
    pub without: MaskCounts,
    /// With ROI densification, summed.
    pub with: MaskCounts,
    /// `with / without` of the keypoints on cars.
    pub keypoint_gain: f64,
    /// `with / without` of the stereo matches on cars.
    pub stereo_gain: f64,
    /// `with / without` of the close points on cars.
    pub close_gain: f64,
    /// `with / without` of the accurately triangulated points on cars (0 without truth).
    pub accurate_gain: f64,
}

/// Runs the front-end with and without densification on every frame and sums the counts on
/// the cars' masks.
pub fn sequence_densification_gain(
    config: &FrontendConfig,
    camera: StereoCamera,
    frames: impl IntoIterator<Item = Result<MaskedFrame, crate::VisionError>>,
    mut progress: impl FnMut(),
) -> Result<SequenceGain, crate::VisionError> {
    let mut on = config.clone();
    on.densify = true;
    let mut off = config.clone();
    off.densify = false;
    let mut fe_on = Frontend::new(on, camera)?;
    let mut fe_off = Frontend::new(off, camera)?;
    let mut g = SequenceGain::default();
    for (i, frame) in frames.into_iter().enumerate() {
        let f = frame?;
        let cars = f
            .detections
            .iter()
            .filter(|d| config.roi_classes.contains(&d.class_id))
            .count();
        g.frames += 1;
        g.cars += cars;
        g.frames_with_cars += (cars > 0) as usize;
        let depth = f.true_depth.as_deref();
        let a = fe_off.process(i as u64, &f.left, &f.right, &f.detections)?;
        g.without.add(&mask_counts(&a, &camera, depth));
        let b = fe_on.process(i as u64, &f.left, &f.right, &f.detections)?;
        g.with.add(&mask_counts(&b, &camera, depth));
        progress();
    }
    let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    g.keypoint_gain = ratio(g.with.keypoints_on_cars, g.without.keypoints_on_cars);
    g.stereo_gain = ratio(g.with.stereo_on_cars, g.without.stereo_on_cars);
    g.close_gain = ratio(g.with.close_on_cars, g.without.close_on_cars);
    g.accurate_gain = ratio(g.with.accurate_on_cars, g.without.accurate_on_cars);
    Ok(g)
}

/// A sequence written by `nfslam sim` (`calib.txt`, `image_0/`, `image_1/`, `instance_0/`):
/// its stereo camera and the paths of its first `max_frames` frames.
pub fn sim_sequence(
    dir: &Path,
    max_frames: usize,
) -> Result<(StereoCamera, Vec<[std::path::PathBuf; 3]>), crate::VisionError> {
    let calib = nfslam_kitti::Calib::read(&dir.join("calib.txt")).map_err(crate::io::from_kitti)?;
    let mut frames = Vec::new();
    for i in 0..max_frames {
        let name = format!("{i:06}.png");
        let paths = [
            dir.join("image_0").join(&name),
            dir.join("image_1").join(&name),
            dir.join("instance_0").join(&name),
        ];
        if !paths[0].exists() {
            break;
        }
        frames.push(paths);
    }
    let first = frames.first().ok_or_else(|| crate::VisionError::Parse {
        path: dir.join("image_0").display().to_string(),
        line: 0,
        msg: "no frames (000000.png missing)".into(),
    })?;
    let (w, h) = nfslam_kitti::png_size(&first[0]).map_err(crate::io::from_kitti)?;
    let camera = calib.stereo_camera(w, h).map_err(crate::io::from_kitti)?;
    Ok((camera, frames))
}

/// Reads one frame of [`sim_sequence`]: images and the detections of its instance masks.
pub fn read_masked_frame(
    paths: &[std::path::PathBuf; 3],
) -> Result<MaskedFrame, crate::VisionError> {
    Ok(MaskedFrame {
        left: crate::io::read_grey_png(&paths[0])?,
        right: crate::io::read_grey_png(&paths[1])?,
        detections: crate::detection::read_mots_png(&paths[2])?,
        true_depth: None,
    })
}
