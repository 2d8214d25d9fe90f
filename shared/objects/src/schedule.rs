//! When shape jobs are issued and when their results are applied.
//!
//! The object map is a deterministic state machine over keyframes and shape results; the
//! schedule fixes the two points where they meet:
//!
//! - **Issue.** Jobs are issued only while a keyframe is processed ([`Scheduler::request`]):
//!   an object that gained observations gets a job unless one is outstanding (at most one per
//!   object); then it is marked dirty and gets its next job at the first keyframe after the
//!   outstanding result was applied. A job goes to worker `object_id mod n_workers`.
//! - **Apply.** A job issued at keyframe `K` (the object map's keyframe count) is *due* once
//!   `K + delay` keyframes have been processed ([`Scheduler::due`]). Results are applied
//!   between frames, never while a frame is tracked:
//!   - in lockstep the mapper, before the next frame, waits until every due result arrived and
//!     applies exactly the due ones, in job order (object id, revision), holding results that
//!     arrive early until they are due ([`ResultQueue::take_ready`] with `lockstep = true`): a
//!     lockstep run is then reproducible from the sensor inputs alone;
//!   - at every other rate the mapper applies whatever has arrived, in arrival order, and
//!     never waits: tracking never waits for a shape result. The consumed results are named
//!     in the header of the mapper's next output, so `nfslam replay --service mapper` feeds
//!     them at the same point.
//!
//! A result that does not answer the object's outstanding job (a stale revision, an unknown
//! object, a duplicate after a worker restart) is rejected with a reason and changes nothing.

use std::collections::{BTreeMap, BTreeSet};

use crate::messages::{JobKey, ObjectId, ShapeResult};

/// An issued job waiting for its result.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outstanding {
    /// Revision of the job.
    pub revision: u32,
    /// Keyframe count when it was issued.
    pub issued_at: u64,
    /// Keyframe count from which it is due.
    pub due_at: u64,
}

/// Why a result was not applied.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum StaleResult {
    /// No job is outstanding for the object.
    #[error("object {object}: result of revision {revision}, but no job is outstanding")]
    NotOutstanding {
        /// The object.
        object: ObjectId,
        /// The result's revision.
        revision: u32,
    },
    /// The outstanding job has another revision.
    #[error(
        "object {object}: result of revision {revision}, but revision {expected} is outstanding"
    )]
    WrongRevision {
        /// The object.
        object: ObjectId,
        /// The result's revision.
        revision: u32,
        /// The outstanding revision.
        expected: u32,
    },
}

/// Job bookkeeping: revisions, outstanding jobs, dirty objects, due points.
#[derive(Clone, Debug)]
pub struct Scheduler {
    n_workers: u32,
    delay: u64,
    keyframes: u64,
    outstanding: BTreeMap<ObjectId, Outstanding>,
    next_revision: BTreeMap<ObjectId, u32>,
    dirty: BTreeSet<ObjectId>,
}

impl Scheduler {
    /// A schedule for `n_workers` workers (at least 1) with results due `delay` keyframes after
    /// their job.
    pub fn new(n_workers: u32, delay: u64) -> Self {
        Self {
            n_workers: n_workers.max(1),
            delay,
            keyframes: 0,
            outstanding: BTreeMap::new(),
            next_revision: BTreeMap::new(),
            dirty: BTreeSet::new(),
        }
    }

    /// Number of workers.
    pub fn n_workers(&self) -> u32 {
        self.n_workers
    }

    /// Keyframes processed so far.
    pub fn keyframes(&self) -> u64 {
        self.keyframes
    }

    /// The worker that fits an object: `object_id mod n_workers`.
    pub fn worker_of(&self, object: ObjectId) -> u32 {
        (object % self.n_workers as u64) as u32
    }

    /// Counts a processed keyframe (call once per keyframe, before its requests).
    pub fn begin_keyframe(&mut self) {
        self.keyframes += 1;
    }

    /// Whether the object waits for a job (it gained observations while one was outstanding).
    pub fn is_dirty(&self, object: ObjectId) -> bool {
        self.dirty.contains(&object)
    }

