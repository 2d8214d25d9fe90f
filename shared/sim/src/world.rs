//! The street world: road with markings, kerbs, pavements, façades, poles, trees and parked
//! cars along a road centreline, as triangle meshes with world-anchored texture coordinates.

use nalgebra::{Point3, Vector3};
use nfslam_geometry::Se3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::raster::MeshObject;
use crate::trajectory::{PATH_STEP, Path};
use crate::vehicle::{Vehicle, VehicleParams};

/// Half width of the carriageway (kerb to kerb / 2), metres.
pub const ROAD_HALF: f64 = 5.6;
/// Kerb height, metres.
pub const KERB: f64 = 0.13;
/// Pavement width, metres.
pub const PAVEMENT: f64 = 3.0;

/// What a surface is made of (selects the shader).
#[derive(Clone, Debug, PartialEq)]
pub enum SurfaceKind {
    /// Asphalt with lane markings; tex = (lateral offset, arc position, 0).
    Road,
    /// Motorway asphalt with the lane markings of [`crate::highway`]; tex = (lateral offset
    /// from the median, arc position, 0).
    Motorway,
    /// Kerb stone face; tex = (arc position, height, 0).
    Kerb,
    /// Paving slabs; tex = (lateral, arc position, 0).
    Pavement,
    /// Grass / verge; tex = (lateral, arc position, 0).
    Grass,
    /// Building façade with windows; tex = (along, height, 0).
    Facade(FacadeStyle),
    /// Plain wall (building sides, garden walls); tex = (along, height, 0).
    Wall {
        /// Base brightness.
        albedo: f32,
    },
    /// Metal pole; tex = (angle * r, height, 0).
    Pole,
    /// Traffic sign plate; tex = (x, y, 0) on the plate, metres from its centre.
    Sign,
    /// Tree trunk; tex = (angle * r, height, 0).
    Trunk,
    /// Tree crown; tex = world position.
    Crown,
    /// Vehicle `index`; tex = object-frame position.
    Car(usize),
}

/// Parameters of a façade texture.
#[derive(Clone, Debug, PartialEq)]
pub struct FacadeStyle {
    /// Wall brightness in [0, 1].
    pub albedo: f32,
    /// Horizontal window spacing (m).
    pub bay: f32,
    /// Storey height (m).
    pub storey: f32,
    /// Window width and height (m).
    pub window: [f32; 2],
    /// Brick texture instead of plaster.
    pub brick: bool,
    /// Ground floor shop front instead of windows.
    pub shop: bool,
    /// Seed of per-window variation.
    pub seed: u32,
}

/// What a car of the world is made of.
#[derive(Clone, Debug)]
#[allow(clippy::large_enum_variant)] // one per car of the world: its size does not matter
pub enum CarModel {
    /// A procedural vehicle: exact SDF, materials, the family the shape model is trained on.
    Procedural(Vehicle),
    /// A real CAD mesh (`nfslam sim --car-meshes`), oriented and scaled into the object frame by
    /// `nfslam_mesh::prep`.
    Cad(CadCar),
}

/// A placed CAD car: which model, its size and paint.
#[derive(Clone, Debug)]
pub struct CadCar {
    /// Model name (file name without extension).
    pub name: String,
    /// Tight box half extents of the oriented mesh (object x, y, z), metres.
    pub half_extents: [f64; 3],
    /// Paint brightness in [0, 1].
    pub albedo: f64,
}

/// A CAD model available for placement: a mesh in the object frame (x forward, y down, z left,
/// origin at the tight box centre, metres), as `nfslam_mesh::prep::load_oriented_car` gives.
#[derive(Clone, Debug)]
pub struct CadModel {
    /// Model name.
    pub name: String,
    /// The oriented mesh.
    pub mesh: std::sync::Arc<nfslam_mesh::Mesh>,
}

impl CadModel {
    /// Tight box half extents of the mesh.
    pub fn half_extents(&self) -> [f64; 3] {
        let (lo, hi) = self.mesh.bounds();
        [0, 1, 2].map(|k| 0.5 * (hi[k] - lo[k]))
    }
}

/// Real CAD cars to place among the procedural ones.
#[derive(Clone, Debug, Default)]
pub struct CadCars {
    /// The models, in the order they are cycled through.
    pub models: Vec<CadModel>,
    /// Fraction of the parking slots on the main road given a CAD car.
    pub share: f64,
}

/// A parked vehicle in the world.
#[derive(Clone, Debug)]
pub struct Car {
    /// Instance id (1-based; MOTS id = 1000 + id).
    pub id: u16,
    /// Its shape.
    pub model: CarModel,
    /// Object -> world transform (object frame: see [`crate::vehicle`]).
    pub pose: Se3,
    /// Its GT mesh in the object frame.
    pub mesh: nfslam_mesh::Mesh,
}

