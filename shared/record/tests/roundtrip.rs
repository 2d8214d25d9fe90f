//! Recordings written from messages built with `nfslam_msgs::build`, read back with our
//! reader and with the mcap crate's plain reader.

mod common;
use common::header;
use foxglove::Decode;
use foxglove::messages as fg;
use nfslam_geometry::{GreyImage, StereoCamera};
use nfslam_msgs::markers::{CameraPoseTopic, HealthTopic, StereoFrameTopic};
use nfslam_msgs::{
    CameraPose, CameraPoseArgs, Health, HealthArgs, InputRef, Pose, TOPICS, Topic, TopicId,
    TopicInfo, TrackingState, build, flatbuffers,
};
use nfslam_record::{
    FLATBUFFER, Gap, RecordError, Recording, RecordingWriter, RunInfo, WriterOptions,
    foxglove_channels as fx,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nfslam-record-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn image(w: u32, h: u32, seed: u32) -> GreyImage {
    let data = (0..w * h)
        .map(|i| (i.wrapping_mul(2_654_435_761).wrapping_add(seed * 977) >> 13) as u8)
        .collect();
    GreyImage::from_vec(w, h, data).unwrap()
}

fn camera() -> StereoCamera {
    StereoCamera {
        width: 96,
        height: 40,
        ..StereoCamera::kitti_00()
    }
}

fn stereo_frame(seq: u64) -> Vec<u8> {
    let cam = camera();
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let h = header(&mut fbb, "player", seq, seq, &[]);
    let (l, r) = (image(96, 40, seq as u32), image(96, 40, 1000 + seq as u32));
    let root = build::stereo_frame(&mut fbb, h, &cam, &l, &r);
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

fn camera_pose(seq: u64) -> Vec<u8> {
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let inputs = [InputRef::new(TopicId::StereoFrame, seq)];
    let h = header(&mut fbb, "frontend", seq, seq, &inputs);
    let pose = Pose::new(0.0, 0.0, 0.0, 1.0, 0.1 * seq as f64, 0.0, 1.5 * seq as f64);
    let root = CameraPose::create(
        &mut fbb,
        &CameraPoseArgs {
            header: Some(h),
            pose: Some(&pose),
            state: TrackingState::Ok,
            is_keyframe: seq.is_multiple_of(2),
            tracked_points: 100 + seq as u32,
        },
    );
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

fn health(seq: u64) -> Vec<u8> {
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let h = header(&mut fbb, "mapper", seq, 0, &[]);
    let service = fbb.create_string("mapper");
    let root = Health::create(
        &mut fbb,
        &HealthArgs {
            header: Some(h),
            service: Some(service),
            processed: seq,
            ..Default::default()
        },
    );
    fbb.finish(root, None);
    fbb.finished_data().to_vec()
}

/// A run: interleaved stereo frames, poses and heartbeats, in the order they are written.
fn run_messages(frames: u64) -> Vec<(&'static TopicInfo, Vec<u8>)> {
    let mut out = Vec::new();
    for k in 0..frames {
        out.push((StereoFrameTopic::INFO, stereo_frame(k)));
        out.push((CameraPoseTopic::INFO, camera_pose(k)));
        if k.is_multiple_of(3) {
            out.push((HealthTopic::INFO, health(k / 3)));
        }
    }
    out
}

fn run_info() -> RunInfo {
    RunInfo {
        source: "kitti:/data/00".into(),
        config: "[graph]\nworkers = 2\n".into(),
    }
}

fn write(path: &Path, msgs: &[(&'static TopicInfo, Vec<u8>)]) -> nfslam_record::RecordingStats {
    let mut w = RecordingWriter::create(path, &run_info()).unwrap();
    for (info, bytes) in msgs {
        w.write(info, bytes).unwrap();
    }
    w.finish().unwrap()
}

#[test]
fn every_message_comes_back_once_with_identical_bytes_in_order() {
    let path = tmp("roundtrip.mcap");
    let msgs = run_messages(7);
    let stats = write(&path, &msgs);
    assert_eq!(stats.messages, msgs.len() as u64);
    assert!(stats.gaps.is_empty(), "{:?}", stats.gaps);

    let rec = Recording::open(&path).unwrap();
    assert_eq!(rec.run_info(), Some(run_info()));
    let back = rec.messages().unwrap();
    assert_eq!(back.len(), msgs.len());
    for (i, ((info, bytes), m)) in msgs.iter().zip(&back).enumerate() {
        assert_eq!(m.topic.name, info.name, "message {i}");
        assert!(
            m.bytes == *bytes,
            "message {i} ({}) bytes differ",
            info.name
        );
        assert_eq!(m.header, (info.header_of)(bytes).unwrap());
    }

    let s = rec.summary().unwrap();
    assert!(s.gaps.is_empty());
    let count = |name: &str| s.topics.iter().find(|t| t.topic == name).unwrap().messages;
    assert_eq!(count("stereo_frame"), 7);
    assert_eq!(count("camera_pose"), 7);
    assert_eq!(count("health"), 3);
    assert_eq!(count("map_update"), 0);
    assert_eq!(
        s.topics.len(),
        TOPICS.len(),
        "every registry topic has a channel"
    );
    assert_eq!((s.first_frame_id, s.last_frame_id), (Some(0), Some(6)));
    assert_eq!(s.first_stamp_ns, Some(1_000_000_000));
    assert_eq!(s.last_stamp_ns, Some(1_600_000_000));
    assert!((s.duration_s - 0.6).abs() < 1e-12);
    assert_eq!(s.compression, vec!["zstd".to_string()]);
    let fox: BTreeMap<&str, u64> = s
        .foxglove
        .iter()
        .map(|c| (c.channel.as_str(), c.messages))
        .collect();
    assert_eq!(fox[fx::LEFT_IMAGE], 7);
    assert_eq!(fox[fx::RIGHT_IMAGE], 7);
    assert_eq!(fox[fx::LEFT_CALIBRATION], 7);
    assert_eq!(fox[fx::RIGHT_CALIBRATION], 7);
    assert_eq!(fox[fx::TF], 14, "baseline per frame + pose per frame");
    assert_eq!(fox[fx::TRAJECTORY], 7);
    // The human table names every topic.
    let table = nfslam_record::cli::render(&s);
    for t in TOPICS {
        assert!(table.contains(t.name), "{table}");
    }
}

#[test]
fn identical_input_gives_identical_files() {
    let (a, b) = (tmp("det-a.mcap"), tmp("det-b.mcap"));
    let msgs = run_messages(12);
    write(&a, &msgs);
    write(&b, &msgs);
    let (a, b) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    assert!(a == b, "two recordings of the same messages differ");
}

#[test]
fn sequence_gaps_are_detected_by_writer_and_reader() {
    let path = tmp("gaps.mcap");
    let mut msgs = run_messages(6);
    // Drop stereo frames 2 and 3 and pose 4.
    msgs.retain(|(info, bytes)| {
        let h = (info.header_of)(bytes).unwrap();
        !(info.name == "stereo_frame" && (h.seq == 2 || h.seq == 3)
            || info.name == "camera_pose" && h.seq == 4)
    });
    let mut w = RecordingWriter::create(&path, &run_info()).unwrap();
    for (info, bytes) in &msgs {
        w.write(info, bytes).unwrap();
    }
    let expected = vec![
        Gap {
            topic: "stereo_frame".into(),
            producer: "player".into(),
            expected_seq: 2,
            got_seq: 4,
        },
        Gap {
            topic: "camera_pose".into(),
            producer: "frontend".into(),
            expected_seq: 4,
            got_seq: 5,
        },
    ];
    assert_eq!(w.gaps(), &expected[..]);
    let stats = w.finish().unwrap();
    assert_eq!(stats.gaps, expected);
    let s = Recording::open(&path).unwrap().summary().unwrap();
    assert_eq!(s.gaps, expected, "the reader recomputes the same gaps");
    assert_eq!(s.gaps[0].missing(), 2);
}

#[test]
fn plain_mcap_reader_sees_indexes_statistics_and_schemas() {
    let path = tmp("plain.mcap");
    let msgs = run_messages(9);
    let stats = write(&path, &msgs);
    let data = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&data)
        .unwrap()
        .expect("summary section");
    let st = summary.stats.as_ref().expect("statistics");
    let total = msgs.len() as u64 + stats.foxglove_messages;
    assert_eq!(st.message_count, total);
    assert_eq!(st.chunk_count as usize, summary.chunk_indexes.len());
    assert!(!summary.chunk_indexes.is_empty());
    assert_eq!(st.message_start_time, 1_000_000_000);
    assert_eq!(st.message_end_time, 1_800_000_000);
    assert_eq!(st.metadata_count, 1);

    // Per-channel counts: nfslam channels carry their registry metadata and flatbuffer schemas.
    let mut by_topic: BTreeMap<String, u64> = BTreeMap::new();
    for (id, n) in &st.channel_message_counts {
        by_topic.insert(summary.channels[id].topic.clone(), *n);
    }
    assert_eq!(by_topic["/stereo_frame"], 9);
    assert_eq!(by_topic["/camera_pose"], 9);
    for t in TOPICS {
        let c = summary
            .channels
            .values()
            .find(|c| c.topic == format!("/{}", t.name))
            .unwrap_or_else(|| panic!("channel /{}", t.name));
        let schema = c.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, FLATBUFFER);
        assert_eq!(schema.name, t.schema_name);
        assert!(
            schema.data.as_ref() == t.bfbs,
            "{}: schema data is the bfbs",
            t.name
        );
        assert_eq!(c.message_encoding, FLATBUFFER);
        assert_eq!(c.metadata["nfslam.schema_version"], t.version.to_string());
        assert_eq!(c.metadata["nfslam.topic_id"], t.id.0.to_string());
        assert_eq!(
            c.metadata["nfslam.fingerprint"],
            format!("{:016x}", t.fingerprint)
        );
    }

    // Message indexes of every chunk point at every message exactly once.
    let mut indexed = 0;
    for ci in &summary.chunk_indexes {
        assert_eq!(ci.compression, "zstd");
        assert!(ci.compressed_size < ci.uncompressed_size);
        let idx = summary.read_message_indexes(&data, ci).unwrap();
        for (ch, entries) in &idx {
            for e in entries {
                let m = summary.seek_message(&data, ci, e).unwrap();
                assert_eq!(m.channel.id, ch.id);
                assert_eq!(m.log_time, e.log_time);
                indexed += 1;
            }
        }
    }
    assert_eq!(indexed, total);

    // Messages: sequence = header seq, log/publish time = stamp; Foxglove messages decode.
    let mut left_images = 0;
    let mut last_traj = 0;
    for m in mcap::MessageStream::new(&data).unwrap() {
        let m = m.unwrap();
        match m.channel.topic.as_str() {
            "/stereo_frame" => {
                let h = (StereoFrameTopic::INFO.header_of)(&m.data).unwrap();
                assert_eq!(m.sequence as u64, h.seq);
                assert_eq!((m.log_time, m.publish_time), (h.stamp_ns, h.stamp_ns));
                // Images once: the stored message's pixels are zero (the PNG holds them).
                assert_eq!(
                    m.channel
                        .metadata
                        .get(nfslam_record::images::PIXELS_META)
                        .map(String::as_str),
                    Some(nfslam_record::images::PIXELS_PNG)
                );
                let f = flatbuffers::root::<nfslam_msgs::StereoFrame>(&m.data).unwrap();
                let px = f.left().data().unwrap().bytes();
                assert_eq!(px.len(), 96 * 40);
                assert!(px.iter().all(|&b| b == 0));
            }
            t if t == fx::LEFT_IMAGE => {
                let img = fg::CompressedImage::decode(&m.data[..]).unwrap();
                assert_eq!(img.format, "png");
                assert_eq!(img.frame_id, fx::LEFT_FRAME);
                // An independent decoder (png crate) gives the published pixels.
                let dec = png::Decoder::new(std::io::Cursor::new(img.data.to_vec()));
                let mut r = dec.read_info().unwrap();
                let mut px = vec![0; r.output_buffer_size().unwrap()];
                r.next_frame(&mut px).unwrap();
                assert_eq!((r.info().width, r.info().height), (96, 40));
                let k = m.sequence;
                assert_eq!(px, image(96, 40, k).data);
                let ts = img.timestamp.unwrap();
                assert_eq!(ts.total_nanos(), m.log_time);
                left_images += 1;
            }
            t if t == fx::RIGHT_CALIBRATION => {
                let c = fg::CameraCalibration::decode(&m.data[..]).unwrap();
                let cam = camera();
                assert_eq!(
                    c.k,
                    vec![cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]
                );
                assert!((c.p[3] + cam.fx * cam.baseline).abs() < 1e-12);
                assert_eq!(c.frame_id, fx::RIGHT_FRAME);
            }
            t if t == fx::TF => {
                let tf = fg::FrameTransforms::decode(&m.data[..]).unwrap();
                let t = &tf.transforms[0];
                if t.parent_frame_id == fx::LEFT_FRAME {
                    assert_eq!(t.child_frame_id, fx::RIGHT_FRAME);
                    assert_eq!(t.translation.unwrap().x, camera().baseline);
                } else {
                    assert_eq!(
                        (t.parent_frame_id.as_str(), t.child_frame_id.as_str()),
                        (fx::WORLD_FRAME, fx::LEFT_FRAME)
                    );
                    let z = t.translation.unwrap().z;
                    assert!((z - 1.5 * m.sequence as f64).abs() < 1e-12);
                }
            }
            t if t == fx::TRAJECTORY => {
                let p = fg::PosesInFrame::decode(&m.data[..]).unwrap();
                assert_eq!(
                    p.poses.len(),
                    last_traj + 1,
                    "the trajectory grows by one pose"
                );
                last_traj = p.poses.len();
            }
            _ => {}
        }
    }
    assert_eq!(left_images, 9);
    assert_eq!(last_traj, 9);
}

#[test]
fn files_that_are_not_recordings_are_clear_errors_naming_the_file() {
    let path = tmp("full.mcap");
    write(&path, &run_messages(5));
    let data = std::fs::read(&path).unwrap();
    // Cut inside the leading magic: not even an unfinished recording.
    let short = tmp("truncated-3.mcap");
    std::fs::write(&short, &data[..3]).unwrap();
    let err = Recording::open(&short).unwrap_err();
    assert!(matches!(err, RecordError::Truncated { .. }), "{err}");
    assert!(err.to_string().contains("truncated-3.mcap"), "{err}");
    let not = tmp("not.mcap");
    std::fs::write(&not, b"hello, this is not an mcap file at all").unwrap();
    let err = Recording::open(&not).unwrap_err();
    assert!(matches!(err, RecordError::NotMcap { .. }), "{err}");
    assert!(err.to_string().contains("not.mcap"));
    let missing = tmp("missing.mcap");
    let err = Recording::open(&missing).unwrap_err();
    assert!(err.to_string().contains("missing.mcap"), "{err}");
}

#[test]
fn corrupt_chunk_is_a_clear_error() {
    let path = tmp("corrupt.mcap");
    write(&path, &run_messages(5));
    let mut data = std::fs::read(&path).unwrap();
    // Flip bytes in the middle of the first chunk's compressed data.
    let summary = mcap::Summary::read(&data).unwrap().unwrap();
    let ci = &summary.chunk_indexes[0];
    let mid = (ci.chunk_start_offset + ci.chunk_length / 2) as usize;
    for b in &mut data[mid..mid + 16] {
        *b ^= 0x5a;
    }
    std::fs::write(&path, &data).unwrap();
    let rec = Recording::open(&path).unwrap();
    let err = rec.messages().unwrap_err();
    assert!(matches!(err, RecordError::Corrupt { .. }), "{err}");
    assert!(err.to_string().contains("corrupt.mcap"), "{err}");
}

#[test]
fn another_schema_version_is_a_clear_error_naming_topic_and_versions() {
    let path = tmp("version.mcap");
    let info = HealthTopic::INFO;
    let newer: &'static TopicInfo = Box::leak(Box::new(TopicInfo {
        version: info.version + 1,
        ..*info
    }));
    let mut w = RecordingWriter::create(&path, &run_info()).unwrap();
    w.write(newer, &health(0)).unwrap();
    w.finish().unwrap();
    let err = Recording::open(&path).unwrap_err();
    assert!(matches!(err, RecordError::SchemaVersion { .. }), "{err}");
    let text = err.to_string();
    assert!(
        text.contains("health")
            && text.contains(&format!("v{}", info.version + 1))
            && text.contains(&format!("v{}", info.version))
            && text.contains("version.mcap"),
        "{text}"
    );
}

