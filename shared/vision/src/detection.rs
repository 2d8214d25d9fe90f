//! Detections (2D boxes with optional instance masks) and their readers: KITTI-MOTS instance
//! PNGs, KITTI-MOTS txt files (COCO RLE), and JSON box files like
//! `realdata/kitti-stereo-pair/cars.json`. Also [`DetectionQueue`], the frame-id matching and
//! "never block forever" policy of the front-end (see the crate docs for the contract).

use std::collections::BTreeMap;
use std::path::Path;

use crate::VisionError;
use crate::rle::RleMask;

/// Class id of cars (KITTI-MOTS convention, used project-wide).
pub const CLASS_CAR: u16 = 1;
/// Class id of pedestrians (KITTI-MOTS convention).
pub const CLASS_PEDESTRIAN: u16 = 2;
/// KITTI-MOTS "ignore region" class; readers drop it.
pub const CLASS_IGNORE: u16 = 10;

/// One detected object in the left image.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    /// Class (1 car, 2 pedestrian, as KITTI-MOTS).
    pub class_id: u16,
    /// Confidence in `[0, 1]` (1 for ground truth).
    pub score: f32,
    /// `[x_min, y_min, x_max, y_max]`, left image pixels (inclusive pixel centres).
    pub bbox: [f32; 4],
    /// Instance mask over the full left image, if the detector provides one.
    pub mask: Option<RleMask>,
    /// Instance/track id, stable across frames when the detector tracks; >= 1 (0 = none, such
    /// a detection still drives densification but tags no keypoint).
    pub track_id: u32,
}

impl Detection {
    /// Whether a level-0 point lies on the object: inside the mask (pixel `round(x), round(y)`)
    /// when there is one, else inside the box.
    pub fn covers(&self, x: f32, y: f32) -> bool {
        match &self.mask {
            Some(m) => m.contains(x.round() as i64, y.round() as i64),
            None => {
                x >= self.bbox[0] && x <= self.bbox[2] && y >= self.bbox[1] && y <= self.bbox[3]
            }
        }
    }

    /// Checks the fields; the error says which one is wrong.
    pub fn validate(&self) -> Result<(), String> {
        if !self.bbox.iter().all(|v| v.is_finite()) {
            return Err(format!("bbox has a non-finite value: {:?}", self.bbox));
        }
        if self.bbox[2] < self.bbox[0] || self.bbox[3] < self.bbox[1] {
            return Err(format!("bbox is inverted: {:?}", self.bbox));
        }
        if !self.score.is_finite() {
            return Err(format!("score is not finite: {}", self.score));
        }
        Ok(())
    }
}

fn mask_detection(object_id: u32, mask: RleMask) -> Option<Detection> {
    let class_id = (object_id / 1000) as u16;
    if class_id == CLASS_IGNORE || object_id == 0 {
        return None;
    }
    let b = mask.bbox()?;
    Some(Detection {
        class_id,
        score: 1.0,
        bbox: [b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32],
        mask: Some(mask),
        track_id: object_id,
    })
}

/// Detections from a KITTI-MOTS instance map: 16-bit values `class_id * 1000 + instance_id`
/// (0 background, 10000 ignore), one detection per object id in ascending order;
/// `track_id` is the object id.
pub fn detections_from_instance_map(
    width: u32,
    height: u32,
    ids: &[u16],
) -> Result<Vec<Detection>, VisionError> {
    if ids.len() != width as usize * height as usize {
        return Err(VisionError::Mask(format!(
            "instance map has {} pixels, expected {width}x{height}",
            ids.len()
        )));
    }
    let mut objects: BTreeMap<u16, Vec<u8>> = BTreeMap::new();
    for (i, &v) in ids.iter().enumerate() {
        if v != 0 {
            objects.entry(v).or_insert_with(|| vec![0u8; ids.len()])[i] = 1;
        }
    }
    let mut out = Vec::new();
    for (id, bm) in objects {
        let mask =
            RleMask::encode(width, height, &bm).map_err(|e| VisionError::Mask(e.to_string()))?;
        out.extend(mask_detection(id as u32, mask));
    }
    Ok(out)
}

