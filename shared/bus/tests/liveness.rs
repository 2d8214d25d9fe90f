//! Dead readers and writers between real processes: a publisher never fails or hangs on a
//! reader that was `kill -9`ed, a dead writer's delivered messages stay readable, readers that
//! join late get the messages publishers kept, and a blocked publisher reports it.
//!
//! The other process is this test binary run again with `NFSLAM_BUS_TEST_ROLE` set (one test
//! each), so the tests need no other binary.

use nfslam_bus::{Bus, MessageMeta, Publisher, Subscriber, TopicOptions};
use nfslam_msgs::markers::DetectionsTopic;
use nfslam_msgs::{Detections, DetectionsArgs};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

const ROLE: &str = "NFSLAM_BUS_TEST_ROLE";
const PREFIX: &str = "NFSLAM_BUS_TEST_PREFIX";

fn prefix(tag: &str) -> String {
    format!("nfslam-test-live-{tag}-{}", std::process::id())
}

fn publish(p: &mut Publisher<DetectionsTopic>, frame: u64) {
    p.publish(
        &MessageMeta {
            frame_id: frame,
            ..Default::default()
        },
        |fbb, h| {
            Detections::create(
                fbb,
                &DetectionsArgs {
                    header: Some(h),
                    width: 7,
                    ..Default::default()
                },
            )
        },
    )
    .unwrap();
}

/// Runs this test binary as the other process of test `test`, in role `role`.
fn spawn(test: &str, role: &str, prefix: &str) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args([test, "--exact", "--nocapture", "--test-threads", "1"])
        .env(ROLE, role)
        .env(PREFIX, prefix)
        .spawn()
        .unwrap()
}

/// The role of this process, if it is the other one.
fn role() -> Option<(String, String)> {
    Some((std::env::var(ROLE).ok()?, std::env::var(PREFIX).ok()?))
}

fn small() -> TopicOptions {
    TopicOptions {
        subscriber_buffer: 2,
        ..TopicOptions::for_topic(<DetectionsTopic as nfslam_msgs::Topic>::INFO)
    }
}

