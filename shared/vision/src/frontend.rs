//! The front-end state machine: ORB on both images (two threads, results independent of the
//! thread count), semantic ROI densification in both images, stereo matching, and instance
//! tagging. One call per stereo frame; the output maps 1:1 onto the `FrameFeatures` message.

use nfslam_geometry::{GreyImage, StereoCamera};

use crate::VisionError;
use crate::detection::{CLASS_CAR, Detection};
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::orb::{LevelFeatures, OrbConfig, OrbExtractor, OrbFeatures, Roi, merge_roi_levels};
use crate::pyramid::Pyramid;
use crate::stereo::StereoMatches;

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
    pub descriptor: crate::orb::Descriptor,
    /// Right-image column, -1 when unmatched.
    pub u_right: f32,
    /// Depth in metres, -1 when unmatched.
    pub depth: f32,
    /// 1 + the index (into the detections given to [`Frontend::process`]) of the detection
    /// whose mask (or box, without mask) holds the keypoint, the smallest covering box first;
    /// 0 for none. Per frame, as `Keypoint.instance` of FrameFeatures v2 (the message carries
    /// the detections as `instances`, in the same order).
    pub instance: u32,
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
            eat(&f.instance.to_le_bytes());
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

/// Extracts one image: normal ORB, then ROI densification, descriptors for all (one thread).
pub fn extract_side(extractor: &OrbExtractor, img: &GreyImage, rois: &[Roi]) -> SideOutput {
    let levels = Pyramid::build_levels(img, extractor.scales());
    let plans = extractor.roi_plans(&levels, rois);
    let outs = (0..levels.len())
        .map(|level| extractor.extract_level(&levels, level, &plans))
        .collect();
    assemble_side(levels, plans.len(), outs)
}

/// One side from its per-level results: keypoints and descriptors of the normal extraction
/// by level, then the ROI ones ROI by ROI (each ROI's levels ascending).
fn assemble_side(levels: Vec<GreyImage>, n_plans: usize, outs: Vec<LevelFeatures>) -> SideOutput {
    let n_normal: usize = outs.iter().map(|o| o.keypoints.len()).sum();
    let mut keypoints = Vec::with_capacity(n_normal);
    let mut descriptors = Vec::with_capacity(n_normal);
    let mut blurred = Vec::with_capacity(outs.len());
    let mut roi_k = Vec::with_capacity(outs.len());
    let mut roi_d = Vec::with_capacity(outs.len());
    for o in outs {
        keypoints.extend_from_slice(&o.keypoints);
        descriptors.extend_from_slice(&o.descriptors);
        blurred.push(o.blurred);
        roi_k.push(o.roi_keypoints);
        roi_d.push(o.roi_descriptors);
    }
    let rk = merge_roi_levels(n_plans, roi_k.into_iter().map(|v| v.into_iter()));
    let rd = merge_roi_levels(n_plans, roi_d.into_iter().map(|v| v.into_iter()));
    let n_roi = rk.len();
    keypoints.extend(rk);
    descriptors.extend(rd);
    SideOutput {
        pyramid: Pyramid { levels, blurred },
        features: OrbFeatures {
            keypoints,
            descriptors,
        },
        n_roi,
    }
}

/// One entry of the fixed task list of [`process_two_threads`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Task {
    /// The pyramid and ROI plans of a side (0 left, 1 right).
    Pyramid(usize),
    /// All the work of one level of a side ([`OrbExtractor::extract_level`]).
    Level(usize, usize),
    /// A side's keypoints in output order (the right side also its stereo row table).
    Assemble(usize),
}

/// Sets the flag when the thread holding it unwinds, so that the other one stops waiting.
struct AbortOnPanic<'a>(&'a std::sync::atomic::AtomicBool);

impl Drop for AbortOnPanic<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.store(true, Ordering::Release);
        }
    }
}

