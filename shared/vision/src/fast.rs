//! FAST-9 corner detection (Rosten and Drummond) as OpenCV's `FAST(img, kps, t, true)` computes
//! it: 16-pixel Bresenham circle of radius 3, a corner has 9 contiguous circle pixels all brighter
//! than `centre + t` or all darker than `centre - t`, the score is the largest `t` for which the
//! pixel is still a corner, and non-maximum suppression keeps corners whose score is strictly
//! greater than their 8 neighbours' (non-corners count as 0).
//!
//! The score does not depend on the detection threshold (for a corner at `t` it is the largest
//! threshold at which it is a corner), so one [`ScoreMap`] per pyramid level serves every cell and
//! both the initial and the fallback threshold: a cell at threshold `t` keeps the pixels with
//! `score >= t`. This is what makes ORB-SLAM2's per-cell two-threshold scheme cheap here.

use nfslam_geometry::GreyImage;

/// Circle offsets `(dx, dy)` in OpenCV's order (pattern 16, starting straight below).
const CIRCLE: [(i32, i32); 16] = [
    (0, 3),
    (1, 3),
    (2, 2),
    (3, 1),
    (3, 0),
    (3, -1),
    (2, -2),
    (1, -3),
    (0, -3),
    (-1, -3),
    (-2, -2),
    (-3, -1),
    (-3, 0),
    (-3, 1),
    (-2, 2),
    (-1, 3),
];

/// FAST scores of the pixels of a rectangle of one image: `score >= t` exactly when the pixel is
/// a FAST-9 corner at threshold `t`, for every `t >= min_threshold`; 0 below that and within 3
/// pixels of the image border. `peaks` holds the score where it is strictly greater than all 8
/// neighbours' (0 elsewhere and on the rectangle's border): inside a detection cell, away from
/// the cell's border, non-maximum suppression at any `t >= min_threshold` keeps exactly the
/// pixels with `peaks >= t`.
#[derive(Clone, Debug)]
pub struct ScoreMap {
    /// Left column of the rectangle in image pixels.
    pub x0: usize,
    /// Top row of the rectangle.
    pub y0: usize,
    /// Rectangle width.
    pub w: usize,
    /// Rectangle height.
    pub h: usize,
    /// Scores, row-major over the rectangle.
    pub scores: Vec<u8>,
    /// Scores of the strict 8-neighbour maxima, row-major over the rectangle.
    pub peaks: Vec<u8>,
    /// The `min_threshold` the map was computed for: exact for scores at or above it.
    pub threshold: u8,
    /// Rectangles `[x0, y0, x1, y1]` where the map is exact from `low_threshold` up.
    pub low_rects: Vec<[usize; 4]>,
    /// The threshold of `low_rects` (equal to `threshold` when there are none).
    pub low_threshold: u8,
}

impl ScoreMap {
    /// Whether the map is exact at threshold `t` over `[x0, x1) x [y0, y1)`.
    pub fn exact_over(&self, t: u8, x0: usize, y0: usize, x1: usize, y1: usize) -> bool {
        t >= self.threshold
            || (t >= self.low_threshold
                && self
                    .low_rects
                    .iter()
                    .any(|r| r[0] <= x0 && r[1] <= y0 && r[2] >= x1 && r[3] >= y1))
    }
}

impl ScoreMap {
    /// Score at image pixel `(x, y)`; 0 outside the rectangle.
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> u8 {
        if x < self.x0 || y < self.y0 || x >= self.x0 + self.w || y >= self.y0 + self.h {
            return 0;
        }
        self.scores[(y - self.y0) * self.w + (x - self.x0)]
    }
}

/// Pixels per block of the vectorised score computation (one SSE2 register of `u8` lanes; 16
/// measured about 20 % faster than 32 on the real pair: finer rejection, scratch in L1).
const BLOCK: usize = 16;

