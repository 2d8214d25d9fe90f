//! The profiles of one run, summed up: CPU per frame per service, time per stage, waiting,
//! end-to-end latency.

use crate::profiler::{Profile, WAIT};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Errors reading profiles.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A file is not a profile.
    #[error("{path}: not an NF-SLAM profile: {source}")]
    Parse {
        /// The file.
        path: String,
        /// The cause.
        source: serde_json::Error,
    },
}

/// Reads every `*.profile.json` of `dir`, sorted by service then process id.
pub fn read_profiles(dir: &Path) -> Result<Vec<Profile>, ProfileError> {
    let io = |source| ProfileError::Io {
        path: dir.display().to_string(),
        source,
    };
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        if !path.to_string_lossy().ends_with(".profile.json") {
            continue;
        }
        let bytes = std::fs::read(&path).map_err(|source| ProfileError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let p: Profile = serde_json::from_slice(&bytes).map_err(|source| ProfileError::Parse {
            path: path.display().to_string(),
            source,
        })?;
        out.push(p);
    }
    out.sort_by(|a, b| a.service.cmp(&b.service).then(a.pid.cmp(&b.pid)));
    Ok(out)
}

/// Time of one stage of one service.
#[derive(Clone, Debug, Serialize)]
pub struct StageTime {
    /// Stage name.
    pub name: String,
    /// Spans recorded.
    pub count: usize,
    /// Milliseconds per frame of the run (sum of the spans / frames).
    pub ms_per_frame: f64,
    /// Median span, milliseconds.
    pub p50_ms: f64,
    /// 99th percentile span, milliseconds.
    pub p99_ms: f64,
    /// Longest span, milliseconds.
    pub max_ms: f64,
}

/// One service over the run (all its processes: restarts add up).
#[derive(Clone, Debug, Serialize)]
pub struct ServiceProfile {
    /// Service name.
    pub service: String,
    /// Processes (1 + restarts).
    pub processes: usize,
    /// CPU seconds (user + system, every thread).
    pub cpu_s: f64,
    /// CPU milliseconds per frame of the run.
    pub cpu_ms_per_frame: f64,
    /// Share of one core over the run's wall time.
    pub core_share: f64,
    /// Stages, slowest per frame first; `wait` is the time spent waiting for input.
    pub stages: Vec<StageTime>,
}

/// Latency between two spans of the same frame in two services.
#[derive(Clone, Debug, Serialize)]
pub struct Latency {
    /// Frames measured.
    pub count: usize,
    /// Median, milliseconds.
    pub p50_ms: f64,
    /// 99th percentile, milliseconds.
    pub p99_ms: f64,
    /// Largest, milliseconds.
    pub max_ms: f64,
}

/// A run's profiles summed up.
#[derive(Clone, Debug, Serialize)]
pub struct RunProfile {
    /// Frames of the run.
    pub frames: u64,
    /// Wall seconds the services worked: from the first span's start to the last span's end
    /// (the launcher's start-up, e.g. rendering a sim source, is not in it).
    pub wall_s: f64,
    /// CPU seconds over all processes (services and, when given, the launcher).
    pub cpu_s: f64,
    /// CPU milliseconds per frame over all processes.
    pub cpu_ms_per_frame: f64,
    /// Per service, in graph order as given.
    pub services: Vec<ServiceProfile>,
    /// From the start of the player's `publish` of a frame (capture stamp in) to the end
    /// of the mapper's `publish` of its camera pose (pose out).
    pub latency: Option<Latency>,
}

/// Quantile `q` of sorted values (nearest rank).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn stage_times(spans: &[&crate::SpanRecord], frames: u64) -> Vec<StageTime> {
    let mut by: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for s in spans {
        by.entry(s.name.as_str())
            .or_default()
            .push(s.dur_us as f64 / 1000.0);
    }
    let mut out: Vec<StageTime> = by
        .into_iter()
        .map(|(name, mut v)| {
            v.sort_by(f64::total_cmp);
            StageTime {
                name: name.to_string(),
                count: v.len(),
                ms_per_frame: v.iter().sum::<f64>() / frames.max(1) as f64,
                p50_ms: quantile(&v, 0.5),
                p99_ms: quantile(&v, 0.99),
                max_ms: *v.last().unwrap_or(&f64::NAN),
            }
        })
        .collect();
    out.sort_by(|a, b| {
        (a.name == WAIT)
            .cmp(&(b.name == WAIT))
            .then(b.ms_per_frame.total_cmp(&a.ms_per_frame))
    });
    out
}

/// Latency from the start of span `from` (service, stage) to the end of span `to` of the
/// same frame; each frame's first `from` span and last `to` span.
pub fn latency(profiles: &[Profile], from: (&str, &str), to: (&str, &str)) -> Option<Latency> {
    let mut start: BTreeMap<u64, u64> = BTreeMap::new();
    let mut end: BTreeMap<u64, u64> = BTreeMap::new();
    for p in profiles {
        for s in &p.spans {
            if (p.service.as_str(), s.name.as_str()) == from {
                start.entry(s.frame).or_insert(s.start_us);
            }
            if (p.service.as_str(), s.name.as_str()) == to {
                end.insert(s.frame, s.start_us + s.dur_us);
            }
        }
    }
    let mut v: Vec<f64> = start
        .iter()
        .filter_map(|(f, &a)| end.get(f).map(|&b| b.saturating_sub(a) as f64 / 1000.0))
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(Latency {
        count: v.len(),
        p50_ms: quantile(&v, 0.5),
        p99_ms: quantile(&v, 0.99),
        max_ms: *v.last().unwrap(),
    })
}

