//! Writing a recording: NF-SLAM payloads verbatim plus derived Foxglove channels.

use crate::error::RecordError;
use crate::foxglove_channels::{DerivedMessage, FoxgloveDeriver};
use crate::gaps::{Gap, GapTracker};
use crate::{
    FLATBUFFER, FORMAT_VERSION, META_FINGERPRINT, META_SCHEMA_VERSION, META_TOPIC_ID, RUN_METADATA,
    RunInfo, channel_topic,
};
use mcap::records::{MessageHeader, Metadata};
use nfslam_msgs::{TOPICS, TopicInfo};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// How a recording is written. The defaults are what the recorder uses.
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// Zstd-compress chunks (false: uncompressed chunks, still indexed).
    pub compress: bool,
    /// Zstd level (fixed, single-threaded: the bytes do not depend on the machine). Level 1:
    /// on 1241x376 stereo frames it costs ~2.6 ms CPU per frame against ~8.2 ms at level 3
    /// (`examples/recorder_bench`), for a ratio of ~0.76 instead of ~0.54.
    pub zstd_level: u32,
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
    /// Write the derived Foxglove channels.
    pub foxglove: bool,
    /// Include the Foxglove image channels: lossless PNG `foxglove.CompressedImage`, the only
    /// copy of the pixels (the `/stereo_frame` message is written with zeroed pixels, which
    /// the reader puts back: [`crate::images`]). False: no image channels, and
    /// `/stereo_frame` holds the pixels. Calibration, tf and trajectory stay either way.
    pub foxglove_images: bool,
    /// Close the open chunk once its first message is this old, at the next write or
    /// [`RecordingWriter::flush_if_due`] (the recorder: 1 s, so a crash loses at most about a
    /// second). `None`: chunks close by size only, so the file's bytes depend on the messages
    /// alone.
    pub max_chunk_age: Option<Duration>,
    /// `fsync` the file after every closed chunk (what is acknowledged survives a power loss).
    pub sync: bool,
    /// Keep this many bytes of disk space in reserve (a side file `<path>.reserve`), released
    /// to close the file cleanly when the disk fills up.
    pub reserve_bytes: u64,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            compress: true,
            zstd_level: 1,
            chunk_size: 4 << 20,
            foxglove: true,
            foxglove_images: true,
            max_chunk_age: None,
            sync: false,
            reserve_bytes: 0,
        }
    }
}

/// The file under the MCAP writer: counts the bytes that reached the OS.
#[derive(Debug)]
struct Sink {
    file: File,
    pos: Arc<AtomicU64>,
}

impl Write for Sink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.pos.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl Seek for Sink {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        if to == SeekFrom::Current(0) {
            return Ok(self.pos.load(Ordering::Relaxed));
        }
        let at = self.file.seek(to)?;
        self.pos.store(at, Ordering::Relaxed);
        Ok(at)
    }
}

/// Whether an I/O error means the disk (or quota) is full.
pub fn is_disk_full(e: &std::io::Error) -> bool {
    e.kind() == std::io::ErrorKind::StorageFull || e.raw_os_error() == Some(28)
}

/// What a finished recording holds.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RecordingStats {
    /// The file.
    pub path: PathBuf,
    /// NF-SLAM messages written.
    pub messages: u64,
    /// Payload bytes of the NF-SLAM messages.
    pub payload_bytes: u64,
    /// Derived Foxglove messages written.
    pub foxglove_messages: u64,
    /// Chunks in the file.
    pub chunks: u32,
    /// Size of the finished file in bytes.
    pub file_bytes: u64,
    /// Sequence gaps seen while writing.
    pub gaps: Vec<Gap>,
}