/// Working arrays of [`score_block`], allocated once per map (not per block).
struct Scratch {
    m2: [[u8; BLOCK]; 16],
    m4: [[u8; BLOCK]; 16],
}

/// For each lane, over the 16 arcs of 9 contiguous circle pixels: with `MAX` false the largest
/// arc minimum (sliding minima of widths 2, 4, 8, then 9), with `MAX` true the smallest arc
/// maximum (the same with min and max exchanged), in `u8` lanes.
#[inline(always)]
fn arc_extreme<const MAX: bool>(p: &[&[u8; BLOCK]; 16], s: &mut Scratch) -> [u8; BLOCK] {
    let inner = |a: u8, b: u8| if MAX { a.max(b) } else { a.min(b) };
    let outer = |a: u8, b: u8| if MAX { a.min(b) } else { a.max(b) };
    let Scratch { m2, m4 } = s;
    for k in 0..16 {
        let (a, b, o) = (p[k], p[(k + 1) & 15], &mut m2[k]);
        for j in 0..BLOCK {
            o[j] = inner(a[j], b[j]);
        }
    }
    for k in 0..16 {
        let (a, b, o) = (&m2[k], &m2[(k + 2) & 15], &mut m4[k]);
        for j in 0..BLOCK {
            o[j] = inner(a[j], b[j]);
        }
    }
    let mut best = [if MAX { 255 } else { 0 }; BLOCK];
    for k in 0..16 {
        let (a, b, c) = (&m4[k], &m4[(k + 4) & 15], p[(k + 8) & 15]);
        for j in 0..BLOCK {
            best[j] = outer(best[j], inner(inner(a[j], b[j]), c[j]));
        }
    }
    best
}

/// FAST scores of one block of pixels (OpenCV's `cornerScore<16>`, thresholded at `t`).
///
/// With `d = centre - circle`, the score is `max(max over 9-arcs of min d, max over 9-arcs of
/// min -d) - 1`. Where it is positive, it equals the same expression over the saturated
/// differences `centre -| circle` and `circle -| centre` (a positive arc minimum is unchanged by
/// saturation, a non-positive one becomes 0). Saturated subtraction is monotone, so the arc
/// extremes can be taken over the raw circle pixels and the centre subtracted once:
/// `max_a min_arc (p -| c) = (max_a min_arc p) -| c` and
/// `max_a min_arc (c -| p) = c -| (min_a max_arc p)`. Everything runs in `u8` lanes.
#[inline(always)]
fn score_block(
    c: &[u8; BLOCK],
    ring: &[&[u8; BLOCK]; 16],
    t: u8,
    out: &mut [u8; BLOCK],
    s: &mut Scratch,
) {
    // Rejection test: an arc of 9 holds two cyclically adjacent pixels of {0, 4, 8, 12}, all
    // brighter (or all darker) than the centre by more than `t`. A block where no pixel passes
    // has no score >= t: `out` keeps what it holds (zeros, or these pixels' scores where the
    // last block of a row overlaps the previous one).
    let (p0, p4, p8, p12) = (ring[0], ring[4], ring[8], ring[12]);
    let mut any = 0u8;
    for j in 0..BLOCK {
        let (cj, a, b, e, f) = (c[j], p0[j], p4[j], p8[j], p12[j]);
        let (ba, bb, be, bf) = (
            a.saturating_sub(cj),
            b.saturating_sub(cj),
            e.saturating_sub(cj),
            f.saturating_sub(cj),
        );
        let (da, db, de, df) = (
            cj.saturating_sub(a),
            cj.saturating_sub(b),
            cj.saturating_sub(e),
            cj.saturating_sub(f),
        );
        let bright = ba.min(bb).max(bb.min(be)).max(be.min(bf)).max(bf.min(ba));
        let dark = da.min(db).max(db.min(de)).max(de.min(df)).max(df.min(da));
        any |= (bright.max(dark) > t) as u8;
    }
    if any == 0 {
        return;
    }
    let hi = arc_extreme::<false>(ring, s);
    let lo = arc_extreme::<true>(ring, s);
    for j in 0..BLOCK {
        let bright = hi[j].saturating_sub(c[j]);
        let dark = c[j].saturating_sub(lo[j]);
        let v = bright.max(dark).saturating_sub(1);
        out[j] = if v >= t { v } else { 0 };
    }
}