/// Reads a KITTI-MOTS instance PNG (16-bit grey, through `nfslam-kitti`); errors name the
/// file.
pub fn read_mots_png(path: &Path) -> Result<Vec<Detection>, VisionError> {
    let (w, h, ids) = crate::io::read_png_u16(path)?;
    detections_from_instance_map(w, h, &ids).map_err(|e| e.in_file(path))
}

/// Reads a KITTI-MOTS txt file: lines `frame track_id class_id height width rle`; returns the
/// detections per frame (ignore regions dropped), frames ascending, objects in file order.
pub fn read_mots_txt(path: &Path) -> Result<BTreeMap<u64, Vec<Detection>>, VisionError> {
    let text = std::fs::read_to_string(path).map_err(|e| VisionError::io(path, e))?;
    parse_mots_txt(&text).map_err(|e| e.in_file(path))
}

/// Parses the text of a KITTI-MOTS txt file (see [`read_mots_txt`]).
pub fn parse_mots_txt(text: &str) -> Result<BTreeMap<u64, Vec<Detection>>, VisionError> {
    let mut out: BTreeMap<u64, Vec<Detection>> = BTreeMap::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let bad = |msg: String| VisionError::Parse {
            path: String::new(),
            line: ln + 1,
            msg,
        };
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 6 {
            return Err(bad(format!("expected 6 fields, found {}", f.len())));
        }
        let num = |i: usize, name: &str| -> Result<u64, VisionError> {
            f[i].parse::<u64>()
                .map_err(|_| bad(format!("field {name} is not an integer: {:?}", f[i])))
        };
        let frame = num(0, "frame")?;
        let track = num(1, "track_id")?;
        let class = num(2, "class_id")?;
        let h = num(3, "height")?;
        let w = num(4, "width")?;
        if w == 0 || h == 0 || w > 1 << 16 || h > 1 << 16 {
            return Err(bad(format!("bad image size {w}x{h}")));
        }
        let mask = RleMask::from_coco_string(w as u32, h as u32, f[5])
            .map_err(|e| bad(format!("rle: {e}")))?;
        if class as u16 == CLASS_IGNORE {
            continue;
        }
        let Some(b) = mask.bbox() else {
            continue;
        };
        out.entry(frame).or_default().push(Detection {
            class_id: class as u16,
            score: 1.0,
            bbox: [b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32],
            mask: Some(mask),
            track_id: track as u32,
        });
    }
    Ok(out)
}

#[derive(serde::Deserialize)]
struct BoxFile {
    cars: Vec<BoxEntry>,
}

#[derive(serde::Deserialize)]
struct BoxEntry {
    #[serde(rename = "box")]
    bbox: [f32; 4],
}

/// Reads a JSON box file `{"cars": [{"box": [x_min, y_min, x_max, y_max]}, ...]}` (as
/// `realdata/kitti-stereo-pair/cars.json`): class car, score 1, no mask, track ids 1, 2, ...
pub fn read_box_json(path: &Path) -> Result<Vec<Detection>, VisionError> {
    let text = std::fs::read_to_string(path).map_err(|e| VisionError::io(path, e))?;
    let file: BoxFile = serde_json::from_str(&text).map_err(|e| VisionError::Parse {
        path: path.display().to_string(),
        line: e.line(),
        msg: e.to_string(),
    })?;
    let mut out = Vec::new();
    for (i, c) in file.cars.iter().enumerate() {
        let d = Detection {
            class_id: CLASS_CAR,
            score: 1.0,
            bbox: c.bbox,
            mask: None,
            track_id: i as u32 + 1,
        };
        d.validate().map_err(|msg| VisionError::Parse {
            path: path.display().to_string(),
            line: 0,
            msg: format!("cars[{i}]: {msg}"),
        })?;
        out.push(d);
    }
    Ok(out)
}

