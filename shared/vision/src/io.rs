//! PNG reading for the few places this crate needs it (test images, KITTI-MOTS instance maps).
//! The KITTI directory readers live in `nfslam-kitti`.

use std::path::Path;

use nfslam_geometry::GreyImage;

use crate::VisionError;

fn decode(path: &Path) -> Result<(png::OutputInfo, Vec<u8>), VisionError> {
    let file = std::fs::File::open(path).map_err(|e| VisionError::io(path, e))?;
    let decoder = png::Decoder::new(std::io::BufReader::new(file));
    let bad = |msg: String| VisionError::Png {
        path: path.display().to_string(),
        msg,
    };
    let mut reader = decoder.read_info().map_err(|e| bad(e.to_string()))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| bad("image too large".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(e.to_string()))?;
    buf.truncate(info.buffer_size());
    Ok((info, buf))
}

/// Reads an 8-bit greyscale PNG.
pub fn read_grey_png(path: &Path) -> Result<GreyImage, VisionError> {
    let (info, buf) = decode(path)?;
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Eight {
        return Err(VisionError::Png {
            path: path.display().to_string(),
            msg: format!(
                "expected 8-bit greyscale, found {:?} {:?}",
                info.color_type, info.bit_depth
            ),
        });
    }
    let (w, h) = (info.width, info.height);
    let stride = info.line_size;
    let mut img = GreyImage::new(w, h);
    for y in 0..h as usize {
        img.data[y * w as usize..(y + 1) * w as usize]
            .copy_from_slice(&buf[y * stride..y * stride + w as usize]);
    }
    Ok(img)
}

/// Reads a single-channel 16-bit (or 8-bit) PNG as `u16` values, row-major.
pub fn read_png_u16(path: &Path) -> Result<(u32, u32, Vec<u16>), VisionError> {
    let (info, buf) = decode(path)?;
    if info.color_type != png::ColorType::Grayscale {
        return Err(VisionError::Png {
            path: path.display().to_string(),
            msg: format!("expected a single channel, found {:?}", info.color_type),
        });
    }
    let (w, h) = (info.width as usize, info.height as usize);
    let stride = info.line_size;
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = &buf[y * stride..];
        match info.bit_depth {
            png::BitDepth::Sixteen => {
                out.extend((0..w).map(|x| u16::from_be_bytes([row[2 * x], row[2 * x + 1]])))
            }
            png::BitDepth::Eight => out.extend(row[..w].iter().map(|&v| v as u16)),
            d => {
                return Err(VisionError::Png {
                    path: path.display().to_string(),
                    msg: format!("unsupported bit depth {d:?}"),
                });
            }
        }
    }
    Ok((w as u32, h as u32, out))
}
