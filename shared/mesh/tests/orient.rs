//! Orientation and scale of car meshes (`nfslam_mesh::orient`, `prep`): a synthetic car in
//! all 24 axis-aligned orientations and in several units comes back in its true object frame;
//! overrides and bad input behave as documented; the real PASCAL3D+ cars (documented as
//! length along y, z up; fronts checked by eye) and a set of ModelNet cars checked by eye on
//! the contact sheets of `examples/car_survey.rs` come out with the right forward and up.

use nfslam_mesh::Mesh;
use nfslam_mesh::orient::{OrientOverride, SignedAxis, orient_car};
use nfslam_mesh::overrides::Overrides;
use nfslam_mesh::prep::{load_oriented_car, mesh_files, overrides_for_dir};
use std::path::{Path, PathBuf};

/// Appends a hexahedron given by its 8 corners (bottom face 0-3, top face 4-7).
fn hexahedron(m: &mut Mesh, c: [[f64; 3]; 8]) {
    let b = m.vertices.len() as u32;
    m.vertices.extend_from_slice(&c);
    for f in [
        [0, 1, 2, 3],
        [4, 7, 6, 5],
        [0, 4, 5, 1],
        [1, 5, 6, 2],
        [2, 6, 7, 3],
        [3, 7, 4, 0],
    ] {
        m.triangles.push([b + f[0], b + f[1], b + f[2]]);
        m.triangles.push([b + f[0], b + f[2], b + f[3]]);
    }
}

/// Appends a cylinder with axis z (object frame), centre `c`, radius `r`, half length `hl`.
fn wheel(m: &mut Mesh, c: [f64; 3], r: f64, hl: f64) {
    let n = 24;
    let b = m.vertices.len() as u32;
    for i in 0..n {
        let a = std::f64::consts::TAU * i as f64 / n as f64;
        for s in [-1.0, 1.0] {
            m.vertices
                .push([c[0] + r * a.cos(), c[1] + r * a.sin(), c[2] + s * hl]);
        }
    }
    m.vertices.push([c[0], c[1], c[2] - hl]);
    m.vertices.push([c[0], c[1], c[2] + hl]);
    let (cl, cr) = (b + 2 * n, b + 2 * n + 1);
    for i in 0..n {
        let j = (i + 1) % n;
        let (a0, a1, b0, b1) = (b + 2 * i, b + 2 * i + 1, b + 2 * j, b + 2 * j + 1);
        m.triangles.push([a0, b0, b1]);
        m.triangles.push([a0, b1, a1]);
        m.triangles.push([cl, b0, a0]);
        m.triangles.push([cr, a1, b1]);
    }
}

/// A car in the object frame (x forward, y down, z left; ground at y = 0): a lower body whose
/// nose is lower than its tail, a cabin set back and narrower, four wheels. Length 4.4 m,
/// width 1.8 m, height 1.45 m.
fn synthetic_car() -> Mesh {
    let mut m = Mesh::default();
    let h = |v: f64| -v; // height above the ground -> y
    let (x0, x1, w) = (-2.2, 2.2, 0.9);
    hexahedron(
        &mut m,
        [
            [x0, h(0.3), -w],
            [x1, h(0.3), -w],
            [x1, h(0.3), w],
            [x0, h(0.3), w],
            [x0, h(0.95), -w],
            [x1, h(0.75), -w],
            [x1, h(0.75), w],
            [x0, h(0.95), w],
        ],
    );
    let (c0, c1, cw) = (-1.6, 0.7, 0.75);
    hexahedron(
        &mut m,
        [
            [c0, h(0.95), -cw],
            [c1, h(0.95), -cw],
            [c1, h(0.95), cw],
            [c0, h(0.95), cw],
            [c0 + 0.2, h(1.45), -cw + 0.1],
            [c1 - 0.5, h(1.45), -cw + 0.1],
            [c1 - 0.5, h(1.45), cw - 0.1],
            [c0 + 0.2, h(1.45), cw - 0.1],
        ],
    );
    for x in [-1.35, 1.35] {
        for z in [-0.8, 0.8] {
            wheel(&mut m, [x, h(0.32), z], 0.32, 0.1);
        }
    }
    m
}

fn bounds_centre(m: &Mesh) -> [f64; 3] {
    let (lo, hi) = m.bounds();
    [
        (lo[0] + hi[0]) / 2.0,
        (lo[1] + hi[1]) / 2.0,
        (lo[2] + hi[2]) / 2.0,
    ]
}

