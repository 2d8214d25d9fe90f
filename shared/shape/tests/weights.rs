//! The shipped default weights load and reproduce the SDF values recorded when they were
//! trained (`weights/recorded.json`, `weights/recorded_deepsdf64.json`, written by `nfslam
//! train shape`).

use nfslam_shape::cli::probe_points;
use nfslam_shape::decoder::CODE_DIM;
use nfslam_shape::fit::{FitOptions, Fitter, Similarity};
use nfslam_shape::model::{ModelKind, ShapeModel};

fn recorded() -> serde_json::Value {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/recorded.json");
    serde_json::from_str(&std::fs::read_to_string(p).expect("weights/recorded.json")).expect("json")
}

#[test]
fn shipped_weights_reproduce_recorded_sdf_values() {
    let nf = ShapeModel::load(&ShapeModel::default_nf_path()).unwrap();
    let ds = ShapeModel::load(&ShapeModel::default_deepsdf_path()).unwrap();
    assert_eq!(nf.config.kind, ModelKind::Nf);
    assert_eq!(ds.config.kind, ModelKind::Deepsdf);
    assert!(nf.flow.is_some() && ds.flow.is_none());
    let rec = recorded();
    let pts: Vec<[f64; 3]> = serde_json::from_value(rec["points"].clone()).unwrap();
    // The probe points come from sin/cos, whose last bit may differ between builds: evaluate at
    // the recorded points, and only check they are the documented probes.
    for (a, b) in pts.iter().zip(probe_points()) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-12);
        }
    }
    let want: Vec<f64> = serde_json::from_value(rec["sdf"].clone()).unwrap();
    for m in [&nf, &ds] {
        let got = m.decoder.sdf(&pts, &m.codes[0]);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-12, "{g} vs {w}");
        }
    }
    let w0: Vec<f64> = serde_json::from_value(rec["w_of_code0"].clone()).unwrap();
    let c0: &[f64; CODE_DIM] = nf.codes[0].as_slice().try_into().unwrap();
    let w = nf.flow.as_ref().unwrap().inverse(c0);
    for k in 0..CODE_DIM {
        assert!((w[k] - w0[k]).abs() < 1e-9);
    }
}

#[test]
fn shipped_64d_deepsdf_reproduces_its_recorded_sdf_values() {
    let ds = ShapeModel::load(&ShapeModel::default_deepsdf64_path()).unwrap();
    assert_eq!(ds.config.kind, ModelKind::Deepsdf);
    assert_eq!(ds.code_dim(), 64);
    assert!(ds.flow.is_none());
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/weights/recorded_deepsdf64.json"
    );
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p).expect("recorded_deepsdf64.json"))
            .expect("json");
    let pts: Vec<[f64; 3]> = serde_json::from_value(rec["points"].clone()).unwrap();
    for (a, b) in pts.iter().zip(probe_points()) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-12);
        }
    }
    let want: Vec<f64> = serde_json::from_value(rec["sdf"].clone()).unwrap();
    let got = ds.decoder.sdf(&pts, &ds.codes[0]);
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-12, "{g} vs {w}");
    }
    // Trained codes: one per training shape, of the recorded scale.
    assert_eq!(ds.codes.len(), 200);
    let rms = (ds.codes.iter().flatten().map(|v| v * v).sum::<f64>() / (200.0 * 64.0)).sqrt();
    assert!((rms - ds.config.code_sigma).abs() < 1e-12 * rms.max(1.0));
}

#[test]
fn shipped_model_fits_a_held_out_vehicle() {
    use nfslam_sim::vehicle::{Split, Vehicle, VehicleParams, split_seeds};
    let nf = ShapeModel::load(&ShapeModel::default_nf_path()).unwrap();
    let seed = split_seeds(Split::Test, 1)[0];
    let v = Vehicle::new(VehicleParams::sample(seed));
    let n = v.normalization();
    let pts: Vec<[f64; 3]> = v
        .surface_points(300, 5)
        .iter()
        .map(|p| n.to_normalized(*p))
        .collect();
    let gt: Vec<[f64; 3]> = v
        .surface_points(2000, 6)
        .iter()
        .map(|p| n.to_normalized(*p))
        .collect();
    let mut f = Fitter::new(&nf, 300);
    let r = f.fit_gn(
        &nf,
        &pts,
        &[0.0; CODE_DIM],
        &Similarity::identity(),
        &FitOptions::default(),
    );
    assert!(r.cost < r.initial_cost);
    let mesh = nfslam_shape::mesh::decoder_mesh(&nf, &r.code, 32);
    let s = mesh.sample_surface(2000, 1);
    let c0 = nfslam_mesh::chamfer_bidirectional(
        &nfslam_shape::mesh::decoder_mesh(&nf, &[0.0; CODE_DIM], 32).sample_surface(2000, 1),
        &gt,
    );
    let c = nfslam_mesh::chamfer_bidirectional(&s, &gt);
    // The fitted shape is closer to the truth than the mean shape, and close in absolute terms
    // (chamfer x 1000 below 5 in the normalized frame).
    assert!(c < c0 && c * 1000.0 < 5.0, "chamfer {c} (mean shape {c0})");
}