impl Car {
    /// The procedural vehicle, for procedural cars.
    pub fn vehicle(&self) -> Option<&Vehicle> {
        match &self.model {
            CarModel::Procedural(v) => Some(v),
            CarModel::Cad(_) => None,
        }
    }

    /// Tight box half extents (object x, y, z), metres.
    pub fn half_extents(&self) -> [f64; 3] {
        match &self.model {
            CarModel::Procedural(v) => v.half_extents(),
            CarModel::Cad(c) => c.half_extents,
        }
    }

    /// KITTI object type of its labels.
    pub fn kitti_type(&self) -> &'static str {
        match &self.model {
            CarModel::Procedural(v) => v.params().body.kitti_type(),
            CarModel::Cad(_) => "Car",
        }
    }
}

/// Metadata of one car, as written to `objects/`.
#[derive(Clone, Debug, Serialize)]
pub struct CarInfo {
    /// Instance id.
    pub id: u16,
    /// Shape parameters (procedural cars).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub params: Option<VehicleParams>,
    /// `T_world_object` as a row-major 3x4.
    pub t_world_object: [f64; 12],
    /// Tight box half extents (object x, y, z).
    pub half_extents: [f64; 3],
    /// `mesh:<name>` for a CAD car (absent for procedural cars).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
}

/// The whole static world.
pub struct World {
    /// Render geometry.
    pub objects: Vec<MeshObject>,
    /// Surface descriptions indexed by `MeshObject::surface`.
    pub surfaces: Vec<SurfaceKind>,
    /// Parked cars (index = `SurfaceKind::Car` index).
    pub cars: Vec<Car>,
}

/// World generation settings.
#[derive(Clone, Debug)]
pub struct WorldConfig {
    /// Seed of everything random.
    pub seed: u64,
    /// Marching-cubes resolution of the car meshes.
    pub car_resolution: usize,
    /// Fraction of parking slots holding a car.
    pub car_density: f64,
    /// Street or motorway.
    pub layout: Layout,
}

/// Which world is built along the path.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Layout {
    /// The town street (buildings, parked cars, side streets).
    #[default]
    Street,
    /// The motorway of [`crate::highway`] (no cars).
    Highway,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            car_resolution: 64,
            car_density: 0.7,
            layout: Layout::Street,
        }
    }
}

fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

pub(crate) struct Builder<'a> {
    pub(crate) path: &'a Path,
    objects: Vec<MeshObject>,
    surfaces: Vec<SurfaceKind>,
    /// For each path sample: whether it lies on a stretch the path already covered.
    revisit: Vec<bool>,
    /// Side-street junctions: (path sample, side +1 right / -1 left).
    junctions: Vec<(usize, f64)>,
}

impl Builder<'_> {
    pub(crate) fn surface(&mut self, k: SurfaceKind) -> u32 {
        self.surfaces.push(k);
        (self.surfaces.len() - 1) as u32
    }

    pub(crate) fn push(&mut self, mut o: MeshObject) {
        if !o.tris.is_empty() {
            o.finish();
            self.objects.push(o);
        }
    }

    /// Whether a ground point would sit on another stretch of road: within `clear` metres of a
    /// path sample more than 40 m away along the path, unless that stretch is the same road
    /// driven again in the same place (parallel and earlier), which keeps its own objects.
    fn blocked(&self, p: [f64; 3], i_here: usize, clear: f64) -> bool {
        let far = (40.0 / PATH_STEP) as usize;
        let th = self.path.tangents[i_here];
        for (j, q) in self.path.points.iter().enumerate().step_by(2) {
            if j + far > i_here && j < i_here + far {
                continue;
            }
            let d = (p[0] - q[0]).hypot(p[2] - q[2]);
            if d < clear {
                let tj = self.path.tangents[j];
                let parallel = (th[0] * tj[0] + th[1] * tj[1]).abs() > 0.85;
                if parallel && j > i_here {
                    continue; // the later pass is the one that yields
                }
                return true;
            }
        }
        false
    }
}

/// Builds the world along a road centreline.
pub fn build(path: &Path, cfg: &WorldConfig) -> World {
    build_with_cad(path, cfg, &CadCars::default())
}

/// Picks CAD cars for parking slots from its own random stream, so the procedural world (and
/// its random draws) is the same with and without CAD cars.
struct CadPicker<'a> {
    cad: &'a CadCars,
    rng: ChaCha8Rng,
    /// Models in a seeded order, cycled through.
    order: Vec<usize>,
    next: usize,
}