/// Computes the FAST scores of the pixels of `[x0, x1) x [y0, y1)` (clipped to the image) for
/// corners at `min_threshold` or above (`min_threshold >= 1`), and their peaks.
pub fn score_map(
    img: &GreyImage,
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    min_threshold: u8,
) -> ScoreMap {
    score_map_regions(img, x0, y0, x1, y1, min_threshold, &[], min_threshold)
}

/// [`score_map`] that is also exact from `low_threshold` up inside the rectangles `low`
/// (`[x0, y0, x1, y1]`, e.g. the ROIs a lower FAST threshold will scan): one pass instead of a
/// second map of each rectangle. Blocks of pixels that overlap a rectangle use the lower
/// threshold; elsewhere scores below `min_threshold` may be exact or 0, which no detection at
/// `min_threshold` or above can tell apart (a neighbour below the detection threshold never
/// beats a corner above it).
#[allow(clippy::too_many_arguments)]
pub fn score_map_regions(
    img: &GreyImage,
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    min_threshold: u8,
    low: &[[usize; 4]],
    low_threshold: u8,
) -> ScoreMap {
    let low_threshold = low_threshold.clamp(1, min_threshold.max(1));
    let low: Vec<[usize; 4]> = if low_threshold < min_threshold.max(1) {
        low.to_vec()
    } else {
        Vec::new()
    };
    let width = img.width as usize;
    let height = img.height as usize;
    let x1 = x1.min(width);
    let y1 = y1.min(height);
    let w = x1.saturating_sub(x0);
    let h = y1.saturating_sub(y0);
    let mut scores = vec![0u8; w * h];
    let t = min_threshold.max(1);
    let stride = img.stride as usize;
    let data = &img.data;
    // Valid detection columns/rows: 3 pixels from the image border.
    let cx0 = x0.max(3);
    let cx1 = x1.min(width.saturating_sub(3));
    let cy0 = y0.max(3);
    let cy1 = y1.min(height.saturating_sub(3));
    if cx1 > cx0 && cy1 > cy0 {
        let n = cx1 - cx0;
        // Offsets of the circle pixels relative to the centre, in bytes.
        let offs: [isize; 16] =
            std::array::from_fn(|k| CIRCLE[k].1 as isize * stride as isize + CIRCLE[k].0 as isize);
        let mut scratch = Scratch {
            m2: [[0; BLOCK]; 16],
            m4: [[0; BLOCK]; 16],
        };
        let mut active: Vec<(usize, usize)> = Vec::with_capacity(low.len());
        for y in cy0..cy1 {
            // Column ranges (relative to `cx0`) of the low-threshold rectangles on this row.
            active.clear();
            for r in &low {
                if y >= r[1] && y < r[3] && r[2] > r[0] {
                    active.push((r[0].saturating_sub(cx0), r[2].saturating_sub(cx0)));
                }
            }
            let th = |i: usize| {
                if active.iter().any(|&(a, b)| i < b && i + BLOCK > a) {
                    low_threshold
                } else {
                    t
                }
            };
            let row0 = y * stride + cx0;
            let rings: [&[u8]; 16] = std::array::from_fn(|k| {
                let start = (row0 as isize + offs[k]) as usize;
                &data[start..start + n]
            });
            let centre = &data[row0..row0 + n];
            let row_out = &mut scores[(y - y0) * w + cx0 - x0..(y - y0) * w + cx0 - x0 + n];
            let mut block = |i: usize, out: &mut [u8]| {
                let c: &[u8; BLOCK] = centre[i..i + BLOCK].try_into().expect("block");
                let r: [&[u8; BLOCK]; 16] =
                    std::array::from_fn(|k| rings[k][i..i + BLOCK].try_into().expect("block"));
                let out: &mut [u8; BLOCK] = out.try_into().expect("block");
                score_block(c, &r, th(i), out, &mut scratch);
            };
            if n >= BLOCK {
                let mut i = 0;
                while i + BLOCK <= n {
                    block(i, &mut row_out[i..i + BLOCK]);
                    i += BLOCK;
                }
                if i < n {
                    // The last block overlaps the previous one: same values rewritten.
                    block(n - BLOCK, &mut row_out[n - BLOCK..n]);
                }
            } else {
                let mut c = [0u8; BLOCK];
                c[..n].copy_from_slice(centre);
                let mut r = [[0u8; BLOCK]; 16];
                for k in 0..16 {
                    r[k][..n].copy_from_slice(rings[k]);
                }
                let rr: [&[u8; BLOCK]; 16] = std::array::from_fn(|k| &r[k]);
                let mut out = [0u8; BLOCK];
                score_block(&c, &rr, th(0), &mut out, &mut scratch);
                row_out.copy_from_slice(&out[..n]);
            }
        }
    }
    let peaks = peak_map(&scores, w, h);
    ScoreMap {
        x0,
        y0,
        w,
        h,
        scores,
        peaks,
        threshold: t,
        low_rects: low,
        low_threshold,
    }
}

