//! Reading a recording back: checked open, messages in recording order, inspect summary.

use crate::error::RecordError;
use crate::gaps::{Gap, GapTracker};
use crate::{FLATBUFFER, META_SCHEMA_VERSION, META_TOPIC_ID, RUN_METADATA, RunInfo};
use nfslam_msgs::{HeaderView, TopicInfo, topic_by_name};
use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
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

/// An opened, checked recording. Only the summary section is held in memory; messages are
/// streamed from the file and decompressed chunk by chunk as they are visited, so a recording of
/// a long test drive costs one chunk of memory, not its size.
pub struct Recording {
    path: PathBuf,
    /// File size in bytes.
    len: u64,
    summary: mcap::Summary,
    run: Option<RunInfo>,
    /// NF-SLAM channels by MCAP channel id.
    nfslam: BTreeMap<u16, &'static TopicInfo>,
    /// When StereoFrame pixels are stored as PNG ([`crate::images`]): the stereo_frame
    /// channel and the left and right image channels.
    pixels: Option<(u16, [Option<u16>; 2])>,
}

/// A StereoFrame whose pixels are still to be put back from the PNGs that follow it.
struct PendingFrame {
    index: u64,
    info: &'static TopicInfo,
    bytes: Vec<u8>,
    /// Sides still missing (left, right).
    missing: [bool; 2],
}

impl std::fmt::Debug for Recording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recording")
            .field("path", &self.path)
            .field("bytes", &self.len)
            .finish()
    }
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
    /// Shape jobs, shape results and objects of the run.
    pub objects: crate::objects_summary::ObjectsSummary,
}

fn min_opt(a: Option<u64>, b: u64) -> Option<u64> {
    Some(a.map_or(b, |a| a.min(b)))
}
fn max_opt(a: Option<u64>, b: u64) -> Option<u64> {
    Some(a.map_or(b, |a| a.max(b)))
}

/// Reads into `buf` until it is full or the file ends; the number of bytes read.
fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// The summary section, read from the end of the file with the mcap crate's sans-io reader.
fn read_summary(file: &mut std::fs::File, len: u64) -> Result<Option<mcap::Summary>, String> {
    use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    let opts = SummaryReaderOptions::default().with_file_size(len);
    let mut reader = SummaryReader::new_with_options(opts);
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| e.to_string())? {
            SummaryReadEvent::ReadRequest(n) => {
                let got = read_up_to(file, reader.insert(n)).map_err(|e| e.to_string())?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let at = file.seek(to).map_err(|e| e.to_string())?;
                reader.notify_seeked(at);
            }
        }
    }
    Ok(reader.finish())
}

/// One metadata record, read at the offset its index gives.
fn read_metadata(
    file: &mut std::fs::File,
    len: u64,
    idx: &mcap::records::MetadataIndex,
) -> Result<mcap::records::Metadata, String> {
    const PREFIX: u64 = 9; // opcode + u64 length
    if idx.length < PREFIX || idx.offset.saturating_add(idx.length) > len {
        return Err(format!(
            "index points outside the file (offset {}, length {}, file {len} bytes)",
            idx.offset, idx.length
        ));
    }
    let mut buf = vec![0u8; idx.length as usize];
    file.seek(SeekFrom::Start(idx.offset))
        .and_then(|_| file.read_exact(&mut buf))
        .map_err(|e| e.to_string())?;
    match mcap::parse_record(buf[0], &buf[PREFIX as usize..]).map_err(|e| e.to_string())? {
        mcap::records::Record::Metadata(m) => Ok(m),
        other => Err(format!(
            "not a metadata record (opcode {:#x})",
            other.opcode()
        )),
    }
}

