//! ShapeJob v3 (the message) to `nfslam_objects::messages::ShapeJob` and
//! `nfslam_objects::messages::ShapeResult` back to ShapeResult v3, field by field (names are
//! the schema's on both sides).
//!
//! Decoding fails only on what the message itself gets wrong (a missing required field, an
//! unknown configuration, a pose that is not a similarity, a malformed mask): the worker then
//! answers `InvalidInput` naming the field and the view. Everything about the values (no
//! points, NaN points, a degenerate box, a view behind the camera) is judged by the shape
//! library's validation, which gives its own `InvalidInput` reason.

use nalgebra::Vector3;
use nfslam_msgs::flatbuffers::{Allocator, FlatBufferBuilder, WIPOffset};
use nfslam_msgs::{
    Header, ShapeConfig, ShapeResultArgs, ShapeStatus, Vec3, Vec3f, sim3_from_sim3_pose,
    sim3_pose_from_sim3,
};
use nfslam_objects::messages::{self as om, FitConfig, FitStatus};
use nfslam_vision::RleMask;

/// The library configuration of a message configuration.
pub fn config_of(c: ShapeConfig) -> Result<FitConfig, String> {
    Ok(match c {
        ShapeConfig::Nf => FitConfig::Nf,
        ShapeConfig::NfMask => FitConfig::NfMask,
        ShapeConfig::Dsp => FitConfig::Dsp,
        ShapeConfig::DspStereo => FitConfig::DspStereo,
        ShapeConfig::Surface => FitConfig::Surface,
        other => return Err(format!("config: unknown value {}", other.0)),
    })
}

/// The message configuration of a library configuration.
pub fn shape_config(c: FitConfig) -> ShapeConfig {
    match c {
        FitConfig::Nf => ShapeConfig::Nf,
        FitConfig::NfMask => ShapeConfig::NfMask,
        FitConfig::Dsp => ShapeConfig::Dsp,
        FitConfig::DspStereo => ShapeConfig::DspStereo,
        FitConfig::Surface => ShapeConfig::Surface,
    }
}

fn status(s: FitStatus) -> ShapeStatus {
    match s {
        FitStatus::Converged => ShapeStatus::Converged,
        FitStatus::MaxIterations => ShapeStatus::MaxIterations,
        FitStatus::Diverged => ShapeStatus::Diverged,
        FitStatus::InvalidInput => ShapeStatus::InvalidInput,
        FitStatus::Failed => ShapeStatus::Failed,
    }
}

/// The job of a message (see the module docs for what fails).
pub fn job_of(m: &nfslam_msgs::ShapeJob<'_>) -> Result<om::ShapeJob, String> {
    let config = config_of(m.config())?;
    let p = m.init_pose().ok_or("init_pose is missing")?;
    let init_pose = sim3_from_sim3_pose(p).ok_or_else(|| {
        format!(
            "init_pose is not a finite similarity with a positive scale (scale {})",
            p.scale()
        )
    })?;
    let dimensions = m
        .dimensions()
        .map(|d| Vector3::new(d.x(), d.y(), d.z()))
        .ok_or("dimensions are missing")?;
    let mut views = Vec::new();
    for (k, v) in m.views().iter().flat_map(|v| v.iter()).enumerate() {
        let frame = v.frame_id();
        let what = |s: &str| format!("view {k} (frame {frame}): {s}");
        let pose = v.pose().ok_or_else(|| what("pose is missing"))?;
        let c = v
            .calibration()
            .ok_or_else(|| what("calibration is missing"))?;
        let camera = nfslam_msgs::camera_from_calibration(c);
        let b = v.box_().ok_or_else(|| what("box is missing"))?;
        let mask = match v.mask_rle() {
            Some(runs) if !runs.is_empty() => Some(
                RleMask::from_runs(camera.width, camera.height, runs.iter().collect())
                    .map_err(|e| what(&format!("mask: {e}")))?,
            ),
            _ => None,
        };
        let occluders = match v.occluder_rle() {
            Some(runs) if !runs.is_empty() => Some(
                RleMask::from_runs(camera.width, camera.height, runs.iter().collect())
                    .map_err(|e| what(&format!("occluders: {e}")))?,
            ),
            _ => None,
        };
        views.push(om::ShapeView {
            frame_id: frame,
            pose_wc: nfslam_msgs::se3_from_pose(pose),
            camera,
            bbox: [b.x_min(), b.y_min(), b.x_max(), b.y_max()],
            mask,
            occluders,
            depths: v
                .depths()
                .iter()
                .flat_map(|d| d.iter())
                .map(|d| [d.u(), d.v(), d.depth()])
                .collect(),
        });
    }
    Ok(om::ShapeJob {
        object_id: m.object_id(),
        revision: m.revision(),
        worker: m.worker(),
        config,
        class_id: m.class_id(),
        init_pose,
        dimensions,
        init_code: m
            .init_code()
            .map(|c| c.iter().collect())
            .unwrap_or_default(),
        points: m
            .points()
            .iter()
            .flat_map(|v| v.iter())
            .map(|p| Vector3::new(p.x(), p.y(), p.z()))
            .collect(),
        views,
        max_iterations: m.max_iterations(),
        seed: m.seed(),
    })
}

