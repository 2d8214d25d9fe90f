//! Images stored once: in a recording with Foxglove image channels, each StereoFrame's pixels
//! are written only as lossless PNG (`foxglove.CompressedImage` on `/camera/left/image` and
//! `/camera/right/image`), and the `/stereo_frame` message is written with its pixel bytes
//! set to zero (same length, still a valid StereoFrame, and zstd stores the zeros in a few
//! bytes). The channel says so in its metadata ([`PIXELS_META`] = [`PIXELS_PNG`]); the reader
//! decodes the two PNGs that follow the message and puts the pixels back, so every reader of
//! [`crate::Recording`] (replay, the player, inspect) gets the published bytes exactly.
//!
//! PNG is lossless, so the round trip is exact by construction; its CRCs and the zlib
//! checksum make a damaged image an error instead of wrong pixels. An image of `stride` x
//! `height` bytes is stored as a PNG `stride` pixels wide, so padding columns survive too.

use foxglove::Decode;
use foxglove::messages as fg;
use nfslam_msgs::{self as msgs, flatbuffers};
use std::ops::Range;

/// Channel metadata key of `/stereo_frame`: where its pixels are.
pub const PIXELS_META: &str = "nfslam.pixels";
/// [`PIXELS_META`] value: zeroed in the message, stored as PNG on the Foxglove image channels,
/// left then right, right after the message.
pub const PIXELS_PNG: &str = "png-on-foxglove-image-channels";

/// The `foxglove.CompressedImage` (PNG) of one side of a StereoFrame.
pub fn compressed_image(png_bytes: Vec<u8>, frame_id: &str, stamp_ns: u64) -> fg::CompressedImage {
    fg::CompressedImage {
        timestamp: Some(crate::foxglove_channels::timestamp(stamp_ns)),
        frame_id: frame_id.to_string(),
        data: foxglove::bytes::Bytes::from(png_bytes),
        format: "png".into(),
    }
}

/// The PNG bytes of an encoded `foxglove.CompressedImage`.
pub fn compressed_image_data(encoded: &[u8]) -> Result<foxglove::bytes::Bytes, String> {
    let m = fg::CompressedImage::decode(encoded)
        .map_err(|e| format!("not a foxglove.CompressedImage: {e}"))?;
    if m.format != "png" {
        return Err(format!("image format {:?}, expected png", m.format));
    }
    Ok(m.data)
}

/// Which of a frame's still `missing` sides (left, right) a message on `channel` fills, given
/// the image channels `sides` (left, right): the one rule by which the reader and `recover`
/// pair a StereoFrame stored without pixels with the PNG images that follow it.
pub(crate) fn side_filled(
    sides: [Option<u16>; 2],
    channel: u16,
    missing: [bool; 2],
) -> Option<usize> {
    (0..2).find(|&s| sides[s] == Some(channel) && missing[s])
}

/// Byte ranges of the left and right pixel data inside a StereoFrame buffer (`None` for an
/// empty image).
pub fn pixel_ranges(bytes: &[u8]) -> Result<[Option<Range<usize>>; 2], String> {
    let m = flatbuffers::root::<msgs::StereoFrame>(bytes)
        .map_err(|e| format!("not a StereoFrame: {e}"))?;
    let base = bytes.as_ptr() as usize;
    let range = |img: msgs::Image<'_>| -> Option<Range<usize>> {
        let d = img.data()?.bytes();
        if d.is_empty() {
            return None;
        }
        let start = d.as_ptr() as usize - base;
        Some(start..start + d.len())
    };
    Ok([range(m.left()), range(m.right())])
}

/// Width (the stride) and height to store an image of a StereoFrame as PNG.
fn png_shape(img: &msgs::Image<'_>, len: usize) -> Result<(u32, u32), String> {
    let (stride, h) = (img.stride(), img.height());
    if stride as usize * h as usize != len || stride < img.width() {
        return Err(format!(
            "image {}x{} with stride {stride} holds {len} bytes, expected {}",
            img.width(),
            h,
            stride as usize * h as usize
        ));
    }
    Ok((stride, h))
}

/// Lossless 8-bit grey PNG of `data` (`width` x `height`), fast deflate (fdeflate).
pub fn encode_png(width: u32, height: u32, data: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(data.len() / 2);
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(|e| format!("PNG header: {e}"))?;
    w.write_image_data(data)
        .map_err(|e| format!("PNG data: {e}"))?;
    w.finish().map_err(|e| format!("PNG end: {e}"))?;
    Ok(out)
}

