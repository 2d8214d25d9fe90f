//! `shape_latency` on a hand-built recording: jobs, results from two worker lanes, and the
//! mapper's outputs naming the results they applied, written out of order (a result before
//! its job, as the recorder's interleaving may be). The expected pairing and delays are
//! written down from the scenario, not computed.

mod common;
use common::header;
use nfslam_msgs::markers::{CameraPoseTopic, KeyframeUpdateTopic, ShapeJobTopic, ShapeResultTopic};
use nfslam_msgs::{
    CameraPose, CameraPoseArgs, InputRef, KeyframeUpdate, KeyframeUpdateArgs, LANE_SHIFT, Pose,
    ShapeJob, ShapeJobArgs, ShapeResult, ShapeResultArgs, Topic, TopicId, TopicInfo, TrackingState,
    flatbuffers,
};
use nfslam_record::shape_latency::{JobLatency, shape_latencies};
use nfslam_record::{Recording, RecordingWriter, RunInfo};
use std::path::PathBuf;

type Fbb<'a> = flatbuffers::FlatBufferBuilder<'a>;

fn job(seq: u64, frame: u64, object_id: u64, revision: u32) -> Vec<u8> {
    let mut fbb = Fbb::new();
    let h = header(&mut fbb, "mapper", seq, frame, &[]);
    let root = ShapeJob::create(
        &mut fbb,
        &ShapeJobArgs {
            header: Some(h),
            object_id,
            revision,
            worker: (object_id % 2) as u32,
            ..Default::default()
        },
    );
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

/// A result of worker `object_id mod 2` (lane worker + 1), naming job `job_seq`, saying it
/// answers `(object_id, revision)`.
fn result(k: u64, job_seq: u64, frame: u64, object_id: u64, revision: u32) -> Vec<u8> {
    let worker = object_id % 2;
    let seq = ((worker + 1) << LANE_SHIFT) + k;
    let mut fbb = Fbb::new();
    let h = header(
        &mut fbb,
        &format!("shape-worker-{worker}"),
        seq,
        frame,
        &[InputRef::new(TopicId::ShapeJob, job_seq)],
    );
    let root = ShapeResult::create(
        &mut fbb,
        &ShapeResultArgs {
            header: Some(h),
            object_id,
            revision,
            worker: worker as u32,
            ..Default::default()
        },
    );
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

fn result_seq(worker: u64, k: u64) -> u64 {
    ((worker + 1) << LANE_SHIFT) + k
}

/// The mapper's camera pose of `frame`, naming the results it applied before it.
fn pose(frame: u64, applied: &[u64]) -> Vec<u8> {
    let mut inputs: Vec<InputRef> = applied
        .iter()
        .map(|&s| InputRef::new(TopicId::ShapeResult, s))
        .collect();
    inputs.push(InputRef::new(TopicId::FrameFeatures, frame));
    let mut fbb = Fbb::new();
    let h = header(&mut fbb, "mapper", frame, frame, &inputs);
    let p = Pose::new(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, frame as f64);
    let root = CameraPose::create(
        &mut fbb,
        &CameraPoseArgs {
            header: Some(h),
            pose: Some(&p),
            state: TrackingState::Ok,
            ..Default::default()
        },
    );
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

fn keyframe(k: u64, frame: u64, applied: &[u64]) -> Vec<u8> {
    let mut inputs: Vec<InputRef> = applied
        .iter()
        .map(|&s| InputRef::new(TopicId::ShapeResult, s))
        .collect();
    inputs.push(InputRef::new(TopicId::FrameFeatures, frame));
    let mut fbb = Fbb::new();
    let h = header(&mut fbb, "mapper", k, frame, &inputs);
    let root = KeyframeUpdate::create(
        &mut fbb,
        &KeyframeUpdateArgs {
            header: Some(h),
            keyframe_id: k,
            keyframe_frame_id: frame,
            ..Default::default()
        },
    );
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nfslam-latency-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn jobs_pair_with_their_results_and_the_frames_that_applied_them() {
    // Keyframes at frames 0, 3, 4, 6, 7, 10. Jobs: seq 0 object 1 r0 and seq 1 object 2 r0
    // at frame 3; seq 2 object 4 r0 at frame 6, answered (result 1 of worker 0) but never
    // applied; seq 3 object 1 r1 at frame 7 (never answered). Worker 1 (object 1) answers seq 0 with
    // its result 0, applied before frame 7; worker 0 (object 2) answers seq 1 with its
    // result 0, applied before frame 5 (named by frame 5's pose only). A stray result of
    // worker 1 claims object 9 for job seq 1 (mismatch), one names no recorded job (orphan).
    let kf = |k: u64, f: u64, a: &[u64]| (KeyframeUpdateTopic::INFO, keyframe(k, f, a));
    let ps = |f: u64, a: &[u64]| (CameraPoseTopic::INFO, pose(f, a));
    let r_obj1 = result_seq(1, 0);
    let r_obj2 = result_seq(0, 0);
    let mut msgs: Vec<(&'static TopicInfo, Vec<u8>)> = vec![kf(0, 0, &[]), ps(0, &[])];
    msgs.extend([ps(1, &[]), ps(2, &[])]);
    // Worker 0's result recorded before the jobs (interleaving), then the jobs.
    msgs.push((ShapeResultTopic::INFO, result(0, 1, 3, 2, 0)));
    msgs.extend([
        kf(1, 3, &[]),
        (ShapeJobTopic::INFO, job(0, 3, 1, 0)),
        (ShapeJobTopic::INFO, job(1, 3, 2, 0)),
        ps(3, &[]),
    ]);
    msgs.extend([kf(2, 4, &[]), ps(4, &[])]);
    msgs.push(ps(5, &[r_obj2]));
    msgs.push((ShapeResultTopic::INFO, result(0, 0, 3, 1, 0)));
    msgs.push((ShapeResultTopic::INFO, result(1, 1, 3, 9, 0))); // mismatch
    msgs.push((ShapeResultTopic::INFO, result(2, 77, 3, 1, 0))); // orphan
    msgs.extend([
        kf(3, 6, &[]),
        (ShapeJobTopic::INFO, job(2, 6, 4, 0)),
        ps(6, &[]),
    ]);
    msgs.push((ShapeResultTopic::INFO, result(1, 2, 6, 4, 0)));
    msgs.extend([
        kf(4, 7, &[r_obj1]),
        (ShapeJobTopic::INFO, job(3, 7, 1, 1)),
        ps(7, &[r_obj1]),
    ]);
    msgs.extend([ps(8, &[]), ps(9, &[]), kf(5, 10, &[]), ps(10, &[])]);

    let path = tmp("latency.mcap");
    let mut w = RecordingWriter::create(
        &path,
        &RunInfo {
            source: "test".into(),
            config: String::new(),
        },
    )
    .unwrap();
    for (info, bytes) in &msgs {
        w.write(info, bytes).unwrap();
    }
    w.finish().unwrap();

    let rec = Recording::open(&path).unwrap();
    let l = shape_latencies(&rec).unwrap();
    let want = vec![
        JobLatency {
            object_id: 1,
            revision: 0,
            worker: 1,
            job_seq: 0,
            issued_frame: 3,
            result_seq: Some(r_obj1),
            applied_frame: Some(7),
            frames: Some(4),
            keyframes: Some(2), // frames 4 and 6
        },
        JobLatency {
            object_id: 2,
            revision: 0,
            worker: 0,
            job_seq: 1,
            issued_frame: 3,
            result_seq: Some(r_obj2),
            applied_frame: Some(5),
            frames: Some(2),
            keyframes: Some(1), // frame 4
        },
        JobLatency {
            object_id: 4,
            revision: 0,
            worker: 0,
            job_seq: 2,
            issued_frame: 6,
            result_seq: Some(result_seq(0, 1)),
            applied_frame: None,
            frames: None,
            keyframes: None,
        },
        JobLatency {
            object_id: 1,
            revision: 1,
            worker: 1,
            job_seq: 3,
            issued_frame: 7,
            result_seq: None,
            applied_frame: None,
            frames: None,
            keyframes: None,
        },
    ];
    assert_eq!(l.jobs, want);
    assert_eq!(l.results, 5);
    assert_eq!(l.orphan_results, 1);
    assert_eq!(l.mismatched.len(), 1, "{:?}", l.mismatched);
    assert!(l.mismatched[0].contains("object 9"), "{:?}", l.mismatched);
    assert_eq!(l.answered(), 3);
    assert_eq!(
        l.applied().map(|j| j.job_seq).collect::<Vec<_>>(),
        vec![0, 1]
    );
    std::fs::remove_file(&path).ok();
}