impl CadPicker<'_> {
    /// A CAD car for a slot of a procedural car of length `slot_len`, or `None` (the slot keeps
    /// its procedural car): drawn with probability `share`, the next model in the cycle that is
    /// at most 0.5 m longer than the slot (parked cars stand at least 0.6 m apart).
    fn pick(&mut self, slot_len: f64) -> Option<CadCar> {
        if self.order.is_empty() || self.rng.random::<f64>() >= self.cad.share {
            return None;
        }
        let albedo = self.rng.random_range(0.15..0.85);
        for k in 0..self.order.len() {
            let m = &self.cad.models[self.order[(self.next + k) % self.order.len()]];
            let he = m.half_extents();
            if 2.0 * he[0] <= slot_len + 0.5 {
                self.next = (self.next + k + 1) % self.order.len();
                return Some(CadCar {
                    name: m.name.clone(),
                    half_extents: he,
                    albedo,
                });
            }
        }
        None
    }
}

/// Outward vertex normals of a CAD mesh: area-weighted face normals, each turned to point away
/// from the box centre (CAD triangles come in either winding).
fn outward_normals(mesh: &nfslam_mesh::Mesh) -> Vec<[f64; 3]> {
    let mut n = vec![Vector3::zeros(); mesh.vertices.len()];
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.triangle(t);
        let fnrm = (v3(b) - v3(a)).cross(&(v3(c) - v3(a)));
        let centroid = (v3(a) + v3(b) + v3(c)) / 3.0;
        let f = if fnrm.dot(&centroid) < 0.0 {
            -fnrm
        } else {
            fnrm
        };
        for &i in &mesh.triangles[t] {
            n[i as usize] += f;
        }
    }
    n.iter()
        .zip(&mesh.vertices)
        .map(|(v, p)| {
            let l = v.norm();
            if l > 1e-12 {
                [v.x / l, v.y / l, v.z / l]
            } else {
                let q = v3(*p).normalize();
                [q.x, q.y, q.z]
            }
        })
        .collect()
}

/// Builds the world along a road centreline, with a share of the main road's parked cars
/// replaced by real CAD cars (`cad`; none: the same world as [`build`]).
pub fn build_with_cad(path: &Path, cfg: &WorldConfig, cad: &CadCars) -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x3011_d000);
    let mut picker = {
        let mut prng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xcad0_ca75);
        let mut order: Vec<usize> = (0..cad.models.len()).collect();
        for i in (1..order.len()).rev() {
            let j = prng.random_range(0..=i);
            order.swap(i, j);
        }
        CadPicker {
            cad,
            rng: prng,
            order,
            next: 0,
        }
    };
    let n = path.points.len();
    let mut b = Builder {
        path,
        objects: Vec::new(),
        surfaces: Vec::new(),
        revisit: vec![false; n],
        junctions: Vec::new(),
    };
    let mut cars_spec_junction: Vec<(CarModel, Se3)> = Vec::new();
    // Stretches driven a second time in the same place reuse the first pass's road.
    let far = (40.0 / PATH_STEP) as usize;
    for i in 0..n {
        let p = path.points[i];
        b.revisit[i] = (0..i.saturating_sub(far)).step_by(1).any(|j| {
            let q = path.points[j];
            let tj = path.tangents[j];
            let ti = path.tangents[i];
            (p[0] - q[0]).hypot(p[2] - q[2]) < 2.5 && (ti[0] * tj[0] + ti[1] * tj[1]).abs() > 0.85
        });
    }
    if cfg.layout == Layout::Highway {
        crate::highway::build(&mut b, &mut rng);
        return World {
            objects: b.objects,
            surfaces: b.surfaces,
            cars: Vec::new(),
        };
    }
    road(&mut b);
    // Side streets every 70-160 m, alternating sides at random.
    let mut sj = rng.random_range(30.0..90.0f64);
    while sj < path.length() - 30.0 {
        let k = (sj / PATH_STEP) as usize;
        let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
        if !b.revisit[k] {
            b.junctions.push((k, side));
        }
        sj += rng.random_range(70.0..160.0);
    }
    side_streets(&mut b, &mut rng, &mut cars_spec_junction);
    let mut cars_spec = std::mem::take(&mut cars_spec_junction);
    for side in [1.0, -1.0] {
        buildings(&mut b, &mut rng, side);
        street_furniture(&mut b, &mut rng, side);
        parked_cars(&b, &mut rng, side, cfg, &mut picker, &mut cars_spec);
    }
    // Car meshes (the expensive part) on two threads; results in a fixed order.
    let mesh_of = |m: &CarModel, res: usize| match m {
        CarModel::Procedural(v) => v.mesh(res),
        CarModel::Cad(c) => cad
            .models
            .iter()
            .find(|k| k.name == c.name)
            .map(|k| (*k.mesh).clone())
            .unwrap_or_default(),
    };
    let meshes: Vec<nfslam_mesh::Mesh> = {
        let specs = &cars_spec;
        let res = cfg.car_resolution;
        let half = specs.len().div_ceil(2);
        std::thread::scope(|sc| {
            let a = sc.spawn(move || {
                specs[..half]
                    .iter()
                    .map(|(m, _): &(CarModel, Se3)| mesh_of(m, res))
                    .collect::<Vec<_>>()
            });
            let rest: Vec<_> = specs[half..].iter().map(|(m, _)| mesh_of(m, res)).collect();
            let mut out = a.join().expect("mesh thread");
            out.extend(rest);
            out
        })
    };
    let mut cars = Vec::new();
    for (i, ((model, pose), mesh)) in cars_spec.into_iter().zip(meshes).enumerate() {
        let surf = b.surface(SurfaceKind::Car(i));
        let mut o = MeshObject::new(surf);
        // CAD meshes are open and wound either way: outward normals, no back-face culling.
        let is_cad = matches!(model, CarModel::Cad(_));
        let cad_normals = if is_cad {
            outward_normals(&mesh)
        } else {
            Vec::new()
        };
        for (k, v) in mesh.vertices.iter().enumerate() {
            let pw = pose * Point3::new(v[0], v[1], v[2]);
            let nrm = if is_cad {
                cad_normals[k]
            } else {
                mesh.normals.get(k).copied().unwrap_or([0.0, -1.0, 0.0])
            };
            let nw = pose.rotation * v3(nrm);
            o.vertex([pw.x, pw.y, pw.z], [nw.x, nw.y, nw.z], *v);
        }
        o.tris = mesh.triangles.clone();
        o.cull_back = !is_cad;
        b.push(o);
        cars.push(Car {
            id: (i + 1) as u16,
            model,
            pose,
            mesh,
        });
    }
    World {
        objects: b.objects,
        surfaces: b.surfaces,
        cars,
    }
}

