//! ORB extraction faithful to ORB-SLAM2's `ORBextractor` (Mur-Artal and Tardós 2017), and the
//! semantic ROI re-extraction of NF-SLAM (paper, section III-C).
//!
//! Per level of an 8-level, 1.2-scale pyramid: FAST-9 in 30-pixel cells (6-pixel overlap) of the
//! region 16 pixels inside the border, with the initial threshold and, for a cell where it finds
//! nothing, the fallback minimum threshold; a quadtree spreads the corners to the level's budget
//! (`nFeaturesPerLevel`: a geometric split of the total); orientation by the intensity centroid of
//! the radius-15 circular patch; steered rBRIEF on the Gaussian-blurred level. Keypoint
//! coordinates are returned at level 0 (multiplied by the level scale), `angle` in degrees in
//! `[0, 360)` as OpenCV's `fastAtan2`, `size = (int)(31 * scale)`, `response` the FAST score.

use nfslam_geometry::GreyImage;

use crate::fast::{Corner, ScoreMap, detect_in_cell, score_map, score_map_regions};
use crate::octree::distribute_octree;
use crate::pattern::BIT_PATTERN_31;
use crate::pyramid::{Pyramid, cv_round, cv_round_small, scale_factors};

/// ORB-SLAM2's `EDGE_THRESHOLD`.
pub const EDGE_THRESHOLD: i32 = 19;
/// Patch size of orientation and descriptor.
pub const PATCH_SIZE: i32 = 31;
/// Half the patch size (the orientation radius).
pub const HALF_PATCH_SIZE: i32 = 15;
/// ORB-SLAM2's FAST cell size in pixels.
const CELL: f32 = 30.0;

/// A 256-bit ORB descriptor.
pub type Descriptor = [u8; 32];

/// Hamming distance of two descriptors.
#[inline]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    let mut d = 0;
    for i in 0..4 {
        let x = u64::from_le_bytes(a[i * 8..i * 8 + 8].try_into().expect("8 bytes"));
        let y = u64::from_le_bytes(b[i * 8..i * 8 + 8].try_into().expect("8 bytes"));
        d += (x ^ y).count_ones();
    }
    d
}

/// Extractor settings (ORB-SLAM2's `ORBextractor.*` settings plus the ROI densification).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OrbConfig {
    /// Total feature budget of the normal extraction (ORB-SLAM2 `nFeatures`).
    pub n_features: usize,
    /// Scale between pyramid levels (`scaleFactor`).
    pub scale_factor: f32,
    /// Number of pyramid levels (`nLevels`).
    pub n_levels: usize,
    /// Initial FAST threshold (`iniThFAST`).
    pub ini_th_fast: u8,
    /// Fallback FAST threshold for cells where the initial one finds nothing (`minThFAST`).
    pub min_th_fast: u8,
    /// ROI densification: initial FAST threshold inside vehicle ROIs.
    pub roi_ini_th_fast: u8,
    /// ROI densification: fallback FAST threshold inside vehicle ROIs.
    pub roi_min_th_fast: u8,
    /// ROI densification: FAST cell size in level pixels inside ROIs.
    pub roi_cell: u32,
    /// ROI densification: keypoints per 1000 square pixels of ROI (level 0), before clamping.
    pub roi_density_per_kpx: f32,
    /// ROI densification: minimum budget of one ROI.
    pub roi_min_features: usize,
    /// ROI densification: maximum budget of one ROI.
    pub roi_max_features: usize,
    /// ROI densification: a new ROI corner closer than this (level pixels, Chebyshev) to a
    /// keypoint of the same level already extracted is a duplicate and dropped.
    pub roi_duplicate_radius: u32,
}

impl OrbConfig {
    /// ORB-SLAM2's KITTI settings (`KITTI00-02.yaml`): 2000 features, 1.2, 8 levels, FAST 20/7;
    /// ROI densification at FAST 7/3.
    pub fn kitti() -> Self {
        Self {
            n_features: 2000,
            scale_factor: 1.2,
            n_levels: 8,
            ini_th_fast: 20,
            min_th_fast: 7,
            roi_ini_th_fast: 7,
            roi_min_th_fast: 3,
            roi_cell: 20,
            roi_density_per_kpx: 20.0,
            roi_min_features: 30,
            roi_max_features: 600,
            roi_duplicate_radius: 1,
        }
    }

    /// Checks the settings; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.n_levels == 0 || self.n_levels > 32 {
            return Err(format!("n_levels must be in 1..=32, got {}", self.n_levels));
        }
        if !(self.scale_factor > 1.0 && self.scale_factor.is_finite()) {
            return Err(format!(
                "scale_factor must be > 1, got {}",
                self.scale_factor
            ));
        }
        for (name, v) in [
            ("ini_th_fast", self.ini_th_fast),
            ("min_th_fast", self.min_th_fast),
            ("roi_ini_th_fast", self.roi_ini_th_fast),
            ("roi_min_th_fast", self.roi_min_th_fast),
        ] {
            if v == 0 {
                return Err(format!("{name} must be >= 1"));
            }
        }
        if self.roi_cell < 8 {
            return Err(format!("roi_cell must be >= 8, got {}", self.roi_cell));
        }
        if !(self.roi_density_per_kpx >= 0.0 && self.roi_density_per_kpx.is_finite()) {
            return Err("roi_density_per_kpx must be finite and >= 0".into());
        }
        Ok(())
    }
}