/// A reader that stops reading and is killed: the publisher, blocked on its full buffer,
/// removes it within a bounded time and delivers to the living reader; nothing fails.
#[test]
fn a_killed_reader_is_removed_and_the_publisher_goes_on() {
    if let Some((role, prefix)) = role() {
        assert_eq!(role, "stuck-reader");
        let bus = Bus::new(&prefix, "stuck-reader").unwrap();
        let _sub = Subscriber::<DetectionsTopic>::new(&bus, &small()).unwrap();
        // Subscribed; never reads.
        std::thread::sleep(Duration::from_secs(600));
        return;
    }
    let p = prefix("deadreader");
    let bus = Bus::new(&p, "writer").unwrap();
    let live = Subscriber::<DetectionsTopic>::new(
        &bus,
        &TopicOptions::for_topic(<DetectionsTopic as nfslam_msgs::Topic>::INFO),
    )
    .unwrap();
    let mut publisher = Publisher::<DetectionsTopic>::new(&bus, "detector", &small()).unwrap();
    let mut child = spawn(
        "a_killed_reader_is_removed_and_the_publisher_goes_on",
        "stuck-reader",
        &p,
    );
    assert!(publisher.wait_for_subscribers(2, Duration::from_secs(60)));
    // Fill the stuck reader's buffer, then kill it.
    for k in 0..2 {
        publish(&mut publisher, k);
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let t = Instant::now();
    let mut got = 0;
    for k in 2..12 {
        publish(&mut publisher, k);
        while live.try_recv().unwrap().is_some() {
            got += 1;
        }
    }
    while live.try_recv().unwrap().is_some() {
        got += 1;
    }
    let took = t.elapsed();
    assert_eq!(got, 12, "the living reader gets every message");
    assert!(
        took < Duration::from_secs(10),
        "a dead reader held the publisher {took:?}"
    );
    assert_eq!(publisher.subscribers(), 1, "the dead reader is gone");
    assert_eq!(bus.activity().undelivered_count(), 0);
}

/// Messages a writer sent before it was killed are still received by a reader that already
/// had them queued, even after the writer's resources are removed.
#[test]
fn messages_of_a_killed_writer_stay_readable() {
    if let Some((role, prefix)) = role() {
        assert_eq!(role, "writer");
        let bus = Bus::new(&prefix, "writer").unwrap();
        let mut publisher = Publisher::<DetectionsTopic>::with_defaults(&bus, "detector").unwrap();
        assert!(publisher.wait_for_subscribers(1, Duration::from_secs(60)));
        for k in 0..3 {
            publish(&mut publisher, k);
        }
        std::thread::sleep(Duration::from_secs(600));
        return;
    }
    let p = prefix("deadwriter");
    let bus = Bus::new(&p, "reader").unwrap();
    let sub = Subscriber::<DetectionsTopic>::with_defaults(&bus).unwrap();
    let mut child = spawn("messages_of_a_killed_writer_stay_readable", "writer", &p);
    // Wait until the three are queued (the reader has not taken any yet).
    let t = Instant::now();
    while sub.publishers() == 0 || t.elapsed() < Duration::from_millis(10) {
        std::thread::sleep(Duration::from_millis(20));
        assert!(t.elapsed() < Duration::from_secs(60), "no writer");
    }
    // Take the first so the reader has mapped the writer's memory, then kill the writer.
    let first = loop {
        if let Some((_, h)) = sub.try_recv().unwrap() {
            break h;
        }
        std::thread::sleep(Duration::from_millis(5));
        assert!(t.elapsed() < Duration::from_secs(60), "nothing arrived");
    };
    assert_eq!(first.frame_id, 0);
    std::thread::sleep(Duration::from_millis(300));
    child.kill().unwrap();
    child.wait().unwrap();
    let (removed, _) = nfslam_bus::cleanup_dead_nodes_of(&p);
    assert!(!removed.is_empty(), "the killed writer left a dead node");
    let mut frames = vec![first.frame_id];
    while let Some((_, h)) = sub.try_recv().unwrap() {
        frames.push(h.frame_id);
    }
    assert_eq!(
        frames,
        vec![0, 1, 2],
        "queued messages of a dead writer are kept"
    );
}

/// A reader that joins late asks for what the publisher kept: it gets the last messages
/// (the ones a restarted service may have missed), in order, once the idle publisher's
/// process looks for new readers.
#[test]
fn a_late_reader_gets_the_kept_messages() {
    let p = prefix("history");
    let bus = Bus::new(&p, "t").unwrap();
    let mut publisher = Publisher::<DetectionsTopic>::with_defaults(&bus, "detector").unwrap();
    for k in 0..20 {
        publish(&mut publisher, k);
    }
    let opts = TopicOptions {
        history: 5,
        ..TopicOptions::for_topic(<DetectionsTopic as nfslam_msgs::Topic>::INFO)
    };
    let late = Subscriber::<DetectionsTopic>::new(&bus, &opts).unwrap();
    let none = Subscriber::<DetectionsTopic>::with_defaults(&bus).unwrap();
    bus.update_connections();
    let mut frames = Vec::new();
    while let Some((_, h)) = late.try_recv().unwrap() {
        frames.push(h.frame_id);
    }
    assert_eq!(frames, vec![15, 16, 17, 18, 19]);
    assert!(
        none.try_recv().unwrap().is_none(),
        "no history unless asked"
    );
}

/// While a publish waits for a living reader's full buffer, the process counts as blocked on
/// that topic (what its heartbeat reports); past the delivery timeout that reader's copy is
/// dropped and counted, and the publish succeeds.
#[test]
fn a_blocked_publish_is_reported_and_a_timeout_drops_only_that_copy() {
    let p = prefix("blocked");
    let bus = Bus::new(&p, "t").unwrap();
    let opts = TopicOptions {
        delivery_timeout: Duration::from_millis(700),
        ..small()
    };
    let sub = Subscriber::<DetectionsTopic>::new(&bus, &small()).unwrap();
    let mut publisher = Publisher::<DetectionsTopic>::new(&bus, "detector", &opts).unwrap();
    publish(&mut publisher, 0);
    publish(&mut publisher, 1);
    let activity = std::sync::Arc::clone(bus.activity());
    let stop = std::sync::atomic::AtomicBool::new(false);
    let seen = std::thread::scope(|s| {
        let watcher = s.spawn(|| {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let a = activity.snapshot();
                if a.kind == nfslam_msgs::Activity::Blocked {
                    return Some(a.blocked_on);
                }
                std::thread::sleep(Duration::from_millis(2));
            }
            None
        });
        // The reader's buffer is full and it does not read: this publish waits, then drops.
        publish(&mut publisher, 2);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        watcher.join().unwrap()
    });
    assert_eq!(seen, Some("detections"));
    assert_eq!(bus.activity().snapshot().kind, nfslam_msgs::Activity::Busy);
    assert_eq!(bus.activity().undelivered_count(), 1);
    let mut frames = Vec::new();
    while let Some((_, h)) = sub.try_recv().unwrap() {
        frames.push(h.frame_id);
    }
    assert_eq!(
        frames,
        vec![0, 1],
        "the copy for the full reader was dropped"
    );
}

