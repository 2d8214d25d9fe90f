//! Top-view pictures of an object evaluation: ground-truth boxes, estimated boxes and the
//! silhouettes of the reconstructed meshes, and the camera trajectory, one panel per
//! configuration, so a person can see what the numbers mean.
//!
//! The view is the ground plane (x, z) of the ground-truth world, turned so that the
//! trajectory's principal direction runs left to right. Colours: ground truth green
//! (procedural) or orange (real CAD mesh), estimates red with their mesh silhouette in light
//! red, the trajectory black. A small built-in 5x7 font writes each panel's label.

use std::path::Path;

use anyhow::Context as _;
use nfslam_eval::objects::OrientedBox;
use nfslam_mesh::Mesh;

/// RGB colour.
pub type Rgb = [u8; 3];

/// Ground truth, procedural car.
pub const GT_PROCEDURAL: Rgb = [20, 150, 40];
/// Ground truth, real CAD mesh.
pub const GT_REAL: Rgb = [230, 120, 0];
/// Estimated box.
pub const ESTIMATE: Rgb = [210, 30, 30];
/// Estimated mesh silhouette.
pub const SILHOUETTE: Rgb = [245, 185, 185];
/// Trajectory.
pub const TRAJECTORY: Rgb = [0, 0, 0];

/// One panel: what to draw for one configuration.
#[derive(Clone, Debug, Default)]
pub struct Panel {
    /// Label written in the top-left corner.
    pub label: String,
    /// Ground-truth boxes with their colour.
    pub truth: Vec<(OrientedBox, Rgb)>,
    /// Estimated boxes.
    pub estimates: Vec<OrientedBox>,
    /// Reconstructed meshes in the ground-truth world.
    pub meshes: Vec<Mesh>,
}

/// An RGB raster.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<Rgb>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            px: vec![[255, 255, 255]; w * h],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            self.px[y as usize * self.w + x as usize] = c;
        }
    }

    fn line(&mut self, a: [f64; 2], b: [f64; 2], c: Rgb, thick: i64) {
        let n = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let x = (a[0] + t * (b[0] - a[0])).round() as i64;
            let y = (a[1] + t * (b[1] - a[1])).round() as i64;
            for dx in 0..thick {
                for dy in 0..thick {
                    self.set(x + dx - thick / 2, y + dy - thick / 2, c);
                }
            }
        }
    }

    fn triangle(&mut self, p: [[f64; 2]; 3], c: Rgb) {
        // Pixel bounds of coordinate k, clipped below at 0 (above in the loops).
        let span = |k: usize| {
            let lo = p.iter().map(|q| q[k]).fold(f64::INFINITY, f64::min);
            let hi = p.iter().map(|q| q[k]).fold(f64::NEG_INFINITY, f64::max);
            (lo.floor().max(0.0) as i64, hi.ceil() as i64)
        };
        let ((xmin, xmax), (ymin, ymax)) = (span(0), span(1));
        let edge = |a: [f64; 2], b: [f64; 2], x: f64, y: f64| {
            (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
        };
        let area = edge(p[0], p[1], p[2][0], p[2][1]);
        if area.abs() < 1e-12 {
            return;
        }
        for y in ymin..=ymax.min(self.h as i64 - 1) {
            for x in xmin..=xmax.min(self.w as i64 - 1) {
                let (fx, fy) = (x as f64 + 0.5, y as f64 + 0.5);
                let w0 = edge(p[1], p[2], fx, fy) / area;
                let w1 = edge(p[2], p[0], fx, fy) / area;
                let w2 = edge(p[0], p[1], fx, fy) / area;
                if w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0 {
                    self.set(x, y, c);
                }
            }
        }
    }

    fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb, scale: i64) {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (1 << (4 - col)) != 0 {
                        for dx in 0..scale {
                            for dy in 0..scale {
                                self.set(cx + col * scale + dx, y + row as i64 * scale + dy, c);
                            }
                        }
                    }
                }
            }
            cx += 6 * scale;
        }
    }
}

