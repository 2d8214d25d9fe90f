//! Recordings the recorder did not finish: cut at every byte offset (a crash or a power loss),
//! with a torn last chunk, closed after a full disk, recovered into finished files, read as
//! the segments of one run; and crafted files that try to make the reader allocate too much.

use nfslam_geometry::{GreyImage, StereoCamera};
use nfslam_msgs::markers::{CameraPoseTopic, StereoFrameTopic};
use nfslam_msgs::{
    CameraPose, CameraPoseArgs, Header, HeaderArgs, Pose, Topic, TopicInfo, TrackingState, build,
    flatbuffers,
};
use nfslam_record::{Recording, RecordingWriter, RunInfo, WriterOptions, segment_path};
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nfslam-record-crash-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn header<'a>(
    fbb: &mut flatbuffers::FlatBufferBuilder<'a>,
    producer: &str,
    seq: u64,
) -> flatbuffers::WIPOffset<Header<'a>> {
    let producer = fbb.create_string(producer);
    let inputs = fbb.create_vector::<nfslam_msgs::InputRef>(&[]);
    Header::create(
        fbb,
        &HeaderArgs {
            frame_id: seq,
            stamp_ns: seq * 100_000_000,
            seq,
            producer: Some(producer),
            inputs: Some(inputs),
        },
    )
}

