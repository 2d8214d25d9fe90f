//! The motorway world of the `highway` preset: a straight multi-lane dual carriageway with
//! sparse structure near the road and most of the scene far away, the case where stereo
//! depth is least accurate (KITTI 01-like).
//!
//! Cross-section from the centreline (the median), each side: a concrete median barrier,
//! 0.5 m hard strip, three 3.75 m lanes (dashed lines between them), a 2.5 m hard shoulder,
//! a guard rail on posts every 4 m, then grass verges. Along the verges: a few isolated trees
//! (18-28 m out), tree lines and woods 35-90 m out, occasional buildings 50-100 m out and a
//! sign every few hundred metres. No parked cars.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::raster::MeshObject;
use crate::trajectory::PATH_STEP;
use crate::world::{Builder, FacadeStyle, SurfaceKind, crown, prism};

/// Half width of the median (barrier in its middle), metres.
pub const MEDIAN_HALF: f64 = 0.75;
/// Hard strip between the median and the first lane, metres.
pub const STRIP: f64 = 0.5;
/// Lane width, metres.
pub const LANE: f64 = 3.75;
/// Lanes per carriageway.
pub const LANES: usize = 3;
/// Hard shoulder width, metres.
pub const SHOULDER: f64 = 2.5;
/// Distance from the centreline to the outer edge of the paved carriageway, metres.
pub const PAVED_HALF: f64 = MEDIAN_HALF + STRIP + LANES as f64 * LANE + SHOULDER;

/// Builds the motorway along the builder's path.
pub(crate) fn build(b: &mut Builder, rng: &mut ChaCha8Rng) {
    carriageway(b);
    median_barrier(b);
    for side in [1.0, -1.0] {
        guard_rail(b, side);
        trees(b, rng, side);
        buildings(b, rng, side);
        signs(b, rng, side);
    }
}

/// Ground point at path sample `k`, `lat` metres right of the centreline, `up` above it.
fn at(b: &Builder, k: usize, lat: f64, up: f64) -> [f64; 3] {
    let p = b.path.points[k];
    let r = b.path.right(k);
    [p[0] + lat * r[0], p[1] - up, p[2] + lat * r[1]]
}

/// Asphalt (with the lane markings) and grass verges, as ribbons in chunks of 10 m.
fn carriageway(b: &mut Builder) {
    let n = b.path.points.len();
    let road_s = b.surface(SurfaceKind::Motorway);
    let grass_s = b.surface(SurfaceKind::Grass);
    let up = [0.0, -1.0, 0.0];
    let chunk = (10.0 / PATH_STEP) as usize;
    let mut i0 = 0;
    while i0 + 1 < n {
        let i1 = (i0 + chunk).min(n - 1);
        let mut road = MeshObject::new(road_s);
        let mut grass = MeshObject::new(grass_s);
        for i in i0..i1 {
            let (s0, s1) = (i as f64 * PATH_STEP, (i + 1) as f64 * PATH_STEP);
            let quad = |o: &mut MeshObject, l0: f64, l1: f64| {
                let a = o.vertex(at(b, i, l0, 0.0), up, [l0, s0, 0.0]);
                let bb = o.vertex(at(b, i, l1, 0.0), up, [l1, s0, 0.0]);
                let c = o.vertex(at(b, i + 1, l1, 0.0), up, [l1, s1, 0.0]);
                let d = o.vertex(at(b, i + 1, l0, 0.0), up, [l0, s1, 0.0]);
                o.quad(a, bb, c, d);
            };
            quad(&mut road, -PAVED_HALF, PAVED_HALF);
            for side in [1.0, -1.0] {
                quad(&mut grass, side * PAVED_HALF, side * (PAVED_HALF + 90.0));
            }
        }
        b.push(road);
        b.push(grass);
        i0 = i1;
    }
}

