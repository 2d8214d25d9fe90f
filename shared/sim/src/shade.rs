//! Procedural, world-anchored surface shading (grey levels), so both cameras see the same
//! texture. Detail finer than about two pixels is faded out using the pixel footprint, which
//! keeps far textures from aliasing into noise.

use crate::vehicle::{Material, Vehicle};
use crate::world::CarModel;
use crate::world::{FacadeStyle, SurfaceKind};

#[inline]
fn hash(x: i64, y: i64, z: i64, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ (z as u32).wrapping_mul(0xcb1a_b31f)
        ^ seed.wrapping_mul(0x2545_f491);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    h
}

/// Hash of an integer lattice point to [0, 1).
#[inline]
pub fn hash01(x: i64, y: i64, z: i64, seed: u32) -> f64 {
    (hash(x, y, z, seed) >> 8) as f64 / (1u32 << 24) as f64
}

/// `floor` without a libm call (the baseline x86-64 target has no rounding instruction).
#[inline]
fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x { i - 1.0 } else { i }
}

/// Fractional part `x - floor(x)` in [0, 1).
#[inline]
fn ffract(x: f64) -> f64 {
    x - ffloor(x)
}

fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// 2D value noise in [0, 1].
pub fn value_noise2(p: [f64; 2], seed: u32) -> f64 {
    let (x, y) = (ffloor(p[0]), ffloor(p[1]));
    let (fx, fy) = (smooth(p[0] - x), smooth(p[1] - y));
    let (xi, yi) = (x as i64, y as i64);
    let a = hash01(xi, yi, 0, seed);
    let b = hash01(xi + 1, yi, 0, seed);
    let c = hash01(xi, yi + 1, 0, seed);
    let d = hash01(xi + 1, yi + 1, 0, seed);
    let ab = a + (b - a) * fx;
    let cd = c + (d - c) * fx;
    ab + (cd - ab) * fy
}

/// 3D value noise in [0, 1].
pub fn value_noise3(p: [f64; 3], seed: u32) -> f64 {
    let f = [ffloor(p[0]), ffloor(p[1]), ffloor(p[2])];
    let t = [
        smooth(p[0] - f[0]),
        smooth(p[1] - f[1]),
        smooth(p[2] - f[2]),
    ];
    let i = [f[0] as i64, f[1] as i64, f[2] as i64];
    let mut acc = [[0.0; 2]; 2];
    for (dz, row) in acc.iter_mut().enumerate() {
        for (dy, v) in row.iter_mut().enumerate() {
            let a = hash01(i[0], i[1] + dy as i64, i[2] + dz as i64, seed);
            let b = hash01(i[0] + 1, i[1] + dy as i64, i[2] + dz as i64, seed);
            *v = a + (b - a) * t[0];
        }
    }
    let y0 = acc[0][0] + (acc[0][1] - acc[0][0]) * t[1];
    let y1 = acc[1][0] + (acc[1][1] - acc[1][0]) * t[1];
    y0 + (y1 - y0) * t[2]
}

/// Fades detail of period `period` (metres) given the pixel footprint `fp` (metres/pixel):
/// 1 when the period spans >= 4 pixels, 0 below 2 pixels.
#[inline]
fn detail(period: f64, fp: f64) -> f64 {
    ((period / fp - 2.0) / 2.0).clamp(0.0, 1.0)
}

/// Fractal noise with footprint-aware octaves; in about [-0.5, 0.5].
fn fbm2(p: [f64; 2], base: f64, fp: f64, seed: u32) -> f64 {
    let mut sum = 0.0;
    let mut amp = 0.5;
    let mut period = base;
    for o in 0..4 {
        let w = detail(period, fp);
        if w == 0.0 {
            break;
        }
        sum += w * amp * (value_noise2([p[0] / period, p[1] / period], seed + o) - 0.5);
        amp *= 0.5;
        period *= 0.5;
    }
    sum
}

/// Sun direction (towards the sun) in the world frame (y down), normalised.
const SUN: [f64; 3] = [0.38, -0.80, 0.46];

