//! The objects of a recording and their meshes as PLY files.
//!
//! An object is what its last ObjectUpdate says (as an evaluator takes it): class, state, the
//! box (`T_world_object` after the joint graph, dimensions) and the last mesh received, since
//! an update omits a mesh that did not change. Objects whose last update is Removed (merged
//! away) are left out. Updates are taken in the mapper's order (frame id, then its sequence
//! number), not in their interleaving in the file; a mapper restarted by the launcher starts a
//! new map with its own object ids, so only its last incarnation's objects are taken.
//!
//! [`write_ply`]: one object's mesh in the world frame (the map's, metres: the mesh's object
//! frame placed by the rigid part of `T_world_object`, as the Foxglove `/objects` channel
//! draws it), binary little-endian PLY as `nfslam_mesh` writes it.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::Point3;
use nfslam_geometry::Se3;
use nfslam_msgs::{self as msgs, TopicId};

use crate::error::RecordError;
use crate::reader::Recording;

/// One object of a recording, as its last update left it.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedObject {
    /// Object id.
    pub object_id: u64,
    /// Detector class (KITTI-MOTS: 1 car, 2 pedestrian).
    pub class_id: u16,
    /// Whether a shape fit was applied (state Fitted).
    pub fitted: bool,
    /// The rigid part of `T_world_object` (object frame: x forward, y down, z left, origin
    /// at the box centre).
    pub pose_wo: Se3,
    /// Length (x), height (y), width (z) in metres.
    pub dimensions: [f64; 3],
    /// Mesh vertices in the object frame, metres (empty before the first fit).
    pub vertices: Vec<[f32; 3]>,
    /// Triangles, three vertex indices each.
    pub triangles: Vec<[u32; 3]>,
    /// Revision of the applied fit (0 before the first).
    pub fit_revision: u32,
    /// Frame of the object's first update (when the map first had it).
    pub first_frame: u64,
}

/// Accumulates objects from ObjectUpdate messages given in the mapper's order.
#[derive(Debug, Default)]
pub struct ObjectsFromUpdates {
    objects: BTreeMap<u64, (RecordedObject, bool)>,
}

impl ObjectsFromUpdates {
    /// Takes one ObjectUpdate (the message bytes) of frame `frame_id`.
    pub fn push(&mut self, frame_id: u64, bytes: &[u8]) -> Result<(), String> {
        let u = msgs::flatbuffers::root::<msgs::ObjectUpdate>(bytes).map_err(|e| e.to_string())?;
        let id = u.object_id();
        let p = u.pose().ok_or("object_update without a pose")?;
        let pose = msgs::sim3_from_sim3_pose(p).ok_or_else(|| {
            format!(
                "object {id}: the pose is not a finite similarity (scale {})",
                p.scale()
            )
        })?;
        let d = u.dimensions().ok_or("object_update without dimensions")?;
        let entry = self.objects.entry(id).or_insert_with(|| {
            (
                RecordedObject {
                    object_id: id,
                    class_id: 0,
                    fitted: false,
                    pose_wo: Se3::identity(),
                    dimensions: [0.0; 3],
                    vertices: Vec::new(),
                    triangles: Vec::new(),
                    fit_revision: 0,
                    first_frame: frame_id,
                },
                false,
            )
        });
        let (o, removed) = entry;
        o.class_id = u.class_id();
        o.fitted = u.state() == msgs::ObjectState::Fitted;
        *removed = u.state() == msgs::ObjectState::Removed;
        o.pose_wo = Se3::from_parts(pose.isometry.translation, pose.isometry.rotation);
        o.dimensions = [d.x(), d.y(), d.z()];
        o.fit_revision = u.fit_revision();
        let vertices = u.mesh_vertices().map(|v| v.len()).unwrap_or(0);
        if vertices > 0 {
            let tris: Vec<u32> = u.mesh_triangles().iter().flat_map(|t| t.iter()).collect();
            if !tris.len().is_multiple_of(3) || tris.iter().any(|&i| i as usize >= vertices) {
                return Err(format!(
                    "object {id}: {} triangle indices over {vertices} vertices",
                    tris.len()
                ));
            }
            o.vertices = u
                .mesh_vertices()
                .iter()
                .flat_map(|v| v.iter())
                .map(|v| [v.x(), v.y(), v.z()])
                .collect();
            o.triangles = tris.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect();
        }
        Ok(())
    }

    /// The objects whose last update is not Removed, ascending id.
    pub fn finish(self) -> Vec<RecordedObject> {
        self.objects
            .into_values()
            .filter(|(_, removed)| !removed)
            .map(|(o, _)| o)
            .collect()
    }
}

