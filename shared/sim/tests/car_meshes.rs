//! Real CAD cars in the synthetic world (`nfslam sim --car-meshes`): placed without touching
//! the procedural world, standing on the road without overlapping their neighbours, rendered,
//! masked, labelled and scanned like procedural cars, their GT meshes written.

use std::path::PathBuf;
use std::sync::OnceLock;

use nalgebra::Point3;
use nfslam_geometry::StereoCamera;
use nfslam_sim::lidar::{LidarConfig, scan, velodyne_to_camera};
use nfslam_sim::output::{CarMeshes, SimConfig, generate, load_car_meshes};
use nfslam_sim::render::{RenderConfig, render_stereo};
use nfslam_sim::trajectory::{DriveKind, procedural};
use nfslam_sim::world::{CadCars, CarModel, World, WorldConfig, build, build_with_cad};

fn meshes_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/realdata/car-meshes/modelnet-car-test")
}

fn cad() -> &'static CadCars {
    static C: OnceLock<CadCars> = OnceLock::new();
    C.get_or_init(|| {
        let (c, report) = load_car_meshes(&CarMeshes {
            dir: meshes_dir(),
            share: 0.5,
        })
        .unwrap();
        assert!(report.usable.len() >= 40, "{report:?}");
        c
    })
}

fn worlds() -> &'static (nfslam_sim::trajectory::Trajectory, World, World) {
    static W: OnceLock<(nfslam_sim::trajectory::Trajectory, World, World)> = OnceLock::new();
    W.get_or_init(|| {
        let traj = procedural(11, 30, DriveKind::Street);
        let cfg = WorldConfig {
            seed: 11,
            car_resolution: 24,
            car_density: 0.9,
            ..Default::default()
        };
        let plain = build(&traj.path, &cfg);
        let mixed = build_with_cad(&traj.path, &cfg, cad());
        (traj, plain, mixed)
    })
}

fn footprint_overlap(a: &nfslam_sim::world::Car, b: &nfslam_sim::world::Car) -> bool {
    // Separating-axis test of the two footprints in the ground plane (x, z).
    let corners = |c: &nfslam_sim::world::Car| {
        let h = c.half_extents();
        [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)].map(|(sx, sz)| {
            let p = c.pose * Point3::new(sx * h[0], 0.0, sz * h[2]);
            [p.x, p.z]
        })
    };
    let (pa, pb) = (corners(a), corners(b));
    for poly in [&pa, &pb] {
        for i in 0..4 {
            let (p, q) = (poly[i], poly[(i + 1) % 4]);
            let axis = [q[1] - p[1], p[0] - q[0]];
            let proj = |pts: &[[f64; 2]; 4]| {
                pts.iter()
                    .map(|r| r[0] * axis[0] + r[1] * axis[1])
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |m, v| {
                        (m.0.min(v), m.1.max(v))
                    })
            };
            let (ra, rb) = (proj(&pa), proj(&pb));
            if ra.1 <= rb.0 || rb.1 <= ra.0 {
                return false;
            }
        }
    }
    true
}

#[test]
fn cad_cars_replace_some_slots_and_leave_the_rest_of_the_world_alone() {
    let (_, plain, mixed) = worlds();
    assert_eq!(plain.cars.len(), mixed.cars.len(), "same slots");
    let n_cad = mixed
        .cars
        .iter()
        .filter(|c| matches!(c.model, CarModel::Cad(_)))
        .count();
    assert!(
        n_cad >= 3 && n_cad < mixed.cars.len(),
        "{n_cad} of {}",
        mixed.cars.len()
    );
    for (p, m) in plain.cars.iter().zip(&mixed.cars) {
        match &m.model {
            // Procedural cars are untouched: same shape and pose.
            CarModel::Procedural(v) => {
                assert_eq!(Some(v.params()), p.vehicle().map(|x| x.params()));
                assert_eq!(m.pose, p.pose);
                assert_eq!(m.mesh, p.mesh);
            }
            CarModel::Cad(c) => {
                // Same heading, no longer than the slot + 0.5 m, standing on the same ground.
                assert_eq!(m.pose.rotation, p.pose.rotation);
                let (hp, hm) = (p.half_extents(), c.half_extents);
                assert!(2.0 * hm[0] <= 2.0 * hp[0] + 0.5 + 1e-9);
                let ground = |car: &nfslam_sim::world::Car, h: [f64; 3]| {
                    (car.pose * Point3::new(0.0, h[1], 0.0)).y
                };
                assert!((ground(m, hm) - ground(p, hp)).abs() < 1e-6, "on the road");
                let (lo, hi) = m.mesh.bounds();
                for k in 0..3 {
                    assert!((0.5 * (hi[k] - lo[k]) - hm[k]).abs() < 1e-9);
                    assert!(
                        (0.5 * (hi[k] + lo[k])).abs() < 1e-6,
                        "mesh centred on its box"
                    );
                }
            }
        }
    }
    // Other geometry (road, buildings, furniture) is the same: same number of render objects
    // and identical surfaces except for the cars'.
    assert_eq!(plain.objects.len(), mixed.objects.len());
    for (a, b) in plain.objects.iter().zip(&mixed.objects) {
        if !matches!(
            plain.surfaces[a.surface as usize],
            nfslam_sim::world::SurfaceKind::Car(_)
        ) {
            assert_eq!(a.positions, b.positions);
        }
    }
    // No two cars overlap.
    for i in 0..mixed.cars.len() {
        for j in i + 1..mixed.cars.len() {
            assert!(
                !footprint_overlap(&mixed.cars[i], &mixed.cars[j]),
                "cars {} and {} overlap",
                mixed.cars[i].id,
                mixed.cars[j].id
            );
        }
    }
}

