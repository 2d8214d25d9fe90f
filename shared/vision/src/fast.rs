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
/// pixels of the image border.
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

/// OpenCV's `cornerScore<16>`: the largest threshold at which the pixel is a corner, i.e.
/// `max(max over 9-arcs of min d, max over 9-arcs of min -d) - 1` with `d = centre - circle`
/// (OpenCV's pruned loop computes the same maximum). Written as sliding minima/maxima over the
/// doubled sequence so that it vectorises.
#[inline]
fn corner_score(d: &[i16; 16]) -> i16 {
    let mut dd = [0i16; 32];
    dd[..16].copy_from_slice(d);
    dd[16..].copy_from_slice(d);
    let mut mn2 = [0i16; 31];
    let mut mx2 = [0i16; 31];
    for k in 0..31 {
        mn2[k] = dd[k].min(dd[k + 1]);
        mx2[k] = dd[k].max(dd[k + 1]);
    }
    let mut mn4 = [0i16; 29];
    let mut mx4 = [0i16; 29];
    for k in 0..29 {
        mn4[k] = mn2[k].min(mn2[k + 2]);
        mx4[k] = mx2[k].max(mx2[k + 2]);
    }
    let mut best_dark = i16::MIN;
    let mut best_bright = i16::MAX;
    for k in 0..16 {
        let mn9 = mn4[k].min(mn4[k + 4]).min(dd[k + 8]);
        let mx9 = mx4[k].max(mx4[k + 4]).max(dd[k + 8]);
        best_dark = best_dark.max(mn9);
        best_bright = best_bright.min(mx9);
    }
    best_dark.max(-best_bright) - 1
}

/// Computes the FAST scores of the pixels of `[x0, x1) x [y0, y1)` (clipped to the image) for
/// corners at `min_threshold` or above (`min_threshold >= 1`).
pub fn score_map(
    img: &GreyImage,
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    min_threshold: u8,
) -> ScoreMap {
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
    if cx1 <= cx0 || cy1 <= cy0 {
        return ScoreMap {
            x0,
            y0,
            w,
            h,
            scores,
        };
    }
    let n = cx1 - cx0;
    // Offsets of the circle pixels relative to the centre, in bytes.
    let offs: [isize; 16] =
        std::array::from_fn(|k| CIRCLE[k].1 as isize * stride as isize + CIRCLE[k].0 as isize);
    let mut cand = vec![0u8; n];
    for y in cy0..cy1 {
        let row0 = y * stride + cx0;
        let centre = &data[row0..row0 + n];
        // Pre-test (vectorised): a 9-pixel arc of the 16 always holds 4 consecutive of the 8
        // even-indexed circle pixels, all brighter or all darker than the centre by `t`.
        let ring = |j: usize| {
            let start = (row0 as isize + offs[2 * j]) as usize;
            &data[start..start + n]
        };
        let (r0, r1, r2, r3) = (ring(0), ring(1), ring(2), ring(3));
        let (r4, r5, r6, r7) = (ring(4), ring(5), ring(6), ring(7));
        for i in 0..n {
            let c = centre[i];
            let hi = c.saturating_add(t);
            let lo = c.saturating_sub(t);
            let v = [r0[i], r1[i], r2[i], r3[i], r4[i], r5[i], r6[i], r7[i]];
            let b: [u8; 8] = std::array::from_fn(|j| (v[j] > hi) as u8);
            let d: [u8; 8] = std::array::from_fn(|j| (v[j] < lo) as u8);
            let pb: [u8; 8] = std::array::from_fn(|j| b[j] & b[(j + 1) & 7]);
            let pd: [u8; 8] = std::array::from_fn(|j| d[j] & d[(j + 1) & 7]);
            let mut any_b = 0u8;
            let mut any_d = 0u8;
            for j in 0..8 {
                any_b |= pb[j] & pb[(j + 2) & 7];
                any_d |= pd[j] & pd[(j + 2) & 7];
            }
            // Bit 0: may be a corner with a darker centre ring (circle brighter), bit 1: lighter.
            cand[i] = any_b | (any_d << 1);
        }
        let row_out = &mut scores[(y - y0) * w..(y - y0 + 1) * w];
        for (chunk_i, chunk) in cand.chunks(8).enumerate() {
            if chunk.iter().all(|&c| c == 0) {
                continue;
            }
            for (ci, &cv) in chunk.iter().enumerate() {
                if cv == 0 {
                    continue;
                }
                let i = chunk_i * 8 + ci;
                let pos = row0 + i;
                let c = data[pos] as i16;
                let mut d = [0i16; 16];
                for k in 0..16 {
                    d[k] = c - data[(pos as isize + offs[k]) as usize] as i16;
                }
                // The score is the largest corner threshold: a corner at `t` iff score >= t.
                let score = corner_score(&d);
                if score < t as i16 {
                    continue;
                }
                row_out[cx0 + i - x0] = score.clamp(0, 255) as u8;
            }
        }
    }
    ScoreMap {
        x0,
        y0,
        w,
        h,
        scores,
    }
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
    let s = |x: usize, y: usize| -> u8 {
        if x < ax0 || x >= ax1 || y < ay0 || y >= ay1 {
            return 0;
        }
        let v = map.get(x, y);
        if v >= t { v } else { 0 }
    };
    // Pixels the map does not cover have score 0: scan only the covered part.
    let (sx0, sy0) = (ax0.max(map.x0), ay0.max(map.y0));
    let (sx1, sy1) = (ax1.min(map.x0 + map.w), ay1.min(map.y0 + map.h));
    if sx1 <= sx0 || sy1 <= sy0 {
        return;
    }
    for y in sy0..sy1 {
        let base = (y - map.y0) * map.w;
        let seg = &map.scores[base + sx0 - map.x0..base + sx1 - map.x0];
        for (ci, chunk) in seg.chunks(16).enumerate() {
            if chunk.iter().fold(0u8, |m, &v| m.max(v)) < t {
                continue;
            }
            for (k, &v) in chunk.iter().enumerate() {
                if v < t {
                    continue;
                }
                let x = sx0 + ci * 16 + k;
                // A neighbour below `t` (or outside the cell, which counts as 0) never beats
                // `v >= t`, so only neighbours inside the cell are compared, with raw scores.
                let interior = x > ax0 && x + 1 < ax1 && y > ay0 && y + 1 < ay1;
                let keep = if interior && x > map.x0 && y > map.y0 {
                    let i = base + x - map.x0;
                    let (up, dn) = (i - map.w, i + map.w);
                    let sc = &map.scores;
                    v > sc[up - 1]
                        && v > sc[up]
                        && v > sc[up + 1]
                        && v > sc[i - 1]
                        && v > sc[i + 1]
                        && v > sc[dn - 1]
                        && v > sc[dn]
                        && v > sc[dn + 1]
                } else {
                    v > s(x - 1, y - 1)
                        && v > s(x, y - 1)
                        && v > s(x + 1, y - 1)
                        && v > s(x - 1, y)
                        && v > s(x + 1, y)
                        && v > s(x - 1, y + 1)
                        && v > s(x, y + 1)
                        && v > s(x + 1, y + 1)
                };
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
