//! Image pyramid (bilinear down-sampling, each level from the previous one, as ORB-SLAM2's
//! `ComputePyramid`) and the 7x7, sigma 2 Gaussian blur applied before descriptors.

use nfslam_geometry::GreyImage;

/// OpenCV's `cvRound` for floats: round half to even.
#[inline]
pub(crate) fn cv_round(v: f32) -> i32 {
    // Adding and subtracting 1.5 * 2^23 rounds to nearest, ties to even, in the default FP mode
    // (exact for |v| < 2^22); far cheaper than the libm call `round_ties_even` becomes without
    // SSE4.1.
    const MAGIC: f32 = 12_582_912.0;
    if v.abs() < 4_194_304.0 {
        ((v + MAGIC) - MAGIC) as i32
    } else {
        v.round_ties_even() as i32
    }
}

/// `cv_round` for `|v| < 2^22` (branch-free, vectorisable).
#[inline]
pub(crate) fn cv_round_small(v: f32) -> i32 {
    // v + 1.5 * 2^23 holds round-half-even(v) in its low mantissa bits: read them directly
    // (no float-to-int conversion, so loops of it vectorise).
    const MAGIC: f32 = 12_582_912.0;
    (v + MAGIC).to_bits() as i32 - MAGIC.to_bits() as i32
}

/// Bilinear resize of an 8-bit image with OpenCV's `INTER_LINEAR` conventions: pixel centres
/// aligned (`sx = (dx + 0.5) * scale - 0.5`), 11-bit fixed-point weights, edge clamping, and the
/// rounding of OpenCV's vectorised vertical pass.
pub fn resize_linear(src: &GreyImage, dw: u32, dh: u32) -> GreyImage {
    const BITS: i32 = 11;
    const ONE: i32 = 1 << BITS;
    let sw = src.width as usize;
    let sh = src.height as usize;
    let dwu = dw as usize;
    let dhu = dh as usize;
    if sw == 0 || sh == 0 || dwu == 0 || dhu == 0 {
        return GreyImage::new(dw, dh);
    }
    let scale_x = 1.0 / (dw as f64 / sw as f64);
    let scale_y = 1.0 / (dh as f64 / sh as f64);
    let coeffs = |d: usize, scale: f64, n: usize| -> (usize, i32, i32) {
        let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
        let mut s = f.floor() as i64;
        let mut frac = f - s as f32;
        if s < 0 {
            s = 0;
            frac = 0.0;
        }
        if s as usize >= n - 1 {
            s = n as i64 - 1;
            frac = 0.0;
        }
        let c0 = cv_round((1.0 - frac) * ONE as f32).clamp(-32768, 32767);
        (s as usize, c0, ONE - c0)
    };
    // Per destination column: the first source column and the two weights (as f32, exact).
    // The second column is the next one, except at the right edge where its weight is 0
    // (`frac = 0` there), so each destination column reads one adjacent pair of pixels.
    let mut ix = vec![0u32; dwu];
    let mut wx0 = vec![0f32; dwu];
    let mut wx1 = vec![0f32; dwu];
    for d in 0..dwu {
        let (sx, a0, a1) = coeffs(d, scale_x, sw);
        debug_assert!(sx + 1 < sw || a1 == 0);
        ix[d] = sx as u32;
        wx0[d] = a0 as f32;
        wx1[d] = a1 as f32;
    }
    // Columns whose pair lies inside the row (all but a few at the right edge).
    let n_pair = ix.iter().take_while(|&&i| (i as usize) + 1 < sw).count();
    let stride = src.stride as usize;
    // Horizontal pass, stored as OpenCV's vertical SIMD pass consumes it: `(row value) >> 4`,
    // which fits 15 bits. First the pixel pairs are gathered (scalar loads), then the weighted
    // sums run in f32 lanes: `p0 w0 + p1 w1 < 2^20` is exact, and `floor(v / 16)` is read from
    // the mantissa of `v / 16 - 15/32 + 1.5 * 2^23` (`v / 16` has a fractional part of k/16, so
    // the shifted value is never a rounding tie).
    let mut pairs = vec![0u16; dwu];
    let hrow = |y: usize, out: &mut [u16], pairs: &mut [u16]| {
        let row = &src.data[y * stride..y * stride + sw];
        for (p, &i) in pairs[..n_pair].iter_mut().zip(&ix[..n_pair]) {
            let i = i as usize;
            *p = u16::from_le_bytes([row[i], row[i + 1]]);
        }
        for d in n_pair..dwu {
            pairs[d] = row[ix[d] as usize] as u16;
        }
        const MAGIC: f32 = 12_582_912.0;
        let (out, pairs, wx0, wx1) = (&mut out[..dwu], &pairs[..dwu], &wx0[..dwu], &wx1[..dwu]);
        for d in 0..dwu {
            let p0 = (pairs[d] & 0xff) as f32;
            let p1 = (pairs[d] >> 8) as f32;
            let v = (p0 * wx0[d] + p1 * wx1[d]) * 0.0625 - 15.0 / 32.0 + MAGIC;
            out[d] = (v.to_bits() as i32 - MAGIC.to_bits() as i32) as u16;
        }
    };
    let mut dst = GreyImage::new(dw, dh);
    let mut r0 = vec![0u16; dwu];
    let mut r1 = vec![0u16; dwu];
    let mut rows_in: (usize, usize) = (usize::MAX, usize::MAX);
    for dy in 0..dhu {
        let (sy, b0, b1) = coeffs(dy, scale_y, sh);
        let sy1 = (sy + 1).min(sh - 1);
        if rows_in != (sy, sy1) {
            if rows_in.1 == sy {
                std::mem::swap(&mut r0, &mut r1);
            } else {
                hrow(sy, &mut r0, &mut pairs);
            }
            hrow(sy1, &mut r1, &mut pairs);
            rows_in = (sy, sy1);
        }
        let (b0, b1) = (b0 as u16, b1 as u16);
        let out = &mut dst.data[dy * dwu..(dy + 1) * dwu];
        // OpenCV's VResizeLinearVec_32s8u: mulhi(r0 >> 4, b0) + mulhi(r1 >> 4, b1), then
        // (x + 2) >> 2 (i16 arithmetic, pmulhw). The weights are in [0, 2048] and the rows in
        // [0, 32640]: all non-negative, so the unsigned high product (pmulhuw) is the same and
        // nothing wraps.
        vertical_row(out, &r0, &r1, b0, b1);
    }
    dst
}

