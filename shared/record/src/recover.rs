//! `nfslam recover IN OUT`: a finished copy of a recording the recorder did not finish.
//!
//! Reads every complete chunk of `IN` (a file cut by a crash, a power loss or a full disk) and
//! writes its schemas, channels (same ids), run metadata and messages (same bytes, sequence
//! numbers and times) into `OUT` with a full summary, so that any MCAP tool opens it fast. A
//! stereo frame at the cut whose PNG images are not in the readable part (files of builds that
//! could close a chunk between them) is left out, with a warning, like the rest of the lost tail. An
//! input whose channels or run metadata the reader refuses is refused with the reader's error.

use crate::error::RecordError;
use crate::segment::Segment;
use mcap::records::{MessageHeader, Record, op};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// What `recover` did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RecoverReport {
    /// The input.
    pub input: PathBuf,
    /// The finished copy.
    pub output: PathBuf,
    /// Whether the input was already finished.
    pub input_finished: bool,
    /// Bytes of the input that were read (complete records).
    pub bytes_read: u64,
    /// Bytes of the input past the last complete chunk (lost).
    pub bytes_dropped: u64,
    /// Messages written (NF-SLAM and Foxglove).
    pub messages: u64,
    /// Why the input was read in part.
    pub warning: Option<String>,
}

/// Writes a finished copy of `input` to `output` (which must differ from it).
pub fn recover(input: &Path, output: &Path) -> Result<RecoverReport, RecordError> {
    let same = std::fs::canonicalize(input)
        .ok()
        .is_some_and(|a| std::fs::canonicalize(output).ok().is_some_and(|b| a == b));
    if same {
        return Err(RecordError::Io {
            path: output.to_path_buf(),
            op: "recover into",
            source: std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "the output is the input; give another file",
            ),
        });
    }
    // The reader's own checks first (channels against this build's topics, run metadata):
    // an input the reader refuses is refused here with the same error, instead of becoming a
    // finished file that nothing reads (a cargo-fuzz finding: a channel whose schema name
    // was garbled was copied as it was).
    let checked = crate::reader::check_segment(Segment::open(input)?)?;
    let pixels = checked.pixels;
    let seg = checked.segment;
    let file = std::fs::File::create(output).map_err(|source| RecordError::Io {
        path: output.to_path_buf(),
        op: "create recording",
        source,
    })?;
    let mcap_err = |what: &str, e| RecordError::mcap(output, what.to_string(), e);
    let mut w = mcap::WriteOptions::new()
        .profile("nfslam")
        .library("nfslam-record")
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(1)
        .compression_threads(0)
        .chunk_size(Some(4 << 20))
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(|e| mcap_err("start MCAP file", e))?;
    let mut schemas: Vec<_> = seg.summary.schemas.values().collect();
    schemas.sort_by_key(|s| s.id);
    for s in schemas {
        w.add_schema_with_id(s.id, &s.name, &s.encoding, &s.data)
            .map_err(|e| mcap_err("add schema", e))?;
    }
    let mut channels: Vec<_> = seg.summary.channels.values().collect();
    channels.sort_by_key(|c| c.id);
    for c in channels {
        let schema_id = c.schema.as_ref().map_or(0, |s| s.id);
        w.add_channel_with_id(c.id, schema_id, &c.topic, &c.message_encoding, &c.metadata)
            .map_err(|e| mcap_err("add channel", e))?;
    }
    let mut messages = 0u64;
    // A StereoFrame stored without its pixels is held with the PNG images that follow it and
    // written once both came: an unfinished file of an older build can end between them, and a
    // finished copy with the frame but not its images would be refused as corrupt.
    let mut held: Option<HeldFrame> = None;
    let write = |w: &mut mcap::Writer<_>, header: &MessageHeader, data: &[u8]| {
        w.write_to_known_channel(header, data)
            .map_err(|e| mcap_err("write message", e))
    };
    seg.for_each_record(|opcode, data| {
        if opcode != op::MESSAGE && opcode != op::METADATA {
            return Ok(());
        }
        match crate::bounds::parse_record(opcode, data).map_err(|e| RecordError::Corrupt {
            path: input.to_path_buf(),
            detail: format!("after {messages} messages: {e}"),
        })? {
            Record::Message { header, data } => {
                let h = MessageHeader { ..header };
                if let (Some(f), Some((_, sides))) = (held.as_mut(), pixels)
                    && let Some(side) = crate::images::side_filled(sides, h.channel_id, f.missing)
                {
                    f.missing[side] = false;
                    f.messages.push((h, data.into_owned()));
                    if f.missing == [false, false] {
                        for (h, d) in held.take().expect("held").messages {
                            write(&mut w, &h, &d)?;
                            messages += 1;
                        }
                    }
                    return Ok(());
                }
                // Anything else after a held frame: its images are not coming (the reader
                // decides whether that is corruption); written as they are.
                if let Some(f) = held.take() {
                    for (h, d) in f.messages {
                        write(&mut w, &h, &d)?;
                        messages += 1;
                    }
                }
                if pixels.is_some_and(|(c, _)| c == h.channel_id)
                    && let Ok(ranges) = crate::images::pixel_ranges(&data)
                    && (ranges[0].is_some() || ranges[1].is_some())
                {
                    held = Some(HeldFrame {
                        missing: [ranges[0].is_some(), ranges[1].is_some()],
                        messages: vec![(h, data.into_owned())],
                    });
                    return Ok(());
                }
                write(&mut w, &h, &data)?;
                messages += 1;
            }
            Record::Metadata(m) => w
                .write_metadata(&m)
                .map_err(|e| mcap_err("write metadata", e))?,
            _ => {}
        }
        Ok(())
    })?;
    // A frame whose images the input does not hold: part of its lost tail in an unfinished
    // file (dropped, and said so); kept in a finished one (whose reader reports it).
    let mut warning = seg.warning.clone();
    if let Some(f) = held.take() {
        if seg.finished {
            for (h, d) in f.messages {
                write(&mut w, &h, &d)?;
                messages += 1;
            }
        } else {
            let note =
                "its last stereo frame, whose images the readable part does not hold, was left out";
            warning = Some(match warning {
                Some(w) => format!("{w}; {note}"),
                None => note.to_string(),
            });
        }
    }
    w.finish().map_err(|e| mcap_err("finish MCAP file", e))?;
    let mut buf = w.into_inner();
    buf.flush().map_err(|source| RecordError::Io {
        path: output.to_path_buf(),
        op: "write recording",
        source,
    })?;
    let bytes_read = seg
        .records
        .last()
        .map_or(mcap::MAGIC.len() as u64, |r| r.offset + 9 + r.len);
    Ok(RecoverReport {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        input_finished: seg.finished,
        bytes_read,
        bytes_dropped: if seg.finished {
            0
        } else {
            seg.len.saturating_sub(bytes_read)
        },
        messages,
        warning,
    })
}

/// A StereoFrame without its pixels and the image messages of it seen so far.
struct HeldFrame {
    missing: [bool; 2],
    messages: Vec<(MessageHeader, Vec<u8>)>,
}