/// Scores that are strictly greater than their 8 neighbours (0 elsewhere and on the border).
fn peak_map(scores: &[u8], w: usize, h: usize) -> Vec<u8> {
    let mut peaks = vec![0u8; w * h];
    if w < 3 || h < 3 {
        return peaks;
    }
    let n = w - 2;
    for y in 1..h - 1 {
        let up = &scores[(y - 1) * w..y * w];
        let cur = &scores[y * w..(y + 1) * w];
        let dn = &scores[(y + 1) * w..(y + 2) * w];
        let (ul, uc, ur) = (&up[..n], &up[1..n + 1], &up[2..n + 2]);
        let (cl, cc, cr) = (&cur[..n], &cur[1..n + 1], &cur[2..n + 2]);
        let (dl, dc, dr) = (&dn[..n], &dn[1..n + 1], &dn[2..n + 2]);
        let out = &mut peaks[y * w + 1..y * w + 1 + n];
        for i in 0..n {
            let v = cc[i];
            let m = ul[i]
                .max(uc[i])
                .max(ur[i])
                .max(cl[i])
                .max(cr[i])
                .max(dl[i])
                .max(dc[i])
                .max(dr[i]);
            out[i] = if v > m { v } else { 0 };
        }
    }
    peaks
}

/// A FAST corner: integer pixel position in the image the map was computed on, and its score.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Corner {
    /// Column.
    pub x: u32,
    /// Row.
    pub y: u32,
    /// FAST score (the response).
    pub score: u8,
}

/// The valid area `[ax0, ax1) x [ay0, ay1)` of one cell and its threshold.
#[derive(Clone, Copy)]
struct CellScan {
    ax0: usize,
    ay0: usize,
    ax1: usize,
    ay1: usize,
    t: u8,
}

impl CellScan {
    /// Score of a neighbour as FAST on the cell sees it: 0 outside the cell, the map, or below
    /// the threshold.
    #[inline(always)]
    fn neighbour(&self, map: &ScoreMap, x: usize, y: usize) -> u8 {
        if x < self.ax0.max(map.x0)
            || y < self.ay0.max(map.y0)
            || x >= self.ax1.min(map.x0 + map.w)
            || y >= self.ay1.min(map.y0 + map.h)
        {
            return 0;
        }
        let v = map.scores[(y - map.y0) * map.w + x - map.x0];
        if v >= self.t { v } else { 0 }
    }

