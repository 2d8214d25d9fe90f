//! A 64-beam spinning lidar (HDL-64E-like: elevations +2 to -24.8 degrees) simulated by
//! rasterising four 90-degree faces around the sensor and intersecting each beam exactly with
//! the triangle seen in its direction, so every point lies on a world triangle.

use nalgebra::{Point3, Vector3};
use nfslam_geometry::Se3;

use crate::raster::{MeshObject, NO_OBJECT, View, rasterise};
use crate::world::{SurfaceKind, World};

/// `Tr` (velodyne -> camera 0) used by the simulator: velodyne x forward, y left, z up,
/// mounted 8 cm above and 27 cm behind the left camera (as in KITTI).
pub fn velodyne_to_camera() -> Se3 {
    let r = nalgebra::Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(
        &nalgebra::Rotation3::from_matrix_unchecked(r),
    );
    Se3::from_parts(nalgebra::Translation3::new(0.0, -0.08, -0.27), q)
}

/// Lidar settings.
#[derive(Clone, Copy, Debug)]
pub struct LidarConfig {
    /// Number of beams.
    pub beams: usize,
    /// Azimuth steps per revolution.
    pub azimuth_steps: usize,
    /// Maximum range (metres).
    pub max_range: f64,
    /// Minimum range (metres).
    pub min_range: f64,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            beams: 64,
            azimuth_steps: 1000,
            max_range: 80.0,
            min_range: 2.0,
        }
    }
}

/// One lidar return.
#[derive(Clone, Copy, Debug)]
pub struct LidarPoint {
    /// Point in the velodyne frame (metres).
    pub p: [f64; 3],
    /// Reflectance in [0, 1].
    pub intensity: f32,
    /// Car instance id (0 = not a car).
    pub instance: u16,
}

fn ray_triangle(
    o: Vector3<f64>,
    d: Vector3<f64>,
    a: [f64; 3],
    b: [f64; 3],
    c: [f64; 3],
) -> Option<(f64, f64, f64)> {
    let a = Vector3::new(a[0], a[1], a[2]);
    let e1 = Vector3::new(b[0], b[1], b[2]) - a;
    let e2 = Vector3::new(c[0], c[1], c[2]) - a;
    let p = d.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-14 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - a;
    let u = s.dot(&p) * inv;
    let q = s.cross(&e1);
    let v = d.dot(&q) * inv;
    let t = e2.dot(&q) * inv;
    let tol = 1e-7;
    (u >= -tol && v >= -tol && u + v <= 1.0 + tol && t > 0.0).then_some((t, u, v))
}

fn intensity(world: &World, kind: &SurfaceKind, obj: &MeshObject, p_obj: [f64; 3]) -> f32 {
    match kind {
        SurfaceKind::Road | SurfaceKind::Motorway => 0.2,
        SurfaceKind::Pavement | SurfaceKind::Kerb => 0.3,
        SurfaceKind::Grass | SurfaceKind::Crown => 0.4,
        SurfaceKind::Facade(s) => 0.2 + 0.4 * s.albedo,
        SurfaceKind::Wall { albedo } => 0.2 + 0.4 * albedo,
        SurfaceKind::Pole | SurfaceKind::Trunk => 0.3,
        SurfaceKind::Sign => 0.9,
        SurfaceKind::Car(i) => {
            let _ = obj;
            let car = &world.cars[*i];
            let (material, albedo) = match &car.model {
                crate::world::CarModel::Procedural(v) => (v.material(p_obj), v.params().albedo),
                crate::world::CarModel::Cad(c) => {
                    // The height rule alone (no normal here): horizontal-normal test skipped.
                    (
                        crate::shade::cad_material(c.half_extents, p_obj, [0.0; 3]),
                        c.albedo,
                    )
                }
            };
            match material {
                crate::vehicle::Material::Window => 0.05,
                crate::vehicle::Material::Tyre => 0.1,
                crate::vehicle::Material::HeadLight | crate::vehicle::Material::TailLight => 0.8,
                _ => (0.2 + 0.5 * albedo) as f32,
            }
        }
    }
}

