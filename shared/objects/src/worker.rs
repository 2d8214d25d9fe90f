//! The shape worker's computation as a library: a [`ShapeJob`] in, a [`ShapeResult`] out.
//!
//! The job becomes an `nfslam_shape::object::ObjectProblem` (views with their masks cut to the
//! box window, depths, warm-start latent), `fit_object` fits code and 7-DoF pose, and the fitted
//! code is meshed by marching cubes at [`Worker::mesh_resolution`] cells per axis over the
//! decoder's unit cube (default [`MESH_RESOLUTION`]), scaled into the object frame (metres);
//! the result's dimensions are the mesh's tight box. An object's first job (no warm-start
//! code) is fitted from its initial heading and from the opposite one ([`turned_round`]), and
//! the lower final cost wins: the box initialisation cannot tell front from back. Input the
//! fit rejects, a job that cannot even be converted, or one [`validate`] rejects (no points, a
//! NaN point, a degenerate box, a view with a degenerate 2D box or with the object behind its
//! camera) gives status `InvalidInput` with the reason; a fit whose mesh is empty keeps the
//! job's dimensions. Deterministic: the same job gives the same bytes.

use nfslam_geometry::Sim3;
use nfslam_shape::ShapeModel;
use nfslam_shape::object::{
    Box2, Camera, Config, DepthSample, FitStatus as ShapeStatus, Mask, ObjectFitOptions,
    ObjectFitter, ObjectProblem, View,
};
use nfslam_shape::pose::Similarity;

use crate::messages::{FitConfig, FitStatus, ShapeJob, ShapeResult};
use nfslam_vision::rle::RleMask;

/// Marching-cubes cells per axis of the published meshes (over the decoder's `[-1, 1]^3`:
/// about 7 cm per cell for a 4.5 m car).
pub const MESH_RESOLUTION: usize = 32;

/// A `T_world_x` as the shape library's similarity.
pub fn similarity(t: &Sim3) -> Similarity {
    let q = t.isometry.rotation.coords;
    let v = t.isometry.translation.vector;
    Similarity::from_quaternion([q.x, q.y, q.z, q.w], [v.x, v.y, v.z], t.scaling())
}

/// The shape library's similarity as a `Sim3` (`None` when not a valid similarity).
pub fn sim3(s: &Similarity) -> Option<Sim3> {
    if !s.is_valid() {
        return None;
    }
    let q = s.quaternion();
    let rot = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q[3], q[0], q[1], q[2],
    ));
    let t = nalgebra::Translation3::new(s.translation[0], s.translation[1], s.translation[2]);
    Some(Sim3::from_parts(t, rot, s.scale))
}

fn config_of(c: FitConfig) -> Config {
    match c {
        FitConfig::Nf => Config::Nf,
        FitConfig::NfMask => Config::NfMask,
        FitConfig::Dsp => Config::Dsp,
        FitConfig::DspStereo => Config::DspStereo,
        FitConfig::Surface => Config::Surface,
    }
}

/// The fit problem of a job (masks and occluders cut to their box window, which the shape
/// library samples rays in).
pub fn problem_of(job: &ShapeJob) -> ObjectProblem {
    let views = job
        .views
        .iter()
        .map(|v| {
            let c = &v.camera;
            let b = v.bbox;
            let window = |m: &RleMask| {
                if !b.iter().all(|x| x.is_finite()) || b[2] < b[0] || b[3] < b[1] {
                    return None;
                }
                let x0 = b[0].max(0.0).floor() as u32;
                let y0 = b[1].max(0.0).floor() as u32;
                let x1 = (b[2].ceil() as u32).min(m.width().saturating_sub(1));
                let y1 = (b[3].ceil() as u32).min(m.height().saturating_sub(1));
                (x1 >= x0 && y1 >= y0).then(|| {
                    Mask::from_fn(x0, y0, x1 - x0 + 1, y1 - y0 + 1, |x, y| {
                        m.contains(x as i64, y as i64)
                    })
                })
            };
            let mask = v.mask.as_ref().and_then(window);
            let occluded = v.occluders.as_ref().and_then(window);
            View {
                frame_id: v.frame_id,
                t_world_camera: similarity(&Sim3::from_isometry(v.pose_wc, 1.0)),
                camera: Camera {
                    fx: c.fx,
                    fy: c.fy,
                    cx: c.cx,
                    cy: c.cy,
                    width: c.width,
                    height: c.height,
                },
                bbox: Box2 {
                    x_min: b[0] as f64,
                    y_min: b[1] as f64,
                    x_max: b[2] as f64,
                    y_max: b[3] as f64,
                },
                mask,
                occluded,
                depths: v
                    .depths
                    .iter()
                    .map(|d| DepthSample {
                        u: d[0] as f64,
                        v: d[1] as f64,
                        depth: d[2] as f64,
                    })
                    .collect(),
            }
        })
        .collect();
    ObjectProblem {
        points: job.points.iter().map(|p| [p.x, p.y, p.z]).collect(),
        lidar_points: Vec::new(),
        views,
        t_world_object: similarity(&job.init_pose),
        init_latent: (!job.init_code.is_empty())
            .then(|| job.init_code.iter().map(|&v| v as f64).collect()),
        seed: job.seed,
    }
}

