//! `nfslam eval objects RUN.mcap --gt DIR [--json]`.

use std::path::PathBuf;

use anyhow::Context as _;

use crate::estimates::Estimates;
use crate::evaluate::{EvalOptions, FrameMode, ObjectsReport, evaluate};
use crate::truth::{GroundTruth, RangeFilter, TruthOptions};

/// Arguments of `nfslam eval objects`.
#[derive(Debug, clap::Args)]
pub struct ObjectsArgs {
    /// The run's recording.
    pub recording: PathBuf,
    /// Ground truth: a sequence written by `nfslam sim`, or any KITTI-layout directory with
    /// tracking labels (`label_02` format) and velodyne scans.
    #[arg(long)]
    pub gt: PathBuf,
    /// Label file (default: `labels.txt`, `label_02.txt` or `label_02/*.txt` in the directory).
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Comparison frame: `camera` (through the nearest observing keyframe: object accuracy
    /// without trajectory drift) or `world`.
    #[arg(long, value_enum, default_value = "camera")]
    pub frame: FrameMode,
    /// 3D IoU a match needs.
    #[arg(long, default_value_t = nfslam_eval::objects::DEFAULT_IOU_THRESHOLD)]
    pub iou_threshold: f64,
    /// KITTI types that count as vehicles (comma separated).
    #[arg(long, default_value = "Car,Van", value_delimiter = ',')]
    pub classes: Vec<String>,
    /// A vehicle is expected to be found when seen within this distance (metres) ...
    #[arg(long, default_value_t = RangeFilter::default().max_distance)]
    pub max_distance: f64,
    /// ... with a 2D box at least this tall (pixels) ...
    #[arg(long, default_value_t = RangeFilter::default().min_height)]
    pub min_height: f64,
    /// ... and occlusion at most this (KITTI levels 0-2).
    #[arg(long, default_value_t = RangeFilter::default().max_occlusion)]
    pub max_occlusion: i32,
    /// Lidar points per vehicle for d_UCD (evenly strided).
    #[arg(long, default_value_t = TruthOptions::default().max_lidar_points)]
    pub max_lidar_points: usize,
    /// Surface samples per mesh for d_CD.
    #[arg(long, default_value_t = EvalOptions::default().chamfer_samples)]
    pub chamfer_samples: usize,
}

/// Evaluates one recording against one ground-truth directory.
pub fn objects_report(a: &ObjectsArgs) -> anyhow::Result<ObjectsReport> {
    let est = Estimates::read(&a.recording)?;
    let fallback: std::collections::BTreeMap<u32, nfslam_geometry::Se3> = est
        .camera_poses
        .iter()
        .filter_map(|(f, p)| u32::try_from(*f).ok().map(|f| (f, *p)))
        .collect();
    let gt = GroundTruth::load(
        &a.gt,
        &TruthOptions {
            classes: a.classes.clone(),
            range: RangeFilter {
                max_distance: a.max_distance,
                min_height: a.min_height,
                max_occlusion: a.max_occlusion,
            },
            max_lidar_points: a.max_lidar_points,
            labels: a.labels.clone(),
        },
        Some(&fallback),
    )
    .with_context(|| format!("ground truth {}", a.gt.display()))?;
    Ok(evaluate(
        a.recording.clone(),
        &est,
        &gt,
        &EvalOptions {
            iou_threshold: a.iou_threshold,
            frame: a.frame,
            chamfer_samples: a.chamfer_samples,
        },
    ))
}

/// Runs `nfslam eval objects`.
pub fn run_objects(a: ObjectsArgs) -> anyhow::Result<()> {
    let r = objects_report(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", r.to_text());
    }
    Ok(())
}