/// Road, kerbs, pavements and verges as cross-section ribbons, in chunks of 10 m.
fn road(b: &mut Builder) {
    let path = b.path;
    let n = path.points.len();
    let road_s = b.surface(SurfaceKind::Road);
    let kerb_s = b.surface(SurfaceKind::Kerb);
    let pave_s = b.surface(SurfaceKind::Pavement);
    let grass_s = b.surface(SurfaceKind::Grass);
    let up = [0.0, -1.0, 0.0];
    let chunk = (10.0 / PATH_STEP) as usize;
    let mut i0 = 0;
    while i0 + 1 < n {
        let i1 = (i0 + chunk).min(n - 1);
        let mut road_o = MeshObject::new(road_s);
        let mut kerb_o = MeshObject::new(kerb_s);
        let mut pave_o = MeshObject::new(pave_s);
        let mut grass_o = MeshObject::new(grass_s);
        for i in i0..i1 {
            if b.revisit[i] && b.revisit[i + 1] {
                continue;
            }
            // Later samples a hair higher so crossing roads do not flicker.
            let lift = |k: usize| -(k as f64) * 1e-5;
            let s0 = i as f64 * PATH_STEP;
            let s1 = (i + 1) as f64 * PATH_STEP;
            let at = |k: usize, lat: f64, hgt: f64| {
                let p = path.points[k];
                let r = path.right(k);
                [p[0] + lat * r[0], p[1] - hgt + lift(k), p[2] + lat * r[1]]
            };
            // Carriageway.
            let a = road_o.vertex(at(i, -ROAD_HALF, 0.0), up, [-ROAD_HALF, s0, 0.0]);
            let bb = road_o.vertex(at(i, ROAD_HALF, 0.0), up, [ROAD_HALF, s0, 0.0]);
            let c = road_o.vertex(at(i + 1, ROAD_HALF, 0.0), up, [ROAD_HALF, s1, 0.0]);
            let d = road_o.vertex(at(i + 1, -ROAD_HALF, 0.0), up, [-ROAD_HALF, s1, 0.0]);
            road_o.quad(a, bb, c, d);
            for side in [1.0f64, -1.0] {
                let r0 = path.right(i);
                let r1 = path.right(i + 1);
                // Kerb face, normal towards the road.
                let n0 = [-side * r0[0], 0.0, -side * r0[1]];
                let n1 = [-side * r1[0], 0.0, -side * r1[1]];
                let k = side * ROAD_HALF;
                let a = kerb_o.vertex(at(i, k, 0.0), n0, [s0, 0.0, 0.0]);
                let bb = kerb_o.vertex(at(i, k, KERB), n0, [s0, KERB, 0.0]);
                let c = kerb_o.vertex(at(i + 1, k, KERB), n1, [s1, KERB, 0.0]);
                let d = kerb_o.vertex(at(i + 1, k, 0.0), n1, [s1, 0.0, 0.0]);
                kerb_o.quad(a, bb, c, d);
                // Pavement and verge.
                let p0 = side * ROAD_HALF;
                let p1 = side * (ROAD_HALF + PAVEMENT);
                let p2 = side * (ROAD_HALF + PAVEMENT + 16.0);
                for (o, l0, l1) in [(&mut pave_o, p0, p1), (&mut grass_o, p1, p2)] {
                    let a = o.vertex(at(i, l0, KERB), up, [l0, s0, 0.0]);
                    let bb = o.vertex(at(i, l1, KERB), up, [l1, s0, 0.0]);
                    let c = o.vertex(at(i + 1, l1, KERB), up, [l1, s1, 0.0]);
                    let d = o.vertex(at(i + 1, l0, KERB), up, [l0, s1, 0.0]);
                    o.quad(a, bb, c, d);
                }
            }
        }
        b.push(road_o);
        b.push(kerb_o);
        b.push(pave_o);
        b.push(grass_o);
        i0 = i1;
    }
}