    /// Objects marked dirty with no job outstanding (they get a job at this keyframe).
    pub fn dirty_idle(&self) -> Vec<ObjectId> {
        self.dirty
            .iter()
            .filter(|o| !self.outstanding.contains_key(o))
            .copied()
            .collect()
    }

    /// An object wants a fit at the current keyframe: returns `(revision, worker)` of the job
    /// to issue, or `None` (and marks it dirty) when one is outstanding.
    pub fn request(&mut self, object: ObjectId) -> Option<(u32, u32)> {
        if self.outstanding.contains_key(&object) {
            self.dirty.insert(object);
            return None;
        }
        self.dirty.remove(&object);
        let rev = self.next_revision.entry(object).or_insert(0);
        let revision = *rev;
        *rev += 1;
        self.outstanding.insert(
            object,
            Outstanding {
                revision,
                issued_at: self.keyframes,
                due_at: self.keyframes + self.delay,
            },
        );
        Some((revision, self.worker_of(object)))
    }

    /// The outstanding job of an object.
    pub fn outstanding(&self, object: ObjectId) -> Option<Outstanding> {
        self.outstanding.get(&object).copied()
    }

    /// Every outstanding job, in job order.
    pub fn outstanding_jobs(&self) -> Vec<JobKey> {
        self.outstanding
            .iter()
            .map(|(&object_id, o)| JobKey {
                object_id,
                revision: o.revision,
            })
            .collect()
    }

    /// Outstanding jobs that are due (their results must be applied before the next frame in
    /// lockstep), in job order.
    pub fn due(&self) -> Vec<JobKey> {
        self.outstanding
            .iter()
            .filter(|(_, o)| o.due_at <= self.keyframes)
            .map(|(&object_id, o)| JobKey {
                object_id,
                revision: o.revision,
            })
            .collect()
    }

    /// Accepts the result of an outstanding job (it is no longer outstanding).
    pub fn accept(&mut self, key: JobKey) -> Result<Outstanding, StaleResult> {
        match self.outstanding.get(&key.object_id) {
            None => Err(StaleResult::NotOutstanding {
                object: key.object_id,
                revision: key.revision,
            }),
            Some(o) if o.revision != key.revision => Err(StaleResult::WrongRevision {
                object: key.object_id,
                revision: key.revision,
                expected: o.revision,
            }),
            Some(_) => Ok(self.outstanding.remove(&key.object_id).unwrap()),
        }
    }

    /// Forgets an object (merged or removed): its outstanding job's result will be rejected.
    pub fn forget(&mut self, object: ObjectId) {
        self.outstanding.remove(&object);
        self.dirty.remove(&object);
    }
}

/// Shape results that arrived and wait to be applied (the service layer's buffer; pure).
#[derive(Clone, Debug, Default)]
pub struct ResultQueue {
    arrived: Vec<ShapeResult>,
}

impl ResultQueue {
    /// An empty queue.
    pub fn new() -> Self {
        Self::default()
    }

    /// A result arrived.
    pub fn push(&mut self, r: ShapeResult) {
        self.arrived.push(r);
    }

    /// Results waiting.
    pub fn len(&self) -> usize {
        self.arrived.len()
    }

    /// Whether none are waiting.
    pub fn is_empty(&self) -> bool {
        self.arrived.is_empty()
    }

    /// Whether every job of `due` has its result here (lockstep waits until it has).
    pub fn has_all(&self, due: &[JobKey]) -> bool {
        due.iter()
            .all(|k| self.arrived.iter().any(|r| r.key() == *k))
    }