fn lambert(n: [f64; 3]) -> f64 {
    let l = (SUN[0] * SUN[0] + SUN[1] * SUN[1] + SUN[2] * SUN[2]).sqrt();
    ((n[0] * SUN[0] + n[1] * SUN[1] + n[2] * SUN[2]) / l).max(0.0)
}

/// Soft step of a box of half size `h` around 0 at coordinate `x`, blurred over `fp`.
#[inline]
fn band(x: f64, h: f64, fp: f64) -> f64 {
    let e = 0.5 * fp.max(1e-4);
    (((h - x.abs()) / e) * 0.5 + 0.5).clamp(0.0, 1.0)
}

/// Grey value (0..255) of a surface point.
///
/// `tex`: the interpolated texture coordinates, `n`: world normal (unit), `fp`: the pixel
/// footprint in metres at that depth.
pub fn shade(kind: &SurfaceKind, cars: &[&CarModel], tex: [f64; 3], n: [f64; 3], fp: f64) -> f64 {
    let light = 0.5 + 0.55 * lambert(n);
    let v = match kind {
        SurfaceKind::Road => road(tex[0], tex[1], fp),
        SurfaceKind::Motorway => motorway(tex[0], tex[1], fp),
        SurfaceKind::Kerb => {
            let joint = band(ffract(tex[0] / 0.9) - 0.5, 0.47, fp / 0.9);
            0.55 * (0.85 + 0.15 * joint) + fbm2([tex[0], tex[1]], 0.2, fp, 7) * 0.1
        }
        SurfaceKind::Pavement => {
            let a = ffract(tex[0] / 0.6) - 0.5;
            let bb = ffract(tex[1] / 0.6) - 0.5;
            let slab = band(a, 0.47, fp / 0.6) * band(bb, 0.47, fp / 0.6);
            let tint = hash01(
                ffloor(tex[0] / 0.6) as i64,
                ffloor(tex[1] / 0.6) as i64,
                3,
                11,
            );
            0.5 + 0.06 * tint + 0.08 * slab + fbm2([tex[0], tex[1]], 0.3, fp, 5) * 0.12
        }
        SurfaceKind::Grass => 0.34 + fbm2([tex[0], tex[1]], 1.5, fp, 9) * 0.35,
        SurfaceKind::Facade(style) => facade(style, tex[0], tex[1], fp),
        SurfaceKind::Wall { albedo } => {
            *albedo as f64 * (0.92 + fbm2([tex[0], tex[1]], 0.8, fp, 13) * 0.3)
                - 0.1 * band(tex[1] - 0.1, 0.1, fp)
        }
        SurfaceKind::Pole => 0.45 + 0.05 * (tex[1] * 3.0).sin(),
        SurfaceKind::Sign => {
            let border = 1.0 - band(tex[0], 0.28, fp) * band(tex[1], 0.28, fp);
            let arrow = band(tex[0], 0.05, fp) * band(tex[1], 0.18, fp);
            0.15 + 0.75 * (1.0 - border) * (1.0 - arrow) + 0.05 * border
        }
        SurfaceKind::Trunk => 0.22 + fbm2([tex[0] * 3.0, tex[1]], 0.3, fp, 17) * 0.2,
        SurfaceKind::Crown => {
            let leaf = value_noise3([tex[0] / 0.25, tex[1] / 0.25, tex[2] / 0.25], 19);
            let w = detail(0.25, fp);
            0.26 + w * 0.22 * (leaf - 0.5)
                + 0.1 * (value_noise3([tex[0], tex[1], tex[2]], 23) - 0.5)
        }
        SurfaceKind::Car(i) => {
            return match cars[*i] {
                CarModel::Procedural(v) => car(v, tex, n, fp),
                CarModel::Cad(c) => cad_car(c.albedo, c.half_extents, tex, n, fp),
            };
        }
    };
    (v * light * 255.0).clamp(0.0, 255.0)
}

