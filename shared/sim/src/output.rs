//! Generation of a whole sequence in KITTI odometry layout with full ground truth.
//!
//! Layout of `DIR`:
//! - `image_0/`, `image_1/NNNNNN.png`: 8-bit grey left / right images.
//! - `calib.txt` (P0..P3, Tr velodyne -> cam0), `times.txt`, `poses.txt` (GT `T_world_left`).
//! - `instance_0/NNNNNN.png`: KITTI-MOTS instance maps of the left image (16-bit,
//!   `1000 * class + id`, class 1 = car).
//! - `boxes_2d.txt`: `frame id x1 y1 x2 y2 pixels`: tight boxes of the visible mask pixels.
//! - `labels.txt`: KITTI tracking labels of the left camera (cars with a visible mask).
//! - `objects/cars.json` (id, shape parameters, `T_world_object`, half extents; for a real CAD
//!   car (`--car-meshes`) `source: "mesh:<name>"` instead of parameters) and
//!   `objects/car_III.ply`: GT meshes in the object frame.
//! - `velodyne/NNNNNN.bin`: 64-beam lidar scans, float32 x, y, z, intensity in the velodyne frame.
//! - `summary.json`: counts and values the independent checker compares with.

use std::path::{Path, PathBuf};

use nalgebra::Point3;
use nfslam_geometry::{Se3, StereoCamera};
use nfslam_kitti::{Calib, KittiError, TrackingLabel};
use serde::Serialize;

use crate::lidar::{LidarConfig, scan, velodyne_to_camera};
use crate::render::{CameraImage, RenderConfig, render_stereo};
use crate::trajectory::{DriveKind, Trajectory, from_poses, procedural};
use crate::world::{CadCars, CadModel, CarModel, World, WorldConfig, build_with_cad};

