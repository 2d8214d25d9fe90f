//! What `nfslam inspect` reports about the object pipeline: shape jobs, shape results by
//! status, and every object of the run with its last state (from the last ObjectUpdate of each
//! object id, as an evaluator takes it).

use nfslam_msgs::{self as msgs, TopicId};
use std::collections::BTreeMap;

/// One object of a recording, as its last ObjectUpdate left it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectEntry {
    /// Object id.
    pub object_id: u64,
    /// Detector class.
    pub class_id: u16,
    /// Last state (`confirmed`, `fitted`, `removed`, ...).
    pub state: String,
    /// `(length, height, width)` in metres.
    pub dimensions: [f64; 3],
    /// Box centre in the world frame.
    pub centre: [f64; 3],
    /// Triangles of the last mesh received (0 before the first fit).
    pub mesh_triangles: u64,
    /// Revision of the applied fit, when fitted.
    pub fit_revision: u32,
    /// Keyframes observing it at its last update.
    pub observations: u64,
    /// ObjectUpdate messages of this object.
    pub updates: u64,
}

/// The object pipeline of a recording.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectsSummary {
    /// ShapeJob messages.
    pub shape_jobs: u64,
    /// ShapeResult messages per status (`converged`, `max_iterations`, ...).
    pub shape_results: BTreeMap<String, u64>,
    /// Every object id seen in object_update, ascending.
    pub objects: Vec<ObjectEntry>,
}

impl ObjectsSummary {
    /// Objects whose last update is not Removed.
    pub fn live(&self) -> impl Iterator<Item = &ObjectEntry> {
        self.objects.iter().filter(|o| o.state != "removed")
    }

    /// The report `nfslam inspect` and `nfslam run` print: counts, then one line per object.
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let results: Vec<String> = self
            .shape_results
            .iter()
            .map(|(k, v)| format!("{v} {k}"))
            .collect();
        let mut o = String::new();
        let _ = writeln!(
            o,
            "objects   {} ({} live), {} shape jobs, shape results: {}",
            self.objects.len(),
            self.live().count(),
            self.shape_jobs,
            if results.is_empty() {
                "none".to_string()
            } else {
                results.join(", ")
            }
        );
        for e in &self.objects {
            let _ = writeln!(
                o,
                "  object {:<4} class {} {:<9} at ({:.1}, {:.1}, {:.1}) m, {:.2} x {:.2} x {:.2} m, mesh {} triangles, {} keyframes, fit revision {}",
                e.object_id,
                e.class_id,
                e.state,
                e.centre[0],
                e.centre[1],
                e.centre[2],
                e.dimensions[0],
                e.dimensions[1],
                e.dimensions[2],
                e.mesh_triangles,
                e.observations,
                e.fit_revision
            );
        }
        o
    }
}

/// Accumulates an [`ObjectsSummary`] over the messages of a recording.
#[derive(Debug, Default)]
pub struct ObjectsTally {
    summary: ObjectsSummary,
    objects: BTreeMap<u64, ObjectEntry>,
}

fn state_name(s: msgs::ObjectState) -> String {
    match s {
        msgs::ObjectState::Tentative => "tentative".into(),
        msgs::ObjectState::Confirmed => "confirmed".into(),
        msgs::ObjectState::Fitted => "fitted".into(),
        msgs::ObjectState::Removed => "removed".into(),
        other => format!("state {}", other.0),
    }
}

/// Name of a shape-result status (snake case).
pub fn status_name(s: msgs::ShapeStatus) -> String {
    match s {
        msgs::ShapeStatus::Converged => "converged".into(),
        msgs::ShapeStatus::MaxIterations => "max_iterations".into(),
        msgs::ShapeStatus::Diverged => "diverged".into(),
        msgs::ShapeStatus::InvalidInput => "invalid_input".into(),
        msgs::ShapeStatus::Failed => "failed".into(),
        other => format!("status {}", other.0),
    }
}

