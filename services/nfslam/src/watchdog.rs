//! The launcher's watchdog: which service is really stuck.
//!
//! Every service beats once per second from a thread of its own (`nfslam_bus::runtime::
//! Heartbeat`), reporting what its main loop does (`Activity`: busy, waiting for input, or
//! blocked in a publish on a reader's full buffer) and a progress counter (inputs taken,
//! messages sent). A service is killed (and restarted by policy) only when
//! - no heartbeat came for `heartbeat_timeout_s`: the process is frozen (stopped, or every
//!   thread hung), since a living process beats whatever its main loop does; or
//! - a (re)started process sent no first heartbeat within [`STARTUP_TIMEOUT`]: it hangs in
//!   start-up. Before its heartbeat thread runs a process cannot beat (it loads, joins the
//!   bus, opens its topics: seconds on a loaded machine), so until its first beat it is judged
//!   on the start-up allowance the launcher gives every service at the start of a run, not on
//!   `heartbeat_timeout_s`; from its first beat on (the heartbeat thread then beats through
//!   whatever start-up work follows, e.g. a restarted mapper rebuilding its map) the
//!   heartbeat timeout applies; or
//! - it reported itself busy, without progress, for `stall_timeout_s`: its main loop is stuck
//!   in its own work.
//!
//! Waiting for input and waiting for a reader are never held against a service: the reader it
//! waits for is judged on its own heartbeats, and a reader whose process died is removed from
//! delivery by the publisher within `nfslam_bus::DEAD_READER_CHECK`.

use nfslam_msgs::{Activity, Health};
use std::time::{Duration, Instant};

/// How long a started or restarted process has for its first heartbeat (at the start of a
/// run: to report ready).
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(60);

/// What the watchdog knows about one service.
#[derive(Clone, Debug)]
pub struct Liveness {
    /// The last beat, or the (re)start while there was none.
    last_beat: Instant,
    /// Whether this incarnation has beaten yet.
    beaten: bool,
    progress: u64,
    /// Since when the service has been busy without progress.
    stalled_since: Instant,
    activity: Activity,
    activity_ms: u64,
    blocked_on: String,
    last_warning: Option<Instant>,
}

impl Liveness {
    /// A service started at `now` (it has until `now + STARTUP_TIMEOUT` for its first beat).
    pub fn new(now: Instant) -> Self {
        Self {
            last_beat: now,
            beaten: false,
            progress: 0,
            stalled_since: now,
            activity: Activity::Waiting,
            activity_ms: 0,
            blocked_on: String::new(),
            last_warning: None,
        }
    }

    /// Restarts the clocks (the service was just started or restarted).
    pub fn reset(&mut self, now: Instant) {
        *self = Self::new(now);
    }

    /// Restarts the clocks of a service that has already beaten (it reported ready): from
    /// `now` on the heartbeat timeout applies, not the start-up allowance.
    pub fn running_since(&mut self, now: Instant) {
        *self = Self::new(now);
        self.beaten = true;
    }

    /// A heartbeat arrived at `now`.
    pub fn beat(&mut self, h: &Health<'_>, now: Instant) {
        self.last_beat = now;
        self.beaten = true;
        if h.progress() != self.progress || h.activity() != Activity::Busy {
            self.stalled_since = now;
        }
        self.progress = h.progress();
        self.activity = h.activity();
        self.activity_ms = h.activity_ms();
        self.blocked_on = h.blocked_on().unwrap_or_default().to_string();
    }

    /// Why the service must be killed now, if it must: `heartbeat` is the longest silence
    /// between beats, `startup` the longest wait for the first beat of an incarnation,
    /// `stall` the longest busy time without progress.
    pub fn verdict(
        &self,
        now: Instant,
        heartbeat: Duration,
        startup: Duration,
        stall: Duration,
    ) -> Option<String> {
        let silent = now.saturating_duration_since(self.last_beat);
        if !self.beaten {
            return (silent > startup).then(|| {
                format!(
                    "sent no heartbeat in the {:.0} s since it started (it hangs in start-up)",
                    silent.as_secs_f64()
                )
            });
        }
        if silent > heartbeat {
            return Some(format!(
                "sent no heartbeat for {:.0} s (the process is frozen or hung)",
                silent.as_secs_f64()
            ));
        }
        let stalled = now.saturating_duration_since(self.stalled_since);
        if self.activity == Activity::Busy && stalled > stall {
            return Some(format!(
                "was busy for {:.0} s without taking an input or sending a message (stuck)",
                stalled.as_secs_f64()
            ));
        }
        None
    }