/// Decodes an 8-bit grey PNG into `out`, which must be exactly its size.
pub fn decode_png_into(
    png_bytes: &[u8],
    width: u32,
    height: u32,
    out: &mut [u8],
) -> Result<(), String> {
    let dec = png::Decoder::new(std::io::Cursor::new(png_bytes));
    let mut r = dec.read_info().map_err(|e| format!("PNG: {e}"))?;
    let info = r.info();
    if (info.width, info.height) != (width, height)
        || info.color_type != png::ColorType::Grayscale
        || info.bit_depth != png::BitDepth::Eight
    {
        return Err(format!(
            "PNG is {}x{} {:?} {:?}, the message's image is {width}x{height} 8-bit grey",
            info.width, info.height, info.color_type, info.bit_depth
        ));
    }
    if r.output_buffer_size() != Some(out.len()) {
        return Err(format!(
            "PNG holds {:?} bytes, the message's image {}",
            r.output_buffer_size(),
            out.len()
        ));
    }
    r.next_frame(out).map_err(|e| format!("PNG: {e}"))?;
    Ok(())
}

/// The PNGs of a StereoFrame's images (left, right), `None` where an image is empty.
pub type StereoPngs = [Option<Vec<u8>>; 2];

/// The PNGs of a StereoFrame's non-empty images (left, right) and a copy of the message with
/// those pixels set to zero.
pub fn split_stereo_frame(bytes: &[u8]) -> Result<(Vec<u8>, StereoPngs), String> {
    let m = flatbuffers::root::<msgs::StereoFrame>(bytes)
        .map_err(|e| format!("not a StereoFrame: {e}"))?;
    let ranges = pixel_ranges(bytes)?;
    let mut blank = bytes.to_vec();
    let mut pngs = [None, None];
    for (side, (img, r)) in [m.left(), m.right()].into_iter().zip(&ranges).enumerate() {
        let Some(r) = r else { continue };
        let (w, h) = png_shape(&img, r.len())?;
        pngs[side] = Some(encode_png(w, h, &bytes[r.clone()])?);
        blank[r.clone()].fill(0);
    }
    Ok((blank, pngs))
}

/// Puts the pixels of side `side` (0 left, 1 right) back into a zeroed StereoFrame from its
/// PNG.
pub fn restore_side(blank: &mut [u8], side: usize, png_bytes: &[u8]) -> Result<(), String> {
    let ranges = pixel_ranges(blank)?;
    let Some(r) = ranges[side].clone() else {
        return Err("the message has no pixels on that side".into());
    };
    let (w, h) = {
        let m = flatbuffers::root::<msgs::StereoFrame>(blank)
            .map_err(|e| format!("not a StereoFrame: {e}"))?;
        let img = if side == 0 { m.left() } else { m.right() };
        png_shape(&img, r.len())?
    };
    decode_png_into(png_bytes, w, h, &mut blank[r])
}

#[cfg(test)]
mod tests {
    use super::*;
    use nfslam_geometry::{GreyImage, StereoCamera};

    fn frame(w: u32, h: u32, seed: u32) -> Vec<u8> {
        let img = |s: u32| {
            let mut g = GreyImage::new(w, h);
            for (i, p) in g.data.iter_mut().enumerate() {
                // A smooth ramp with texture: what PNG filters predict well, and noise.
                let x = (i as u32 % w) + s;
                *p = ((x * 7 + (i as u32 / w) * 3) ^ (i as u32).wrapping_mul(2654435761) >> 29)
                    as u8;
            }
            g
        };
        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let h0 = msgs::Header::create(
            &mut fbb,
            &msgs::HeaderArgs {
                frame_id: 3,
                stamp_ns: 4,
                seq: 5,
                producer: None,
                inputs: None,
            },
        );
        let f = msgs::build::stereo_frame(
            &mut fbb,
            h0,
            &StereoCamera::kitti_00(),
            &img(seed),
            &img(seed + 1),
        );
        fbb.finish(f, None);
        fbb.finished_data().to_vec()
    }

    #[test]
    fn split_then_restore_gives_the_same_bytes() {
        let bytes = frame(97, 31, 1);
        let (mut blank, pngs) = split_stereo_frame(&bytes).unwrap();
        assert_eq!(blank.len(), bytes.len());
        assert_ne!(blank, bytes);
        let ranges = pixel_ranges(&bytes).unwrap();
        for r in ranges.iter().flatten() {
            assert!(blank[r.clone()].iter().all(|&b| b == 0));
        }
        // Outside the pixels nothing changed.
        let mut masked = bytes.clone();
        for r in ranges.iter().flatten() {
            masked[r.clone()].fill(0);
        }
        assert_eq!(masked, blank);
        for (side, p) in pngs.iter().enumerate() {
            restore_side(&mut blank, side, p.as_ref().unwrap()).unwrap();
        }
        assert_eq!(blank, bytes);
    }

    #[test]
    fn a_damaged_or_mismatched_png_is_an_error() {
        let bytes = frame(40, 20, 2);
        let (blank, pngs) = split_stereo_frame(&bytes).unwrap();
        let mut p = pngs[0].clone().unwrap();
        let mid = p.len() / 2;
        p[mid] ^= 0xff;
        assert!(restore_side(&mut blank.clone(), 0, &p).is_err());
        // A PNG of another frame size.
        let other = split_stereo_frame(&frame(41, 20, 2)).unwrap().1;
        let e = restore_side(&mut blank.clone(), 1, other[1].as_ref().unwrap()).unwrap_err();
        assert!(e.contains("41x20"), "{e}");
    }
}