/// A busy reader that has not taken anything from a new publisher yet (iceoryx2 attaches a
/// reader to a publisher at its next receive) loses nothing when its buffer fills meanwhile:
/// the publisher waits for it (upstream iceoryx2 dropped those messages silently; see
/// vendor/iceoryx2/NFSLAM-PATCH.md).
#[test]
fn a_busy_reader_not_yet_attached_loses_nothing() {
    let p = prefix("unattached");
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = {
        let p = p.clone();
        std::thread::spawn(move || {
            let bus = Bus::new(&p, "reader").unwrap();
            let sub = Subscriber::<DetectionsTopic>::new(&bus, &small()).unwrap();
            tx.send(()).unwrap();
            // Busy: takes nothing for a while after the publisher appeared.
            std::thread::sleep(Duration::from_millis(800));
            let mut frames = Vec::new();
            let t = Instant::now();
            while frames.len() < 6 && t.elapsed() < Duration::from_secs(30) {
                if let Some((_, h)) = sub.recv_timeout(Duration::from_millis(100)).unwrap() {
                    frames.push(h.frame_id);
                }
            }
            frames
        })
    };
    rx.recv().unwrap();
    let bus = Bus::new(&p, "writer").unwrap();
    let mut publisher = Publisher::<DetectionsTopic>::new(&bus, "detector", &small()).unwrap();
    assert!(publisher.wait_for_subscribers(1, Duration::from_secs(30)));
    for k in 0..6 {
        publish(&mut publisher, k);
    }
    assert_eq!(reader.join().unwrap(), vec![0, 1, 2, 3, 4, 5]);
    assert_eq!(bus.activity().undelivered_count(), 0);
}

/// A reader of health that stops reading (a frozen process) holds every heartbeat up to the
/// topic's delivery timeout (1 s); the beats still come once per second to the other readers
/// (the launcher's watchdog), since the next beat is due one period after the previous one
/// started, not after it was delivered.
#[test]
fn heartbeats_keep_their_cadence_while_a_health_reader_is_frozen() {
    use nfslam_bus::runtime::Heartbeat;
    use nfslam_msgs::markers::HealthTopic;
    let p = prefix("cadence");
    let frozen_bus = Bus::new(&p, "frozen").unwrap();
    let one = TopicOptions {
        subscriber_buffer: 1,
        ..TopicOptions::for_topic(<HealthTopic as nfslam_msgs::Topic>::INFO)
    };
    let frozen = Subscriber::<HealthTopic>::new(&frozen_bus, &one).unwrap();
    let reader_bus = Bus::new(&p, "watchdog").unwrap();
    let reader = Subscriber::<HealthTopic>::with_defaults(&reader_bus).unwrap();
    let bus = Bus::new(&p, "service").unwrap();
    let _heartbeat = Heartbeat::new(&bus, "service").unwrap();
    // The frozen reader takes the first beat (so it is attached), then never reads again.
    let t = Instant::now();
    while frozen.try_recv().unwrap().is_none() {
        assert!(t.elapsed() < Duration::from_secs(10), "no first beat");
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut at = Vec::new();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(8) {
        if reader
            .recv_timeout(Duration::from_millis(50))
            .unwrap()
            .is_some()
        {
            at.push(Instant::now());
        }
    }
    // From the third beat on, every beat waits the full second for the frozen reader.
    let gaps: Vec<f64> = at
        .windows(2)
        .skip(2)
        .map(|w| (w[1] - w[0]).as_secs_f64())
        .collect();
    assert!(gaps.len() >= 4, "too few beats: {gaps:?}");
    let widest = gaps.iter().cloned().fold(0.0, f64::max);
    assert!(
        widest < 1.6,
        "beats {gaps:?} s apart: held up beyond their cadence"
    );
    drop(frozen);
}
