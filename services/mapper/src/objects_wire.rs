//! The object messages between `nfslam-objects`' plain mirrors and FlatBuffers: ShapeJob and
//! ObjectUpdate out, ShapeResult in (field by field, the names are the schema's).

use nfslam_msgs::flatbuffers::{Allocator, FlatBufferBuilder, WIPOffset};
use nfslam_msgs::{self as msgs, Header, sim3_from_sim3_pose, sim3_pose_from_sim3};
use nfslam_objects::{FitConfig, FitStatus, ObjectState, ObjectUpdate, ShapeJob, ShapeResult};

/// The message value of a configuration.
pub fn config_msg(c: FitConfig) -> msgs::ShapeConfig {
    match c {
        FitConfig::Nf => msgs::ShapeConfig::Nf,
        FitConfig::NfMask => msgs::ShapeConfig::NfMask,
        FitConfig::Dsp => msgs::ShapeConfig::Dsp,
        FitConfig::DspStereo => msgs::ShapeConfig::DspStereo,
        FitConfig::Surface => msgs::ShapeConfig::Surface,
    }
}

fn config_of(c: msgs::ShapeConfig) -> Result<FitConfig, String> {
    Ok(match c {
        msgs::ShapeConfig::Nf => FitConfig::Nf,
        msgs::ShapeConfig::NfMask => FitConfig::NfMask,
        msgs::ShapeConfig::Dsp => FitConfig::Dsp,
        msgs::ShapeConfig::DspStereo => FitConfig::DspStereo,
        msgs::ShapeConfig::Surface => FitConfig::Surface,
        other => return Err(format!("unknown config {}", other.0)),
    })
}

fn status_of(s: msgs::ShapeStatus) -> Result<FitStatus, String> {
    Ok(match s {
        msgs::ShapeStatus::Converged => FitStatus::Converged,
        msgs::ShapeStatus::MaxIterations => FitStatus::MaxIterations,
        msgs::ShapeStatus::Diverged => FitStatus::Diverged,
        msgs::ShapeStatus::InvalidInput => FitStatus::InvalidInput,
        msgs::ShapeStatus::Failed => FitStatus::Failed,
        other => return Err(format!("unknown status {}", other.0)),
    })
}

fn state_msg(s: ObjectState) -> msgs::ObjectState {
    match s {
        ObjectState::Tentative => msgs::ObjectState::Tentative,
        ObjectState::Confirmed => msgs::ObjectState::Confirmed,
        ObjectState::Fitted => msgs::ObjectState::Fitted,
        ObjectState::Removed => msgs::ObjectState::Removed,
    }
}

/// A ShapeJob message.
pub fn shape_job<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    header: WIPOffset<Header<'a>>,
    j: &ShapeJob,
) -> WIPOffset<msgs::ShapeJob<'a>> {
    let views: Vec<_> = j
        .views
        .iter()
        .map(|v| {
            let mask = v.mask.as_ref().map(|m| fbb.create_vector(m.runs()));
            let occluders = v.occluders.as_ref().map(|m| fbb.create_vector(m.runs()));
            let depths: Vec<msgs::PixelDepth> = v
                .depths
                .iter()
                .map(|d| msgs::PixelDepth::new(d[0], d[1], d[2]))
                .collect();
            let depths = fbb.create_vector(&depths);
            let pose = msgs::pose_from_se3(&v.pose_wc);
            let calibration = msgs::calibration_from_camera(&v.camera);
            let b = msgs::Box2::new(v.bbox[0], v.bbox[1], v.bbox[2], v.bbox[3]);
            msgs::ShapeView::create(
                fbb,
                &msgs::ShapeViewArgs {
                    frame_id: v.frame_id,
                    pose: Some(&pose),
                    calibration: Some(&calibration),
                    box_: Some(&b),
                    mask_rle: mask,
                    depths: Some(depths),
                    occluder_rle: occluders,
                },
            )
        })
        .collect();
    let views = fbb.create_vector(&views);
    let points: Vec<msgs::Vec3> = j
        .points
        .iter()
        .map(|p| msgs::Vec3::new(p.x, p.y, p.z))
        .collect();
    let points = fbb.create_vector(&points);
    let init_code = fbb.create_vector(&j.init_code);
    let pose = sim3_pose_from_sim3(&j.init_pose);
    let dims = msgs::Vec3::new(j.dimensions.x, j.dimensions.y, j.dimensions.z);
    msgs::ShapeJob::create(
        fbb,
        &msgs::ShapeJobArgs {
            header: Some(header),
            object_id: j.object_id,
            revision: j.revision,
            worker: j.worker,
            config: config_msg(j.config),
            class_id: j.class_id,
            init_pose: Some(&pose),
            dimensions: Some(&dims),
            init_code: Some(init_code),
            points: Some(points),
            views: Some(views),
            max_iterations: j.max_iterations,
            seed: j.seed,
        },
    )
}

