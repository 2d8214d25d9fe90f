//! A synthetic street of 3D points with ORB-like descriptors, observed by a stereo camera along
//! a known trajectory: the tracker's test and benchmark input until the rendered world
//! (`nfslam-sim`) and the ORB front-end feed it real features.
//!
//! Points are visible up to 50 m. Model: each point has a physical size; it is "detected" at the pyramid level whose scale
//! matches its apparent size (`level = floor(log_1.2(fx size / depth / 12 px))`, undetected outside levels 0-7), which is the
//! scale model ORB-SLAM2's `PredictScale` assumes. Observations get Gaussian pixel noise scaled
//! by the level, a few flipped descriptor bits, random dropouts, and clutter features with
//! random descriptors (outliers).

use nalgebra::{Point3, Vector3};
use nfslam_geometry::{Se3, StereoCamera};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::frame::{Descriptor, FrameObservation, Keypoint};
use crate::graph::solver::Graph;
use crate::graph::stereo::StereoFactor;
use crate::graph::{Factor, Robust, Values};
use nalgebra::Vector6;
use nfslam_geometry::CHI2_STEREO_95;
use nfslam_geometry::lie::se3_exp;

/// Points of a synthetic street.
#[derive(Clone, Debug)]
pub struct SyntheticWorld {
    /// World positions.
    pub points: Vec<Vector3<f64>>,
    /// Physical sizes in metres (drive the detection level).
    pub sizes: Vec<f64>,
    /// Descriptors.
    pub descriptors: Vec<Descriptor>,
    /// Keypoint orientation of each point, degrees.
    pub angles: Vec<f32>,
    /// Detector response of each point (stable, so the strongest features persist).
    pub responses: Vec<f32>,
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn random_descriptor(rng: &mut ChaCha8Rng) -> Descriptor {
    let mut d = [0u8; 32];
    for b in d.iter_mut() {
        *b = rng.random();
    }
    d
}

/// Scatters `per_metre` points per metre of path: facades 3-10 m left and right of the camera,
/// a ground plane 1.65 m below it, and a few far points; `path_wc` are `T_world_camera`.
pub fn street_world(path_wc: &[Se3], per_metre: usize, seed: u64) -> SyntheticWorld {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut w = SyntheticWorld {
        points: Vec::new(),
        sizes: Vec::new(),
        descriptors: Vec::new(),
        angles: Vec::new(),
        responses: Vec::new(),
    };
    let mut travelled = 0.0;
    let mut next = 0.0;
    // Extend past the end so that the last frames still see points ahead.
    let mut poses: Vec<Se3> = path_wc.to_vec();
    if let (Some(&a), Some(&b)) = (path_wc.first(), path_wc.last()) {
        let _ = a;
        for k in 1..=60 {
            poses.push(b * Se3::translation(0.0, 0.0, k as f64));
        }
    }
    for i in 0..poses.len() {
        if i > 0 {
            travelled += (poses[i].translation.vector - poses[i - 1].translation.vector).norm();
        }
        while travelled >= next {
            next += 1.0;
            for _ in 0..per_metre {
                let kind: f64 = rng.random();
                let z = rng.random_range(-0.5..0.5);
                let pc = if kind < 0.4 {
                    let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
                    Vector3::new(
                        side * rng.random_range(3.0..10.0),
                        rng.random_range(-6.0..1.6),
                        z,
                    )
                } else if kind < 0.55 {
                    Vector3::new(rng.random_range(-12.0..12.0), 1.65, z)
                } else {
                    // Scattered structure 8-40 m around the path (seen through turns),
                    // off the road corridor.
                    let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                    let r: f64 = rng.random_range(8.0..40.0);
                    let (x, zz) = (r * a.cos(), r * a.sin());
                    let x = if x.abs() < 3.0 {
                        x.signum() * 3.0 + x
                    } else {
                        x
                    };
                    Vector3::new(x, rng.random_range(-8.0..1.6), zz)
                };
                w.points.push((poses[i] * Point3::from(pc)).coords);
                w.sizes.push(rng.random_range(0.2..1.5));
                w.descriptors.push(random_descriptor(&mut rng));
                w.angles.push(rng.random_range(0.0..360.0));
                w.responses.push(rng.random_range(0.2..1.0));
            }
        }
    }
    w
}

/// Observation noise of [`observe`].
#[derive(Clone, Copy, Debug)]
pub struct ObservationNoise {
    /// Pixel noise std at level 0 (scaled by 1.2^level).
    pub pixel_sigma: f64,
    /// Flipped descriptor bits per observation (uniform in 0..=max).
    pub max_bit_flips: u32,
    /// Probability that a visible point is not detected.
    pub dropout: f64,
    /// Clutter features (random descriptor, random place) as a fraction of the detections.
    pub clutter: f64,
    /// Keep at most this many features (a random subset).
    pub max_features: usize,
}

impl Default for ObservationNoise {
    fn default() -> Self {
        Self {
            pixel_sigma: 0.3,
            max_bit_flips: 8,
            dropout: 0.1,
            clutter: 0.05,
            max_features: 2000,
        }
    }
}

/// The features a stereo camera at `t_wc` sees of the world (seeded by `seed` and the frame id).
pub fn observe(
    world: &SyntheticWorld,
    cam: &StereoCamera,
    t_wc: &Se3,
    frame_id: u64,
    noise: &ObservationNoise,
    seed: u64,
) -> FrameObservation {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ frame_id.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let t_cw = t_wc.inverse();
    let mut kps = Vec::new();
    for (i, p) in world.points.iter().enumerate() {
        let pc = (t_cw * Point3::from(*p)).coords;
        if pc.z < 1.0 || pc.z > 50.0 {
            continue;
        }
        let Some(z) = cam.project(&pc) else { continue };
        if !cam.contains(z.u_left, z.v) || rng.random::<f64>() < noise.dropout {
            continue;
        }
        let apparent = cam.fx * world.sizes[i] / pc.z;
        // Detectable only while the apparent size fits the 8-level pyramid.
        let level = ((apparent / 12.0).ln() / 1.2f64.ln()).floor();
        if !(0.0..8.0).contains(&level) {
            continue;
        }
        let level = level as u8;
        let s = noise.pixel_sigma * 1.2f64.powi(level as i32);
        let u = z.u_left + s * gauss(&mut rng);
        let v = z.v + s * gauss(&mut rng);
        let ur = z.u_right + s * gauss(&mut rng);
        let (u_right, depth) = if u - ur > 0.5 && ur >= 0.0 {
            (ur as f32, (cam.bf() / (u - ur)) as f32)
        } else {
            (-1.0, -1.0)
        };
        if !cam.contains(u, v) {
            continue;
        }
        let mut d = world.descriptors[i];
        for _ in 0..rng.random_range(0..=noise.max_bit_flips) {
            let bit = rng.random_range(0..256usize);
            d[bit / 8] ^= 1 << (bit % 8);
        }
        kps.push(Keypoint {
            x: u as f32,
            y: v as f32,
            octave: level,
            angle: (world.angles[i] + 2.0 * gauss(&mut rng) as f32).rem_euclid(360.0),
            response: world.responses[i] * (1.0 + 0.1 * gauss(&mut rng) as f32),
            descriptor: d,
            u_right,
            depth,
            instance: 0,
        });
    }
    let n_clutter = (kps.len() as f64 * noise.clutter) as usize;
    for _ in 0..n_clutter {
        let u = rng.random_range(0.0..cam.width as f64 - 1.0);
        let v = rng.random_range(0.0..cam.height as f64 - 1.0);
        let disp = rng.random_range(1.0..60.0);
        kps.push(Keypoint {
            x: u as f32,
            y: v as f32,
            octave: rng.random_range(0..8u8),
            angle: rng.random_range(0.0..360.0),
            response: rng.random_range(0.0..1.0),
            descriptor: random_descriptor(&mut rng),
            u_right: if u - disp >= 0.0 {
                (u - disp) as f32
            } else {
                -1.0
            },
            depth: if u - disp >= 0.0 {
                (cam.bf() / disp) as f32
            } else {
                -1.0
            },
            instance: 0,
        });
    }
    // Strongest responses first, then a row-major order like a detector's output.
    kps.sort_by(|a, b| b.response.total_cmp(&a.response));
    kps.truncate(noise.max_features);
    kps.sort_by(|a, b| a.y.total_cmp(&b.y).then(a.x.total_cmp(&b.x)));
    FrameObservation {
        frame_id,
        stamp_ns: frame_id * 100_000_000,
        keypoints: kps,
    }
}

/// A bundle-adjustment problem with known truth: `n_kf` keyframes 1 m apart along +z (the
/// first two fixed), `n_pts` points in a street-like box, stereo observations with +-0.3 px
/// noise, at most `max_obs_per_kf` per keyframe; poses (except the fixed) and points perturbed.
/// Returns (truth, graph).
pub fn ba_problem(n_kf: usize, n_pts: usize, max_obs_per_kf: usize, seed: u64) -> (Values, Graph) {
    let cam = StereoCamera::kitti_00();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let poses: Vec<Se3> = (0..n_kf)
        .map(|i| {
            let t_wc = se3_exp(&Vector6::new(0.0, 0.02 * i as f64, 0.0, 0.0, 0.0, i as f64));
            t_wc.inverse()
        })
        .collect();
    let points: Vec<Vector3<f64>> = (0..n_pts)
        .map(|_| {
            Vector3::new(
                rng.random_range(-12.0..12.0),
                rng.random_range(-4.0..1.5),
                rng.random_range(6.0..45.0),
            )
        })
        .collect();
    let truth = Values {
        poses: poses.clone(),
        points: points.clone(),
    };
    let mut noisy = truth.clone();
    for (i, p) in noisy.poses.iter_mut().enumerate() {
        if i >= 2 {
            let d = Vector6::from_fn(|k, _| {
                rng.random_range(-1.0..1.0) * if k < 3 { 0.005 } else { 0.1 }
            });
            *p = se3_exp(&d) * *p;
        }
    }
    for p in noisy.points.iter_mut() {
        *p += Vector3::from_fn(|_, _| rng.random_range(-0.3..0.3));
    }
    let mut g = Graph::new(noisy);
    g.fixed_poses[0] = true;
    g.fixed_poses[1] = true;
    for (i, t) in poses.iter().enumerate() {
        // Each keyframe keeps at most `max_obs_per_kf` observations (a random subset, like a
        // detector's feature budget).
        let mut order: Vec<usize> = (0..points.len()).collect();
        for k in (1..order.len()).rev() {
            order.swap(k, rng.random_range(0..=k));
        }
        let mut kept = 0;
        for j in order {
            if kept >= max_obs_per_kf {
                break;
            }
            let x = &points[j];
            let pc = (t * Point3::from(*x)).coords;
            let Some(mut z) = cam.project(&pc) else {
                continue;
            };
            if !cam.contains(z.u_left, z.v) || z.u_right < 0.0 {
                continue;
            }
            z.u_left += rng.random_range(-0.3..0.3);
            z.v += rng.random_range(-0.3..0.3);
            z.u_right += rng.random_range(-0.3..0.3);
            let f: Box<dyn Factor> = Box::new(StereoFactor::new(
                i,
                j,
                cam,
                z,
                1.0,
                Robust::Huber(CHI2_STEREO_95.sqrt()),
            ));
            g.add_factor(f);
            kept += 1;
        }
    }
    (truth, g)
}
