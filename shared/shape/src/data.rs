//! Training data: the procedural vehicle family (`nfslam-sim`) or a directory of user meshes.
//!
//! Both give DeepSDF-style samples in each shape's normalized frame (unit sphere): 45 % near
//! the surface with Gaussian offsets of sigma 0.05, 45 % with sigma 0.0158, 10 % uniform in the
//! unit ball.
//!
//! **User meshes** (`.obj` / `.ply`, read by `nfslam-mesh`): normalized with the bounding-box
//! centre as origin and `scale = 1.05 * max |v - centre|` (the same 5 % margin as the procedural
//! family). |SDF| is the distance to the nearest of 200 000 area-uniform surface samples (k-d
//! tree; error below the sample spacing, about 0.4 % of the object size). The sign comes from
//! [`nfslam_mesh::Mesh::contains_by_ray_parity`]: three rays in fixed irrational directions, and
//! the point is inside when at least two of them cross the surface an odd number of times. For a
//! watertight mesh this is exact; for a mesh with small holes or cracks a ray through the hole
//! is outvoted by the other two; a mesh that is open on a large scale (e.g. a car body without
//! its underside) gets the majority answer, which may classify the cavity as outside: close
//! such meshes before training.

use crate::train::ShapeSamples;
use nfslam_mesh::{Mesh, MeshError};
use nfslam_sim::vehicle::{Split, Vehicle, VehicleParams, split_seeds};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

/// Samples of the first `n_shapes` shapes of a split of the procedural family.
pub fn procedural_samples(
    split: Split,
    n_shapes: usize,
    samples: usize,
    seed: u64,
) -> Vec<ShapeSamples> {
    split_seeds(split, n_shapes)
        .into_iter()
        .map(|s| procedural_shape_samples(s, samples, seed))
        .collect()
}

/// Samples of one procedural shape.
pub fn procedural_shape_samples(shape_seed: u64, samples: usize, seed: u64) -> ShapeSamples {
    let v = Vehicle::new(VehicleParams::sample(shape_seed));
    let s = v.training_samples(samples, seed ^ shape_seed);
    ShapeSamples {
        points: s.iter().map(|p| p.0).collect(),
        sdf: s.iter().map(|p| p.1).collect(),
    }
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random(), rng.random());
    (-2.0 * (1.0 - u1).ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// Normalization of a user mesh: (centre, scale), see the module docs.
pub fn mesh_normalization(mesh: &Mesh) -> ([f64; 3], f64) {
    let (lo, hi) = mesh.bounds();
    let c = [
        (lo[0] + hi[0]) / 2.0,
        (lo[1] + hi[1]) / 2.0,
        (lo[2] + hi[2]) / 2.0,
    ];
    let r = mesh
        .vertices
        .iter()
        .map(|v| ((v[0] - c[0]).powi(2) + (v[1] - c[1]).powi(2) + (v[2] - c[2]).powi(2)).sqrt())
        .fold(0.0, f64::max);
    (c, 1.05 * r.max(1e-12))
}

/// Training samples of one user mesh (see the module docs for the inside/outside rule).
pub fn mesh_samples(mesh: &Mesh, samples: usize, seed: u64) -> ShapeSamples {
    let (c, scale) = mesh_normalization(mesh);
    let mut m = mesh.clone();
    for v in &mut m.vertices {
        for k in 0..3 {
            v[k] = (v[k] - c[k]) / scale;
        }
    }
    let dense = m.sample_surface(200_000, seed ^ 0xd15e);
    let n_uniform = samples / 10;
    let near = m.sample_surface(samples - n_uniform, seed ^ 0x7a11);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5a3b);
    let mut points = Vec::with_capacity(samples);
    for (i, p) in near.iter().enumerate() {
        let sigma = if i % 2 == 0 { 0.05 } else { 0.0158 };
        points.push([
            p[0] + sigma * gauss(&mut rng),
            p[1] + sigma * gauss(&mut rng),
            p[2] + sigma * gauss(&mut rng),
        ]);
    }
    while points.len() < samples {
        let q = [
            rng.random::<f64>() * 2.0 - 1.0,
            rng.random::<f64>() * 2.0 - 1.0,
            rng.random::<f64>() * 2.0 - 1.0,
        ];
        if q[0] * q[0] + q[1] * q[1] + q[2] * q[2] <= 1.0 {
            points.push(q);
        }
    }
    let d2 = nfslam_mesh::nearest_sq_distances(&points, &dense);
    let sdf = points
        .iter()
        .zip(&d2)
        .map(|(p, d)| {
            if m.contains_by_ray_parity(*p) {
                -d.sqrt()
            } else {
                d.sqrt()
            }
        })
        .collect();
    ShapeSamples { points, sdf }
}

/// All `.obj` / `.ply` files of a directory, sorted by name (deterministic order).
pub fn mesh_files(dir: &Path) -> Result<Vec<PathBuf>, MeshError> {
    let rd = std::fs::read_dir(dir).map_err(|e| MeshError::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            matches!(
                p.extension()
                    .and_then(|e| e.to_str())
                    .map(|e| e.to_ascii_lowercase())
                    .as_deref(),
                Some("obj") | Some("ply")
            )
        })
        .collect();
    out.sort();
    Ok(out)
}
