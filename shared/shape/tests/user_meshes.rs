//! The generic-mesh training path (`nfslam train shape --meshes DIR --generic-meshes`): a
//! directory of OBJ / PLY meshes written here (a box, an off-centre sphere, and a box with a
//! hole, i.e. not watertight) gives training samples whose signs and distances match the
//! analytic shapes, a tiny auto-decoder trained on them lowers its loss, and the command itself
//! runs end to end, skipping a corrupt file with its name.

use nfslam_mesh::Mesh;
use nfslam_shape::data;
use nfslam_shape::train::{DecoderTrainConfig, DecoderTrainer, ShapeSamples};
use std::path::{Path, PathBuf};

const HALF: [f64; 3] = [0.6, 0.3, 0.4];
const SPHERE_C: [f64; 3] = [2.0, -1.0, 0.5];
const SPHERE_R: f64 = 0.8;

/// Box `|x_i| <= HALF_i`, each face split into `n x n` quads (two triangles each), outward
/// counter-clockwise. `skip` drops that triangle index (a hole).
fn box_mesh(n: usize, skip: Option<usize>) -> Mesh {
    let mut m = Mesh::default();
    for axis in 0..3 {
        for sign in [-1.0, 1.0] {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let base = m.vertices.len() as u32;
            for i in 0..=n {
                for j in 0..=n {
                    let mut p = [0.0; 3];
                    p[axis] = sign * HALF[axis];
                    p[u] = HALF[u] * (2.0 * i as f64 / n as f64 - 1.0);
                    p[v] = HALF[v] * (2.0 * j as f64 / n as f64 - 1.0);
                    m.vertices.push(p);
                }
            }
            let id = |i: usize, j: usize| base + (i * (n + 1) + j) as u32;
            for i in 0..n {
                for j in 0..n {
                    let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
                    // (u, v, axis) is right-handed, so a-b-c is counter-clockwise seen from +axis.
                    if sign > 0.0 {
                        m.triangles.push([a, b, c]);
                        m.triangles.push([a, c, d]);
                    } else {
                        m.triangles.push([a, c, b]);
                        m.triangles.push([a, d, c]);
                    }
                }
            }
        }
    }
    if let Some(t) = skip {
        m.triangles.remove(t);
    }
    m
}

fn box_sdf(p: [f64; 3]) -> f64 {
    let q: Vec<f64> = (0..3).map(|k| p[k].abs() - HALF[k]).collect();
    let outside = q.iter().map(|v| v.max(0.0).powi(2)).sum::<f64>().sqrt();
    outside + q.iter().cloned().fold(f64::NEG_INFINITY, f64::max).min(0.0)
}

fn sphere_mesh(n_lat: usize, n_lon: usize) -> Mesh {
    let mut m = Mesh::default();
    let pi = std::f64::consts::PI;
    m.vertices
        .push([SPHERE_C[0], SPHERE_C[1], SPHERE_C[2] + SPHERE_R]);
    for i in 1..n_lat {
        let th = pi * i as f64 / n_lat as f64;
        for j in 0..n_lon {
            let ph = 2.0 * pi * j as f64 / n_lon as f64;
            m.vertices.push([
                SPHERE_C[0] + SPHERE_R * th.sin() * ph.cos(),
                SPHERE_C[1] + SPHERE_R * th.sin() * ph.sin(),
                SPHERE_C[2] + SPHERE_R * th.cos(),
            ]);
        }
    }
    m.vertices
        .push([SPHERE_C[0], SPHERE_C[1], SPHERE_C[2] - SPHERE_R]);
    let ring = |i: usize, j: usize| (1 + (i - 1) * n_lon + j % n_lon) as u32;
    let south = (m.vertices.len() - 1) as u32;
    for j in 0..n_lon {
        m.triangles.push([0, ring(1, j), ring(1, j + 1)]);
        m.triangles
            .push([south, ring(n_lat - 1, j + 1), ring(n_lat - 1, j)]);
    }
    for i in 1..n_lat - 1 {
        for j in 0..n_lon {
            let (a, b, c, d) = (
                ring(i, j),
                ring(i + 1, j),
                ring(i + 1, j + 1),
                ring(i, j + 1),
            );
            m.triangles.push([a, b, c]);
            m.triangles.push([a, c, d]);
        }
    }
    m
}

