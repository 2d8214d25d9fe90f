//! Mesh tests against analytic shapes.

use nfslam_mesh::{Mesh, chamfer_bidirectional, chamfer_unidirectional, marching_cubes_with_stats};

fn sphere_field(r: f64) -> impl FnMut(&[[f64; 3]], &mut [f64]) {
    move |p, v| {
        for (q, o) in p.iter().zip(v.iter_mut()) {
            *o = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() - r;
        }
    }
}

fn box_sdf(q: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [q[0].abs() - b[0], q[1].abs() - b[1], q[2].abs() - b[2]];
    let outside = (d[0].max(0.0).powi(2) + d[1].max(0.0).powi(2) + d[2].max(0.0).powi(2)).sqrt();
    outside + d[0].max(d[1]).max(d[2]).min(0.0)
}

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("nfslam-mesh-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn sphere_is_accurate_watertight_and_outward() {
    let r = 0.7;
    let (mesh, stats) = marching_cubes_with_stats(sphere_field(r), [-1.0; 3], [1.0; 3], 48);
    mesh.validate().unwrap();
    assert!(mesh.triangles.len() > 1000);
    // Vertices lie on the surface up to linear-interpolation error (O(h^2) for a smooth SDF).
    let h = 2.0 / 48.0;
    let max_err = mesh
        .vertices
        .iter()
        .map(|v| ((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() - r).abs())
        .fold(0.0, f64::max);
    assert!(max_err < 0.05 * h, "max vertex error {max_err}");
    // Closed and consistently oriented.
    assert_eq!(mesh.boundary_or_nonmanifold_edges(), 0);
    // Outward orientation: positive volume close to the analytic one.
    let vol = mesh.signed_volume();
    let vol_true = 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
    assert!(
        (vol - vol_true).abs() / vol_true < 0.01,
        "volume {vol} vs {vol_true}"
    );
    let area_true = 4.0 * std::f64::consts::PI * r * r;
    assert!(
        (mesh.area() - area_true).abs() / area_true < 0.01,
        "area {}",
        mesh.area()
    );
    // Normals from the gradient are the radial direction.
    for (v, n) in mesh.vertices.iter().zip(&mesh.normals) {
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let c = (v[0] * n[0] + v[1] * n[1] + v[2] * n[2]) / l;
        assert!(c > 0.999, "normal not radial: {c}");
    }
    // Coarse-to-fine skipped most of the volume.
    assert!(stats.active_blocks < stats.blocks);
    assert!(stats.grid_evaluations < 49 * 49 * 49 * 2 / 3, "{stats:?}");
    // Bounds.
    let (lo, hi) = mesh.bounds();
    for k in 0..3 {
        assert!((lo[k] + r).abs() < h && (hi[k] - r).abs() < h);
    }
}

#[test]
fn skipping_does_not_change_the_mesh_of_an_sdf() {
    // A field that is 1-Lipschitz gives the same mesh as with every vertex evaluated: check
    // against a dense brute force over the same grid via the vertex count of sign changes.
    let (mesh, _) = marching_cubes_with_stats(sphere_field(0.31), [-0.5; 3], [0.5; 3], 32);
    // Count grid edges with a sign change (each gives exactly one vertex) by brute force,
    // including Kuhn face and body diagonals.
    let n = 32;
    let h = 1.0 / n as f64;
    let f = |i: i64, j: i64, k: i64| {
        let p = [
            -0.5 + i as f64 * h,
            -0.5 + j as f64 * h,
            -0.5 + k as f64 * h,
        ];
        (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.31
    };
    let dirs: [(i64, i64, i64); 7] = [
        (1, 0, 0),
        (0, 1, 0),
        (0, 0, 1),
        (1, 1, 0),
        (1, 0, 1),
        (0, 1, 1),
        (1, 1, 1),
    ];
    let mut count = 0;
    for k in 0..=n as i64 {
        for j in 0..=n as i64 {
            for i in 0..=n as i64 {
                for d in dirs {
                    let (a, b, c) = (i + d.0, j + d.1, k + d.2);
                    if a > n as i64 || b > n as i64 || c > n as i64 {
                        continue;
                    }
                    if (f(i, j, k) < 0.0) != (f(a, b, c) < 0.0) {
                        count += 1;
                    }
                }
            }
        }
    }
    assert_eq!(mesh.vertices.len(), count);
}

#[test]
fn box_mesh_area_and_surface_distance() {
    let b = [0.5, 0.3, 0.2];
    let (mesh, _) = marching_cubes_with_stats(
        |p, v| {
            for (q, o) in p.iter().zip(v.iter_mut()) {
                *o = box_sdf(*q, b);
            }
        },
        [-0.6; 3],
        [0.6; 3],
        60,
    );
    assert_eq!(mesh.boundary_or_nonmanifold_edges(), 0);
    let h = 1.2 / 60.0;
    let max_err = mesh
        .vertices
        .iter()
        .map(|v| box_sdf(*v, b).abs())
        .fold(0.0, f64::max);
    eprintln!("box max vertex error {max_err} (h = {h})");
    // Linear interpolation across the box's sharp edges errs by up to half a cell there; on
    // the flat faces it is exact.
    assert!(max_err < 0.75 * h);
    let mean_err = mesh
        .vertices
        .iter()
        .map(|v| box_sdf(*v, b).abs())
        .sum::<f64>()
        / mesh.vertices.len() as f64;
    assert!(mean_err < 0.05 * h, "mean error {mean_err}");
    let area_true = 8.0 * (b[0] * b[1] + b[1] * b[2] + b[0] * b[2]);
    let a = mesh.area();
    // Edges and corners are bevelled by at most one cell.
    assert!(
        (a - area_true).abs() / area_true < 0.04,
        "area {a} vs {area_true}"
    );
    // Ray parity agrees with the analytic inside test.
    for &(p, inside) in &[
        ([0.0, 0.0, 0.0], true),
        ([0.45, 0.25, 0.15], true),
        ([0.55, 0.0, 0.0], false),
        ([0.0, 0.35, 0.0], false),
        ([-0.3, -0.1, 0.19], true),
        ([2.0, 2.0, 2.0], false),
    ] {
        assert_eq!(mesh.contains_by_ray_parity(p), inside, "{p:?}");
    }
    // Surface samples lie on the surface and are deterministic.
    let s = mesh.sample_surface(2000, 7);
    assert_eq!(s, mesh.sample_surface(2000, 7));
    assert_ne!(s, mesh.sample_surface(2000, 8));
    for p in &s {
        assert!(box_sdf(*p, b).abs() < 0.75 * h);
    }
    // Area-weighted: the fraction on the two large faces (|z| = 0.2) matches their area share.
    let on_z = s
        .iter()
        .filter(|p| {
            (p[2].abs() - b[2]).abs() < 1e-3 && p[0].abs() < b[0] - h && p[1].abs() < b[1] - h
        })
        .count() as f64
        / s.len() as f64;
    let share = 2.0 * 4.0 * (b[0] - h) * (b[1] - h) / area_true;
    assert!((on_z - share).abs() < 0.04, "share {on_z} vs {share}");
}

#[test]
fn ply_and_obj_round_trip_bit_exact_and_deterministic() {
    let (mesh, _) = marching_cubes_with_stats(sphere_field(0.4), [-0.5; 3], [0.5; 3], 12);
    let p1 = tmp("a.ply");
    let p2 = tmp("b.ply");
    mesh.write_ply(&p1).unwrap();
    mesh.write_ply(&p2).unwrap();
    let b1 = std::fs::read(&p1).unwrap();
    assert_eq!(b1, std::fs::read(&p2).unwrap());
    assert!(b1.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
    assert_eq!(Mesh::read_ply(&p1).unwrap(), mesh);
    let o = tmp("a.obj");
    mesh.write_obj(&o).unwrap();
    assert_eq!(Mesh::read_obj(&o).unwrap(), mesh);
    assert_eq!(Mesh::read(&o).unwrap(), mesh);
    // No normals.
    let mut bare = mesh.clone();
    bare.normals.clear();
    bare.write_obj(&o).unwrap();
    assert_eq!(Mesh::read_obj(&o).unwrap(), bare);
}

#[test]
fn ascii_ply_quads_and_errors_name_the_file() {
    let p = tmp("quad.ply");
    std::fs::write(
        &p,
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_index\nend_header\n0 0 0 1\n1 0 0 1\n1 1 0 1\n0 1 0 1\n4 0 1 2 3\n",
    )
    .unwrap();
    let m = Mesh::read_ply(&p).unwrap();
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    assert!((m.area() - 1.0).abs() < 1e-12);
    // Truncated binary file.
    let (mesh, _) = marching_cubes_with_stats(sphere_field(0.4), [-0.5; 3], [0.5; 3], 8);
    let q = tmp("trunc.ply");
    mesh.write_ply(&q).unwrap();
    let b = std::fs::read(&q).unwrap();
    std::fs::write(&q, &b[..b.len() - 5]).unwrap();
    let e = Mesh::read_ply(&q).unwrap_err().to_string();
    assert!(e.contains("trunc.ply") && e.contains("truncated"), "{e}");
    // Out-of-range index in OBJ.
    let o = tmp("bad.obj");
    std::fs::write(&o, "v 0 0 0\nv 1 0 0\nf 1 2 3\n").unwrap();
    let e = Mesh::read_obj(&o).unwrap_err().to_string();
    assert!(e.contains("bad.obj") && e.contains("line 3"), "{e}");
    // Missing file.
    let e = Mesh::read_ply(&tmp("missing.ply")).unwrap_err().to_string();
    assert!(e.contains("missing.ply"), "{e}");
    // NaN vertex refused on write.
    let mut nan = mesh.clone();
    nan.vertices[0][1] = f64::NAN;
    assert!(nan.write_ply(&q).is_err());
}

#[test]
fn chamfer_of_known_point_sets() {
    let a = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
    let b = vec![[0.0, 0.1, 0.0], [1.0, 0.0, 0.3], [5.0, 0.0, 0.0]];
    // a -> b: 0.01, 0.09 -> mean 0.05; b -> a: 0.01, 0.09, 16 -> mean 16.1/3.
    assert!((chamfer_unidirectional(&a, &b) - 0.05).abs() < 1e-12);
    assert!((chamfer_unidirectional(&b, &a) - 16.1 / 3.0).abs() < 1e-12);
    assert!((chamfer_bidirectional(&a, &b) - (0.05 + 16.1 / 3.0)).abs() < 1e-12);
    assert_eq!(chamfer_bidirectional(&a, &a), 0.0);
    // Two concentric spheres of radii 1 and 1.1, densely sampled: chamfer ~ 2 * 0.1^2.
    let s1 = sphere_points(1.0, 4000);
    let s2 = sphere_points(1.1, 4000);
    let c = chamfer_bidirectional(&s1, &s2);
    assert!((c - 0.02).abs() < 0.002, "{c}");
}

fn sphere_points(r: f64, n: usize) -> Vec<[f64; 3]> {
    // Fibonacci sphere.
    let g = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let rr = (1.0 - y * y).sqrt();
            let t = g * i as f64;
            [r * rr * t.cos(), r * y, r * rr * t.sin()]
        })
        .collect()
}

/// PLY headers whose element counts cannot be true are refused at once: an element without
/// properties claiming 8.2e18 items hung the reader (the cargo-fuzz input, kept in
/// `fuzz/regressions/mesh/`; its first byte picks the PLY reader), and a count beyond the
/// body's length cannot be read either.
#[test]
fn impossible_ply_element_counts_are_errors_not_hangs() {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/regressions/mesh/ply-element-without-properties-hang");
    let bytes = std::fs::read(&path).unwrap();
    let e = nfslam_mesh::io::read_ply_from(&bytes[1..]).unwrap_err();
    assert!(
        e.contains("8198552921648689606 items but no properties"),
        "{e}"
    );
    let lying = b"ply\nformat ascii 1.0\nelement vertex 1000000000\nproperty float x\n\
property float y\nproperty float z\nend_header\n1 2 3\n";
    let e = nfslam_mesh::io::read_ply_from(&lying[..]).unwrap_err();
    assert!(
        e.contains("vertex: 1000000000 items, but the body has only 6 bytes"),
        "{e}"
    );
}
