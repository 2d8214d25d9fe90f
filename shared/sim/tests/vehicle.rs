//! Properties of the procedural vehicle family against independent truth.

use nfslam_sim::vehicle::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn one_of_each() -> Vec<Vehicle> {
    BodyType::ALL
        .iter()
        .enumerate()
        .map(|(i, &b)| Vehicle::new(VehicleParams::sample_of(b, 17 + i as u64)))
        .collect()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn random_point(rng: &mut ChaCha8Rng, h: [f64; 3], pad: f64) -> [f64; 3] {
    [
        (rng.random::<f64>() * 2.0 - 1.0) * (h[0] + pad),
        (rng.random::<f64>() * 2.0 - 1.0) * (h[1] + pad),
        (rng.random::<f64>() * 2.0 - 1.0) * (h[2] + pad),
    ]
}

#[test]
fn parameters_are_deterministic_and_cover_the_family() {
    assert_eq!(VehicleParams::sample(42), VehicleParams::sample(42));
    assert_ne!(VehicleParams::sample(42), VehicleParams::sample(43));
    let mut seen = std::collections::BTreeSet::new();
    for s in split_seeds(Split::Train, 300) {
        let p = VehicleParams::sample(s);
        seen.insert(p.body);
        assert!((3.5..=5.5).contains(&p.length), "{p:?}");
        assert!(p.wheelbase + p.front_overhang < p.length);
        assert!(p.track + p.tyre_width < p.width);
        assert!(p.ground_clearance < p.wheel_radius);
        assert!(p.beltline < p.height && p.nose_height <= p.beltline);
        assert!(
            p.bonnet_length + p.boot_length + p.windscreen_run + p.rear_window_run < p.length - 0.5,
            "no roof left: {p:?}"
        );
    }
    assert_eq!(seen.len(), BodyType::ALL.len());
}

#[test]
fn splits_are_disjoint() {
    let a = split_seeds(Split::Train, 1000);
    let b = split_seeds(Split::Val, 1000);
    let c = split_seeds(Split::Test, 1000);
    let all: std::collections::BTreeSet<u64> = a.iter().chain(&b).chain(&c).copied().collect();
    assert_eq!(all.len(), 3000);
    assert_eq!(&split_seeds(Split::Train, 10)[..], &a[..10]);
}

#[test]
fn sdf_is_one_lipschitz() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for v in one_of_each() {
        let h = v.half_extents();
        for _ in 0..4000 {
            let a = random_point(&mut rng, h, 0.5);
            // Mix of close and far pairs.
            let s = if rng.random::<bool>() { 0.02 } else { 1.0 };
            let b = [
                a[0] + s * (rng.random::<f64>() - 0.5),
                a[1] + s * (rng.random::<f64>() - 0.5),
                a[2] + s * (rng.random::<f64>() - 0.5),
            ];
            let df = (v.sdf(a) - v.sdf(b)).abs();
            assert!(
                df <= dist(a, b) * (1.0 + 1e-9) + 1e-12,
                "{:?}",
                v.params().body
            );
        }
    }
}

#[test]
fn tight_box_is_tight_and_exact_above_the_roof() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for v in one_of_each() {
        let h = v.half_extents();
        let p = v.params();
        assert_eq!(h, [p.length / 2.0, p.height / 2.0, p.width / 2.0]);
        // Outside the box the SDF is at least the distance to the box.
        for _ in 0..2000 {
            let q = random_point(&mut rng, h, 1.0);
            let out = [
                (q[0].abs() - h[0]).max(0.0),
                (q[1].abs() - h[1]).max(0.0),
                (q[2].abs() - h[2]).max(0.0),
            ];
            let d_box = (out[0].powi(2) + out[1].powi(2) + out[2].powi(2)).sqrt();
            if d_box > 0.0 {
                assert!(v.sdf(q) >= d_box - 1e-12, "{q:?}");
            }
        }
        // Every face of the box is touched: the surface comes within 2 mm of each face.
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let mut best = f64::INFINITY;
                for _ in 0..20000 {
                    let mut q = random_point(&mut rng, h, 0.0);
                    q[axis] = sign * h[axis];
                    best = best.min(v.sdf(q));
                }
                assert!(best < 2e-3, "{:?} face {axis} {sign}: {best}", p.body);
            }
        }
        // One metre above the middle of the flat roof the distance is exactly one metre.
        let above = [0.0, -h[1] - 1.0, 0.0];
        // x = 0 lies under the roof for every body type.
        let d = v.sdf(above);
        assert!((d - 1.0).abs() < 1e-9, "{:?}: {d}", p.body);
    }
}

#[test]
fn surface_points_lie_on_the_surface_and_cover_it() {
    for v in one_of_each() {
        let pts = v.surface_points(3000, 5);
        assert_eq!(pts.len(), 3000);
        for p in &pts {
            assert!(v.sdf(*p).abs() < 1e-4);
        }
        // Near-uniform by area: compare the left/right, front/back and top/bottom shares with
        // area-weighted samples of the marching-cubes mesh (independent sampler).
        let mesh = v.mesh(96);
        let reference = mesh.sample_surface(20000, 9);
        for axis in 0..3 {
            let a = pts.iter().filter(|p| p[axis] > 0.0).count() as f64 / pts.len() as f64;
            let b =
                reference.iter().filter(|p| p[axis] > 0.0).count() as f64 / reference.len() as f64;
            assert!(
                (a - b).abs() < 0.04,
                "{:?} axis {axis}: {a} vs {b}",
                v.params().body
            );
        }
        // Same points as the mesh surface: every sample is near a mesh sample.
        let cd = nfslam_mesh::chamfer_unidirectional(&pts, &reference);
        assert!(cd < 1e-3, "{:?} chamfer {cd}", v.params().body);
    }
}

