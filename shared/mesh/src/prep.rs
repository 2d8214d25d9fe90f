//! Preparation of car CAD meshes as users bring them (a directory of `.ply` / `.obj` files in
//! arbitrary axes and units): reading, checking, orientation and metric scale into the object
//! frame ([`crate::orient`], with the overrides of [`crate::overrides`]), and for SDF sampling
//! the solid and its outer surface ([`crate::solid`], [`crate::outer`]).
//!
//! [`load_oriented_car`] is the one entry point for every user of real CAD cars (training,
//! the mesh benchmark, real cars in the synthetic world): same file, same overrides, same
//! object-frame mesh. A mesh that cannot be used (unreadable, no triangles, zero area,
//! non-finite, flat, excluded by an override) gives an error naming the file and why, so
//! callers skip it and say so. [`prepare_car`] adds the solid; its [`ManifestEntry`] records
//! every decision, and `usable` is false (with a warning) for a mesh it could not make solid:
//! no closing radius up to the limit gave a stable solid, or more than
//! [`PrepOptions::max_patch`] of the outer surface had to be bridged by the closing.

use crate::orient::{CarFrame, OrientOverride, orient_car};
use crate::outer::OuterSurface;
use crate::overrides::Overrides;
use crate::solid::{SolidOptions, make_solid};
use crate::{Mesh, SurfaceDistance};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

/// Name of the optional per-directory overrides file (format in [`crate::overrides`]);
/// its entries win over the shipped ones.
pub const DIR_OVERRIDES: &str = "orientation-overrides.csv";

/// A car mesh in the object frame (x forward, y down, z left, origin at the tight box
/// centre, metres).
#[derive(Clone, Debug)]
pub struct OrientedCar {
    /// File name without extension.
    pub name: String,
    /// The file.
    pub path: PathBuf,
    /// The mesh in the object frame.
    pub mesh: Mesh,
    /// Input -> object frame, with the decisions and margins.
    pub frame: CarFrame,
    /// The override note, when an override applied.
    pub override_note: Option<String>,
}

impl OrientedCar {
    /// Half extents of the tight box along object x, y, z (metres).
    pub fn half_extents(&self) -> [f64; 3] {
        let d = self.frame.report.dimensions;
        [d[0] / 2.0, d[1] / 2.0, d[2] / 2.0]
    }
}