impl ObjectsTally {
    /// Nothing seen yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Counts one verified message (other topics are ignored).
    pub fn observe(&mut self, topic: TopicId, bytes: &[u8]) {
        match topic {
            TopicId::ShapeJob => self.summary.shape_jobs += 1,
            TopicId::ShapeResult => {
                if let Ok(r) = msgs::flatbuffers::root::<msgs::ShapeResult>(bytes) {
                    *self
                        .summary
                        .shape_results
                        .entry(status_name(r.status()))
                        .or_insert(0) += 1;
                }
            }
            TopicId::ObjectUpdate => {
                let Ok(u) = msgs::flatbuffers::root::<msgs::ObjectUpdate>(bytes) else {
                    return;
                };
                let e = self
                    .objects
                    .entry(u.object_id())
                    .or_insert_with(|| ObjectEntry {
                        object_id: u.object_id(),
                        class_id: u.class_id(),
                        state: String::new(),
                        dimensions: [0.0; 3],
                        centre: [0.0; 3],
                        mesh_triangles: 0,
                        fit_revision: 0,
                        observations: 0,
                        updates: 0,
                    });
                e.updates += 1;
                e.class_id = u.class_id();
                e.state = state_name(u.state());
                if let Some(d) = u.dimensions() {
                    e.dimensions = [d.x(), d.y(), d.z()];
                }
                if let Some(p) = u.pose() {
                    e.centre = [p.tx(), p.ty(), p.tz()];
                }
                if let Some(t) = u.mesh_triangles().filter(|t| !t.is_empty()) {
                    e.mesh_triangles = t.len() as u64 / 3;
                }
                e.fit_revision = u.fit_revision();
                e.observations = u.observations().map_or(0, |o| o.len() as u64);
            }
            _ => {}
        }
    }

    /// The summary.
    pub fn finish(mut self) -> ObjectsSummary {
        self.summary.objects = self.objects.into_values().collect();
        self.summary
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use msgs::flatbuffers::FlatBufferBuilder;

    fn header<'a>(
        fbb: &mut FlatBufferBuilder<'a>,
    ) -> msgs::flatbuffers::WIPOffset<msgs::Header<'a>> {
        crate::test_objects::mapper_header(fbb)
    }

    fn update(id: u64, state: msgs::ObjectState, triangles: usize, tz: f64) -> Vec<u8> {
        crate::test_objects::TestUpdate {
            id,
            state,
            pose: msgs::Sim3Pose::new(0.0, 0.0, 0.0, 1.0, 1.0, 2.0, tz, 2.5),
            dims: msgs::Vec3::new(4.0, 1.5, 1.8),
            vertices: Vec::new(),
            triangles: vec![0u32; 3 * triangles],
            observations: Some(vec![3, 5, 8]),
            fit_revision: 2,
        }
        .bytes()
    }

    fn result(status: msgs::ShapeStatus) -> Vec<u8> {
        let mut fbb = FlatBufferBuilder::new();
        let h = header(&mut fbb);
        let root = msgs::ShapeResult::create(
            &mut fbb,
            &msgs::ShapeResultArgs {
                header: Some(h),
                status,
                ..Default::default()
            },
        );
        fbb.finish(root, None);
        fbb.finished_data().to_vec()
    }

    #[test]
    fn the_last_update_of_each_object_counts_and_meshes_are_kept() {
        let mut t = ObjectsTally::new();
        t.observe(TopicId::ShapeJob, &[]);
        t.observe(TopicId::ShapeJob, &[]);
        t.observe(TopicId::ShapeResult, &result(msgs::ShapeStatus::Converged));
        t.observe(
            TopicId::ShapeResult,
            &result(msgs::ShapeStatus::InvalidInput),
        );
        t.observe(
            TopicId::ObjectUpdate,
            &update(4, msgs::ObjectState::Confirmed, 0, 10.0),
        );
        t.observe(
            TopicId::ObjectUpdate,
            &update(4, msgs::ObjectState::Fitted, 120, 11.0),
        );
        // The mesh is omitted when unchanged: the count stays.
        t.observe(
            TopicId::ObjectUpdate,
            &update(4, msgs::ObjectState::Fitted, 0, 11.5),
        );
        t.observe(
            TopicId::ObjectUpdate,
            &update(9, msgs::ObjectState::Confirmed, 0, 30.0),
        );
        t.observe(
            TopicId::ObjectUpdate,
            &update(9, msgs::ObjectState::Removed, 0, 30.0),
        );
        let s = t.finish();
        assert_eq!(s.shape_jobs, 2);
        assert_eq!(s.shape_results["converged"], 1);
        assert_eq!(s.shape_results["invalid_input"], 1);
        assert_eq!(s.objects.len(), 2);
        let o = &s.objects[0];
        assert_eq!((o.object_id, o.state.as_str(), o.updates), (4, "fitted", 3));
        assert_eq!(o.mesh_triangles, 120);
        assert_eq!(o.centre, [1.0, 2.0, 11.5]);
        assert_eq!((o.observations, o.fit_revision), (3, 2));
        assert_eq!(s.objects[1].state, "removed");
        assert_eq!(s.live().count(), 1);
    }
}
