//! Reading a recording back: checked open, messages in recording order, inspect summary.
//!
//! A recording is one MCAP file, or several *segments* when the recorder was restarted during
//! the run (`run.mcap`, `run.1.mcap`, `run.2.mcap`, ...: [`segment_path`]). Opening the first
//! opens the run: its later segments are found next to it and read after it, as one sequence
//! of messages. A segment the recorder did not finish is read up to its last complete chunk,
//! with a warning ([`Recording::warnings`]).

use crate::error::RecordError;
use crate::gaps::{Gap, GapTracker};
use crate::segment::Segment;
use crate::{FLATBUFFER, META_SCHEMA_VERSION, META_TOPIC_ID, RUN_METADATA, RunInfo};
use nfslam_msgs::{HeaderView, TopicInfo, topic_by_name};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One NF-SLAM message of a recording.
#[derive(Clone, Debug)]
pub struct RecordedMessage {
    /// Its topic (from this build's registry; versions were checked on open).
    pub topic: &'static TopicInfo,
    /// Its verified header.
    pub header: HeaderView,
    /// The payload exactly as it was published.
    pub bytes: Vec<u8>,
}

/// Path of segment `k` of the recording whose first segment is `first` (`run.mcap` ->
/// `run.1.mcap`, `run.2.mcap`, ...); `k = 0` is `first` itself.
pub fn segment_path(first: &Path, k: u32) -> PathBuf {
    if k == 0 {
        return first.to_path_buf();
    }
    let stem = first
        .file_stem()
        .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
    first.with_file_name(format!("{stem}.{k}.mcap"))
}

/// The segments of the run starting at `path`: `path` and every later segment next to it.
/// `path` may itself be a later segment (`run.2.mcap`): the run is then read from it on.
pub fn run_segments(path: &Path) -> Vec<PathBuf> {
    let name = path
        .file_name()
        .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
    // `run.2.mcap` is segment 2 of `run.mcap`.
    let (first, from) = match name.strip_suffix(".mcap").and_then(|s| s.rsplit_once('.')) {
        Some((stem, k)) if !stem.is_empty() && k.parse::<u32>().is_ok_and(|k| k > 0) => (
            path.with_file_name(format!("{stem}.mcap")),
            k.parse::<u32>().expect("checked"),
        ),
        _ => (path.to_path_buf(), 0),
    };
    let mut out = vec![path.to_path_buf()];
    let mut k = from + 1;
    loop {
        let next = segment_path(&first, k);
        if !next.is_file() {
            break;
        }
        out.push(next);
        k += 1;
    }
    out
}

/// One file of a recording, as opened.
pub(crate) struct OpenSegment {
    pub(crate) segment: Segment,
    run: Option<RunInfo>,
    /// NF-SLAM channels by MCAP channel id.
    nfslam: BTreeMap<u16, &'static TopicInfo>,
    /// When StereoFrame pixels are stored as PNG ([`crate::images`]): the stereo_frame
    /// channel and the left and right image channels.
    pub(crate) pixels: Option<(u16, [Option<u16>; 2])>,
}

/// A StereoFrame whose pixels are still to be put back from the PNGs that follow it.
struct PendingFrame {
    index: u64,
    /// The segment it is in.
    segment: usize,
    info: &'static TopicInfo,
    bytes: Vec<u8>,
    /// Sides still missing (left, right).
    missing: [bool; 2],
}

/// An opened, checked recording (one or several segments). Only the summaries are held in
/// memory; messages are streamed from the files and decompressed chunk by chunk as they are
/// visited, so a recording of a long test drive costs one chunk of memory, not its size.
pub struct Recording {
    path: PathBuf,
    segments: Vec<OpenSegment>,
}

impl std::fmt::Debug for Recording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recording")
            .field("path", &self.path)
            .field("segments", &self.segments.len())
            .finish()
    }
}

/// One segment in an inspect summary.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SegmentSummary {
    /// The file.
    pub file: String,
    /// Its size in bytes.
    pub bytes: u64,
    /// Whether the recorder finished it (else it was read up to its last complete chunk).
    pub finished: bool,
    /// Messages it holds (NF-SLAM and Foxglove).
    pub messages: u64,
}

