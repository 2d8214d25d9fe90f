//! Ground truth of the rendered street is exact: masks, depth, lidar, labels, determinism.

use std::sync::OnceLock;

use nalgebra::{Point3, Vector3};
use nfslam_geometry::{Se3, StereoCamera};
use nfslam_sim::lidar::{LidarConfig, scan, velodyne_to_camera};
use nfslam_sim::output::{Drive, SimConfig, generate, label_for};
use nfslam_sim::render::{CameraImage, RenderConfig, render_stereo};
use nfslam_sim::trajectory::{DriveKind, Trajectory, procedural};
use nfslam_sim::world::{World, WorldConfig, build};

/// KITTI 00-02 intrinsics at half resolution (keeps the dev-profile tests fast).
fn half_kitti() -> StereoCamera {
    let k = StereoCamera::kitti_00();
    StereoCamera {
        width: 620,
        height: 188,
        fx: k.fx / 2.0,
        fy: k.fy / 2.0,
        cx: k.cx / 2.0,
        cy: k.cy / 2.0,
        baseline: k.baseline,
    }
}

struct Scene {
    traj: Trajectory,
    world: World,
    cam: StereoCamera,
    frames: Vec<(CameraImage, CameraImage)>,
}

fn scene() -> &'static Scene {
    static S: OnceLock<Scene> = OnceLock::new();
    S.get_or_init(|| {
        let traj = procedural(5, 12, DriveKind::Street);
        let world = build(
            &traj.path,
            &WorldConfig {
                seed: 5,
                car_resolution: 32,
                car_density: 0.9,
                ..Default::default()
            },
        );
        let cam = half_kitti();
        let cfg = RenderConfig {
            noise: 0.0,
            seed: 5,
            far: 120.0,
        };
        let frames = [0usize, 6, 11]
            .iter()
            .map(|&f| render_stereo(&world, &cam, &traj.poses[f], &cfg, f as u64))
            .collect();
        Scene {
            traj,
            world,
            cam,
            frames,
        }
    })
}

fn pose_of(s: &Scene, k: usize) -> Se3 {
    s.traj.poses[[0usize, 6, 11][k]]
}

#[test]
fn gt_mesh_vertices_land_in_their_masks_up_to_occlusion() {
    let s = scene();
    let (w, h) = (s.cam.width as i64, s.cam.height as i64);
    let mut checked = 0;
    let mut cars_seen = 0;
    for (k, (left, _)) in s.frames.iter().enumerate() {
        let t_cam_world = pose_of(s, k).inverse();
        for car in &s.world.cars {
            let mut n = 0;
            for v in &car.mesh.vertices {
                let pc = t_cam_world * (car.pose * Point3::new(v[0], v[1], v[2]));
                if pc.z < 1.0 {
                    continue;
                }
                let Some(obs) = s.cam.project(&pc.coords) else {
                    continue;
                };
                let (u, vv) = (obs.u_left.round() as i64, obs.v.round() as i64);
                if u < 1 || vv < 1 || u >= w - 1 || vv >= h - 1 {
                    continue;
                }
                // In the car's mask, or behind something nearer (3x3 for the silhouette edge).
                let ok = (-1..=1).any(|dy| {
                    (-1..=1).any(|dx| {
                        let i = ((vv + dy) * w + u + dx) as usize;
                        left.instance[i] == car.id || (left.depth[i] as f64) < pc.z - 0.02
                    })
                });
                assert!(
                    ok,
                    "car {} vertex {v:?} at ({u}, {vv}) depth {}",
                    car.id, pc.z
                );
                n += 1;
            }
            checked += n;
            cars_seen += (n > 50) as usize;
        }
    }
    assert!(
        checked > 5000 && cars_seen >= 6,
        "{checked} vertices, {cars_seen} cars"
    );
}

fn bilinear(img: &nfslam_geometry::GreyImage, x: f64, y: f64) -> f64 {
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let g = |a, b| img.get(a, b) as f64;
    g(x0, y0) * (1.0 - fx) * (1.0 - fy)
        + g(x0 + 1, y0) * fx * (1.0 - fy)
        + g(x0, y0 + 1) * (1.0 - fx) * fy
        + g(x0 + 1, y0 + 1) * fx * fy
}

fn ncc(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt().max(1e-9)
}

