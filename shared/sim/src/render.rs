//! Stereo rendering of the world: grey images, depth and instance ids from one G-buffer pass
//! per camera (left and right on two threads).

use nfslam_geometry::{GreyImage, Se3, StereoCamera};
use nfslam_kitti::InstanceMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::raster::{GBuffer, NO_OBJECT, View, rasterise};
use crate::shade::shade;
use crate::world::{SurfaceKind, World};

/// One rendered camera image with its per-pixel ground truth.
#[derive(Clone, Debug)]
pub struct CameraImage {
    /// Grey image.
    pub image: GreyImage,
    /// Camera depth z per pixel (metres), `f32::INFINITY` for sky.
    pub depth: Vec<f32>,
    /// Car instance id per pixel (0 = not a car; the MOTS value is `1000 + id`).
    pub instance: Vec<u16>,
    /// Semantic class per pixel: [`CLASS_SKY`], [`CLASS_GROUND`], [`CLASS_BUILDING`],
    /// [`CLASS_FURNITURE`] or [`CLASS_CAR`].
    pub class: Vec<u8>,
}

/// Sky (nothing hit).
pub const CLASS_SKY: u8 = 0;
/// Road, kerbs, pavements, verges.
pub const CLASS_GROUND: u8 = 1;
/// Façades and walls.
pub const CLASS_BUILDING: u8 = 2;
/// Poles, signs, trees.
pub const CLASS_FURNITURE: u8 = 3;
/// Vehicles.
pub const CLASS_CAR: u8 = 4;

fn class_of(kind: &SurfaceKind) -> u8 {
    match kind {
        SurfaceKind::Road
        | SurfaceKind::Motorway
        | SurfaceKind::Kerb
        | SurfaceKind::Pavement
        | SurfaceKind::Grass => CLASS_GROUND,
        SurfaceKind::Facade(_) | SurfaceKind::Wall { .. } => CLASS_BUILDING,
        SurfaceKind::Pole | SurfaceKind::Sign | SurfaceKind::Trunk | SurfaceKind::Crown => {
            CLASS_FURNITURE
        }
        SurfaceKind::Car(_) => CLASS_CAR,
    }
}

impl CameraImage {
    /// The instance ids as a KITTI-MOTS map (class 1 = car).
    pub fn mots(&self) -> InstanceMap {
        InstanceMap {
            width: self.image.width,
            height: self.image.height,
            data: self
                .instance
                .iter()
                .map(|&i| if i == 0 { 0 } else { InstanceMap::encode(1, i) })
                .collect(),
        }
    }
}

/// Render settings.
#[derive(Clone, Copy, Debug)]
pub struct RenderConfig {
    /// Standard deviation of Gaussian sensor noise in grey levels (0 = none).
    pub noise: f64,
    /// Seed of the noise.
    pub seed: u64,
    /// Objects farther than this are not drawn (metres).
    pub far: f64,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            noise: 1.5,
            seed: 0,
            far: 120.0,
        }
    }
}

/// The view of a camera with pose `T_world_camera`.
pub fn view_of(cam: &StereoCamera, t_world_camera: &Se3, far: f64) -> View {
    let inv = t_world_camera.inverse();
    let r = inv.rotation.to_rotation_matrix();
    let m = r.matrix();
    View {
        r: [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ],
        t: [
            inv.translation.vector.x,
            inv.translation.vector.y,
            inv.translation.vector.z,
        ],
        fx: cam.fx,
        fy: cam.fy,
        cx: cam.cx,
        cy: cam.cy,
        width: cam.width as usize,
        height: cam.height as usize,
        near: 0.3,
        far,
    }
}

/// Pose of the right camera: `T_world_left * Translation(baseline, 0, 0)`.
pub fn right_pose(cam: &StereoCamera, t_world_left: &Se3) -> Se3 {
    t_world_left * Se3::translation(cam.baseline, 0.0, 0.0)
}

