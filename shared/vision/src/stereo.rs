//! Stereo matching of a rectified pair as ORB-SLAM2's `Frame::ComputeStereoMatches`.
//!
//! 1. Right keypoints are indexed by image row: a right keypoint of octave `o` at row `y` is
//!    listed in rows `floor(y - 2 s_o) ..= ceil(y + 2 s_o)`.
//! 2. For each left keypoint, the candidates in its row (truncated `y`) with octave within one of
//!    its own and `u_R` in `[u_L - bf / b, u_L]` (minimum depth = baseline) give the best Hamming
//!    distance (below `TH_HIGH = 100`, first strict minimum in right-keypoint order); it is kept
//!    when below `(TH_HIGH + TH_LOW) / 2 = 75`.
//! 3. Sub-pixel refinement at the left keypoint's level: SAD of 11x11 patches over shifts
//!    `-5..=5`, each pair of patches compared after removing their mean difference (zero-mean
//!    SAD), the rows weighted triangularly (centre row most, see `ROW_WEIGHTS`), rejecting a minimum at either end, a parabola through the three SADs around the
//!    minimum (`|delta| <= 1`), back to level 0. ORB-SLAM2 subtracts each patch's centre pixel
//!    instead: the centre pixel's noise and its intensity gradient then change the whole curve
//!    from one shift to the next. On the sim's rendered truth (highway, 30 frames) that put the
//!    spread (1.4826 MAD) of the disparity error at 0.50-0.56 px for disparities of 1-30 px,
//!    against 0.18-0.34 px with the window means, and the noise of far points' disparities is
//!    what shortened the highway trajectory (README, "Real KITTI and far depth").
//! 4. Disparity in `[0, bf / b)` (0 becomes 0.01), depth `bf / d`.
//! 5. Outliers: matches whose SAD is at least `1.5 * 1.4 * median` SAD are removed.
//!
//! Unmatched keypoints have `u_right = depth = -1`.

use nfslam_geometry::GreyImage;

use crate::orb::{OrbFeatures, hamming};
use crate::pyramid::Pyramid;

/// ORB-SLAM2's `ORBmatcher::TH_HIGH`.
pub const TH_HIGH: u32 = 100;
/// ORB-SLAM2's `ORBmatcher::TH_LOW`.
pub const TH_LOW: u32 = 50;

/// How many left keypoints each stage of the matcher kept or rejected.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct StereoStats {
    /// Left keypoints with a Hamming match below the threshold.
    pub descriptor_matches: usize,
    /// Rejected: SAD window outside the image.
    pub rejected_border: usize,
    /// Rejected: SAD minimum at the end of the search range.
    pub rejected_sad_edge: usize,
    /// Rejected: parabola offset beyond one pixel (or degenerate).
    pub rejected_parabola: usize,
    /// Rejected: disparity outside `[0, bf / b)`.
    pub rejected_disparity: usize,
    /// Removed by the median SAD outlier test.
    pub rejected_outlier: usize,
}

/// Per left keypoint: right-image column and depth (metres), `-1` when unmatched.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StereoMatches {
    /// Stage counts.
    pub stats: StereoStats,
    /// Right-image column at level 0, or -1.
    pub u_right: Vec<f32>,
    /// Depth `bf / disparity` in metres, or -1.
    pub depth: Vec<f32>,
}

impl StereoMatches {
    /// Number of matched keypoints.
    pub fn n_matched(&self) -> usize {
        self.depth.iter().filter(|&&d| d > 0.0).count()
    }
}

/// Matches left keypoints to right keypoints. `bf` is focal length times baseline (pixels
/// times metres), `baseline` in metres, `scales` the per-level scale factors.
pub fn compute_stereo_matches(
    left: &OrbFeatures,
    left_pyr: &Pyramid,
    right: &OrbFeatures,
    right_pyr: &Pyramid,
    scales: &[f32],
    bf: f32,
    baseline: f32,
) -> StereoMatches {
    compute_stereo_matches_threads(left, left_pyr, right, right_pyr, scales, bf, baseline, 1)
}