/// The 24 proper rotations that permute the axes with signs (rows of Q).
fn axis_rotations() -> Vec<[[f64; 3]; 3]> {
    let mut out = Vec::new();
    for p in [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ] {
        for s in 0..8 {
            let mut q = [[0.0; 3]; 3];
            for i in 0..3 {
                q[i][p[i]] = if s >> i & 1 == 1 { -1.0 } else { 1.0 };
            }
            let det = q[0][0] * (q[1][1] * q[2][2] - q[1][2] * q[2][1])
                - q[0][1] * (q[1][0] * q[2][2] - q[1][2] * q[2][0])
                + q[0][2] * (q[1][0] * q[2][1] - q[1][1] * q[2][0]);
            if det > 0.0 {
                out.push(q);
            }
        }
    }
    out
}

fn mul(q: &[[f64; 3]; 3], p: [f64; 3]) -> [f64; 3] {
    [
        q[0][0] * p[0] + q[0][1] * p[1] + q[0][2] * p[2],
        q[1][0] * p[0] + q[1][1] * p[1] + q[1][2] * p[2],
        q[2][0] * p[0] + q[2][1] * p[1] + q[2][2] * p[2],
    ]
}

#[test]
fn synthetic_car_in_every_axis_orientation_and_unit_comes_back_in_its_object_frame() {
    let car = synthetic_car();
    let c = bounds_centre(&car);
    let rots = axis_rotations();
    assert_eq!(rots.len(), 24);
    // Metres per input unit: metres, millimetres, inches, and model units the unit rule cannot
    // place (then the width, 1.8 m here, sets the scale).
    // Every rotation in metres, and every unit for a sixth of the rotations.
    for (unit, rule, step) in [
        (1.0, "m", 1),
        (0.001, "mm", 6),
        (0.0254, "in", 6),
        (0.137, "width 1.80 m", 6),
    ] {
        for q in rots.iter().step_by(step) {
            let input = Mesh {
                vertices: car
                    .vertices
                    .iter()
                    .map(|&v| {
                        let r = mul(q, v);
                        [r[0] / unit + 3.0, r[1] / unit - 7.0, r[2] / unit + 1.0]
                    })
                    .collect(),
                normals: Vec::new(),
                triangles: car.triangles.clone(),
            };
            let f = orient_car(&input, &OrientOverride::default()).unwrap();
            assert_eq!(f.report.unit, rule, "{q:?}");
            assert!(
                (f.scale / unit - 1.0).abs() < 1e-9,
                "{q:?}: scale {}",
                f.scale
            );
            for (a, b) in input.vertices.iter().zip(&car.vertices) {
                let got = f.apply(*a);
                for k in 0..3 {
                    assert!(
                        (got[k] - (b[k] - c[k])).abs() < 1e-6,
                        "{q:?} {unit}: {got:?} vs {b:?} (report {:?})",
                        f.report
                    );
                }
            }
            assert!(f.report.up_margin > 0.25 && f.report.front_margin > 0.1);
            assert!(f.report.warnings.is_empty(), "{:?}", f.report.warnings);
            let d = f.report.dimensions;
            assert!((d[0] - 4.4).abs() < 1e-6 && (d[2] - 1.8).abs() < 1e-6);
        }
    }
}

