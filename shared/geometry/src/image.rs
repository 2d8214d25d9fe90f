//! 8-bit grey images, the pixel data every crate exchanges.

/// An 8-bit grey image stored row-major with `stride` bytes per row (`stride >= width`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GreyImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    /// Pixel bytes, `stride * height` of them.
    pub data: Vec<u8>,
}

impl GreyImage {
    /// A black image with `stride == width`.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            stride: width,
            data: vec![0; width as usize * height as usize],
        }
    }

    /// Wraps row-major bytes with `stride == width`; `None` when the length does not match.
    pub fn from_vec(width: u32, height: u32, data: Vec<u8>) -> Option<Self> {
        (data.len() == width as usize * height as usize).then_some(Self {
            width,
            height,
            stride: width,
            data,
        })
    }

    /// Pixel at column `x`, row `y` (panics when out of bounds, like slice indexing).
    #[inline]
    pub fn get(&self, x: u32, y: u32) -> u8 {
        self.data[y as usize * self.stride as usize + x as usize]
    }

    /// Sets the pixel at column `x`, row `y`.
    #[inline]
    pub fn set(&mut self, x: u32, y: u32, value: u8) {
        self.data[y as usize * self.stride as usize + x as usize] = value;
    }

    /// Row `y` as a slice of `width` bytes.
    #[inline]
    pub fn row(&self, y: u32) -> &[u8] {
        let start = y as usize * self.stride as usize;
        &self.data[start..start + self.width as usize]
    }
}