/// Two independent standard normals (Box-Muller).
fn gauss_pair(rng: &mut ChaCha8Rng) -> (f64, f64) {
    use rand::RngExt;
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
    (r * c, r * s)
}

/// Shades a G-buffer into a camera image.
fn shade_view(
    world: &World,
    g: &GBuffer,
    view: &View,
    cfg: &RenderConfig,
    stream: u64,
) -> CameraImage {
    let models: Vec<&crate::world::CarModel> = world.cars.iter().map(|c| &c.model).collect();
    let mut img = GreyImage::new(view.width as u32, view.height as u32);
    let mut instance = vec![0u16; view.width * view.height];
    let mut class = vec![CLASS_SKY; view.width * view.height];
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ stream.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let mut spare: Option<f64> = None;
    for y in 0..view.height {
        for x in 0..view.width {
            let i = y * view.width + x;
            let o = g.object[i];
            let v = if o == NO_OBJECT {
                // Sky: bright, slightly darker towards the zenith, smooth.
                let ray_up = (view.cy - y as f64) / view.fy;
                200.0 + 25.0 * (1.0 - (ray_up * 2.0).clamp(0.0, 1.0))
            } else {
                let obj = &world.objects[o as usize];
                let t = obj.tris[g.tri[i] as usize];
                let [b1, b2] = g.bary[i];
                let (b1, b2) = (b1 as f64, b2 as f64);
                let b0 = 1.0 - b1 - b2;
                let interp = |a: &[[f32; 3]]| {
                    let (p, q, r) = (a[t[0] as usize], a[t[1] as usize], a[t[2] as usize]);
                    [
                        b0 * p[0] as f64 + b1 * q[0] as f64 + b2 * r[0] as f64,
                        b0 * p[1] as f64 + b1 * q[1] as f64 + b2 * r[1] as f64,
                        b0 * p[2] as f64 + b1 * q[2] as f64 + b2 * r[2] as f64,
                    ]
                };
                let tex = interp(&obj.tex);
                let mut n = interp(&obj.normals);
                let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-9);
                n = [n[0] / l, n[1] / l, n[2] / l];
                let kind = &world.surfaces[obj.surface as usize];
                class[i] = class_of(kind);
                if let SurfaceKind::Car(ci) = kind {
                    instance[i] = world.cars[*ci].id;
                }
                let fp = g.depth[i] as f64 / view.fx;
                shade(kind, &models, tex, n, fp)
            };
            let noisy = if cfg.noise > 0.0 {
                // Box-Muller gives two normals per draw: use both.
                let n = match spare.take() {
                    Some(n) => n,
                    None => {
                        let (a, b) = gauss_pair(&mut rng);
                        spare = Some(b);
                        a
                    }
                };
                v + cfg.noise * n
            } else {
                v
            };
            img.data[i] = noisy.round().clamp(0.0, 255.0) as u8;
        }
    }
    CameraImage {
        image: img,
        depth: g.depth.clone(),
        instance,
        class,
    }
}

/// Renders one camera.
pub fn render_camera(
    world: &World,
    cam: &StereoCamera,
    t_world_camera: &Se3,
    cfg: &RenderConfig,
    stream: u64,
) -> CameraImage {
    let view = view_of(cam, t_world_camera, cfg.far);
    let g = rasterise(&world.objects, &view);
    shade_view(world, &g, &view, cfg, stream)
}

/// Renders the stereo pair of frame `frame` (left pose `T_world_left`), left and right on two
/// threads; the noise streams depend only on (seed, frame, camera).
pub fn render_stereo(
    world: &World,
    cam: &StereoCamera,
    t_world_left: &Se3,
    cfg: &RenderConfig,
    frame: u64,
) -> (CameraImage, CameraImage) {
    let right = right_pose(cam, t_world_left);
    std::thread::scope(|s| {
        let h = s.spawn(|| render_camera(world, cam, &right, cfg, 2 * frame + 1));
        let l = render_camera(world, cam, t_world_left, cfg, 2 * frame);
        (l, h.join().expect("right camera thread"))
    })
}
