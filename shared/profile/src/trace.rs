//! The Chrome trace JSON of a run (the "Trace Event Format"), which Perfetto
//! (ui.perfetto.dev) and `chrome://tracing` open: one track per process, a complete event
//! ("ph": "X") per span with the frame id in its arguments.

use crate::profiler::Profile;
use serde_json::{Value, json};

/// The trace of a run's profiles; timestamps in microseconds since the first profile began.
pub fn chrome_trace(profiles: &[Profile]) -> Value {
    let origin = profiles
        .iter()
        .flat_map(|p| p.spans.iter().map(|s| s.start_us).chain([p.start_us]))
        .min()
        .unwrap_or(0);
    let mut events = Vec::new();
    for (i, p) in profiles.iter().enumerate() {
        let pid = p.pid;
        events.push(json!({
            "name": "process_name", "ph": "M", "pid": pid, "tid": pid,
            "args": { "name": format!("{} (pid {})", p.service, p.pid) }
        }));
        events.push(json!({
            "name": "process_sort_index", "ph": "M", "pid": pid, "tid": pid,
            "args": { "sort_index": i }
        }));
        for s in &p.spans {
            let mut args = serde_json::Map::new();
            if s.frame != u64::MAX {
                args.insert("frame".into(), json!(s.frame));
            }
            events.push(json!({
                "name": s.name,
                "cat": if s.name == crate::profiler::WAIT { "wait" } else { "work" },
                "ph": "X",
                "ts": s.start_us.saturating_sub(origin),
                "dur": s.dur_us,
                "pid": pid,
                "tid": pid,
                "args": args,
            }));
        }
    }
    json!({ "traceEvents": events, "displayTimeUnit": "ms" })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SpanRecord;

    #[test]
    fn spans_become_complete_events_relative_to_the_first() {
        let p = Profile {
            service: "frontend".into(),
            pid: 9,
            incarnation: 0,
            cpu_user_s: 0.0,
            cpu_system_s: 0.0,
            wall_s: 0.0,
            start_us: 1_000_000,
            frames: 1,
            spans: vec![SpanRecord {
                name: "orb".into(),
                frame: 3,
                start_us: 1_000_250,
                dur_us: 40,
            }],
        };
        let t = chrome_trace(&[p]);
        let ev = t["traceEvents"].as_array().unwrap();
        let x: Vec<&Value> = ev.iter().filter(|e| e["ph"] == "X").collect();
        assert_eq!(x.len(), 1);
        assert_eq!(x[0]["ts"], 250);
        assert_eq!(x[0]["dur"], 40);
        assert_eq!(x[0]["args"]["frame"], 3);
        assert_eq!(x[0]["name"], "orb");
        assert!(
            ev.iter()
                .any(|e| e["ph"] == "M" && e["args"]["name"] == "frontend (pid 9)")
        );
    }
}
