//! The procedural vehicle family: analytic signed distance functions of car bodies.
//!
//! # Object frame (fixed for the whole project)
//! KITTI's object / label convention: origin at the centre of the vehicle's tight 3D box,
//! **x forward** along the length, **y down**, **z to the vehicle's left** (right-handed).
//! `T_camera_object = Translation(box centre) * R_y(rotation_y)`, so a KITTI label's `location`
//! (bottom centre) is `centre + (0, h/2, 0)` in object axes, and its dimensions are (h, w, l) =
//! `2 * (half_extents[1], half_extents[2], half_extents[0])`. Units are metres.
//!
//! # Normalized (canonical) frame
//! `q = (p - centre) / scale` with `centre` = the box centre (the object origin, so `[0, 0, 0]`)
//! and `scale = 1.05 * |half_extents|`: the shape lies inside the unit sphere with a 5 % margin
//! (its farthest point is at radius <= 1 / 1.05). Axes are the object axes. The normalized SDF is
//! `sdf(centre + scale * q) / scale`, so it is still a distance bound in normalized units.
//!
//! # The SDF
//! Side profiles (2D polygons in the x / height plane) of a lower body and a cabin are extruded
//! across the width, rounded, merged with a polynomial smooth union, cut by wheel wells (and a
//! load bed for pickups), joined with four rounded-cylinder tyres and finally intersected with the
//! tight box. Every operation (exact primitive SDFs, min, max, negation, quadratic smooth min,
//! subtracting a constant) keeps the function 1-Lipschitz with the shape's boundary as its zero
//! set: the sign is correct everywhere, the shape is watertight by construction, and sphere
//! tracing against it is safe. Away from blends and cuts it is the exact Euclidean distance.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Vehicle body styles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum BodyType {
    /// Three-box saloon with a separate boot.
    Sedan,
    /// Short car with a steep rear hatch.
    Hatchback,
    /// Long roof to a near-vertical tailgate.
    Estate,
    /// Tall estate with high clearance and big wheels.
    Suv,
    /// Tall one-box van with a short bonnet.
    Van,
    /// Cab with an open load bed.
    Pickup,
    /// Low two-door with a long sloping rear.
    Coupe,
}

impl BodyType {
    /// All body types, in a fixed order.
    pub const ALL: [BodyType; 7] = [
        BodyType::Sedan,
        BodyType::Hatchback,
        BodyType::Estate,
        BodyType::Suv,
        BodyType::Van,
        BodyType::Pickup,
        BodyType::Coupe,
    ];

    /// KITTI object type of this body (`Car` or `Van`).
    pub fn kitti_type(self) -> &'static str {
        match self {
            BodyType::Van => "Van",
            _ => "Car",
        }
    }
}

/// Shape parameters of one vehicle (metres unless stated).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VehicleParams {
    /// Body style.
    pub body: BodyType,
    /// Overall length (object x extent), 3.5-5.5 m.
    pub length: f64,
    /// Overall width (object z extent).
    pub width: f64,
    /// Overall height (object y extent), ground to roof.
    pub height: f64,
    /// Distance between the front and rear axles.
    pub wheelbase: f64,
    /// Front axle to front end; the rear overhang is `length - wheelbase - front_overhang`.
    pub front_overhang: f64,
    /// Tyre outer radius.
    pub wheel_radius: f64,
    /// Tyre width.
    pub tyre_width: f64,
    /// Distance between the left and right tyre centres.
    pub track: f64,
    /// Height of the body's underside above the ground.
    pub ground_clearance: f64,
    /// Height of the window line (top of the doors) above the ground.
    pub beltline: f64,
    /// Height of the top of the front end (nose) above the ground.
    pub nose_height: f64,
    /// Horizontal distance from the front end to the windscreen base.
    pub bonnet_length: f64,
    /// Horizontal distance from the rear end to the rear window base (boot or load bed length).
    pub boot_length: f64,
    /// Horizontal run of the windscreen.
    pub windscreen_run: f64,
    /// Horizontal run of the rear window.
    pub rear_window_run: f64,
    /// Cabin (greenhouse) width over body width, < 1 (tumblehome).
    pub cabin_width_ratio: f64,
    /// Edge rounding radius.
    pub rounding: f64,
    /// Depth of the load bed (pickups; 0 otherwise).
    pub bed_depth: f64,
    /// Paint albedo in [0, 1] (used by the renderer).
    pub albedo: f64,
}

fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

impl VehicleParams {
    /// Draws a vehicle from the family with a seeded RNG (same seed, same vehicle).
    pub fn sample(seed: u64) -> VehicleParams {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_ca75_0000_0001);
        let body = BodyType::ALL[rng.random_range(0..BodyType::ALL.len())];
        Self::sample_body(body, &mut rng)
    }

    /// Draws a vehicle of a given body type.
    pub fn sample_of(body: BodyType, seed: u64) -> VehicleParams {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_ca75_0000_0002);
        Self::sample_body(body, &mut rng)
    }

    fn sample_body(body: BodyType, rng: &mut ChaCha8Rng) -> VehicleParams {
        let mut u = |a: f64, b: f64| lerp(a, b, rng.random::<f64>());
        // (length, width, height, wheel radius, clearance) ranges per body type.
        let (length, width, height, wheel_radius, clearance) = match body {
            BodyType::Sedan => (
                u(4.3, 5.1),
                u(1.72, 1.88),
                u(1.38, 1.50),
                u(0.30, 0.34),
                u(0.13, 0.17),
            ),
            BodyType::Hatchback => (
                u(3.5, 4.3),
                u(1.62, 1.80),
                u(1.40, 1.55),
                u(0.28, 0.32),
                u(0.13, 0.17),
            ),
            BodyType::Estate => (
                u(4.4, 5.0),
                u(1.75, 1.88),
                u(1.42, 1.55),
                u(0.30, 0.34),
                u(0.13, 0.17),
            ),
            BodyType::Suv => (
                u(4.2, 5.0),
                u(1.80, 2.00),
                u(1.62, 1.85),
                u(0.34, 0.40),
                u(0.19, 0.25),
            ),
            BodyType::Van => (
                u(4.7, 5.5),
                u(1.85, 2.00),
                u(1.85, 2.10),
                u(0.31, 0.36),
                u(0.16, 0.21),
            ),
            BodyType::Pickup => (
                u(4.9, 5.5),
                u(1.80, 2.00),
                u(1.70, 1.90),
                u(0.35, 0.40),
                u(0.20, 0.25),
            ),
            BodyType::Coupe => (
                u(4.0, 4.8),
                u(1.75, 1.90),
                u(1.25, 1.38),
                u(0.30, 0.34),
                u(0.11, 0.14),
            ),
        };
        let wheelbase = length * u(0.58, 0.63);
        let front_overhang = (length - wheelbase) * u(0.52, 0.60);
        let tyre_width = u(0.19, 0.26);
        let track = width - tyre_width - u(0.10, 0.16);
        // Window line as a fraction of the height, and the front-end proportions.
        let (belt, bonnet, boot, ws_run, rear_run) = match body {
            BodyType::Sedan => (
                u(0.58, 0.64),
                u(0.24, 0.28),
                u(0.17, 0.22),
                u(0.16, 0.19),
                u(0.12, 0.15),
            ),
            BodyType::Hatchback => (
                u(0.55, 0.62),
                u(0.18, 0.23),
                u(0.0, 0.03),
                u(0.16, 0.20),
                u(0.05, 0.08),
            ),
            BodyType::Estate => (
                u(0.57, 0.62),
                u(0.22, 0.26),
                u(0.0, 0.02),
                u(0.15, 0.18),
                u(0.02, 0.04),
            ),
            BodyType::Suv => (
                u(0.58, 0.64),
                u(0.20, 0.25),
                u(0.0, 0.02),
                u(0.12, 0.15),
                u(0.03, 0.05),
            ),
            BodyType::Van => (
                u(0.48, 0.54),
                u(0.10, 0.15),
                u(0.0, 0.01),
                u(0.12, 0.16),
                u(0.0, 0.02),
            ),
            BodyType::Pickup => (
                u(0.58, 0.63),
                u(0.22, 0.26),
                u(0.33, 0.40),
                u(0.10, 0.13),
                u(0.01, 0.03),
            ),
            BodyType::Coupe => (
                u(0.58, 0.64),
                u(0.28, 0.33),
                u(0.10, 0.15),
                u(0.15, 0.18),
                u(0.18, 0.24),
            ),
        };
        let beltline = height * belt;
        let nose_height = lerp(clearance + 0.25, beltline, u(0.55, 0.8));
        VehicleParams {
            body,
            length,
            width,
            height,
            wheelbase,
            front_overhang,
            wheel_radius,
            tyre_width,
            track,
            ground_clearance: clearance,
            beltline,
            nose_height,
            bonnet_length: length * bonnet,
            boot_length: length * boot,
            windscreen_run: length * ws_run,
            rear_window_run: length * rear_run,
            cabin_width_ratio: u(0.84, 0.92),
            rounding: u(0.05, 0.11),
            bed_depth: if body == BodyType::Pickup {
                u(0.35, 0.5)
            } else {
                0.0
            },
            albedo: u(0.08, 0.92),
        }
    }
}