fn sphere_sdf(p: [f64; 3]) -> f64 {
    let d: f64 = (0..3).map(|k| (p[k] - SPHERE_C[k]).powi(2)).sum::<f64>();
    d.sqrt() - SPHERE_R
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nfslam-shape-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes the three meshes; returns the directory.
fn write_meshes(dir: &Path) {
    box_mesh(4, None).write_obj(&dir.join("a_box.obj")).unwrap();
    sphere_mesh(24, 48)
        .write_ply(&dir.join("b_sphere.ply"))
        .unwrap();
    // Drop one triangle of the +y face (the 4th face block: axis 1, sign +): a hole of 1/32
    // of that face.
    let holed = box_mesh(4, Some(3 * 32 + 13));
    // (Each face has its own vertices, so even the closed box has index-boundary edges.)
    assert!(
        holed.boundary_or_nonmanifold_edges() > box_mesh(4, None).boundary_or_nonmanifold_edges(),
        "the mesh must be open"
    );
    holed.write_obj(&dir.join("c_holed_box.obj")).unwrap();
    std::fs::write(dir.join("notes.txt"), "not a mesh").unwrap();
}

type Truth = fn([f64; 3]) -> f64;

/// Fraction of samples whose sign matches the analytic SDF (points within `margin` of the
/// analytic surface excluded), and the largest distance error near the surface, both in the
/// mesh's own units.
fn check(mesh: &Mesh, s: &ShapeSamples, truth: Truth, margin: f64) -> (f64, f64, usize) {
    let (c, scale) = data::mesh_normalization(mesh);
    let mut agree = 0usize;
    let mut n = 0usize;
    let mut max_err: f64 = 0.0;
    for (q, &d) in s.points.iter().zip(&s.sdf) {
        let p = [
            q[0] * scale + c[0],
            q[1] * scale + c[1],
            q[2] * scale + c[2],
        ];
        let t = truth(p);
        if t.abs() < 0.1 * scale {
            max_err = max_err.max((d * scale - t).abs());
        }
        if t.abs() < margin {
            continue;
        }
        n += 1;
        if (t < 0.0) == (d < 0.0) {
            agree += 1;
        }
    }
    (agree as f64 / n as f64, max_err, n)
}

#[test]
fn user_mesh_directory_gives_correct_samples_and_trains() {
    let dir = temp_dir("meshes");
    write_meshes(&dir);
    let files = data::mesh_files(&dir).unwrap();
    let names: Vec<_> = files
        .iter()
        .map(|f| f.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["a_box.obj", "b_sphere.ply", "c_holed_box.obj"]);
    let truths: [(Truth, f64); 3] = [
        (box_sdf, 1e-9),
        // The UV sphere lies inside the analytic one by at most r (1 - cos(pi / 24)).
        (sphere_sdf, 0.01),
        (box_sdf, 1e-9),
    ];
    let mut samples = Vec::new();
    for (i, (f, (truth, margin))) in files.iter().zip(truths).enumerate() {
        let m = Mesh::read(f).unwrap();
        let s = data::mesh_samples(&m, 1024, 7 ^ i as u64);
        assert_eq!((s.points.len(), s.sdf.len()), (1024, 1024));
        let (agree, max_err, n) = check(&m, &s, truth, margin);
        assert!(n > 500, "{names:?}[{i}]: {n} samples away from the surface");
        if i < 2 {
            // Watertight: parity is exact.
            assert_eq!(agree, 1.0, "{}: sign agreement {agree}", names[i]);
        } else {
            // Open mesh: the majority of three rays outvotes a ray through the hole.
            assert!(agree >= 0.995, "{}: sign agreement {agree}", names[i]);
        }
        // |SDF| from 200 000 surface samples: error below the sample spacing (plus the
        // polygonal approximation of the sphere).
        let tol = if i == 1 { 0.012 } else { 0.01 };
        assert!(max_err < tol, "{}: distance error {max_err}", names[i]);
        samples.push(s);
    }
    // A tiny auto-decoder on these samples lowers its loss.
    let cfg = DecoderTrainConfig {
        width: 16,
        steps: 300,
        shapes_per_batch: 3,
        samples_per_shape: 256,
        lr_codes: 1e-2,
        ..Default::default()
    };
    let mut tr = DecoderTrainer::new(cfg, samples.len());
    let before = tr.mean_l1(&samples);
    for _ in 0..300 {
        tr.train_step(&samples);
    }
    let after = tr.mean_l1(&samples);
    assert!(after < 0.6 * before, "mean clamped L1 {before} -> {after}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn train_command_runs_on_a_mesh_directory_and_names_bad_files() {
    let dir = temp_dir("cmd");
    write_meshes(&dir);
    let out = dir.join("out");
    let args = nfslam_shape::cli::TrainArgs {
        out: out.clone(),
        meshes: vec![dir.clone()],
        generic_meshes: true,
        shapes: None,
        threads: 1,
        samples: 512,
        steps: 40,
        width: 8,
        batch_shapes: 3,
        batch_samples: 128,
        flow_steps: 5,
        seed: 3,
        code_dims: vec![16, 8],
        checkpoint_every: 20,
        resume: false,
        json: true,
    };
    nfslam_shape::cli::run(args.clone()).unwrap();
    let nf = nfslam_shape::ShapeModel::load(&out.join("nf")).unwrap();
    let ds = nfslam_shape::ShapeModel::load(&out.join("deepsdf")).unwrap();
    assert_eq!((nf.codes.len(), ds.codes.len()), (3, 3));
    assert!(nf.flow.is_some() && ds.flow.is_none());
    // The second code dimension gives a DeepSDF model of its own (as deepsdf64 is trained).
    let d8 = nfslam_shape::ShapeModel::load(&out.join("deepsdf8")).unwrap();
    assert_eq!(
        (d8.code_dim(), d8.codes.len(), d8.codes[0].len()),
        (8, 3, 8)
    );
    assert!(d8.flow.is_none());
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("recorded_deepsdf8.json")).unwrap())
            .unwrap();
    let pts: Vec<[f64; 3]> = serde_json::from_value(rec["points"].clone()).unwrap();
    let want: Vec<f64> = serde_json::from_value(rec["sdf"].clone()).unwrap();
    for (g, w) in d8.decoder.sdf(&pts, &d8.codes[0]).iter().zip(&want) {
        assert!((g - w).abs() < 1e-12, "{g} vs {w}");
    }
    let src = nf.config.training["source"].as_str().unwrap().to_string();
    assert!(src.starts_with("meshes in"), "{src}");
    // A corrupt mesh file is skipped, named in the manifest with why; the others still train.
    std::fs::write(dir.join("d_bad.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
    nfslam_shape::cli::run(args.clone()).unwrap();
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["used"], 3, "{manifest}");
    let skipped = manifest["skipped"].as_array().unwrap();
    assert_eq!(skipped.len(), 1, "{manifest}");
    assert!(
        skipped[0].as_str().unwrap().contains("d_bad.obj"),
        "{manifest}"
    );
    let nf = nfslam_shape::ShapeModel::load(&out.join("nf")).unwrap();
    assert_eq!(nf.codes.len(), 3);
    // Nothing usable left: a clear error naming the directory and the skipped file.
    let bad = dir.join("only-bad");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("e_bad.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
    let e = nfslam_shape::cli::run(nfslam_shape::cli::TrainArgs {
        meshes: vec![bad.clone()],
        ..args
    })
    .unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("nothing to train on") && msg.contains("e_bad.obj"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
