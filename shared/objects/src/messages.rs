//! Plain Rust mirrors of the object messages of ARCHITECTURE.md ("Objects: agreed
//! interfaces"): [`ShapeJob`] (mapper -> shape workers), [`ShapeResult`] (worker -> mapper) and
//! [`ObjectUpdate`] (mapper -> recorder), schema v2. The service layer converts them to and from
//! FlatBuffers field by field; the names here are the schema's.
//!
//! Conventions (ARCHITECTURE.md): object frame x forward, y down, z left, origin at the 3D box
//! centre; `T_world_object` is a [`Sim3`] with `x_world = s R q + t`, `q` in the normalised
//! (decoder) frame, `s = 1.05 |half extents|`; dimensions `(length, height, width)` along object
//! (x, y, z) in metres; the 7x7 pose information is in the tangent `delta = (dt, dw, ds)`
//! applied on the left in the world frame, `T <- (e^ds Exp(dw), dt) * T`, row-major.

use nalgebra::Vector3;
use nfslam_geometry::{Se3, Sim3, StereoCamera};
use nfslam_vision::rle::RleMask;

/// Object landmark id (increasing in creation order, never reused).
pub type ObjectId = u64;

/// A shape job's identity: the object and its per-object job counter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct JobKey {
    /// The object.
    pub object_id: ObjectId,
    /// Per-object job counter from 0.
    pub revision: u32,
}

/// Which terms a shape worker fits (`config` of ShapeJob / ShapeResult).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub enum FitConfig {
    /// NF-SLAM: L_surf + L_mask + L_depth + prior (the default).
    #[default]
    Nf,
    /// L_surf + L_mask + prior.
    NfMask,
    /// DSP-SLAM: lidar points (read by the worker) + rendering terms.
    Dsp,
    /// DSP-SLAM with the stereo map points instead of lidar.
    DspStereo,
    /// L_surf + prior only.
    Surface,
}

impl FitConfig {
    /// Every configuration, in schema order.
    pub const ALL: [FitConfig; 5] = [
        FitConfig::Nf,
        FitConfig::NfMask,
        FitConfig::Dsp,
        FitConfig::DspStereo,
        FitConfig::Surface,
    ];

    /// The name used in launch configs and messages (`nf`, `nf-mask`, `dsp`, `dsp-stereo`,
    /// `surface`).
    pub fn name(self) -> &'static str {
        match self {
            FitConfig::Nf => "nf",
            FitConfig::NfMask => "nf-mask",
            FitConfig::Dsp => "dsp",
            FitConfig::DspStereo => "dsp-stereo",
            FitConfig::Surface => "surface",
        }
    }
}

impl std::str::FromStr for FitConfig {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        FitConfig::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| {
                format!("unknown shape configuration {s:?} (nf, nf-mask, dsp, dsp-stereo, surface)")
            })
    }
}

impl std::fmt::Display for FitConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One keyframe of an object's sub-graph, as the shape worker sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeView {
    /// Frame the keyframe was made from.
    pub frame_id: u64,
    /// `T_world_camera` of the keyframe (after the joint graph, when the job was issued).
    pub pose_wc: Se3,
    /// The stereo calibration.
    pub camera: StereoCamera,
    /// The instance's 2D box `[x_min, y_min, x_max, y_max]` in left-image pixels.
    pub bbox: [f32; 4],
    /// The instance mask over the whole left image (`None` for box-only detectors).
    pub mask: Option<RleMask>,
    /// Pixels of the box hidden by nearer instances of the keyframe (their masks; median
    /// depth of their points at least 0.5 m nearer), over the whole left image: unknown to
    /// the mask term, not background (`None`: nothing nearer overlaps; always `None`
    /// without a mask).
    pub occluders: Option<RleMask>,
    /// `(u, v, depth)` of the object's keypoints with stereo depth in this keyframe (left
    /// pixels, metres), depth-consistent with the object's box.
    pub depths: Vec<[f32; 3]>,
}

/// Everything a shape worker needs to fit one object (ShapeJob v3).
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeJob {
    /// The object.
    pub object_id: ObjectId,
    /// Per-object job counter from 0.
    pub revision: u32,
    /// The only worker that fits it: `object_id mod n_workers`.
    pub worker: u32,
    /// Terms to fit.
    pub config: FitConfig,
    /// Detector class (1 = car).
    pub class_id: u16,
    /// Initial `T_world_object` (the 3D box initialisation, later the joint graph's pose).
    pub init_pose: Sim3,
    /// Current box `(length, height, width)`, metres (the ray depth range).
    pub dimensions: Vector3<f64>,
    /// Latent w of the previous fit; empty = start from zero.
    pub init_code: Vec<f32>,
    /// The object's map points, world coordinates.
    pub points: Vec<Vector3<f64>>,
    /// The sub-graph's keyframes, oldest first.
    pub views: Vec<ShapeView>,
    /// Gauss-Newton iteration cap.
    pub max_iterations: u32,
    /// Seed of the worker's ray sampling.
    pub seed: u64,
}