impl Default for OrbConfig {
    fn default() -> Self {
        Self::kitti()
    }
}

/// An ORB keypoint (OpenCV `KeyPoint` fields as ORB-SLAM2 fills them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyPoint {
    /// Column at level 0 (level column times the level scale).
    pub x: f32,
    /// Row at level 0.
    pub y: f32,
    /// Pyramid level.
    pub octave: u8,
    /// Orientation in degrees, `[0, 360)`.
    pub angle: f32,
    /// FAST score.
    pub response: f32,
    /// Patch diameter at level 0, `(int)(31 * scale)`.
    pub size: f32,
    /// Column in the level image.
    pub level_x: u16,
    /// Row in the level image.
    pub level_y: u16,
    /// Whether the ROI densification produced it.
    pub from_roi: bool,
}

/// Keypoints with descriptors (parallel vectors).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OrbFeatures {
    /// Keypoints.
    pub keypoints: Vec<KeyPoint>,
    /// Descriptors, one per keypoint.
    pub descriptors: Vec<Descriptor>,
}

/// A rectangular region of interest in level-0 pixels, `[x_min, x_max] x [y_min, y_max]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Roi {
    /// Left column.
    pub x_min: f32,
    /// Top row.
    pub y_min: f32,
    /// Right column.
    pub x_max: f32,
    /// Bottom row.
    pub y_max: f32,
}

impl Roi {
    /// Area in square pixels (0 for empty or inverted boxes).
    pub fn area(&self) -> f32 {
        (self.x_max - self.x_min).max(0.0) * (self.y_max - self.y_min).max(0.0)
    }

    /// Whether a point is inside (inclusive).
    pub fn contains(&self, x: f32, y: f32) -> bool {
        x >= self.x_min && x <= self.x_max && y >= self.y_min && y <= self.y_max
    }
}

/// One ROI's rectangle on one pyramid level (level pixels, `[x0, x1) x [y0, y1)`) and the
/// ROI's budget on that level.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RoiRect {
    /// Pyramid level.
    pub level: usize,
    /// Left column.
    pub x0: i32,
    /// Top row.
    pub y0: i32,
    /// Right column (exclusive).
    pub x1: i32,
    /// Bottom row (exclusive).
    pub y1: i32,
    /// Keypoints the quadtree keeps at most on this level.
    pub budget: usize,
}

/// What [`OrbExtractor::extract_level`] produces for one level.
#[derive(Clone, Debug)]
pub struct LevelFeatures {
    /// Normal keypoints of the level (quadtree order).
    pub keypoints: Vec<KeyPoint>,
    /// Their descriptors.
    pub descriptors: Vec<Descriptor>,
    /// ROI keypoints of the level, per ROI plan.
    pub roi_keypoints: Vec<Vec<KeyPoint>>,
    /// Their descriptors, per ROI plan.
    pub roi_descriptors: Vec<Vec<Descriptor>>,
    /// The blurred level (descriptors are sampled on it).
    pub blurred: GreyImage,
}

/// Concatenates per-level, per-plan lists into ROI-major order (plan by plan, each plan's
/// levels ascending): the order [`OrbExtractor::detect_rois`] returns.
pub fn merge_roi_levels<T, I>(n_plans: usize, per_level: impl Iterator<Item = I>) -> Vec<T>
where
    I: Iterator<Item = Vec<T>>,
{
    let mut by_plan: Vec<Vec<Vec<T>>> = (0..n_plans).map(|_| Vec::new()).collect();
    for level in per_level {
        for (p, v) in level.enumerate() {
            by_plan[p].push(v);
        }
    }
    by_plan.into_iter().flatten().flatten().collect()
}

/// The ORB extractor with its precomputed tables.
#[derive(Clone, Debug)]
pub struct OrbExtractor {
    config: OrbConfig,
    scales: Vec<f32>,
    features_per_level: Vec<usize>,
    umax: [i32; (HALF_PATCH_SIZE + 1) as usize],
    /// Orientation moment weights per circle row (see `moment_weights`).
    weights: ([[i16; 32]; 16], [[i16; 32]; 16]),
}

/// ORB-SLAM2's `mnFeaturesPerLevel`: `n * (1 - 1/f) / (1 - (1/f)^levels)` at level 0, times
/// `1/f` per level, rounded, the last level taking the remainder.
pub fn features_per_level(n: usize, scale_factor: f32, n_levels: usize) -> Vec<usize> {
    let factor = 1.0f32 / scale_factor;
    let mut desired =
        n as f32 * (1.0 - factor) / (1.0 - (factor as f64).powf(n_levels as f64) as f32);
    let mut out = vec![0usize; n_levels];
    let mut sum = 0usize;
    for level in 0..n_levels.saturating_sub(1) {
        out[level] = cv_round(desired).max(0) as usize;
        sum += out[level];
        desired *= factor;
    }
    out[n_levels - 1] = n.saturating_sub(sum);
    out
}

