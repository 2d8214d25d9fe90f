//! In-process checks of the bus: zero-copy round trip, byte-exact raw republishing,
//! run isolation by prefix and schema-version errors.

use nfslam_bus::{
    Bus, BusError, MessageMeta, Publisher, RawPublisher, RawSubscriber, Subscriber, TopicOptions,
};
use nfslam_geometry::{GreyImage, StereoCamera};
use nfslam_msgs::markers::{HealthTopic, StereoFrameTopic};
use nfslam_msgs::{InputRef, Topic, TopicId, TopicInfo, build};
use std::time::Duration;

fn prefix(tag: &str) -> String {
    format!("nfslam-test-{tag}-{}", std::process::id())
}

fn image(w: u32, h: u32, seed: u8) -> GreyImage {
    let data = (0..w * h)
        .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
        .collect();
    GreyImage::from_vec(w, h, data).unwrap()
}

#[test]
fn stereo_frames_arrive_intact_and_in_order() {
    let p = prefix("order");
    let bus = Bus::new(&p, "test").unwrap();
    let sub = Subscriber::<StereoFrameTopic>::with_defaults(&bus).unwrap();
    let mut publ = Publisher::<StereoFrameTopic>::with_defaults(&bus, "player").unwrap();
    let cam = StereoCamera::kitti_00();
    let inputs = [InputRef::new(TopicId::Health, 7)];
    for k in 0..5u64 {
        let (l, r) = (image(1241, 376, k as u8), image(1241, 376, 100 + k as u8));
        let meta = MessageMeta {
            frame_id: k,
            stamp_ns: k * 100_000_000,
            inputs: &inputs,
        };
        let seq = publ
            .publish(&meta, |fbb, h| build::stereo_frame(fbb, h, &cam, &l, &r))
            .unwrap();
        assert_eq!(seq, k);
        let (msg, header) = sub
            .recv_timeout(Duration::from_secs(5))
            .unwrap()
            .expect("frame arrives");
        assert_eq!(
            (header.frame_id, header.seq, header.stamp_ns),
            (k, k, k * 100_000_000)
        );
        assert_eq!(header.producer, "player");
        assert_eq!(header.inputs, vec![(TopicId::Health, 7)]);
        let root = msg.root();
        let left = build::grey_image(&root.left()).unwrap();
        let right = build::grey_image(&root.right()).unwrap();
        assert_eq!(left, l);
        assert_eq!(right, r);
        assert_eq!(
            nfslam_msgs::camera_from_calibration(root.calibration().unwrap()),
            cam
        );
    }
    assert!(sub.try_recv().unwrap().is_none());
}

/// Publishes one stereo frame with the typed publisher and returns its bytes as received.
fn recorded_stereo_frame(bus: &Bus, sub: &RawSubscriber, frame_id: u64, seed: u8) -> Vec<u8> {
    let mut publ = Publisher::<StereoFrameTopic>::with_defaults(bus, "player").unwrap();
    let cam = StereoCamera::kitti_00();
    let (l, r) = (image(640, 200, seed), image(640, 200, seed + 1));
    publ.publish(
        &MessageMeta {
            frame_id,
            ..Default::default()
        },
        |fbb, h| build::stereo_frame(fbb, h, &cam, &l, &r),
    )
    .unwrap();
    let (first, _) = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
    first.bytes().to_vec()
}

/// Republishes `original` with `opts` and checks the subscriber gets exactly those bytes.
fn republish_exact(
    bus: &Bus,
    sub: &RawSubscriber,
    opts: &TopicOptions,
    original: &[u8],
    frame_id: u64,
) -> RawPublisher {
    let mut raw = RawPublisher::new(bus, StereoFrameTopic::INFO, opts).unwrap();
    raw.publish(original).unwrap();
    let (again, header) = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
    assert_eq!(header.frame_id, frame_id);
    assert!(again.bytes() == original, "republished bytes differ");
    raw
}

#[test]
fn raw_republishing_is_byte_exact() {
    let p = prefix("raw");
    let bus = Bus::new(&p, "test").unwrap();
    let opts = TopicOptions::for_topic(StereoFrameTopic::INFO);
    let sub = RawSubscriber::new(&bus, StereoFrameTopic::INFO, &opts).unwrap();
    let original = recorded_stereo_frame(&bus, &sub, 3, 1);
    let mut raw = republish_exact(&bus, &sub, &opts, &original, 3);
    // Garbage is refused with an error naming the topic.
    let err = raw.publish(&[1, 2, 3, 4, 5, 6, 7, 8]).unwrap_err();
    assert!(err.to_string().contains("stereo_frame"), "{err}");
}

/// A republished message larger than the publisher's initial buffer (its builder grows in
/// shared memory) is still byte-exact.
#[test]
fn raw_republishing_grows_byte_exact() {
    let p = prefix("rawgrow");
    let bus = Bus::new(&p, "test").unwrap();
    let opts = TopicOptions::for_topic(StereoFrameTopic::INFO);
    let sub = RawSubscriber::new(&bus, StereoFrameTopic::INFO, &opts).unwrap();
    let original = recorded_stereo_frame(&bus, &sub, 4, 5);
    let small = TopicOptions {
        initial_message_bytes: 16 << 10,
        ..opts
    };
    assert!(original.len() > 8 * small.initial_message_bytes);
    republish_exact(&bus, &sub, &small, &original, 4);
}

