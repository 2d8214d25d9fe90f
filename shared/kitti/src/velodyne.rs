//! Velodyne scans (`velodyne/NNNNNN.bin`): little-endian float32 x, y, z, intensity per point.

use std::path::Path;

use crate::error::{KittiError, io, write_bytes};

/// Reads a velodyne `.bin` scan as `[x, y, z, intensity]` points (velodyne frame, metres).
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>, KittiError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    if bytes.len() % 16 != 0 {
        return Err(KittiError::Invalid {
            path: path.to_path_buf(),
            msg: format!(
                "size {} bytes is not a multiple of 16 (4 float32 per point)",
                bytes.len()
            ),
        });
    }
    let mut out = Vec::with_capacity(bytes.len() / 16);
    for (i, c) in bytes.chunks_exact(16).enumerate() {
        let mut p = [0f32; 4];
        for (k, v) in p.iter_mut().enumerate() {
            *v = f32::from_le_bytes([c[4 * k], c[4 * k + 1], c[4 * k + 2], c[4 * k + 3]]);
        }
        if p.iter().any(|v| !v.is_finite()) {
            return Err(KittiError::Invalid {
                path: path.to_path_buf(),
                msg: format!("point {i} has a non-finite value {p:?}"),
            });
        }
        out.push(p);
    }
    Ok(out)
}

/// Writes a velodyne `.bin` scan.
pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> Result<(), KittiError> {
    let bytes: Vec<u8> = points
        .iter()
        .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    write_bytes(path, &bytes)
}
