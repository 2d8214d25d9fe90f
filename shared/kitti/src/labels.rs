//! KITTI tracking label files (`label_02/SSSS.txt`): one object per line.

use std::fmt::Write as _;
use std::path::Path;

use crate::error::{KittiError, read_text, write_bytes};

/// One line of a KITTI tracking label file.
///
/// `frame track_id type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]`;
/// `location` is the bottom centre of the 3D box in camera coordinates, `dimensions` are
/// (height, width, length) in metres.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackingLabel {
    /// Frame index.
    pub frame: u32,
    /// Track id (-1 for `DontCare`).
    pub track_id: i32,
    /// Object type (`Car`, `Van`, `Pedestrian`, `DontCare`, ...).
    pub kind: String,
    /// Truncation in [0, 1] (tracking files use 0, 1, 2 levels; stored as given).
    pub truncated: f64,
    /// Occlusion level: 0 visible, 1 partly, 2 largely occluded, 3 unknown.
    pub occluded: i32,
    /// Observation angle in radians, [-pi, pi].
    pub alpha: f64,
    /// 2D box in the left image: left, top, right, bottom (pixels).
    pub bbox: [f64; 4],
    /// 3D dimensions (height, width, length) in metres.
    pub dimensions: [f64; 3],
    /// Bottom centre of the 3D box in camera coordinates (metres).
    pub location: [f64; 3],
    /// Rotation around the camera y axis in radians, [-pi, pi].
    pub rotation_y: f64,
    /// Detection score (results files only).
    pub score: Option<f64>,
}

impl TrackingLabel {
    /// Formats the label as one line (no newline), numbers in shortest round-trip form.
    pub fn to_line(&self) -> String {
        let mut s = format!(
            "{} {} {} {} {} {}",
            self.frame, self.track_id, self.kind, self.truncated, self.occluded, self.alpha
        );
        for v in self
            .bbox
            .iter()
            .chain(&self.dimensions)
            .chain(&self.location)
            .chain(std::iter::once(&self.rotation_y))
        {
            let _ = write!(s, " {v}");
        }
        if let Some(score) = self.score {
            let _ = write!(s, " {score}");
        }
        s
    }

    /// Parses one line; `path` and `line` are for the error message.
    pub fn parse(path: &Path, line: usize, text: &str) -> Result<TrackingLabel, KittiError> {
        let tok: Vec<&str> = text.split_whitespace().collect();
        let err = |msg: String| KittiError::Parse {
            path: path.to_path_buf(),
            line,
            msg,
        };
        if tok.len() != 17 && tok.len() != 18 {
            return Err(err(format!(
                "a tracking label has 17 or 18 fields, got {}",
                tok.len()
            )));
        }
        let f = |i: usize, name: &str| -> Result<f64, KittiError> {
            match tok[i].parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(err(format!(
                    "field {name} is not a finite number: {:?}",
                    tok[i]
                ))),
            }
        };
        let int = |i: usize, name: &str| -> Result<i64, KittiError> {
            tok[i]
                .parse::<i64>()
                .map_err(|_| err(format!("field {name} is not an integer: {:?}", tok[i])))
        };
        let frame = u32::try_from(int(0, "frame")?)
            .map_err(|_| err(format!("negative frame {}", tok[0])))?;
        Ok(TrackingLabel {
            frame,
            track_id: int(1, "track_id")? as i32,
            kind: tok[2].to_string(),
            truncated: f(3, "truncated")?,
            occluded: int(4, "occluded")? as i32,
            alpha: f(5, "alpha")?,
            bbox: [f(6, "x1")?, f(7, "y1")?, f(8, "x2")?, f(9, "y2")?],
            dimensions: [f(10, "h")?, f(11, "w")?, f(12, "l")?],
            location: [f(13, "x")?, f(14, "y")?, f(15, "z")?],
            rotation_y: f(16, "rotation_y")?,
            score: if tok.len() == 18 {
                Some(f(17, "score")?)
            } else {
                None
            },
        })
    }
}

/// Reads a KITTI tracking label file.
pub fn read_tracking_labels(path: &Path) -> Result<Vec<TrackingLabel>, KittiError> {
    let text = read_text(path)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| TrackingLabel::parse(path, i + 1, l))
        .collect()
}

/// Writes a KITTI tracking label file.
pub fn write_tracking_labels(path: &Path, labels: &[TrackingLabel]) -> Result<(), KittiError> {
    let mut s = String::new();
    for l in labels {
        s.push_str(&l.to_line());
        s.push('\n');
    }
    write_bytes(path, s.as_bytes())
}