    /// Explicit suppression within the cell for pixels `xa..xb` of row `y` (border pixels:
    /// neighbours outside count as 0).
    #[inline(always)]
    fn scan_border(&self, map: &ScoreMap, y: usize, xa: usize, xb: usize, out: &mut Vec<Corner>) {
        let base = (y - map.y0) * map.w;
        for x in xa..xb {
            let v = map.scores[base + x - map.x0];
            if v < self.t {
                continue;
            }
            let keep = v > self.neighbour(map, x - 1, y - 1)
                && v > self.neighbour(map, x, y - 1)
                && v > self.neighbour(map, x + 1, y - 1)
                && v > self.neighbour(map, x - 1, y)
                && v > self.neighbour(map, x + 1, y)
                && v > self.neighbour(map, x - 1, y + 1)
                && v > self.neighbour(map, x, y + 1)
                && v > self.neighbour(map, x + 1, y + 1);
            if keep {
                out.push(Corner {
                    x: x as u32,
                    y: y as u32,
                    score: v,
                });
            }
        }
    }
}

/// What OpenCV's `FAST(img(rowRange(y0, y1), colRange(x0, x1)), kps, t, true)` returns, in image
/// coordinates and in OpenCV's order (row-major): corners at threshold `t` in
/// `[x0 + 3, x1 - 3) x [y0 + 3, y1 - 3)`, non-maximum suppressed within that sub-image.
/// The map must cover the sub-image.
pub fn detect_in_cell(
    map: &ScoreMap,
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    t: u8,
    out: &mut Vec<Corner>,
) {
    let t = t.max(1);
    let ax0 = x0 + 3;
    let ay0 = y0 + 3;
    if x1 < ax0 + 3 || y1 < ay0 + 3 {
        return;
    }
    let ax1 = x1 - 3;
    let ay1 = y1 - 3;
    if ax1 <= ax0 || ay1 <= ay0 {
        return;
    }
    // Pixels the map does not cover have score 0: scan only the covered part.
    let (sx0, sy0) = (ax0.max(map.x0), ay0.max(map.y0));
    let (sx1, sy1) = (ax1.min(map.x0 + map.w), ay1.min(map.y0 + map.h));
    if sx1 <= sx0 || sy1 <= sy0 {
        return;
    }
    let cell = CellScan {
        ax0,
        ay0,
        ax1,
        ay1,
        t,
    };
    let scan_border = |y: usize, xa: usize, xb: usize, out: &mut Vec<Corner>| {
        cell.scan_border(map, y, xa, xb, out)
    };
    // Interior pixels (all 8 neighbours inside the cell and the map): a neighbour below `t`
    // never beats `v >= t`, so suppression within the cell is the map's peak test.
    let lo = (ax0 + 1).max(map.x0 + 1).max(sx0);
    let hi = (ax1 - 1).min(map.x0 + map.w - 1).min(sx1).max(lo);
    for y in sy0..sy1 {
        let interior_row = y > ay0 && y + 1 < ay1 && y > map.y0 && y + 1 < map.y0 + map.h;
        if !interior_row || lo >= hi {
            scan_border(y, sx0, sx1, out);
            continue;
        }
        scan_border(y, sx0, lo, out);
        let base = (y - map.y0) * map.w;
        let seg = &map.peaks[base + lo - map.x0..base + hi - map.x0];
        // Peaks are sparse: skip 8 zero bytes at a time.
        let mut push = |k: usize, v: u8| {
            if v >= t {
                out.push(Corner {
                    x: (lo + k) as u32,
                    y: y as u32,
                    score: v,
                });
            }
        };
        let mut chunks = seg.chunks_exact(8);
        for (c, chunk) in chunks.by_ref().enumerate() {
            if u64::from_le_bytes(chunk.try_into().expect("8 bytes")) != 0 {
                for (k, &v) in chunk.iter().enumerate() {
                    push(c * 8 + k, v);
                }
            }
        }
        let tail = seg.len() - seg.len() % 8;
        for (k, &v) in chunks.remainder().iter().enumerate() {
            push(tail + k, v);
        }
        scan_border(y, hi, sx1, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Straightforward FAST-9 written from the definition, to check the fast path against.
    fn naive_is_corner(img: &GreyImage, x: usize, y: usize, t: i32) -> bool {
        let c = img.get(x as u32, y as u32) as i32;
        let vals: Vec<i32> = CIRCLE
            .iter()
            .map(|&(dx, dy)| img.get((x as i32 + dx) as u32, (y as i32 + dy) as u32) as i32)
            .collect();
        for start in 0..16 {
            let all_b = (0..9).all(|k| vals[(start + k) % 16] > c + t);
            let all_d = (0..9).all(|k| vals[(start + k) % 16] < c - t);
            if all_b || all_d {
                return true;
            }
        }
        false
    }

    fn noise_image(w: u32, h: u32, seed: u64) -> GreyImage {
        let mut img = GreyImage::new(w, h);
        let mut s = seed;
        for y in 0..h {
            for x in 0..w {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                img.set(x, y, (s >> 56) as u8);
            }
        }
        img
    }

    #[test]
    fn score_is_the_largest_corner_threshold() {
        let img = noise_image(64, 48, 7);
        // A map at a higher threshold (blocks rejected by the pixels 0/4/8/12 test) is exact
        // from its threshold up.
        let map60 = score_map(&img, 0, 0, 64, 48, 60);
        let mut rejected_blocks = 0;
        for y in 3..45 {
            for x in 3..61 {
                let s = map60.get(x, y) as i32;
                for t in [60, 70, 80, 100] {
                    assert_eq!(
                        naive_is_corner(&img, x, y, t),
                        s >= t,
                        "({x},{y}) t={t} s={s}"
                    );
                }
                assert!(s == 0 || s >= 60);
            }
            rejected_blocks += map60.scores[y * 64..(y + 1) * 64]
                .chunks(32)
                .filter(|c| c.iter().all(|&v| v == 0))
                .count();
        }
        assert!(
            rejected_blocks > 0,
            "the rejection test should fire on noise at 60"
        );
        let map = score_map(&img, 0, 0, 64, 48, 5);
        let mut corners = 0;
        for y in 3..45 {
            for x in 3..61 {
                let s = map.get(x, y) as i32;
                for t in [5, 10, 20, 40, 80] {
                    assert_eq!(
                        naive_is_corner(&img, x, y, t),
                        s >= t,
                        "pixel ({x},{y}) t={t} score={s}"
                    );
                }
                if s > 0 {
                    corners += 1;
                    assert!(naive_is_corner(&img, x, y, s));
                    assert!(!naive_is_corner(&img, x, y, s + 1));
                }
            }
        }
        assert!(corners > 50, "noise should have corners: {corners}");
    }

    /// The largest threshold at which the pixel is a FAST-9 corner (0 if none), by search.
    fn naive_score(img: &GreyImage, x: usize, y: usize) -> i32 {
        (1..=255)
            .rev()
            .find(|&t| naive_is_corner(img, x, y, t))
            .unwrap_or(0)
    }

    /// OpenCV's `FAST(sub, kps, t, true)` on the sub-image `[x0, x1) x [y0, y1)` from the
    /// definition: corners at `t` at least 3 pixels inside the sub-image, kept when their score
    /// beats all 8 neighbours' (neighbours that are not corners inside the sub-image count 0).
    fn naive_cell(
        img: &GreyImage,
        (x0, y0, x1, y1): (usize, usize, usize, usize),
        t: i32,
    ) -> Vec<Corner> {
        let inside = |x: usize, y: usize| x >= x0 + 3 && x + 3 < x1 && y >= y0 + 3 && y + 3 < y1;
        let s = |x: usize, y: usize| {
            if !inside(x, y) {
                return 0;
            }
            let v = naive_score(img, x, y);
            if v >= t { v } else { 0 }
        };
        let mut out = Vec::new();
        for y in y0 + 3..y1 - 3 {
            for x in x0 + 3..x1 - 3 {
                let v = s(x, y);
                if v == 0 {
                    continue;
                }
                let beats = [
                    (-1, -1),
                    (0, -1),
                    (1, -1),
                    (-1, 0),
                    (1, 0),
                    (-1, 1),
                    (0, 1),
                    (1, 1),
                ]
                .iter()
                .all(|&(dx, dy)| v > s((x as i32 + dx) as usize, (y as i32 + dy) as usize));
                if beats {
                    out.push(Corner {
                        x: x as u32,
                        y: y as u32,
                        score: v as u8,
                    });
                }
            }
        }
        out
    }

    #[test]
    fn cells_on_one_map_match_fast_on_each_sub_image() {
        // Smooth-ish noise (few saturated differences) so that scores spread over many values.
        let raw = noise_image(90, 70, 11);
        let mut img = GreyImage::new(90, 70);
        for y in 0..70 {
            for x in 0..90 {
                let v = (raw.get(x, y) as u32 + raw.get((x + 1) % 90, y) as u32) / 2;
                img.set(x, y, v as u8);
            }
        }
        let map = score_map(&img, 4, 4, 86, 66, 1);
        let mut total = 0;
        for &(cell, t) in &[
            ((4, 4, 40, 40), 20),
            ((30, 10, 66, 46), 7),
            ((50, 30, 86, 66), 3),
            ((10, 20, 30, 40), 12),
            ((4, 4, 86, 66), 30),
        ] {
            let mut got = Vec::new();
            detect_in_cell(&map, cell.0, cell.1, cell.2, cell.3, t as u8, &mut got);
            let expect = naive_cell(&img, cell, t);
            assert_eq!(got, expect, "cell {cell:?} t {t}");
            total += got.len();
        }
        assert!(total > 40, "too few corners to be a test: {total}");
    }

    #[test]
    fn low_threshold_regions_are_exact_from_their_threshold() {
        let img = noise_image(120, 60, 3);
        let low = [[10, 8, 50, 30], [70, 20, 77, 52]];
        let map = score_map_regions(&img, 0, 0, 120, 60, 60, &low, 8);
        let mut low_scores = 0;
        for y in 3..57 {
            for x in 3..117 {
                let s = map.get(x, y) as i32;
                let inside = low
                    .iter()
                    .any(|r| x >= r[0] && x < r[2] && y >= r[1] && y < r[3]);
                let from = if inside { 8 } else { 60 };
                for t in [8, 20, 40, 60, 80] {
                    if t >= from {
                        assert_eq!(naive_is_corner(&img, x, y, t), s >= t, "({x},{y}) t={t}");
                    }
                }
                low_scores += (inside && s > 0 && s < 60) as usize;
            }
        }
        assert!(
            low_scores > 100,
            "too few low scores to be a test: {low_scores}"
        );
        assert!(map.exact_over(8, 12, 10, 50, 30));
        assert!(!map.exact_over(8, 12, 10, 51, 30));
        assert!(map.exact_over(60, 0, 0, 120, 60));
        // Cells read from it as from a map of the rectangle alone.
        let own = score_map(&img, 10, 8, 50, 30, 8);
        for t in [8, 12, 30] {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            detect_in_cell(&map, 10, 8, 50, 30, t, &mut a);
            detect_in_cell(&own, 10, 8, 50, 30, t, &mut b);
            assert_eq!(a, b, "t {t}");
        }
    }

    #[test]
    fn single_bright_dot_is_one_corner() {
        let mut img = GreyImage::new(20, 20);
        img.set(10, 10, 200);
        let map = score_map(&img, 0, 0, 20, 20, 7);
        let mut out = Vec::new();
        detect_in_cell(&map, 0, 0, 20, 20, 20, &mut out);
        assert_eq!(
            out,
            vec![Corner {
                x: 10,
                y: 10,
                score: 199
            }]
        );
    }
}