#[test]
fn cad_cars_are_rendered_masked_and_scanned_on_their_meshes() {
    let (traj, _, world) = worlds();
    let cam = StereoCamera {
        width: 620,
        height: 188,
        fx: 718.856 / 2.0,
        fy: 718.856 / 2.0,
        cx: 607.1928 / 2.0,
        cy: 185.2157 / 2.0,
        baseline: 0.5372,
    };
    let cfg = RenderConfig {
        noise: 0.0,
        seed: 1,
        far: 120.0,
    };
    let mut seen_cad = 0;
    let mut lidar_cad = 0;
    let mut surfaces = std::collections::BTreeMap::new();
    for f in [0usize, 15, 29] {
        let pose = traj.poses[f];
        let (left, _) = render_stereo(world, &cam, &pose, &cfg, f as u64);
        for car in world
            .cars
            .iter()
            .filter(|c| matches!(c.model, CarModel::Cad(_)))
        {
            let px = left.instance.iter().filter(|&&i| i == car.id).count();
            if px > 200 {
                seen_cad += 1;
                // Masked pixels have texture (the shader gives CAD cars more than one grey).
                let greys: std::collections::BTreeSet<u8> = left
                    .instance
                    .iter()
                    .zip(&left.image.data)
                    .filter(|(i, _)| **i == car.id)
                    .map(|(_, g)| *g)
                    .collect();
                assert!(greys.len() > 10, "car {} is flat", car.id);
            }
        }
        let t_world_velo = pose * velodyne_to_camera();
        let pts = scan(
            world,
            &t_world_velo,
            &LidarConfig {
                azimuth_steps: 400,
                ..Default::default()
            },
        );
        for p in pts.iter().filter(|p| p.instance != 0) {
            let car = &world.cars[(p.instance - 1) as usize];
            if !matches!(car.model, CarModel::Cad(_)) {
                continue;
            }
            let q = car.pose.inverse() * (t_world_velo * Point3::new(p.p[0], p.p[1], p.p[2]));
            let d = surfaces
                .entry(car.id)
                .or_insert_with(|| nfslam_mesh::SurfaceDistance::new(&car.mesh))
                .sq_distance([q.x, q.y, q.z]);
            assert!(d < 1e-10, "lidar point {d} m^2 off CAD car {}", car.id);
            lidar_cad += 1;
            if lidar_cad > 300 {
                break;
            }
        }
    }
    assert!(seen_cad >= 2, "{seen_cad} CAD car views");
    assert!(lidar_cad > 50, "{lidar_cad} lidar points on CAD cars");
}

#[test]
fn the_sequence_writer_labels_cad_cars_and_writes_their_meshes() {
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sim-cad");
    let _ = std::fs::remove_dir_all(&out);
    let cfg = SimConfig {
        frames: 2,
        camera: StereoCamera {
            width: 310,
            height: 94,
            fx: 718.856 / 4.0,
            fy: 718.856 / 4.0,
            cx: 607.1928 / 4.0,
            cy: 185.2157 / 4.0,
            baseline: 0.5372,
        },
        car_resolution: 24,
        lidar: false,
        car_meshes: Some(CarMeshes {
            dir: meshes_dir(),
            share: 0.5,
        }),
        ..SimConfig::preset("small", 12).unwrap()
    };
    let summary = generate(&cfg, &out, |_, _| {}).unwrap();
    let report = summary.car_meshes.as_ref().unwrap();
    assert!(report.placed > 0);
    let cars: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(out.join("objects/cars.json")).unwrap())
            .unwrap();
    let cad: Vec<&serde_json::Value> = cars.iter().filter(|c| c.get("source").is_some()).collect();
    assert_eq!(cad.len(), report.placed);
    for c in &cad {
        assert!(c["source"].as_str().unwrap().starts_with("mesh:car_"));
        assert!(c.get("params").is_none());
        let id = c["id"].as_u64().unwrap();
        let m = nfslam_mesh::Mesh::read_ply(&out.join(format!("objects/car_{id:03}.ply"))).unwrap();
        let (lo, hi) = m.bounds();
        let he: Vec<f64> = c["half_extents"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for k in 0..3 {
            assert!((0.5 * (hi[k] - lo[k]) - he[k]).abs() < 1e-5);
        }
    }
    // Procedural cars keep their parameters and no source.
    assert!(
        cars.iter()
            .any(|c| c.get("params").is_some() && c.get("source").is_none())
    );
    let labels = nfslam_kitti::read_tracking_labels(&out.join("labels.txt")).unwrap();
    let cad_ids: Vec<i64> = cad.iter().map(|c| c["id"].as_i64().unwrap()).collect();
    assert!(
        labels
            .iter()
            .any(|l| cad_ids.contains(&(l.track_id as i64)) && l.kind == "Car"),
        "a CAD car is labelled"
    );
    // An unusable directory is an error naming it.
    let e = load_car_meshes(&CarMeshes {
        dir: out.join("objects-none"),
        share: 0.3,
    })
    .unwrap_err();
    assert!(e.to_string().contains("objects-none"), "{e}");
}