/// OpenCV's `fastAtan2`: degrees in `[0, 360)`, polynomial approximation (error about 0.3 deg).
pub fn fast_atan2(y: f32, x: f32) -> f32 {
    const R2D: f32 = (180.0 / std::f64::consts::PI) as f32;
    let p1 = 0.999_787_9_f32 * R2D;
    let p3 = -0.325_808_4_f32 * R2D;
    let p5 = 0.155_578_65_f32 * R2D;
    let p7 = -0.044_326_556_f32 * R2D;
    let ax = x.abs();
    let ay = y.abs();
    let eps = f64::EPSILON as f32;
    let mut a = if ax >= ay {
        let c = ay / (ax + eps);
        let c2 = c * c;
        (((p7 * c2 + p5) * c2 + p3) * c2 + p1) * c
    } else {
        let c = ax / (ay + eps);
        let c2 = c * c;
        90.0 - (((p7 * c2 + p5) * c2 + p3) * c2 + p1) * c
    };
    if x < 0.0 {
        a = 180.0 - a;
    }
    if y < 0.0 {
        a = 360.0 - a;
    }
    a
}

/// The rows of the level grid ORB-SLAM2 scans and the usable region of a level.
struct LevelGeometry {
    min_x: i32,
    min_y: i32,
    max_x: i32,
    max_y: i32,
}

fn level_geometry(img: &GreyImage) -> Option<LevelGeometry> {
    let min_x = EDGE_THRESHOLD - 3;
    let min_y = min_x;
    let max_x = img.width as i32 - EDGE_THRESHOLD + 3;
    let max_y = img.height as i32 - EDGE_THRESHOLD + 3;
    (max_x > min_x && max_y > min_y).then_some(LevelGeometry {
        min_x,
        min_y,
        max_x,
        max_y,
    })
}

/// FAST over the cells of a region as ORB-SLAM2's `ComputeKeyPointsOctTree` lays them out:
/// `nCols = width / W` cells of `ceil(width / nCols)` pixels (plus 6 of overlap), the initial
/// threshold first and the fallback where a cell is empty. `map` holds the scores over the
/// region, exact from `map.threshold <= ini_th` up (scores do not depend on the threshold, so
/// one map serves every cell); where the fallback is below `map.threshold`, the cell's scores
/// are recomputed at the fallback (textured images rarely need it).
#[allow(clippy::too_many_arguments)]
fn detect_cells(
    img: &GreyImage,
    map: &ScoreMap,
    min_x: i32,
    min_y: i32,
    max_x: i32,
    max_y: i32,
    cell: f32,
    ini_th: u8,
    min_th: u8,
) -> Vec<Corner> {
    let width = (max_x - min_x) as f32;
    let height = (max_y - min_y) as f32;
    let n_cols = ((width / cell) as i32).max(1);
    let n_rows = ((height / cell) as i32).max(1);
    let w_cell = (width / n_cols as f32).ceil() as i32;
    let h_cell = (height / n_rows as f32).ceil() as i32;
    let mut out = Vec::new();
    for i in 0..n_rows {
        let ini_y = (min_y + i * h_cell) as f32;
        let mut max_yc = ini_y + h_cell as f32 + 6.0;
        if ini_y >= (max_y - 3) as f32 {
            continue;
        }
        if max_yc > max_y as f32 {
            max_yc = max_y as f32;
        }
        for j in 0..n_cols {
            let ini_x = (min_x + j * w_cell) as f32;
            let mut max_xc = ini_x + w_cell as f32 + 6.0;
            if ini_x >= (max_x - 6) as f32 {
                continue;
            }
            if max_xc > max_x as f32 {
                max_xc = max_x as f32;
            }
            let (x0, y0, x1, y1) = (
                ini_x as usize,
                ini_y as usize,
                max_xc as usize,
                max_yc as usize,
            );
            let before = out.len();
            detect_in_cell(map, x0, y0, x1, y1, ini_th, &mut out);
            if out.len() == before && min_th < ini_th {
                if map.exact_over(min_th, x0, y0, x1, y1) {
                    detect_in_cell(map, x0, y0, x1, y1, min_th, &mut out);
                } else {
                    let fallback = score_map(img, x0, y0, x1, y1, min_th);
                    detect_in_cell(&fallback, x0, y0, x1, y1, min_th, &mut out);
                }
            }
        }
    }
    out
}

/// Occupied pixels of one level inside a bounding box (`[x0, x1) x [y0, y1)`).
struct Occupancy {
    x0: i32,
    y0: i32,
    x1: i32,
    y1: i32,
    cells: Vec<bool>,
}

impl Occupancy {
    fn empty() -> Self {
        Self {
            x0: i32::MAX,
            y0: i32::MAX,
            x1: i32::MIN,
            y1: i32::MIN,
            cells: Vec::new(),
        }
    }

    fn include(&mut self, x0: i32, y0: i32, x1: i32, y1: i32) {
        self.x0 = self.x0.min(x0);
        self.y0 = self.y0.min(y0);
        self.x1 = self.x1.max(x1);
        self.y1 = self.y1.max(y1);
    }

    fn allocate(&mut self) {
        if self.x1 > self.x0 && self.y1 > self.y0 {
            self.cells = vec![false; ((self.x1 - self.x0) * (self.y1 - self.y0)) as usize];
        } else {
            *self = Self::empty();
        }
    }

