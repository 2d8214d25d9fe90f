//! What a process's main loop is doing, as the bus sees it: processing (busy), sleeping until
//! an input arrives (waiting) or inside a publish that waits for a reader's full buffer
//! (blocked). The bus operations that wait set it; the heartbeat thread reports it with a
//! progress counter, so the launcher's watchdog can tell a service that waits for others from
//! one that is stuck (ARCHITECTURE.md, "Liveness").

use nfslam_msgs::Activity as Kind;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::time::Instant;

/// The shared activity of one process (one per [`crate::Bus`]).
#[derive(Debug)]
pub struct Activity {
    epoch: Instant,
    kind: AtomicU8,
    /// Milliseconds since `epoch` when `kind` was entered.
    since_ms: AtomicU64,
    progress: AtomicU64,
    undelivered: AtomicU64,
    blocked_on: Mutex<&'static str>,
}

/// A snapshot for a heartbeat.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ActivitySnapshot {
    /// What the main loop does.
    pub kind: Kind,
    /// Milliseconds in it.
    pub for_ms: u64,
    /// Work done so far.
    pub progress: u64,
    /// The topic a publish waits on (when blocked).
    pub blocked_on: &'static str,
    /// Copies dropped for readers that took nothing within the delivery timeout.
    pub undelivered: u64,
}

impl Default for Activity {
    fn default() -> Self {
        Self {
            epoch: Instant::now(),
            kind: AtomicU8::new(Kind::Busy.0),
            since_ms: AtomicU64::new(0),
            progress: AtomicU64::new(0),
            undelivered: AtomicU64::new(0),
            blocked_on: Mutex::new(""),
        }
    }
}

impl Activity {
    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    fn enter(&self, kind: Kind) {
        if self.kind.swap(kind.0, Ordering::Relaxed) != kind.0 {
            self.since_ms.store(self.now_ms(), Ordering::Relaxed);
        }
    }

    /// The main loop processes (the watchdog expects progress).
    pub fn busy(&self) {
        self.enter(Kind::Busy);
    }

    /// The main loop sleeps until an input or an acknowledgement arrives.
    pub fn waiting(&self) {
        self.enter(Kind::Waiting);
    }

    /// A publish waits for a reader of `topic` whose buffer is full.
    pub fn blocked(&self, topic: &'static str) {
        if let Ok(mut b) = self.blocked_on.lock() {
            *b = topic;
        }
        self.enter(Kind::Blocked);
    }

    /// One unit of work done (an input taken, a message sent, a recovery step).
    pub fn step(&self) {
        self.progress.fetch_add(1, Ordering::Relaxed);
    }

    /// Counts a message copy dropped for a reader that did not take it in time.
    pub(crate) fn undelivered(&self) {
        self.undelivered.fetch_add(1, Ordering::Relaxed);
    }

    /// Copies dropped so far.
    pub fn undelivered_count(&self) -> u64 {
        self.undelivered.load(Ordering::Relaxed)
    }

    /// The current activity.
    pub fn snapshot(&self) -> ActivitySnapshot {
        let kind = Kind(self.kind.load(Ordering::Relaxed));
        let since = self.since_ms.load(Ordering::Relaxed);
        ActivitySnapshot {
            kind,
            for_ms: self.now_ms().saturating_sub(since),
            progress: self.progress.load(Ordering::Relaxed),
            blocked_on: if kind == Kind::Blocked {
                self.blocked_on.lock().map_or("", |b| *b)
            } else {
                ""
            },
            undelivered: self.undelivered.load(Ordering::Relaxed),
        }
    }

    /// Marks the loop waiting until the guard drops (then busy again).
    pub fn wait_guard(&self) -> WaitGuard<'_> {
        self.waiting();
        WaitGuard(self)
    }
}

/// Sets the activity back to busy when dropped.
#[derive(Debug)]
pub struct WaitGuard<'a>(&'a Activity);

impl Drop for WaitGuard<'_> {
    fn drop(&mut self) {
        self.0.busy();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_and_progress_are_reported() {
        let a = Activity::default();
        assert_eq!(a.snapshot().kind, Kind::Busy);
        {
            let _g = a.wait_guard();
            assert_eq!(a.snapshot().kind, Kind::Waiting);
        }
        assert_eq!(a.snapshot().kind, Kind::Busy);
        a.blocked("stereo_frame");
        let s = a.snapshot();
        assert_eq!((s.kind, s.blocked_on), (Kind::Blocked, "stereo_frame"));
        a.step();
        a.step();
        a.undelivered();
        let s = a.snapshot();
        assert_eq!((s.progress, s.undelivered), (2, 1));
        a.busy();
        assert_eq!(a.snapshot().blocked_on, "");
    }
}