/// Buildings along one side (`side` = +1 right, -1 left of the centreline).
fn buildings(b: &mut Builder, rng: &mut ChaCha8Rng, side: f64) {
    let path = b.path;
    let n = path.points.len();
    let mut i = rng.random_range(0..6usize);
    while i + 4 < n {
        let frontage = rng.random_range(8.0..26.0f64);
        let len = ((frontage / PATH_STEP) as usize).max(3);
        let i1 = (i + len).min(n - 1);
        let setback = if rng.random::<f64>() < 0.5 {
            0.0
        } else {
            rng.random_range(1.0..4.0)
        };
        let height = rng.random_range(5.5..16.0f64);
        let depth = rng.random_range(8.0..14.0);
        let off = ROAD_HALF + PAVEMENT + setback;
        let near_junction = b
            .junctions
            .iter()
            .any(|&(k, sd)| sd == side && k + 9 >= i && k <= i1 + 9);
        let ok = !near_junction
            && (i..=i1).all(|k| {
                let p = path.points[k];
                let r = path.right(k);
                let q = [p[0] + side * off * r[0], p[1], p[2] + side * off * r[1]];
                !b.blocked(q, k, off + 2.0)
            });
        if ok {
            let style = FacadeStyle {
                albedo: rng.random_range(0.35..0.85),
                bay: rng.random_range(2.4..3.8),
                storey: rng.random_range(2.8..3.4),
                window: [rng.random_range(0.9..1.5), rng.random_range(1.1..1.7)],
                brick: rng.random::<f64>() < 0.35,
                shop: rng.random::<f64>() < 0.3,
                seed: rng.random(),
            };
            let albedo = style.albedo;
            let fs = b.surface(SurfaceKind::Facade(style));
            let ws = b.surface(SurfaceKind::Wall {
                albedo: albedo * 0.85,
            });
            let mut f = MeshObject::new(fs);
            let mut w = MeshObject::new(ws);
            let ground = |k: usize, lat: f64| {
                let p = path.points[k];
                let r = path.right(k);
                [p[0] + side * lat * r[0], p[1], p[2] + side * lat * r[1]]
            };
            for k in i..i1 {
                let u0 = (k - i) as f64 * PATH_STEP;
                let u1 = u0 + PATH_STEP;
                let nrm = |k: usize| {
                    let r = path.right(k);
                    [-side * r[0], 0.0, -side * r[1]]
                };
                let g0 = ground(k, off);
                let g1 = ground(k + 1, off);
                let a = f.vertex(g0, nrm(k), [u0, 0.0, 0.0]);
                let bb = f.vertex(g1, nrm(k + 1), [u1, 0.0, 0.0]);
                let c = f.vertex(
                    [g1[0], g1[1] - height, g1[2]],
                    nrm(k + 1),
                    [u1, height, 0.0],
                );
                let d = f.vertex([g0[0], g0[1] - height, g0[2]], nrm(k), [u0, height, 0.0]);
                f.quad(a, bb, c, d);
            }
            // Side walls at both ends, going back from the façade.
            for (k, sgn) in [(i, -1.0), (i1, 1.0)] {
                let t = path.tangents[k];
                let nrm = [sgn * t[0], 0.0, sgn * t[1]];
                let g0 = ground(k, off);
                let g1 = ground(k, off + depth);
                let a = w.vertex(g0, nrm, [0.0, 0.0, 0.0]);
                let bb = w.vertex(g1, nrm, [depth, 0.0, 0.0]);
                let c = w.vertex([g1[0], g1[1] - height, g1[2]], nrm, [depth, height, 0.0]);
                let d = w.vertex([g0[0], g0[1] - height, g0[2]], nrm, [0.0, height, 0.0]);
                w.quad(a, bb, c, d);
            }
            b.push(f);
            b.push(w);
        }
        // Gap: garden wall or nothing.
        let gap = rng.random_range(1.0..9.0f64);
        let g_len = ((gap / PATH_STEP) as usize).max(1);
        let g1 = (i1 + g_len).min(n - 1);
        if rng.random::<f64>() < 0.5 && g1 > i1 {
            let ws = b.surface(SurfaceKind::Wall {
                albedo: rng.random_range(0.3..0.7),
            });
            let mut w = MeshObject::new(ws);
            let wh = rng.random_range(0.8..1.6);
            let off = ROAD_HALF + PAVEMENT + 0.3;
            for k in i1..g1 {
                let p0 = path.points[k];
                let p1 = path.points[k + 1];
                let r0 = path.right(k);
                let r1 = path.right(k + 1);
                let g0 = [
                    p0[0] + side * off * r0[0],
                    p0[1] - KERB,
                    p0[2] + side * off * r0[1],
                ];
                let gg = [
                    p1[0] + side * off * r1[0],
                    p1[1] - KERB,
                    p1[2] + side * off * r1[1],
                ];
                if b.blocked(g0, k, off + 1.0) {
                    continue;
                }
                let nrm = [-side * r0[0], 0.0, -side * r0[1]];
                let u0 = (k - i1) as f64 * PATH_STEP;
                let a = w.vertex(g0, nrm, [u0, 0.0, 0.0]);
                let bb = w.vertex(gg, nrm, [u0 + PATH_STEP, 0.0, 0.0]);
                let c = w.vertex([gg[0], gg[1] - wh, gg[2]], nrm, [u0 + PATH_STEP, wh, 0.0]);
                let d = w.vertex([g0[0], g0[1] - wh, g0[2]], nrm, [u0, wh, 0.0]);
                w.quad(a, bb, c, d);
            }
            b.push(w);
        }
        i = g1 + 1;
    }
}

