//! `nfslam eval traj --plot FILE`: a top view of ground truth and estimate as a PNG.
//!
//! The view looks down on the x-z plane of the world (KITTI camera frame: x right, z forward,
//! so the first camera looks up the image). Ground truth is drawn in grey, the aligned
//! estimate over it coloured by its position error (blue = 0, through green and yellow, to
//! red = the largest error), with a colour bar and a scale bar. Equal scale on both axes.
//! Labels use a built-in 5x7 pixel font, so nothing outside this file is needed.

use std::path::Path;

use nalgebra::Vector3;

use crate::io::EvalError;

/// Image width and height in pixels.
const W: usize = 1000;
const H: usize = 800;
/// Plot area: left, top, right, bottom margins.
const MARGIN: [usize; 4] = [40, 50, 140, 60];

struct Canvas {
    px: Vec<[u8; 3]>,
}

impl Canvas {
    fn new() -> Self {
        Self {
            px: vec![[255, 255, 255]; W * H],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            self.px[y as usize * W + x as usize] = c;
        }
    }

    /// A line of width `w` pixels (a disc stamped along the segment).
    fn line(&mut self, a: (f64, f64), b: (f64, f64), w: f64, c: [u8; 3]) {
        let len = (b.0 - a.0).hypot(b.1 - a.1);
        let steps = (len * 2.0).ceil().max(1.0) as usize;
        let r = w / 2.0;
        let ri = r.ceil() as i64;
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
            for dy in -ri..=ri {
                for dx in -ri..=ri {
                    let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
                    if ((px as f64 - x).powi(2) + (py as f64 - y).powi(2)).sqrt() <= r + 0.25 {
                        self.set(px, py, c);
                    }
                }
            }
        }
    }

    fn rect(&mut self, x0: usize, y0: usize, x1: usize, y1: usize, c: [u8; 3]) {
        for y in y0..y1 {
            for x in x0..x1 {
                self.set(x as i64, y as i64, c);
            }
        }
    }

    /// Text at (x, y) (top left), `scale` pixels per font pixel.
    fn text(&mut self, x: usize, y: usize, s: &str, scale: usize, c: [u8; 3]) {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.rect(
                            cx + col * scale,
                            y + row * scale,
                            cx + (col + 1) * scale,
                            y + (row + 1) * scale,
                            c,
                        );
                    }
                }
            }
            cx += 6 * scale;
        }
    }

    fn write_png(&self, path: &Path) -> Result<(), EvalError> {
        let io = |source| EvalError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::create(path).map_err(io)?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), W as u32, H as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let to_io = |e: png::EncodingError| std::io::Error::other(e.to_string());
        let mut w = enc.write_header().map_err(|e| io(to_io(e)))?;
        let bytes: Vec<u8> = self.px.iter().flatten().copied().collect();
        w.write_image_data(&bytes).map_err(|e| io(to_io(e)))?;
        w.finish().map_err(|e| io(to_io(e)))
    }
}

/// Colour of `t` in [0, 1]: blue, cyan, green, yellow, red.
fn colour(t: f64) -> [u8; 3] {
    let stops: [[f64; 3]; 5] = [
        [40.0, 60.0, 220.0],
        [0.0, 190.0, 230.0],
        [30.0, 190.0, 60.0],
        [240.0, 200.0, 0.0],
        [220.0, 30.0, 30.0],
    ];
    let t = t.clamp(0.0, 1.0) * 4.0;
    let i = (t.floor() as usize).min(3);
    let f = t - i as f64;
    let c = |k: usize| (stops[i][k] + (stops[i + 1][k] - stops[i][k]) * f).round() as u8;
    [c(0), c(1), c(2)]
}

