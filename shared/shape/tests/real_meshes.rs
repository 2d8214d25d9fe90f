//! Training on real car CAD meshes (`nfslam train shape --meshes DIR`, mixed with the procedural
//! family): three ModelNet40 cars of `../shared/realdata/car-meshes/modelnet-car-train` (open,
//! multi-component, in their own axes and units) are oriented, made solid and sampled; an
//! empty and a degenerate file in the same directory are skipped with their names and why; a
//! tiny model trained on them reproduces the inside / outside of each car's outer surface.

use nfslam_mesh::Mesh;
use nfslam_shape::ShapeModel;
use nfslam_shape::data::{self, MeshDirSpec, Prepared};
use std::path::{Path, PathBuf};

const CARS: [&str; 3] = ["car_0016", "car_0069", "car_0079"];

fn real_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/realdata/car-meshes/modelnet-car-train")
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nfslam-real-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_tiny_model_trains_from_three_real_meshes_and_bad_files_are_skipped() {
    let dir = temp_dir("train");
    for c in CARS {
        std::fs::copy(
            real_dir().join(format!("{c}.ply")),
            dir.join(format!("{c}.ply")),
        )
        .unwrap();
    }
    // An empty file and a mesh whose triangles have no area.
    std::fs::write(dir.join("zz_empty.ply"), b"").unwrap();
    let flat = Mesh {
        vertices: vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
        normals: vec![],
        triangles: vec![[0, 1, 2]],
    };
    flat.write_ply(&dir.join("zz_flat.ply")).unwrap();
    let out = dir.join("out");
    let args = nfslam_shape::cli::TrainArgs {
        out: out.clone(),
        meshes: vec![dir.clone()],
        generic_meshes: false,
        // Mixed with two procedural shapes (they come first).
        shapes: Some(2),
        threads: 2,
        samples: 2048,
        steps: 300,
        width: 16,
        batch_shapes: 5,
        batch_samples: 256,
        flow_steps: 10,
        seed: 5,
        code_dims: vec![16],
        checkpoint_every: 1000,
        resume: false,
        json: true,
    };
    nfslam_shape::cli::run(args).unwrap();

    // The manifest: three usable cars with car-like dimensions in metres, two files skipped
    // with their names and why.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["used"], 3, "{manifest:#}");
    let entries = manifest["meshes"].as_array().unwrap();
    assert_eq!(entries.len(), 3);
    for (e, c) in entries.iter().zip(CARS) {
        assert_eq!(e["name"], c);
        assert_eq!(e["usable"], true, "{e:#}");
        let d: Vec<f64> = serde_json::from_value(e["dimensions_m"].clone()).unwrap();
        assert!((3.0..6.3).contains(&d[0]), "{c}: length {}", d[0]);
        assert!(
            (1.0..2.7).contains(&d[1]) && (1.4..2.6).contains(&d[2]),
            "{c}: {d:?}"
        );
        let outer = e["outer_area_fraction"].as_f64().unwrap();
        assert!(outer > 0.1 && outer <= 1.0, "{c}: {outer}");
    }
    let skipped: Vec<String> = serde_json::from_value(manifest["skipped"].clone()).unwrap();
    assert_eq!(skipped.len(), 2, "{skipped:?}");
    assert!(skipped[0].contains("zz_empty.ply"), "{skipped:?}");
    assert!(skipped[1].contains("zz_flat.ply"), "{skipped:?}");

    // The model: 2 procedural + 3 mesh codes; the source names both.
    let nf = ShapeModel::load(&out.join("nf")).unwrap();
    assert_eq!(nf.codes.len(), 5);
    let src = nf.config.training["source"].as_str().unwrap();
    assert!(
        src.contains("procedural") && src.contains("meshes in") && src.contains("3 meshes used"),
        "{src}"
    );

    // Each car's code reproduces the inside / outside of its outer surface at fresh sample
    // points (other seeds than training) away from the surface.
    let spec = MeshDirSpec {
        dir: dir.clone(),
        threads: 2,
        ..Default::default()
    };
    let fresh =
        data::map_mesh_dir(&spec, |_, p| data::car_samples(p, 1500, 99), |_, _| ()).unwrap();
    let mut k = 0;
    for r in fresh {
        let Prepared::Used(s, e) = r else { continue };
        let code = &nf.codes[2 + k];
        k += 1;
        let pred = nf.decoder.sdf(&s.points, code);
        let (mut agree, mut n) = (0, 0);
        for (p, t) in pred.iter().zip(&s.sdf) {
            if t.abs() < 0.03 {
                continue;
            }
            n += 1;
            agree += ((*p < 0.0) == (*t < 0.0)) as usize;
        }
        let frac = agree as f64 / n as f64;
        assert!(n > 300, "{}: {n}", e.name);
        assert!(
            frac > 0.85,
            "{}: sign agreement {frac:.3} on {n} points",
            e.name
        );
    }
    assert_eq!(k, 3);
    let _ = std::fs::remove_dir_all(&dir);
}