/// Waits until `ready` gives a value (another thread is computing it), polling, then
/// sleeping briefly; `None` when the other thread panicked.
fn wait_for<T>(
    abort: &std::sync::atomic::AtomicBool,
    mut ready: impl FnMut() -> Option<T>,
) -> Option<T> {
    let mut polls = 0u32;
    loop {
        if let Some(v) = ready() {
            return Some(v);
        }
        if abort.load(Ordering::Acquire) {
            return None;
        }
        if polls < 4096 {
            polls += 1;
            std::hint::spin_loop();
        } else {
            // Give the core away (the other thread may be waiting for one): a short sleep,
            // not a busy yield. Timing only; nothing computed depends on it.
            std::thread::sleep(std::time::Duration::from_micros(20));
        }
    }
}

/// The whole frame on two threads as one fixed task list pulled through a shared counter:
/// both pyramids, then the (side, level) tasks largest first (level 0 of the right side, of
/// the left side, level 1, ...), then the assembly of each side; then both threads pull chunks
/// of left keypoints for stereo matching. A task waits only for the tasks it needs that the
/// other thread is still running, and a thread that arrives late (on a loaded machine it may
/// not get a core for milliseconds) finds the work done or takes it over, so two threads are
/// never slower than one for long.
///
/// Every task's result is a pure function of its inputs and lands in its own slot, read back
/// in task order, so which thread runs which task changes nothing. A panicking thread sets an
/// abort flag that ends the other's waits; the scope then propagates the panic.
#[allow(clippy::too_many_arguments)]
fn process_two_threads(
    ex: &OrbExtractor,
    exr: &OrbExtractor,
    left: &GreyImage,
    right: &GreyImage,
    rois_l: &[Roi],
    rois_r: &[Roi],
    bf: f32,
    baseline: f32,
    prof: &mut ScheduleProfile,
) -> (SideOutput, SideOutput, StereoMatches) {
    use crate::bench::cpu_ms;
    use std::sync::atomic::AtomicBool;
    use std::sync::{Mutex, OnceLock};
    type Plan = (Vec<GreyImage>, Vec<Vec<crate::orb::RoiRect>>);
    let extractors = [ex, exr];
    let images = [left, right];
    let rois = [rois_l, rois_r];
    let n_levels = [ex.scales().len(), exr.scales().len()];
    let mut tasks = vec![Task::Pyramid(0), Task::Pyramid(1)];
    for level in 0..n_levels[0].max(n_levels[1]) {
        for side in [1, 0] {
            if level < n_levels[side] {
                tasks.push(Task::Level(side, level));
            }
        }
    }
    tasks.push(Task::Assemble(0));
    tasks.push(Task::Assemble(1));
    let level_slot = |side: usize, level: usize| {
        tasks
            .iter()
            .position(|&t| t == Task::Level(side, level))
            .expect("level task")
    };
    let plans: [OnceLock<Plan>; 2] = [OnceLock::new(), OnceLock::new()];
    // A level task's result, and whether it is there (the assembly moves results out).
    let results: Vec<Mutex<Option<LevelFeatures>>> =
        tasks.iter().map(|_| Mutex::new(None)).collect();
    let done: Vec<AtomicBool> = tasks.iter().map(|_| AtomicBool::new(false)).collect();
    let left_side: OnceLock<SideOutput> = OnceLock::new();
    let right_side: OnceLock<(SideOutput, crate::stereo::RowTable)> = OnceLock::new();
    let abort = AtomicBool::new(false);
    let next_task = AtomicUsize::new(0);
    let next_chunk = AtomicUsize::new(0);
    let chunks_done = AtomicUsize::new(0);
    let parts: Mutex<Vec<(usize, crate::stereo::Part)>> = Mutex::new(Vec::new());
    // Per thread: CPU of [pyramids, levels, assembly, stereo] (waits not included).
    let worker = || -> Option<[f64; 4]> {
        let _guard = AbortOnPanic(&abort);
        let mut cpu = [0.0; 4];
        loop {
            let i = next_task.fetch_add(1, Ordering::Relaxed);
            let Some(&task) = tasks.get(i) else {
                break;
            };
            match task {
                Task::Pyramid(side) => {
                    let e = extractors[side];
                    let (plan, c) = cpu_ms(|| {
                        let levels = Pyramid::build_levels(images[side], e.scales());
                        let p = e.roi_plans(&levels, rois[side]);
                        (levels, p)
                    });
                    cpu[0] += c;
                    let _ = plans[side].set(plan);
                }
                Task::Level(side, level) => {
                    let (levels, p) = wait_for(&abort, || plans[side].get())?;
                    let (out, c) = cpu_ms(|| extractors[side].extract_level(levels, level, p));
                    cpu[1] += c;
                    *results[i].lock().expect("slot") = Some(out);
                    done[i].store(true, Ordering::Release);
                }
                Task::Assemble(side) => {
                    let mut outs = Vec::with_capacity(n_levels[side]);
                    for level in 0..n_levels[side] {
                        let k = level_slot(side, level);
                        wait_for(&abort, || done[k].load(Ordering::Acquire).then_some(()))?;
                        outs.push(results[k].lock().expect("slot").take()?);
                    }
                    let (levels, p) = wait_for(&abort, || plans[side].get())?;
                    let (_, c) = cpu_ms(|| {
                        let out = assemble_side(Vec::new(), p.len(), outs);
                        if side == 0 {
                            let _ = left_side.set(out);
                        } else {
                            let table = crate::stereo::RowTable::build(
                                &out.features,
                                levels[0].height as usize,
                                ex.scales(),
                            );
                            let _ = right_side.set((out, table));
                        }
                    });
                    cpu[2] += c;
                }
            }
        }
        let l = wait_for(&abort, || left_side.get())?;
        let (r, table) = wait_for(&abort, || right_side.get())?;
        let (lv, _) = plans[0].get()?;
        let (rv, _) = plans[1].get()?;
        let ctx = crate::stereo::Ctx::new(
            &l.features,
            lv,
            &r.features,
            rv,
            ex.scales(),
            bf,
            baseline,
            table,
        );
        let (mine, c) = cpu_ms(|| ctx.match_chunks(&next_chunk));
        cpu[3] += c;
        let n = mine.len();
        parts.lock().expect("parts").extend(mine);
        chunks_done.fetch_add(n, Ordering::Release);
        Some(cpu)
    };
    let (main, helper) = std::thread::scope(|s| {
        let h = s.spawn(worker);
        let main = worker();
        // The other thread may still be matching its last chunk.
        let n_chunks = left_side.get().map_or(0, |l| {
            l.features.keypoints.len().div_ceil(crate::stereo::CHUNK)
        });
        let all = main.and_then(|_| {
            wait_for(&abort, || {
                (chunks_done.load(Ordering::Acquire) >= n_chunks).then_some(())
            })
        });
        let helper = h.join().expect("front-end helper thread panicked");
        (all.and(main), helper)
    });
    let main = main.expect("the front-end helper thread ended early");
    let helper = helper.unwrap_or_default();
    prof.pyramid_cpu_ms = [main[0], helper[0]];
    prof.levels_cpu_ms = [main[1], helper[1]];
    prof.assembly_cpu_ms = [main[2], helper[2]];
    prof.stereo_cpu_ms = [main[3], helper[3]];
    let mut parts = parts.into_inner().expect("parts");
    parts.sort_by_key(|(c, _)| *c);
    let mut l = left_side.into_inner().expect("left side is assembled");
    let (mut r, _) = right_side.into_inner().expect("right side is assembled");
    let n = l.features.keypoints.len();
    let matches = crate::stereo::finish(parts.into_iter().map(|(_, p)| p).collect(), n);
    let [pl, pr] = plans;
    l.pyramid.levels = pl.into_inner().expect("left pyramid").0;
    r.pyramid.levels = pr.into_inner().expect("right pyramid").0;
    (l, r, matches)
}