/// Key of an NF-SLAM channel: a topic at one schema version.
type ChannelKey = (&'static str, u32, u64);

/// Bytes of an MCAP message record besides its payload (opcode, length, channel, sequence,
/// two times).
const MESSAGE_RECORD_OVERHEAD: u64 = 1 + 8 + 2 + 4 + 8 + 8;

/// One MCAP file being written.
///
/// Crash safety: chunks are written whole (buffered, then one write), closed by size (after
/// the whole group of one NF-SLAM message: a StereoFrame, its PNG images and its derived
/// Foxglove messages are always in one chunk, so a cut never separates a frame from its
/// pixels and a live recording read while it grows ends on a whole frame), by age
/// ([`WriterOptions::max_chunk_age`]) or on [`RecordingWriter::flush_chunk`], and synced when
/// [`WriterOptions::sync`] is set; [`RecordingWriter::durable_len`] is the length of the file up
/// to its last closed chunk, which a reader recovers after a crash. After a write error (a
/// full disk) [`RecordingWriter::close_after_failure`] cuts the file back to that length and
/// ends it with a footer, so it is a finished MCAP of every closed chunk.
pub struct RecordingWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<Sink>>,
    opts: WriterOptions,
    /// When the first message of the open chunk was written.
    chunk_opened: Option<Instant>,
    /// Uncompressed message bytes in the open chunk (closed by size at a group's end).
    chunk_bytes: u64,
    /// File length up to the end of the last closed chunk (and its indexes).
    durable_len: u64,
    /// NF-SLAM messages in closed chunks.
    durable_messages: u64,
    reserve: Option<PathBuf>,
    /// A second handle of the file (sync, cut after a failure).
    file: File,
    /// Bytes handed to the OS.
    pos: Arc<AtomicU64>,
    channels: BTreeMap<ChannelKey, u16>,
    foxglove: Option<FoxgloveDeriver>,
    foxglove_channels: BTreeMap<&'static str, u16>,
    /// StereoFrame pixels go to the image channels as PNG ([`crate::images`]).
    pixels_png: bool,
    scratch: Vec<DerivedMessage>,
    gaps: GapTracker,
    messages: u64,
    payload_bytes: u64,
    foxglove_messages: u64,
}

impl std::fmt::Debug for RecordingWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingWriter")
            .field("path", &self.path)
            .field("messages", &self.messages)
            .finish()
    }
}

impl RecordingWriter {
    /// Creates `path` (truncating it) with the default options and writes the run metadata and
    /// one channel per registry topic.
    pub fn create(path: &Path, run: &RunInfo) -> Result<RecordingWriter, RecordError> {
        Self::create_with(path, run, &WriterOptions::default())
    }

