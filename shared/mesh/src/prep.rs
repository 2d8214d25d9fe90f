//! Preparation of car CAD meshes as users bring them (a directory of `.ply` / `.obj` files in
//! arbitrary axes and units): reading, checking, orientation and metric scale into the object
//! frame ([`crate::orient`]), with the overrides of [`crate::overrides`].
//!
//! [`load_oriented_car`] is the one entry point for every user of real CAD cars (training,
//! the mesh benchmark, real cars in the synthetic world): same file, same overrides, same
//! object-frame mesh. A mesh that cannot be used (unreadable, no triangles, zero area,
//! non-finite, flat, excluded by an override) gives an error naming the file and why, so
//! callers skip it and say so.

use crate::Mesh;
use crate::orient::{CarFrame, orient_car};
use crate::overrides::Overrides;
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
    let correction = entry.map(|e| e.correction.clone()).unwrap_or_default();
    let frame = orient_car(&mesh, &correction).map_err(fail)?;
    Ok(OrientedCar {
        name,
        path: path.to_path_buf(),
        mesh: frame.transform_mesh(&mesh),
        frame,
        override_note: entry.map(|e| e.note.clone()),
    })
}