/// [`compute_stereo_matches`] with the left keypoints split over `threads` scoped threads
/// (chunks of consecutive keypoints from a shared counter; each keypoint's match depends only
/// on the right features, and the outlier test runs once over all of them, so the result does
/// not depend on `threads` or on which thread ran which chunk).
#[allow(clippy::too_many_arguments)]
pub fn compute_stereo_matches_threads(
    left: &OrbFeatures,
    left_pyr: &Pyramid,
    right: &OrbFeatures,
    right_pyr: &Pyramid,
    scales: &[f32],
    bf: f32,
    baseline: f32,
    threads: usize,
) -> StereoMatches {
    let mut cpu = [0.0; 2];
    stereo_matches_profiled(
        left, left_pyr, right, right_pyr, scales, bf, baseline, threads, &mut cpu,
    )
}

/// [`compute_stereo_matches_threads`], also reporting the thread CPU time (ms, measurement
/// only) of the parallel matching: `cpu[0]` the calling thread's, `cpu[1]` the largest helper's.
#[allow(clippy::too_many_arguments)]
pub(crate) fn stereo_matches_profiled(
    left: &OrbFeatures,
    left_pyr: &Pyramid,
    right: &OrbFeatures,
    right_pyr: &Pyramid,
    scales: &[f32],
    bf: f32,
    baseline: f32,
    threads: usize,
    cpu: &mut [f64; 2],
) -> StereoMatches {
    let n = left.keypoints.len();
    let table = RowTable::build(right, left_pyr.levels[0].height as usize, scales);
    let ctx = Ctx {
        left,
        left_levels: &left_pyr.levels,
        right,
        right_levels: &right_pyr.levels,
        scales,
        bf,
        baseline,
        counts: &table.counts,
        rows: &table.rows,
    };
    let threads = threads.clamp(1, 8).min(n.max(1));
    let parts: Vec<Part> = if threads == 1 {
        let (p, c) = crate::bench::cpu_ms(|| ctx.match_range(0, n));
        cpu[0] = c;
        vec![p]
    } else {
        let next = std::sync::atomic::AtomicUsize::new(0);
        let mut done = std::thread::scope(|s| {
            let handles: Vec<_> = (1..threads)
                .map(|_| s.spawn(|| crate::bench::cpu_ms(|| ctx.match_chunks(&next))))
                .collect();
            let (mut d, c) = crate::bench::cpu_ms(|| ctx.match_chunks(&next));
            cpu[0] = c;
            for h in handles {
                let (part, c) = h.join().expect("stereo matching thread panicked");
                cpu[1] = cpu[1].max(c);
                d.extend(part);
            }
            d
        });
        done.sort_by_key(|(c, _)| *c);
        done.into_iter().map(|(_, p)| p).collect()
    };
    finish(parts, n)
}

/// Right keypoints indexed by image row: a right keypoint of octave `o` at row `y` is listed
/// in rows `floor(y - 2 s_o) ..= ceil(y + 2 s_o)` (counting sort: right-keypoint order within
/// a row).
pub(crate) struct RowTable {
    counts: Vec<u32>,
    rows: Vec<Candidate>,
}

impl RowTable {
    /// The table of `right` for an image of `n_rows` rows.
    pub(crate) fn build(right: &OrbFeatures, n_rows: usize, scales: &[f32]) -> Self {
        let mut counts = vec![0u32; n_rows + 1];
        let row_span = |y: f32, octave: u8| -> (i64, i64) {
            let r = 2.0 * scales[octave as usize];
            (
                ((y - r).floor() as i64).max(0),
                ((y + r).ceil() as i64).min(n_rows as i64 - 1),
            )
        };
        for kp in &right.keypoints {
            let (a, b) = row_span(kp.y, kp.octave);
            for yi in a..=b {
                counts[yi as usize + 1] += 1;
            }
        }
        for i in 0..n_rows {
            counts[i + 1] += counts[i];
        }
        let mut fill = counts.clone();
        let mut rows = vec![
            Candidate {
                x: 0.0,
                index: 0,
                octave: 0
            };
            counts[n_rows] as usize
        ];
        for (ir, kp) in right.keypoints.iter().enumerate() {
            let (a, b) = row_span(kp.y, kp.octave);
            let c = Candidate {
                x: kp.x,
                index: ir as u32,
                octave: kp.octave as i32,
            };
            for yi in a..=b {
                rows[fill[yi as usize] as usize] = c;
                fill[yi as usize] += 1;
            }
        }
        Self { counts, rows }
    }
}

/// Left keypoints per chunk of [`Ctx::match_chunks`].
pub(crate) const CHUNK: usize = 96;

