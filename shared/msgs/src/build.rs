//! Builders for messages whose layout several crates share, generic over the allocator so the
//! same code writes into shared memory or into a `Vec`.

use crate::generated::nfslam::msgs as g;
use flatbuffers::{Allocator, FlatBufferBuilder, WIPOffset};
use nfslam_geometry::{GreyImage, StereoCamera};

/// Builds an [`g::Image`] table from a grey image (rows copied without padding).
pub fn image<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    img: &GreyImage,
) -> WIPOffset<g::Image<'a>> {
    let data = if img.stride == img.width {
        fbb.create_vector(&img.data[..img.width as usize * img.height as usize])
    } else {
        let rows: Vec<u8> = (0..img.height)
            .flat_map(|y| img.row(y).iter().copied())
            .collect();
        fbb.create_vector(&rows)
    };
    g::Image::create(
        fbb,
        &g::ImageArgs {
            width: img.width,
            height: img.height,
            stride: img.width,
            data: Some(data),
        },
    )
}

/// Builds a [`g::StereoFrame`] from a header and the two images.
pub fn stereo_frame<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    header: WIPOffset<g::Header<'a>>,
    camera: &StereoCamera,
    left: &GreyImage,
    right: &GreyImage,
) -> WIPOffset<g::StereoFrame<'a>> {
    let left = image(fbb, left);
    let right = image(fbb, right);
    let calibration = crate::calibration_from_camera(camera);
    g::StereoFrame::create(
        fbb,
        &g::StereoFrameArgs {
            header: Some(header),
            calibration: Some(&calibration),
            left: Some(left),
            right: Some(right),
        },
    )
}

/// Copies an [`g::Image`] out of a message, checking that its fields are consistent.
pub fn grey_image(img: &g::Image<'_>) -> Result<GreyImage, String> {
    let (w, h, stride) = (img.width(), img.height(), img.stride());
    let data = img.data().map(|d| d.bytes()).unwrap_or_default();
    if stride < w || data.len() != stride as usize * h as usize {
        return Err(format!(
            "image {w}x{h} with stride {stride} holds {} bytes, expected {}",
            data.len(),
            stride as usize * h as usize
        ));
    }
    Ok(GreyImage {
        width: w,
        height: h,
        stride,
        data: data.to_vec(),
    })
}