#[test]
fn sdf_sign_agrees_with_mesh_ray_parity_and_mesh_is_watertight() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for v in one_of_each() {
        let mesh = v.mesh(64);
        assert!(mesh.triangles.len() > 1000);
        assert_eq!(
            mesh.boundary_or_nonmanifold_edges(),
            0,
            "{:?}",
            v.params().body
        );
        let h = v.half_extents();
        let cell = 2.0 * (h[0] + 0.02) / 64.0;
        let mut checked = 0;
        let mut inside = 0;
        for _ in 0..500 {
            let p = random_point(&mut rng, h, 0.2);
            let d = v.sdf(p);
            if d.abs() < cell {
                continue; // within a cell of the surface the mesh may differ
            }
            checked += 1;
            inside += (d < 0.0) as usize;
            assert_eq!(
                d < 0.0,
                mesh.contains_by_ray_parity(p),
                "{:?} at {p:?}, sdf {d}",
                v.params().body
            );
        }
        assert!(checked > 250 && inside > 40, "{checked} {inside}");
    }
}

#[test]
fn training_samples_follow_the_deepsdf_recipe() {
    let v = Vehicle::new(VehicleParams::sample(7));
    let n = v.normalization();
    assert_eq!(n.centre, [0.0; 3]);
    // The shape is inside the unit sphere with a margin.
    for p in v.surface_points(2000, 1) {
        let q = n.to_normalized(p);
        let r = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
        assert!(r < 0.96, "{r}");
    }
    let s = v.training_samples(5000, 3);
    assert_eq!(s.len(), 5000);
    let mut near = 0;
    for (q, d) in &s {
        assert_eq!(*d, v.sdf_normalized(*q));
        let p = n.to_object(*q);
        assert!((d * n.scale - v.sdf(p)).abs() < 1e-12);
        if d.abs() < 0.03 {
            near += 1;
        }
    }
    assert!(near > 2500, "near {near}");
    // The uniform part is inside the unit ball and both signs occur.
    let uni = &s[4500..];
    assert!(
        uni.iter()
            .all(|(q, _)| q.iter().map(|x| x * x).sum::<f64>() <= 1.0)
    );
    assert!(s.iter().any(|(_, d)| *d < 0.0) && s.iter().any(|(_, d)| *d > 0.0));
    assert_eq!(v.training_samples(100, 3), v.training_samples(100, 3));
}

#[test]
fn partial_points_are_the_visible_side() {
    for v in one_of_each() {
        for view in [[1.0, -0.3, 0.5], [-0.2, -1.0, -0.4], [0.0, 0.0, -1.0]] {
            let pts = v.partial_points(view, 500, 4);
            assert_eq!(pts.len(), 500);
            let l = (view[0] * view[0] + view[1] * view[1] + view[2] * view[2]).sqrt();
            let u = [view[0] / l, view[1] / l, view[2] / l];
            let mut facing = 0;
            for p in &pts {
                assert!(v.sdf(*p).abs() < 1e-4);
                // Nothing between the point and the viewer: a ray back towards it is free.
                let o = [p[0] + 2e-3 * u[0], p[1] + 2e-3 * u[1], p[2] + 2e-3 * u[2]];
                let g = v.gradient(*p);
                let cos = g[0] * u[0] + g[1] * u[1] + g[2] * u[2];
                if cos > 0.2 {
                    facing += 1;
                    assert!(v.raycast(o, u, 20.0).is_none(), "occluded point {p:?}");
                }
                assert!(cos > -0.05, "back-facing point {p:?} cos {cos}");
            }
            assert!(facing > 400);
        }
    }
}

#[test]
fn materials_separate_glass_wheels_and_paint() {
    for v in one_of_each() {
        let pts = v.surface_points(4000, 11);
        let mut counts = std::collections::BTreeMap::new();
        for p in &pts {
            *counts
                .entry(format!("{:?}", v.material(*p)))
                .or_insert(0usize) += 1;
        }
        for m in ["Paint", "Window", "Tyre", "Rim"] {
            assert!(
                counts.get(m).copied().unwrap_or(0) > 20,
                "{:?}: {counts:?}",
                v.params().body
            );
        }
        assert!(counts["Paint"] > counts["Window"]);
    }
}

#[test]
fn shape_dataset_export_writes_params_meshes_and_samples() {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("shapes");
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = nfslam_sim::output::ShapesConfig {
        split: Split::Val,
        count: 2,
        resolution: 24,
        samples: 100,
        seed: 1,
    };
    nfslam_sim::output::export_shapes(&cfg, &dir, |_, _| {}).unwrap();
    for i in 0..2 {
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join(format!("{i:04}.json"))).unwrap())
                .unwrap();
        let seed = json["seed"].as_u64().unwrap();
        assert_eq!(seed, split_seeds(Split::Val, 2)[i]);
        let v = Vehicle::new(VehicleParams::sample(seed));
        assert_eq!(
            json["params"]["length"].as_f64().unwrap(),
            v.params().length
        );
        let bytes = std::fs::read(dir.join(format!("{i:04}.sdf.bin"))).unwrap();
        assert_eq!(bytes.len(), 100 * 16);
        // Each record's SDF is the normalized SDF at its point (float32).
        for rec in bytes.chunks_exact(16).take(10) {
            let f = |k: usize| f32::from_le_bytes(rec[4 * k..4 * k + 4].try_into().unwrap()) as f64;
            let d = v.sdf_normalized([f(0), f(1), f(2)]);
            assert!((d - f(3)).abs() < 1e-5, "{d} vs {}", f(3));
        }
        let mesh = nfslam_mesh::Mesh::read_ply(&dir.join(format!("{i:04}.ply"))).unwrap();
        assert!(mesh.triangles.len() > 100);
    }
}