/// Side streets: a road stub leaving the main road at each junction (flush with the
/// pavement), sometimes with a car waiting in it.
fn side_streets(b: &mut Builder, rng: &mut ChaCha8Rng, cars: &mut Vec<(CarModel, Se3)>) {
    let path = b.path;
    let road_s = b.surface(SurfaceKind::Road);
    let up = [0.0, -1.0, 0.0];
    let half = 3.6;
    let len = PAVEMENT + 30.0;
    let junctions = b.junctions.clone();
    for (k, side) in junctions {
        let p = path.points[k];
        let t = path.tangents[k];
        let r = path.right(k);
        // Stub axis: along `side * r`, across: along t. Slightly above the pavement.
        let y = p[1] - KERB - 0.004;
        let pt = |along: f64, across: f64| {
            let a = ROAD_HALF + along;
            [
                p[0] + side * a * r[0] + across * t[0],
                y,
                p[2] + side * a * r[1] + across * t[1],
            ]
        };
        let mut o = MeshObject::new(road_s);
        let steps = 6;
        for j in 0..steps {
            let a0 = len * j as f64 / steps as f64;
            let a1 = len * (j + 1) as f64 / steps as f64;
            let v0 = o.vertex(pt(a0, -half), up, [-half, a0, 0.0]);
            let v1 = o.vertex(pt(a0, half), up, [half, a0, 0.0]);
            let v2 = o.vertex(pt(a1, half), up, [half, a1, 0.0]);
            let v3 = o.vertex(pt(a1, -half), up, [-half, a1, 0.0]);
            o.quad(v0, v1, v2, v3);
        }
        b.push(o);
        if rng.random::<f64>() < 0.6 {
            let params = VehicleParams::sample(rng.random());
            let vehicle = Vehicle::new(params);
            let h = vehicle.half_extents();
            let along = rng.random_range(PAVEMENT + h[0] + 1.0..PAVEMENT + 14.0);
            let across = rng.random_range(-1.2..1.2);
            let g = pt(along, across);
            // Facing the main road or away from it, a little skewed.
            let dir = if rng.random::<bool>() { -side } else { side };
            let (fx, fz) = (dir * r[0], dir * r[1]);
            let heading = fz.atan2(fx) + rng.random_range(-0.15..0.15);
            let theta = (-heading.sin()).atan2(heading.cos());
            let rot = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::y_axis(), theta);
            let pose = Se3::from_parts(nalgebra::Translation3::new(g[0], g[1] - h[1], g[2]), rot);
            cars.push((CarModel::Procedural(vehicle), pose));
        }
    }
}