/// Errors of the sequence generator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A KITTI file could not be read or written.
    #[error(transparent)]
    Kitti(#[from] KittiError),
    /// Another file could not be written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A mesh could not be written.
    #[error("{}: {msg}", path.display())]
    Mesh {
        /// The file.
        path: PathBuf,
        /// The cause.
        msg: String,
    },
    /// The configuration is unusable.
    #[error("bad configuration: {0}")]
    Config(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SimError + '_ {
    move |source| SimError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Where the camera drives.
#[derive(Clone, Debug)]
pub enum Drive {
    /// A seeded procedural drive.
    Procedural(DriveKind),
    /// Camera poses (`T_world_camera`, e.g. from a KITTI poses file).
    Poses(Vec<Se3>),
}

/// Everything that defines a generated sequence.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// Seed of the world, trajectory and noise.
    pub seed: u64,
    /// Number of frames.
    pub frames: usize,
    /// Camera (KITTI 00-02 by default).
    pub camera: StereoCamera,
    /// Trajectory source.
    pub drive: Drive,
    /// Sensor noise sigma in grey levels.
    pub noise: f64,
    /// Car mesh resolution.
    pub car_resolution: usize,
    /// Whether to write velodyne scans.
    pub lidar: bool,
    /// Lidar settings.
    pub lidar_config: LidarConfig,
    /// Real CAD cars placed among the procedural ones (none by default).
    pub car_meshes: Option<CarMeshes>,
}

/// Real CAD cars for the world (`nfslam sim --car-meshes DIR`).
#[derive(Clone, Debug)]
pub struct CarMeshes {
    /// Directory of `.ply` / `.obj` car meshes in any axes and units; each is oriented and
    /// scaled by `nfslam_mesh::prep::load_oriented_car` (with the directory's overrides).
    pub dir: PathBuf,
    /// Fraction of the main road's parking slots given a CAD car.
    pub share: f64,
}

/// What happened to the CAD meshes of a run (in `summary.json` when `--car-meshes` is given).
#[derive(Clone, Debug, Serialize)]
pub struct CarMeshReport {
    /// Models that could be used.
    pub usable: Vec<String>,
    /// Files that could not be used, with the reason.
    pub skipped: Vec<(String, String)>,
    /// CAD cars placed in the world.
    pub placed: usize,
}

impl SimConfig {
    /// A preset: `small` (40 frames), `kitti-like` (300 frames), `loop` (400 frames, closed
    /// loop), `highway` (300 frames on a motorway at 25-30 m/s, mostly far structure).
    pub fn preset(name: &str, seed: u64) -> Result<SimConfig, SimError> {
        let base = SimConfig {
            seed,
            frames: 40,
            camera: StereoCamera::kitti_00(),
            drive: Drive::Procedural(DriveKind::Street),
            noise: 1.5,
            car_resolution: 56,
            lidar: true,
            lidar_config: LidarConfig::default(),
            car_meshes: None,
        };
        match name {
            "small" => Ok(base),
            "kitti-like" => Ok(SimConfig {
                frames: 300,
                car_resolution: 64,
                ..base
            }),
            "loop" => Ok(SimConfig {
                frames: 400,
                drive: Drive::Procedural(DriveKind::Loop),
                ..base
            }),
            "highway" => Ok(SimConfig {
                frames: 300,
                drive: Drive::Procedural(DriveKind::Highway),
                ..base
            }),
            other => Err(SimError::Config(format!(
                "unknown preset {other:?} (small, kitti-like, loop, highway)"
            ))),
        }
    }

    /// The world built along the trajectory: the motorway for highway drives, else the street.
    pub fn world_layout(&self) -> crate::world::Layout {
        match self.drive {
            Drive::Procedural(DriveKind::Highway) => crate::world::Layout::Highway,
            _ => crate::world::Layout::Street,
        }
    }

    /// The trajectory of this configuration.
    pub fn trajectory(&self) -> Result<Trajectory, SimError> {
        match &self.drive {
            Drive::Procedural(kind) => Ok(procedural(self.seed, self.frames, *kind)),
            Drive::Poses(p) => {
                if p.len() < 2 {
                    return Err(SimError::Config("need at least two poses".into()));
                }
                let n = self.frames.min(p.len());
                Ok(from_poses(p[..n].to_vec()))
            }
        }
    }
}

/// Ground truth of one car in one left frame.
#[derive(Clone, Debug, Serialize)]
pub struct FrameObject {
    /// Instance id.
    pub id: u16,
    /// Visible mask pixels.
    pub pixels: usize,
    /// Tight box of the mask pixels (x1, y1, x2, y2), inclusive pixel indices.
    pub mask_box: [u32; 4],
}

/// What the checker compares with (written as `summary.json`).
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// Frames written.
    pub frames: usize,
    /// Image size.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// fx, fy, cx, cy, baseline.
    pub camera: [f64; 5],
    /// Number of cars in the world.
    pub cars: usize,
    /// Labels written in total.
    pub labels: usize,
    /// Lidar points per frame.
    pub lidar_points: Vec<usize>,
    /// Visible cars per frame.
    pub objects: Vec<Vec<FrameObject>>,
    /// Mean grey value of each left image.
    pub mean_left: Vec<f64>,
    /// Position of the last camera.
    pub last_position: [f64; 3],
    /// The CAD cars (only with `--car-meshes`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub car_meshes: Option<CarMeshReport>,
}

/// Loads and orients the CAD models of `m.dir`; unusable files are reported, not fatal, unless
/// none is usable.
pub fn load_car_meshes(m: &CarMeshes) -> Result<(CadCars, CarMeshReport), SimError> {
    use nfslam_mesh::prep::{load_oriented_car, mesh_files, overrides_for_dir};
    if !(0.0..=1.0).contains(&m.share) {
        return Err(SimError::Config(format!(
            "car mesh share must be in [0, 1], got {}",
            m.share
        )));
    }
    let files = mesh_files(&m.dir).map_err(SimError::Config)?;
    let overrides = overrides_for_dir(&m.dir).map_err(SimError::Config)?;
    let mut models = Vec::new();
    let mut report = CarMeshReport {
        usable: Vec::new(),
        skipped: Vec::new(),
        placed: 0,
    };
    for f in &files {
        let name = f
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default();
        match load_oriented_car(f, &overrides) {
            Ok(car) => {
                report.usable.push(car.name.clone());
                models.push(CadModel {
                    name: car.name,
                    mesh: std::sync::Arc::new(car.mesh),
                });
            }
            Err(why) => report.skipped.push((name, why)),
        }
    }
    if models.is_empty() {
        return Err(SimError::Config(format!(
            "{}: no usable car mesh ({} files{})",
            m.dir.display(),
            files.len(),
            report
                .skipped
                .first()
                .map(|(_, w)| format!("; first: {w}"))
                .unwrap_or_default()
        )));
    }
    Ok((
        CadCars {
            models,
            share: m.share,
        },
        report,
    ))
}

