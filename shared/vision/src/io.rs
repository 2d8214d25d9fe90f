//! PNG reading for the few places this crate needs it (test images, KITTI-MOTS instance maps),
//! on top of `nfslam-kitti`'s readers; errors name the file.

use std::path::Path;

use nfslam_geometry::GreyImage;
use nfslam_kitti::KittiError;

use crate::VisionError;

/// A `nfslam-kitti` error as this crate's, keeping the file name.
pub(crate) fn from_kitti(e: KittiError) -> VisionError {
    let path = e.path().display().to_string();
    match e {
        KittiError::Io { source, .. } => VisionError::Io { path, source },
        KittiError::Parse { line, msg, .. } => VisionError::Parse { path, line, msg },
        KittiError::Png { msg, .. } => VisionError::Png { path, msg },
        KittiError::Missing { what, .. } => VisionError::Parse {
            path,
            line: 0,
            msg: format!("missing {what}"),
        },
        KittiError::Invalid { msg, .. } => VisionError::Parse { path, line: 0, msg },
    }
}

/// Reads an 8-bit greyscale PNG.
pub fn read_grey_png(path: &Path) -> Result<GreyImage, VisionError> {
    nfslam_kitti::read_grey_png(path).map_err(from_kitti)
}

/// Reads a 16-bit single-channel PNG (a KITTI-MOTS instance map) as `u16` values, row-major.
pub fn read_png_u16(path: &Path) -> Result<(u32, u32, Vec<u16>), VisionError> {
    let m = nfslam_kitti::read_mots_png(path).map_err(from_kitti)?;
    Ok((m.width, m.height, m.data))
}