fn road(lat: f64, s: f64, fp: f64) -> f64 {
    let mut v = 0.33 + fbm2([lat, s], 0.5, fp, 1) * 0.12;
    // Patches of repair.
    v += 0.04 * (value_noise2([lat / 3.0, s / 5.0], 2) - 0.5);
    // Dashed centre line: 3 m dash, 6 m gap, 12 cm wide.
    let dash = band((ffract(s / 9.0)) * 9.0 - 1.5, 1.5, fp);
    let centre = band(lat, 0.06, fp) * dash;
    // Solid edge lines 0.3 m from the kerbs... only on the carriageway side of parking.
    let edge = band(lat.abs() - (super::world::ROAD_HALF - 2.3), 0.06, fp);
    // Parking bay ticks every 5.5 m.
    let tick = band(lat.abs() - (super::world::ROAD_HALF - 1.2), 1.1, fp)
        * band(ffract(s / 5.5) - 0.5, 0.5 - 0.07 / 5.5, fp / 5.5).mul_add(-1.0, 1.0);
    let paint = centre.max(edge).max(tick * 0.8);
    v * (1.0 - paint) + 0.8 * paint
}

/// Motorway asphalt: solid lines at the median strip and at the hard shoulder, dashed lines
/// (6 m dash, 12 m gap, 15 cm) between the lanes, lateral positions from [`crate::highway`].
fn motorway(lat: f64, s: f64, fp: f64) -> f64 {
    use crate::highway::{LANE, LANES, MEDIAN_HALF, STRIP};
    let mut v = 0.33 + fbm2([lat, s], 0.5, fp, 1) * 0.12;
    v += 0.04 * (value_noise2([lat / 3.0, s / 7.0], 2) - 0.5);
    let a = lat.abs();
    let inner = MEDIAN_HALF + STRIP;
    let mut paint = band(a - inner, 0.1, fp).max(band(a - (inner + LANES as f64 * LANE), 0.12, fp));
    let dash = band(ffract(s / 18.0) * 18.0 - 3.0, 3.0, fp);
    for k in 1..LANES {
        paint = paint.max(band(a - (inner + k as f64 * LANE), 0.075, fp) * dash);
    }
    v * (1.0 - paint) + 0.8 * paint
}

fn facade(st: &FacadeStyle, u: f64, h: f64, fp: f64) -> f64 {
    let bay = st.bay as f64;
    let storey = st.storey as f64;
    let (ww, wh) = (st.window[0] as f64, st.window[1] as f64);
    let mut wall = st.albedo as f64;
    if st.brick && detail(0.15, fp) > 0.0 {
        let row = ffloor(h / 0.075);
        let shift = if row as i64 % 2 == 0 { 0.0 } else { 0.11 };
        let bu = ffract((u + shift) / 0.22) - 0.5;
        let bv = ffract(h / 0.075) - 0.5;
        let mortar = 1.0 - band(bu, 0.45, fp / 0.22) * band(bv, 0.4, fp / 0.075);
        let tint = hash01(ffloor((u + shift) / 0.22) as i64, row as i64, 5, st.seed);
        wall *= 1.0 + detail(0.15, fp) * (0.08 * (tint - 0.5) - 0.12 * mortar);
    } else {
        wall *= 1.0 + fbm2([u, h], 1.2, fp, st.seed) * 0.25;
    }
    // Plinth and storey ledges.
    if h < 0.45 {
        wall *= 0.7;
    }
    let ledge = band(ffract(h / storey) * storey - 0.05, 0.06, fp);
    wall = wall * (1.0 - 0.3 * ledge) + 0.3 * ledge * 0.85;
    let floor = ffloor(h / storey);
    let in_bay = ffract(u / bay) * bay - bay / 2.0;
    let bay_i = ffloor(u / bay) as i64;
    let in_storey = ffract(h / storey) * storey - storey * 0.55;
    if floor == 0.0 && st.shop {
        // Shop window with a frame, a fascia above.
        let glass =
            band(in_storey + 0.15 * storey, 0.32 * storey, fp) * band(in_bay, bay * 0.42, fp);
        let fascia = band(h - storey * 0.88, 0.18, fp);
        let refl = 0.18 + 0.12 * value_noise2([u * 0.7, h * 0.5], st.seed);
        return (wall * (1.0 - glass) + refl * glass) * (1.0 - fascia) + 0.2 * fascia;
    }
    if floor == 0.0 && bay_i % 5 == 2 {
        // Door.
        let door = band(h - 1.05, 1.05, fp) * band(in_bay, 0.55, fp);
        let frame = band(h - 1.1, 1.1, fp) * band(in_bay, 0.62, fp) - door;
        return wall * (1.0 - door - frame) + 0.16 * door + 0.75 * frame;
    }
    let frame = band(in_bay, ww / 2.0 + 0.08, fp) * band(in_storey, wh / 2.0 + 0.08, fp);
    let glass = band(in_bay, ww / 2.0, fp) * band(in_storey, wh / 2.0, fp);
    let mullion = band(in_bay, 0.035, fp).max(band(in_storey - wh * 0.2, 0.03, fp));
    let lit = hash01(bay_i, floor as i64, 1, st.seed);
    let pane = 0.1 + 0.25 * lit + 0.05 * value_noise2([u * 1.5, h * 1.5], st.seed + 1);
    let glass_v = pane * (1.0 - mullion) + 0.78 * mullion;
    let sill = band(in_storey + wh / 2.0 + 0.1, 0.05, fp) * band(in_bay, ww / 2.0 + 0.15, fp);
    let framed = wall * (1.0 - frame) + 0.82 * (frame - glass) + glass_v * glass;
    framed * (1.0 - sill) + 0.9 * sill
}