fn wrap_angle(a: f64) -> f64 {
    let mut a = a;
    while a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    }
    while a < -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// The KITTI label of a car seen from the left camera, or `None` if none of it is visible.
pub fn label_for(
    world: &World,
    car_index: usize,
    cam: &StereoCamera,
    t_world_cam: &Se3,
    left: &CameraImage,
    frame: u32,
) -> Option<TrackingLabel> {
    let car = &world.cars[car_index];
    let visible_pixels = left.instance.iter().filter(|&&i| i == car.id).count();
    if visible_pixels == 0 {
        return None;
    }
    let t_cam_obj = t_world_cam.inverse() * car.pose;
    let (w, h) = (cam.width as f64, cam.height as f64);
    let mut bb = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    let (mut n_front, mut n_in, mut n_vis) = (0usize, 0usize, 0usize);
    for v in &car.mesh.vertices {
        let p = t_cam_obj * Point3::new(v[0], v[1], v[2]);
        if p.z <= 0.1 {
            continue;
        }
        n_front += 1;
        let u = cam.fx * p.x / p.z + cam.cx;
        let vv = cam.fy * p.y / p.z + cam.cy;
        bb = [bb[0].min(u), bb[1].min(vv), bb[2].max(u), bb[3].max(vv)];
        if cam.contains(u, vv) {
            n_in += 1;
            let i = vv.round() as usize * cam.width as usize + u.round() as usize;
            if i < left.instance.len()
                && (left.instance[i] == car.id || left.depth[i] as f64 >= p.z - 0.05)
            {
                n_vis += 1;
            }
        }
    }
    if n_front == 0 {
        return None;
    }
    let truncated = 1.0 - n_in as f64 / car.mesh.vertices.len() as f64;
    let vis = n_vis as f64 / n_in.max(1) as f64;
    let occluded = if vis > 0.8 {
        0
    } else if vis > 0.4 {
        1
    } else {
        2
    };
    let he = car.half_extents();
    let r = t_cam_obj.rotation.to_rotation_matrix();
    let m = r.matrix();
    let rotation_y = m[(0, 2)].atan2(m[(0, 0)]);
    let bottom = t_cam_obj * Point3::new(0.0, he[1], 0.0);
    let alpha = wrap_angle(rotation_y - bottom.x.atan2(bottom.z));
    Some(TrackingLabel {
        frame,
        track_id: car.id as i32,
        kind: car.kitti_type().to_string(),
        truncated: (truncated * 100.0).round() / 100.0,
        occluded,
        alpha,
        bbox: [
            bb[0].clamp(0.0, w - 1.0),
            bb[1].clamp(0.0, h - 1.0),
            bb[2].clamp(0.0, w - 1.0),
            bb[3].clamp(0.0, h - 1.0),
        ],
        dimensions: [2.0 * he[1], 2.0 * he[2], 2.0 * he[0]],
        location: [bottom.x, bottom.y, bottom.z],
        rotation_y,
        score: None,
    })
}