/// 5x7 glyphs (rows top to bottom, 5 bits each) of the characters labels use.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [28, 18, 17, 17, 17, 18, 28],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 10, 4, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '/' => [1, 1, 2, 4, 8, 16, 16],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        _ => [0; 7],
    }
}

/// Ground-plane view: turns world (x, z) into image pixels.
struct View {
    origin: [f64; 2],
    axis_u: [f64; 2],
    axis_v: [f64; 2],
    scale: f64,
    margin: f64,
    umin: f64,
    vmin: f64,
}

impl View {
    fn px(&self, p: [f64; 2]) -> [f64; 2] {
        let d = [p[0] - self.origin[0], p[1] - self.origin[1]];
        let u = d[0] * self.axis_u[0] + d[1] * self.axis_u[1];
        let v = d[0] * self.axis_v[0] + d[1] * self.axis_v[1];
        [
            self.margin + (u - self.umin) * self.scale,
            self.margin + (v - self.vmin) * self.scale,
        ]
    }
}

/// Draws one PNG: the trajectory (ground-plane points) and one panel per configuration,
/// stacked vertically, at `pixels_per_metre`.
pub fn write_top_view(
    path: &Path,
    title: &str,
    trajectory: &[[f64; 2]],
    panels: &[Panel],
    pixels_per_metre: f64,
) -> anyhow::Result<()> {
    // Principal direction of the trajectory (and of the boxes, when it is too short).
    let mut pts: Vec<[f64; 2]> = trajectory.to_vec();
    for p in panels {
        for (b, _) in &p.truth {
            pts.push([b.center[0], b.center[2]]);
        }
    }
    if pts.is_empty() {
        pts.push([0.0, 0.0]);
    }
    let n = pts.len() as f64;
    let mean = [
        pts.iter().map(|p| p[0]).sum::<f64>() / n,
        pts.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    let (mut sxx, mut sxz, mut szz) = (0.0, 0.0, 0.0);
    for p in &pts {
        let (dx, dz) = (p[0] - mean[0], p[1] - mean[1]);
        sxx += dx * dx;
        sxz += dx * dz;
        szz += dz * dz;
    }
    let angle = 0.5 * (2.0 * sxz).atan2(sxx - szz);
    let axis_u = [angle.cos(), angle.sin()];
    // Image v down; keep the frame right-handed as seen from above (y down: x right, z up).
    let axis_v = [axis_u[1], -axis_u[0]];
    let mut view = View {
        origin: mean,
        axis_u,
        axis_v,
        scale: pixels_per_metre,
        margin: 12.0,
        umin: 0.0,
        vmin: 0.0,
    };
    // Extent: trajectory and boxes with their corners.
    let mut all = pts.clone();
    for p in panels {
        for b in p.truth.iter().map(|(b, _)| b).chain(&p.estimates) {
            all.extend(b.footprint());
        }
    }
    let uv: Vec<[f64; 2]> = all
        .iter()
        .map(|p| {
            let d = [p[0] - mean[0], p[1] - mean[1]];
            [
                d[0] * axis_u[0] + d[1] * axis_u[1],
                d[0] * axis_v[0] + d[1] * axis_v[1],
            ]
        })
        .collect();
    let (umin, umax) = uv.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
        (a.0.min(p[0]), a.1.max(p[0]))
    });
    let (vmin, vmax) = uv.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
        (a.0.min(p[1]), a.1.max(p[1]))
    });
    view.umin = umin;
    view.vmin = vmin;
    let label_h = 24usize;
    let pw = ((umax - umin) * pixels_per_metre + 2.0 * view.margin)
        .ceil()
        .clamp(64.0, 4000.0) as usize;
    let ph = ((vmax - vmin) * pixels_per_metre + 2.0 * view.margin)
        .ceil()
        .clamp(32.0, 2000.0) as usize
        + label_h;
    let panels_or_one = panels.len().max(1);
    let mut c = Canvas::new(pw, ph * panels_or_one + label_h);
    c.text(6, 6, title, TRAJECTORY, 2);
    for (k, p) in panels.iter().enumerate() {
        let oy = (label_h + k * ph) as f64;
        let at = |q: [f64; 2]| {
            let r = view.px(q);
            [r[0], r[1] + oy + label_h as f64]
        };
        for m in &p.meshes {
            for t in &m.triangles {
                let v = t.map(|i| {
                    let a = m.vertices[i as usize];
                    at([a[0], a[2]])
                });
                c.triangle(v, SILHOUETTE);
            }
        }
        for (b, col) in &p.truth {
            let f = b.footprint();
            for i in 0..4 {
                c.line(at(f[i]), at(f[(i + 1) % 4]), *col, 2);
            }
        }
        for b in &p.estimates {
            let f = b.footprint();
            for i in 0..4 {
                c.line(at(f[i]), at(f[(i + 1) % 4]), ESTIMATE, 1);
            }
            // Front edge marker: a tick from the centre towards the front.
            let (s, co) = b.yaw.sin_cos();
            let tip = [
                b.center[0] + 0.5 * b.dimensions[0] * co,
                b.center[2] - 0.5 * b.dimensions[0] * s,
            ];
            c.line(at([b.center[0], b.center[2]]), at(tip), ESTIMATE, 1);
        }
        for w in trajectory.windows(2) {
            c.line(at(w[0]), at(w[1]), TRAJECTORY, 2);
        }
        c.text(6, oy as i64 + 4, &p.label, TRAJECTORY, 2);
        // Panel separator.
        c.line([0.0, oy], [pw as f64, oy], [200, 200, 200], 1);
    }
    let file = std::fs::File::create(path).with_context(|| path.display().to_string())?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), c.w as u32, c.h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc
        .write_header()
        .with_context(|| path.display().to_string())?;
    let data: Vec<u8> = c.px.iter().flatten().copied().collect();
    w.write_image_data(&data)
        .with_context(|| path.display().to_string())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_top_view_has_the_boxes_the_trajectory_and_a_panel_per_configuration() {
        let gt = OrientedBox {
            center: [4.0, 0.8, 10.0],
            yaw: 1.5,
            dimensions: [4.2, 1.5, 1.8],
        };
        let est = OrientedBox {
            center: [4.3, 0.8, 10.2],
            ..gt
        };
        let traj: Vec<[f64; 2]> = (0..30).map(|i| [0.0, i as f64]).collect();
        let panel = |label: &str| Panel {
            label: label.into(),
            truth: vec![(gt, GT_PROCEDURAL)],
            estimates: vec![est],
            meshes: vec![Mesh {
                vertices: vec![[3.0, 0.0, 9.0], [5.0, 0.0, 9.0], [4.0, 0.0, 11.0]],
                normals: vec![],
                triangles: vec![[0, 1, 2]],
            }],
        };
        let dir = std::env::temp_dir().join(format!("nfslam-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("view.png");
        write_top_view(&p, "seq 00", &traj, &[panel("nf"), panel("dsp")], 8.0).unwrap();
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&p).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        let px: Vec<[u8; 3]> = buf[..info.buffer_size()]
            .chunks(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let count = |c: Rgb| px.iter().filter(|&&q| q == c).count();
        // Two panels: each colour drawn in both.
        assert!(count(GT_PROCEDURAL) > 2 * 40, "GT outlines");
        assert!(count(ESTIMATE) > 2 * 20, "estimate outlines");
        assert!(count(SILHOUETTE) > 2 * 20, "mesh silhouettes");
        assert!(count(TRAJECTORY) > 2 * 100, "trajectory and labels");
        // Trajectory along z (29 m) is the long side of the picture.
        assert!(
            info.width > 29 * 8 && info.width < 29 * 8 + 200,
            "{}",
            info.width
        );
        assert!(info.height > 2 * info.width / 10);
    }
}