impl RunProfile {
    /// Sums up the profiles of a run of `frames` frames; `extra_cpu_s` is CPU outside the
    /// profiles (the launcher's own).
    pub fn new(profiles: &[Profile], frames: u64, extra_cpu_s: f64) -> Self {
        let spans = || profiles.iter().flat_map(|p| p.spans.iter());
        let wall_s = match (
            spans().map(|s| s.start_us).min(),
            spans().map(|s| s.start_us + s.dur_us).max(),
        ) {
            (Some(a), Some(b)) => b.saturating_sub(a) as f64 / 1e6,
            _ => 0.0,
        };
        let mut names: Vec<&str> = profiles.iter().map(|p| p.service.as_str()).collect();
        names.dedup();
        let per_frame = |x: f64| x * 1000.0 / frames.max(1) as f64;
        let services: Vec<ServiceProfile> = names
            .iter()
            .map(|&name| {
                let mine: Vec<&Profile> = profiles.iter().filter(|p| p.service == name).collect();
                let cpu: f64 = mine.iter().map(|p| p.cpu_user_s + p.cpu_system_s).sum();
                let spans: Vec<&crate::SpanRecord> =
                    mine.iter().flat_map(|p| p.spans.iter()).collect();
                ServiceProfile {
                    service: name.to_string(),
                    processes: mine.len(),
                    cpu_s: cpu,
                    cpu_ms_per_frame: per_frame(cpu),
                    core_share: if wall_s > 0.0 { cpu / wall_s } else { 0.0 },
                    stages: stage_times(&spans, frames),
                }
            })
            .collect();
        let cpu_s = services.iter().map(|s| s.cpu_s).sum::<f64>() + extra_cpu_s;
        RunProfile {
            frames,
            wall_s,
            cpu_s,
            cpu_ms_per_frame: per_frame(cpu_s),
            services,
            latency: latency(profiles, ("player", "publish"), ("mapper", "publish")),
        }
    }

    /// The summary as text: one block per service (CPU per frame, share of a core, stages).
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "time per frame over {} frames in {:.1} s: {:.1} ms CPU per frame over all processes ({:.2} cores)\n",
            self.frames,
            self.wall_s,
            self.cpu_ms_per_frame,
            if self.wall_s > 0.0 {
                self.cpu_s / self.wall_s
            } else {
                0.0
            }
        );
        for svc in &self.services {
            s += &format!(
                "  {:<10} {:>6.1} ms CPU/frame ({:>4.0} % of a core)",
                svc.service,
                svc.cpu_ms_per_frame,
                100.0 * svc.core_share
            );
            let stages: Vec<String> = svc
                .stages
                .iter()
                .map(|st| format!("{} {:.1} (p99 {:.1})", st.name, st.ms_per_frame, st.p99_ms))
                .collect();
            if !stages.is_empty() {
                s += &format!("  stages ms/frame: {}", stages.join(", "));
            }
            s.push('\n');
        }
        if let Some(l) = &self.latency {
            s += &format!(
                "  end to end (player publish -> mapper pose): p50 {:.1} ms, p99 {:.1} ms over {} frames\n",
                l.p50_ms, l.p99_ms, l.count
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SpanRecord;

    fn profile(service: &str, cpu: f64, spans: Vec<(&str, u64, u64, u64)>) -> Profile {
        Profile {
            service: service.into(),
            pid: 1,
            incarnation: 0,
            cpu_user_s: cpu,
            cpu_system_s: 0.0,
            wall_s: 1.0,
            start_us: 0,
            frames: 0,
            spans: spans
                .into_iter()
                .map(|(n, f, s, d)| SpanRecord {
                    name: n.into(),
                    frame: f,
                    start_us: s,
                    dur_us: d,
                })
                .collect(),
        }
    }

    #[test]
    fn sums_cpu_stages_and_latency() {
        let ps = vec![
            profile(
                "mapper",
                1.0,
                vec![
                    ("track", 0, 1500, 1000),
                    ("publish", 0, 2500, 500),
                    ("publish", 1, 12_000, 1000),
                    ("wait", 1, 3000, 9000),
                ],
            ),
            profile(
                "player",
                0.5,
                vec![("publish", 0, 1000, 200), ("publish", 1, 11_000, 200)],
            ),
        ];
        let r = RunProfile::new(&ps, 2, 0.5);
        // Spans from 1000 us to 13000 us.
        assert!((r.wall_s - 0.012).abs() < 1e-12);
        assert!((r.cpu_s - 2.0).abs() < 1e-12);
        assert!((r.cpu_ms_per_frame - 1000.0).abs() < 1e-9);
        let m = &r.services[0];
        assert_eq!(m.service, "mapper");
        assert!((m.cpu_ms_per_frame - 500.0).abs() < 1e-9);
        assert!((m.core_share - 1.0 / 0.012).abs() < 1e-9);
        // Work stages first (slowest first), waiting last.
        let names: Vec<&str> = m.stages.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["publish", "track", "wait"]);
        assert!((m.stages[0].ms_per_frame - 0.75).abs() < 1e-9);
        // Frame 0: 1000 -> 3000 us; frame 1: 11000 -> 13000 us.
        let l = r.latency.clone().unwrap();
        assert_eq!(l.count, 2);
        assert!((l.p50_ms - 2.0).abs() < 1e-9 && (l.max_ms - 2.0).abs() < 1e-9);
        assert!(r.to_text().contains("mapper"));
    }
}