/// A vertical prism (poles, trunks) of `sides` sides.
pub(crate) fn prism(o: &mut MeshObject, base: [f64; 3], radius: f64, height: f64, sides: usize) {
    for k in 0..sides {
        let a0 = k as f64 / sides as f64 * std::f64::consts::TAU;
        let a1 = (k + 1) as f64 / sides as f64 * std::f64::consts::TAU;
        let p = |a: f64, h: f64| {
            [
                base[0] + radius * a.cos(),
                base[1] - h,
                base[2] + radius * a.sin(),
            ]
        };
        let nrm = |a: f64| [a.cos(), 0.0, a.sin()];
        let v0 = o.vertex(p(a0, 0.0), nrm(a0), [a0 * radius, 0.0, 0.0]);
        let v1 = o.vertex(p(a1, 0.0), nrm(a1), [a1 * radius, 0.0, 0.0]);
        let v2 = o.vertex(p(a1, height), nrm(a1), [a1 * radius, height, 0.0]);
        let v3 = o.vertex(p(a0, height), nrm(a0), [a0 * radius, height, 0.0]);
        o.quad(v0, v1, v2, v3);
    }
}

/// A lumpy sphere (tree crown) from a subdivided octahedron.
#[allow(clippy::needless_range_loop)]
pub(crate) fn crown(o: &mut MeshObject, c: [f64; 3], radius: f64, seed: u32) {
    let base: [[f64; 3]; 6] = [
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
    ];
    let faces = [
        [0, 2, 4],
        [2, 1, 4],
        [1, 3, 4],
        [3, 0, 4],
        [2, 0, 5],
        [1, 2, 5],
        [3, 1, 5],
        [0, 3, 5],
    ];
    let lvl = 6usize;
    for f in faces {
        let (a, b2, c2) = (v3(base[f[0]]), v3(base[f[1]]), v3(base[f[2]]));
        let mut idx = vec![vec![0u32; lvl + 1]; lvl + 1];
        for i in 0..=lvl {
            for j in 0..=(lvl - i) {
                let p = a + (b2 - a) * (i as f64 / lvl as f64) + (c2 - a) * (j as f64 / lvl as f64);
                let d = p.normalize();
                let bump = 1.0
                    + 0.18
                        * (crate::shade::value_noise3([d.x * 2.5, d.y * 2.5, d.z * 2.5], seed)
                            - 0.5);
                let q = [
                    c[0] + radius * bump * d.x,
                    c[1] + radius * 0.85 * bump * d.y,
                    c[2] + radius * bump * d.z,
                ];
                idx[i][j] = o.vertex(q, [d.x, d.y, d.z], q);
            }
        }
        for i in 0..lvl {
            for j in 0..(lvl - i) {
                o.tris.push([idx[i][j], idx[i + 1][j], idx[i][j + 1]]);
                if j + 1 < lvl - i {
                    o.tris
                        .push([idx[i + 1][j], idx[i + 1][j + 1], idx[i][j + 1]]);
                }
            }
        }
    }
}

/// Poles, signs and trees along one side.
fn street_furniture(b: &mut Builder, rng: &mut ChaCha8Rng, side: f64) {
    let path = b.path;
    let n = path.points.len();
    let pole_s = b.surface(SurfaceKind::Pole);
    let sign_s = b.surface(SurfaceKind::Sign);
    let trunk_s = b.surface(SurfaceKind::Trunk);
    let crown_s = b.surface(SurfaceKind::Crown);
    let mut s = rng.random_range(3.0..20.0f64);
    while s < (n - 1) as f64 * PATH_STEP {
        let k = (s / PATH_STEP) as usize;
        let is_tree = rng.random::<f64>() < 0.45;
        let lat = if is_tree {
            ROAD_HALF + PAVEMENT - 0.9
        } else {
            ROAD_HALF + 0.45
        };
        let (g, t) = path.at(s, side * lat);
        let ground = [g[0], g[1] - KERB, g[2]];
        let in_junction = b
            .junctions
            .iter()
            .any(|&(kj, sd)| sd == side && (kj as f64 - s / PATH_STEP).abs() < 5.0);
        if !in_junction && !b.blocked(ground, k, lat + 1.0) {
            if is_tree {
                let h = rng.random_range(2.2..3.4);
                let r = rng.random_range(1.3..2.3);
                let mut o = MeshObject::new(trunk_s);
                prism(&mut o, ground, rng.random_range(0.12..0.2), h + 0.5 * r, 7);
                b.push(o);
                let mut c = MeshObject::new(crown_s);
                crown(
                    &mut c,
                    [ground[0], ground[1] - h - 0.7 * r, ground[2]],
                    r,
                    rng.random(),
                );
                b.push(c);
            } else {
                let h = rng.random_range(4.5..7.0);
                let mut o = MeshObject::new(pole_s);
                prism(&mut o, ground, 0.07, h, 8);
                b.push(o);
                if rng.random::<f64>() < 0.5 {
                    // A square sign plate facing the oncoming traffic on that side.
                    let mut p = MeshObject::new(sign_s);
                    let f = if side > 0.0 { -1.0 } else { 1.0 };
                    let nrm = [f * t[0], 0.0, f * t[1]];
                    let r = [t[1], 0.0, -t[0]];
                    let hc = 2.3;
                    let half = 0.33;
                    let cpt = [
                        ground[0] + nrm[0] * 0.09,
                        ground[1] - hc,
                        ground[2] + nrm[2] * 0.09,
                    ];
                    let corner =
                        |a: f64, bb: f64| [cpt[0] + a * r[0], cpt[1] - bb, cpt[2] + a * r[2]];
                    let v0 = p.vertex(corner(-half, -half), nrm, [-half, -half, 0.0]);
                    let v1 = p.vertex(corner(half, -half), nrm, [half, -half, 0.0]);
                    let v2 = p.vertex(corner(half, half), nrm, [half, half, 0.0]);
                    let v3 = p.vertex(corner(-half, half), nrm, [-half, half, 0.0]);
                    p.quad(v0, v1, v2, v3);
                    b.push(p);
                }
            }
        }
        s += rng.random_range(12.0..30.0);
    }
}

