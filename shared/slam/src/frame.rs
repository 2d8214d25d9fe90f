//! Tracker input (one stereo frame of ORB features) and the per-frame feature grid.

use nfslam_geometry::StereoCamera;

/// A 256-bit ORB descriptor.
pub type Descriptor = [u8; 32];

/// Hamming distance of two descriptors.
#[inline]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    let mut d = 0;
    for k in 0..4 {
        let x = u64::from_le_bytes(a[8 * k..8 * k + 8].try_into().unwrap());
        let y = u64::from_le_bytes(b[8 * k..8 * k + 8].try_into().unwrap());
        d += (x ^ y).count_ones();
    }
    d
}

/// One ORB keypoint of the left image with its stereo match.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keypoint {
    /// Column in the left image (level-0 pixels).
    pub x: f32,
    /// Row in the left image.
    pub y: f32,
    /// Pyramid level (scale factor 1.2 per level).
    pub octave: u8,
    /// Orientation in degrees, [0, 360).
    pub angle: f32,
    /// Detector response.
    pub response: f32,
    /// ORB descriptor.
    pub descriptor: Descriptor,
    /// Column of the stereo match in the right image; `-1` when there is none.
    pub u_right: f32,
    /// Depth from the stereo match in metres; `-1` when there is none.
    pub depth: f32,
    /// 1 + the index of the frame's detection (FrameFeatures v2 `instances`) whose mask holds
    /// the keypoint, 0 = background. Per frame: the same object has other indices in other
    /// frames.
    pub instance: u32,
}

impl Keypoint {
    /// Whether the keypoint has a stereo match.
    pub fn has_depth(&self) -> bool {
        self.depth > 0.0 && self.u_right >= 0.0
    }
}

/// The tracker's input: the features of one stereo frame (converted from `FrameFeatures`).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameObservation {
    /// Logical frame id.
    pub frame_id: u64,
    /// Capture stamp, nanoseconds.
    pub stamp_ns: u64,
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
}

/// ORB-SLAM2's scale pyramid: 8 levels, factor 1.2.
#[derive(Clone, Copy, Debug)]
pub struct ScalePyramid {
    /// Scale factor of each level.
    pub factors: [f64; 8],
    /// `1 / factor^2` of each level (information of a measurement).
    pub inv_sigma2: [f64; 8],
}

impl Default for ScalePyramid {
    fn default() -> Self {
        let mut factors = [1.0; 8];
        let mut inv_sigma2 = [1.0; 8];
        for l in 1..8 {
            factors[l] = factors[l - 1] * 1.2;
            inv_sigma2[l] = 1.0 / (factors[l] * factors[l]);
        }
        Self {
            factors,
            inv_sigma2,
        }
    }
}

impl ScalePyramid {
    /// Number of levels.
    pub const LEVELS: usize = 8;
    /// `ln(1.2)`.
    pub fn log_factor(&self) -> f64 {
        1.2f64.ln()
    }
    /// Scale of level `l` (clamped).
    pub fn factor(&self, l: u8) -> f64 {
        self.factors[(l as usize).min(7)]
    }
}

/// Keypoints bucketed in a 64 x 48 grid (ORB-SLAM2's `FRAME_GRID_COLS/ROWS`) for area queries.
#[derive(Clone, Debug)]
pub struct Grid {
    cols: usize,
    rows: usize,
    cell_w: f32,
    cell_h: f32,
    cells: Vec<Vec<u32>>,
}

impl Grid {
    /// Buckets `kps` over an image of the camera's size.
    pub fn new(cam: &StereoCamera, kps: &[Keypoint]) -> Self {
        let (cols, rows) = (64usize, 48usize);
        let cell_w = cam.width as f32 / cols as f32;
        let cell_h = cam.height as f32 / rows as f32;
        let mut cells = vec![Vec::new(); cols * rows];
        for (i, k) in kps.iter().enumerate() {
            let cx = (k.x / cell_w).floor();
            let cy = (k.y / cell_h).floor();
            if cx >= 0.0 && cy >= 0.0 && (cx as usize) < cols && (cy as usize) < rows {
                cells[cy as usize * cols + cx as usize].push(i as u32);
            }
        }
        Self {
            cols,
            rows,
            cell_w,
            cell_h,
            cells,
        }
    }

    /// Indices of keypoints within `r` pixels (square window, then exact) of `(x, y)` whose
    /// octave lies in `[min_level, max_level]`, in increasing index order per cell scan.
    pub fn features_in_area(
        &self,
        kps: &[Keypoint],
        x: f64,
        y: f64,
        r: f64,
        (min_level, max_level): (i32, i32),
        out: &mut Vec<usize>,
    ) {
        out.clear();
        let (x, y, r) = (x as f32, y as f32, r as f32);
        let c0 = ((x - r) / self.cell_w).floor().max(0.0) as usize;
        let c1 = ((x + r) / self.cell_w).floor();
        let r0 = ((y - r) / self.cell_h).floor().max(0.0) as usize;
        let r1 = ((y + r) / self.cell_h).floor();
        if c1 < 0.0 || r1 < 0.0 {
            return;
        }
        let c1 = (c1 as usize).min(self.cols - 1);
        let r1 = (r1 as usize).min(self.rows - 1);
        for cy in r0..=r1 {
            for cx in c0..=c1 {
                for &i in &self.cells[cy * self.cols + cx] {
                    let k = &kps[i as usize];
                    let lvl = k.octave as i32;
                    if lvl < min_level || lvl > max_level {
                        continue;
                    }
                    if (k.x - x).abs() < r && (k.y - y).abs() < r {
                        out.push(i as usize);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hamming_counts_bits() {
        let a = [0u8; 32];
        let mut b = [0u8; 32];
        b[0] = 0b1011;
        b[31] = 0xff;
        assert_eq!(hamming(&a, &b), 11);
        assert_eq!(hamming(&b, &b), 0);
    }
}
