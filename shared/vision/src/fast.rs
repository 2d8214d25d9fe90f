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

/// Whether a 16-bit circular mask holds 9 contiguous set bits.
#[inline]
fn has_arc9(mask: u32) -> bool {
    let m = mask | (mask << 16);
    let mut r = m & (m >> 1);
    r &= r >> 2;
    r &= r >> 4;
    r &= m >> 8;
    (r & 0xFFFF) != 0
}

/// OpenCV's `cornerScore<16>`: the largest threshold at which the pixel is a corner.
#[inline]
fn corner_score(d: &[i16; 16]) -> u8 {
    // Sliding minima of widths 2, 4, 8, 9 over the circular sequence, for both signs.
    let mut best = 0i16;
    let mut neg = [0i16; 16];
    for k in 0..16 {
        neg[k] = -d[k];
    }
    for seq in [d, &neg] {
        let mut m2 = [0i16; 16];
        for k in 0..16 {
            m2[k] = seq[k].min(seq[(k + 1) & 15]);
        }
        let mut m4 = [0i16; 16];
        for k in 0..16 {
            m4[k] = m2[k].min(m2[(k + 2) & 15]);
        }
        for k in 0..16 {
            let m9 = m4[k].min(m4[(k + 4) & 15]).min(seq[(k + 8) & 15]);
            best = best.max(m9);
        }
    }
    (best - 1).clamp(0, 255) as u8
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
    let mut bright = vec![0u32; n];
    let mut dark = vec![0u32; n];
    let mut hi = vec![0u8; n];
    let mut lo = vec![0u8; n];
    for y in cy0..cy1 {
        let centre = &data[y * stride + cx0..y * stride + cx1];
        for i in 0..n {
            hi[i] = centre[i].saturating_add(t);
            lo[i] = centre[i].saturating_sub(t);
        }
        bright.iter_mut().for_each(|b| *b = 0);
        dark.iter_mut().for_each(|b| *b = 0);
        for (k, &(dx, dy)) in CIRCLE.iter().enumerate() {
            let start =
                ((y as i64 + dy as i64) as usize) * stride + (cx0 as i64 + dx as i64) as usize;
            let ring = &data[start..start + n];
            for i in 0..n {
                let p = ring[i];
                bright[i] |= ((p > hi[i]) as u32) << k;
                dark[i] |= ((p < lo[i]) as u32) << k;
            }
        }
        let row_out = &mut scores[(y - y0) * w..(y - y0 + 1) * w];
        for i in 0..n {
            if (bright[i] | dark[i]) == 0 {
                continue;
            }
            if !(has_arc9(bright[i]) || has_arc9(dark[i])) {
                continue;
            }
            let x = cx0 + i;
            let c = data[y * stride + x] as i16;
            let mut d = [0i16; 16];
            for (k, &(dx, dy)) in CIRCLE.iter().enumerate() {
                let p = data
                    [((y as i64 + dy as i64) as usize) * stride + (x as i64 + dx as i64) as usize];
                d[k] = c - p as i16;
            }
            row_out[x - x0] = corner_score(&d);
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
    for y in ay0..ay1 {
        if y < map.y0 || y >= map.y0 + map.h {
            continue;
        }
        let row = &map.scores[(y - map.y0) * map.w..(y - map.y0 + 1) * map.w];
        for x in ax0..ax1 {
            if x < map.x0 || x >= map.x0 + map.w {
                continue;
            }
            let v = row[x - map.x0];
            if v < t {
                continue;
            }
            if v > s(x - 1, y - 1)
                && v > s(x, y - 1)
                && v > s(x + 1, y - 1)
                && v > s(x - 1, y)
                && v > s(x + 1, y)
                && v > s(x - 1, y + 1)
                && v > s(x, y + 1)
                && v > s(x + 1, y + 1)
            {
                out.push(Corner {
                    x: x as u32,
                    y: y as u32,
                    score: v,
                });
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