/// Data split of the shape family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Split {
    /// Training shapes.
    Train,
    /// Validation shapes.
    Val,
    /// Test shapes.
    Test,
}

/// Seeds of the first `count` shapes of a split: `(split_tag << 40) | i`, so the splits are
/// disjoint by construction (and each split is a prefix-stable list).
pub fn split_seeds(split: Split, count: usize) -> Vec<u64> {
    let tag: u64 = match split {
        Split::Train => 1,
        Split::Val => 2,
        Split::Test => 3,
    };
    (0..count as u64).map(|i| (tag << 40) | i).collect()
}

/// The normalized frame of a shape: `q = (p - centre) / scale`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Centre in the object frame (metres).
    pub centre: [f64; 3],
    /// Scale (metres per normalized unit).
    pub scale: f64,
}

impl Normalization {
    /// Object frame -> normalized frame.
    pub fn to_normalized(&self, p: [f64; 3]) -> [f64; 3] {
        [
            (p[0] - self.centre[0]) / self.scale,
            (p[1] - self.centre[1]) / self.scale,
            (p[2] - self.centre[2]) / self.scale,
        ]
    }

    /// Normalized frame -> object frame.
    pub fn to_object(&self, q: [f64; 3]) -> [f64; 3] {
        [
            self.centre[0] + self.scale * q[0],
            self.centre[1] + self.scale * q[1],
            self.centre[2] + self.scale * q[2],
        ]
    }
}

/// Surface material classes of a vehicle, for shading.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Material {
    /// Painted body.
    Paint,
    /// Glass.
    Window,
    /// Tyre rubber.
    Tyre,
    /// Wheel rim.
    Rim,
    /// Head light.
    HeadLight,
    /// Tail light.
    TailLight,
    /// Dark plastic: grille, bumper strip, sills, panel gaps, the load bed.
    Trim,
}

/// A 2D point in the side profile: (x forward, height above the ground).
type P2 = [f64; 2];

/// Exact signed distance to a simple polygon (Inigo Quilez's formulation).
fn sd_polygon(p: P2, v: &[P2]) -> f64 {
    let n = v.len();
    let d0 = [p[0] - v[0][0], p[1] - v[0][1]];
    let mut d = d0[0] * d0[0] + d0[1] * d0[1];
    let mut s = 1.0;
    let mut j = n - 1;
    for i in 0..n {
        let e = [v[j][0] - v[i][0], v[j][1] - v[i][1]];
        let w = [p[0] - v[i][0], p[1] - v[i][1]];
        let t = ((w[0] * e[0] + w[1] * e[1]) / (e[0] * e[0] + e[1] * e[1])).clamp(0.0, 1.0);
        let b = [w[0] - e[0] * t, w[1] - e[1] * t];
        d = d.min(b[0] * b[0] + b[1] * b[1]);
        let c1 = p[1] >= v[i][1];
        let c2 = p[1] < v[j][1];
        let c3 = e[0] * w[1] > e[1] * w[0];
        if (c1 && c2 && c3) || (!c1 && !c2 && !c3) {
            s = -s;
        }
        j = i;
    }
    s * d.sqrt()
}

/// Exact SDF of a 2D shape (distance `d2`) extruded over `|z| <= half`.
fn extrude(d2: f64, z: f64, half: f64) -> f64 {
    let w = [d2, z.abs() - half];
    w[0].max(w[1]).min(0.0) + (len2(w[0].max(0.0), w[1].max(0.0)))
}

/// Exact SDF of an axis-aligned box of half sizes `b` centred at the origin.
fn sd_box(p: [f64; 3], b: [f64; 3]) -> f64 {
    let q = [p[0].abs() - b[0], p[1].abs() - b[1], p[2].abs() - b[2]];
    let outside = (q[0].max(0.0).powi(2) + q[1].max(0.0).powi(2) + q[2].max(0.0).powi(2)).sqrt();
    outside + q[0].max(q[1]).max(q[2]).min(0.0)
}