    /// Marks the pixels within Chebyshev distance `r` of `(x, y)` (clipped to the box).
    fn mark(&mut self, x: i32, y: i32, r: i32) {
        let w = self.x1 - self.x0;
        for yy in (y - r).max(self.y0)..=(y + r).min(self.y1 - 1) {
            for xx in (x - r).max(self.x0)..=(x + r).min(self.x1 - 1) {
                self.cells[((yy - self.y0) * w + xx - self.x0) as usize] = true;
            }
        }
    }

    fn is_taken(&self, x: i32, y: i32) -> bool {
        x >= self.x0
            && x < self.x1
            && y >= self.y0
            && y < self.y1
            && self.cells[((y - self.y0) * (self.x1 - self.x0) + x - self.x0) as usize]
    }
}

impl OrbExtractor {
    /// A new extractor; panics never, invalid settings are an error naming the field.
    pub fn new(config: OrbConfig) -> Result<Self, crate::VisionError> {
        config.validate().map_err(crate::VisionError::Config)?;
        let scales = scale_factors(config.scale_factor, config.n_levels);
        let features_per_level =
            features_per_level(config.n_features, config.scale_factor, config.n_levels);
        // Circular patch row ends (ORB-SLAM2's `umax`).
        let mut umax = [0i32; (HALF_PATCH_SIZE + 1) as usize];
        let hp = HALF_PATCH_SIZE as f64;
        let vmax = (hp * 2f64.sqrt() / 2.0 + 1.0).floor() as i32;
        let vmin = (hp * 2f64.sqrt() / 2.0).ceil() as i32;
        for v in 0..=vmax {
            umax[v as usize] = ((hp * hp - (v * v) as f64).sqrt()).round_ties_even() as i32;
        }
        let mut v0 = 0usize;
        let mut v = HALF_PATCH_SIZE;
        while v >= vmin {
            while umax[v0] == umax[v0 + 1] {
                v0 += 1;
            }
            umax[v as usize] = v0 as i32;
            v0 += 1;
            v -= 1;
        }
        let mut weights = ([[0i16; 32]; 16], [[0i16; 32]; 16]);
        for v in 0..16 {
            for k in 0..32 {
                let u = k as i32 - 16;
                if u.abs() <= umax[v] {
                    weights.0[v][k] = u as i16;
                    weights.1[v][k] = 1;
                }
            }
        }
        Ok(Self {
            config,
            scales,
            features_per_level,
            umax,
            weights,
        })
    }

    /// The settings.
    pub fn config(&self) -> &OrbConfig {
        &self.config
    }

    /// Per-level scale factors.
    pub fn scales(&self) -> &[f32] {
        &self.scales
    }

    /// Per-level feature budget of the normal extraction.
    pub fn features_per_level(&self) -> &[usize] {
        &self.features_per_level
    }

    /// Builds the image pyramid (and its blurred copy) for this extractor's levels.
    pub fn pyramid(&self, img: &GreyImage) -> Pyramid {
        Pyramid::build(img, &self.scales)
    }

    /// ORB-SLAM2's `operator()`: keypoints and descriptors of an image, ordered by level.
    pub fn extract(&self, img: &GreyImage) -> OrbFeatures {
        let pyr = self.pyramid(img);
        let kps = self.detect(&pyr);
        self.describe(&pyr, kps)
    }

    /// FAST score maps of every level over its detection region (16 pixels inside the border),
    /// exact for scores at or above the initial threshold `ini_th_fast`: what
    /// [`detect_with_maps`](Self::detect_with_maps) and
    /// [`detect_rois_with_maps`](Self::detect_rois_with_maps) read (they recompute where they
    /// need lower thresholds). Levels too small for ORB have an empty map.
    pub fn score_maps(&self, pyr: &Pyramid) -> Vec<ScoreMap> {
        pyr.levels
            .iter()
            .map(|img| match level_geometry(img) {
                Some(g) => score_map(
                    img,
                    g.min_x as usize,
                    g.min_y as usize,
                    g.max_x as usize,
                    g.max_y as usize,
                    self.config.min_th_fast.min(self.config.ini_th_fast),
                ),
                None => score_map(img, 0, 0, 0, 0, self.config.ini_th_fast),
            })
            .collect()
    }

    /// Normal keypoint detection (`ComputeKeyPointsOctTree`), with orientation, ordered by level.
    pub fn detect(&self, pyr: &Pyramid) -> Vec<KeyPoint> {
        self.detect_with_maps(pyr, &self.score_maps(pyr))
    }

    /// [`detect`](Self::detect) on precomputed [`score_maps`](Self::score_maps).
    pub fn detect_with_maps(&self, pyr: &Pyramid, maps: &[ScoreMap]) -> Vec<KeyPoint> {
        let corners = self.select_corners(pyr, maps);
        self.orient(pyr, &corners)
    }

    /// The corners the per-level cells and quadtree keep (before orientation), per level.
    pub(crate) fn select_corners(&self, pyr: &Pyramid, maps: &[ScoreMap]) -> Vec<Vec<Corner>> {
        let mut out = Vec::with_capacity(pyr.levels.len());
        for (level, img) in pyr.levels.iter().enumerate() {
            let Some(g) = level_geometry(img) else {
                break;
            };
            let corners = detect_cells(
                img,
                &maps[level],
                g.min_x,
                g.min_y,
                g.max_x,
                g.max_y,
                CELL,
                self.config.ini_th_fast,
                self.config.min_th_fast,
            );
            out.push(distribute_octree(
                &corners,
                g.min_x,
                g.max_x,
                g.min_y,
                g.max_y,
                self.features_per_level[level],
            ));
        }
        out
    }