/// Merges the parts of consecutive keypoint ranges (in order) and runs the outlier test.
pub(crate) fn finish(parts: Vec<Part>, n: usize) -> StereoMatches {
    let mut u_right = Vec::with_capacity(n);
    let mut depth = Vec::with_capacity(n);
    let mut dist_idx: Vec<(i32, usize)> = Vec::with_capacity(n);
    let mut stats = StereoStats::default();
    for p in parts {
        u_right.extend_from_slice(&p.u_right);
        depth.extend_from_slice(&p.depth);
        dist_idx.extend_from_slice(&p.dist_idx);
        stats.descriptor_matches += p.stats.descriptor_matches;
        stats.rejected_border += p.stats.rejected_border;
        stats.rejected_sad_edge += p.stats.rejected_sad_edge;
        stats.rejected_parabola += p.stats.rejected_parabola;
        stats.rejected_disparity += p.stats.rejected_disparity;
    }
    remove_outliers(&mut dist_idx, &mut u_right, &mut depth, &mut stats);
    StereoMatches {
        stats,
        u_right,
        depth,
    }
}

/// What one range of left keypoints produces.
pub(crate) struct Part {
    u_right: Vec<f32>,
    depth: Vec<f32>,
    dist_idx: Vec<(i32, usize)>,
    stats: StereoStats,
}

/// A right keypoint as a row list holds it (what the candidate test reads, contiguous).
#[derive(Clone, Copy)]
pub(crate) struct Candidate {
    /// Column at level 0.
    x: f32,
    /// Index in the right keypoints.
    index: u32,
    /// Octave.
    octave: i32,
}

/// Shared inputs of the matching threads.
pub(crate) struct Ctx<'a> {
    left: &'a OrbFeatures,
    left_levels: &'a [GreyImage],
    right: &'a OrbFeatures,
    right_levels: &'a [GreyImage],
    scales: &'a [f32],
    bf: f32,
    baseline: f32,
    counts: &'a [u32],
    rows: &'a [Candidate],
}

impl<'a> Ctx<'a> {
    /// The matching inputs; `table` is [`RowTable::build`] of `right`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        left: &'a OrbFeatures,
        left_levels: &'a [GreyImage],
        right: &'a OrbFeatures,
        right_levels: &'a [GreyImage],
        scales: &'a [f32],
        bf: f32,
        baseline: f32,
        table: &'a RowTable,
    ) -> Self {
        Self {
            left,
            left_levels,
            right,
            right_levels,
            scales,
            bf,
            baseline,
            counts: &table.counts,
            rows: &table.rows,
        }
    }

    /// Pulls chunks of [`CHUNK`] consecutive left keypoints from `next` until none is left;
    /// returns (chunk index, part) pairs. Any number of threads may share `next`: sorted by
    /// chunk, the parts of all of them cover the keypoints in order.
    pub(crate) fn match_chunks(&self, next: &std::sync::atomic::AtomicUsize) -> Vec<(usize, Part)> {
        let n = self.left.keypoints.len();
        let n_chunks = n.div_ceil(CHUNK);
        let mut done = Vec::new();
        loop {
            let c = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if c >= n_chunks {
                break;
            }
            done.push((c, self.match_range(c * CHUNK, ((c + 1) * CHUNK).min(n))));
        }
        done
    }
}

/// Step 5: matches whose SAD is at least `1.5 * 1.4 * median` are removed.
fn remove_outliers(
    dist_idx: &mut [(i32, usize)],
    u_right: &mut [f32],
    depth: &mut [f32],
    stats: &mut StereoStats,
) {
    if dist_idx.is_empty() {
        return;
    }
    dist_idx.sort_unstable();
    let median = dist_idx[dist_idx.len() / 2].0 as f32;
    let th = 1.5f32 * 1.4f32 * median;
    for &(d, il) in dist_idx.iter().rev() {
        if (d as f32) < th {
            break;
        }
        u_right[il] = -1.0;
        depth[il] = -1.0;
        stats.rejected_outlier += 1;
    }
}