/// The objects of a recording (see the module docs).
pub fn recorded_objects(rec: &Recording) -> Result<Vec<RecordedObject>, RecordError> {
    // (incarnation, frame, seq) -> bytes, the mapper's order.
    let mut updates: BTreeMap<(u64, u64, u64), Vec<u8>> = BTreeMap::new();
    rec.for_each_message(|m| {
        if m.topic.id == TopicId::ObjectUpdate {
            let h = &m.header;
            updates.insert((msgs::incarnation_of(h.seq), h.frame_id, h.seq), m.bytes);
        }
        Ok(())
    })?;
    let last = updates.keys().map(|k| k.0).max();
    let mut acc = ObjectsFromUpdates::default();
    for ((inc, frame, seq), bytes) in &updates {
        if Some(*inc) != last {
            continue;
        }
        acc.push(*frame, bytes)
            .map_err(|detail| RecordError::Corrupt {
                path: rec.path().to_path_buf(),
                detail: format!("object_update seq {seq} (frame {frame}): {detail}"),
            })?;
    }
    Ok(acc.finish())
}

/// The object's mesh in the world frame.
pub fn world_mesh(o: &RecordedObject) -> nfslam_mesh::Mesh {
    nfslam_mesh::Mesh {
        vertices: o
            .vertices
            .iter()
            .map(|v| {
                let p = o.pose_wo * Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                [p.x, p.y, p.z]
            })
            .collect(),
        normals: Vec::new(),
        triangles: o.triangles.clone(),
    }
}

/// Writes the object's mesh (world frame) as PLY; an object without a mesh is an error.
pub fn write_ply(o: &RecordedObject, path: &Path) -> Result<(), RecordError> {
    if o.triangles.is_empty() {
        return Err(RecordError::Corrupt {
            path: path.to_path_buf(),
            detail: format!("object {} has no mesh (not fitted)", o.object_id),
        });
    }
    world_mesh(o)
        .write_ply(path)
        .map_err(|e| RecordError::Corrupt {
            path: path.to_path_buf(),
            detail: format!("object {}: {e}", o.object_id),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An ObjectUpdate message (a one-triangle mesh when `mesh`).
    pub(crate) fn update(id: u64, state: msgs::ObjectState, x: f64, mesh: bool) -> Vec<u8> {
        let (vertices, triangles) = if mesh {
            (
                vec![
                    msgs::Vec3f::new(0.0, 0.0, 0.0),
                    msgs::Vec3f::new(1.0, 0.0, 0.0),
                    msgs::Vec3f::new(0.0, 1.0, 0.0),
                ],
                vec![0u32, 1, 2],
            )
        } else {
            (Vec::new(), Vec::new())
        };
        crate::test_objects::TestUpdate {
            id,
            state,
            pose: msgs::Sim3Pose::new(0.0, 0.0, 0.0, 1.0, x, 1.0, 12.0, 2.4),
            dims: msgs::Vec3::new(4.5, 1.5, 1.8),
            vertices,
            triangles,
            observations: None,
            fit_revision: 1,
        }
        .bytes()
    }

    #[test]
    fn the_last_update_counts_the_last_mesh_is_kept_and_removed_objects_go() {
        let mut acc = ObjectsFromUpdates::default();
        acc.push(3, &update(0, msgs::ObjectState::Confirmed, 1.0, false))
            .unwrap();
        acc.push(5, &update(0, msgs::ObjectState::Fitted, 2.0, true))
            .unwrap();
        // A later update without a mesh keeps the mesh and takes the new pose.
        acc.push(7, &update(0, msgs::ObjectState::Fitted, 3.0, false))
            .unwrap();
        acc.push(4, &update(1, msgs::ObjectState::Confirmed, 5.0, false))
            .unwrap();
        acc.push(8, &update(1, msgs::ObjectState::Removed, 5.0, false))
            .unwrap();
        let objects = acc.finish();
        assert_eq!(objects.len(), 1, "the removed object is left out");
        let o = &objects[0];
        assert!(o.fitted);
        assert_eq!(o.first_frame, 3);
        assert_eq!(o.triangles, vec![[0, 1, 2]]);
        assert_eq!(o.pose_wo.translation.vector.x, 3.0);
        // World mesh: the object-frame vertex (1, 0, 0) placed at (3, 1, 12), no scaling.
        let m = world_mesh(o);
        assert_eq!(m.vertices[1], [4.0, 1.0, 12.0]);
        // Written and read back by the mesh library.
        let dir = std::env::temp_dir().join(format!("nfslam-export-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("object_0.ply");
        write_ply(o, &path).unwrap();
        let back = nfslam_mesh::Mesh::read_ply(&path).unwrap();
        assert_eq!(back.triangles, m.triangles);
        assert_eq!(back.vertices, m.vertices);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_mesh_with_an_index_out_of_range_is_an_error() {
        let bytes = crate::test_objects::TestUpdate {
            id: 4,
            state: msgs::ObjectState::default(),
            pose: msgs::Sim3Pose::new(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
            dims: msgs::Vec3::new(1.0, 1.0, 1.0),
            vertices: vec![msgs::Vec3f::new(0.0, 0.0, 0.0)],
            triangles: vec![0, 0, 5],
            observations: None,
            fit_revision: 0,
        }
        .bytes();
        let err = ObjectsFromUpdates::default().push(0, &bytes).unwrap_err();
        assert!(
            err.contains("object 4") && err.contains("3 triangle indices over 1"),
            "{err}"
        );
    }
}