/// Rounded cylinder with axis z: radial distance `r`, axial offset `z`, radius `radius`,
/// half length `half`, edge rounding `round`.
fn sd_rounded_cylinder(r: f64, z: f64, radius: f64, half: f64, round: f64) -> f64 {
    let d = [r - radius + round, z.abs() - half + round];
    d[0].max(d[1]).min(0.0) + len2(d[0].max(0.0), d[1].max(0.0)) - round
}

/// `sqrt(a^2 + b^2)` without libm's slow overflow-safe `hypot` (values here are metres).
#[inline]
fn len2(a: f64, b: f64) -> f64 {
    (a * a + b * b).sqrt()
}

/// Polynomial smooth minimum (1-Lipschitz when `a` and `b` are).
fn smin(a: f64, b: f64, k: f64) -> f64 {
    let h = (k - (a - b).abs()).max(0.0) / k;
    a.min(b) - h * h * k * 0.25
}

/// A procedural vehicle with its analytic SDF.
#[derive(Clone, Debug)]
pub struct Vehicle {
    params: VehicleParams,
    half: [f64; 3],
    lower: Vec<P2>,
    cabin: Vec<P2>,
    /// Axle x positions (front, rear).
    axles: [f64; 2],
    /// Cabin half width.
    cabin_half: f64,
    /// x of the windscreen base, of the rear window base, of the roof front and rear ends.
    x_ws: f64,
    x_rw: f64,
    x_roof_front: f64,
    x_roof_rear: f64,
}

/// Small overshoot of the primitives past the tight box, so the box clip makes them touch it.
const OVERSHOOT: f64 = 0.004;

impl Vehicle {
    /// Builds the SDF of a parameter set.
    pub fn new(params: VehicleParams) -> Vehicle {
        let p = &params;
        let hl = p.length / 2.0;
        let r = p.rounding;
        let c = p.ground_clearance;
        let b = p.beltline;
        let hgt = p.height;
        let x_ws = hl - p.bonnet_length;
        let x_rw = -hl + p.boot_length;
        let x_roof_front = x_ws - p.windscreen_run;
        let x_roof_rear = x_rw + p.rear_window_run;
        // Lower body side profile, inset by the rounding radius (the rounding adds it back).
        let e = r - OVERSHOOT;
        let tail = match p.body {
            BodyType::Sedan | BodyType::Coupe => b - 0.02,
            BodyType::Pickup => b,
            _ => b - 0.05,
        };
        let lower = vec![
            [-hl + e, c + e],
            [hl - e, c + e],
            [hl - e, p.nose_height - e],
            [
                hl - e - 0.25 * p.bonnet_length,
                lerp(p.nose_height, b, 0.8) - e,
            ],
            [x_ws, b - e],
            [-hl + e + 0.15, tail - e],
            [-hl + e, tail - e - 0.05],
        ];
        let cabin_bottom = b - 0.15;
        let cabin = vec![
            [x_ws + 0.05, cabin_bottom],
            [x_roof_front, hgt - e],
            [x_roof_rear, hgt - e],
            [x_rw.max(-hl + e), cabin_bottom],
        ];
        let rear_axle = -hl + (p.length - p.wheelbase - p.front_overhang);
        let front_axle = rear_axle + p.wheelbase;
        Vehicle {
            half: [hl, hgt / 2.0, p.width / 2.0],
            lower,
            cabin,
            axles: [front_axle, rear_axle],
            cabin_half: p.width / 2.0 * p.cabin_width_ratio,
            x_ws,
            x_rw,
            x_roof_front,
            x_roof_rear,
            params,
        }
    }

    /// The parameters this vehicle was built from.
    pub fn params(&self) -> &VehicleParams {
        &self.params
    }

    /// Tight box half sizes along object x (length), y (height), z (width).
    pub fn half_extents(&self) -> [f64; 3] {
        self.half
    }