/// The vertical pass of [`resize_linear`] for one output row (its own function: inlined into
/// the row loop it stayed scalar).
#[inline(never)]
fn vertical_row(out: &mut [u8], r0: &[u16], r1: &[u16], b0: u16, b1: u16) {
    let n = out.len().min(r0.len()).min(r1.len());
    let (out, r0, r1) = (&mut out[..n], &r0[..n], &r1[..n]);
    for i in 0..n {
        let x = ((r0[i] as u32 * b0 as u32) >> 16) as u16;
        let y = ((r1[i] as u32 * b1 as u32) >> 16) as u16;
        out[i] = (x.wrapping_add(y).wrapping_add(2) >> 2).min(255) as u8;
    }
}

/// Fixed-point 7-tap Gaussian, sigma 2, weights summing to 256 (rounded from the normalised
/// continuous kernel, the remainder put on the centre tap).
const GAUSS7: [u32; 7] = [18, 34, 49, 54, 49, 34, 18];

/// Reflect-101 index (`gfedcb|abcdefgh|gfedcba`), OpenCV's `BORDER_REFLECT_101`.
#[inline]
fn reflect101(i: isize, n: isize) -> usize {
    if n == 1 {
        return 0;
    }
    let mut i = i;
    loop {
        if i < 0 {
            i = -i;
        } else if i >= n {
            i = 2 * n - 2 - i;
        } else {
            return i as usize;
        }
    }
}