/// An ObjectUpdate message.
pub fn object_update<'a, A: Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    header: WIPOffset<Header<'a>>,
    u: &ObjectUpdate,
) -> WIPOffset<msgs::ObjectUpdate<'a>> {
    let code_w = fbb.create_vector(&u.code_w);
    let vertices: Vec<msgs::Vec3f> = u
        .mesh_vertices
        .iter()
        .map(|v| msgs::Vec3f::new(v[0], v[1], v[2]))
        .collect();
    let mesh_vertices = fbb.create_vector(&vertices);
    let triangles: Vec<u32> = u.mesh_triangles.iter().flatten().copied().collect();
    let mesh_triangles = fbb.create_vector(&triangles);
    let observations = fbb.create_vector(&u.observations);
    let pose = sim3_pose_from_sim3(&u.pose);
    let dims = msgs::Vec3::new(u.dimensions.x, u.dimensions.y, u.dimensions.z);
    msgs::ObjectUpdate::create(
        fbb,
        &msgs::ObjectUpdateArgs {
            header: Some(header),
            object_id: u.object_id,
            class_id: u.class_id,
            state: state_msg(u.state),
            pose: Some(&pose),
            dimensions: Some(&dims),
            code_w: Some(code_w),
            mesh_vertices: Some(mesh_vertices),
            mesh_triangles: Some(mesh_triangles),
            observations: Some(observations),
            fit_revision: u.fit_revision.map_or(0, |r| r + 1),
        },
    )
}

/// A ShapeResult message as the object map takes it; an error names what is malformed (the
/// result is then rejected: counted and logged, its job stays outstanding).
pub fn shape_result(r: &msgs::ShapeResult<'_>) -> Result<ShapeResult, String> {
    let what = |s: String| {
        format!(
            "shape result of object {} revision {}: {s}",
            r.object_id(),
            r.revision()
        )
    };
    let status = status_of(r.status()).map_err(&what)?;
    let config = config_of(r.config()).map_err(&what)?;
    let pose = match r.pose() {
        Some(p) => {
            sim3_from_sim3_pose(p).ok_or_else(|| what("pose is not a finite similarity".into()))?
        }
        None if !status.usable() => nfslam_geometry::Sim3::identity(),
        None => return Err(what("a usable fit without pose".into())),
    };
    let mut information = [0.0; 49];
    if let Some(i) = r.information().filter(|i| !i.is_empty()) {
        if i.len() != 49 {
            return Err(what(format!("information has {} values, not 49", i.len())));
        }
        for (k, v) in i.iter().enumerate() {
            information[k] = v;
        }
    }
    let d = r.dimensions().map_or([0.0; 3], |d| [d.x(), d.y(), d.z()]);
    let vertices: Vec<[f32; 3]> = r
        .mesh_vertices()
        .iter()
        .flat_map(|v| v.iter())
        .map(|v| [v.x(), v.y(), v.z()])
        .collect();
    let tri: Vec<u32> = r.mesh_triangles().iter().flat_map(|t| t.iter()).collect();
    if !tri.len().is_multiple_of(3) || tri.iter().any(|&i| i as usize >= vertices.len()) {
        return Err(what(format!(
            "{} triangle indices for {} vertices",
            tri.len(),
            vertices.len()
        )));
    }
    Ok(ShapeResult {
        object_id: r.object_id(),
        revision: r.revision(),
        worker: r.worker(),
        config,
        code_w: r.code_w().iter().flat_map(|c| c.iter()).collect(),
        code_z: r.code_z().iter().flat_map(|c| c.iter()).collect(),
        pose,
        information,
        dimensions: nalgebra::Vector3::new(d[0], d[1], d[2]),
        mesh_vertices: vertices,
        mesh_triangles: tri.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
        initial_cost: r.initial_cost(),
        final_cost: r.final_cost(),
        cost_surface: r.cost_surface(),
        cost_mask: r.cost_mask(),
        cost_depth: r.cost_depth(),
        cost_prior: r.cost_prior(),
        iterations: r.iterations(),
        status,
        reason: r.reason().unwrap_or_default().to_string(),
    })
}