#[test]
fn overrides_replace_the_decisions() {
    let car = synthetic_car();
    // The car as a z-up file with its front along +x: forward +x, up +z in the input.
    let q = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]];
    let input = Mesh {
        vertices: car.vertices.iter().map(|&v| mul(&q, v)).collect(),
        normals: Vec::new(),
        triangles: car.triangles.clone(),
    };
    let auto = orient_car(&input, &OrientOverride::default()).unwrap();
    assert_eq!(
        (auto.report.forward.as_str(), auto.report.up.as_str()),
        ("+x", "+z")
    );
    assert!(!auto.report.overridden);
    let back = orient_car(
        &input,
        &OrientOverride {
            forward: Some(SignedAxis::parse("-x").unwrap()),
            up: None,
            length_m: Some(5.0),
        },
    )
    .unwrap();
    assert_eq!(
        (back.report.forward.as_str(), back.report.up.as_str()),
        ("-x", "+z")
    );
    assert!(back.report.overridden);
    assert_eq!(back.report.unit, "override length");
    assert!((back.report.dimensions[0] - 5.0).abs() < 1e-9);
    // Left = forward x down: a proper rotation, the file's -y.
    assert_eq!(back.rotation[2], [0.0, -1.0, 0.0]);
    let upside = orient_car(
        &input,
        &OrientOverride {
            forward: None,
            up: Some(SignedAxis::parse("-z").unwrap()),
            length_m: None,
        },
    )
    .unwrap();
    assert_eq!(upside.report.up, "-z");
    let bad = orient_car(
        &input,
        &OrientOverride {
            forward: Some(SignedAxis::parse("+x").unwrap()),
            up: Some(SignedAxis::parse("+x").unwrap()),
            length_m: None,
        },
    );
    assert!(bad.unwrap_err().contains("same axis"));
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nfslam-orient-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn bad_meshes_are_refused_with_the_file_and_the_reason() {
    let mut flat = synthetic_car();
    for v in &mut flat.vertices {
        v[2] = 0.0;
    }
    let degenerate = Mesh {
        vertices: vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
        normals: Vec::new(),
        triangles: vec![[0, 1, 2]],
    };
    let mut nan = synthetic_car();
    nan.vertices[3][1] = f64::NAN;
    for (m, why) in [
        (Mesh::default(), "no triangles"),
        (degenerate, "degenerate"),
        (flat, "flat"),
        (nan, "not finite"),
    ] {
        let e = orient_car(&m, &OrientOverride::default()).unwrap_err();
        assert!(e.contains(why), "{e}");
    }
    let dir = tmp_dir("bad");
    let corrupt = dir.join("corrupt.ply");
    std::fs::write(
        &corrupt,
        b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n",
    )
    .unwrap();
    let e = load_oriented_car(&corrupt, &Overrides::default()).unwrap_err();
    assert!(e.contains("corrupt.ply"), "{e}");
    let empty = dir.join("empty.obj");
    std::fs::write(&empty, b"v 0 0 0\n").unwrap();
    let e = load_oriented_car(&empty, &Overrides::default()).unwrap_err();
    assert!(e.contains("empty.obj") && e.contains("no triangles"), "{e}");
    // An override excludes a mesh by name and counts, with its note.
    let good = dir.join("good.ply");
    let car = synthetic_car();
    car.write_ply(&good).unwrap();
    std::fs::write(
        dir.join("orientation-overrides.csv"),
        format!(
            "good, {}, {}, skip, , , half a car\n",
            car.vertices.len(),
            car.triangles.len()
        ),
    )
    .unwrap();
    let o = overrides_for_dir(&dir).unwrap();
    let e = load_oriented_car(&good, &o).unwrap_err();
    assert!(e.contains("good.ply") && e.contains("half a car"), "{e}");
    assert!(load_oriented_car(&good, &Overrides::shipped()).is_ok());
    let files = mesh_files(&dir).unwrap();
    let names: Vec<_> = files.iter().map(|f| f.file_name().unwrap()).collect();
    assert_eq!(names, ["corrupt.ply", "empty.obj", "good.ply"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

fn realdata(sub: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/realdata/car-meshes")
        .join(sub)
}

#[test]
fn real_cad_cars_get_the_forward_and_up_checked_by_eye() {
    let o = Overrides::shipped();
    let mut cases: Vec<(PathBuf, &str, &str)> = mesh_files(&realdata("pascal3d-car"))
        .unwrap()
        .into_iter()
        .map(|f| (f, "-y", "+z"))
        .collect();
    assert_eq!(cases.len(), 6);
    for (name, fwd) in [
        ("car_0003", "-x"),
        ("car_0006", "-y"),
        ("car_0007", "-y"),
        ("car_0017", "-y"),
        ("car_0037", "-x"),
        ("car_0045", "-y"),
        ("car_0109", "-y"),
        ("car_0152", "+x"),
    ] {
        cases.push((
            realdata("modelnet-car-train").join(format!("{name}.ply")),
            fwd,
            "+z",
        ));
    }
    for (name, fwd) in [
        ("car_0228", "-x"),
        ("car_0254", "+y"),
        ("car_0260", "-y"),
        ("car_0290", "+x"),
    ] {
        cases.push((
            realdata("modelnet-car-test").join(format!("{name}.ply")),
            fwd,
            "+z",
        ));
    }
    for (f, fwd, up) in &cases {
        let c = load_oriented_car(f, &o).unwrap();
        let r = &c.frame.report;
        assert_eq!(
            (r.forward.as_str(), r.up.as_str()),
            (*fwd, *up),
            "{}: {r:?}",
            c.name
        );
        // Metric: a passenger car's dimensions.
        let [l, h, w] = r.dimensions;
        assert!(
            (3.0..6.3).contains(&l) && (0.8..2.7).contains(&h) && (1.45..2.5).contains(&w),
            "{}: {:?}",
            c.name,
            r.dimensions
        );
        // The object-frame mesh has its tight box centred at the origin.
        let (lo, hi) = c.mesh.bounds();
        for k in 0..3 {
            assert!((lo[k] + hi[k]).abs() < 1e-6 * (hi[k] - lo[k]));
        }
    }
    // Units found from plausible dimensions: car_0007 is in millimetres, car_0003 in inches.
    let mm = load_oriented_car(&realdata("modelnet-car-train").join("car_0007.ply"), &o).unwrap();
    assert_eq!(mm.frame.report.unit, "mm");
    let inch = load_oriented_car(&realdata("modelnet-car-train").join("car_0003.ply"), &o).unwrap();
    assert_eq!(inch.frame.report.unit, "in");
    // The shipped overrides exclude the half car.
    let e = load_oriented_car(&realdata("modelnet-car-test").join("car_0236.ply"), &o).unwrap_err();
    assert!(e.contains("half"), "{e}");
}
