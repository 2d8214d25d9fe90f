//! Training data: the procedural vehicle family (`nfslam-sim`) or a directory of user meshes.
//!
//! Both give DeepSDF-style samples in each shape's normalized frame (unit sphere): 45 % near
//! the surface with Gaussian offsets of sigma 0.05, 45 % with sigma 0.0158, 10 % uniform in the
//! unit ball.
//!
//! **Car CAD meshes** ([`car_samples`], [`mesh_dir_samples`]): each mesh is prepared by
//! [`nfslam_mesh::prep::prepare_car`]: oriented into the object frame and scaled to metres
//! (automatic rules plus the overrides file), made solid by a voxel flood fill with closing
//! (interior parts dropped, holes bridged), its outer surface sampled. Normalized exactly like
//! the procedural family (`q = p / (1.05 |half extents|)`, origin at the tight box centre), so
//! the two mix in one training set. Near-surface points are drawn area-uniformly from the
//! outer surface; the SDF is [`nfslam_mesh::outer::OuterSurface::signed_distance`] (distance to
//! the outer surface samples, sign from their tangent planes near the surface and from the
//! solid farther away). A mesh that cannot be read or oriented, or could not be made solid, is
//! skipped with its name and why.
//!
//! **Generic meshes** ([`mesh_samples`]): normalized with the bounding-box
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
use nfslam_mesh::orient::OrientOverride;
use nfslam_mesh::overrides::Overrides;
use nfslam_mesh::prep::{ManifestEntry, PrepOptions, PreparedCar, prepare_car};
use nfslam_mesh::{Mesh, MeshError};
use nfslam_sim::vehicle::{Normalization, Split, Vehicle, VehicleParams, split_seeds};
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
    let points = perturbed_and_uniform(&near, samples, seed);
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

