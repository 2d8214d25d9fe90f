//! `nfslam bench shapes --meshes DIR`: the Table I/II protocol on a real PASCAL3D+ car (its
//! outer surface as ground truth, partial views ray cast against the mesh), with an unreadable
//! file in the directory left out by name.

use nfslam_shape::bench::{CASES, mesh_shape_inputs, view_directions};
use nfslam_shape::data::{self, MeshDirSpec, Prepared};
use std::path::{Path, PathBuf};

fn car01() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/realdata/car-meshes/pascal3d-car/car01.ply")
}

#[test]
fn mesh_bench_scores_a_real_car_and_names_what_it_left_out() {
    let dir = std::env::temp_dir().join(format!("nfslam-mesh-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(car01(), dir.join("car01.ply")).unwrap();
    std::fs::write(
        dir.join("zz_broken.ply"),
        b"ply\nformat ascii 1.0\nend_header\n",
    )
    .unwrap();

    // The inputs: every case has its point sets in the normalized frame; the partial views are
    // 10 views of (nearly) 50 points, each on the side facing its viewpoint.
    let spec = MeshDirSpec {
        dir: dir.clone(),
        threads: 1,
        ..Default::default()
    };
    let prepared =
        data::map_mesh_dir(&spec, |_, p| mesh_shape_inputs(p, 2000, 7), |_, _| ()).unwrap();
    assert_eq!(prepared.len(), 2);
    let Prepared::Used(inputs, _) = &prepared[0] else {
        panic!("car01 not usable: {:?}", prepared[0]);
    };
    assert!(matches!(&prepared[1], Prepared::Skipped(w) if w.contains("zz_broken.ply")));
    assert_eq!(inputs.name, "car01");
    assert!(
        inputs
            .gt
            .iter()
            .all(|q| q.iter().map(|v| v * v).sum::<f64>() < 1.0)
    );
    let partial = CASES.iter().position(|c| c.0 == "partial").unwrap();
    let views = &inputs.cases[partial];
    assert_eq!(views.len(), 10);
    for (v, d) in views.iter().zip(view_directions()) {
        assert!(v.len() >= 40, "{} points", v.len());
        let mean: f64 = v
            .iter()
            .map(|q| q[0] * d[0] + q[1] * d[1] + q[2] * d[2])
            .sum::<f64>()
            / v.len() as f64;
        assert!(mean > 0.0, "a view's points lie on its far side: {mean}");
    }

    // The command: Gauss-Newton rows only (quick), the car scored, the broken file left out.
    let out = dir.join("out");
    nfslam_shape::cli::run_bench(nfslam_shape::cli::BenchArgs {
        nf: None,
        deepsdf: None,
        shapes: 10,
        resolution: 16,
        adam_iterations: 10,
        threads: 1,
        prior_weight: 1e-6,
        tolerance: nfslam_shape::fit::FitOptions::default().tolerance,
        gn_iterations: 10,
        fixed_prior: false,
        gn_only: true,
        views: false,
        deepsdf64: None,
        split: "test".into(),
        rows: vec![],
        no_speed: true,
        meshes: vec![dir.clone()],
        out: out.clone(),
        json: false,
    })
    .unwrap();
    let md = std::fs::read_to_string(out.join("shapes.md")).unwrap();
    assert!(
        md.contains("car meshes in") && md.contains("Left out (1)"),
        "{md}"
    );
    assert!(md.contains("zz_broken.ply"), "{md}");
    let csv = std::fs::read_to_string(out.join("shapes.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), CASES.len() * 2, "{csv}");
    for r in rows {
        let f: Vec<&str> = r.rsplitn(7, ',').collect();
        // mean chamfer x 1000 (normalized units): a car fitted in the wrong frame (turned by 90
        // degrees) scores near 90; a fit of the right car well below 20.
        let mean: f64 = f[4].parse().unwrap();
        assert!(mean.is_finite() && mean < 20.0, "{r}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