/// A pose turned by 180 degrees about its own vertical axis (object y, down): the same box
/// facing the other way.
pub fn turned_round(t: &Sim3) -> Sim3 {
    let turn = nalgebra::UnitQuaternion::from_axis_angle(
        &nalgebra::Vector3::y_axis(),
        std::f64::consts::PI,
    );
    let mut out = *t;
    out.isometry.rotation = t.isometry.rotation * turn;
    out
}

/// What makes a job unusable before any fit: no points or a non-finite one (the fit alone would
/// drop it silently), a 3D box that is not a box (dimensions not finite and positive), a view
/// whose 2D box is degenerate (not finite, or empty), or a view whose camera has the object's
/// initial centre behind it (the mapper only sends views that see the object; the fit alone
/// would skip it). The reason names the point or the view (index and frame). The fit itself
/// rejects non-finite poses and codes of the wrong size.
pub fn validate(job: &ShapeJob) -> Result<(), String> {
    if job.points.is_empty() {
        return Err("no points (a job carries the object's map points)".into());
    }
    if let Some((k, p)) = job
        .points
        .iter()
        .enumerate()
        .find(|(_, p)| !p.iter().all(|v| v.is_finite()))
    {
        return Err(format!(
            "point {k} of {} is not finite ({}, {}, {})",
            job.points.len(),
            p.x,
            p.y,
            p.z
        ));
    }
    let d = job.dimensions;
    if !d.iter().all(|v| v.is_finite() && *v > 0.0) {
        return Err(format!(
            "degenerate box: dimensions {:.3} x {:.3} x {:.3} m (each must be finite and positive)",
            d.x, d.y, d.z
        ));
    }
    let centre = job.init_pose.isometry.translation.vector;
    for (k, v) in job.views.iter().enumerate() {
        let [x0, y0, x1, y1] = v.bbox;
        if !(v.bbox.iter().all(|c| c.is_finite()) && x1 > x0 && y1 > y0) {
            return Err(format!(
                "view {k} (frame {}): degenerate 2D box [{x0}, {y0}, {x1}, {y1}] px",
                v.frame_id
            ));
        }
        let in_camera = v.pose_wc.inverse_transform_point(&centre.into());
        if in_camera.z.is_nan() || in_camera.z <= 0.0 {
            return Err(format!(
                "view {k} (frame {}): the object (centre at z = {:.2} m in the camera frame) is behind the camera",
                v.frame_id, in_camera.z
            ));
        }
    }
    Ok(())
}

/// A shape worker: the model, reusable fit buffers, the mesh resolution.
pub struct Worker {
    model: ShapeModel,
    fitter: ObjectFitter,
    /// Marching-cubes cells per axis.
    pub mesh_resolution: usize,
    /// Fit an object's first job (empty `init_code`) from both headings and keep the lower
    /// final cost (default true; twice the time of a first job).
    pub both_headings: bool,
}

impl std::fmt::Debug for Worker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Worker")
            .field("mesh_resolution", &self.mesh_resolution)
            .field("both_headings", &self.both_headings)
            .finish()
    }
}