    /// Like [`RecordingWriter::create`] with explicit options.
    pub fn create_with(
        path: &Path,
        run: &RunInfo,
        opts: &WriterOptions,
    ) -> Result<RecordingWriter, RecordError> {
        let io = |op: &'static str| {
            move |source| RecordError::Io {
                path: path.to_path_buf(),
                op,
                source,
            }
        };
        let reserve = if opts.reserve_bytes > 0 {
            let r = path.with_extension("mcap.reserve");
            let mut f = File::create(&r).map_err(io("create disk reserve"))?;
            let block = vec![0u8; 64 << 10];
            let mut left = opts.reserve_bytes;
            while left > 0 {
                let n = left.min(block.len() as u64) as usize;
                f.write_all(&block[..n]).map_err(io("write disk reserve"))?;
                left -= n as u64;
            }
            f.sync_all().map_err(io("sync disk reserve"))?;
            Some(r)
        } else {
            None
        };
        let file = File::create(path).map_err(io("create recording"))?;
        let handle = file.try_clone().map_err(io("open recording"))?;
        let pos = Arc::new(AtomicU64::new(0));
        let options = mcap::WriteOptions::new()
            .profile("nfslam")
            .library("nfslam-record")
            .compression(opts.compress.then_some(mcap::Compression::Zstd))
            .compression_level(opts.zstd_level)
            .compression_threads(0)
            // Closed by size here, at the end of a message's group (`write`), never by the mcap
            // writer between a frame and its images.
            .chunk_size(None)
            // Chunks are built in memory and written whole: a crash never leaves half a chunk
            // with placeholder lengths, only a whole chunk or a cut one.
            .disable_seeking(true);
        let writer = options
            .create(BufWriter::with_capacity(
                1 << 20,
                Sink {
                    file,
                    pos: Arc::clone(&pos),
                },
            ))
            .map_err(|e| RecordError::mcap(path, "start MCAP file", e))?;
        let mut w = RecordingWriter {
            path: path.to_path_buf(),
            writer,
            opts: opts.clone(),
            chunk_opened: None,
            chunk_bytes: 0,
            durable_len: 0,
            durable_messages: 0,
            reserve,
            file: handle,
            pos,
            channels: BTreeMap::new(),
            // The writer itself writes the images, as PNG (once).
            foxglove: opts.foxglove.then(|| FoxgloveDeriver::with_images(false)),
            foxglove_channels: BTreeMap::new(),
            pixels_png: opts.foxglove && opts.foxglove_images,
            scratch: Vec::new(),
            gaps: GapTracker::new(),
            messages: 0,
            payload_bytes: 0,
            foxglove_messages: 0,
        };
        let metadata = BTreeMap::from([
            ("source".to_string(), run.source.clone()),
            ("config".to_string(), run.config.clone()),
            ("format_version".to_string(), FORMAT_VERSION.to_string()),
        ]);
        w.writer
            .write_metadata(&Metadata {
                name: RUN_METADATA.into(),
                metadata,
            })
            .map_err(|e| RecordError::mcap(path, "write run metadata", e))?;
        // The header and run metadata are durable before any message (no chunk is open yet:
        // the channels go into the first chunk, with the first messages, so that every chunk
        // holds messages and has a message index).
        w.flush_chunk()?;
        for info in TOPICS {
            w.channel_for(info)?;
        }
        Ok(w)
    }

    /// File length up to the end of the last closed chunk: what survives a crash now.
    pub fn durable_len(&self) -> u64 {
        self.durable_len
    }

    /// NF-SLAM messages in closed chunks.
    pub fn durable_messages(&self) -> u64 {
        self.durable_messages
    }

    /// Closes the open chunk (if any), hands the bytes to the OS and, with
    /// [`WriterOptions::sync`], syncs them: every message written so far survives a crash.
    pub fn flush_chunk(&mut self) -> Result<(), RecordError> {
        if self.chunk_opened.is_none() && self.durable_len > 0 {
            // Nothing written since the last close: no chunk without messages.
            return Ok(());
        }
        let path = self.path.clone();
        // Closes the chunk and flushes the buffer into the file.
        self.writer
            .flush()
            .map_err(|e| RecordError::mcap(&path, "close chunk", e))?;
        if self.opts.sync {
            self.file.sync_data().map_err(|source| RecordError::Io {
                path: path.clone(),
                op: "sync recording",
                source,
            })?;
        }
        self.durable_len = self.pos.load(Ordering::Relaxed);
        self.durable_messages = self.messages;
        self.chunk_opened = None;
        self.chunk_bytes = 0;
        Ok(())
    }

    /// Closes the open chunk when it is older than [`WriterOptions::max_chunk_age`]; true when
    /// it did.
    pub fn flush_if_due(&mut self) -> Result<bool, RecordError> {
        match (self.opts.max_chunk_age, self.chunk_opened) {
            (Some(age), Some(t)) if t.elapsed() >= age => {
                self.flush_chunk()?;
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// Whether messages were written since the last closed chunk.
    pub fn has_open_chunk(&self) -> bool {
        self.chunk_opened.is_some()
    }

    /// After a failed write (e.g. a full disk): releases the disk reserve, cuts the file back
    /// to its last closed chunk and ends it with a data-end record, a footer without summary
    /// and the end magic, so it is a finished MCAP that any reader opens (summary rebuilt from
    /// the data section). Returns the length of the closed file.
    pub fn close_after_failure(self) -> Result<u64, RecordError> {
        let path = self.path.clone();
        let io = |op: &'static str| {
            let path = path.clone();
            move |source| RecordError::Io { path, op, source }
        };
        if let Some(r) = &self.reserve {
            let _ = std::fs::remove_file(r);
        }
        let durable = self.durable_len;
        let mut file = self.file;
        // The mcap writer failed mid-write: drop it without flushing its buffers.
        let (_sink, _unflushed) = self.writer.into_inner().into_parts();
        file.set_len(durable).map_err(io("cut recording"))?;
        file.seek(SeekFrom::Start(durable))
            .map_err(io("cut recording"))?;
        let mut tail = Vec::with_capacity(64);
        // Data end (CRC 0: not computed), footer (no summary), end magic.
        tail.push(mcap::records::op::DATA_END);
        tail.extend_from_slice(&4u64.to_le_bytes());
        tail.extend_from_slice(&0u32.to_le_bytes());
        tail.push(mcap::records::op::FOOTER);
        tail.extend_from_slice(&20u64.to_le_bytes());
        tail.extend_from_slice(&0u64.to_le_bytes());
        tail.extend_from_slice(&0u64.to_le_bytes());
        tail.extend_from_slice(&0u32.to_le_bytes());
        tail.extend_from_slice(mcap::MAGIC);
        file.write_all(&tail).map_err(io("close recording"))?;
        file.sync_all().map_err(io("sync recording"))?;
        Ok(durable + tail.len() as u64)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn channel_for(&mut self, info: &'static TopicInfo) -> Result<u16, RecordError> {
        let key = (info.name, info.version, info.fingerprint);
        if let Some(&id) = self.channels.get(&key) {
            return Ok(id);
        }
        let topic = channel_topic(info);
        let schema = self
            .writer
            .add_schema(info.schema_name, FLATBUFFER, info.bfbs)
            .map_err(|e| RecordError::mcap(&self.path, format!("add schema of {topic}"), e))?;
        let mut metadata = BTreeMap::from([
            (META_SCHEMA_VERSION.to_string(), info.version.to_string()),
            (META_TOPIC_ID.to_string(), info.id.0.to_string()),
            (
                META_FINGERPRINT.to_string(),
                format!("{:016x}", nfslam_msgs::fingerprint(info.bfbs)),
            ),
        ]);
        if self.pixels_png && info.id == nfslam_msgs::TopicId::StereoFrame {
            metadata.insert(
                crate::images::PIXELS_META.to_string(),
                crate::images::PIXELS_PNG.to_string(),
            );
        }
        let id = self
            .writer
            .add_channel(schema, &topic, FLATBUFFER, &metadata)
            .map_err(|e| RecordError::mcap(&self.path, format!("add channel {topic}"), e))?;
        self.channels.insert(key, id);
        Ok(id)
    }

    fn foxglove_channel(&mut self, d: &DerivedMessage) -> Result<u16, RecordError> {
        if let Some(&id) = self.foxglove_channels.get(d.topic) {
            return Ok(id);
        }
        let schema = self
            .writer
            .add_schema(&d.schema.name, &d.schema.encoding, &d.schema.data)
            .map_err(|e| RecordError::mcap(&self.path, format!("add schema of {}", d.topic), e))?;
        let id = self
            .writer
            .add_channel(schema, d.topic, &d.message_encoding, &BTreeMap::new())
            .map_err(|e| RecordError::mcap(&self.path, format!("add channel {}", d.topic), e))?;
        self.foxglove_channels.insert(d.topic, id);
        Ok(id)
    }

    /// Verifies `bytes` as a message of `info` and writes them verbatim on `/<topic>`
    /// (MCAP sequence = header seq mod 2^32, log/publish time = header stamp), tracks the
    /// producer's sequence, then writes the derived Foxglove messages.
    pub fn write(&mut self, info: &'static TopicInfo, bytes: &[u8]) -> Result<(), RecordError> {
        if bytes.len() as u64 > crate::segment::MAX_MESSAGE_BYTES {
            return Err(RecordError::InvalidMessage {
                path: self.path.clone(),
                topic: info.name.into(),
                schema: info.schema_name.into(),
                what: format!("message {} handed to the writer", self.messages),
                detail: format!(
                    "{} bytes, more than the limit of {} bytes",
                    bytes.len(),
                    crate::segment::MAX_MESSAGE_BYTES
                ),
            });
        }
        let header = (info.header_of)(bytes).map_err(|e| RecordError::InvalidMessage {
            path: self.path.clone(),
            topic: info.name.into(),
            schema: info.schema_name.into(),
            what: format!("message {} handed to the writer", self.messages),
            detail: e.to_string(),
        })?;
        let channel_id = self.channel_for(info)?;
        let mh = MessageHeader {
            channel_id,
            sequence: header.seq as u32,
            log_time: header.stamp_ns,
            publish_time: header.stamp_ns,
        };
        // Images once: zeroed pixels here, PNG right after (left, right).
        let mut images = Vec::new();
        let stored = if self.pixels_png && info.id == nfslam_msgs::TopicId::StereoFrame {
            let (blank, pngs) =
                crate::images::split_stereo_frame(bytes).map_err(|detail| RecordError::Encode {
                    path: self.path.clone(),
                    channel: format!("images of /{} (frame {})", info.name, header.frame_id),
                    detail,
                })?;
            let sides = [
                (
                    crate::foxglove_channels::LEFT_IMAGE,
                    crate::foxglove_channels::LEFT_FRAME,
                ),
                (
                    crate::foxglove_channels::RIGHT_IMAGE,
                    crate::foxglove_channels::RIGHT_FRAME,
                ),
            ];
            for ((topic, frame), png) in sides.into_iter().zip(pngs) {
                if let Some(png) = png {
                    let img = crate::images::compressed_image(png, frame, header.stamp_ns);
                    crate::foxglove_channels::encode(topic, &img, &mut images).map_err(
                        |detail| RecordError::Encode {
                            path: self.path.clone(),
                            channel: topic.into(),
                            detail,
                        },
                    )?;
                }
            }
            std::borrow::Cow::Owned(blank)
        } else {
            std::borrow::Cow::Borrowed(bytes)
        };
        self.writer
            .write_to_known_channel(&mh, &stored)
            .map_err(|e| RecordError::mcap(&self.path, format!("write /{}", info.name), e))?;
        self.chunk_bytes += MESSAGE_RECORD_OVERHEAD + stored.len() as u64;
        for d in images {
            self.chunk_bytes += MESSAGE_RECORD_OVERHEAD + d.data.len() as u64;
            let channel_id = self.foxglove_channel(&d)?;
            self.writer
                .write_to_known_channel(&MessageHeader { channel_id, ..mh }, &d.data)
                .map_err(|e| RecordError::mcap(&self.path, format!("write {}", d.topic), e))?;
            self.foxglove_messages += 1;
        }
        self.messages += 1;
        self.payload_bytes += bytes.len() as u64;
        self.gaps.observe(info.name, &header.producer, header.seq);

        if let Some(deriver) = self.foxglove.as_mut() {
            let mut scratch = std::mem::take(&mut self.scratch);
            deriver
                .derive(info.id, bytes, &header, &mut scratch)
                .map_err(|detail| RecordError::Encode {
                    path: self.path.clone(),
                    channel: format!("derived from /{}", info.name),
                    detail,
                })?;
            for d in scratch.drain(..) {
                self.chunk_bytes += MESSAGE_RECORD_OVERHEAD + d.data.len() as u64;
                let channel_id = self.foxglove_channel(&d)?;
                let mh = MessageHeader {
                    channel_id,
                    sequence: header.seq as u32,
                    log_time: header.stamp_ns,
                    publish_time: header.stamp_ns,
                };
                self.writer
                    .write_to_known_channel(&mh, &d.data)
                    .map_err(|e| RecordError::mcap(&self.path, format!("write {}", d.topic), e))?;
                self.foxglove_messages += 1;
            }
            self.scratch = scratch;
        }
        self.chunk_opened.get_or_insert_with(Instant::now);
        if self.chunk_bytes >= self.opts.chunk_size {
            self.flush_chunk()?;
        } else {
            self.flush_if_due()?;
        }
        Ok(())
    }

    /// Sequence gaps seen so far, in the order they were seen.
    pub fn gaps(&self) -> &[Gap] {
        self.gaps.gaps()
    }

    /// Producer restarts (new incarnations) seen so far, in the order they were seen.
    pub fn restarts(&self) -> &[crate::gaps::Restart] {
        self.gaps.restarts()
    }

    /// NF-SLAM messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Closes the last chunk, writes the summary (schemas, channels, statistics, chunk and
    /// metadata indexes, summary offsets) and the footer, and syncs the file to disk.
    pub fn finish(mut self) -> Result<RecordingStats, RecordError> {
        let summary = self
            .writer
            .finish()
            .map_err(|e| RecordError::mcap(&self.path, "finish MCAP file", e))?;
        let chunks = summary.chunk_indexes.len() as u32;
        let path = self.path.clone();
        let io = |op: &'static str| {
            let path = path.clone();
            move |source| RecordError::Io { path, op, source }
        };
        let mut buf = self.writer.into_inner();
        buf.flush().map_err(io("flush recording"))?;
        let sink = buf.into_inner().map_err(|e| RecordError::Io {
            path: path.clone(),
            op: "flush recording",
            source: e.into_error(),
        })?;
        let file = sink.file;
        file.sync_all().map_err(io("sync recording"))?;
        if let Some(r) = &self.reserve {
            let _ = std::fs::remove_file(r);
        }
        let file_bytes = file.metadata().map_err(io("stat recording"))?.len();
        Ok(RecordingStats {
            path,
            messages: self.messages,
            payload_bytes: self.payload_bytes,
            foxglove_messages: self.foxglove_messages,
            chunks,
            file_bytes,
            gaps: self.gaps.gaps().to_vec(),
        })
    }
}