#[test]
fn runs_with_different_prefixes_are_isolated() {
    let a = Bus::new(&prefix("iso-a"), "a").unwrap();
    let b = Bus::new(&prefix("iso-b"), "b").unwrap();
    let sub_b = Subscriber::<HealthTopic>::with_defaults(&b).unwrap();
    let mut pub_a = Publisher::<HealthTopic>::with_defaults(&a, "a").unwrap();
    pub_a
        .publish(&MessageMeta::default(), |fbb, h| {
            nfslam_msgs::Health::create(
                fbb,
                &nfslam_msgs::HealthArgs {
                    header: Some(h),
                    ..Default::default()
                },
            )
        })
        .unwrap();
    assert!(
        sub_b
            .recv_timeout(Duration::from_millis(50))
            .unwrap()
            .is_none()
    );
}

#[test]
fn a_different_schema_version_is_a_clear_error() {
    let p = prefix("version");
    let bus = Bus::new(&p, "test").unwrap();
    let _sub = Subscriber::<HealthTopic>::with_defaults(&bus).unwrap();
    let info = HealthTopic::INFO;
    let newer: &'static TopicInfo = Box::leak(Box::new(TopicInfo {
        version: info.version + 1,
        ..*info
    }));
    let err = RawSubscriber::new(&bus, newer, &TopicOptions::for_topic(newer)).unwrap_err();
    assert!(matches!(err, BusError::SchemaVersion { .. }), "{err}");
    let text = err.to_string();
    assert!(
        text.contains("health") && text.contains(&format!("v{}", info.version + 1)),
        "{text}"
    );
}

/// Publishes a varied sequence (fields present, then absent) and returns every received buffer.
fn publish_sequence(tag: &str) -> Vec<Vec<u8>> {
    let bus = Bus::new(&prefix(tag), "test").unwrap();
    let info = StereoFrameTopic::INFO;
    let sub = RawSubscriber::new(&bus, info, &TopicOptions::for_topic(info)).unwrap();
    let mut publ = Publisher::<StereoFrameTopic>::with_defaults(&bus, "player").unwrap();
    let cam = StereoCamera::kitti_00();
    let mut out = Vec::new();
    for k in 0..12u64 {
        let w = if k % 3 == 0 { 320 } else { 1241 };
        let (l, r) = (image(w, 100, k as u8), image(w, 100, 3));
        // Alternate default (omitted) and set header fields, so stale vtable bytes would show.
        let meta = MessageMeta {
            frame_id: if k % 2 == 0 { 0 } else { k },
            stamp_ns: if k % 4 == 1 { 0 } else { 10 * k },
            inputs: &[],
        };
        publ.publish(&meta, |fbb, h| build::stereo_frame(fbb, h, &cam, &l, &r))
            .unwrap();
        let (msg, header) = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
        assert_eq!(header.frame_id, meta.frame_id);
        assert_eq!(header.stamp_ns, meta.stamp_ns);
        out.push(msg.bytes().to_vec());
    }
    out
}

#[test]
fn recycled_shared_memory_gives_valid_and_identical_bytes() {
    // iceoryx2 recycles chunks without zeroing them; the publisher must still produce valid
    // buffers (no stale vtable entries) and the same bytes for the same messages.
    let a = publish_sequence("recycle-a");
    let b = publish_sequence("recycle-b");
    assert_eq!(a.len(), b.len());
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(x == y, "message {k} differs between two identical runs");
    }
}

#[test]
fn an_ack_wait_ends_on_the_ack_on_a_stop_request_or_on_its_timeout() {
    let p = prefix("ack");
    let a = Bus::new(&p, "recorder").unwrap();
    let b = Bus::new(&p, "player").unwrap();
    let acks = nfslam_bus::AckPublisher::new(&a, "recorded").unwrap();
    let mut sub = nfslam_bus::AckSubscriber::new(&b, "recorded").unwrap();
    acks.ack(3).unwrap();
    // No timeout: returns as soon as the acknowledgement is there.
    assert!(sub.wait_until(3, None, || false).unwrap());
    // Nothing for 5: a stop request ends an unbounded wait.
    let t0 = std::time::Instant::now();
    let stop_at = t0 + Duration::from_millis(300);
    assert!(
        !sub.wait_until(5, None, || std::time::Instant::now() >= stop_at)
            .unwrap()
    );
    assert!(t0.elapsed() >= Duration::from_millis(300));
    // A bounded wait times out; a stop request never asked for does not end it.
    let t1 = std::time::Instant::now();
    assert!(!sub.wait_for(5, Duration::from_millis(200)).unwrap());
    assert!(t1.elapsed() >= Duration::from_millis(200));
    acks.ack(5).unwrap();
    assert!(
        sub.wait_until(5, None, || true).unwrap(),
        "an ack beats a stop"
    );
}