/// Parked cars along one side (some replaced by CAD cars from `cad`).
fn parked_cars(
    b: &Builder,
    rng: &mut ChaCha8Rng,
    side: f64,
    cfg: &WorldConfig,
    cad: &mut CadPicker,
    out: &mut Vec<(CarModel, Se3)>,
) {
    let path = b.path;
    let len = path.length();
    let mut s = rng.random_range(2.0..8.0f64);
    while s < len - 6.0 {
        let seed: u64 = rng.random();
        let params = VehicleParams::sample(seed);
        let l = params.length;
        let gap = rng.random_range(0.6..3.0);
        let s_c = s + l / 2.0;
        let take = rng.random::<f64>() < cfg.car_density;
        // Heading: along the road either way, a few angled; small jitter.
        let mut yaw = rng.random_range(-0.06..0.06f64);
        if rng.random::<f64>() < 0.35 {
            yaw += std::f64::consts::PI;
        }
        let angled = rng.random::<f64>() < 0.12;
        if angled {
            yaw += side * rng.random_range(0.25..0.6);
        }
        let kerb_gap = rng.random_range(0.15..0.45);
        let lat = side * (ROAD_HALF - params.width / 2.0 - kerb_gap);
        let k = (s_c / PATH_STEP) as usize;
        let mouth = b
            .junctions
            .iter()
            .any(|&(kj, sd)| sd == side && (kj as f64 - s_c / PATH_STEP).abs() < 4.0 + l / 2.0);
        if take && !mouth && k < path.points.len() {
            let (g, t) = path.at(s_c, lat);
            if !b.blocked(g, k, ROAD_HALF + 1.0) && !b.revisit[k] {
                // A CAD car keeps the slot's kerb gap: its own width moves it across the road.
                let (model, h, g) = match cad.pick(l) {
                    Some(c) => {
                        let h = c.half_extents;
                        let lat_cad = side * (ROAD_HALF - h[2] - kerb_gap);
                        let (g, _) = path.at(s_c, lat_cad);
                        (CarModel::Cad(c), h, g)
                    }
                    None => {
                        let vehicle = Vehicle::new(params);
                        let h = vehicle.half_extents();
                        (CarModel::Procedural(vehicle), h, g)
                    }
                };
                // Object x forward = road tangent rotated by yaw about the down axis.
                let heading = t[1].atan2(t[0]) + yaw;
                let (fx, fz) = (heading.cos(), heading.sin());
                // R_y(theta) maps object x to (cos, 0, -sin): theta = atan2(-fz, fx).
                let theta = (-fz).atan2(fx);
                let rot = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::y_axis(), theta);
                let pose =
                    Se3::from_parts(nalgebra::Translation3::new(g[0], g[1] - h[1], g[2]), rot);
                out.push((model, pose));
            }
        }
        s += l + gap + if angled { 1.5 } else { 0.0 };
    }
}

impl World {
    /// Car metadata for `objects/`.
    pub fn car_infos(&self) -> Vec<CarInfo> {
        self.cars
            .iter()
            .map(|c| CarInfo {
                id: c.id,
                params: c.vehicle().map(|v| v.params().clone()),
                t_world_object: nfslam_kitti::se3_to_row_major(&c.pose),
                half_extents: c.half_extents(),
                source: match &c.model {
                    CarModel::Procedural(_) => None,
                    CarModel::Cad(k) => Some(format!("mesh:{}", k.name)),
                },
            })
            .collect()
    }
}