/// A "nice" scale bar length (1, 2 or 5 times a power of ten) near `target` metres.
fn nice(target: f64) -> f64 {
    let p = 10f64.powf(target.max(1e-6).log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .rfind(|&v| v <= target)
        .unwrap_or(p)
}

fn fmt_m(v: f64) -> String {
    if v >= 10.0 {
        format!("{v:.0} M")
    } else if v >= 1.0 {
        format!("{v:.1} M")
    } else if v >= 0.01 {
        format!("{v:.3} M")
    } else {
        format!("{v:.4} M")
    }
}

/// Three significant digits and the unit, at most 6 characters for errors under 1000 m.
fn fmt_short(v: f64) -> String {
    if v >= 100.0 {
        format!("{v:.0} M")
    } else if v >= 10.0 {
        format!("{v:.1} M")
    } else if v >= 1.0 {
        format!("{v:.2} M")
    } else {
        format!("{:.0} CM", v * 100.0)
    }
}

/// Writes the top view: `gt` and `est` positions (paired, the estimate already aligned),
/// `title` above the plot (upper-case letters, digits and `.,:%()-/+=` are drawn; other
/// characters become spaces).
pub fn plot_top_view(
    path: &Path,
    gt: &[Vector3<f64>],
    est: &[Vector3<f64>],
    title: &str,
) -> Result<(), EvalError> {
    if gt.len() != est.len() || gt.len() < 2 {
        return Err(EvalError::NotEnough(format!(
            "a plot needs at least two paired poses, got {} and {}",
            gt.len(),
            est.len()
        )));
    }
    let errs: Vec<f64> = gt.iter().zip(est).map(|(g, e)| (g - e).norm()).collect();
    let max_err = errs.iter().copied().fold(0.0, f64::max).max(1e-9);
    // Bounds of both paths in (x, z).
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in gt.iter().chain(est) {
        lo = [lo[0].min(p.x), lo[1].min(p.z)];
        hi = [hi[0].max(p.x), hi[1].max(p.z)];
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1.0);
    let (aw, ah) = (
        (W - MARGIN[0] - MARGIN[2]) as f64,
        (H - MARGIN[1] - MARGIN[3]) as f64,
    );
    let scale = (aw / (hi[0] - lo[0]).max(span * 0.05)).min(ah / (hi[1] - lo[1]).max(span * 0.05));
    let cx = (lo[0] + hi[0]) / 2.0;
    let cz = (lo[1] + hi[1]) / 2.0;
    let to_px = |p: &Vector3<f64>| {
        (
            MARGIN[0] as f64 + aw / 2.0 + (p.x - cx) * scale,
            MARGIN[1] as f64 + ah / 2.0 - (p.z - cz) * scale,
        )
    };
    let mut c = Canvas::new();
    // Frame of the plot area.
    let grey = [200, 200, 200];
    c.rect(MARGIN[0], MARGIN[1], W - MARGIN[2], MARGIN[1] + 1, grey);
    c.rect(
        MARGIN[0],
        H - MARGIN[3],
        W - MARGIN[2],
        H - MARGIN[3] + 1,
        grey,
    );
    c.rect(MARGIN[0], MARGIN[1], MARGIN[0] + 1, H - MARGIN[3], grey);
    c.rect(
        W - MARGIN[2],
        MARGIN[1],
        W - MARGIN[2] + 1,
        H - MARGIN[3] + 1,
        grey,
    );
    for w in gt.windows(2) {
        c.line(to_px(&w[0]), to_px(&w[1]), 5.0, [150, 150, 150]);
    }
    for (i, w) in est.windows(2).enumerate() {
        // Each segment in the colour of the error where it ends.
        c.line(
            to_px(&w[0]),
            to_px(&w[1]),
            2.5,
            colour(errs[i + 1] / max_err),
        );
    }
    // Start marker.
    let s = to_px(&gt[0]);
    c.rect(
        (s.0 - 4.0).max(0.0) as usize,
        (s.1 - 4.0).max(0.0) as usize,
        (s.0 + 5.0) as usize,
        (s.1 + 5.0) as usize,
        [0, 0, 0],
    );
    // Title and legend.
    let black = [0, 0, 0];
    c.text(MARGIN[0], 12, &title.to_uppercase(), 2, black);
    let ly = H - MARGIN[3] + 22;
    c.rect(MARGIN[0], ly + 4, MARGIN[0] + 30, ly + 9, [150, 150, 150]);
    c.text(MARGIN[0] + 38, ly, "GROUND TRUTH", 2, black);
    for k in 0..30 {
        c.rect(
            MARGIN[0] + 230 + k,
            ly + 5,
            MARGIN[0] + 231 + k,
            ly + 8,
            colour(k as f64 / 29.0),
        );
    }
    c.text(MARGIN[0] + 268, ly, "ESTIMATE (ERROR)", 2, black);
    // Scale bar: about a fifth of the plot width.
    let bar_m = nice(aw / scale / 5.0);
    let bar_px = (bar_m * scale).round() as usize;
    let bx = W - MARGIN[2] - bar_px;
    c.rect(bx, ly + 5, bx + bar_px, ly + 8, black);
    c.rect(bx, ly + 1, bx + 2, ly + 12, black);
    c.rect(bx + bar_px - 2, ly + 1, bx + bar_px, ly + 12, black);
    let label = fmt_m(bar_m);
    c.text(bx + bar_px / 2 - label.len() * 6, ly + 16, &label, 2, black);
    // Colour bar: error from 0 (bottom) to max (top).
    let (x0, y0, y1) = (W - MARGIN[2] + 14, MARGIN[1] + 30, H - MARGIN[3] - 20);
    for y in y0..y1 {
        let t = (y1 - 1 - y) as f64 / (y1 - y0 - 1) as f64;
        c.rect(x0, y, x0 + 24, y + 1, colour(t));
    }
    c.text(x0, y0 - 22, "ERROR", 2, black);
    c.text(x0 + 30, y0, &fmt_short(max_err), 2, black);
    c.text(
        x0 + 30,
        (y0 + y1) / 2 - 7,
        &fmt_short(max_err / 2.0),
        2,
        black,
    );
    c.text(x0 + 30, y1 - 14, "0 M", 2, black);
    c.write_png(path)
}

/// The 5x7 glyph of a character (rows top to bottom, bit 4 = leftmost column).
fn glyph(ch: char) -> [u8; 7] {
    match ch {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        _ => [0; 7],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png_with_both_paths() {
        let dir = std::env::temp_dir().join(format!("nfslam-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("top.png");
        let gt: Vec<Vector3<f64>> = (0..100)
            .map(|i| {
                let a = i as f64 * 0.05;
                Vector3::new(30.0 * a.sin(), 0.0, 30.0 * (1.0 - a.cos()))
            })
            .collect();
        let est: Vec<Vector3<f64>> = gt
            .iter()
            .enumerate()
            .map(|(i, p)| p + Vector3::new(0.02 * i as f64, 0.0, 0.0))
            .collect();
        plot_top_view(&path, &gt, &est, "ATE 1.23 M (0.5 %)").unwrap();
        if let Ok(keep) = std::env::var("NFSLAM_KEEP_PLOT") {
            std::fs::copy(&path, keep).unwrap();
        }
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (W as u32, H as u32));
        let px = |x: usize, y: usize| &buf[3 * (y * W + x)..3 * (y * W + x) + 3];
        // The largest error (last pose) is drawn red; the ground-truth start is under the
        // black start marker; the colour bar's top is red too.
        let count = |c: [u8; 3]| (0..W * H).filter(|&i| buf[3 * i..3 * i + 3] == c).count();
        assert!(count([150, 150, 150]) > 500, "ground truth drawn");
        assert!(count(colour(1.0)) > 50, "estimate coloured by error");
        assert_eq!(px(W - MARGIN[2] + 20, MARGIN[1] + 30), colour(1.0));
        assert!(plot_top_view(&path, &gt[..1], &est[..1], "").is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn nice_scale_bar_lengths() {
        assert_eq!(nice(7.0), 5.0);
        assert_eq!(nice(0.3), 0.2);
        assert_eq!(nice(100.0), 100.0);
        assert_eq!(nice(19.0), 10.0);
    }
}
