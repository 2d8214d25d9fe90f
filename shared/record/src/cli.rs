//! `nfslam inspect RUN.mcap [--json]`: summarise a recording; `nfslam recover IN OUT`: a
//! finished copy of a recording the recorder did not finish.

use crate::{InspectSummary, Recording};
use std::fmt::Write as _;
use std::path::PathBuf;

/// Arguments of `nfslam inspect`.
#[derive(Debug, clap::Args)]
pub struct InspectArgs {
    /// The recording (MCAP file written by the recorder; its later segments `run.1.mcap`, ...
    /// are read with it).
    pub recording: PathBuf,
    /// Print the summary as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `nfslam inspect`: prints the summary; fails when the file is unreadable (truncated,
/// corrupt, unknown schema version). Gaps are part of the summary (and warned about on
/// stderr); they do not make the command fail.
pub fn inspect(args: InspectArgs) -> anyhow::Result<()> {
    let rec = Recording::open(&args.recording)?;
    for w in rec.warnings() {
        eprintln!("warning: {w}");
    }
    let summary = rec.summary()?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", render(&summary));
    }
    if !summary.gaps.is_empty() {
        eprintln!(
            "warning: {}: {} sequence gap(s) in the recording",
            args.recording.display(),
            summary.gaps.len()
        );
    }
    Ok(())
}

/// Arguments of `nfslam recover`.
#[derive(Debug, clap::Args)]
pub struct RecoverArgs {
    /// The recording to recover (one file, e.g. cut by a crash or a full disk).
    pub input: PathBuf,
    /// The finished copy to write.
    pub output: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `nfslam recover`: writes a finished copy of every complete chunk of the input.
pub fn recover(args: RecoverArgs) -> anyhow::Result<()> {
    let r = crate::recover::recover(&args.input, &args.output)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        if let Some(w) = &r.warning {
            eprintln!("warning: {w}");
        }
        println!(
            "{} -> {}: {} messages ({} bytes read{})",
            r.input.display(),
            r.output.display(),
            r.messages,
            r.bytes_read,
            if r.input_finished {
                ", the input was finished".to_string()
            } else {
                format!(
                    ", {} bytes after the last complete chunk dropped",
                    r.bytes_dropped
                )
            }
        );
    }
    Ok(())
}

fn stamp(ns: Option<u64>) -> String {
    ns.map_or("-".into(), |ns| format!("{:.3}", ns as f64 * 1e-9))
}

fn span(a: Option<u64>, b: Option<u64>) -> String {
    match (a, b) {
        (Some(a), Some(b)) => format!("{a}..={b}"),
        _ => "-".into(),
    }
}

/// The human-readable table of a summary.
pub fn render(s: &InspectSummary) -> String {
    let mut o = String::new();
    let mb = |b: u64| b as f64 / (1 << 20) as f64;
    let _ = writeln!(o, "file      {} ({:.1} MiB)", s.file, mb(s.file_bytes));
    if s.segments.len() > 1 || s.segments.iter().any(|g| !g.finished) {
        for g in &s.segments {
            let _ = writeln!(
                o,
                "segment   {} ({:.1} MiB, {} messages{})",
                g.file,
                mb(g.bytes),
                g.messages,
                if g.finished { "" } else { ", not finished" }
            );
        }
    }
    if let Some(run) = &s.run {
        let _ = writeln!(o, "source    {}", run.source);
        let first_line = run.config.lines().next().unwrap_or("");
        let _ = writeln!(o, "config    {first_line}");
    }
    let _ = writeln!(
        o,
        "messages  {} ({} nfslam), {} chunks [{}], {:.1} MiB -> {:.1} MiB",
        s.messages,
        s.nfslam_messages,
        s.chunks,
        s.compression.join(","),
        mb(s.chunk_bytes_uncompressed),
        mb(s.chunk_bytes_compressed)
    );
    let _ = writeln!(
        o,
        "time      {} s .. {} s ({:.3} s), frames {}",
        stamp(s.first_stamp_ns),
        stamp(s.last_stamp_ns),
        s.duration_s,
        span(s.first_frame_id, s.last_frame_id)
    );
    let _ = writeln!(
        o,
        "\n{:<16} {:<28} {:>3} {:>8} {:>10} {:>14} producers",
        "topic", "schema", "v", "count", "MiB", "frames"
    );
    for t in &s.topics {
        let _ = writeln!(
            o,
            "{:<16} {:<28} {:>3} {:>8} {:>10.2} {:>14} {}",
            t.topic,
            t.schema,
            t.version,
            t.messages,
            mb(t.bytes),
            span(t.first_frame_id, t.last_frame_id),
            t.producers.join(",")
        );
    }
    if !s.foxglove.is_empty() {
        let _ = writeln!(
            o,
            "\n{:<28} {:<28} {:>8} {:>10}",
            "foxglove channel", "schema", "count", "MiB"
        );
        for c in &s.foxglove {
            let _ = writeln!(
                o,
                "{:<28} {:<28} {:>8} {:>10.2}",
                c.channel,
                c.schema,
                c.messages,
                mb(c.bytes)
            );
        }
    }
    if s.objects.shape_jobs > 0 || !s.objects.objects.is_empty() {
        let _ = write!(o, "\n{}", s.objects.to_text());
    }
    if s.gaps.is_empty() {
        let _ = writeln!(o, "\ngaps      none");
    } else {
        let _ = writeln!(o, "\ngaps      {}", s.gaps.len());
        for g in &s.gaps {
            let _ = writeln!(o, "  {g}");
        }
    }
    if !s.restarts.is_empty() {
        let _ = writeln!(o, "restarts  {}", s.restarts.len());
        for r in &s.restarts {
            let _ = writeln!(o, "  {r}");
        }
    }
    o
}