/// Half-width of the SAD window.
const W: i32 = 5;
/// Half-range of the SAD search.
const L: i32 = 5;
/// Weights of the window's rows in the SAD, triangular (centre row 6, outer rows 1). On a
/// surface slanted away from the camera (the road ahead) the disparity changes by about
/// `b / h` = 0.33 px per row, 3.6 px across 11 rows, and the rows farther up (finer texture)
/// pull the minimum towards smaller disparities; weighting the rows near the keypoint more
/// cut the highway's >30 px bias from -0.066 to -0.040 px and its spread from 0.73 to 0.55 px,
/// and the spread of every other bin, on the sim's rendered truth (README, "Real KITTI and far
/// depth").
const ROW_WEIGHTS: [i32; 11] = [1, 2, 3, 4, 5, 6, 5, 4, 3, 2, 1];

/// Step 3's SAD curve: for each shift `inc` in `-L..=L`, the zero-mean SAD of the 11x11 left
/// patch around `(su_l, sv_l)` and the right patch around `(su_r0 + inc, sv_l)`: the sum over
/// the window of `ROW_WEIGHTS[row] * |121 (l - r) - (sum_l - sum_r)|` (exact in integers: 121
/// times the row-weighted SAD of the patches minus their means; at most 36 * 11 * 121 * 510);
/// returns the curve, its minimum and the
/// first shift attaining it. The caller checks the windows lie inside both images.
fn sad_curve(
    img_l: &nfslam_geometry::GreyImage,
    img_r: &nfslam_geometry::GreyImage,
    su_l: i32,
    sv_l: i32,
    su_r0: i32,
) -> ([i32; (2 * L + 1) as usize], i32, i32) {
    const N: usize = (2 * W + 1) as usize;
    const S: usize = (2 * L + 1) as usize;
    let sl = img_l.stride as usize;
    let sr = img_r.stride as usize;
    let (su_l, sv_l, su_r0) = (su_l as usize, sv_l as usize, su_r0 as usize);
    // Left rows and the right rows over every shift's window (lanes >= 11 of the left zero); the
    // means come off in the differences below.
    let mut lrows = [[0i16; 16]; N];
    let mut rrows = [[0i16; 32]; N];
    let mut sum_l = 0i32;
    for (dy, (lr, rr)) in lrows.iter_mut().zip(rrows.iter_mut()).enumerate() {
        let y = sv_l + dy - W as usize;
        let l0 = y * sl + su_l - W as usize;
        for (o, &p) in lr.iter_mut().zip(&img_l.data[l0..l0 + N]) {
            *o = p as i16;
            sum_l += p as i32;
        }
        let r0 = y * sr + su_r0 - (L + W) as usize;
        for (o, &p) in rr.iter_mut().zip(&img_r.data[r0..r0 + N + S - 1]) {
            *o = p as i16;
        }
    }
    // Column sums of the right rows, for each shift's window sum.
    let mut col_r = [0i32; 32];
    for rr in &rrows {
        for (c, &v) in col_r.iter_mut().zip(rr.iter()) {
            *c += v as i32;
        }
    }
    let area = (N * N) as i32;
    let mask: [i32; 16] = std::array::from_fn(|i| if i < N { -1 } else { 0 });
    let mut dists = [0i32; S];
    let mut best_sad = i32::MAX;
    let mut best_inc = 0i32;
    for (k, dist) in dists.iter_mut().enumerate() {
        let sum_r: i32 = col_r[k..k + N].iter().sum();
        // Differences scaled by the window area, minus the windows' mean difference (exact).
        let diff = sum_l - sum_r;
        // In 16 lanes (one row of 11 differences padded to 16 and masked), 32-bit.
        let mut acc = [0i32; 16];
        for ((lr, rr), &w) in lrows.iter().zip(&rrows).zip(ROW_WEIGHTS.iter()) {
            let r: &[i16; 16] = rr[k..k + 16].try_into().expect("16 lanes");
            for i in 0..16 {
                let d = area * (lr[i] as i32 - r[i] as i32) - diff;
                acc[i] += w * (d.abs() & mask[i]);
            }
        }
        let sad: i32 = acc.iter().sum();
        *dist = sad;
        let inc = k as i32 - L;
        if sad < best_sad {
            best_sad = sad;
            best_inc = inc;
        }
    }
    (dists, best_sad, best_inc)
}