/// What [`DetectionQueue::take`] found for a frame.
#[derive(Clone, Debug, PartialEq)]
pub enum DetectionLookup {
    /// The detector's message for this frame (possibly with zero objects).
    Found(Vec<Detection>),
    /// Still missing and the frame may still wait (`frames_waited < max_wait_frames`).
    Wait,
    /// Given up: proceed without ROI densification (counted in `missing`).
    GiveUp,
}

/// Matches detection messages to stereo frames by frame id with a bounded wait, counted in
/// frames of lag so that it is deterministic (the service adds a wall-clock bound in ms on top).
#[derive(Clone, Debug)]
pub struct DetectionQueue {
    pending: BTreeMap<u64, Vec<Detection>>,
    /// Frames a stereo frame may wait for its detections (0 = never wait).
    pub max_wait_frames: u64,
    /// Newest frame id seen from the camera.
    newest_frame: Option<u64>,
    /// Frames processed without detections because they were missing or late.
    pub missing: u64,
    /// Detection messages dropped because their frame was already processed.
    pub late: u64,
    processed_up_to: Option<u64>,
}

impl DetectionQueue {
    /// A queue allowing a lag of `max_wait_frames` frames.
    pub fn new(max_wait_frames: u64) -> Self {
        Self {
            pending: BTreeMap::new(),
            max_wait_frames,
            newest_frame: None,
            missing: 0,
            late: 0,
            processed_up_to: None,
        }
    }

    /// A detection message arrived.
    pub fn push_detections(&mut self, frame_id: u64, detections: Vec<Detection>) {
        if self.processed_up_to.is_some_and(|p| frame_id <= p) {
            self.late += 1;
            return;
        }
        self.pending.insert(frame_id, detections);
    }

    /// A stereo frame arrived (its id is the newest known).
    pub fn note_frame(&mut self, frame_id: u64) {
        self.newest_frame = Some(self.newest_frame.map_or(frame_id, |n| n.max(frame_id)));
    }

    /// Looks up the detections of `frame_id`: found, wait (the lag is still below the bound), or
    /// give up (counted). Found and give-up mark the frame processed and drop older entries.
    pub fn take(&mut self, frame_id: u64) -> DetectionLookup {
        if let Some(d) = self.pending.remove(&frame_id) {
            self.finish(frame_id);
            return DetectionLookup::Found(d);
        }
        let lag = self.newest_frame.map_or(0, |n| n.saturating_sub(frame_id));
        if lag < self.max_wait_frames {
            return DetectionLookup::Wait;
        }
        self.missing += 1;
        self.finish(frame_id);
        DetectionLookup::GiveUp
    }

    /// Gives up on `frame_id` now (the service's wall-clock bound expired).
    pub fn give_up(&mut self, frame_id: u64) {
        self.missing += 1;
        self.finish(frame_id);
    }