/// 7x7 Gaussian blur, sigma 2, border reflect-101 (`GaussianBlur(img, img, Size(7, 7), 2, 2,
/// BORDER_REFLECT_101)`), separable with 8-bit fixed-point taps: an exact vertical pass in u16,
/// then a horizontal pass with per-tap `(v * w) >> 8` (`pmulhuw`) and rounding, all in 16-bit
/// lanes. Within one grey level of the exact fixed-point result.
pub fn gaussian_blur_7x7(src: &GreyImage) -> GreyImage {
    let w = src.width as usize;
    let h = src.height as usize;
    let stride = src.stride as usize;
    let mut dst = GreyImage::new(src.width, src.height);
    if w == 0 || h == 0 {
        return dst;
    }
    let g16: [u16; 7] = GAUSS7.map(|v| v as u16);
    let g_hi: [u16; 7] = GAUSS7.map(|v| (v << 8) as u16);
    let mut vert = vec![0u16; w];
    let mut padded = vec![0u16; w + 6];
    for y in 0..h {
        let rows: [&[u8]; 7] = std::array::from_fn(|k| {
            let sy = reflect101(y as isize + k as isize - 3, h as isize);
            &src.data[sy * stride..sy * stride + w]
        });
        let vert = &mut vert[..w];
        let (r0, r1, r2, r3) = (&rows[0][..w], &rows[1][..w], &rows[2][..w], &rows[3][..w]);
        let (r4, r5, r6) = (&rows[4][..w], &rows[5][..w], &rows[6][..w]);
        for x in 0..w {
            vert[x] = g16[0] * r0[x] as u16
                + g16[1] * r1[x] as u16
                + g16[2] * r2[x] as u16
                + g16[3] * r3[x] as u16
                + g16[4] * r4[x] as u16
                + g16[5] * r5[x] as u16
                + g16[6] * r6[x] as u16;
        }
        padded[3..w + 3].copy_from_slice(vert);
        for i in (0..3).chain(w + 3..w + 6) {
            padded[i] = vert[reflect101(i as isize - 3, w as isize)];
        }
        let out = &mut dst.data[y * w..(y + 1) * w];
        let p: [&[u16]; 7] = std::array::from_fn(|k| &padded[k..k + w]);
        let (p0, p1, p2, p3, p4, p5, p6) = (p[0], p[1], p[2], p[3], p[4], p[5], p[6]);
        let mulhi = |v: u16, g: u16| ((v as u32 * g as u32) >> 16) as u16;
        for x in 0..w {
            let a = 128u16
                + mulhi(p0[x], g_hi[0])
                + mulhi(p1[x], g_hi[1])
                + mulhi(p2[x], g_hi[2])
                + mulhi(p3[x], g_hi[3])
                + mulhi(p4[x], g_hi[4])
                + mulhi(p5[x], g_hi[5])
                + mulhi(p6[x], g_hi[6]);
            out[x] = (a >> 8) as u8;
        }
    }
    dst
}

/// One image at every pyramid level (level 0 is the input, copied with `stride == width`).
#[derive(Clone, Debug)]
pub struct Pyramid {
    /// Level images.
    pub levels: Vec<GreyImage>,
    /// The same levels blurred (7x7, sigma 2) for descriptors.
    pub blurred: Vec<GreyImage>,
}

/// Per-level scale factors as ORB-SLAM2 computes them in `f32`: `s[0] = 1`, `s[i] = s[i-1] * f`.
pub fn scale_factors(scale_factor: f32, n_levels: usize) -> Vec<f32> {
    let mut s = vec![1.0f32; n_levels];
    for i in 1..n_levels {
        s[i] = s[i - 1] * scale_factor;
    }
    s
}

impl Pyramid {
    /// Builds the pyramid: level `i` has size `cvRound(w / s_i) x cvRound(h / s_i)` and is resized
    /// from level `i - 1`.
    pub fn build(img: &GreyImage, scales: &[f32]) -> Self {
        Self::from_levels(Self::build_levels(img, scales))
    }