#[test]
fn invalid_buffers_are_refused_naming_the_topic() {
    let path = tmp("invalid.mcap");
    let mut w = RecordingWriter::create(&path, &run_info()).unwrap();
    let err = w
        .write(StereoFrameTopic::INFO, &[0u8, 1, 2, 3, 4, 5, 6, 7])
        .unwrap_err();
    assert!(err.to_string().contains("stereo_frame"), "{err}");
    // A health buffer is not a stereo frame either (required fields missing).
    let err = w.write(StereoFrameTopic::INFO, &health(0)).unwrap_err();
    assert!(matches!(err, RecordError::InvalidMessage { .. }), "{err}");
    assert_eq!(w.messages(), 0);
}

#[test]
fn uncompressed_recordings_read_back_the_same() {
    let path = tmp("plainchunks.mcap");
    let msgs = run_messages(4);
    let opts = WriterOptions {
        compress: false,
        foxglove: false,
        ..WriterOptions::default()
    };
    let mut w = RecordingWriter::create_with(&path, &run_info(), &opts).unwrap();
    for (info, bytes) in &msgs {
        w.write(info, bytes).unwrap();
    }
    w.finish().unwrap();
    let rec = Recording::open(&path).unwrap();
    let back = rec.messages().unwrap();
    assert!(back.iter().zip(&msgs).all(|(m, (_, b))| m.bytes == *b));
    let s = rec.summary().unwrap();
    assert_eq!(s.compression, vec![String::new()]);
    assert!(s.foxglove.is_empty());

    // Foxglove without images: calibration, tf and trajectory only.
    let opts = WriterOptions {
        foxglove_images: false,
        ..WriterOptions::default()
    };
    let mut w = RecordingWriter::create_with(&path, &run_info(), &opts).unwrap();
    for (info, bytes) in &msgs {
        w.write(info, bytes).unwrap();
    }
    w.finish().unwrap();
    let s = Recording::open(&path).unwrap().summary().unwrap();
    let channels: Vec<&str> = s.foxglove.iter().map(|c| c.channel.as_str()).collect();
    assert!(!channels.contains(&fx::LEFT_IMAGE) && !channels.contains(&fx::RIGHT_IMAGE));
    assert!(channels.contains(&fx::LEFT_CALIBRATION) && channels.contains(&fx::TRAJECTORY));
}

#[test]
fn streaming_visits_the_same_messages_as_collecting() {
    let path = tmp("stream.mcap");
    write(&path, &run_messages(5));
    let rec = Recording::open(&path).unwrap();
    let all = rec.messages().unwrap();
    let mut streamed = Vec::new();
    rec.for_each_message(|m| {
        streamed.push((m.topic.name, m.header.seq, m.bytes));
        Ok(())
    })
    .unwrap();
    assert_eq!(streamed.len(), all.len());
    for (a, (name, seq, bytes)) in all.iter().zip(&streamed) {
        assert_eq!((a.topic.name, a.header.seq), (*name, *seq));
        assert!(a.bytes == *bytes);
    }
}