impl Ctx<'_> {
    /// Steps 2-4 for the left keypoints `start..end`.
    fn match_range(&self, start: usize, end: usize) -> Part {
        let Ctx {
            left,
            left_levels,
            right,
            right_levels,
            scales,
            bf,
            baseline,
            counts,
            rows,
        } = *self;
        let n_rows = left_levels[0].height as usize;
        let th_orb_dist = (TH_HIGH + TH_LOW) / 2;
        let mut u_right = vec![-1.0f32; end - start];
        let mut depth = vec![-1.0f32; end - start];
        let min_z = baseline;
        let min_d = 0.0f32;
        let max_d = bf / min_z;
        let mut dist_idx: Vec<(i32, usize)> = Vec::new();
        let mut stats = StereoStats::default();

        for (il, kp_l) in left.keypoints.iter().enumerate().take(end).skip(start) {
            let level = kp_l.octave as i32;
            let v_l = kp_l.y;
            let u_l = kp_l.x;
            let row = v_l as usize;
            if row >= n_rows {
                continue;
            }
            let cands = &rows[counts[row] as usize..counts[row + 1] as usize];
            if cands.is_empty() {
                continue;
            }
            let min_u = u_l - max_d;
            let max_u = u_l - min_d;
            if max_u < 0.0 {
                continue;
            }
            let mut best_dist = TH_HIGH;
            let mut best_idx = 0usize;
            let d_l = &left.descriptors[il];
            for c in cands {
                if c.octave < level - 1 || c.octave > level + 1 {
                    continue;
                }
                if c.x >= min_u && c.x <= max_u {
                    let dist = hamming(d_l, &right.descriptors[c.index as usize]);
                    if dist < best_dist {
                        best_dist = dist;
                        best_idx = c.index as usize;
                    }
                }
            }
            if best_dist >= th_orb_dist {
                continue;
            }
            stats.descriptor_matches += 1;
            // Sub-pixel match by correlation at the left keypoint's level.
            let u_r0 = right.keypoints[best_idx].x;
            let inv = 1.0f32 / scales[kp_l.octave as usize];
            let su_l = (kp_l.x * inv).round() as i32;
            let sv_l = (kp_l.y * inv).round() as i32;
            let su_r0 = (u_r0 * inv).round() as i32;
            let img_l = &left_levels[kp_l.octave as usize];
            let img_r = &right_levels[kp_l.octave as usize];
            let (wl, hl) = (img_l.width as i32, img_l.height as i32);
            let wr = img_r.width as i32;
            // ORB-SLAM2's bound test (its `iniu = scaleduR0 + L - w`), plus the true window bounds:
            // ORB-SLAM2 reads its padded border there; we skip instead (never happens for keypoints
            // 19 px inside the level).
            let iniu = su_r0 + L - W;
            let endu = su_r0 + L + W + 1;
            if iniu < 0 || endu >= wr {
                stats.rejected_border += 1;
                continue;
            }
            if su_r0 - L - W < 0
                || su_r0 + L + W >= wr
                || su_l - W < 0
                || su_l + W >= wl
                || sv_l - W < 0
                || sv_l + W >= hl
                || sv_l + W >= img_r.height as i32
            {
                stats.rejected_border += 1;
                continue;
            }
            let (dists, best_sad, best_inc) = sad_curve(img_l, img_r, su_l, sv_l, su_r0);
            if best_inc == -L || best_inc == L {
                stats.rejected_sad_edge += 1;
                continue;
            }
            let d1 = dists[(L + best_inc - 1) as usize] as f32;
            let d2 = dists[(L + best_inc) as usize] as f32;
            let d3 = dists[(L + best_inc + 1) as usize] as f32;
            let delta_r = (d1 - d3) / (2.0 * (d1 + d3 - 2.0 * d2));
            if !delta_r.is_finite() || !(-1.0..=1.0).contains(&delta_r) {
                stats.rejected_parabola += 1;
                continue;
            }
            let mut best_u_r =
                scales[kp_l.octave as usize] * (su_r0 as f32 + best_inc as f32 + delta_r);
            let mut disparity = u_l - best_u_r;
            if disparity >= min_d && disparity < max_d {
                if disparity <= 0.0 {
                    disparity = 0.01;
                    best_u_r = u_l - 0.01;
                }
                depth[il - start] = bf / disparity;
                u_right[il - start] = best_u_r;
                dist_idx.push((best_sad, il));
            } else {
                stats.rejected_disparity += 1;
            }
        }
        Part {
            u_right,
            depth,
            dist_idx,
            stats,
        }
    }
}