/// Thread CPU times (milliseconds) of the last processed frame by phase of the schedule:
/// `[calling thread, helper thread]` for the parallel phases. Measurement only (the output
/// never depends on it); on a loaded machine it shows the work each core did, where wall time
/// also counts waiting for a core.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ScheduleProfile {
    /// Threads used.
    pub threads: usize,
    /// Pyramid tasks.
    pub pyramid_cpu_ms: [f64; 2],
    /// (side, level) tasks.
    pub levels_cpu_ms: [f64; 2],
    /// Assembly tasks of the sides (the right one with its stereo row table).
    pub assembly_cpu_ms: [f64; 2],
    /// Stereo matching chunks.
    pub stereo_cpu_ms: [f64; 2],
    /// Everything else, on the calling thread (ROIs, stereo outlier test, output assembly).
    pub serial_cpu_ms: f64,
    /// All CPU time of the frame.
    pub total_cpu_ms: f64,
    /// The frame's wall time on otherwise idle cores if the task list keeps both threads busy:
    /// the busier thread's task CPU plus the serial part (waits for the other thread, thread
    /// start-up and join not included).
    pub critical_path_ms: f64,
}

/// The front-end: `Frontend::new(config, camera)`, then `process` per stereo frame.
pub struct Frontend {
    config: FrontendConfig,
    camera: StereoCamera,
    extractor: OrbExtractor,
    right_extractor: OrbExtractor,
    counters: FrontendCounters,
    profile: ScheduleProfile,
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
            profile: ScheduleProfile::default(),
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