    fn finish(&mut self, frame_id: u64) {
        self.processed_up_to = Some(self.processed_up_to.map_or(frame_id, |p| p.max(frame_id)));
        self.pending = self.pending.split_off(&(frame_id + 1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mots_txt_decodes() {
        // Two frames; frame 0 has a car (track 1001) and an ignore region, frame 3 a pedestrian.
        let text = "0 1001 1 10 10 0b1:F\n0 10000 10 10 10 0b1:F\n3 2002 2 2 3 231\n";
        let d = parse_mots_txt(text).unwrap();
        assert_eq!(d.len(), 2);
        let car = &d[&0][0];
        assert_eq!(d[&0].len(), 1);
        assert_eq!((car.class_id, car.track_id), (CLASS_CAR, 1001));
        assert_eq!(car.bbox, [0.0, 0.0, 9.0, 9.0]);
        assert!(car.covers(4.0, 7.0) && !car.covers(5.0, 7.0));
        let ped = &d[&3][0];
        assert_eq!(ped.bbox, [1.0, 0.0, 2.0, 1.0]);
        assert_eq!(ped.mask.as_ref().unwrap().area(), 3);
        let err = parse_mots_txt("0 1001 1 10 10 0b1:\n").unwrap_err();
        assert!(err.to_string().contains("line 1"), "{err}");
        assert!(parse_mots_txt("0 1001 1 10\n").is_err());
    }

    #[test]
    fn instance_map_groups_objects() {
        // 4x2 map: car 1001 on the left, car 1002 right, ignore 10000 at one pixel.
        let ids = [1001, 1001, 0, 1002, 1001, 0, 10000, 1002];
        let d = detections_from_instance_map(4, 2, &ids).unwrap();
        assert_eq!(d.len(), 2);
        assert_eq!(d[0].track_id, 1001);
        assert_eq!(d[0].bbox, [0.0, 0.0, 1.0, 1.0]);
        assert_eq!(d[1].bbox, [3.0, 0.0, 3.0, 1.0]);
        assert!(detections_from_instance_map(4, 3, &ids).is_err());
    }

    #[test]
    fn queue_never_waits_forever() {
        let mut q = DetectionQueue::new(2);
        q.note_frame(0);
        assert_eq!(q.take(0), DetectionLookup::Wait);
        q.push_detections(0, vec![]);
        assert_eq!(q.take(0), DetectionLookup::Found(vec![]));
        q.note_frame(1);
        q.note_frame(2);
        assert_eq!(q.take(1), DetectionLookup::Wait);
        q.note_frame(3);
        assert_eq!(q.take(1), DetectionLookup::GiveUp);
        assert_eq!(q.missing, 1);
        q.push_detections(1, vec![]);
        assert_eq!(q.late, 1);
        let mut q0 = DetectionQueue::new(0);
        q0.note_frame(5);
        assert_eq!(q0.take(5), DetectionLookup::GiveUp);
    }
}

#[cfg(test)]
mod png_tests {
    use super::*;

    #[test]
    fn reads_a_16_bit_mots_png_and_reports_bad_files() {
        let dir = std::env::temp_dir().join(format!("nfslam-vision-mots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("000000.png");
        // 6x3 map: car 1003 at columns 1-2 of rows 0-1, pedestrian 2001 at (5, 2).
        let (w, h) = (6u32, 3u32);
        let mut ids = [0u16; 18];
        for &(x, y) in &[(1, 0), (2, 0), (1, 1), (2, 1)] {
            ids[y * 6 + x] = 1003;
        }
        ids[2 * 6 + 5] = 2001;
        {
            let f = std::fs::File::create(&path).unwrap();
            let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w, h);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
            let mut wr = enc.write_header().unwrap();
            let bytes: Vec<u8> = ids.iter().flat_map(|v| v.to_be_bytes()).collect();
            wr.write_image_data(&bytes).unwrap();
        }
        let d = read_mots_png(&path).unwrap();
        assert_eq!(d.len(), 2);
        assert_eq!((d[0].track_id, d[0].class_id), (1003, CLASS_CAR));
        assert_eq!(d[0].bbox, [1.0, 0.0, 2.0, 1.0]);
        assert_eq!(d[0].mask.as_ref().unwrap().area(), 4);
        assert_eq!((d[1].track_id, d[1].class_id), (2001, CLASS_PEDESTRIAN));
        std::fs::write(dir.join("bad.png"), b"not a png").unwrap();
        let err = read_mots_png(&dir.join("bad.png")).unwrap_err().to_string();
        assert!(err.contains("bad.png"), "{err}");
        // An 8-bit PNG is not an instance map: the error names the file and the format.
        {
            let f = std::fs::File::create(dir.join("grey8.png")).unwrap();
            let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w, h);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Eight);
            let mut wr = enc.write_header().unwrap();
            wr.write_image_data(&[0u8; 18]).unwrap();
        }
        let err = read_mots_png(&dir.join("grey8.png"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("grey8.png") && err.contains("16-bit"), "{err}");
        // A truncated file (header of the good one only).
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(dir.join("cut.png"), &bytes[..bytes.len() / 2]).unwrap();
        let err = read_mots_png(&dir.join("cut.png")).unwrap_err().to_string();
        assert!(err.contains("cut.png"), "{err}");
        let err = read_box_json(&dir.join("missing.json"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing.json"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