impl Worker {
    /// A worker for a model.
    pub fn new(model: ShapeModel) -> Self {
        let fitter = ObjectFitter::new(&model, 256);
        Self {
            model,
            fitter,
            mesh_resolution: MESH_RESOLUTION,
            both_headings: true,
        }
    }

    /// Fits one job.
    pub fn run(&mut self, job: &ShapeJob) -> ShapeResult {
        self.run_with_lidar(job, Vec::new())
    }

    /// Fits one job with lidar points (world frame; the `dsp` configuration's SDF term reads
    /// them, [`crate::lidar`] selects them from a sequence's scans).
    pub fn run_with_lidar(&mut self, job: &ShapeJob, lidar_points: Vec<[f64; 3]>) -> ShapeResult {
        let mut out = ShapeResult {
            object_id: job.object_id,
            revision: job.revision,
            worker: job.worker,
            config: job.config,
            code_w: Vec::new(),
            code_z: Vec::new(),
            pose: job.init_pose,
            information: [0.0; 49],
            dimensions: job.dimensions,
            mesh_vertices: Vec::new(),
            mesh_triangles: Vec::new(),
            initial_cost: 0.0,
            final_cost: 0.0,
            cost_surface: 0.0,
            cost_mask: 0.0,
            cost_depth: 0.0,
            cost_prior: 0.0,
            iterations: 0,
            status: FitStatus::InvalidInput,
            reason: String::new(),
        };
        if let Err(e) = validate(job) {
            out.reason = format!("object {} revision {}: {e}", job.object_id, job.revision);
            return out;
        }
        let mut opts = ObjectFitOptions::for_config(config_of(job.config));
        opts.max_iterations = job.max_iterations.max(1) as usize;
        let mut problem = problem_of(job);
        problem.lidar_points = lidar_points;
        let mut fit = match self.fitter.fit(&self.model, &problem, &opts) {
            Ok(f) => f,
            Err(e) => {
                out.reason = format!("object {} revision {}: {e}", job.object_id, job.revision);
                return out;
            }
        };
        // A first fit (no warm start) also starts from the opposite heading: the box
        // initialisation cannot tell a car's front from its back (it takes the direction of
        // travel) and a local fit never turns a car round. The lower final cost wins.
        if self.both_headings && job.init_code.is_empty() {
            problem.t_world_object = similarity(&turned_round(&job.init_pose));
            if let Ok(other) = self.fitter.fit(&self.model, &problem, &opts) {
                let usable = |s: ShapeStatus| {
                    matches!(s, ShapeStatus::Converged | ShapeStatus::MaxIterations)
                };
                if usable(other.status)
                    && (!usable(fit.status) || other.final_cost < fit.final_cost)
                {
                    fit = other;
                }
            }
        }
        let Some(pose) = sim3(&fit.t_world_object) else {
            out.status = FitStatus::Diverged;
            out.reason = "fitted pose is not a valid similarity".into();
            return out;
        };
        out.status = match fit.status {
            ShapeStatus::Converged => FitStatus::Converged,
            ShapeStatus::MaxIterations => FitStatus::MaxIterations,
            ShapeStatus::Diverged => FitStatus::Diverged,
            ShapeStatus::Failed => FitStatus::Failed,
        };
        if !out.status.usable() {
            out.reason = format!(
                "fit ended {:?} after {} evaluations",
                fit.status, fit.iterations
            );
        }
        out.pose = pose;
        for a in 0..7 {
            for b in 0..7 {
                out.information[a * 7 + b] = fit.information[a][b];
            }
        }
        out.code_w = fit.latent.iter().map(|&v| v as f32).collect();
        out.code_z = fit.code.iter().map(|&v| v as f32).collect();
        out.initial_cost = fit.initial_cost;
        out.final_cost = fit.final_cost;
        out.cost_surface = fit.costs.surface;
        out.cost_mask = fit.costs.mask;
        out.cost_depth = fit.costs.depth;
        out.cost_prior = fit.costs.prior;
        out.iterations = fit.iterations as u32;
        // Any code dimension (16 for NF-DeepSDF, 64 for the DSP-SLAM baseline's DeepSDF).
        if out.status.usable() && fit.code.len() == self.model.code_dim() {
            let mesh =
                nfslam_shape::mesh::decoder_mesh(&self.model, &fit.code, self.mesh_resolution);
            let s = pose.scaling();
            let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for v in &mesh.vertices {
                let p = [v[0] * s, v[1] * s, v[2] * s];
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
                out.mesh_vertices
                    .push([p[0] as f32, p[1] as f32, p[2] as f32]);
            }
            out.mesh_triangles = mesh.triangles;
            if !mesh.vertices.is_empty() {
                out.dimensions =
                    nalgebra::Vector3::new(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    use nalgebra::{Point3, Translation3};
    use nfslam_geometry::{Se3, StereoCamera};

    use crate::messages::ShapeView;

    /// A parked car 12 m ahead and 3 m right: the model's mean shape (code 0) placed by a
    /// known `T_world_object`, its surface points as the job's points, one view; the job
    /// starts 0.3 m and 0.08 rad off.
    fn car_job(model: &ShapeModel) -> (ShapeJob, Sim3) {
        let truth = Sim3::from_parts(
            Translation3::new(3.0, 0.9, 12.0),
            UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0),
            2.4,
        );
        let mean = nfslam_shape::mesh::decoder_mesh(model, &vec![0.0; model.code_dim()], 24);
        let points: Vec<Vector3<f64>> = mean
            .vertices
            .iter()
            .step_by(7)
            .map(|v| (truth * Point3::new(v[0], v[1], v[2])).coords)
            .collect();
        let init = Sim3::from_parts(
            Translation3::new(3.2, 0.9, 12.22),
            UnitQuaternion::from_euler_angles(0.0, 0.38, 0.0),
            2.4,
        );
        let job = ShapeJob {
            object_id: 3,
            revision: 0,
            worker: 1,
            config: FitConfig::Surface,
            class_id: 1,
            init_pose: init,
            dimensions: Vector3::new(4.4, 1.5, 1.8),
            init_code: Vec::new(),
            points,
            views: vec![ShapeView {
                frame_id: 40,
                pose_wc: Se3::identity(),
                camera: StereoCamera::kitti_00(),
                bbox: [700.0, 150.0, 1000.0, 280.0],
                mask: None,
                occluders: None,
                depths: Vec::new(),
            }],
            max_iterations: 30,
            seed: 11,
        };
        (job, truth)
    }

    fn model() -> ShapeModel {
        ShapeModel::load(&ShapeModel::default_nf_path()).expect("shipped NF-DeepSDF weights")
    }

    #[test]
    fn a_job_is_fitted_onto_its_points_with_a_mesh_and_is_deterministic() {
        let model = model();
        let (job, truth) = car_job(&model);
        let mut w = Worker::new(model);
        let r = w.run(&job);
        assert!(r.status.usable(), "{:?}: {}", r.status, r.reason);
        assert_eq!((r.object_id, r.revision, r.worker), (3, 0, 1));
        let before =
            (job.init_pose.isometry.translation.vector - truth.isometry.translation.vector).norm();
        let after = (r.pose.isometry.translation.vector - truth.isometry.translation.vector).norm();
        assert!(
            after < 0.5 * before,
            "centre error {after} m (started {before} m)"
        );
        assert!(r.final_cost < r.initial_cost);
        assert!(!r.mesh_vertices.is_empty() && !r.mesh_triangles.is_empty());
        let n = r.mesh_vertices.len() as u32;
        assert!(r.mesh_triangles.iter().flatten().all(|&i| i < n));
        // Dimensions: the mesh's tight box, about a car's.
        assert!(
            r.dimensions.x > 2.5 && r.dimensions.x < 6.5,
            "{:?}",
            r.dimensions
        );
        assert!(r.information.iter().all(|v| v.is_finite()));
        assert_eq!(w.run(&job), r, "same job, same result");
    }

    #[test]
    fn bad_jobs_give_invalid_input_with_a_reason() {
        let model = model();
        let (good, _) = car_job(&model);
        let mut w = Worker::new(model);
        let mut no_points = good.clone();
        no_points.points.clear();
        let mut nan_points = good.clone();
        nan_points.points.iter_mut().for_each(|p| p.x = f64::NAN);
        let mut bad_pose = good.clone();
        bad_pose.init_pose = Sim3::from_parts(
            Translation3::new(f64::NAN, 0.0, 0.0),
            UnitQuaternion::identity(),
            2.4,
        );
        let mut bad_code = good.clone();
        bad_code.init_code = vec![0.0; 3];
        for (what, job) in [
            ("no points", &no_points),
            ("NaN points", &nan_points),
            ("NaN pose", &bad_pose),
            ("code of the wrong size", &bad_code),
        ] {
            let r = w.run(job);
            assert_eq!(r.status, FitStatus::InvalidInput, "{what}: {:?}", r.status);
            assert!(
                r.reason.contains("object 3 revision 0"),
                "{what}: {}",
                r.reason
            );
            assert!(r.mesh_vertices.is_empty(), "{what}");
        }
        // A degenerate box (3D or 2D) or a view behind the camera, named in the reason.
        let mut flat = good.clone();
        flat.dimensions.y = 0.0;
        let mut empty_2d = good.clone();
        empty_2d.views[0].bbox = [900.0, 200.0, 800.0, 250.0];
        let mut nan_2d = good.clone();
        nan_2d.views[0].bbox[3] = f32::NAN;
        let mut behind = good.clone();
        behind.views.push(ShapeView {
            frame_id: 77,
            pose_wc: Se3::from_parts(
                good.init_pose.isometry.translation * Translation3::new(0.0, 0.0, 30.0),
                UnitQuaternion::identity(),
            ),
            ..good.views[0].clone()
        });
        for (what, job, says) in [
            ("flat box", &flat, "degenerate box"),
            ("empty 2D box", &empty_2d, "view 0 (frame"),
            ("NaN 2D box", &nan_2d, "degenerate 2D box"),
            (
                "view behind the camera",
                &behind,
                "view 1 (frame 77): the object",
            ),
        ] {
            let r = w.run(job);
            assert_eq!(r.status, FitStatus::InvalidInput, "{what}: {:?}", r.status);
            assert!(r.reason.contains(says), "{what}: {}", r.reason);
            assert!(r.reason.contains("object 3 revision 0"), "{what}");
        }
    }

    /// Heading error (radians, 0..pi) of a pose's object x axis against the truth's.
    fn heading_error(a: &Sim3, b: &Sim3) -> f64 {
        let xa = a.isometry.rotation * Vector3::x();
        let xb = b.isometry.rotation * Vector3::x();
        xa.dot(&xb).clamp(-1.0, 1.0).acos()
    }

    #[test]
    fn a_first_fit_started_facing_backwards_is_turned_round() {
        let model = model();
        let (mut job, truth) = car_job(&model);
        job.init_pose = turned_round(&job.init_pose);
        let mut w = Worker::new(model);
        let r = w.run(&job);
        assert!(r.status.usable(), "{:?}: {}", r.status, r.reason);
        let e = heading_error(&r.pose, &truth);
        assert!(e < 0.2, "heading {e} rad off with both headings");
        // One heading only: the local fit keeps facing backwards, at a higher cost.
        w.both_headings = false;
        let one = w.run(&job);
        let e1 = heading_error(&one.pose, &truth);
        assert!(e1 > 2.5, "heading {e1} rad off from the backward start");
        assert!(r.final_cost < one.final_cost);
        // A warm-started job (a later revision) is fitted from its own heading only.
        w.both_headings = true;
        let mut warm = job.clone();
        warm.init_code = r.code_w.clone();
        let rw = w.run(&warm);
        assert!(heading_error(&rw.pose, &truth) > 2.5);
    }

    #[test]
    fn similarities_round_trip() {
        let t = Sim3::from_parts(
            nalgebra::Translation3::new(1.0, -2.0, 30.0),
            UnitQuaternion::from_euler_angles(0.1, -0.7, 0.3),
            2.6,
        );
        let s = similarity(&t);
        let p = nalgebra::Point3::new(0.3, -0.2, 0.5);
        let a = t * p;
        let b = s.apply([p.x, p.y, p.z]);
        assert!((a.coords - Vector3::from(b)).norm() < 1e-12);
        let back = sim3(&s).unwrap();
        assert!((back * p - a).norm() < 1e-12);
        let mut bad = s;
        bad.scale = f64::NAN;
        assert!(sim3(&bad).is_none());
    }
}
