//! `RleMask`, the project's instance-mask encoding (also carried on the bus), and the COCO
//! compressed RLE string codec used by KITTI-MOTS txt files.
//!
//! Encoding: alternating run lengths (`u32`) of 0s and 1s, starting with a 0-run (possibly of
//! length 0), row-major over the full `width x height` image; the runs sum to `width * height`.
//! Pixel `(x, y)` is pixel index `y * width + x`. Bounding boxes are inclusive pixel indices.

/// Errors of mask construction and decoding.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum MaskError {
    /// Runs do not add up to the image size.
    #[error("mask runs sum to {sum} but the image has {expected} pixels ({width}x{height})")]
    WrongSize {
        /// Sum of the runs.
        sum: u64,
        /// `width * height`.
        expected: u64,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// A bitmap of the wrong length.
    #[error("bitmap has {len} pixels, expected {expected}")]
    WrongBitmap {
        /// Given length.
        len: usize,
        /// Expected length.
        expected: usize,
    },
    /// A malformed COCO RLE string.
    #[error("bad COCO RLE string: {0}")]
    BadString(String),
}

/// A binary mask as row-major run lengths (see the module docs).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RleMask {
    width: u32,
    height: u32,
    runs: Vec<u32>,
    /// Start pixel index of each run (`starts[i] = runs[..i].sum()`).
    starts: Vec<u64>,
}

impl RleMask {
    /// Validates runs; an error when they do not sum to `width * height`.
    pub fn from_runs(width: u32, height: u32, runs: Vec<u32>) -> Result<Self, MaskError> {
        let mut starts = Vec::with_capacity(runs.len());
        let mut sum = 0u64;
        for &r in &runs {
            starts.push(sum);
            sum += r as u64;
        }
        let expected = width as u64 * height as u64;
        if sum != expected {
            return Err(MaskError::WrongSize {
                sum,
                expected,
                width,
                height,
            });
        }
        Ok(Self {
            width,
            height,
            runs,
            starts,
        })
    }

    /// Encodes a row-major bitmap (non-zero = inside).
    pub fn encode(width: u32, height: u32, bitmap: &[u8]) -> Result<Self, MaskError> {
        let expected = width as usize * height as usize;
        if bitmap.len() != expected {
            return Err(MaskError::WrongBitmap {
                len: bitmap.len(),
                expected,
            });
        }
        let mut runs = Vec::new();
        let mut current = false;
        let mut len = 0u32;
        for &p in bitmap {
            let v = p != 0;
            if v != current {
                runs.push(len);
                len = 0;
                current = v;
            }
            len += 1;
        }
        runs.push(len);
        Self::from_runs(width, height, runs)
    }

    /// Decodes into a row-major bitmap of 0/1 bytes.
    pub fn decode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.width as usize * self.height as usize);
        for (i, &r) in self.runs.iter().enumerate() {
            out.extend(std::iter::repeat_n((i % 2) as u8, r as usize));
        }
        out
    }

    /// Image width.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The run lengths.
    pub fn runs(&self) -> &[u32] {
        &self.runs
    }

    /// Whether pixel `(x, y)` is inside the mask (false outside the image).
    pub fn contains(&self, x: i64, y: i64) -> bool {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return false;
        }
        let idx = y as u64 * self.width as u64 + x as u64;
        // Last run whose start is <= idx (skipping empty runs).
        let pos = self.starts.partition_point(|&s| s <= idx);
        if pos == 0 {
            return false;
        }
        let mut i = pos - 1;
        while self.runs[i] == 0 {
            if i == 0 {
                return false;
            }
            i -= 1;
        }
        i % 2 == 1
    }

    /// Number of pixels inside.
    pub fn area(&self) -> u64 {
        self.runs.iter().skip(1).step_by(2).map(|&r| r as u64).sum()
    }

    /// Inclusive bounding box `[x_min, y_min, x_max, y_max]` in pixel indices; `None` if empty.
    pub fn bbox(&self) -> Option<[u32; 4]> {
        let w = self.width as u64;
        let mut b: Option<[u64; 4]> = None;
        for i in (1..self.runs.len()).step_by(2) {
            let len = self.runs[i] as u64;
            if len == 0 {
                continue;
            }
            let s = self.starts[i];
            let e = s + len - 1;
            let (y0, y1) = (s / w, e / w);
            let (x0, x1) = if y0 == y1 { (s % w, e % w) } else { (0, w - 1) };
            b = Some(match b {
                None => [x0, y0, x1, y1],
                Some(o) => [o[0].min(x0), o[1].min(y0), o[2].max(x1), o[3].max(y1)],
            });
        }
        b.map(|o| [o[0] as u32, o[1] as u32, o[2] as u32, o[3] as u32])
    }

    /// Decodes a COCO compressed RLE string (pycocotools `rleFrString`): counts over the pixels
    /// in column-major order (`x * height + y`), starting with a 0-run.
    pub fn from_coco_string(width: u32, height: u32, s: &str) -> Result<Self, MaskError> {
        let counts = coco_counts_from_string(s)?;
        let n = width as u64 * height as u64;
        let sum: u64 = counts.iter().map(|&c| c as u64).sum();
        if sum != n {
            return Err(MaskError::WrongSize {
                sum,
                expected: n,
                width,
                height,
            });
        }
        let (w, h) = (width as usize, height as usize);
        let mut bitmap = vec![0u8; w * h];
        let mut idx = 0usize;
        for (i, &c) in counts.iter().enumerate() {
            if i % 2 == 1 {
                for k in idx..idx + c as usize {
                    let (x, y) = (k / h, k % h);
                    bitmap[y * w + x] = 1;
                }
            }
            idx += c as usize;
        }
        Self::encode(width, height, &bitmap)
    }

    /// Encodes as a COCO compressed RLE string (column-major counts), the inverse of
    /// [`RleMask::from_coco_string`].
    pub fn to_coco_string(&self) -> String {
        let (w, h) = (self.width as usize, self.height as usize);
        let bitmap = self.decode();
        let mut counts = Vec::new();
        let mut current = 0u8;
        let mut len = 0u32;
        for x in 0..w {
            for y in 0..h {
                let v = bitmap[y * w + x];
                if v != current {
                    counts.push(len);
                    len = 0;
                    current = v;
                }
                len += 1;
            }
        }
        counts.push(len);
        coco_counts_to_string(&counts)
    }
}

