//! Makes every mesh of the given directories solid and writes contact sheets: per mesh the
//! solid's slice at the centre plane (z = 0, dark = inside) and at mid-height (y = 0), with
//! the outer samples near the slice drawn white and patch samples grey; prints the report.
//!
//! `cargo run --release -p nfslam-mesh --example solid_survey -- OUT_DIR DIR...`
//! (`ONLY=car_0003,car_0007` restricts the meshes).

use nfslam_mesh::outer::OuterSurface;
use nfslam_mesh::overrides::Overrides;
use nfslam_mesh::prep::{load_oriented_car, mesh_files};
use nfslam_mesh::solid::{SolidOptions, make_solid};
use std::path::PathBuf;

const CELL_W: usize = 240;
const CELL_H: usize = 100;
const COLS: usize = 4;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = PathBuf::from(&args[1]);
    std::fs::create_dir_all(&out).unwrap();
    let mut files = Vec::new();
    for d in &args[2..] {
        files.extend(mesh_files(std::path::Path::new(d)).unwrap());
    }
    if let Ok(o) = std::env::var("ONLY") {
        files.retain(|f| o.split(',').any(|n| f.to_string_lossy().contains(n)));
    }
    let res: usize = std::env::var("RES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(160);
    let ov = Overrides::shipped();
    for (sheet, chunk) in files.chunks(24).enumerate() {
        let rows = chunk.len().div_ceil(COLS);
        let stride = COLS * (CELL_W + 4);
        let height = rows * (2 * CELL_H + 8);
        let mut img = vec![0u8; stride * height];
        for (i, f) in chunk.iter().enumerate() {
            let car = match load_oriented_car(f, &ov) {
                Ok(c) => c,
                Err(e) => {
                    println!("{e}");
                    continue;
                }
            };
            let t0 = std::time::Instant::now();
            let solid = make_solid(
                &car.mesh,
                &SolidOptions {
                    resolution: res,
                    ..Default::default()
                },
            );
            let t1 = t0.elapsed().as_secs_f64();
            let outer = OuterSurface::new(&car.mesh, solid, 200_000, 7);
            let t2 = t0.elapsed().as_secs_f64();
            let r = &outer.solid.report;
            println!(
                "sheet {sheet} cell {i:2} {:10} r {:2} ({:.2} m) fill {:.2} solid {} five {} outer {:.2} patch {:.2} vols {:?} t {:.1}+{:.1} s",
                car.name,
                r.closing_voxels,
                r.closing_voxels as f64 * r.voxel,
                r.fill,
                r.solid,
                r.five_sided,
                outer.outer_area_fraction,
                outer.patch_fraction,
                r.volumes
                    .iter()
                    .map(
                        |v| (*v as f64 / r.volumes.last().copied().unwrap_or(1).max(1) as f64
                            * 100.0)
                            .round() as i64
                    )
                    .collect::<Vec<_>>(),
                t1,
                t2 - t1
            );
            let (lo, hi) = car.mesh.bounds();
            let span = (hi[0] - lo[0]) * 1.05;
            let px = span / CELL_W as f64;
            let ox = (i % COLS) * (CELL_W + 4);
            let oy = (i / COLS) * (2 * CELL_H + 8);
            for (view, (ax_v, ax_s)) in [(1usize, 2usize), (2, 1)].into_iter().enumerate() {
                for y in 0..CELL_H {
                    for x in 0..CELL_W {
                        let mut p = [0.0; 3];
                        p[0] = (x as f64 - CELL_W as f64 / 2.0) * px;
                        p[ax_v] = (y as f64 - CELL_H as f64 / 2.0) * px;
                        p[ax_s] = 0.0;
                        let v = if outer.solid.contains(p) { 90 } else { 235 };
                        img[(oy + view * (CELL_H + 2) + y) * stride + ox + x] = v;
                    }
                }
                for (k, q) in outer.points.iter().enumerate() {
                    if q[ax_s].abs() > 0.6 * px {
                        continue;
                    }
                    let x = (q[0] / px + CELL_W as f64 / 2.0) as isize;
                    let y = (q[ax_v] / px + CELL_H as f64 / 2.0) as isize;
                    if x >= 0 && y >= 0 && (x as usize) < CELL_W && (y as usize) < CELL_H {
                        img[(oy + view * (CELL_H + 2) + y as usize) * stride + ox + x as usize] =
                            if k < outer.mesh_samples { 255 } else { 160 };
                    }
                }
            }
        }
        let path = out.join(format!("solid{sheet}.png"));
        let file = std::fs::File::create(&path).unwrap();
        let mut enc =
            png::Encoder::new(std::io::BufWriter::new(file), stride as u32, height as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header().unwrap().write_image_data(&img).unwrap();
    }
}