/// One NF-SLAM topic of a recording.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TopicSummary {
    /// Topic name.
    pub topic: String,
    /// MCAP channel topic.
    pub channel: String,
    /// Schema name.
    pub schema: String,
    /// Schema version recorded.
    pub version: u32,
    /// Messages.
    pub messages: u64,
    /// Payload bytes.
    pub bytes: u64,
    /// Producers seen (sorted).
    pub producers: Vec<String>,
    /// Earliest capture stamp (ns).
    pub first_stamp_ns: Option<u64>,
    /// Latest capture stamp (ns).
    pub last_stamp_ns: Option<u64>,
    /// Smallest frame id.
    pub first_frame_id: Option<u64>,
    /// Largest frame id.
    pub last_frame_id: Option<u64>,
}

/// One non-NF-SLAM (Foxglove) channel of a recording.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ChannelSummary {
    /// MCAP channel topic.
    pub channel: String,
    /// Schema name.
    pub schema: String,
    /// Message encoding.
    pub encoding: String,
    /// Messages.
    pub messages: u64,
    /// Bytes.
    pub bytes: u64,
}

/// What `nfslam inspect` prints.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct InspectSummary {
    /// The file.
    pub file: String,
    /// File size in bytes.
    pub file_bytes: u64,
    /// Run metadata, if recorded.
    pub run: Option<RunInfo>,
    /// All messages (NF-SLAM and Foxglove), as counted in the data section (and checked
    /// against the statistics record).
    pub messages: u64,
    /// NF-SLAM messages.
    pub nfslam_messages: u64,
    /// Chunks.
    pub chunks: u32,
    /// Chunk compressions used (sorted, `""` = none).
    pub compression: Vec<String>,
    /// Compressed bytes of all chunks.
    pub chunk_bytes_compressed: u64,
    /// Uncompressed bytes of all chunks.
    pub chunk_bytes_uncompressed: u64,
    /// Earliest NF-SLAM capture stamp (ns).
    pub first_stamp_ns: Option<u64>,
    /// Latest NF-SLAM capture stamp (ns).
    pub last_stamp_ns: Option<u64>,
    /// `last - first` in seconds.
    pub duration_s: f64,
    /// Smallest frame id of any NF-SLAM message.
    pub first_frame_id: Option<u64>,
    /// Largest frame id of any NF-SLAM message.
    pub last_frame_id: Option<u64>,
    /// NF-SLAM topics in registry order (every channel, also empty ones).
    pub topics: Vec<TopicSummary>,
    /// Foxglove channels.
    pub foxglove: Vec<ChannelSummary>,
    /// Sequence gaps per (topic, producer), recomputed from the recorded headers.
    pub gaps: Vec<Gap>,
    /// Producers that were restarted during the run (a new incarnation, not a loss).
    pub restarts: Vec<crate::gaps::Restart>,
    /// The files of the recording, in order (several when the recorder was restarted).
    pub segments: Vec<SegmentSummary>,
    /// What could be read only in part (unfinished segments).
    pub warnings: Vec<String>,
    /// Shape jobs, shape results and objects of the run.
    pub objects: crate::objects_summary::ObjectsSummary,
}

fn min_opt(a: Option<u64>, b: u64) -> Option<u64> {
    Some(a.map_or(b, |a| a.min(b)))
}
fn max_opt(a: Option<u64>, b: u64) -> Option<u64> {
    Some(a.map_or(b, |a| a.max(b)))
}