    /// Keypoints (with orientation) of per-level corners, ordered by level.
    pub(crate) fn orient(&self, pyr: &Pyramid, corners: &[Vec<Corner>]) -> Vec<KeyPoint> {
        let mut all = Vec::with_capacity(corners.iter().map(Vec::len).sum());
        for (level, cs) in corners.iter().enumerate() {
            let img = &pyr.levels[level];
            all.extend(cs.iter().map(|&c| self.make_keypoint(img, level, c, false)));
        }
        all
    }

    fn make_keypoint(&self, img: &GreyImage, level: usize, c: Corner, from_roi: bool) -> KeyPoint {
        let scale = self.scales[level];
        KeyPoint {
            x: c.x as f32 * scale,
            y: c.y as f32 * scale,
            octave: level as u8,
            angle: self.ic_angle(img, c.x as i32, c.y as i32),
            response: c.score as f32,
            size: ((PATCH_SIZE as f32 * scale) as i32) as f32,
            level_x: c.x as u16,
            level_y: c.y as u16,
            from_roi,
        }
    }

    /// Semantic ROI densification: re-extracts inside each ROI with the ROI thresholds and a
    /// per-ROI budget spread by a quadtree over the ROI, dropping corners that duplicate
    /// `existing` keypoints or earlier ROIs' keypoints. Returns only the new keypoints.
    pub fn detect_rois(&self, pyr: &Pyramid, rois: &[Roi], existing: &[KeyPoint]) -> Vec<KeyPoint> {
        if rois.is_empty() {
            return Vec::new();
        }
        self.detect_rois_with_maps(pyr, &self.score_maps(pyr), rois, existing)
    }

    /// [`detect_rois`](Self::detect_rois) on precomputed [`score_maps`](Self::score_maps).
    pub fn detect_rois_with_maps(
        &self,
        pyr: &Pyramid,
        maps: &[ScoreMap],
        rois: &[Roi],
        existing: &[KeyPoint],
    ) -> Vec<KeyPoint> {
        let plans = self.roi_plans(&pyr.levels, rois);
        let per_level: Vec<Vec<Vec<KeyPoint>>> = (0..pyr.levels.len())
            .map(|level| {
                let at_level = existing.iter().filter(|kp| kp.octave as usize == level);
                self.roi_level(&pyr.levels[level], &maps[level], level, &plans, at_level)
            })
            .collect();
        merge_roi_levels(plans.len(), per_level.into_iter().map(|v| v.into_iter()))
    }

    /// The ROI rectangles of every usable ROI, per ROI (in ROI order) and level (ascending):
    /// the ROI clipped to each level's detection region where it spans at least 16 pixels,
    /// with the ROI's budget (`roi_density_per_kpx` of its area, clamped) split over its levels
    /// as the normal budget is over the pyramid. Depends on the level sizes only.
    pub fn roi_plans(&self, levels: &[GreyImage], rois: &[Roi]) -> Vec<Vec<RoiRect>> {
        let mut plans = Vec::new();
        for roi in rois {
            let area = roi.area();
            if area <= 0.0 || !area.is_finite() {
                continue;
            }
            let budget = ((area / 1000.0 * self.config.roi_density_per_kpx).round() as usize)
                .clamp(self.config.roi_min_features, self.config.roi_max_features);
            let mut rects = Vec::new();
            for (level, img) in levels.iter().enumerate() {
                let Some(g) = level_geometry(img) else {
                    break;
                };
                let s = self.scales[level];
                let x0 = ((roi.x_min / s).floor() as i32).max(g.min_x);
                let y0 = ((roi.y_min / s).floor() as i32).max(g.min_y);
                let x1 = ((roi.x_max / s).ceil() as i32 + 1).min(g.max_x);
                let y1 = ((roi.y_max / s).ceil() as i32 + 1).min(g.max_y);
                if x1 - x0 >= 16 && y1 - y0 >= 16 {
                    rects.push(RoiRect {
                        level,
                        x0,
                        y0,
                        x1,
                        y1,
                        budget: 0,
                    });
                }
            }
            if !rects.is_empty() {
                let per_level = features_per_level(budget, self.config.scale_factor, rects.len());
                for (r, n) in rects.iter_mut().zip(per_level) {
                    r.budget = n;
                }
                plans.push(rects);
            }
        }
        plans
    }