/// A vertical wall along the path between `lat` offsets, `h0..h1` above the ground, facing
/// `normal_side` (+1: towards +lat).
fn wall_along(b: &mut Builder, o: &mut MeshObject, lat: f64, h0: f64, h1: f64, side: f64) {
    let n = b.path.points.len();
    for k in 0..n - 1 {
        let r0 = b.path.right(k);
        let r1 = b.path.right(k + 1);
        let n0 = [side * r0[0], 0.0, side * r0[1]];
        let n1 = [side * r1[0], 0.0, side * r1[1]];
        let (s0, s1) = (k as f64 * PATH_STEP, (k + 1) as f64 * PATH_STEP);
        let a = o.vertex(at(b, k, lat, h0), n0, [s0, h0, 0.0]);
        let bb = o.vertex(at(b, k + 1, lat, h0), n1, [s1, h0, 0.0]);
        let c = o.vertex(at(b, k + 1, lat, h1), n1, [s1, h1, 0.0]);
        let d = o.vertex(at(b, k, lat, h1), n0, [s0, h1, 0.0]);
        o.quad(a, bb, c, d);
    }
}

/// The concrete barrier in the median: 0.8 m high, 0.5 m wide, both faces.
fn median_barrier(b: &mut Builder) {
    let s = b.surface(SurfaceKind::Wall { albedo: 0.62 });
    let mut o = MeshObject::new(s);
    wall_along(b, &mut o, 0.25, 0.0, 0.8, 1.0);
    wall_along(b, &mut o, -0.25, 0.0, 0.8, -1.0);
    b.push(o);
}

/// Guard rail on one side: a 0.3 m steel band 0.45-0.75 m up, on posts every 4 m.
fn guard_rail(b: &mut Builder, side: f64) {
    let lat = side * (PAVED_HALF + 0.4);
    let band = b.surface(SurfaceKind::Wall { albedo: 0.7 });
    let mut o = MeshObject::new(band);
    wall_along(b, &mut o, lat, 0.45, 0.75, -side);
    b.push(o);
    let post_s = b.surface(SurfaceKind::Pole);
    let n = b.path.points.len();
    let step = (4.0 / PATH_STEP) as usize;
    let mut o = MeshObject::new(post_s);
    for k in (0..n).step_by(step.max(1)) {
        prism(&mut o, at(b, k, lat + side * 0.12, 0.0), 0.07, 0.75, 6);
    }
    b.push(o);
}

/// A tree: trunk and lumpy crown, standing on the ground at `g`.
fn tree(b: &mut Builder, rng: &mut ChaCha8Rng, g: [f64; 3], scale: f64) {
    let trunk_s = b.surface(SurfaceKind::Trunk);
    let crown_s = b.surface(SurfaceKind::Crown);
    let h = rng.random_range(2.5..4.5) * scale;
    let r = rng.random_range(1.6..3.0) * scale;
    let mut o = MeshObject::new(trunk_s);
    prism(
        &mut o,
        g,
        rng.random_range(0.15..0.3) * scale,
        h + 0.5 * r,
        7,
    );
    b.push(o);
    let mut c = MeshObject::new(crown_s);
    crown(&mut c, [g[0], g[1] - h - 0.7 * r, g[2]], r, rng.random());
    b.push(c);
}

/// Isolated trees near the verge and tree lines / woods farther out on one side.
fn trees(b: &mut Builder, rng: &mut ChaCha8Rng, side: f64) {
    let len = b.path.length();
    // Isolated trees: one every 25-70 m, 18-28 m out.
    let mut s = rng.random_range(5.0..40.0f64);
    while s < len {
        let (g, _) = b.path.at(s, side * rng.random_range(18.0..28.0));
        tree(b, rng, g, 1.0);
        s += rng.random_range(25.0..70.0);
    }
    // Tree lines: stretches of 40-200 m with a tree every 5-12 m, 35-90 m out, with gaps.
    let mut s = rng.random_range(0.0..60.0f64);
    while s < len {
        let stretch = rng.random_range(40.0..200.0);
        let base = rng.random_range(35.0..80.0);
        let end = (s + stretch).min(len);
        let mut t = s;
        while t < end {
            let lat = side * (base + rng.random_range(0.0..10.0));
            let (g, _) = b.path.at(t, lat);
            let scale = rng.random_range(1.0..1.6);
            tree(b, rng, g, scale);
            t += rng.random_range(5.0..12.0);
        }
        s = end + rng.random_range(20.0..120.0);
    }
}