impl Recording {
    /// Reads and checks a recording: MCAP magic at both ends, footer, summary, run metadata,
    /// and every NF-SLAM channel against this build's registry (schema name and version).
    pub fn open(path: &Path) -> Result<Recording, RecordError> {
        let p = || path.to_path_buf();
        let io = |op: &'static str| {
            move |source| RecordError::Io {
                path: path.to_path_buf(),
                op,
                source,
            }
        };
        let mut file = std::fs::File::open(path).map_err(io("open recording"))?;
        let len64 = file.metadata().map_err(io("stat recording"))?.len();
        let len = usize::try_from(len64).unwrap_or(usize::MAX);
        let magic = mcap::MAGIC.len();
        let mut head = vec![0u8; magic.min(len)];
        file.read_exact(&mut head).map_err(io("read recording"))?;
        if !head.starts_with(mcap::MAGIC) {
            if len < magic && mcap::MAGIC.starts_with(&head) && len > 0 {
                return Err(RecordError::Truncated {
                    path: p(),
                    len,
                    detail: "the file ends inside the leading magic".into(),
                });
            }
            return Err(RecordError::NotMcap { path: p(), len });
        }
        let mut tail = vec![0u8; magic];
        file.seek(SeekFrom::End(-(magic as i64)))
            .and_then(|_| file.read_exact(&mut tail))
            .map_err(io("read recording"))?;
        if tail != mcap::MAGIC || len < 2 * magic + 29 {
            return Err(RecordError::Truncated {
                path: p(),
                len,
                detail: "no footer and end magic".into(),
            });
        }
        let summary = match read_summary(&mut file, len64) {
            Ok(Some(s)) => s,
            Ok(None) => {
                return Err(RecordError::Corrupt {
                    path: p(),
                    detail: "no summary section (not written by nfslam-record?)".into(),
                });
            }
            Err(e) => {
                return Err(RecordError::Corrupt {
                    path: p(),
                    detail: format!("cannot read the summary section: {e}"),
                });
            }
        };
        let mut run = None;
        for idx in &summary.metadata_indexes {
            if idx.name != RUN_METADATA {
                continue;
            }
            let m =
                read_metadata(&mut file, len64, idx).map_err(|detail| RecordError::Corrupt {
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
            let info = topic_by_name(name)
                .ok_or_else(|| bad("not an NF-SLAM topic of this build".into()))?;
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
        Ok(Recording {
            path: path.to_path_buf(),
            len: len64,
            summary,
            run,
            nfslam,
            pixels,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The run metadata, if the file has it.
    pub fn run_info(&self) -> Option<RunInfo> {
        self.run.clone()
    }

    /// The mcap crate's summary (statistics, channels, chunk indexes).
    pub fn mcap_summary(&self) -> &mcap::Summary {
        &self.summary
    }

    /// Visits every message of the file in file order: `f(index, nfslam topic or None,
    /// channel id, payload)`. Reads with chunk CRCs checked before any record of a chunk is
    /// parsed, data/summary CRCs checked, and record lengths bounded by the file, so a corrupt
    /// file is an error, never a huge allocation.
    fn for_each(
        &self,
        mut f: impl FnMut(u64, Option<&'static TopicInfo>, u16, &[u8]) -> Result<(), RecordError>,
    ) -> Result<u64, RecordError> {
        use mcap::records::Record;
        use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
        let max_chunk = self
            .summary
            .chunk_indexes
            .iter()
            .map(|c| c.uncompressed_size as usize)
            .max()
            .unwrap_or(0);
        let file_len = usize::try_from(self.len).unwrap_or(usize::MAX);
        let limit = file_len.max(max_chunk).saturating_add(1);
        let file = std::fs::File::open(&self.path).map_err(|source| RecordError::Io {
            path: self.path.clone(),
            op: "open recording",
            source,
        })?;
        let mut file = std::io::BufReader::with_capacity(1 << 20, file);
        let opts = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(limit);
        let mut reader = LinearReader::new_with_options(opts);
        let mut pos = 0usize;
        let mut n = 0u64;
        let corrupt = |n: u64, e: &dyn std::fmt::Display| RecordError::Corrupt {
            path: self.path.clone(),
            detail: format!("after {n} messages: {e}"),
        };
        while let Some(event) = reader.next_event() {
            match event.map_err(|e| corrupt(n, &e))? {
                LinearReadEvent::ReadRequest(want) => {
                    let k = want.min(file_len - pos);
                    let got = read_up_to(&mut file, reader.insert(k)).map_err(|source| {
                        RecordError::Io {
                            path: self.path.clone(),
                            op: "read recording",
                            source,
                        }
                    })?;
                    reader.notify_read(got);
                    pos += got;
                }
                LinearReadEvent::Record { data, opcode } => {
                    if opcode != mcap::records::op::MESSAGE {
                        continue;
                    }
                    match mcap::parse_record(opcode, data).map_err(|e| corrupt(n, &e))? {
                        Record::Message { header, data } => {
                            let id = header.channel_id;
                            f(n, self.nfslam.get(&id).copied(), id, &data)?;
                            n += 1;
                        }
                        _ => unreachable!("opcode checked"),
                    }
                }
            }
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
        self.for_each(|i, info, channel, data| {
            if let (Some(p), Some((_, sides))) = (pending.as_mut(), self.pixels)
                && let Some(side) = (0..2).find(|&s| sides[s] == Some(channel) && p.missing[s])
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
            let Some(info) = info else { return Ok(()) };
            if let Some(p) = &pending {
                return Err(missing_png(p));
            }
            if self.pixels.is_some_and(|(c, _)| c == channel) {
                let ranges =
                    crate::images::pixel_ranges(data).map_err(|detail| RecordError::Corrupt {
                        path: self.path.clone(),
                        detail: format!("message {i} of the file (stereo_frame): {detail}"),
                    })?;
                let missing = [ranges[0].is_some(), ranges[1].is_some()];
                if missing != [false, false] {
                    pending = Some(PendingFrame {
                        index: i,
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
        match &pending {
            Some(p) => Err(missing_png(p)),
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
    /// channels; checks the statistics record against the data section.
    pub fn summary(&self) -> Result<InspectSummary, RecordError> {
        let mut topics: BTreeMap<u16, TopicSummary> = BTreeMap::new();
        let mut others: BTreeMap<u16, ChannelSummary> = BTreeMap::new();
        let mut channels: Vec<_> = self.summary.channels.values().collect();
        channels.sort_by_key(|c| c.id);
        for c in channels {
            if let Some(info) = self.nfslam.get(&c.id) {
                topics.insert(
                    c.id,
                    TopicSummary {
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
                    },
                );
            } else {
                others.insert(
                    c.id,
                    ChannelSummary {
                        channel: c.topic.clone(),
                        schema: c
                            .schema
                            .as_ref()
                            .map(|s| s.name.clone())
                            .unwrap_or_default(),
                        encoding: c.message_encoding.clone(),
                        messages: 0,
                        bytes: 0,
                    },
                );
            }
        }
        let mut gaps = GapTracker::new();
        let mut objects = crate::objects_summary::ObjectsTally::new();
        let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
        let total = self.for_each(|i, info, id, data| {
            *counts.entry(id).or_insert(0) += 1;
            if let Some(info) = info {
                let h = self.header(i, info, data)?;
                gaps.observe(info.name, &h.producer, h.seq);
                objects.observe(info.id, data);
                let t = topics.get_mut(&id).expect("nfslam channel listed");
                t.messages += 1;
                t.bytes += data.len() as u64;
                if !t.producers.contains(&h.producer) {
                    t.producers.push(h.producer.clone());
                }
                t.first_stamp_ns = min_opt(t.first_stamp_ns, h.stamp_ns);
                t.last_stamp_ns = max_opt(t.last_stamp_ns, h.stamp_ns);
                t.first_frame_id = min_opt(t.first_frame_id, h.frame_id);
                t.last_frame_id = max_opt(t.last_frame_id, h.frame_id);
            } else if let Some(c) = others.get_mut(&id) {
                c.messages += 1;
                c.bytes += data.len() as u64;
            }
            Ok(())
        })?;
        if let Some(stats) = &self.summary.stats
            && (stats.message_count != total || stats.channel_message_counts != counts)
        {
            return Err(RecordError::Corrupt {
                path: self.path.clone(),
                detail: format!(
                    "the statistics record counts {} messages ({:?} per channel), the data \
                         section holds {total} ({counts:?})",
                    stats.message_count, stats.channel_message_counts
                ),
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
        let mut compression: Vec<String> = self
            .summary
            .chunk_indexes
            .iter()
            .map(|c| c.compression.clone())
            .collect();
        compression.sort();
        compression.dedup();
        Ok(InspectSummary {
            file: self.path.display().to_string(),
            file_bytes: self.len,
            run: self.run.clone(),
            messages: total,
            nfslam_messages: topics.iter().map(|t| t.messages).sum(),
            chunks: self.summary.chunk_indexes.len() as u32,
            compression,
            chunk_bytes_compressed: self
                .summary
                .chunk_indexes
                .iter()
                .map(|c| c.compressed_size)
                .sum(),
            chunk_bytes_uncompressed: self
                .summary
                .chunk_indexes
                .iter()
                .map(|c| c.uncompressed_size)
                .sum(),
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
            objects: objects.finish(),
        })
    }
}