    /// ROI densification on one level: for each plan (in order) with a rectangle on `level`,
    /// the new keypoints of that rectangle (empty where the plan has none). Duplicates of
    /// `existing` (the level's normal keypoints) and of earlier plans' keypoints are dropped.
    /// Levels are independent of each other, so they can run in any order or in parallel.
    pub fn roi_level<'k>(
        &self,
        img: &GreyImage,
        map: &ScoreMap,
        level: usize,
        plans: &[Vec<RoiRect>],
        existing: impl Iterator<Item = &'k KeyPoint>,
    ) -> Vec<Vec<KeyPoint>> {
        let rects: Vec<Option<RoiRect>> = plans
            .iter()
            .map(|p| p.iter().find(|r| r.level == level).copied())
            .collect();
        let mut out: Vec<Vec<KeyPoint>> = vec![Vec::new(); plans.len()];
        if rects.iter().all(Option::is_none) {
            return out;
        }
        // Occupancy for duplicate suppression, over the bounding box of the level's ROI
        // rectangles (every queried corner lies inside one; marks outside cannot matter).
        let mut taken = Occupancy::empty();
        for r in rects.iter().flatten() {
            taken.include(r.x0, r.y0, r.x1, r.y1);
        }
        taken.allocate();
        let r = self.config.roi_duplicate_radius as i32;
        for kp in existing {
            taken.mark(kp.level_x as i32, kp.level_y as i32, r);
        }
        // The level map serves if it is exact at the ROI thresholds; otherwise one map of the
        // ROI rectangle at the lower of them.
        let roi_th = self.config.roi_ini_th_fast.min(self.config.roi_min_th_fast);
        for (slot, rect) in out.iter_mut().zip(&rects) {
            let Some(&RoiRect {
                x0,
                y0,
                x1,
                y1,
                budget,
                ..
            }) = rect.as_ref()
            else {
                continue;
            };
            let own;
            let map = if map.exact_over(roi_th, x0 as usize, y0 as usize, x1 as usize, y1 as usize)
            {
                map
            } else {
                own = score_map(
                    img,
                    x0 as usize,
                    y0 as usize,
                    x1 as usize,
                    y1 as usize,
                    roi_th,
                );
                &own
            };
            let corners = detect_cells(
                img,
                map,
                x0,
                y0,
                x1,
                y1,
                self.config.roi_cell as f32,
                self.config.roi_ini_th_fast,
                self.config.roi_min_th_fast,
            );
            let fresh: Vec<Corner> = corners
                .into_iter()
                .filter(|c| !taken.is_taken(c.x as i32, c.y as i32))
                .collect();
            let kept = distribute_octree(&fresh, x0, x1, y0, y1, budget);
            slot.reserve(kept.len());
            for c in kept {
                taken.mark(c.x as i32, c.y as i32, r);
                slot.push(self.make_keypoint(img, level, c, true));
            }
        }
        out
    }

    /// Everything of one pyramid level: the FAST map, the normal keypoints (cells, quadtree,
    /// orientation), the ROI keypoints of every plan on this level ([`roi_level`](Self::roi_level)),
    /// the blurred level and the descriptors of all of them. `levels` is the whole pyramid
    /// (a level past one too small for ORB has no keypoints, as in [`detect`](Self::detect)).
    /// Levels are independent of each other: [`crate::frontend`] runs them on a work list.
    pub fn extract_level(
        &self,
        levels: &[GreyImage],
        level: usize,
        plans: &[Vec<RoiRect>],
    ) -> LevelFeatures {
        let img = &levels[level];
        let blurred = crate::pyramid::gaussian_blur_7x7(img);
        let usable = levels[..=level].iter().all(|l| level_geometry(l).is_some());
        let mut out = LevelFeatures {
            keypoints: Vec::new(),
            descriptors: Vec::new(),
            roi_keypoints: vec![Vec::new(); plans.len()],
            roi_descriptors: vec![Vec::new(); plans.len()],
            blurred: GreyImage::new(0, 0),
        };
        if usable {
            let g = level_geometry(img).expect("usable level");
            // One map for the level and its ROI rectangles (exact down to the ROI threshold
            // there), instead of a second map per rectangle.
            let low: Vec<[usize; 4]> = plans
                .iter()
                .flat_map(|p| p.iter().filter(|r| r.level == level))
                .map(|r| [r.x0 as usize, r.y0 as usize, r.x1 as usize, r.y1 as usize])
                .collect();
            let map = score_map_regions(
                img,
                g.min_x as usize,
                g.min_y as usize,
                g.max_x as usize,
                g.max_y as usize,
                self.config.min_th_fast.min(self.config.ini_th_fast),
                &low,
                self.config.roi_ini_th_fast.min(self.config.roi_min_th_fast),
            );
            let corners = detect_cells(
                img,
                &map,
                g.min_x,
                g.min_y,
                g.max_x,
                g.max_y,
                CELL,
                self.config.ini_th_fast,
                self.config.min_th_fast,
            );
            let kept = distribute_octree(
                &corners,
                g.min_x,
                g.max_x,
                g.min_y,
                g.max_y,
                self.features_per_level[level],
            );
            out.keypoints = kept
                .iter()
                .map(|&c| self.make_keypoint(img, level, c, false))
                .collect();
            out.roi_keypoints = self.roi_level(img, &map, level, plans, out.keypoints.iter());
        }
        let describe = |kps: &[KeyPoint]| -> Vec<Descriptor> {
            kps.iter()
                .map(|kp| compute_descriptor(&blurred, kp))
                .collect()
        };
        out.descriptors = describe(&out.keypoints);
        out.roi_descriptors = out.roi_keypoints.iter().map(|k| describe(k)).collect();
        out.blurred = blurred;
        out
    }

    /// Intensity-centroid orientation (`IC_Angle`) at a level pixel, degrees.
    fn ic_angle(&self, img: &GreyImage, x: i32, y: i32) -> f32 {
        let stride = img.stride as usize;
        let (xu, yu) = (x as usize, y as usize);
        let hp = HALF_PATCH_SIZE as usize;
        let d = &img.data;
        // Fixed 32-pixel rows `x - 16 ..= x + 15` with per-row weights that are zero outside
        // the circle (vectorises; integer sums, so the same moments as row by row).
        if xu >= 16 && xu + 16 <= img.width as usize && yu >= hp && yu + hp < img.height as usize {
            let (wu, wm) = self.moment_weights();
            let row = |yy: usize| -> &[u8; 32] {
                d[yy * stride + xu - 16..yy * stride + xu + 16]
                    .try_into()
                    .expect("32 pixels")
            };
            let zero = [0u8; 32];
            let (mut m10, _) = row_moments(row(yu), &zero, &wu[0], &wm[0]);
            let mut m01 = 0i32;
            for v in 1..=hp {
                let (m, v_sum) = row_moments(row(yu + v), row(yu - v), &wu[v], &wm[v]);
                m10 += m;
                m01 += v as i32 * v_sum;
            }
            return fast_atan2(m01 as f32, m10 as f32);
        }
        // Column weights -15..=15; a row of half-width `dd` uses the middle `2 dd + 1`.
        const W: [i16; 31] = {
            let mut w = [0i16; 31];
            let mut k = 0;
            while k < 31 {
                w[k] = k as i16 - 15;
                k += 1;
            }
            w
        };
        let (x, y) = (xu, yu);
        let row = |yy: usize, half: usize| &d[yy * stride + x - half..yy * stride + x + half + 1];
        let mut m10: i32 = row(y, hp)
            .iter()
            .zip(&W)
            .map(|(&p, &w)| w as i32 * p as i32)
            .sum();
        let mut m01 = 0i32;
        for v in 1..=hp {
            let dd = self.umax[v] as usize;
            let (up, dn) = (row(y + v, dd), row(y - v, dd));
            let w = &W[15 - dd..15 + dd + 1];
            let mut v_sum = 0i32;
            let mut m = 0i32;
            for ((&plus, &minus), &wk) in up.iter().zip(dn).zip(w) {
                v_sum += plus as i32 - minus as i32;
                m += wk as i32 * (plus as i16 + minus as i16) as i32;
            }
            m10 += m;
            m01 += v as i32 * v_sum;
        }
        fast_atan2(m01 as f32, m10 as f32)
    }

    /// Per circle row `v` (0..=15) of the orientation patch, over the 32 columns `-16..=15`:
    /// the column `u` inside the row's half-width `umax[v]` (else 0), and 1 inside (else 0).
    fn moment_weights(&self) -> &([[i16; 32]; 16], [[i16; 32]; 16]) {
        &self.weights
    }

    /// Steered rBRIEF descriptors on the blurred levels; returns keypoints and descriptors in
    /// the given order.
    pub fn describe(&self, pyr: &Pyramid, keypoints: Vec<KeyPoint>) -> OrbFeatures {
        let descriptors = keypoints
            .iter()
            .map(|kp| compute_descriptor(&pyr.blurred[kp.octave as usize], kp))
            .collect();
        OrbFeatures {
            keypoints,
            descriptors,
        }
    }
}