    /// Thread CPU times of the last processed frame by phase (measurement only).
    pub fn last_profile(&self) -> ScheduleProfile {
        self.profile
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
        let c0 = crate::bench::thread_cpu_ns();
        let mut prof = ScheduleProfile {
            threads: self.config.threads.min(2),
            ..ScheduleProfile::default()
        };
        let (rois_l, rois_r) = self.rois(detections);
        let ex = &self.extractor;
        let exr = &self.right_extractor;
        let (bf, baseline) = (self.camera.bf() as f32, self.camera.baseline as f32);
        let (l, r, matches) = if self.config.threads >= 2 {
            process_two_threads(
                ex, exr, left, right, &rois_l, &rois_r, bf, baseline, &mut prof,
            )
        } else {
            let ((l, r), c) = crate::bench::cpu_ms(|| {
                (
                    extract_side(ex, left, &rois_l),
                    extract_side(exr, right, &rois_r),
                )
            });
            prof.levels_cpu_ms[0] = c;
            let m = crate::stereo::stereo_matches_profiled(
                &l.features,
                &l.pyramid,
                &r.features,
                &r.pyramid,
                ex.scales(),
                bf,
                baseline,
                1,
                &mut prof.stereo_cpu_ms,
            );
            (l, r, m)
        };
        let out = self.assemble(frame_id, &l, &r, &matches, detections, rois_l.len());
        if let (Some(a), Some(b)) = (c0, crate::bench::thread_cpu_ns()) {
            let main = (b - a) as f64 * 1e-6;
            let phases = [
                prof.pyramid_cpu_ms,
                prof.levels_cpu_ms,
                prof.assembly_cpu_ms,
                prof.stereo_cpu_ms,
            ];
            prof.serial_cpu_ms = (main - phases.iter().map(|p| p[0]).sum::<f64>()).max(0.0);
            prof.total_cpu_ms = main + phases.iter().map(|p| p[1]).sum::<f64>();
            let per_thread = |t: usize| phases.iter().map(|p| p[t]).sum::<f64>();
            prof.critical_path_ms = prof.serial_cpu_ms + per_thread(0).max(per_thread(1));
        }
        self.profile = prof;
        Ok(out)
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
        // (1 + index, detection) of the detections that may tag keypoints.
        let taggers: Vec<(u32, &Detection)> = detections
            .iter()
            .enumerate()
            .filter(|(_, d)| d.score >= self.config.min_score && d.validate().is_ok())
            .map(|(i, d)| (i as u32 + 1, d))
            .collect();
        let mut features = Vec::with_capacity(l.features.keypoints.len());
        let mut n_tagged = 0;
        for (i, kp) in l.features.keypoints.iter().enumerate() {
            // Smallest covering box wins (the nearer object when boxes overlap), then order.
            let mut best: Option<(f32, u32)> = None;
            for &(index, d) in &taggers {
                if d.covers(kp.x, kp.y) {
                    let area = (d.bbox[2] - d.bbox[0]) * (d.bbox[3] - d.bbox[1]);
                    if best.is_none_or(|(a, _)| area < a) {
                        best = Some((area, index));
                    }
                }
            }
            let instance = best.map_or(0, |(_, index)| index);
            n_tagged += (instance != 0) as usize;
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
                instance,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_level_extraction_equals_the_whole_pyramid_path() {
        // A textured image with two ROIs (one overlapping the other, one partly outside).
        let (w, h) = (400u32, 200u32);
        let mut img = GreyImage::new(w, h);
        let mut s = 5u64;
        for y in 0..h {
            for x in 0..w {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let v = ((x / 7 + y / 5) % 2) * 90 + (s >> 59) as u32 * 6 + 40;
                img.set(x, y, v as u8);
            }
        }
        let ex = OrbExtractor::new(OrbConfig::kitti()).unwrap();
        let rois = [
            Roi {
                x_min: 60.0,
                y_min: 40.0,
                x_max: 220.0,
                y_max: 150.0,
            },
            Roi {
                x_min: 180.0,
                y_min: 20.0,
                x_max: 460.0,
                y_max: 120.0,
            },
        ];
        let side = extract_side(&ex, &img, &rois);
        // The whole-pyramid path: normal detection, then the ROIs, then descriptors.
        let pyr = ex.pyramid(&img);
        let maps = ex.score_maps(&pyr);
        let mut kps = ex.detect_with_maps(&pyr, &maps);
        let roi = ex.detect_rois_with_maps(&pyr, &maps, &rois, &kps);
        assert!(roi.len() > 50, "ROIs should add keypoints: {}", roi.len());
        let n_roi = roi.len();
        kps.extend(roi);
        let reference = ex.describe(&pyr, kps);
        assert_eq!(side.features, reference);
        assert_eq!(side.n_roi, n_roi);
        for (a, b) in side.pyramid.blurred.iter().zip(&pyr.blurred) {
            assert_eq!(a.data, b.data);
        }
        // Two threads (the per-level work list) give the same. The right image: the left one
        // 6 pixels to the left (disparity 6), new noise.
        let mut right = GreyImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let v = (img.get((x + 6).min(w - 1), y) as u32 + (s >> 61) as u32).min(255);
                right.set(x, y, v as u8);
            }
        }
        let mut prof = ScheduleProfile::default();
        let (l, r, m) = process_two_threads(
            &ex,
            &ex,
            &img,
            &right,
            &rois,
            &rois[..1],
            300.0,
            0.5,
            &mut prof,
        );
        assert_eq!(l.features, reference);
        let r1 = extract_side(&ex, &right, &rois[..1]);
        assert_eq!(r.features, r1.features);
        let m1 = crate::stereo::compute_stereo_matches(
            &side.features,
            &side.pyramid,
            &r1.features,
            &r1.pyramid,
            ex.scales(),
            300.0,
            0.5,
        );
        assert!(m1.n_matched() > 100, "{}", m1.n_matched());
        assert_eq!(m, m1);
    }
}