#[test]
fn disparity_from_gt_depth_aligns_left_and_right() {
    let s = scene();
    let r = 3i64;
    let (mut good, mut shifted) = (Vec::new(), Vec::new());
    for (left, right) in &s.frames {
        let w = s.cam.width as i64;
        for v in (r + 1..s.cam.height as i64 - r - 1).step_by(5) {
            for u in (r + 40..w - r - 2).step_by(5) {
                let z = left.depth[(v * w + u) as usize] as f64;
                if !z.is_finite() || z > 60.0 {
                    continue;
                }
                // Skip depth discontinuities and occlusion borders (the right camera sees
                // around them differently).
                let mut lo = f64::INFINITY;
                let mut hi: f64 = 0.0;
                for dv in -r - 1..=r + 1 {
                    for du in -r - 6..=r + 1 {
                        let d = left.depth[((v + dv) * w + (u + du).max(0)) as usize] as f64;
                        lo = lo.min(d);
                        hi = hi.max(d);
                    }
                }
                if hi > 1.1 * lo || !hi.is_finite() {
                    continue;
                }
                let d = s.cam.bf() / z;
                let ur = u as f64 - d;
                if ur < (r + 4) as f64 {
                    continue;
                }
                let mut a = Vec::new();
                let mut b = Vec::new();
                let mut c = Vec::new();
                for dv in -r..=r {
                    for du in -r..=r {
                        a.push(left.image.get((u + du) as u32, (v + dv) as u32) as f64);
                        b.push(bilinear(&right.image, ur + du as f64, (v + dv) as f64));
                        c.push(bilinear(
                            &right.image,
                            ur + du as f64 + 3.0,
                            (v + dv) as f64,
                        ));
                    }
                }
                let m = a.iter().sum::<f64>() / a.len() as f64;
                let sd = (a.iter().map(|x| (x - m).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
                if sd < 6.0 {
                    continue; // no texture to correlate
                }
                good.push(ncc(&a, &b));
                shifted.push(ncc(&a, &c));
            }
        }
    }
    assert!(good.len() > 300, "{} patches", good.len());
    good.sort_by(f64::total_cmp);
    shifted.sort_by(f64::total_cmp);
    let med = good[good.len() / 2];
    let med_shift = shifted[shifted.len() / 2];
    assert!(med > 0.95, "median NCC at the GT disparity {med}");
    assert!(
        med_shift < med - 0.2,
        "a 3 px wrong disparity scores {med_shift} vs {med}"
    );
}

/// Distance from a point to a triangle (Ericson, Real-Time Collision Detection 5.1.5).
fn point_triangle_distance(
    p: Vector3<f64>,
    a: Vector3<f64>,
    b: Vector3<f64>,
    c: Vector3<f64>,
) -> f64 {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return ap.norm();
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return bp.norm();
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (p - (a + ab * v)).norm();
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return cp.norm();
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (p - (a + ac * w)).norm();
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (p - (b + (c - b) * w)).norm();
    }
    let denom = 1.0 / (va + vb + vc);
    let v = vb * denom;
    let w = vc * denom;
    (p - (a + ab * v + ac * w)).norm()
}

#[test]
fn lidar_points_lie_on_gt_surfaces() {
    let s = scene();
    let tr = velodyne_to_camera();
    let t_world_velo = pose_of(s, 0) * tr;
    let cfg = LidarConfig {
        azimuth_steps: 500,
        ..Default::default()
    };
    let pts = scan(&s.world, &t_world_velo, &cfg);
    assert!(pts.len() > 10000, "{} points", pts.len());
    // Car points: on their GT mesh (object frame) and within 5 cm of the analytic surface.
    let mut car_pts = 0;
    let mut near = 0;
    for p in pts.iter().filter(|p| p.instance != 0).step_by(7) {
        let car = &s.world.cars[(p.instance - 1) as usize];
        let q = car.pose.inverse() * (t_world_velo * Point3::new(p.p[0], p.p[1], p.p[2]));
        let v = |i: u32| {
            let a = car.mesh.vertices[i as usize];
            Vector3::new(a[0], a[1], a[2])
        };
        let d = car
            .mesh
            .triangles
            .iter()
            .map(|t| point_triangle_distance(q.coords, v(t[0]), v(t[1]), v(t[2])))
            .fold(f64::INFINITY, f64::min);
        assert!(d < 1e-6, "car {} point {q} is {d} m off its mesh", car.id);
        // The mesh (32 cells across) approximates the analytic surface within a cell.
        let vehicle = car.vehicle().expect("procedural world");
        let he = vehicle.half_extents();
        let cell = 2.0 * (he[0].max(he[1]).max(he[2]) + 0.02) / 32.0;
        let sd = vehicle.sdf([q.x, q.y, q.z]).abs();
        assert!(sd < cell, "{sd} vs cell {cell}");
        near += (sd < cell / 4.0) as usize;
        car_pts += 1;
    }
    assert!(car_pts > 100, "{car_pts} car points");
    assert!(
        near as f64 > 0.9 * car_pts as f64,
        "{near} of {car_pts} within 2 cm"
    );
    // Road points: the road is flat at 1.65 m below the camera, the velodyne 8 cm above it
    // (the road rises 10 micrometres per metre of path so crossing stretches never z-fight:
    // under 2 mm here).
    let road: Vec<_> = pts
        .iter()
        .filter(|p| p.instance == 0 && p.p[0] > 3.0 && p.p[0] < 15.0 && p.p[1].abs() < 2.0)
        .collect();
    assert!(road.len() > 200);
    for p in &road {
        assert!((p.p[2] + 1.73).abs() < 2e-3, "road point {:?}", p.p);
    }
}

#[test]
fn label_boxes_contain_their_car_meshes() {
    let s = scene();
    let mut labels = 0;
    for (k, (left, _)) in s.frames.iter().enumerate() {
        let pose = pose_of(s, k);
        for (ci, car) in s.world.cars.iter().enumerate() {
            let Some(l) = label_for(&s.world, ci, &s.cam, &pose, left, k as u32) else {
                continue;
            };
            labels += 1;
            let [hh, ww, ll] = l.dimensions;
            let (sy, cy) = l.rotation_y.sin_cos();
            let centre = Vector3::new(l.location[0], l.location[1] - hh / 2.0, l.location[2]);
            for v in &car.mesh.vertices {
                let pc = pose.inverse() * (car.pose * Point3::new(v[0], v[1], v[2]));
                let d = pc.coords - centre;
                // Box axes in camera coordinates: R_y(ry) columns.
                let bx = cy * d.x - sy * d.z;
                let bz = sy * d.x + cy * d.z;
                let tol = 1e-6;
                assert!(bx.abs() <= ll / 2.0 + tol, "x {bx} > {}", ll / 2.0);
                assert!(d.y.abs() <= hh / 2.0 + tol, "y {} > {}", d.y, hh / 2.0);
                assert!(bz.abs() <= ww / 2.0 + tol, "z {bz} > {}", ww / 2.0);
            }
            assert!(l.bbox[0] <= l.bbox[2] && l.bbox[1] <= l.bbox[3]);
        }
    }
    assert!(labels >= 10, "{labels} labels");
}

fn all_files(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().display().to_string();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn output_is_kitti_layout_and_deterministic() {
    let base = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("sim-det");
    let _ = std::fs::remove_dir_all(&base);
    let cfg = SimConfig {
        frames: 3,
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
        lidar_config: LidarConfig {
            azimuth_steps: 200,
            ..Default::default()
        },
        ..SimConfig::preset("small", 9).unwrap()
    };
    let a = base.join("a");
    let b = base.join("b");
    let sa = generate(&cfg, &a, |_, _| {}).unwrap();
    generate(&cfg, &b, |_, _| {}).unwrap();
    let fa = all_files(&a);
    let fb = all_files(&b);
    assert_eq!(fa.len(), fb.len());
    for ((na, da), (nb, db)) in fa.iter().zip(&fb) {
        assert_eq!(na, nb);
        assert!(da == db, "{na} differs between two runs with the same seed");
    }
    // The KITTI readers accept the output.
    let seq = nfslam_kitti::OdometrySequence::open(&a).unwrap();
    assert_eq!(seq.len, 3);
    assert_eq!(seq.camera, cfg.camera);
    let poses = nfslam_kitti::read_poses(&a.join("poses.txt")).unwrap();
    assert!(poses[0].translation.vector.norm() < 1e-12);
    let labels = nfslam_kitti::read_tracking_labels(&a.join("labels.txt")).unwrap();
    assert_eq!(labels.len(), sa.labels);
    let mots = nfslam_kitti::read_mots_png(&a.join("instance_0/000001.png")).unwrap();
    let ids: std::collections::BTreeSet<u16> =
        mots.data.iter().filter(|&&v| v != 0).copied().collect();
    let expected: std::collections::BTreeSet<u16> =
        sa.objects[1].iter().map(|o| 1000 + o.id).collect();
    assert_eq!(ids, expected);
    let velo = nfslam_kitti::read_velodyne(&a.join("velodyne/000002.bin")).unwrap();
    assert_eq!(velo.len(), sa.lidar_points[2]);
    // A different seed gives a different world.
    let c = base.join("c");
    generate(
        &SimConfig {
            seed: 10,
            ..cfg.clone()
        },
        &c,
        |_, _| {},
    )
    .unwrap();
    assert_ne!(
        std::fs::read(a.join("image_0/000000.png")).unwrap(),
        std::fs::read(c.join("image_0/000000.png")).unwrap()
    );
    let _ = Drive::Procedural(DriveKind::Loop);
}

#[test]
fn orb_corners_appear_on_cars_facades_and_road() {
    use nfslam_sim::render::{CLASS_BUILDING, CLASS_CAR, CLASS_GROUND};
    let traj = procedural(5, 12, DriveKind::Street);
    let s = scene();
    let cam = StereoCamera::kitti_00();
    let cfg = RenderConfig {
        noise: 1.5,
        seed: 5,
        far: 120.0,
    };
    let img = nfslam_sim::render::render_camera(&s.world, &cam, &traj.poses[6], &cfg, 0);
    let orb =
        nfslam_vision::orb::OrbExtractor::new(nfslam_vision::orb::OrbConfig::kitti()).unwrap();
    let f = orb.extract(&img.image);
    let mut count = [0usize; 5];
    for k in &f.keypoints {
        let i = k.y.round() as usize * cam.width as usize + k.x.round() as usize;
        count[img.class[i] as usize] += 1;
    }
    let n = f.keypoints.len();
    println!("ORB keypoints per class (sky, ground, building, furniture, car): {count:?} of {n}");
    assert!(n > 1000, "{n} ORB keypoints");
    for (c, name) in [
        (CLASS_CAR, "cars"),
        (CLASS_BUILDING, "façades"),
        (CLASS_GROUND, "road"),
    ] {
        assert!(
            count[c as usize] > n / 20,
            "only {} of {n} keypoints on {name}: {count:?}",
            count[c as usize]
        );
    }
}
