//! Orients every mesh of the given directories and writes contact sheets (side view from the
//! left with the front to the right and up at the top, and a top view with the front to the
//! right) to check the orientation by eye; prints one line of the report per mesh.
//!
//! `cargo run --release -p nfslam-mesh --example car_survey -- OUT_DIR DIR...`

use nfslam_mesh::Mesh;
use nfslam_mesh::orient::orient_car;
use nfslam_mesh::overrides::Overrides;
use std::path::PathBuf;

const CELL_W: usize = 240;
const CELL_H: usize = 100;
const COLS: usize = 4;

/// Splat-renders samples of the mesh, orthographic: image u along `ax_u`, v along `ax_v`,
/// nearest = largest `depth_sign * p[ax_d]`.
fn render(
    m: &Mesh,
    img: &mut [u8],
    stride: usize,
    (ox, oy, w, h): (usize, usize, usize, usize),
    axes: (usize, usize, usize, f64),
) {
    let (au, av, ad, sd) = axes;
    let (lo, hi) = m.bounds();
    let span = (hi[au] - lo[au]).max((hi[av] - lo[av]) * w as f64 / h as f64) * 1.05;
    let cu = 0.5 * (lo[au] + hi[au]);
    let cv = 0.5 * (lo[av] + hi[av]);
    let px = span / w as f64;
    let mut zbuf = vec![f64::NEG_INFINITY; w * h];
    let mut col = vec![0u8; w * h];
    let n = 300_000;
    // Per-triangle normals for shading: sample triangles explicitly.
    let area: Vec<f64> = (0..m.triangles.len()).map(|t| m.triangle_area(t)).collect();
    let total: f64 = area.iter().sum();
    let mut rng = 0x1234_5678_u64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    for (t, a) in area.iter().enumerate() {
        let k = (a / total * n as f64).ceil() as usize;
        let [p0, p1, p2] = m.triangle(t);
        let e1 = [p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]];
        let e2 = [p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]];
        let nr = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        let nl = (nr[0] * nr[0] + nr[1] * nr[1] + nr[2] * nr[2])
            .sqrt()
            .max(1e-300);
        let shade = (40.0 + 215.0 * (nr[ad] / nl).abs()) as u8;
        for _ in 0..k {
            let (mut r1, mut r2) = (next(), next());
            if r1 + r2 > 1.0 {
                r1 = 1.0 - r1;
                r2 = 1.0 - r2;
            }
            let p = [
                p0[0] + r1 * e1[0] + r2 * e2[0],
                p0[1] + r1 * e1[1] + r2 * e2[1],
                p0[2] + r1 * e1[2] + r2 * e2[2],
            ];
            let u = ((p[au] - cu) / px + w as f64 / 2.0) as isize;
            let v = ((p[av] - cv) / px + h as f64 / 2.0) as isize;
            if u < 0 || v < 0 || u >= w as isize || v >= h as isize {
                continue;
            }
            let i = v as usize * w + u as usize;
            let d = sd * p[ad];
            if d > zbuf[i] {
                zbuf[i] = d;
                col[i] = shade;
            }
        }
    }
    for y in 0..h {
        for x in 0..w {
            img[(oy + y) * stride + ox + x] = if zbuf[y * w + x].is_finite() {
                col[y * w + x]
            } else {
                255
            };
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = PathBuf::from(&args[1]);
    std::fs::create_dir_all(&out).unwrap();
    let mut files: Vec<PathBuf> = Vec::new();
    for d in &args[2..] {
        let mut f: Vec<PathBuf> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "ply" || e == "obj"))
            .collect();
        f.sort();
        files.extend(f);
    }
    let only: Option<String> = std::env::var("ONLY").ok();
    if let Some(o) = &only {
        files.retain(|f| o.split(',').any(|n| f.to_string_lossy().contains(n)));
    }
    let per_sheet = 24;
    for (sheet, chunk) in files.chunks(per_sheet).enumerate() {
        let rows = chunk.len().div_ceil(COLS);
        let stride = COLS * (CELL_W + 4);
        let height = rows * (2 * CELL_H + 8);
        let mut img = vec![0u8; stride * height];
        for (i, f) in chunk.iter().enumerate() {
            let name = f.file_stem().unwrap().to_string_lossy().to_string();
            let m = match Mesh::read(f) {
                Ok(m) => m,
                Err(e) => {
                    println!("{name}: {e}");
                    continue;
                }
            };
            let ovr = Overrides::shipped()
                .lookup(&name, m.vertices.len(), m.triangles.len())
                .map(|e| e.correction.clone())
                .unwrap_or_default();
            let fr = match orient_car(&m, &ovr) {
                Ok(fr) => fr,
                Err(e) => {
                    println!("{name}: {e}");
                    continue;
                }
            };
            let r = &fr.report;
            println!(
                "sheet {sheet} cell {i:2} (row {} col {}) {name:10} fwd {:>6} up {:>6} {:>12} dims {:.2} {:.2} {:.2} sym {:.3} upm {:.2} frontm {:.3} {}",
                i / COLS,
                i % COLS,
                r.forward,
                r.up,
                r.unit,
                r.dimensions[0],
                r.dimensions[1],
                r.dimensions[2],
                r.symmetry_ratio,
                r.up_margin,
                r.front_margin,
                r.warnings.join("; ")
            );
            let om = fr.transform_mesh(&m);
            let shown = om;
            let ox = (i % COLS) * (CELL_W + 4);
            let oy = (i / COLS) * (2 * CELL_H + 8);
            // Side view from the left (+z): image u = x (front on the right), v = y (down).
            render(
                &shown,
                &mut img,
                stride,
                (ox, oy, CELL_W, CELL_H),
                (0, 1, 2, 1.0),
            );
            // Top view from above (-y): image u = x, v = z.
            render(
                &shown,
                &mut img,
                stride,
                (ox, oy + CELL_H + 2, CELL_W, CELL_H),
                (0, 2, 1, -1.0),
            );
        }
        let path = out.join(format!("sheet{sheet}.png"));
        let file = std::fs::File::create(&path).unwrap();
        let mut enc =
            png::Encoder::new(std::io::BufWriter::new(file), stride as u32, height as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header().unwrap().write_image_data(&img).unwrap();
    }
}