    /// The level images alone (no blur), as [`build`](Self::build) makes them.
    pub fn build_levels(img: &GreyImage, scales: &[f32]) -> Vec<GreyImage> {
        let mut levels: Vec<GreyImage> = Vec::with_capacity(scales.len());
        let base = if img.stride == img.width {
            img.clone()
        } else {
            let mut c = GreyImage::new(img.width, img.height);
            for y in 0..img.height {
                let w = img.width as usize;
                c.data[y as usize * w..(y as usize + 1) * w].copy_from_slice(img.row(y));
            }
            c
        };
        levels.push(base);
        for &s in &scales[1..] {
            let inv = 1.0f32 / s;
            let w = cv_round(img.width as f32 * inv).max(1) as u32;
            let h = cv_round(img.height as f32 * inv).max(1) as u32;
            let prev = levels.last().expect("level 0 exists");
            levels.push(resize_linear(prev, w, h));
        }
        levels
    }

    /// A pyramid of given levels: blurs each one.
    pub fn from_levels(levels: Vec<GreyImage>) -> Self {
        let blurred = levels.iter().map(gaussian_blur_7x7).collect();
        Self { levels, blurred }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cv_round_is_ties_to_even() {
        for (v, r) in [
            (0.5, 0),
            (1.5, 2),
            (2.5, 2),
            (-0.5, 0),
            (-1.5, -2),
            (1.49, 1),
            (-2.51, -3),
        ] {
            assert_eq!(cv_round(v), r, "{v}");
        }
        for i in -2000..2000 {
            let v = i as f32 * 0.137;
            assert_eq!(cv_round(v), v.round_ties_even() as i32);
            assert_eq!(cv_round_small(v), v.round_ties_even() as i32);
        }
        for v in [0.5f32, 1.5, 2.5, -0.5, -1.5, -2.5, 18.49, -18.5] {
            assert_eq!(cv_round_small(v), v.round_ties_even() as i32, "{v}");
        }
    }

    #[test]
    fn blur_keeps_constant_images_and_mass() {
        let img = GreyImage::from_vec(9, 5, vec![77; 45]).unwrap();
        assert_eq!(gaussian_blur_7x7(&img).data, vec![77; 45]);
        // An impulse spreads as the outer product of the kernel.
        let mut imp = GreyImage::new(21, 21);
        imp.set(10, 10, 255);
        let b = gaussian_blur_7x7(&imp);
        let sum: u32 = b.data.iter().map(|&v| v as u32).sum();
        assert!((sum as i32 - 255).abs() <= 25, "mass {sum}");
        assert!(b.get(10, 10) > b.get(11, 10) && b.get(11, 10) > b.get(12, 10));
        assert_eq!(b.get(9, 10), b.get(11, 10));
        assert_eq!(b.get(10, 14), 0);
    }

    #[test]
    fn blur_is_within_one_level_of_the_exact_convolution() {
        let mut img = GreyImage::new(40, 30);
        let mut s = 12345u64;
        for y in 0..30 {
            for x in 0..40 {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                img.set(x, y, (s >> 56) as u8);
            }
        }
        let b = gaussian_blur_7x7(&img);
        // Reference: the same 8-bit taps (within 1.5/256 of the normalised Gaussian
        // exp(-i^2 / 8)) in exact arithmetic; this checks the fixed-point passes.
        let g: Vec<f64> = GAUSS7.iter().map(|&v| v as f64).collect();
        let sum: f64 = g.iter().sum();
        let cont: Vec<f64> = (-3..=3)
            .map(|i: i32| (-(i * i) as f64 / 8.0).exp())
            .collect();
        let csum: f64 = cont.iter().sum();
        for (q, c) in g.iter().zip(&cont) {
            assert!(
                (q / 256.0 - c / csum).abs() < 1.5 / 256.0,
                "tap {q} vs {}",
                c / csum
            );
        }
        let mut off = 0;
        for y in 0..30isize {
            for x in 0..40isize {
                let mut a = 0.0;
                for (j, gy) in g.iter().enumerate() {
                    for (i, gx) in g.iter().enumerate() {
                        let yy = reflect101(y + j as isize - 3, 30);
                        let xx = reflect101(x + i as isize - 3, 40);
                        a += gx * gy * img.get(xx as u32, yy as u32) as f64;
                    }
                }
                let exact = a / (sum * sum);
                let d = (b.get(x as u32, y as u32) as f64 - exact).abs();
                assert!(
                    d <= 1.0,
                    "({x},{y}): {} vs {exact}",
                    b.get(x as u32, y as u32)
                );
                off += (d > 0.5) as usize;
            }
        }
        assert!(off < 60, "{off} of 1200 pixels not rounded to nearest");
    }

    #[test]
    fn resize_of_a_ramp_is_a_ramp() {
        // A horizontal ramp p = 2x; bilinear with centre alignment gives 2 * ((dx + 0.5) * s - 0.5).
        let w = 120u32;
        let mut img = GreyImage::new(w, 10);
        for y in 0..10 {
            for x in 0..w {
                img.set(x, y, (2 * x) as u8);
            }
        }
        let dw = 100;
        let r = resize_linear(&img, dw, 8);
        let s = w as f64 / dw as f64;
        for dx in 1..dw - 1 {
            let expect = 2.0 * ((dx as f64 + 0.5) * s - 0.5);
            let got = r.get(dx, 4) as f64;
            assert!((got - expect).abs() <= 1.0, "dx {dx}: {got} vs {expect}");
        }
    }

    /// OpenCV's `INTER_LINEAR` for 8-bit images written out in integers: 11-bit weights, the
    /// horizontal sums `>> 4`, then the vertical pass's `mulhi` (`(a * b) >> 16`) and
    /// `(x + 2) >> 2`, per pixel.
    fn reference_resize(src: &GreyImage, dw: u32, dh: u32) -> GreyImage {
        let (sw, sh) = (src.width as usize, src.height as usize);
        let coeffs = |d: usize, scale: f64, n: usize| -> (usize, usize, i32, i32) {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let (mut s, mut frac) = (f.floor() as i64, f - f.floor());
            if s < 0 {
                (s, frac) = (0, 0.0);
            }
            if s as usize >= n - 1 {
                (s, frac) = (n as i64 - 1, 0.0);
            }
            let c0 = ((1.0 - frac) * 2048.0).round_ties_even() as i32;
            let s = s as usize;
            (s, (s + 1).min(n - 1), c0, 2048 - c0)
        };
        let mut dst = GreyImage::new(dw, dh);
        for dy in 0..dh as usize {
            let (y0, y1, b0, b1) = coeffs(dy, sh as f64 / dh as f64, sh);
            for dx in 0..dw as usize {
                let (x0, x1, a0, a1) = coeffs(dx, sw as f64 / dw as f64, sw);
                let h = |y: usize| {
                    (src.get(x0 as u32, y as u32) as i32 * a0
                        + src.get(x1 as u32, y as u32) as i32 * a1)
                        >> 4
                };
                let v = (((h(y0) * b0) >> 16) + ((h(y1) * b1) >> 16) + 2) >> 2;
                dst.set(dx as u32, dy as u32, v.clamp(0, 255) as u8);
            }
        }
        dst
    }

    #[test]
    fn resize_matches_the_integer_reference() {
        let mut s = 99u64;
        for &(w, h, dw, dh) in &[
            (1241, 40, 1034, 33),
            (97, 61, 81, 51),
            (50, 30, 50, 30),
            (20, 9, 37, 17),
            (7, 5, 2, 2),
        ] {
            let mut img = GreyImage::new(w, h);
            for y in 0..h {
                for x in 0..w {
                    s = s
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    img.set(x, y, (s >> 56) as u8);
                }
            }
            let got = resize_linear(&img, dw, dh);
            assert_eq!(
                got.data,
                reference_resize(&img, dw, dh).data,
                "{w}x{h} -> {dw}x{dh}"
            );
        }
    }

    #[test]
    fn pyramid_sizes_follow_orbslam2() {
        let img = GreyImage::new(1241, 376);
        let s = scale_factors(1.2, 8);
        let p = Pyramid::build(&img, &s);
        let sizes: Vec<(u32, u32)> = p.levels.iter().map(|l| (l.width, l.height)).collect();
        assert_eq!(sizes[0], (1241, 376));
        assert_eq!(sizes[1], (1034, 313));
        assert_eq!(sizes[7], (346, 105));
    }
}
