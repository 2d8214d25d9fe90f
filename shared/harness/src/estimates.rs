//! What a run estimated, read from its recording: the object map (last `object_update` of
//! every object id that is not Removed, with the last mesh it carried), the keyframe poses after
//! every `map_update` correction, and the camera pose of every frame.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context as _, bail};
use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use nfslam_geometry::Se3;
use nfslam_mesh::Mesh;
use nfslam_record::Recording;

/// One estimated object as the map holds it at the end of the run.
#[derive(Clone, Debug)]
pub struct EstObject {
    /// Object id.
    pub id: u64,
    /// Class id.
    pub class_id: u16,
    /// Rigid part of `T_world_object` (the box centre and the object axes).
    pub pose: Se3,
    /// Normalisation scale of `T_world_object` (metres per decoder unit).
    pub scale: f64,
    /// The map's box (length, height, width), metres.
    pub dimensions: [f64; 3],
    /// Reconstructed mesh in the object frame (metres); empty until fitted.
    pub mesh: Mesh,
    /// Keyframe ids observing the object (empty when the recording does not say).
    pub observations: Vec<u64>,
    /// Frame id of its last update.
    pub last_frame: u64,
    /// Number of updates recorded for it.
    pub updates: usize,
}

/// The estimates of one recording.
#[derive(Clone, Debug, Default)]
pub struct Estimates {
    /// Objects by increasing id.
    pub objects: Vec<EstObject>,
    /// Keyframes at the end of the run: id -> (frame id, `T_world_camera`).
    pub keyframes: BTreeMap<u64, (u64, Se3)>,
    /// `T_world_camera` of every tracked frame, as published when the frame was tracked.
    pub camera_poses: BTreeMap<u64, Se3>,
    /// Objects whose last update removed them.
    pub removed: usize,
}

fn sim3_parts(p: &nfslam_msgs::Sim3Pose) -> (Se3, f64) {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(p.qw(), p.qx(), p.qy(), p.qz()));
    (
        Se3::from_parts(Translation3::new(p.tx(), p.ty(), p.tz()), q),
        p.scale(),
    )
}

/// The mesh of an update (`None` when it carries none: readers keep the previous one).
fn mesh_of(u: &nfslam_msgs::ObjectUpdate<'_>, what: &str) -> anyhow::Result<Option<Mesh>> {
    let (Some(v), Some(t)) = (u.mesh_vertices(), u.mesh_triangles()) else {
        return Ok(None);
    };
    if v.is_empty() {
        return Ok(None);
    }
    if t.len() % 3 != 0 {
        bail!("{what}: {} triangle indices, not a multiple of 3", t.len());
    }
    let mesh = Mesh {
        vertices: v
            .iter()
            .map(|p| [p.x() as f64, p.y() as f64, p.z() as f64])
            .collect(),
        normals: Vec::new(),
        triangles: (0..t.len() / 3)
            .map(|k| [t.get(3 * k), t.get(3 * k + 1), t.get(3 * k + 2)])
            .collect(),
    };
    mesh.validate()
        .map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
    Ok(Some(mesh))
}

impl Estimates {
    /// Reads the estimates of a recording.
    pub fn read(path: &Path) -> anyhow::Result<Estimates> {
        let rec = Recording::open(path)?;
        let mut est = Estimates::default();
        let mut objects: BTreeMap<u64, (EstObject, bool)> = BTreeMap::new();
        // Only the topics read here are kept (camera images are skipped while streaming).
        let mut kept = Vec::new();
        rec.for_each_message(|m| {
            if matches!(
                m.topic.name,
                "object_update" | "keyframe_update" | "map_update" | "camera_pose"
            ) {
                kept.push(m);
            }
            Ok(())
        })
        .with_context(|| format!("reading {}", path.display()))?;
        for (index, m) in kept.iter().enumerate() {
            let name = m.topic.name;
            let what = || {
                format!(
                    "{}: {name} message {index} (frame {})",
                    path.display(),
                    m.header.frame_id
                )
            };
            match name {
                "object_update" => {
                    let u = nfslam_msgs::root_as_object_update(&m.bytes)
                        .map_err(|e| anyhow::anyhow!("{}: {e}", what()))?;
                    let Some(p) = u.pose() else {
                        bail!("{}: no pose", what());
                    };
                    let (pose, scale) = sim3_parts(p);
                    let dims = u.dimensions().map_or([0.0; 3], |d| [d.x(), d.y(), d.z()]);
                    let mesh = mesh_of(&u, &what())?;
                    let id = u.object_id();
                    let e = objects.entry(id).or_insert_with(|| {
                        (
                            EstObject {
                                id,
                                class_id: u.class_id(),
                                pose,
                                scale,
                                dimensions: dims,
                                mesh: Mesh::default(),
                                observations: Vec::new(),
                                last_frame: m.header.frame_id,
                                updates: 0,
                            },
                            false,
                        )
                    });
                    let o = &mut e.0;
                    o.class_id = u.class_id();
                    o.pose = pose;
                    o.scale = scale;
                    o.dimensions = dims;
                    if let Some(mesh) = mesh {
                        o.mesh = mesh;
                    }
                    o.observations = observations(&u);
                    o.last_frame = m.header.frame_id;
                    o.updates += 1;
                    e.1 = is_removed(&u);
                }
                "keyframe_update" => {
                    let k = nfslam_msgs::root_as_keyframe_update(&m.bytes)
                        .map_err(|e| anyhow::anyhow!("{}: {e}", what()))?;
                    if let Some(p) = k.pose() {
                        est.keyframes.insert(
                            k.keyframe_id(),
                            (k.keyframe_frame_id(), nfslam_msgs::se3_from_pose(p)),
                        );
                    }
                }
                "map_update" => {
                    let u = nfslam_msgs::root_as_map_update(&m.bytes)
                        .map_err(|e| anyhow::anyhow!("{}: {e}", what()))?;
                    if let Some(kfs) = u.keyframes() {
                        for k in kfs.iter() {
                            est.keyframes.insert(
                                k.id(),
                                (k.frame_id(), nfslam_msgs::se3_from_pose(k.pose())),
                            );
                        }
                    }
                    if let Some(r) = u.removed_keyframes() {
                        for id in r.iter() {
                            est.keyframes.remove(&id);
                        }
                    }
                }
                _ => {
                    let c = nfslam_msgs::root_as_camera_pose(&m.bytes)
                        .map_err(|e| anyhow::anyhow!("{}: {e}", what()))?;
                    if let Some(p) = c.pose() {
                        est.camera_poses
                            .insert(m.header.frame_id, nfslam_msgs::se3_from_pose(p));
                    }
                }
            }
        }
        for (_, (o, removed)) in objects {
            if removed {
                est.removed += 1;
            } else {
                est.objects.push(o);
            }
        }
        Ok(est)
    }
}

/// Whether an update removes its object (ObjectUpdate v2 `state` Removed).
fn is_removed(u: &nfslam_msgs::ObjectUpdate<'_>) -> bool {
    u.state() == nfslam_msgs::ObjectState::Removed
}

/// Keyframes observing the object (ObjectUpdate v2 `observations`, ascending ids).
fn observations(u: &nfslam_msgs::ObjectUpdate<'_>) -> Vec<u64> {
    u.observations()
        .map(|v| v.iter().collect())
        .unwrap_or_default()
}