    /// The normalized frame (see the module docs).
    pub fn normalization(&self) -> Normalization {
        let h = self.half;
        Normalization {
            centre: [0.0; 3],
            scale: 1.05 * (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt(),
        }
    }

    /// Tyre SDF (min over the four tyres) at side-profile position `(x, h)` and lateral `z`.
    fn tyres(&self, x: f64, h: f64, z: f64) -> f64 {
        let p = &self.params;
        let rw = p.wheel_radius;
        // Nearest axle and side.
        let ax = if (x - self.axles[0]).abs() < (x - self.axles[1]).abs() {
            self.axles[0]
        } else {
            self.axles[1]
        };
        let zc = p.track / 2.0 * z.signum();
        // Tyre centre slightly below its radius so the box clip gives a contact patch.
        let hc = rw - OVERSHOOT;
        let rad = len2(x - ax, h - hc);
        sd_rounded_cylinder(rad, z - zc, rw, p.tyre_width / 2.0, 0.04)
    }

    /// The body without tyres and without the box clip (inside of wheel wells cut away).
    fn body(&self, x: f64, h: f64, z: f64) -> f64 {
        let p = &self.params;
        let r = p.rounding;
        let lower = extrude(
            sd_polygon([x, h], &self.lower),
            z,
            p.width / 2.0 - r + OVERSHOOT,
        ) - r;
        let cabin = extrude(sd_polygon([x, h], &self.cabin), z, self.cabin_half - r) - r;
        let mut d = smin(lower, cabin, 0.12);
        // Wheel wells: cylinders around each tyre, open to the outside.
        let rw = p.wheel_radius;
        let ax = if (x - self.axles[0]).abs() < (x - self.axles[1]).abs() {
            self.axles[0]
        } else {
            self.axles[1]
        };
        let inner = p.track / 2.0 - p.tyre_width / 2.0 - 0.06;
        let rad = len2(x - ax, h - rw);
        let well = extrude(rad - (rw + 0.07), z.abs() - (inner + 2.0), 2.0);
        d = d.max(-well);
        if p.bed_depth > 0.0 {
            // Load bed: a box cut from the rear deck, open at the top.
            let x0 = -p.length / 2.0 + 0.1;
            let x1 = self.x_rw - 0.1;
            let bed = sd_box(
                [x - (x0 + x1) / 2.0, h - (p.beltline - p.bed_depth + 1.0), z],
                [(x1 - x0) / 2.0, 1.0, p.width / 2.0 - 0.1],
            );
            d = d.max(-bed);
        }
        d
    }

    /// Signed distance in the object frame (metres, negative inside, 1-Lipschitz).
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        let (x, h, z) = (p[0], self.half[1] - p[1], p[2]);
        let d = self.body(x, h, z).min(self.tyres(x, h, z));
        d.max(sd_box(p, self.half))
    }

    /// The SDF in the normalized frame: `sdf(centre + scale * q) / scale`.
    pub fn sdf_normalized(&self, q: [f64; 3]) -> f64 {
        let n = self.normalization();
        self.sdf(n.to_object(q)) / n.scale
    }

    /// SDF gradient by central differences (unit length almost everywhere).
    pub fn gradient(&self, p: [f64; 3]) -> [f64; 3] {
        let h = 1e-6;
        let mut g = [0.0; 3];
        for (k, gk) in g.iter_mut().enumerate() {
            let mut a = p;
            let mut b = p;
            a[k] += h;
            b[k] -= h;
            *gk = (self.sdf(a) - self.sdf(b)) / (2.0 * h);
        }
        g
    }

    /// Moves a point onto the zero level set by Newton steps along the gradient;
    /// `None` if it does not converge to `|sdf| < tol`.
    pub fn project_to_surface(&self, mut p: [f64; 3], tol: f64) -> Option<[f64; 3]> {
        for _ in 0..40 {
            let d = self.sdf(p);
            if d.abs() < tol {
                return Some(p);
            }
            let g = self.gradient(p);
            let g2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
            if g2 < 1e-12 {
                return None;
            }
            for k in 0..3 {
                p[k] -= d * g[k] / g2;
            }
        }
        None
    }

    /// `n` points on the surface (object frame), near-uniform by area, `|sdf| < 1e-5 m`.
    ///
    /// Points drawn uniformly in a thin shell `|sdf| < 1 cm` (whose volume is proportional to
    /// area) are projected onto the surface.
    pub fn surface_points(&self, n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let hx = self.half;
        let shell = 0.01;
        let mut out = Vec::with_capacity(n);
        let mut tries = 0usize;
        while out.len() < n && tries < 10_000 * (n + 10) {
            tries += 1;
            let p = [
                (rng.random::<f64>() * 2.0 - 1.0) * (hx[0] + shell),
                (rng.random::<f64>() * 2.0 - 1.0) * (hx[1] + shell),
                (rng.random::<f64>() * 2.0 - 1.0) * (hx[2] + shell),
            ];
            if self.sdf(p).abs() >= shell {
                continue;
            }
            if let Some(q) = self.project_to_surface(p, 1e-5) {
                out.push(q);
            }
        }
        out
    }

