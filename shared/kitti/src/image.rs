//! 8-bit grey PNG (camera images) and 16-bit KITTI-MOTS instance PNG.

use std::io::{BufReader, BufWriter};
use std::path::Path;

use nfslam_geometry::GreyImage;

use crate::error::{KittiError, io};

fn png_err(path: &Path) -> impl FnOnce(png::DecodingError) -> KittiError + '_ {
    move |e| match e {
        png::DecodingError::IoError(source) => KittiError::Png {
            path: path.to_path_buf(),
            msg: format!("truncated or unreadable: {source}"),
        },
        other => KittiError::Png {
            path: path.to_path_buf(),
            msg: other.to_string(),
        },
    }
}

fn enc_err(path: &Path) -> impl Fn(png::EncodingError) -> KittiError + '_ {
    move |e| match e {
        png::EncodingError::IoError(source) => KittiError::Io {
            path: path.to_path_buf(),
            source,
        },
        other => KittiError::Png {
            path: path.to_path_buf(),
            msg: other.to_string(),
        },
    }
}

/// The most decoded bytes a PNG may hold (256 MiB: a KITTI frame is 0.47 MB, an 8K one 33 MB).
/// A header claiming more is refused before anything that size is allocated: a crafted 192-byte
/// file of 16 x 4 294 967 041 pixels made the reader allocate 64 GiB (found by cargo-fuzz).
pub const MAX_IMAGE_BYTES: usize = 256 << 20;

/// Decodes a PNG with the expected colour type and bit depth; returns (width, height, bytes).
fn read_png(
    path: &Path,
    color: png::ColorType,
    depth: png::BitDepth,
    what: &str,
) -> Result<(u32, u32, Vec<u8>), KittiError> {
    let file = std::fs::File::open(path).map_err(io(path))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(png_err(path))?;
    let info = reader.info();
    if info.color_type != color || info.bit_depth != depth {
        return Err(KittiError::Png {
            path: path.to_path_buf(),
            msg: format!(
                "expected {what}, got {:?} {:?}-bit",
                info.color_type, info.bit_depth as u8
            ),
        });
    }
    let (w, h) = (info.width, info.height);
    let size = reader.output_buffer_size().ok_or_else(|| KittiError::Png {
        path: path.to_path_buf(),
        msg: "image too large".into(),
    })?;
    if size > MAX_IMAGE_BYTES {
        return Err(KittiError::Png {
            path: path.to_path_buf(),
            msg: format!(
                "image of {w} x {h} pixels is too large ({size} bytes decoded; at most {MAX_IMAGE_BYTES})"
            ),
        });
    }
    let mut buf = vec![0u8; size];
    let out = reader.next_frame(&mut buf).map_err(png_err(path))?;
    buf.truncate(out.buffer_size());
    Ok((w, h, buf))
}

/// Reads only the PNG header: (width, height).
pub fn png_size(path: &Path) -> Result<(u32, u32), KittiError> {
    let file = std::fs::File::open(path).map_err(io(path))?;
    let decoder = png::Decoder::new(BufReader::new(file));
    let reader = decoder.read_info().map_err(png_err(path))?;
    Ok((reader.info().width, reader.info().height))
}

/// Reads an 8-bit grey PNG; colour, 16-bit, corrupt or truncated files give an error naming it.
pub fn read_grey_png(path: &Path) -> Result<GreyImage, KittiError> {
    let (w, h, data) = read_png(
        path,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        "8-bit grey",
    )?;
    GreyImage::from_vec(w, h, data).ok_or_else(|| KittiError::Png {
        path: path.to_path_buf(),
        msg: "pixel data size does not match the header".into(),
    })
}

fn write_png(
    path: &Path,
    w: u32,
    h: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), KittiError> {
    let file = std::fs::File::create(path).map_err(io(path))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), w, h);
    enc.set_color(color);
    enc.set_depth(depth);
    enc.set_compression(png::Compression::Fast);
    let mut writer = enc.write_header().map_err(enc_err(path))?;
    writer.write_image_data(data).map_err(enc_err(path))?;
    writer.finish().map_err(enc_err(path))
}

/// Writes an 8-bit grey PNG; the bytes depend only on the image (fixed encoder settings).
pub fn write_grey_png(path: &Path, img: &GreyImage) -> Result<(), KittiError> {
    let mut data = Vec::with_capacity(img.width as usize * img.height as usize);
    for y in 0..img.height {
        data.extend_from_slice(img.row(y));
    }
    write_png(
        path,
        img.width,
        img.height,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &data,
    )
}

/// A KITTI-MOTS instance map: per pixel `class_id * 1000 + instance_id`, 0 = background,
/// 10000 = ignore region. KITTI-MOTS classes: 1 = car, 2 = pedestrian.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InstanceMap {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major ids, `width * height` of them.
    pub data: Vec<u16>,
}

impl InstanceMap {
    /// An all-background map.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![0; width as usize * height as usize],
        }
    }

    /// Id at column `x`, row `y`.
    pub fn get(&self, x: u32, y: u32) -> u16 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// Encodes a class and instance id in the MOTS convention.
    pub fn encode(class_id: u16, instance_id: u16) -> u16 {
        class_id * 1000 + instance_id
    }

    /// Splits an id into (class_id, instance_id).
    pub fn decode(id: u16) -> (u16, u16) {
        (id / 1000, id % 1000)
    }
}

/// Reads a KITTI-MOTS instance PNG (16-bit grey).
pub fn read_mots_png(path: &Path) -> Result<InstanceMap, KittiError> {
    let (w, h, bytes) = read_png(
        path,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        "16-bit grey (KITTI-MOTS instance map)",
    )?;
    if bytes.len() != 2 * w as usize * h as usize {
        return Err(KittiError::Png {
            path: path.to_path_buf(),
            msg: "pixel data size does not match the header".into(),
        });
    }
    let data = bytes
        .chunks_exact(2)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect();
    Ok(InstanceMap {
        width: w,
        height: h,
        data,
    })
}

/// Writes a KITTI-MOTS instance PNG (16-bit grey, big-endian samples as PNG requires).
pub fn write_mots_png(path: &Path, map: &InstanceMap) -> Result<(), KittiError> {
    if map.data.len() != map.width as usize * map.height as usize {
        return Err(KittiError::Invalid {
            path: path.to_path_buf(),
            msg: format!(
                "instance map has {} ids for {}x{}",
                map.data.len(),
                map.width,
                map.height
            ),
        });
    }
    let bytes: Vec<u8> = map.data.iter().flat_map(|v| v.to_be_bytes()).collect();
    write_png(
        path,
        map.width,
        map.height,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &bytes,
    )
}