/// The answer to a job that could not be decoded: `InvalidInput` with the reason, the job's
/// identity fields copied.
pub fn undecodable(m: &nfslam_msgs::ShapeJob<'_>, reason: String) -> Undecodable {
    Undecodable {
        object_id: m.object_id(),
        revision: m.revision(),
        worker: m.worker(),
        config: m.config(),
        reason,
    }
}

/// Identity of a job that could not be decoded, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Undecodable {
    /// The job's object.
    pub object_id: u64,
    /// The job's revision.
    pub revision: u32,
    /// The job's worker.
    pub worker: u32,
    /// The job's configuration (echoed as it came).
    pub config: ShapeConfig,
    /// Why it cannot be decoded.
    pub reason: String,
}

/// The ShapeResult of a fitted job.
pub fn shape_result<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    header: WIPOffset<Header<'a>>,
    r: &om::ShapeResult,
) -> WIPOffset<nfslam_msgs::ShapeResult<'a>> {
    let code_w = fbb.create_vector(&r.code_w);
    let code_z = fbb.create_vector(&r.code_z);
    let information = fbb.create_vector(&r.information);
    let vertices: Vec<Vec3f> = r
        .mesh_vertices
        .iter()
        .map(|v| Vec3f::new(v[0], v[1], v[2]))
        .collect();
    let mesh_vertices = fbb.create_vector(&vertices);
    let triangles: Vec<u32> = r.mesh_triangles.iter().flatten().copied().collect();
    let mesh_triangles = fbb.create_vector(&triangles);
    let reason = fbb.create_string(&r.reason);
    let pose = sim3_pose_from_sim3(&r.pose);
    let dims = Vec3::new(r.dimensions.x, r.dimensions.y, r.dimensions.z);
    nfslam_msgs::ShapeResult::create(
        fbb,
        &ShapeResultArgs {
            header: Some(header),
            object_id: r.object_id,
            revision: r.revision,
            worker: r.worker,
            config: shape_config(r.config),
            code_w: Some(code_w),
            code_z: Some(code_z),
            pose: Some(&pose),
            information: Some(information),
            dimensions: Some(&dims),
            mesh_vertices: Some(mesh_vertices),
            mesh_triangles: Some(mesh_triangles),
            initial_cost: r.initial_cost,
            final_cost: r.final_cost,
            cost_surface: r.cost_surface,
            cost_mask: r.cost_mask,
            cost_depth: r.cost_depth,
            cost_prior: r.cost_prior,
            iterations: r.iterations,
            status: status(r.status),
            reason: Some(reason),
        },
    )
}

/// The ShapeResult of a job that could not be decoded (no pose, code or mesh).
pub fn undecodable_result<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    header: WIPOffset<Header<'a>>,
    u: &Undecodable,
) -> WIPOffset<nfslam_msgs::ShapeResult<'a>> {
    let reason = fbb.create_string(&u.reason);
    nfslam_msgs::ShapeResult::create(
        fbb,
        &ShapeResultArgs {
            header: Some(header),
            object_id: u.object_id,
            revision: u.revision,
            worker: u.worker,
            config: u.config,
            status: ShapeStatus::InvalidInput,
            reason: Some(reason),
            ..Default::default()
        },
    )
}