/// One pair of orientation rows `+v` and `-v` over 32 lanes: `sum (up + dn) wu` (the row's
/// `m10` share) and `sum (up - dn) wm` (its `m01 / v`), in `pmaddwd` lanes; its own function:
/// inlined into the row loop it did not vectorise.
#[inline(never)]
fn row_moments(up: &[u8; 32], dn: &[u8; 32], wu: &[i16; 32], wm: &[i16; 32]) -> (i32, i32) {
    let (mut m, mut s) = (0i32, 0i32);
    for k in 0..32 {
        // up + dn <= 510 and |wu| <= 15: the product fits i16 lanes' pmaddwd.
        m += (up[k] as i16 + dn[k] as i16) as i32 * wu[k] as i32;
        s += (up[k] as i16 - dn[k] as i16) as i32 * wm[k] as i32;
    }
    (m, s)
}

/// The 512 pattern points as `f32` columns (x, y), point `2 i` and `2 i + 1` of test `i`.
fn pattern_points() -> &'static ([f32; 512], [f32; 512]) {
    static POINTS: std::sync::OnceLock<([f32; 512], [f32; 512])> = std::sync::OnceLock::new();
    POINTS.get_or_init(|| {
        let mut px = [0f32; 512];
        let mut py = [0f32; 512];
        for (i, p) in BIT_PATTERN_31.iter().enumerate() {
            px[2 * i] = p[0] as f32;
            py[2 * i] = p[1] as f32;
            px[2 * i + 1] = p[2] as f32;
            py[2 * i + 1] = p[3] as f32;
        }
        (px, py)
    })
}