/// pycocotools `rleFrString`.
pub fn coco_counts_from_string(s: &str) -> Result<Vec<u32>, MaskError> {
    let bytes = s.as_bytes();
    let mut counts: Vec<u32> = Vec::new();
    let mut p = 0usize;
    while p < bytes.len() {
        let mut x: i64 = 0;
        let mut k = 0u32;
        let mut more = true;
        while more {
            let Some(&ch) = bytes.get(p) else {
                return Err(MaskError::BadString(format!("truncated at byte {p}")));
            };
            if !(48..48 + 64).contains(&ch) {
                return Err(MaskError::BadString(format!(
                    "byte {p} ({:?}) outside the alphabet",
                    ch as char
                )));
            }
            if k > 12 {
                return Err(MaskError::BadString(format!("count too long at byte {p}")));
            }
            let c = (ch - 48) as i64;
            x |= (c & 0x1f) << (5 * k);
            more = c & 0x20 != 0;
            p += 1;
            k += 1;
            if !more && (c & 0x10) != 0 {
                x |= -1i64 << (5 * k);
            }
        }
        let m = counts.len();
        if m > 2 {
            x += counts[m - 2] as i64;
        }
        if x < 0 || x > u32::MAX as i64 {
            return Err(MaskError::BadString(format!(
                "count {} of value {x} out of range",
                m
            )));
        }
        counts.push(x as u32);
    }
    Ok(counts)
}

/// pycocotools `rleToString`.
pub fn coco_counts_to_string(counts: &[u32]) -> String {
    let mut s = String::new();
    for i in 0..counts.len() {
        let mut x = counts[i] as i64;
        if i > 2 {
            x -= counts[i - 2] as i64;
        }
        let mut more = true;
        while more {
            let mut c = (x & 0x1f) as u8;
            x >>= 5;
            more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            s.push((c + 48) as char);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_queries() {
        let (w, h) = (7u32, 5u32);
        let mut bm = vec![0u8; 35];
        for &(x, y) in &[(2, 1), (3, 1), (4, 1), (6, 1), (0, 2), (3, 3), (4, 3)] {
            bm[y * 7 + x] = 1;
        }
        let m = RleMask::encode(w, h, &bm).unwrap();
        assert_eq!(m.decode(), bm);
        assert_eq!(m.area(), 7);
        assert_eq!(m.bbox(), Some([0, 1, 6, 3]));
        for y in 0..5 {
            for x in 0..7 {
                assert_eq!(m.contains(x, y), bm[(y * 7 + x) as usize] == 1, "({x},{y})");
            }
        }
        assert!(!m.contains(-1, 0) && !m.contains(7, 0));
        // Starting with a 1 gives a leading empty 0-run.
        let m1 = RleMask::encode(2, 1, &[1, 0]).unwrap();
        assert_eq!(m1.runs(), &[0, 1, 1]);
        assert!(m1.contains(0, 0) && !m1.contains(1, 0));
        assert_eq!(RleMask::from_runs(w, h, m.runs().to_vec()).unwrap(), m);
        assert!(RleMask::from_runs(3, 3, vec![4, 4]).is_err());
        // COCO string round trip.
        let s = m.to_coco_string();
        assert_eq!(RleMask::from_coco_string(w, h, &s).unwrap(), m);
    }

    #[test]
    fn empty_and_full_masks() {
        let e = RleMask::encode(3, 2, &[0; 6]).unwrap();
        assert_eq!(e.area(), 0);
        assert_eq!(e.bbox(), None);
        let f = RleMask::encode(3, 2, &[1; 6]).unwrap();
        assert_eq!(f.runs(), &[0, 6]);
        assert_eq!(f.bbox(), Some([0, 0, 2, 1]));
    }

    #[test]
    fn decodes_hand_made_coco_string() {
        // 10x10 mask, column-major counts [0, 50, 10, 40]: columns 0-4 set, 5 clear, 6-9 set.
        // Encoded by hand with pycocotools' scheme: 0 -> '0'; 50 -> 'b' '1' (18 | 0x20, then 1);
        // 10 -> ':'; 40 - 50 = -10 -> 'F' (22, sign bit 0x10 set).
        assert_eq!(
            coco_counts_from_string("0b1:F").unwrap(),
            vec![0, 50, 10, 40]
        );
        assert_eq!(coco_counts_to_string(&[0, 50, 10, 40]), "0b1:F");
        let m = RleMask::from_coco_string(10, 10, "0b1:F").unwrap();
        assert_eq!(m.area(), 90);
        for y in 0..10 {
            for x in 0..10 {
                assert_eq!(m.contains(x, y), x != 5);
            }
        }
        // Small one: h=2, w=3, rows [0 1 1; 0 1 0] -> column-major 0 0 1 1 1 0 -> "231".
        let m = RleMask::from_coco_string(3, 2, "231").unwrap();
        assert_eq!(m.decode(), vec![0, 1, 1, 0, 1, 0]);
        assert!(RleMask::from_coco_string(3, 2, "23").is_err());
        assert!(RleMask::from_coco_string(3, 2, "2 1").is_err());
    }
}
