//! The solid and the outer surface of open, multi-component meshes with interiors
//! (`nfslam_mesh::solid`, `outer`, `prep::prepare_car`), against analytic boxes: interior
//! parts are dropped, holes are bridged, a shell without a bottom is closed by the five-sided
//! enclosure, and a tube open at both ends is reported as not solid; on a real CAD car the
//! partial views are visible outer surface.

use nfslam_mesh::Mesh;
use nfslam_mesh::outer::OuterSurface;
use nfslam_mesh::overrides::Overrides;
use nfslam_mesh::prep::{PrepOptions, prepare_car};
use nfslam_mesh::solid::{SolidOptions, make_solid};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// Appends the faces of the box `|p - c| <= half` (each face `n x n` quads), leaving out the
/// faces listed in `skip_faces` (0..6: -x, +x, -y, +y, -z, +z) and the quads for which `hole`
/// is true (given the quad centre).
fn add_box(
    m: &mut Mesh,
    c: [f64; 3],
    half: [f64; 3],
    n: usize,
    skip_faces: &[usize],
    hole: &dyn Fn([f64; 3]) -> bool,
) {
    for axis in 0..3 {
        for (si, sign) in [-1.0, 1.0].into_iter().enumerate() {
            if skip_faces.contains(&(2 * axis + si)) {
                continue;
            }
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let at = |i: usize, j: usize| {
                let mut p = c;
                p[axis] += sign * half[axis];
                p[u] += half[u] * (2.0 * i as f64 / n as f64 - 1.0);
                p[v] += half[v] * (2.0 * j as f64 / n as f64 - 1.0);
                p
            };
            for i in 0..n {
                for j in 0..n {
                    let (a, b, cc, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
                    let centre = [0, 1, 2].map(|k| 0.25 * (a[k] + b[k] + cc[k] + d[k]));
                    if hole(centre) {
                        continue;
                    }
                    let base = m.vertices.len() as u32;
                    m.vertices.extend_from_slice(&[a, b, cc, d]);
                    m.triangles.push([base, base + 1, base + 2]);
                    m.triangles.push([base, base + 2, base + 3]);
                }
            }
        }
    }
}

const HALF: [f64; 3] = [1.0, 0.4, 0.5];

fn box_sdf(p: [f64; 3], c: [f64; 3], half: [f64; 3]) -> f64 {
    let q: Vec<f64> = (0..3).map(|k| (p[k] - c[k]).abs() - half[k]).collect();
    let outside = q.iter().map(|v| v.max(0.0).powi(2)).sum::<f64>().sqrt();
    outside + q.iter().cloned().fold(f64::NEG_INFINITY, f64::max).min(0.0)
}

/// The outer box with a seat (a closed inner box) and a loose interior panel.
fn box_with_interior(hole: &dyn Fn([f64; 3]) -> bool, skip: &[usize]) -> Mesh {
    let mut m = Mesh::default();
    add_box(&mut m, [0.0; 3], HALF, 16, skip, hole);
    add_box(&mut m, [0.2, 0.1, 0.0], [0.3, 0.2, 0.3], 4, &[], &|_| false);
    let b = m.vertices.len() as u32;
    m.vertices
        .extend_from_slice(&[[-0.6, -0.3, -0.3], [-0.6, 0.3, -0.3], [-0.6, 0.3, 0.3]]);
    m.triangles.push([b, b + 1, b + 2]);
    m
}

/// Signs outside a band around the box surface and magnitudes, except where `near_patch`
/// (the bridged surface of a closed hole is not the flat face: it sags inwards).
fn check_against_box(
    outer: &OuterSurface,
    band: f64,
    what: &str,
    near_patch: &dyn Fn([f64; 3]) -> bool,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut checked = 0;
    for _ in 0..3000 {
        let p = [0, 1, 2].map(|k| (rng.random::<f64>() * 2.0 - 1.0) * (HALF[k] + 0.3));
        let want = box_sdf(p, [0.0; 3], HALF);
        if want.abs() < band {
            continue;
        }
        if near_patch(p) {
            continue;
        }
        checked += 1;
        let got = outer.signed_distance(p);
        assert_eq!(
            got < 0.0,
            want < 0.0,
            "{what}: sign at {p:?}: {got} vs {want}"
        );
        // The magnitude is the distance to the outer samples (1.5 cm spacing) and patches.
        assert!(
            (got - want).abs() < 0.03,
            "{what}: {got} vs {want} at {p:?}"
        );
    }
    assert!(checked > 1500, "{what}: {checked}");
}

#[test]
fn closed_box_drops_its_interior_parts() {
    let m = box_with_interior(&|_| false, &[]);
    let solid = make_solid(&m, &SolidOptions::default());
    assert!(solid.report.solid && !solid.report.five_sided);
    assert_eq!(solid.report.closing_voxels, 1);
    let fill = solid.report.fill;
    assert!((fill - 1.0).abs() < 0.05, "fill {fill}");
    let outer = OuterSurface::new(&m, solid, 50_000, 3);
    // Every outer sample lies on the outer box, none on the seat or the panel.
    for p in outer.mesh_points() {
        assert!(box_sdf(*p, [0.0; 3], HALF).abs() < 1e-9, "{p:?}");
    }
    // The outer box is 8.8 m^2 of the 8.8 + 1.68 + 0.18 m^2 mesh.
    let want = 8.8 / (8.8 + 1.68 + 0.18);
    assert!((outer.outer_area_fraction - want).abs() < 0.02);
    assert!(outer.patch_fraction < 0.01);
    // Outward normals.
    for (p, n) in outer.points.iter().zip(&outer.normals) {
        let q = [0, 1, 2].map(|k| p[k] + 0.01 * n[k]);
        assert!(box_sdf(q, [0.0; 3], HALF) > 0.0);
    }
    check_against_box(&outer, 0.005, "closed", &|_| false);
}

#[test]
fn a_window_hole_is_bridged_and_the_sign_stays_right() {
    // A window in the +z side.
    let window = |p: [f64; 3]| p[2] > 0.49 && p[0].abs() < 0.2 && (p[1] + 0.1).abs() < 0.15;
    let m = box_with_interior(&window, &[]);
    let solid = make_solid(&m, &SolidOptions::default());
    assert!(solid.report.solid, "{:?}", solid.report);
    assert!(solid.report.closing_voxels > 1);
    let outer = OuterSurface::new(&m, solid, 50_000, 3);
    // The window is bridged: patch samples near it, from its area (0.5 x 0.3 m on the quad
    // grid, of 8.65 m^2) to three times that (the closing's surface sags between the rim and
    // the seat behind the window).
    let patches = &outer.points[outer.mesh_samples..];
    assert!(!patches.is_empty());
    for p in patches {
        let near_window = p[0].abs() < 0.3 && (p[1] + 0.1).abs() < 0.25 && p[2] > 0.25;
        assert!(near_window, "{p:?}");
    }
    assert!(
        (0.15 / 8.65..0.45 / 8.65).contains(&outer.patch_fraction),
        "patch {}",
        outer.patch_fraction
    );
    // Where the window's bridged surface (which sags up to about 0.25 m inwards) may be
    // nearer than the box: magnitudes not checked.
    let near_window = |p: [f64; 3]| {
        let d = [
            (p[0].abs() - 0.25).max(0.0),
            ((p[1] + 0.1).abs() - 0.15).max(0.0),
            p[2] - 0.5,
        ];
        let dw = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        dw < box_sdf(p, [0.0; 3], HALF).abs() + 0.25
    };
    check_against_box(&outer, 0.02, "window", &near_window);
}

#[test]
fn a_shell_without_a_bottom_is_closed_from_five_sides() {
    // No +y face: +y is down in the object frame, so the box is open underneath.
    let m = box_with_interior(&|_| false, &[3]);
    let solid = make_solid(&m, &SolidOptions::default());
    assert!(
        solid.report.solid && solid.report.five_sided,
        "{:?}",
        solid.report
    );
    let outer = OuterSurface::new(&m, solid, 50_000, 3);
    // Inside, away from the open bottom, the sign is right.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..500 {
        let p = [0, 1, 2].map(|k| (rng.random::<f64>() * 2.0 - 1.0) * (HALF[k] - 0.05));
        if p[1] > 0.3 {
            continue;
        }
        assert!(outer.signed_distance(p) < 0.0, "{p:?}");
    }
}