/// `computeOrbDescriptor`: the 256 tests of the learned pattern rotated by the keypoint angle,
/// sampled at `cvRound` of the rotated offsets around the keypoint's level pixel.
pub fn compute_descriptor(img: &GreyImage, kp: &KeyPoint) -> Descriptor {
    let factor_pi = (std::f64::consts::PI / 180.0) as f32;
    let angle = kp.angle * factor_pi;
    let (a, b) = (angle.cos(), angle.sin());
    let stride = img.stride as isize;
    let (x, y) = (kp.level_x as isize, kp.level_y as isize);
    let (w, h) = (img.width as isize, img.height as isize);
    let data = &img.data;
    // Rotated offsets of the 512 sample points: |offset| <= 13 * sqrt(2) < 18.5, so keypoints
    // 19 px inside the level (all of ORB-SLAM2's) need no bounds handling; others are clamped.
    let (px, py) = pattern_points();
    let mut idx = [0u32; 512];
    if x >= 19 && y >= 19 && x + 19 < w && y + 19 < h && stride < 1 << 17 {
        // Offsets in f32: the rounded rows and columns are small integers and
        // |dy * stride + dx| < 19 * 2^17 < 2^22, so every step is exact, and the final
        // conversion reads the integer from the mantissa (no saturating cast, vectorises).
        const MAGIC: f32 = 12_582_912.0;
        let c = (y * stride + x) as i32;
        let st = stride as f32;
        for k in 0..512 {
            let dy = (px[k] * b + py[k] * a + MAGIC) - MAGIC;
            let dx = (px[k] * a - py[k] * b + MAGIC) - MAGIC;
            idx[k] = (c + cv_round_small(dy * st + dx)) as u32;
        }
    } else {
        for k in 0..512 {
            let dy = cv_round_small(px[k] * b + py[k] * a) as isize;
            let dx = cv_round_small(px[k] * a - py[k] * b) as isize;
            let yy = (y + dy).clamp(0, h - 1);
            let xx = (x + dx).clamp(0, w - 1);
            idx[k] = (yy * stride + xx) as u32;
        }
    }
    let mut desc = [0u8; 32];
    for (i, byte) in desc.iter_mut().enumerate() {
        let mut val = 0u8;
        for bit in 0..8 {
            let k = 2 * (i * 8 + bit);
            val |= ((data[idx[k] as usize] < data[idx[k + 1] as usize]) as u8) << bit;
        }
        *byte = val;
    }
    desc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_level_budget_matches_orbslam2() {
        let f = features_per_level(2000, 1.2, 8);
        assert_eq!(f.iter().sum::<usize>(), 2000);
        // Independent f64 evaluation of n * (1 - 1/f) / (1 - f^-L) * f^-i.
        let l0 = 2000.0 * (1.0 - 1.0 / 1.2f64) / (1.0 - 1.2f64.powi(-8));
        for (i, &n) in f.iter().enumerate().take(7) {
            let expect = l0 * 1.2f64.powi(-(i as i32));
            assert!(
                (n as f64 - expect).abs() <= 0.5 + 1e-3,
                "level {i}: {n} vs {expect}"
            );
        }
        assert!(f.windows(2).all(|w| w[0] >= w[1]));
    }

    #[test]
    fn umax_is_symmetric_circle() {
        let e = OrbExtractor::new(OrbConfig::kitti()).unwrap();
        assert_eq!(
            e.umax,
            [15, 15, 15, 15, 14, 14, 14, 13, 13, 12, 11, 10, 9, 8, 6, 3]
        );
    }

    #[test]
    fn orientation_moments_follow_the_circle_definition() {
        let e = OrbExtractor::new(OrbConfig::kitti()).unwrap();
        let (w, h) = (80u32, 60u32);
        let mut img = GreyImage::new(w, h);
        let mut s = 17u64;
        for y in 0..h {
            for x in 0..w {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                img.set(x, y, (s >> 56) as u8);
            }
        }
        // Inside (32-lane rows), and 15 px from the left border (row by row).
        for (x, y) in [
            (20, 20),
            (40, 30),
            (16, 15),
            (64, 44),
            (15, 30),
            (15, 15),
            (64, 15),
        ] {
            let (mut m10, mut m01) = (0i32, 0i32);
            for v in -15i32..=15 {
                let r = e.umax[v.unsigned_abs() as usize];
                for u in -r..=r {
                    let p = img.get((x + u) as u32, (y + v) as u32) as i32;
                    m10 += u * p;
                    m01 += v * p;
                }
            }
            assert_eq!(
                e.ic_angle(&img, x, y),
                fast_atan2(m01 as f32, m10 as f32),
                "({x},{y})"
            );
        }
    }

    #[test]
    fn fast_atan2_matches_atan2() {
        for i in 0..360 {
            let t = (i as f32 + 0.37).to_radians();
            let (y, x) = (t.sin() * 100.0, t.cos() * 100.0);
            let mut exact = y.atan2(x).to_degrees();
            if exact < 0.0 {
                exact += 360.0;
            }
            let got = fast_atan2(y, x);
            let diff = (got - exact).abs().min(360.0 - (got - exact).abs());
            assert!(diff < 0.05, "{i}: {got} vs {exact}");
        }
    }

    #[test]
    fn hamming_counts_bits() {
        let a = [0u8; 32];
        let mut b = [0u8; 32];
        b[0] = 0b1011;
        b[31] = 0x80;
        assert_eq!(hamming(&a, &b), 4);
    }
}