/// Rough material of a CAD car point from its height alone (CAD meshes carry no materials):
/// the greenhouse band (glass) where the surface is not roof-like, the bottom band (tyres,
/// underbody), paint elsewhere.
pub fn cad_material(half: [f64; 3], p: [f64; 3], n_world: [f64; 3]) -> Material {
    // Height above the ground as a fraction of the car's height (object y down).
    let h = (half[1] - p[1]) / (2.0 * half[1]).max(1e-6);
    if h > 0.62 && h < 0.94 && n_world[1].abs() < 0.8 {
        Material::Window
    } else if h < 0.2 {
        Material::Tyre
    } else {
        Material::Paint
    }
}

/// A CAD car: paint with the procedural car's lighting and fine noise (ORB needs texture),
/// dark glass and a dark bottom band (see [`cad_material`]).
fn cad_car(albedo: f64, half: [f64; 3], p: [f64; 3], n: [f64; 3], fp: f64) -> f64 {
    let lam = lambert(n);
    let sky = (-n[1]).max(0.0);
    let g = match cad_material(half, p, n) {
        Material::Window => {
            0.07 + 0.25 * sky
                + 0.05 * lam
                + 0.04 * (value_noise2([p[0] * 1.3, p[1] * 2.0], 37) - 0.5)
        }
        Material::Tyre => 0.07 + 0.05 * lam + fbm2([p[0], p[2]], 0.3, fp, 41) * 0.03,
        _ => {
            let base = albedo * (0.42 + 0.55 * lam) + 0.1 * sky * sky;
            base + fbm2([p[0] * 0.9 + p[2], p[1] + p[2] * 0.7], 0.4, fp, 31) * 0.04
        }
    };
    (g * 255.0).clamp(0.0, 255.0)
}

fn car(v: &Vehicle, p: [f64; 3], n: [f64; 3], fp: f64) -> f64 {
    let lam = lambert(n);
    let sky = (-n[1]).max(0.0); // how much the surface faces up (y is down)
    let albedo = v.params().albedo;
    let g = match v.material(p) {
        Material::Paint => {
            let base = albedo * (0.42 + 0.55 * lam) + 0.1 * sky * sky;
            base + fbm2([p[0] * 0.9 + p[2], p[1] + p[2] * 0.7], 0.4, fp, 31) * 0.025
        }
        Material::Window => {
            0.07 + 0.25 * sky
                + 0.05 * lam
                + 0.04 * (value_noise2([p[0] * 1.3, p[1] * 2.0], 37) - 0.5)
        }
        Material::Tyre => 0.07 + 0.05 * lam,
        Material::Rim => {
            let a = (p[1]).atan2(p[0]);
            0.45 + 0.25 * lam + 0.08 * (a * 5.0).sin()
        }
        Material::HeadLight => 0.85,
        Material::TailLight => 0.28 + 0.1 * lam,
        Material::Trim => 0.09 + 0.06 * lam,
    };
    (g * 255.0).clamp(0.0, 255.0)
}