fn stereo_frame(seq: u64) -> Vec<u8> {
    let cam = StereoCamera {
        width: 64,
        height: 32,
        ..StereoCamera::kitti_00()
    };
    let img = |s: u64| {
        let data = (0..64u64 * 32)
            .map(|i| (i.wrapping_mul(2_654_435_761).wrapping_add(s * 7919) >> 11) as u8)
            .collect();
        GreyImage::from_vec(64, 32, data).unwrap()
    };
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let h = header(&mut fbb, "player", seq);
    let root = build::stereo_frame(&mut fbb, h, &cam, &img(seq), &img(seq + 500));
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

fn camera_pose(seq: u64) -> Vec<u8> {
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let h = header(&mut fbb, "mapper", seq);
    let pose = Pose::new(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, seq as f64);
    let root = CameraPose::create(
        &mut fbb,
        &CameraPoseArgs {
            header: Some(h),
            pose: Some(&pose),
            state: TrackingState::Ok,
            ..Default::default()
        },
    );
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

fn messages(frames: u64) -> Vec<(&'static TopicInfo, Vec<u8>)> {
    (0..frames)
        .flat_map(|k| {
            [
                (StereoFrameTopic::INFO, stereo_frame(k)),
                (CameraPoseTopic::INFO, camera_pose(k)),
            ]
        })
        .collect()
}

/// Writes `msgs`, closing a chunk after every frame (as the recorder does when it owes an
/// acknowledgement); returns the durable length after each frame.
fn write_unfinished(path: &Path, msgs: &[(&'static TopicInfo, Vec<u8>)]) -> Vec<u64> {
    let opts = WriterOptions {
        foxglove: false,
        ..WriterOptions::default()
    };
    let mut w = RecordingWriter::create_with(path, &RunInfo::default(), &opts).unwrap();
    let mut durable = vec![w.durable_len()];
    for pair in msgs.chunks(2) {
        for (info, bytes) in pair {
            w.write(info, bytes).unwrap();
        }
        w.flush_chunk().unwrap();
        durable.push(w.durable_len());
    }
    // Dropping a writer finishes it; a crash does not: leave the file as it is on disk.
    std::mem::forget(w);
    durable
}

fn frames_of(rec: &Recording) -> Vec<u64> {
    rec.messages()
        .unwrap()
        .iter()
        .filter(|m| m.topic.id == StereoFrameTopic::INFO.id)
        .map(|m| m.header.frame_id)
        .collect()
}

/// A file cut at any byte reads back exactly the frames whose chunks were complete, with a
/// warning naming the file; `recover` turns each cut into a finished file with the same
/// messages.
#[test]
fn a_file_cut_anywhere_reads_up_to_its_last_complete_chunk() {
    let path = tmp("unfinished.mcap");
    let msgs = messages(6);
    let durable = write_unfinished(&path, &msgs);
    let data = std::fs::read(&path).unwrap();
    assert_eq!(*durable.last().unwrap(), data.len() as u64);
    // Where each chunk record ends (one per frame; the first also holds the channels).
    let chunk_ends = chunk_ends(&data);
    assert_eq!(chunk_ends.len(), 6);
    let cut_path = tmp("cut.mcap");
    let fixed = tmp("recovered.mcap");
    let mut step = 1usize;
    let mut at = 8usize;
    while at <= data.len() {
        std::fs::write(&cut_path, &data[..at]).unwrap();
        let rec = Recording::open(&cut_path).unwrap_or_else(|e| panic!("cut at {at}: {e}"));
        let complete = chunk_ends.iter().filter(|&&e| e <= at).count();
        assert_eq!(
            frames_of(&rec),
            (0..complete as u64).collect::<Vec<_>>(),
            "cut at {at}"
        );
        let warnings = rec.warnings();
        assert!(
            warnings.len() == 1 && warnings[0].contains("cut.mcap"),
            "{warnings:?}"
        );
        let report = nfslam_record::recover::recover(&cut_path, &fixed).unwrap();
        assert!(!report.input_finished);
        let again = Recording::open(&fixed).unwrap();
        assert!(again.warnings().is_empty() && again.finished());
        assert_eq!(frames_of(&again), frames_of(&rec), "recovered cut at {at}");
        let summary = again.summary().unwrap();
        assert_eq!(summary.nfslam_messages, 2 * complete as u64);
        // Every offset near a chunk boundary, a sample of the others.
        let near = chunk_ends
            .iter()
            .any(|&d| (d as i64 - at as i64).abs() < 24);
        step = if near { 1 } else { 97 };
        at += step;
    }
    let _ = step;
}

/// A chunk whose bytes were torn by the crash (complete length, damaged content) at the end of
/// an unfinished file ends the readable part with a warning; the same damage in the middle
/// of a file is an error naming it.
#[test]
fn a_torn_last_chunk_is_cut_a_damaged_middle_chunk_is_an_error() {
    let path = tmp("torn.mcap");
    let durable = write_unfinished(&path, &messages(4));
    let mut data = std::fs::read(&path).unwrap();
    let last = durable[durable.len() - 2] as usize;
    let mid = (last + data.len()) / 2;
    for b in &mut data[mid..mid + 8] {
        *b ^= 0xa5;
    }
    std::fs::write(&path, &data).unwrap();
    let rec = Recording::open(&path).unwrap();
    assert_eq!(frames_of(&rec), vec![0, 1, 2]);
    assert!(
        rec.warnings()[0].contains("damaged"),
        "{:?}",
        rec.warnings()
    );

    let path = tmp("torn-middle.mcap");
    let durable = write_unfinished(&path, &messages(4));
    let mut data = std::fs::read(&path).unwrap();
    let a = durable[1] as usize;
    let b = durable[2] as usize;
    for x in &mut data[(a + b) / 2..(a + b) / 2 + 8] {
        *x ^= 0xa5;
    }
    std::fs::write(&path, &data).unwrap();
    let err = Recording::open(&path).unwrap_err();
    assert!(err.to_string().contains("torn-middle.mcap"), "{err}");
}

/// After a failed write the writer cuts the file back to its last closed chunk and ends it
/// with a footer: a finished file (no warning) of every closed chunk.
#[test]
fn a_file_closed_after_a_failure_is_finished_at_its_last_chunk() {
    let path = tmp("closed.mcap");
    let opts = WriterOptions {
        foxglove: false,
        reserve_bytes: 256 << 10,
        ..WriterOptions::default()
    };
    let mut w = RecordingWriter::create_with(&path, &RunInfo::default(), &opts).unwrap();
    assert!(path.with_extension("mcap.reserve").is_file());
    for (k, (info, bytes)) in messages(3).iter().enumerate() {
        w.write(info, bytes).unwrap();
        if k == 3 {
            w.flush_chunk().unwrap();
        }
    }
    assert_eq!(w.durable_messages(), 4);
    let len = w.close_after_failure().unwrap();
    assert_eq!(std::fs::metadata(&path).unwrap().len(), len);
    assert!(
        !path.with_extension("mcap.reserve").exists(),
        "the reserve is released"
    );
    let rec = Recording::open(&path).unwrap();
    assert!(
        rec.finished() && rec.warnings().is_empty(),
        "{:?}",
        rec.warnings()
    );
    assert_eq!(frames_of(&rec), vec![0, 1]);
    assert!(rec.summary().unwrap().gaps.is_empty());
}

/// The segments of a run are read as one recording, in order, when the first is opened.
#[test]
fn the_segments_of_a_run_read_as_one_recording() {
    let first = tmp("run.mcap");
    let msgs = messages(6);
    let halves = [&msgs[..6], &msgs[6..]];
    for (k, half) in halves.iter().enumerate() {
        let p = segment_path(&first, k as u32);
        let mut w = RecordingWriter::create(&p, &RunInfo::default()).unwrap();
        for (info, bytes) in *half {
            w.write(info, bytes).unwrap();
        }
        if k == 0 {
            // The first segment was cut by the crash that restarted the recorder.
            w.flush_chunk().unwrap();
            std::mem::forget(w);
        } else {
            w.finish().unwrap();
        }
    }
    assert_eq!(segment_path(&first, 1), tmp("run.1.mcap"));
    let rec = Recording::open(&first).unwrap();
    assert_eq!(rec.files().len(), 2);
    assert_eq!(frames_of(&rec), (0..6).collect::<Vec<_>>());
    let s = rec.summary().unwrap();
    assert!(s.gaps.is_empty(), "{:?}", s.gaps);
    assert_eq!(s.segments.len(), 2);
    assert!(!s.segments[0].finished && s.segments[1].finished);
    assert_eq!(s.warnings.len(), 1);
    // A later segment opened alone is read from there on.
    let later = Recording::open(&segment_path(&first, 1)).unwrap();
    assert_eq!(frames_of(&later), vec![3, 4, 5]);
}

/// A crafted chunk that claims a huge decompressed size, or a record longer than the limit,
/// is refused before anything that size is allocated.
#[test]
fn crafted_sizes_are_refused_not_allocated() {
    let path = tmp("sizes.mcap");
    write_unfinished(&path, &messages(2));
    let data = std::fs::read(&path).unwrap();
    // Find the first chunk record (opcode 0x06) after the header and its records.
    let mut at = 8usize;
    let mut chunk = None;
    while at + 9 <= data.len() {
        let len = u64::from_le_bytes(data[at + 1..at + 9].try_into().unwrap()) as usize;
        if data[at] == 0x06 {
            chunk = Some(at);
            break;
        }
        at += 9 + len;
    }
    let chunk = chunk.expect("a chunk record");
    // uncompressed_size is at body offset 16.
    let mut huge = data.clone();
    huge[chunk + 9 + 16..chunk + 9 + 24].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let p = tmp("huge-chunk.mcap");
    std::fs::write(&p, &huge).unwrap();
    let err = match Recording::open(&p) {
        Err(e) => e.to_string(),
        Ok(r) => r
            .messages()
            .map(|_| String::new())
            .unwrap_or_else(|e| e.to_string()),
    };
    assert!(err.contains("limit") || err.contains("damaged"), "{err}");
    // A record length of 2^60 bytes: the file is cut there (it cannot hold it).
    let mut long = data;
    long[chunk + 1..chunk + 9].copy_from_slice(&(1u64 << 60).to_le_bytes());
    let p = tmp("long-record.mcap");
    std::fs::write(&p, &long).unwrap();
    let rec = Recording::open(&p).unwrap();
    assert!(frames_of(&rec).is_empty());
    let _ = <StereoFrameTopic as Topic>::INFO;
}

/// Where each chunk record of `data` ends.
fn chunk_ends(data: &[u8]) -> Vec<usize> {
    let mut ends = Vec::new();
    let mut i = 8usize;
    while i + 9 <= data.len() {
        let len = u64::from_le_bytes(data[i + 1..i + 9].try_into().unwrap()) as usize;
        if data[i] == 0x06 {
            ends.push(i + 9 + len);
        }
        i += 9 + len;
    }
    ends
}

/// Reads `data[..at]` as a recording: the stereo frames with their pixels, in order.
fn frames_cut_at(data: &[u8], at: usize, name: &str) -> Vec<Vec<u8>> {
    let p = tmp(name);
    std::fs::write(&p, &data[..at]).unwrap();
    let rec = Recording::open(&p).unwrap_or_else(|e| panic!("cut at {at}: {e}"));
    rec.messages()
        .unwrap_or_else(|e| panic!("cut at {at}: {e}"))
        .into_iter()
        .filter(|m| m.topic.id == StereoFrameTopic::INFO.id)
        .map(|m| m.bytes)
        .collect()
}

/// The recorder's own chunking (by size, no explicit flush, images on their Foxglove
/// channels): a frame and its two PNG images are always in one chunk, so a file cut at any
/// chunk end (a crash, or a live file read while the recorder writes it: a restarted mapper
/// rebuilding its map) reads every frame up to the cut with its pixels, and no error.
#[test]
fn a_frame_and_its_images_are_never_split_across_chunks() {
    let path = tmp("grouped.mcap");
    let msgs = messages(8);
    let opts = WriterOptions {
        // Smaller than one frame's blanked message: mcap's own size rule would close the chunk
        // between the frame and its left image.
        chunk_size: 1000,
        ..WriterOptions::default()
    };
    let mut w = RecordingWriter::create_with(&path, &RunInfo::default(), &opts).unwrap();
    for (info, bytes) in &msgs {
        w.write(info, bytes).unwrap();
    }
    std::mem::forget(w);
    let data = std::fs::read(&path).unwrap();
    let ends = chunk_ends(&data);
    assert!(ends.len() >= 8, "{} chunks", ends.len());
    let originals: Vec<&Vec<u8>> = msgs.iter().step_by(2).map(|(_, b)| b).collect();
    let mut last = 0;
    for &at in &ends {
        let frames = frames_cut_at(&data, at, "grouped-cut.mcap");
        assert!(frames.len() >= last, "cut at {at}");
        last = frames.len();
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f, originals[k], "cut at {at}: frame {k}'s pixels");
        }
    }
    assert_eq!(last, 8);
}

/// A file of an older build, whose chunks could end between a frame and its images, cut
/// there (the recorder crashed, or was still writing): the reader ends at the last whole
/// frame, as at any other cut, instead of refusing the file as corrupt. In a finished file
/// the same gap is corruption.
#[test]
fn an_unfinished_file_cut_between_a_frame_and_its_images_reads_up_to_that_frame() {
    let path = tmp("whole.mcap");
    let msgs = messages(4);
    let mut w = RecordingWriter::create(&path, &RunInfo::default()).unwrap();
    for (info, bytes) in &msgs {
        w.write(info, bytes).unwrap();
    }
    w.finish().unwrap();
    // The same messages, one per chunk (each chunk closed before the next message).
    let whole = std::fs::read(&path).unwrap();
    let split = tmp("split.mcap");
    {
        let mut out = mcap::WriteOptions::new()
            .profile("nfslam")
            .chunk_size(Some(1))
            .create(std::io::BufWriter::new(
                std::fs::File::create(&split).unwrap(),
            ))
            .unwrap();
        for m in mcap::MessageStream::new(&whole).unwrap() {
            out.write(&m.unwrap()).unwrap();
        }
        out.finish().unwrap();
    }
    let data = std::fs::read(&split).unwrap();
    let originals: Vec<&Vec<u8>> = msgs.iter().step_by(2).map(|(_, b)| b).collect();
    let finished = frames_cut_at(&data, data.len(), "split-finished.mcap");
    assert_eq!(finished.len(), 4);
    // The first chunk holds the schemas and channels, chunk c > 0 message c - 1; frames whose
    // right image is in the first c messages are whole.
    let topics: Vec<String> = mcap::MessageStream::new(&data)
        .unwrap()
        .map(|m| m.unwrap().channel.topic.clone())
        .collect();
    let ends = chunk_ends(&data);
    assert_eq!(ends.len(), topics.len() + 1);
    let mut cut_inside_a_frame = 0;
    for (c, &at) in ends.iter().enumerate() {
        let frames = frames_cut_at(&data, at, "split-cut.mcap");
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f, originals[k], "cut at {at}: frame {k}'s pixels");
        }
        let whole = topics[..c]
            .iter()
            .filter(|t| *t == "/camera/right/image")
            .count();
        assert_eq!(frames.len(), whole, "cut after chunk {c}");
        // `recover` makes a finished file of it that reads the same frames (a finished copy
        // with the frame but not its images would be refused).
        let fixed = tmp("split-recovered.mcap");
        let report = nfslam_record::recover::recover(&tmp("split-cut.mcap"), &fixed)
            .unwrap_or_else(|e| panic!("recover cut after chunk {c}: {e}"));
        let again = Recording::open(&fixed).unwrap();
        let recovered: Vec<Vec<u8>> = again
            .messages()
            .unwrap_or_else(|e| panic!("recovered cut after chunk {c}: {e}"))
            .into_iter()
            .filter(|m| m.topic.id == StereoFrameTopic::INFO.id)
            .map(|m| m.bytes)
            .collect();
        assert_eq!(recovered, frames, "recovered cut after chunk {c}");
        let dangling =
            c > 0 && (topics[c - 1] == "/stereo_frame" || topics[c - 1] == "/camera/left/image");
        assert_eq!(
            report
                .warning
                .as_deref()
                .is_some_and(|w| w.contains("last stereo frame")),
            dangling,
            "cut after chunk {c}: {:?}",
            report.warning
        );
        if c > 0 && (topics[c - 1] == "/stereo_frame" || topics[c - 1] == "/camera/left/image") {
            cut_inside_a_frame += 1;
        }
    }
    assert_eq!(cut_inside_a_frame, 8);
    // Finished, the frame without its images is corrupt: the file up to the last frame's
    // left image.
    let last = topics
        .iter()
        .rposition(|t| t == "/camera/left/image")
        .unwrap();
    let p = tmp("split-finished-bad.mcap");
    let mut w = mcap::WriteOptions::new()
        .profile("nfslam")
        .chunk_size(Some(1))
        .create(std::io::BufWriter::new(std::fs::File::create(&p).unwrap()))
        .unwrap();
    for m in mcap::MessageStream::new(&data).unwrap().take(last + 1) {
        w.write(&m.unwrap()).unwrap();
    }
    w.finish().unwrap();
    drop(w);
    let err = Recording::open(&p)
        .and_then(|r| r.messages())
        .expect_err("a finished file with a frame whose images are missing");
    assert!(err.to_string().contains("does not follow"), "{err}");
}