impl ShapeJob {
    /// The job's identity.
    pub fn key(&self) -> JobKey {
        JobKey {
            object_id: self.object_id,
            revision: self.revision,
        }
    }
}

/// How a fit ended (ShapeResult `status`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum FitStatus {
    /// Converged within the tolerance.
    Converged,
    /// Stopped at the iteration cap (the result is still usable).
    MaxIterations,
    /// The cost grew or became non-finite; the result is not used.
    Diverged,
    /// The job could not be fitted (no points, NaN, degenerate box, every view unusable);
    /// `reason` says why.
    InvalidInput,
    /// The worker failed otherwise; `reason` says why.
    Failed,
}

impl FitStatus {
    /// Whether the fit's code and pose may be used.
    pub fn usable(self) -> bool {
        matches!(self, FitStatus::Converged | FitStatus::MaxIterations)
    }
}

/// A shape worker's answer to one job (ShapeResult v3).
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeResult {
    /// The object.
    pub object_id: ObjectId,
    /// Revision of the job it answers.
    pub revision: u32,
    /// Worker that fitted it.
    pub worker: u32,
    /// Terms fitted.
    pub config: FitConfig,
    /// Latent w.
    pub code_w: Vec<f32>,
    /// Code z = G_phi(w).
    pub code_z: Vec<f32>,
    /// Fitted `T_world_object`.
    pub pose: Sim3,
    /// 7x7 Gauss-Newton Hessian block of the pose, row-major, tangent `(dt, dw, ds)`.
    pub information: [f64; 49],
    /// Box fitted to the mesh `(length, height, width)`, metres.
    pub dimensions: Vector3<f64>,
    /// Mesh vertices in the object frame, metres.
    pub mesh_vertices: Vec<[f32; 3]>,
    /// Mesh triangles (vertex indices).
    pub mesh_triangles: Vec<[u32; 3]>,
    /// Objective before the fit.
    pub initial_cost: f64,
    /// Objective after the fit.
    pub final_cost: f64,
    /// L_surf term after the fit.
    pub cost_surface: f64,
    /// L_mask term after the fit.
    pub cost_mask: f64,
    /// L_depth term after the fit.
    pub cost_depth: f64,
    /// Prior term after the fit.
    pub cost_prior: f64,
    /// Gauss-Newton iterations.
    pub iterations: u32,
    /// How the fit ended.
    pub status: FitStatus,
    /// Why, for `InvalidInput` and `Failed`.
    pub reason: String,
}

impl ShapeResult {
    /// The identity of the job it answers.
    pub fn key(&self) -> JobKey {
        JobKey {
            object_id: self.object_id,
            revision: self.revision,
        }
    }
}

/// Life cycle of an object landmark (ObjectUpdate `state`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ObjectState {
    /// Seen in too few keyframes yet (internal: never published).
    Tentative,
    /// Seen often enough; its pose is the 3D box initialisation.
    Confirmed,
    /// A shape fit was applied; pose and mesh are the fit's (moved by the joint graph).
    Fitted,
    /// Merged into another object or dropped; the last update of this id.
    Removed,
}

/// One changed object (ObjectUpdate v2).
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectUpdate {
    /// The object.
    pub object_id: ObjectId,
    /// Detector class.
    pub class_id: u16,
    /// Its state.
    pub state: ObjectState,
    /// `T_world_object` after the joint graph.
    pub pose: Sim3,
    /// `(length, height, width)`, metres.
    pub dimensions: Vector3<f64>,
    /// Latent w of the applied fit (empty before the first fit).
    pub code_w: Vec<f32>,
    /// Mesh vertices (object frame, metres); empty when there is no fit yet or the mesh did not
    /// change since this object's previous update (readers keep the last mesh).
    pub mesh_vertices: Vec<[f32; 3]>,
    /// Mesh triangles; empty exactly when `mesh_vertices` is.
    pub mesh_triangles: Vec<[u32; 3]>,
    /// Keyframes observing it (ascending ids, those still in the map).
    pub observations: Vec<u64>,
    /// Revision of the applied fit (`None` before the first fit).
    pub fit_revision: Option<u32>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_names_round_trip() {
        for c in FitConfig::ALL {
            assert_eq!(c.name().parse::<FitConfig>().unwrap(), c);
            assert_eq!(c.to_string(), c.name());
        }
        let e = "nerf".parse::<FitConfig>().unwrap_err();
        assert!(e.contains("nerf") && e.contains("nf-mask"), "{e}");
    }
}