/// The sample points of the recipe: each surface point perturbed by N(0, 0.05^2) or
/// N(0, 0.0158^2) in turn, then uniform points in the unit ball up to `samples`
/// (deterministic for a seed).
fn perturbed_and_uniform(near: &[[f64; 3]], samples: usize, seed: u64) -> Vec<[f64; 3]> {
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
    points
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

/// The normalized frame of a prepared car (the procedural family's convention).
pub fn car_normalization(p: &PreparedCar) -> Normalization {
    let h = p.car.half_extents();
    Normalization {
        centre: [0.0; 3],
        scale: 1.05 * (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt(),
    }
}

/// DeepSDF-style training samples of a prepared car in its normalized frame (the recipe of
/// the module docs; deterministic for a seed).
pub fn car_samples(p: &PreparedCar, samples: usize, seed: u64) -> ShapeSamples {
    let norm = car_normalization(p);
    let n_uniform = samples / 10;
    let near: Vec<[f64; 3]> = p
        .surface_points(samples - n_uniform, seed ^ 0x7a11)
        .into_iter()
        .map(|q| norm.to_normalized(q))
        .collect();
    let points = perturbed_and_uniform(&near, samples, seed);
    let sdf = points
        .iter()
        .map(|q| p.outer.signed_distance(norm.to_object(*q)) / norm.scale)
        .collect();
    ShapeSamples { points, sdf }
}

/// Where real car meshes come from and how they are prepared.
#[derive(Clone, Debug, Default)]
pub struct MeshDirSpec {
    /// The directory (`.ply` / `.obj`, not recursive).
    pub dir: std::path::PathBuf,
    /// Overrides file instead of `DIR/orientation-overrides.csv` (merged with the shipped
    /// ones either way).
    pub overrides: Option<std::path::PathBuf>,
    /// Forward / up for meshes without an override (a directory's known axes).
    pub default: OrientOverride,
    /// At most this many meshes (in file-name order; 0 = all).
    pub limit: usize,
    /// Worker threads (the results do not depend on it).
    pub threads: usize,
}

/// The outcome of preparing one mesh file.
#[derive(Debug)]
pub enum Prepared<T> {
    /// Usable: the per-mesh result and its manifest entry.
    Used(T, ManifestEntry),
    /// Prepared but not usable (could not be made solid): the entry says why.
    NotSolid(ManifestEntry),
    /// Unreadable, empty, degenerate or excluded: the file and why.
    Skipped(String),
}

/// The overrides for a mesh directory: shipped, plus the explicit file or
/// `DIR/orientation-overrides.csv`.
pub fn dir_overrides(spec: &MeshDirSpec) -> anyhow::Result<Overrides> {
    Ok(match &spec.overrides {
        Some(f) => Overrides::shipped().merged(Overrides::read(f).map_err(anyhow::Error::msg)?),
        None => nfslam_mesh::prep::overrides_for_dir(&spec.dir).map_err(anyhow::Error::msg)?,
    })
}

/// Prepares every mesh of a directory and maps the usable ones through `f` (e.g. to training
/// samples or bench inputs) while the prepared car is alive; results in file-name order,
/// identical for any thread count. `progress(done, total)` after each file.
pub fn map_mesh_dir<T: Send>(
    spec: &MeshDirSpec,
    f: impl Fn(usize, &PreparedCar) -> T + Sync,
    progress: impl Fn(usize, usize) + Sync,
) -> anyhow::Result<Vec<Prepared<T>>> {
    let mut files = nfslam_mesh::prep::mesh_files(&spec.dir).map_err(anyhow::Error::msg)?;
    if spec.limit > 0 {
        files.truncate(spec.limit);
    }
    let overrides = dir_overrides(spec)?;
    let opts = PrepOptions {
        default: spec.default.clone(),
        ..Default::default()
    };
    let threads = spec.threads.max(1).min(files.len().max(1));
    let done = std::sync::atomic::AtomicUsize::new(0);
    let mut out: Vec<(usize, Prepared<T>)> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let (files, overrides, opts, f, done, progress) =
                    (&files, &overrides, &opts, &f, &done, &progress);
                sc.spawn(move || {
                    let mut res = Vec::new();
                    for i in (t..files.len()).step_by(threads) {
                        let r = match prepare_car(&files[i], overrides, opts) {
                            Ok(p) if p.entry.usable => {
                                let v = f(i, &p);
                                Prepared::Used(v, p.entry)
                            }
                            Ok(p) => Prepared::NotSolid(p.entry),
                            Err(e) => Prepared::Skipped(e),
                        };
                        res.push((i, r));
                        let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                        progress(d, files.len());
                    }
                    res
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("mesh preparation thread panicked"))
            .collect()
    });
    out.sort_by_key(|(i, _)| *i);
    Ok(out.into_iter().map(|(_, r)| r).collect())
}

/// Training samples of every usable mesh of a directory (see [`map_mesh_dir`]), with the
/// manifest of all meshes and the reasons of those left out (in file order).
pub fn mesh_dir_samples(
    spec: &MeshDirSpec,
    samples: usize,
    seed: u64,
    progress: impl Fn(usize, usize) + Sync,
) -> anyhow::Result<(Vec<ShapeSamples>, Vec<ManifestEntry>, Vec<String>)> {
    let prepared = map_mesh_dir(
        spec,
        |i, p| car_samples(p, samples, seed ^ (i as u64).wrapping_mul(0x9e37_79b9)),
        progress,
    )?;
    let mut shapes = Vec::new();
    let mut manifest = Vec::new();
    let mut left_out = Vec::new();
    for r in prepared {
        match r {
            Prepared::Used(s, e) => {
                shapes.push(s);
                manifest.push(e);
            }
            Prepared::NotSolid(e) => {
                left_out.push(format!("{}: skipped: {}", e.file, e.warnings.join("; ")));
                manifest.push(e);
            }
            Prepared::Skipped(why) => left_out.push(format!("skipped: {why}")),
        }
    }
    Ok((shapes, manifest, left_out))
}