/// Scans the world from a velodyne at `t_world_velo`.
pub fn scan(world: &World, t_world_velo: &Se3, cfg: &LidarConfig) -> Vec<LidarPoint> {
    let size = 512usize;
    let f = size as f64 / 2.0;
    let top = (2.5f64.to_radians().tan() * 1.42 * f).ceil();
    let bottom = (25.0f64.to_radians().tan() * 1.42 * f).ceil();
    let height = (top + bottom) as usize + 2;
    // Face k looks along velodyne direction at azimuth k * 90 degrees.
    let faces: Vec<(Se3, crate::raster::GBuffer, View)> = (0..4)
        .map(|k| {
            let az = k as f64 * std::f64::consts::FRAC_PI_2;
            let fwd = Vector3::new(az.cos(), az.sin(), 0.0);
            let right = Vector3::new(az.sin(), -az.cos(), 0.0);
            let down = Vector3::new(0.0, 0.0, -1.0);
            let r = nalgebra::Matrix3::from_columns(&[right, down, fwd]);
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(
                &nalgebra::Rotation3::from_matrix_unchecked(r),
            );
            let t_world_face =
                t_world_velo * Se3::from_parts(nalgebra::Translation3::identity(), q);
            let cam = nfslam_geometry::StereoCamera {
                width: size as u32,
                height: height as u32,
                fx: f,
                fy: f,
                cx: f - 0.5,
                cy: top,
                baseline: 1.0,
            };
            let view = crate::render::view_of(&cam, &t_world_face, cfg.max_range + 10.0);
            let g = rasterise(&world.objects, &view);
            (t_world_face, g, view)
        })
        .collect();
    let origin = t_world_velo.translation.vector;
    let mut out = Vec::new();
    let elev_hi = 2.0f64.to_radians();
    let elev_lo = (-24.8f64).to_radians();
    for b in 0..cfg.beams {
        let el = elev_hi + (elev_lo - elev_hi) * b as f64 / (cfg.beams - 1) as f64;
        for a in 0..cfg.azimuth_steps {
            let az = a as f64 / cfg.azimuth_steps as f64 * std::f64::consts::TAU;
            let dv = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let k = (((az + std::f64::consts::FRAC_PI_4) / std::f64::consts::FRAC_PI_2).floor()
                as usize)
                % 4;
            let (t_wf, g, view) = &faces[k];
            let dw = t_world_velo.rotation * dv;
            let dc = t_wf.rotation.inverse() * dw;
            if dc.z <= 1e-6 {
                continue;
            }
            let u = view.fx * dc.x / dc.z + view.cx;
            let v = view.fy * dc.y / dc.z + view.cy;
            let (ui, vi) = (u.round() as i64, v.round() as i64);
            let mut best: Option<(f64, u32, u32)> = None;
            for dy in -1..=1i64 {
                for dx in -1..=1i64 {
                    let (x, y) = (ui + dx, vi + dy);
                    if x < 0 || y < 0 || x >= view.width as i64 || y >= view.height as i64 {
                        continue;
                    }
                    let i = y as usize * view.width + x as usize;
                    let o = g.object[i];
                    if o == NO_OBJECT {
                        continue;
                    }
                    let obj = &world.objects[o as usize];
                    let t = obj.tris[g.tri[i] as usize];
                    if let Some((dist, _, _)) = ray_triangle(
                        origin,
                        dw,
                        obj.positions[t[0] as usize],
                        obj.positions[t[1] as usize],
                        obj.positions[t[2] as usize],
                    ) && best.is_none_or(|bb| dist < bb.0)
                    {
                        best = Some((dist, o, g.tri[i]));
                    }
                }
            }
            let Some((dist, o, ti)) = best else { continue };
            if dist < cfg.min_range || dist > cfg.max_range {
                continue;
            }
            let obj = &world.objects[o as usize];
            let kind = &world.surfaces[obj.surface as usize];
            let pw = origin + dw * dist;
            let (inst, p_obj) = match kind {
                SurfaceKind::Car(ci) => {
                    let q = world.cars[*ci].pose.inverse() * Point3::from(pw);
                    (world.cars[*ci].id, [q.x, q.y, q.z])
                }
                _ => (0, [0.0; 3]),
            };
            let _ = ti;
            let pv = t_world_velo.inverse() * Point3::from(pw);
            out.push(LidarPoint {
                p: [pv.x, pv.y, pv.z],
                intensity: intensity(world, kind, obj, p_obj),
                instance: inst,
            });
        }
    }
    out
}
