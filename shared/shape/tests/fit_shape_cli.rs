//! `nfslam fit shape` end to end (`cli::run_fit`): a held-out vehicle scanned into a KITTI
//! velodyne `.bin` among clutter, with its velodyne box, is fitted; `fit.json` holds a
//! converged fit whose mesh box matches the true dimensions and whose pose is the vehicle's,
//! and the meshes are written. Bad input gives an error naming the file.

use clap::Parser;
use nfslam_shape::cli::{FitArgs, run_fit};
use nfslam_sim::vehicle::{Split, Vehicle, VehicleParams, split_seeds};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: FitArgs,
}

fn args(v: &[&str]) -> FitArgs {
    Cli::parse_from(std::iter::once("fit").chain(v.iter().copied())).args
}

#[test]
fn fits_a_velodyne_scan_in_its_box_and_writes_code_pose_and_meshes() {
    let dir = std::env::temp_dir().join(format!("nfslam-fit-shape-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let v = Vehicle::new(VehicleParams::sample(split_seeds(Split::Test, 3)[2]));
    let half = v.half_extents();
    // The vehicle in the velodyne frame (x forward, y left, z up): centre 12 m ahead and 3 m
    // to the left, heading 0.5 rad about z. Object (x forward, y down, z left) -> velodyne:
    // p = c + x (cos, sin, 0) + y (0, 0, -1) + z (-sin, cos, 0).
    let (c, yaw) = ([12.0, 3.0, -0.9], 0.5f64);
    let (s, co) = yaw.sin_cos();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut pts: Vec<[f64; 3]> = v
        .surface_points(700, 4)
        .iter()
        .map(|p| {
            let n = |r: &mut ChaCha8Rng| 0.01 * (r.random::<f64>() - 0.5);
            [
                c[0] + p[0] * co - p[2] * s + n(&mut rng),
                c[1] + p[0] * s + p[2] * co + n(&mut rng),
                c[2] - p[1] + n(&mut rng),
            ]
        })
        .collect();
    // Clutter far from the box (another object, a wall): cropped away.
    for k in 0..300 {
        let t = k as f64 / 300.0;
        pts.push([25.0 + 5.0 * t, -8.0, -1.0 + 2.0 * t]);
    }
    let mut bytes = Vec::new();
    for p in &pts {
        for x in [p[0], p[1], p[2], 0.5] {
            bytes.extend_from_slice(&(x as f32).to_le_bytes());
        }
    }
    let bin = dir.join("000000.bin");
    std::fs::write(&bin, &bytes).unwrap();
    // The box as a detector gives it: centre 0.2 m off, 5 % too long, 0.1 rad of yaw off.
    let (l, w, h) = (2.0 * half[0], 2.0 * half[2], 2.0 * half[1]);
    let bx = format!(
        "{},{},{},{},{},{},{}",
        c[0] + 0.15,
        c[1] - 0.13,
        c[2],
        1.05 * l,
        w,
        h,
        yaw + 0.1
    );
    let out = dir.join("out");
    run_fit(args(&[
        bin.to_str().unwrap(),
        "--box",
        &bx,
        "--resolution",
        "32",
        "--out",
        out.to_str().unwrap(),
    ]))
    .expect("fit");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    assert_eq!(json["frame"], "velodyne");
    assert_eq!(json["config"], "surface");
    // The clutter is cropped away; the box's errors may cut a few of the vehicle's corners.
    let fitted = json["points_fitted"].as_u64().unwrap();
    assert!((600..=700).contains(&fitted), "{fitted} points fitted");
    assert!(
        matches!(json["status"].as_str(), Some("Converged" | "MaxIterations")),
        "{json}"
    );
    assert!(json["final_cost"].as_f64().unwrap() < json["initial_cost"].as_f64().unwrap());
    assert_eq!(json["code"].as_array().unwrap().len(), 16);
    // The mesh's box (object frame, metres) has the true dimensions within 10 %.
    let lo: Vec<f64> =
        serde_json::from_value(json["mesh_box_object_frame"]["min"].clone()).unwrap();
    let hi: Vec<f64> =
        serde_json::from_value(json["mesh_box_object_frame"]["max"].clone()).unwrap();
    for k in 0..3 {
        let (got, want) = (hi[k] - lo[k], 2.0 * half[k]);
        assert!(
            (got - want).abs() < 0.1 * want,
            "axis {k}: {got:.3} m against {want:.3} m"
        );
    }
    // The fitted pose is the vehicle's: centre within 10 cm, heading within 0.05 rad.
    let t: Vec<f64> =
        serde_json::from_value(json["t_world_object"]["translation"].clone()).unwrap();
    let r: Vec<Vec<f64>> =
        serde_json::from_value(json["t_world_object"]["rotation"].clone()).unwrap();
    let centre_err = ((t[0] - c[0]).powi(2) + (t[1] - c[1]).powi(2) + (t[2] - c[2]).powi(2)).sqrt();
    assert!(centre_err < 0.1, "centre off by {centre_err:.3} m");
    let heading = r[1][0].atan2(r[0][0]);
    assert!(
        (heading - yaw).abs() < 0.05,
        "heading {heading:.3} against {yaw}"
    );
    for f in ["mesh.ply", "mesh_object.ply"] {
        let m = nfslam_mesh::Mesh::read(&out.join(f)).unwrap();
        assert!(!m.triangles.is_empty(), "{f}");
    }

    // Bad input: all-NaN text, a box that holds no point, a torn .bin: errors naming the file.
    let nan = dir.join("nan.xyz");
    std::fs::write(&nan, "nan nan nan\nnan 1 2\n").unwrap();
    let e = run_fit(args(&[nan.to_str().unwrap()])).unwrap_err();
    assert!(format!("{e:#}").contains("nan.xyz") && format!("{e:#}").contains("no finite"));
    let e = run_fit(args(&[
        bin.to_str().unwrap(),
        "--box",
        "-40,0,0,4,2,1.5,0",
        "--out",
        out.to_str().unwrap(),
    ]))
    .unwrap_err();
    assert!(format!("{e:#}").contains("none of its"), "{e:#}");
    let e = run_fit(args(&[bin.to_str().unwrap(), "--box", "1,2,3"])).unwrap_err();
    assert!(format!("{e:#}").contains("7 comma-separated"), "{e:#}");
    let torn = dir.join("torn.bin");
    std::fs::write(&torn, &bytes[..bytes.len() - 3]).unwrap();
    let e = run_fit(args(&[torn.to_str().unwrap(), "--box", &bx])).unwrap_err();
    assert!(format!("{e:#}").contains("torn.bin"), "{e:#}");
    std::fs::remove_dir_all(&dir).ok();
}