    /// A service blocked on a reader for a long time: a warning naming the topic, at most every
    /// 30 s (a reader outside the graph, e.g. a stopped external tool, holds the run up).
    pub fn blocked_warning(&mut self, now: Instant) -> Option<String> {
        let long = Duration::from_secs(30);
        if self.activity != Activity::Blocked || Duration::from_millis(self.activity_ms) < long {
            return None;
        }
        if self
            .last_warning
            .is_some_and(|t| now.duration_since(t) < long)
        {
            return None;
        }
        self.last_warning = Some(now);
        Some(format!(
            "has waited {:.0} s for a reader of {} whose buffer is full (a reader outside the graph that stopped reading holds the run up; set delivery_timeout_s to drop its copies)",
            self.activity_ms as f64 * 1e-3,
            self.blocked_on
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nfslam_msgs::{HealthArgs, flatbuffers};

    fn health(activity: Activity, progress: u64, activity_ms: u64) -> Vec<u8> {
        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let header = nfslam_msgs::Header::create(&mut fbb, &Default::default());
        let topic = fbb.create_string("stereo_frame");
        let root = Health::create(
            &mut fbb,
            &HealthArgs {
                header: Some(header),
                activity,
                progress,
                activity_ms,
                blocked_on: Some(topic),
                ..Default::default()
            },
        );
        fbb.finish(root, None);
        fbb.finished_data().to_vec()
    }

    /// A start instant and the timeouts of a test run: heartbeat 3 s, start-up 60 s, stall
    /// 120 s.
    fn clocks() -> (Instant, Duration, Duration, Duration) {
        (
            Instant::now(),
            Duration::from_secs(3),
            Duration::from_secs(60),
            Duration::from_secs(120),
        )
    }

    fn beat(l: &mut Liveness, a: Activity, p: u64, ms: u64, at: Instant) {
        let b = health(a, p, ms);
        l.beat(&flatbuffers::root::<Health>(&b).unwrap(), at);
    }

    #[test]
    fn waiting_and_blocked_services_are_alive_silent_or_stalled_ones_are_not() {
        let t0 = Instant::now();
        let s = |x| t0 + Duration::from_secs(x);
        let (hb, up, stall) = (
            Duration::from_secs(15),
            STARTUP_TIMEOUT,
            Duration::from_secs(120),
        );
        let mut l = Liveness::new(t0);
        // Blocked on a reader or waiting for input for a long time, beating: alive.
        for k in 1..300 {
            let a = if k % 2 == 0 {
                Activity::Blocked
            } else {
                Activity::Waiting
            };
            beat(&mut l, a, 5, k * 1000, s(k));
            assert_eq!(l.verdict(s(k), hb, up, stall), None, "second {k}");
        }
        // Busy with progress: alive.
        for k in 300..600 {
            beat(&mut l, Activity::Busy, k, 0, s(k));
            assert_eq!(l.verdict(s(k), hb, up, stall), None);
        }
        // Busy without progress past the stall timeout: stuck.
        for k in 600..=721 {
            beat(&mut l, Activity::Busy, 599, 0, s(k));
        }
        assert!(l.verdict(s(721), hb, up, stall).unwrap().contains("stuck"));
        // No heartbeat at all: frozen.
        let mut l = Liveness::new(t0);
        beat(&mut l, Activity::Waiting, 1, 0, s(1));
        assert_eq!(l.verdict(s(16), hb, up, stall), None);
        assert!(l.verdict(s(17), hb, up, stall).unwrap().contains("frozen"));
    }

    /// The flaky frozen-reader test: a restarted mapper needed more than the 3 s heartbeat
    /// timeout to load and open its topics before its heartbeat thread ran, and was killed a
    /// second time. Until its first beat a process is judged on the start-up allowance; from
    /// it on, on the heartbeat timeout (also while it rebuilds, busy with progress).
    #[test]
    fn a_restarted_service_has_the_startup_allowance_for_its_first_beat_only() {
        let (t0, hb, up, stall) = clocks();
        let ms = |x| t0 + Duration::from_millis(x);
        let mut l = Liveness::new(t0);
        l.reset(ms(1000)); // restarted at 1 s
        // Loading, joining the bus, opening topics: no beat yet, well past the heartbeat
        // timeout, within the start-up allowance.
        for k in [1_000, 4_001, 10_000, 61_000] {
            assert_eq!(l.verdict(ms(k), hb, up, stall), None, "{k} ms");
        }
        // First beat at 7 s, then a rebuild: busy, one step of progress per beat.
        for (i, k) in (7_000..40_000).step_by(1_000).enumerate() {
            beat(&mut l, Activity::Busy, i as u64, 0, ms(k));
            assert_eq!(l.verdict(ms(k + 999), hb, up, stall), None, "{k} ms");
        }
        // Beats stop: the heartbeat timeout applies again, not the start-up allowance.
        assert_eq!(l.verdict(ms(42_000), hb, up, stall), None);
        assert!(
            l.verdict(ms(42_001), hb, up, stall)
                .unwrap()
                .contains("frozen")
        );
        // A process that never beats is killed once the allowance is over.
        let l = Liveness::new(t0);
        assert_eq!(l.verdict(ms(60_000), hb, up, stall), None);
        assert!(
            l.verdict(ms(60_001), hb, up, stall)
                .unwrap()
                .contains("start-up")
        );
    }

    /// A CI flake of `services_waiting_for_a_frozen_reader_are_not_killed`: supervision
    /// restarted every service's clocks as if just started, so a mapper frozen before its
    /// next beat (within a second at max rate) had the minute of start-up allowance and was
    /// never killed. A service that reported ready is judged on the heartbeat timeout.
    #[test]
    fn a_ready_service_frozen_before_its_next_beat_is_killed_on_the_heartbeat_timeout() {
        let (t0, hb, up, stall) = clocks();
        let ms = |x| t0 + Duration::from_millis(x);
        let mut l = Liveness::new(t0);
        beat(&mut l, Activity::Waiting, 0, 0, ms(500)); // ready
        l.running_since(ms(2_000)); // supervision starts; frozen from here on
        assert_eq!(l.verdict(ms(5_000), hb, up, stall), None);
        assert!(
            l.verdict(ms(5_001), hb, up, stall)
                .unwrap()
                .contains("frozen")
        );
    }

    #[test]
    fn a_long_block_is_warned_about_naming_the_topic() {
        let t0 = Instant::now();
        let mut l = Liveness::new(t0);
        beat(&mut l, Activity::Blocked, 1, 10_000, t0);
        assert!(l.blocked_warning(t0).is_none());
        beat(&mut l, Activity::Blocked, 1, 31_000, t0);
        let w = l.blocked_warning(t0).unwrap();
        assert!(w.contains("stereo_frame"), "{w}");
        assert!(l.blocked_warning(t0).is_none(), "at most every 30 s");
    }
}