    /// The results to apply now. Lockstep: exactly those answering `due` jobs, in job order
    /// (the others stay queued). Otherwise: everything, in arrival order.
    pub fn take_ready(&mut self, lockstep: bool, due: &[JobKey]) -> Vec<ShapeResult> {
        if !lockstep {
            return std::mem::take(&mut self.arrived);
        }
        let mut out = Vec::new();
        for k in due {
            if let Some(i) = self.arrived.iter().position(|r| r.key() == *k) {
                out.push(self.arrived.remove(i));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{FitConfig, FitStatus};

    fn result(object_id: ObjectId, revision: u32) -> ShapeResult {
        ShapeResult {
            object_id,
            revision,
            worker: 0,
            config: FitConfig::Nf,
            code_w: vec![],
            code_z: vec![],
            pose: nfslam_geometry::Sim3::identity(),
            information: [0.0; 49],
            dimensions: nalgebra::Vector3::zeros(),
            mesh_vertices: vec![],
            mesh_triangles: vec![],
            initial_cost: 0.0,
            final_cost: 0.0,
            cost_surface: 0.0,
            cost_mask: 0.0,
            cost_depth: 0.0,
            cost_prior: 0.0,
            iterations: 0,
            status: FitStatus::Converged,
            reason: String::new(),
        }
    }

    #[test]
    fn one_outstanding_job_per_object_and_dirty_objects_follow_up() {
        let mut s = Scheduler::new(2, 2);
        s.begin_keyframe();
        assert_eq!(s.request(7), Some((0, 1)));
        assert_eq!(s.request(4), Some((0, 0)));
        s.begin_keyframe();
        // Object 7 gains observations while its job is out: no second job, marked dirty.
        assert_eq!(s.request(7), None);
        assert!(s.is_dirty(7));
        assert!(s.dirty_idle().is_empty());
        assert!(s.due().is_empty(), "issued at 1, due at 3");
        s.begin_keyframe();
        assert_eq!(
            s.due(),
            vec![
                JobKey {
                    object_id: 4,
                    revision: 0
                },
                JobKey {
                    object_id: 7,
                    revision: 0
                }
            ]
        );
        s.accept(JobKey {
            object_id: 7,
            revision: 0,
        })
        .unwrap();
        assert_eq!(s.dirty_idle(), vec![7]);
        s.begin_keyframe();
        assert_eq!(s.request(7), Some((1, 1)));
        assert!(!s.is_dirty(7));
        let o = s.outstanding(7).unwrap();
        assert_eq!((o.revision, o.issued_at, o.due_at), (1, 4, 6));
    }

    #[test]
    fn stale_and_unknown_results_are_rejected() {
        let mut s = Scheduler::new(3, 1);
        s.begin_keyframe();
        s.request(5).unwrap();
        let e = s
            .accept(JobKey {
                object_id: 5,
                revision: 3,
            })
            .unwrap_err();
        assert!(e.to_string().contains("revision 0 is outstanding"), "{e}");
        let e = s
            .accept(JobKey {
                object_id: 9,
                revision: 0,
            })
            .unwrap_err();
        assert!(matches!(e, StaleResult::NotOutstanding { object: 9, .. }));
        let k = JobKey {
            object_id: 5,
            revision: 0,
        };
        s.accept(k).unwrap();
        // A duplicate (a restarted worker answering again) is rejected.
        assert!(s.accept(k).is_err());
        s.begin_keyframe();
        s.request(5).unwrap();
        s.forget(5);
        assert!(s.outstanding_jobs().is_empty());
    }

    #[test]
    fn lockstep_takes_exactly_the_due_results_in_job_order() {
        let mut q = ResultQueue::new();
        q.push(result(8, 0));
        q.push(result(3, 1));
        q.push(result(5, 0));
        let due = [
            JobKey {
                object_id: 3,
                revision: 1,
            },
            JobKey {
                object_id: 8,
                revision: 0,
            },
        ];
        assert!(q.has_all(&due));
        assert!(!q.has_all(&[JobKey {
            object_id: 1,
            revision: 0
        }]));
        let got: Vec<_> = q.take_ready(true, &due).iter().map(|r| r.key()).collect();
        assert_eq!(got, due.to_vec());
        assert_eq!(q.len(), 1, "the early result of object 5 waits");
        // Other rates: everything, in arrival order.
        q.push(result(2, 0));
        let got: Vec<_> = q
            .take_ready(false, &[])
            .iter()
            .map(|r| r.object_id)
            .collect();
        assert_eq!(got, vec![5, 2]);
        assert!(q.is_empty());
    }
}