    /// DeepSDF-style training samples in the normalized frame: `(q, sdf_normalized(q))`.
    ///
    /// 45 % near the surface with Gaussian noise of sigma 0.05, 45 % with sigma 0.0158 (DeepSDF's
    /// variances 0.0025 and 0.00025), 10 % uniform in the unit ball; in that order.
    pub fn training_samples(&self, n: usize, seed: u64) -> Vec<([f64; 3], f64)> {
        let norm = self.normalization();
        let n_uniform = n / 10;
        let n_near = n - n_uniform;
        let surf = self.surface_points(n_near, seed ^ 0x7a11);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x05a3_b1e5);
        let mut out = Vec::with_capacity(n);
        for (i, p) in surf.iter().enumerate() {
            let sigma = if i % 2 == 0 { 0.05 } else { 0.0158 };
            let q0 = norm.to_normalized(*p);
            let q = [
                q0[0] + sigma * gauss(&mut rng),
                q0[1] + sigma * gauss(&mut rng),
                q0[2] + sigma * gauss(&mut rng),
            ];
            out.push((q, self.sdf_normalized(q)));
        }
        while out.len() < n {
            let q = [
                rng.random::<f64>() * 2.0 - 1.0,
                rng.random::<f64>() * 2.0 - 1.0,
                rng.random::<f64>() * 2.0 - 1.0,
            ];
            if q[0] * q[0] + q[1] * q[1] + q[2] * q[2] <= 1.0 {
                out.push((q, self.sdf_normalized(q)));
            }
        }
        out
    }

    /// Sphere-traces a ray `o + t d` (unit `d`) for `t` in `[0, t_max]`; the hit distance.
    pub fn raycast(&self, o: [f64; 3], d: [f64; 3], t_max: f64) -> Option<f64> {
        let mut t = 0.0;
        for _ in 0..256 {
            let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
            let s = self.sdf(p);
            if s < 1e-6 {
                return Some(t);
            }
            t += s;
            if t > t_max {
                return None;
            }
        }
        None
    }

    /// `n` surface points (object frame) visible from a viewpoint far along `view_dir`:
    /// orthographic rays towards `-view_dir` over a disc covering the shape, sphere-traced
    /// against the SDF and projected to `|sdf| < 1e-5 m`. Fewer than `n` points only when the
    /// shape covers almost none of the disc.
    pub fn partial_points(&self, view_dir: [f64; 3], n: usize, seed: u64) -> Vec<[f64; 3]> {
        let len = (view_dir[0].powi(2) + view_dir[1].powi(2) + view_dir[2].powi(2)).sqrt();
        if len == 0.0 || !len.is_finite() {
            return Vec::new();
        }
        let v = [view_dir[0] / len, view_dir[1] / len, view_dir[2] / len];
        let (e1, e2) = orthonormal_basis(v);
        let radius = self.normalization().scale;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::with_capacity(n);
        let mut tries = 0;
        while out.len() < n && tries < 50 * (n + 10) {
            tries += 1;
            let a = rng.random::<f64>() * 2.0 - 1.0;
            let b = rng.random::<f64>() * 2.0 - 1.0;
            if a * a + b * b > 1.0 {
                continue;
            }
            let o = [
                v[0] * 2.0 * radius + radius * (a * e1[0] + b * e2[0]),
                v[1] * 2.0 * radius + radius * (a * e1[1] + b * e2[1]),
                v[2] * 2.0 * radius + radius * (a * e1[2] + b * e2[2]),
            ];
            let d = [-v[0], -v[1], -v[2]];
            if let Some(t) = self.raycast(o, d, 4.0 * radius) {
                let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                if let Some(q) = self.project_to_surface(p, 1e-5) {
                    out.push(q);
                }
            }
        }
        out
    }

    /// Marching-cubes mesh of the SDF in the object frame with `resolution` cells along the
    /// longest side of the (slightly padded) box.
    pub fn mesh(&self, resolution: usize) -> nfslam_mesh::Mesh {
        let pad = 0.02;
        let h = self.half;
        let m = h[0].max(h[1]).max(h[2]) + pad;
        // A cube so cells are cubic; the grid covers the box with margin.
        nfslam_mesh::marching_cubes(
            |pts, vals| {
                for (p, v) in pts.iter().zip(vals.iter_mut()) {
                    *v = self.sdf(*p);
                }
            },
            [-m, -m, -m],
            [m, m, m],
            resolution.max(2),
        )
    }

    /// Surface material at an object-frame point on (or near) the surface.
    pub fn material(&self, p: [f64; 3]) -> Material {
        let pr = &self.params;
        let (x, h, z) = (p[0], self.half[1] - p[1], p[2]);
        let hl = self.half[0];
        let hw = self.half[2];
        let tyre = self.tyres(x, h, z);
        // Only points near a tyre can be on it (and only then is the body evaluated).
        if tyre < 0.02 && tyre <= self.body(x, h, z) + 1e-4 {
            let ax = if (x - self.axles[0]).abs() < (x - self.axles[1]).abs() {
                self.axles[0]
            } else {
                self.axles[1]
            };
            let rad = len2(x - ax, h - pr.wheel_radius);
            let outer_face = z.abs() > pr.track / 2.0 + pr.tyre_width / 2.0 - 0.05;
            return if outer_face && rad < 0.62 * pr.wheel_radius {
                Material::Rim
            } else {
                Material::Tyre
            };
        }
        if pr.bed_depth > 0.0 && x < self.x_rw - 0.04 && h > pr.beltline - pr.bed_depth - 0.02 {
            let inner = z.abs() < hw - 0.06 && x > -hl + 0.06;
            if inner && h < pr.beltline - 0.03 {
                return Material::Trim;
            }
        }
        // Glass: side windows inside the cabin profile away from its edges (pillars), the
        // windscreen and rear window away from the cabin's sides (A / C pillars).
        let b = pr.beltline;
        if h > b + 0.04 && h < pr.height - 0.06 {
            let prof = sd_polygon([x, h], &self.cabin);
            let side = z.abs() > self.cabin_half - 0.12;
            let b_pillar = (x - lerp(self.x_roof_front, self.x_roof_rear, 0.45)).abs() < 0.05;
            if side {
                if prof < -0.07 && !b_pillar && x < self.x_ws - 0.05 && x > self.x_rw + 0.05 {
                    return Material::Window;
                }
            } else if z.abs() < self.cabin_half - 0.16
                && (x > self.x_roof_front + 0.02 || x < self.x_roof_rear - 0.02)
            {
                return Material::Window;
            }
        }
        // Lights.
        let lamp_band = h > pr.nose_height - 0.17 && h < pr.nose_height - 0.04;
        let lamp_side = z.abs() > hw - 0.38 && z.abs() < hw - 0.07;
        if x > hl - 0.06 && lamp_band && lamp_side {
            return Material::HeadLight;
        }
        let tail = h > b - 0.22 && h < b - 0.07;
        if x < -hl + 0.06 && tail && lamp_side {
            return Material::TailLight;
        }
        // Grille between the head lights, lower bumper strip, sills.
        if x > hl - 0.06 && z.abs() < hw - 0.45 && h > pr.ground_clearance + 0.12 && lamp_band {
            return Material::Trim;
        }
        if h < pr.ground_clearance + 0.09 {
            return Material::Trim;
        }
        // Door gaps on the sides.
        if z.abs() > hw - 0.08 && h < b - 0.02 {
            let d_front = lerp(self.x_ws, self.x_roof_front, 0.3);
            let d_mid = lerp(self.x_roof_front, self.x_roof_rear, 0.45);
            let gaps: &[f64] = match pr.body {
                BodyType::Coupe | BodyType::Pickup => &[d_front, d_mid - 0.25],
                _ => &[d_front, d_mid, self.x_roof_rear + 0.05],
            };
            if gaps.iter().any(|g| (x - g).abs() < 0.012) {
                return Material::Trim;
            }
        }
        Material::Paint
    }
}

/// A standard normal draw (Box-Muller).
pub(crate) fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Two unit vectors completing `v` (unit) to a right-handed orthonormal basis.
pub(crate) fn orthonormal_basis(v: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let a = if v[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let mut e1 = cross(v, a);
    let l = (e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]).sqrt();
    e1 = [e1[0] / l, e1[1] / l, e1[2] / l];
    let e2 = cross(v, e1);
    (e1, e2)
}