/// Checks the channels of one segment against this build's registry and reads its run
/// metadata.
pub(crate) fn check_segment(segment: Segment) -> Result<OpenSegment, RecordError> {
    let p = || segment.path.clone();
    let summary = &segment.summary;
    let mut run = None;
    for idx in &summary.metadata_indexes {
        if idx.name != RUN_METADATA {
            continue;
        }
        let m = read_metadata(&segment, idx).map_err(|detail| RecordError::Corrupt {
            path: p(),
            detail: format!("metadata record {RUN_METADATA}: {detail}"),
        })?;
        let get = |k: &str| m.metadata.get(k).cloned().unwrap_or_default();
        run = Some(RunInfo {
            source: get("source"),
            config: get("config"),
        });
    }
    let mut nfslam = BTreeMap::new();
    let mut channels: Vec<_> = summary.channels.values().collect();
    channels.sort_by_key(|c| c.id);
    for c in channels {
        let is_nfslam = c.message_encoding == FLATBUFFER
            || c.metadata.contains_key(META_TOPIC_ID)
            || c.metadata.contains_key(META_SCHEMA_VERSION);
        if !is_nfslam {
            continue;
        }
        let bad = |detail: String| RecordError::BadChannel {
            path: p(),
            channel: c.topic.clone(),
            detail,
        };
        let name = c.topic.strip_prefix('/').unwrap_or(&c.topic);
        let info =
            topic_by_name(name).ok_or_else(|| bad("not an NF-SLAM topic of this build".into()))?;
        let schema = c
            .schema
            .as_ref()
            .ok_or_else(|| bad("flatbuffer channel without a schema".into()))?;
        if schema.name != info.schema_name || schema.encoding != FLATBUFFER {
            return Err(bad(format!(
                "schema is {} ({}), expected {} ({FLATBUFFER})",
                schema.name, schema.encoding, info.schema_name
            )));
        }
        let recorded = c
            .metadata
            .get(META_SCHEMA_VERSION)
            .ok_or_else(|| bad(format!("channel metadata lacks {META_SCHEMA_VERSION}")))?;
        // A channel without messages holds nothing to misread: its version only matters
        // when it carries data (a recording made before a topic's schema changed, in which
        // the topic never published, stays readable).
        let messages = summary.stats.as_ref().map_or(1, |s| {
            s.channel_message_counts.get(&c.id).copied().unwrap_or(0)
        });
        if messages > 0 && recorded.parse::<u32>().ok() != Some(info.version) {
            return Err(RecordError::SchemaVersion {
                path: p(),
                topic: info.name.into(),
                schema: info.schema_name.into(),
                recorded: recorded.clone(),
                ours: info.version,
            });
        }
        nfslam.insert(c.id, info);
    }
    let pixels = summary
        .channels
        .values()
        .find(|c| {
            c.topic == "/stereo_frame"
                && c.metadata
                    .get(crate::images::PIXELS_META)
                    .map(String::as_str)
                    == Some(crate::images::PIXELS_PNG)
        })
        .map(|c| {
            let id_of = |topic: &str| {
                summary
                    .channels
                    .values()
                    .find(|x| x.topic == topic)
                    .map(|x| x.id)
            };
            (
                c.id,
                [
                    id_of(crate::foxglove_channels::LEFT_IMAGE),
                    id_of(crate::foxglove_channels::RIGHT_IMAGE),
                ],
            )
        });
    Ok(OpenSegment {
        segment,
        run,
        nfslam,
        pixels,
    })
}

/// One metadata record, read at the offset its index gives.
fn read_metadata(
    segment: &Segment,
    idx: &mcap::records::MetadataIndex,
) -> Result<mcap::records::Metadata, String> {
    const PREFIX: u64 = 9; // opcode + u64 length
    if idx.length < PREFIX
        || idx.length > crate::segment::MAX_CHUNK_BYTES
        || idx.offset.saturating_add(idx.length) > segment.len
    {
        return Err(format!(
            "index points outside the file (offset {}, length {}, file {} bytes)",
            idx.offset, idx.length, segment.len
        ));
    }
    let mut file = std::fs::File::open(&segment.path).map_err(|e| e.to_string())?;
    let mut buf = vec![0u8; idx.length as usize];
    use std::io::{Read, Seek, SeekFrom};
    file.seek(SeekFrom::Start(idx.offset))
        .and_then(|_| file.read_exact(&mut buf))
        .map_err(|e| e.to_string())?;
    match crate::bounds::parse_record(buf[0], &buf[PREFIX as usize..])? {
        mcap::records::Record::Metadata(m) => Ok(m),
        other => Err(format!(
            "not a metadata record (opcode {:#x})",
            other.opcode()
        )),
    }
}

impl Recording {
    /// Opens the run whose (first) segment is `path`, with its later segments
    /// ([`run_segments`]): MCAP magic, summary (or, for a file the recorder did not finish, a
    /// scan up to its last complete chunk, with a warning), run metadata, and every NF-SLAM
    /// channel against this build's registry (schema name and version).
    pub fn open(path: &Path) -> Result<Recording, RecordError> {
        Self::open_files(&run_segments(path))
    }

    /// Opens exactly one file (no later segments).
    pub fn open_file(path: &Path) -> Result<Recording, RecordError> {
        Self::open_files(&[path.to_path_buf()])
    }