#[test]
fn a_tube_open_at_both_ends_is_not_made_solid() {
    let m = box_with_interior(&|_| false, &[0, 1]);
    let dir = std::env::temp_dir().join(format!("nfslam-solid-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("tube.ply");
    m.write_ply(&f).unwrap();
    let p = prepare_car(&f, &Overrides::default(), &PrepOptions::default()).unwrap();
    assert!(!p.entry.usable);
    assert!(
        p.entry
            .warnings
            .iter()
            .any(|w| w.contains("could not make solid")),
        "{:?}",
        p.entry.warnings
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_real_cad_car_gets_a_solid_and_visible_partial_views() {
    let f = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/realdata/car-meshes/pascal3d-car/car01.ply");
    let p = prepare_car(&f, &Overrides::shipped(), &PrepOptions::default()).unwrap();
    let e = &p.entry;
    assert!(e.usable, "{e:?}");
    assert!(e.fill > 0.35 && e.fill < 0.8, "{e:?}");
    assert!(e.outer_area_fraction > 0.2 && e.outer_area_fraction < 1.0);
    let h = p.car.half_extents();
    // The solid is the car: the middle of the cabin is inside, above the roof is outside.
    assert!(p.outer.signed_distance([0.0, 0.0, 0.0]) < 0.0);
    assert!(p.outer.signed_distance([0.0, -h[1] - 0.1, 0.0]) > 0.05);
    // A view from the front left above: the points are outer surface, on the near side.
    let view = [0.6, -0.35, 0.7];
    let pts = p.partial_points(view, 300, 4);
    assert!(pts.len() > 250, "{}", pts.len());
    let l = (view[0] * view[0] + view[1] * view[1] + view[2] * view[2]).sqrt();
    for q in &pts {
        assert!(p.outer.is_outer(*q));
        assert!(p.bvh.sq_distance(*q) < 1e-12);
        // Nothing between the point and the viewer.
        let o = [0, 1, 2].map(|k| q[k] + 1e-4 * view[k] / l);
        let d = view.map(|v| v / l);
        assert!(
            p.bvh.first_hit(o, d, 0.0, 100.0).is_none(),
            "occluded {q:?}"
        );
    }
    // Surface points are on the outer surface (or the patches), spread over the car.
    let s = p.surface_points(2000, 1);
    let front = s.iter().filter(|q| q[0] > 0.0).count();
    assert!(front > 600 && front < 1400, "{front}");
}