/// All `.obj` / `.ply` files of a directory (not recursive), sorted by name.
pub fn mesh_files(dir: &Path) -> Result<Vec<PathBuf>, String> {
    let rd = std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && matches!(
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

/// The shipped overrides merged with `DIR/orientation-overrides.csv` when it exists.
pub fn overrides_for_dir(dir: &Path) -> Result<Overrides, String> {
    let shipped = Overrides::shipped();
    let local = dir.join(DIR_OVERRIDES);
    if local.is_file() {
        Ok(shipped.merged(Overrides::read(&local)?))
    } else {
        Ok(shipped)
    }
}

/// Reads a car mesh and brings it into the object frame. The error names the file and says
/// why it cannot be used.
pub fn load_oriented_car(path: &Path, overrides: &Overrides) -> Result<OrientedCar, String> {
    load_oriented_car_with(path, overrides, &OrientOverride::default())
}

/// [`load_oriented_car`] with a correction applied to every mesh that has no entry in
/// `overrides` (e.g. a whole directory's known axes).
pub fn load_oriented_car_with(
    path: &Path,
    overrides: &Overrides,
    default: &OrientOverride,
) -> Result<OrientedCar, String> {
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let mesh = Mesh::read(path).map_err(|e| e.to_string())?;
    let fail = |why: String| format!("{}: {why}", path.display());
    let entry = overrides.lookup(&name, mesh.vertices.len(), mesh.triangles.len());
    if let Some(e) = entry
        && e.skip
    {
        return Err(fail(format!(
            "excluded by {}: {}",
            overrides.path.display(),
            e.note
        )));
    }
    let correction = entry
        .map(|e| e.correction.clone())
        .unwrap_or_else(|| default.clone());
    let frame = orient_car(&mesh, &correction).map_err(fail)?;
    Ok(OrientedCar {
        name,
        path: path.to_path_buf(),
        mesh: frame.transform_mesh(&mesh),
        frame,
        override_note: entry.map(|e| e.note.clone()),
    })
}

/// Settings of [`prepare_car`].
#[derive(Clone, Debug, PartialEq)]
pub struct PrepOptions {
    /// The solid's settings.
    pub solid: SolidOptions,
    /// Area-uniform mesh samples before the outer-surface test.
    pub samples: usize,
    /// Largest patch area over outer mesh area of a usable mesh.
    pub max_patch: f64,
    /// Seed of the samples.
    pub seed: u64,
    /// Correction for meshes without an entry in the overrides.
    pub default: OrientOverride,
}

impl Default for PrepOptions {
    fn default() -> Self {
        PrepOptions {
            solid: SolidOptions::default(),
            samples: 200_000,
            max_patch: 0.4,
            seed: 0x5011d,
            default: OrientOverride::default(),
        }
    }
}

/// What the preprocessing did to one mesh (one line of the manifest).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ManifestEntry {
    /// File name without extension.
    pub name: String,
    /// The file.
    pub file: String,
    /// Vertex count as read.
    pub vertices: usize,
    /// Triangle count as read.
    pub faces: usize,
    /// Forward direction in the file's axes.
    pub forward: String,
    /// Up direction in the file's axes.
    pub up: String,
    /// Scale rule.
    pub unit: String,
    /// Metres per file unit.
    pub scale: f64,
    /// Length, height, width (metres).
    pub dimensions_m: [f64; 3],
    /// Greenhouse score of the up decision.
    pub up_margin: f64,
    /// Nose rule margin of the front decision.
    pub front_margin: f64,
    /// The override note, when one applied.
    pub override_note: Option<String>,
    /// Voxel edge (metres).
    pub voxel_m: f64,
    /// Closing radius (metres).
    pub closing_m: f64,
    /// The five-sided enclosure was needed.
    pub five_sided: bool,
    /// Solid volume over the tight box.
    pub fill: f64,
    /// Fraction of the mesh area on the outer surface.
    pub outer_area_fraction: f64,
    /// Bridged (patch) area over outer area.
    pub patch_fraction: f64,
    /// Made solid and usable for SDF sampling.
    pub usable: bool,
    /// Why a decision is uncertain or the mesh is not usable.
    pub warnings: Vec<String>,
}

/// A car ready for SDF sampling.
#[derive(Debug)]
pub struct PreparedCar {
    /// The oriented mesh.
    pub car: OrientedCar,
    /// Its outer surface and solid.
    pub outer: OuterSurface,
    /// Ray casting and exact distances on the oriented mesh.
    pub bvh: SurfaceDistance,
    /// What was done.
    pub entry: ManifestEntry,
}

impl PreparedCar {
    /// `n` outer-surface points (object frame), area-uniform, deterministic for a seed.
    pub fn surface_points(&self, n: usize, seed: u64) -> Vec<[f64; 3]> {
        self.outer.sample(n, self.car.mesh.area(), seed)
    }

    /// Up to `n` points (object frame) of the outer surface visible from far along
    /// `view_dir`: orthographic rays towards `-view_dir` over a disc covering the car, cast
    /// against the mesh's triangles; a ray whose first hit is not on the outer surface (it went
    /// through a window without glass to a seat) gives no point, as stereo on glass gives
    /// none. Fewer than `n` points when the rays keep missing.
    pub fn partial_points(&self, view_dir: [f64; 3], n: usize, seed: u64) -> Vec<[f64; 3]> {
        let len = crate::norm(view_dir);
        if !(len > 0.0 && len.is_finite()) {
            return Vec::new();
        }
        let v = view_dir.map(|c| c / len);
        let a = if v[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let e1 = crate::cross(v, a);
        let l1 = crate::norm(e1);
        let e1 = e1.map(|c| c / l1);
        let e2 = crate::cross(v, e1);
        let h = self.car.half_extents();
        let radius = crate::norm(h) * 1.02;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::with_capacity(n);
        let mut tries = 0;
        while out.len() < n && tries < 50 * (n + 10) {
            tries += 1;
            let (s, t) = (
                rng.random::<f64>() * 2.0 - 1.0,
                rng.random::<f64>() * 2.0 - 1.0,
            );
            if s * s + t * t > 1.0 {
                continue;
            }
            let o: [f64; 3] =
                [0, 1, 2].map(|k| 2.0 * radius * v[k] + radius * (s * e1[k] + t * e2[k]));
            let d = v.map(|c| -c);
            if let Some(tt) = self.bvh.first_hit(o, d, 0.0, 4.0 * radius) {
                let p = [0, 1, 2].map(|k| o[k] + tt * d[k]);
                if self.outer.is_outer(p) {
                    out.push(p);
                }
            }
        }
        out
    }
}

/// Reads, orients, makes solid and samples the outer surface of a car mesh (see the module
/// docs). Errors are those of [`load_oriented_car`]; a mesh that could not be made solid is
/// returned with `entry.usable == false` and a warning.
pub fn prepare_car(
    path: &Path,
    overrides: &Overrides,
    opts: &PrepOptions,
) -> Result<PreparedCar, String> {
    let car = load_oriented_car_with(path, overrides, &opts.default)?;
    let solid = make_solid(&car.mesh, &opts.solid);
    let outer = OuterSurface::new(&car.mesh, solid, opts.samples, opts.seed);
    let r = &car.frame.report;
    let sr = &outer.solid.report;
    let mut warnings = r.warnings.clone();
    if !sr.solid {
        warnings.push(format!(
            "could not make solid: no closing radius up to {:.2} m gave a stable solid of at least {:.0} % of the box (fill {:.2})",
            opts.solid.max_closing_m,
            100.0 * opts.solid.min_fill,
            sr.fill
        ));
    }
    if outer.patch_fraction > opts.max_patch {
        warnings.push(format!(
            "could not make solid: the closing bridged {:.0} % of the outer surface (more than {:.0} %)",
            100.0 * outer.patch_fraction,
            100.0 * opts.max_patch
        ));
    }
    let usable = sr.solid && outer.patch_fraction <= opts.max_patch && outer.mesh_samples > 0;
    let entry = ManifestEntry {
        name: car.name.clone(),
        file: path.display().to_string(),
        vertices: car.mesh.vertices.len(),
        faces: car.mesh.triangles.len(),
        forward: r.forward.clone(),
        up: r.up.clone(),
        unit: r.unit.clone(),
        scale: r.scale,
        dimensions_m: r.dimensions,
        up_margin: r.up_margin,
        front_margin: r.front_margin,
        override_note: car.override_note.clone(),
        voxel_m: sr.voxel,
        closing_m: sr.closing_voxels as f64 * sr.voxel,
        five_sided: sr.five_sided,
        fill: sr.fill,
        outer_area_fraction: outer.outer_area_fraction,
        patch_fraction: outer.patch_fraction,
        usable,
        warnings,
    };
    let bvh = SurfaceDistance::new(&car.mesh);
    Ok(PreparedCar {
        car,
        outer,
        bvh,
        entry,
    })
}