/// Visible cars of a left image with their mask boxes, by increasing id.
pub fn frame_objects(img: &CameraImage) -> Vec<FrameObject> {
    let w = img.image.width as usize;
    let mut map: std::collections::BTreeMap<u16, FrameObject> = Default::default();
    for (i, &id) in img.instance.iter().enumerate() {
        if id == 0 {
            continue;
        }
        let (x, y) = ((i % w) as u32, (i / w) as u32);
        let e = map.entry(id).or_insert(FrameObject {
            id,
            pixels: 0,
            mask_box: [x, y, x, y],
        });
        e.pixels += 1;
        let b = &mut e.mask_box;
        *b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
    }
    map.into_values().collect()
}

fn mkdir(p: &Path) -> Result<(), SimError> {
    std::fs::create_dir_all(p).map_err(io_err(p))
}

fn write(p: &Path, bytes: &[u8]) -> Result<(), SimError> {
    std::fs::write(p, bytes).map_err(io_err(p))
}

/// Generates the sequence into `out`; `progress(done, total)` is called after each frame.
pub fn generate(
    cfg: &SimConfig,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<Summary, SimError> {
    if cfg.frames == 0 {
        return Err(SimError::Config("frames must be positive".into()));
    }
    let traj = cfg.trajectory()?;
    let frames = traj.poses.len();
    let (cad, mut cad_report) = match &cfg.car_meshes {
        Some(m) => {
            let (c, r) = load_car_meshes(m)?;
            (c, Some(r))
        }
        None => (CadCars::default(), None),
    };
    let world = build_with_cad(
        &traj.path,
        &WorldConfig {
            seed: cfg.seed,
            car_resolution: cfg.car_resolution,
            layout: cfg.world_layout(),
            ..Default::default()
        },
        &cad,
    );
    if let Some(r) = &mut cad_report {
        r.placed = world
            .cars
            .iter()
            .filter(|c| matches!(c.model, CarModel::Cad(_)))
            .count();
    }
    for d in ["image_0", "image_1", "instance_0", "objects", "velodyne"] {
        mkdir(&out.join(d))?;
    }
    let tr = velodyne_to_camera();
    let calib = Calib::from_camera(&cfg.camera, Some(nfslam_kitti::se3_to_row_major(&tr)));
    calib.write(&out.join("calib.txt"))?;
    let times: Vec<f64> = (0..frames).map(|i| i as f64 / 10.0).collect();
    nfslam_kitti::write_times(&out.join("times.txt"), &times)?;
    nfslam_kitti::write_poses(&out.join("poses.txt"), &traj.poses)?;
    // Objects.
    let infos = world.car_infos();
    let json = serde_json::to_string_pretty(&infos).expect("car infos serialise");
    write(&out.join("objects/cars.json"), json.as_bytes())?;
    for car in &world.cars {
        let p = out.join(format!("objects/car_{:03}.ply", car.id));
        car.mesh.write_ply(&p).map_err(|e| SimError::Mesh {
            path: p.clone(),
            msg: e.to_string(),
        })?;
    }
    let rcfg = RenderConfig {
        noise: cfg.noise,
        seed: cfg.seed,
        ..Default::default()
    };
    let mut labels = Vec::new();
    let mut boxes = String::new();
    let mut summary = Summary {
        frames,
        width: cfg.camera.width,
        height: cfg.camera.height,
        camera: [
            cfg.camera.fx,
            cfg.camera.fy,
            cfg.camera.cx,
            cfg.camera.cy,
            cfg.camera.baseline,
        ],
        cars: world.cars.len(),
        labels: 0,
        lidar_points: Vec::new(),
        objects: Vec::new(),
        mean_left: Vec::new(),
        last_position: {
            let t = traj.poses[frames - 1].translation.vector;
            [t.x, t.y, t.z]
        },
        car_meshes: cad_report,
    };
    for (f, pose) in traj.poses.iter().enumerate() {
        let (l, r) = render_stereo(&world, &cfg.camera, pose, &rcfg, f as u64);
        nfslam_kitti::write_grey_png(&out.join(format!("image_0/{f:06}.png")), &l.image)?;
        nfslam_kitti::write_grey_png(&out.join(format!("image_1/{f:06}.png")), &r.image)?;
        nfslam_kitti::write_mots_png(&out.join(format!("instance_0/{f:06}.png")), &l.mots())?;
        let objs = frame_objects(&l);
        for o in &objs {
            let b = o.mask_box;
            boxes.push_str(&format!(
                "{f} {} {} {} {} {} {}\n",
                o.id, b[0], b[1], b[2], b[3], o.pixels
            ));
            if let Some(lab) =
                label_for(&world, (o.id - 1) as usize, &cfg.camera, pose, &l, f as u32)
            {
                labels.push(lab);
            }
        }
        summary
            .mean_left
            .push(l.image.data.iter().map(|&v| v as f64).sum::<f64>() / l.image.data.len() as f64);
        summary.objects.push(objs);
        if cfg.lidar {
            let t_world_velo = pose * tr;
            let pts = scan(&world, &t_world_velo, &cfg.lidar_config);
            let raw: Vec<[f32; 4]> = pts
                .iter()
                .map(|p| [p.p[0] as f32, p.p[1] as f32, p.p[2] as f32, p.intensity])
                .collect();
            nfslam_kitti::write_velodyne(&out.join(format!("velodyne/{f:06}.bin")), &raw)?;
            summary.lidar_points.push(raw.len());
        }
        progress(f + 1, frames);
    }
    write(&out.join("boxes_2d.txt"), boxes.as_bytes())?;
    nfslam_kitti::write_tracking_labels(&out.join("labels.txt"), &labels)?;
    summary.labels = labels.len();
    let json = serde_json::to_string_pretty(&summary).expect("summary serialises");
    write(&out.join("summary.json"), json.as_bytes())?;
    Ok(summary)
}

/// Options of the shape dataset export.
#[derive(Clone, Copy, Debug)]
pub struct ShapesConfig {
    /// Split to export.
    pub split: crate::vehicle::Split,
    /// Number of shapes.
    pub count: usize,
    /// Marching-cubes resolution of the meshes.
    pub resolution: usize,
    /// DeepSDF training samples per shape (0 = none).
    pub samples: usize,
    /// Seed of the sampling.
    pub seed: u64,
}

/// Exports the shape dataset: `NNNN.json` (params + normalization), `NNNN.ply` (object frame
/// mesh) and `NNNN.sdf.bin` (little-endian float32 qx, qy, qz, sdf in the normalized frame).
pub fn export_shapes(
    cfg: &ShapesConfig,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<(), SimError> {
    mkdir(out)?;
    #[derive(Serialize)]
    struct Entry<'a> {
        seed: u64,
        params: &'a crate::vehicle::VehicleParams,
        normalization: crate::vehicle::Normalization,
        half_extents: [f64; 3],
    }
    let seeds = crate::vehicle::split_seeds(cfg.split, cfg.count);
    for (i, seed) in seeds.iter().enumerate() {
        let v = crate::vehicle::Vehicle::new(crate::vehicle::VehicleParams::sample(*seed));
        let e = Entry {
            seed: *seed,
            params: v.params(),
            normalization: v.normalization(),
            half_extents: v.half_extents(),
        };
        let json = serde_json::to_string_pretty(&e).expect("entry serialises");
        write(&out.join(format!("{i:04}.json")), json.as_bytes())?;
        let p = out.join(format!("{i:04}.ply"));
        v.mesh(cfg.resolution)
            .write_ply(&p)
            .map_err(|e| SimError::Mesh {
                path: p.clone(),
                msg: e.to_string(),
            })?;
        if cfg.samples > 0 {
            let s = v.training_samples(cfg.samples, cfg.seed ^ seed);
            let bytes: Vec<u8> = s
                .iter()
                .flat_map(|(q, d)| {
                    [q[0] as f32, q[1] as f32, q[2] as f32, *d as f32]
                        .into_iter()
                        .flat_map(|x| x.to_le_bytes())
                })
                .collect();
            write(&out.join(format!("{i:04}.sdf.bin")), &bytes)?;
        }
        progress(i + 1, cfg.count);
    }
    Ok(())
}