    /// Opens these files as the segments of one recording, in this order.
    pub fn open_files(paths: &[PathBuf]) -> Result<Recording, RecordError> {
        let Some(first) = paths.first() else {
            return Err(RecordError::Io {
                path: PathBuf::new(),
                op: "open recording",
                source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "no file given"),
            });
        };
        let mut segments = Vec::with_capacity(paths.len());
        for p in paths {
            segments.push(check_segment(Segment::open(p)?)?);
        }
        Ok(Recording {
            path: first.clone(),
            segments,
        })
    }

    /// The (first) file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The files of the recording, in order.
    pub fn files(&self) -> Vec<&Path> {
        self.segments
            .iter()
            .map(|s| s.segment.path.as_path())
            .collect()
    }

    /// Whether every segment was finished by the recorder.
    pub fn finished(&self) -> bool {
        self.segments.iter().all(|s| s.segment.finished)
    }

    /// What could be read only in part: one line per segment the recorder did not finish.
    pub fn warnings(&self) -> Vec<String> {
        self.segments
            .iter()
            .filter_map(|s| s.segment.warning.clone())
            .collect()
    }

    /// The run metadata, if the file has it (from the first segment that has it).
    pub fn run_info(&self) -> Option<RunInfo> {
        self.segments.iter().find_map(|s| s.run.clone())
    }

    /// The mcap crate's summary of the first segment (statistics, channels, chunk indexes; for
    /// an unfinished file rebuilt from its data section).
    pub fn mcap_summary(&self) -> &mcap::Summary {
        &self.segments[0].segment.summary
    }

    /// Visits every message of every segment in file order: `f(index, nfslam topic or None,
    /// (segment, channel id), payload)`. Chunk CRCs are checked before any record of a chunk is
    /// parsed and record lengths are bounded, so a corrupt file is an error, never a huge
    /// allocation.
    fn for_each(
        &self,
        mut f: impl FnMut(
            u64,
            Option<&'static TopicInfo>,
            (usize, u16),
            &[u8],
        ) -> Result<(), RecordError>,
    ) -> Result<u64, RecordError> {
        use mcap::records::{Record, op};
        let mut n = 0u64;
        for (k, seg) in self.segments.iter().enumerate() {
            let path = &seg.segment.path;
            seg.segment.for_each_record(|opcode, data| {
                if opcode != op::MESSAGE {
                    return Ok(());
                }
                match crate::bounds::parse_record(opcode, data).map_err(|e| {
                    RecordError::Corrupt {
                        path: path.clone(),
                        detail: format!("after {n} messages: {e}"),
                    }
                })? {
                    Record::Message { header, data } => {
                        let id = header.channel_id;
                        f(n, seg.nfslam.get(&id).copied(), (k, id), &data)?;
                        n += 1;
                        Ok(())
                    }
                    _ => unreachable!("opcode checked"),
                }
            })?;
        }
        Ok(n)
    }

    fn header(
        &self,
        index: u64,
        info: &TopicInfo,
        bytes: &[u8],
    ) -> Result<HeaderView, RecordError> {
        (info.header_of)(bytes).map_err(|e| RecordError::InvalidMessage {
            path: self.path.clone(),
            topic: info.name.into(),
            schema: info.schema_name.into(),
            what: format!("message {index} of the file"),
            detail: e.to_string(),
        })
    }

    /// Streams every NF-SLAM message, verified, in file (= recording) order to `f` without
    /// collecting them (for long recordings); `f` may stop early by returning an error.
    /// StereoFrames whose pixels are stored as PNG come with their pixels put back
    /// ([`crate::images`]).
    pub fn for_each_message(
        &self,
        mut f: impl FnMut(RecordedMessage) -> Result<(), RecordError>,
    ) -> Result<(), RecordError> {
        let mut pending: Option<PendingFrame> = None;
        let missing_png = |p: &PendingFrame| RecordError::Corrupt {
            path: self.path.clone(),
            detail: format!(
                "message {} of the file ({}): its pixels are stored as PNG on the Foxglove image channels, but the {} image does not follow it",
                p.index,
                p.info.name,
                if p.missing[0] { "left" } else { "right" }
            ),
        };
        // A frame whose images are missing at the end of its segment: corrupt in a finished
        // file; in an unfinished one (cut by a crash, or still being written) the images were
        // in the part that is not readable, so the frame is part of that lost tail, like the
        // messages after it (the recorder keeps a frame and its images in one chunk, so only
        // files of older builds can end this way).
        let dangling = |p: PendingFrame| {
            if self.segments[p.segment].segment.finished {
                Err(missing_png(&p))
            } else {
                Ok(())
            }
        };
        self.for_each(|i, info, (k, channel), data| {
            let pixels = self.segments[k].pixels;
            if let (Some(p), Some((_, sides))) = (pending.as_mut(), pixels)
                && let Some(side) = crate::images::side_filled(sides, channel, p.missing)
            {
                let png_bytes = crate::images::compressed_image_data(data).map_err(|detail| {
                    RecordError::Corrupt {
                        path: self.path.clone(),
                        detail: format!("message {i} of the file: {detail}"),
                    }
                })?;
                crate::images::restore_side(&mut p.bytes, side, &png_bytes).map_err(|detail| {
                    RecordError::Corrupt {
                        path: self.path.clone(),
                        detail: format!(
                            "message {} of the file ({}): pixels from message {i}: {detail}",
                            p.index, p.info.name
                        ),
                    }
                })?;
                p.missing[side] = false;
                if p.missing == [false, false] {
                    let p = pending.take().expect("pending");
                    let header = self.header(p.index, p.info, &p.bytes)?;
                    f(RecordedMessage {
                        topic: p.info,
                        header,
                        bytes: p.bytes,
                    })?;
                }
                return Ok(());
            }
            if pending.as_ref().is_some_and(|p| p.segment != k) {
                dangling(pending.take().expect("pending"))?;
            }
            let Some(info) = info else { return Ok(()) };
            if let Some(p) = &pending {
                return Err(missing_png(p));
            }
            if pixels.is_some_and(|(c, _)| c == channel) {
                let ranges =
                    crate::images::pixel_ranges(data).map_err(|detail| RecordError::Corrupt {
                        path: self.path.clone(),
                        detail: format!("message {i} of the file (stereo_frame): {detail}"),
                    })?;
                let missing = [ranges[0].is_some(), ranges[1].is_some()];
                if missing != [false, false] {
                    pending = Some(PendingFrame {
                        index: i,
                        segment: k,
                        info,
                        bytes: data.to_vec(),
                        missing,
                    });
                    return Ok(());
                }
            }
            f(RecordedMessage {
                topic: info,
                header: self.header(i, info, data)?,
                bytes: data.to_vec(),
            })
        })?;
        match pending {
            Some(p) => dangling(p),
            None => Ok(()),
        }
    }

    /// Every NF-SLAM message, verified, in file (= recording) order (StereoFrame pixels put
    /// back, as [`Recording::for_each_message`]).
    pub fn messages(&self) -> Result<Vec<RecordedMessage>, RecordError> {
        let mut out = Vec::new();
        self.for_each_message(|m| {
            out.push(m);
            Ok(())
        })?;
        Ok(out)
    }

    /// Topics, schemas and versions, counts, bytes, gaps, stamp and frame-id spans, Foxglove
    /// channels, segments; checks each segment's statistics record against its data section.
    pub fn summary(&self) -> Result<InspectSummary, RecordError> {
        // Topics by NF-SLAM topic name (registry order), Foxglove channels by channel topic.
        let mut topics: BTreeMap<u8, TopicSummary> = BTreeMap::new();
        let mut others: BTreeMap<String, ChannelSummary> = BTreeMap::new();
        for seg in &self.segments {
            let mut channels: Vec<_> = seg.segment.summary.channels.values().collect();
            channels.sort_by_key(|c| c.id);
            for c in channels {
                if let Some(info) = seg.nfslam.get(&c.id) {
                    topics.entry(info.id.0).or_insert_with(|| TopicSummary {
                        topic: info.name.into(),
                        channel: c.topic.clone(),
                        schema: info.schema_name.into(),
                        version: info.version,
                        messages: 0,
                        bytes: 0,
                        producers: Vec::new(),
                        first_stamp_ns: None,
                        last_stamp_ns: None,
                        first_frame_id: None,
                        last_frame_id: None,
                    });
                } else {
                    others
                        .entry(c.topic.clone())
                        .or_insert_with(|| ChannelSummary {
                            channel: c.topic.clone(),
                            schema: c
                                .schema
                                .as_ref()
                                .map(|s| s.name.clone())
                                .unwrap_or_default(),
                            encoding: c.message_encoding.clone(),
                            messages: 0,
                            bytes: 0,
                        });
                }
            }
        }
        let mut gaps = GapTracker::new();
        let mut objects = crate::objects_summary::ObjectsTally::new();
        let mut counts: Vec<BTreeMap<u16, u64>> = vec![BTreeMap::new(); self.segments.len()];
        let total = self.for_each(|i, info, (k, id), data| {
            *counts[k].entry(id).or_insert(0) += 1;
            if let Some(info) = info {
                let h = self.header(i, info, data)?;
                gaps.observe(info.name, &h.producer, h.seq);
                objects.observe(info.id, data);
                let t = topics.get_mut(&info.id.0).expect("nfslam channel listed");
                t.messages += 1;
                t.bytes += data.len() as u64;
                if !t.producers.contains(&h.producer) {
                    t.producers.push(h.producer.clone());
                }
                t.first_stamp_ns = min_opt(t.first_stamp_ns, h.stamp_ns);
                t.last_stamp_ns = max_opt(t.last_stamp_ns, h.stamp_ns);
                t.first_frame_id = min_opt(t.first_frame_id, h.frame_id);
                t.last_frame_id = max_opt(t.last_frame_id, h.frame_id);
            } else if let Some(topic) = self.segments[k]
                .segment
                .summary
                .channels
                .get(&id)
                .map(|c| c.topic.clone())
                && let Some(c) = others.get_mut(&topic)
            {
                c.messages += 1;
                c.bytes += data.len() as u64;
            }
            Ok(())
        })?;
        let mut segments = Vec::new();
        for (seg, counts) in self.segments.iter().zip(&counts) {
            let s = &seg.segment;
            let held: u64 = counts.values().sum();
            if s.finished
                && let Some(stats) = &s.summary.stats
                && (stats.message_count != held || stats.channel_message_counts != *counts)
            {
                return Err(RecordError::Corrupt {
                    path: s.path.clone(),
                    detail: format!(
                        "the statistics record counts {} messages ({:?} per channel), the data \
                         section holds {held} ({counts:?})",
                        stats.message_count, stats.channel_message_counts
                    ),
                });
            }
            segments.push(SegmentSummary {
                file: s.path.display().to_string(),
                bytes: s.len,
                finished: s.finished,
                messages: held,
            });
        }
        let topics: Vec<TopicSummary> = topics
            .into_values()
            .map(|mut t| {
                t.producers.sort();
                t
            })
            .collect();
        let fold = |f: fn(&TopicSummary) -> Option<u64>, min: bool| {
            topics
                .iter()
                .filter_map(f)
                .reduce(|a, b| if min { a.min(b) } else { a.max(b) })
        };
        let first_stamp_ns = fold(|t| t.first_stamp_ns, true);
        let last_stamp_ns = fold(|t| t.last_stamp_ns, false);
        let chunk_indexes = || {
            self.segments
                .iter()
                .flat_map(|s| s.segment.summary.chunk_indexes.iter())
        };
        let mut compression: Vec<String> = chunk_indexes().map(|c| c.compression.clone()).collect();
        compression.sort();
        compression.dedup();
        Ok(InspectSummary {
            file: self.path.display().to_string(),
            file_bytes: self.segments.iter().map(|s| s.segment.len).sum(),
            run: self.run_info(),
            messages: total,
            nfslam_messages: topics.iter().map(|t| t.messages).sum(),
            chunks: chunk_indexes().count() as u32,
            compression,
            chunk_bytes_compressed: chunk_indexes().map(|c| c.compressed_size).sum(),
            chunk_bytes_uncompressed: chunk_indexes().map(|c| c.uncompressed_size).sum(),
            first_stamp_ns,
            last_stamp_ns,
            duration_s: match (first_stamp_ns, last_stamp_ns) {
                (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
                _ => 0.0,
            },
            first_frame_id: fold(|t| t.first_frame_id, true),
            last_frame_id: fold(|t| t.last_frame_id, false),
            topics,
            foxglove: others.into_values().collect(),
            gaps: gaps.gaps().to_vec(),
            restarts: gaps.restarts().to_vec(),
            segments,
            warnings: self.warnings(),
            objects: objects.finish(),
        })
    }
}