/// Occasional buildings far from the road (farms, warehouses): a façade facing the road.
fn buildings(b: &mut Builder, rng: &mut ChaCha8Rng, side: f64) {
    let n = b.path.points.len();
    let mut k = (rng.random_range(50.0..250.0) / PATH_STEP) as usize;
    while k + 2 < n {
        let width = rng.random_range(20.0..60.0f64);
        let k1 = (k + (width / PATH_STEP) as usize).min(n - 1);
        let off = rng.random_range(50.0..100.0);
        let height = rng.random_range(6.0..18.0);
        let style = FacadeStyle {
            albedo: rng.random_range(0.35..0.8),
            bay: rng.random_range(3.0..5.0),
            storey: rng.random_range(3.0..4.5),
            window: [rng.random_range(1.0..2.0), rng.random_range(1.0..1.8)],
            brick: rng.random::<f64>() < 0.3,
            shop: false,
            seed: rng.random(),
        };
        let fs = b.surface(SurfaceKind::Facade(style));
        let mut f = MeshObject::new(fs);
        for j in k..k1 {
            let nrm = |j: usize| {
                let r = b.path.right(j);
                [-side * r[0], 0.0, -side * r[1]]
            };
            let (u0, u1) = ((j - k) as f64 * PATH_STEP, (j + 1 - k) as f64 * PATH_STEP);
            let a = f.vertex(at(b, j, side * off, 0.0), nrm(j), [u0, 0.0, 0.0]);
            let bb = f.vertex(at(b, j + 1, side * off, 0.0), nrm(j + 1), [u1, 0.0, 0.0]);
            let c = f.vertex(
                at(b, j + 1, side * off, height),
                nrm(j + 1),
                [u1, height, 0.0],
            );
            let d = f.vertex(at(b, j, side * off, height), nrm(j), [u0, height, 0.0]);
            f.quad(a, bb, c, d);
        }
        b.push(f);
        k = k1 + (rng.random_range(150.0..400.0) / PATH_STEP) as usize;
    }
}

/// A direction sign every 250-600 m: a 3 x 2 m plate on two posts beyond the guard rail.
fn signs(b: &mut Builder, rng: &mut ChaCha8Rng, side: f64) {
    let len = b.path.length();
    let pole_s = b.surface(SurfaceKind::Pole);
    let sign_s = b.surface(SurfaceKind::Sign);
    let mut s = rng.random_range(50.0..300.0f64);
    while s < len {
        let lat = side * (PAVED_HALF + 2.0);
        let (g, t) = b.path.at(s, lat);
        let r = [t[1], 0.0, -t[0]];
        let mut o = MeshObject::new(pole_s);
        for d in [-1.3, 1.3] {
            prism(
                &mut o,
                [g[0] + d * r[0], g[1], g[2] + d * r[2]],
                0.1,
                4.5,
                8,
            );
        }
        b.push(o);
        // The plate faces the traffic on its side (towards -t for the right carriageway).
        let f = if side > 0.0 { -1.0 } else { 1.0 };
        let nrm = [f * t[0], 0.0, f * t[1]];
        let c = [g[0] + nrm[0] * 0.12, g[1] - 3.5, g[2] + nrm[2] * 0.12];
        let mut p = MeshObject::new(sign_s);
        // Sign texture coordinates are metres from the plate centre over a +-0.33 m design;
        // scale them so the design fills the plate.
        let (hw, hh) = (1.5, 1.0);
        let corner = |a: f64, bb: f64| [c[0] + a * r[0], c[1] - bb, c[2] + a * r[2]];
        let tc = |a: f64, bb: f64| [a * 0.33 / hw, bb * 0.33 / hh, 0.0];
        let v0 = p.vertex(corner(-hw, -hh), nrm, tc(-hw, -hh));
        let v1 = p.vertex(corner(hw, -hh), nrm, tc(hw, -hh));
        let v2 = p.vertex(corner(hw, hh), nrm, tc(hw, hh));
        let v3 = p.vertex(corner(-hw, hh), nrm, tc(-hw, hh));
        p.quad(v0, v1, v2, v3);
        b.push(p);
        s += rng.random_range(250.0..600.0);
    }
}
