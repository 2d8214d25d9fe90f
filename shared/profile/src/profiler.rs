//! Recording spans in one process, and its CPU time.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// Environment variable naming the directory profiles are written to.
pub const PROFILE_DIR_ENV: &str = "NFSLAM_PROFILE_DIR";

/// Span name of the time a service waits for its next input.
pub const WAIT: &str = "wait";

/// One span: stage `name` of frame `frame` (u64::MAX when no frame), on the process's main
/// thread unless `thread` says otherwise.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SpanRecord {
    /// Stage name (`wait` for waiting on input).
    pub name: String,
    /// Frame id the stage worked on.
    pub frame: u64,
    /// Start, microseconds since the Unix epoch (comparable across processes).
    pub start_us: u64,
    /// Duration, microseconds.
    pub dur_us: u64,
}

/// What one process wrote at exit.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Profile {
    /// Service name.
    pub service: String,
    /// Process id.
    pub pid: u32,
    /// Incarnation (restart count) of the process.
    pub incarnation: u64,
    /// User CPU seconds of the whole process (every thread), from `/proc/self/stat`.
    pub cpu_user_s: f64,
    /// System CPU seconds of the whole process.
    pub cpu_system_s: f64,
    /// Wall seconds from the profiler's creation to the profile's writing.
    pub wall_s: f64,
    /// Start, microseconds since the Unix epoch.
    pub start_us: u64,
    /// Frames the process handled (as the service counts them).
    pub frames: u64,
    /// The spans, in recording order.
    pub spans: Vec<SpanRecord>,
}

/// User and system CPU seconds of this process so far (every thread), from
/// `/proc/self/stat` (clock ticks of 1/100 s, Linux's fixed `USER_HZ`); `None` off Linux.
pub fn process_cpu_seconds() -> Option<(f64, f64)> {
    cpu_seconds_of(Path::new("/proc/self/stat"))
}

/// User and system CPU seconds from a `/proc/<pid>/stat` file.
pub fn cpu_seconds_of(stat: &Path) -> Option<(f64, f64)> {
    let text = std::fs::read_to_string(stat).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let rest = &text[text.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // Fields 14 and 15 (utime, stime) are at 11 and 12 after the state (field 3).
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime / 100.0, stime / 100.0))
}

fn unix_us(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

/// Records the spans of one process; a no-op unless [`PROFILE_DIR_ENV`] is set.
#[derive(Debug)]
pub struct Profiler {
    service: String,
    dir: Option<PathBuf>,
    start: Instant,
    start_us: u64,
    spans: Vec<SpanRecord>,
    frames: u64,
}

impl Profiler {
    /// A profiler for `service`, on when [`PROFILE_DIR_ENV`] names a directory.
    pub fn from_env(service: &str) -> Self {
        let dir = std::env::var_os(PROFILE_DIR_ENV)
            .filter(|d| !d.is_empty())
            .map(PathBuf::from);
        Self::new(service, dir)
    }

    /// A profiler writing to `dir` (`None`: off).
    pub fn new(service: &str, dir: Option<PathBuf>) -> Self {
        Self {
            service: service.to_string(),
            dir,
            start: Instant::now(),
            start_us: unix_us(SystemTime::now()),
            spans: Vec::new(),
            frames: 0,
        }
    }

    /// Whether spans are recorded.
    pub fn enabled(&self) -> bool {
        self.dir.is_some()
    }

    /// The current instant, to pass to [`Profiler::record`] later.
    pub fn now(&self) -> Instant {
        Instant::now()
    }

    /// Records stage `name` of `frame` from `start` until now; returns now.
    pub fn record(&mut self, name: &str, frame: u64, start: Instant) -> Instant {
        let end = Instant::now();
        if self.dir.is_some() {
            let rel = start.saturating_duration_since(self.start).as_micros() as u64;
            self.spans.push(SpanRecord {
                name: name.to_string(),
                frame,
                start_us: self.start_us + rel,
                dur_us: end.saturating_duration_since(start).as_micros() as u64,
            });
        }
        end
    }

    /// Counts one handled frame.
    pub fn frame_done(&mut self) {
        self.frames += 1;
    }

    /// The profile so far (CPU time read now).
    pub fn profile(&self) -> Profile {
        let (user, system) = process_cpu_seconds().unwrap_or((0.0, 0.0));
        Profile {
            service: self.service.clone(),
            pid: std::process::id(),
            incarnation: std::env::var("NFSLAM_INCARNATION")
                .ok()
                .and_then(|s| s.parse().ok())
                .unwrap_or(0),
            cpu_user_s: user,
            cpu_system_s: system,
            wall_s: self.start.elapsed().as_secs_f64(),
            start_us: self.start_us,
            frames: self.frames,
            spans: self.spans.clone(),
        }
    }

    /// Writes `<dir>/<service>-<pid>.profile.json` (nothing when off); returns its path.
    pub fn write(&self) -> std::io::Result<Option<PathBuf>> {
        let Some(dir) = &self.dir else {
            return Ok(None);
        };
        std::fs::create_dir_all(dir)?;
        let p = self.profile();
        let path = dir.join(format!("{}-{}.profile.json", p.service, p.pid));
        let text = serde_json::to_vec(&p).map_err(std::io::Error::other)?;
        std::fs::write(&path, text)?;
        Ok(Some(path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_time_of_this_process_grows_with_work() {
        let (u0, s0) = process_cpu_seconds().expect("Linux /proc");
        // Spin for 0.3 s of CPU at least (wall time bounds it from below).
        let t = Instant::now();
        let mut x = 0u64;
        while t.elapsed().as_secs_f64() < 0.3 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        let (u1, s1) = process_cpu_seconds().unwrap();
        assert!(u1 + s1 >= u0 + s0, "CPU time went back");
        assert!(u1 + s1 - u0 - s0 > 0.0, "0.3 s of spinning counted no CPU");
    }

    #[test]
    fn stat_parsing_handles_spaces_in_the_command_name() {
        let dir = std::env::temp_dir().join(format!("nfslam-profile-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("stat");
        // pid (comm) state ppid pgrp session tty tpgid flags minflt cminflt majflt cmajflt utime stime
        std::fs::write(&f, "42 (a b) c) S 1 2 3 4 5 6 7 8 9 10 250 75 0 0").unwrap();
        assert_eq!(cpu_seconds_of(&f), Some((2.5, 0.75)));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn spans_are_written_only_when_enabled() {
        let off = Profiler::new("x", None);
        assert!(off.write().unwrap().is_none());
        let dir = std::env::temp_dir().join(format!("nfslam-profile-w-{}", std::process::id()));
        let mut on = Profiler::new("svc", Some(dir.clone()));
        let t = on.now();
        std::thread::sleep(std::time::Duration::from_millis(5));
        on.record("stage", 7, t);
        on.frame_done();
        let path = on.write().unwrap().unwrap();
        let p: Profile = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        assert_eq!(p.service, "svc");
        assert_eq!(p.frames, 1);
        assert_eq!(p.spans.len(), 1);
        assert_eq!((p.spans[0].name.as_str(), p.spans[0].frame), ("stage", 7));
        assert!(p.spans[0].dur_us >= 5000, "{:?}", p.spans[0]);
        assert!(p.spans[0].start_us >= p.start_us);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
