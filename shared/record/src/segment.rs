//! One MCAP file of a recording (a *segment*): opened finished or not, read record by record.
//!
//! A finished file is read through its summary. A file the recorder did not finish (killed,
//! power lost, disk full) is read up to its last complete record: the top-level records are
//! walked by their length prefixes, the summary is rebuilt from what the data section holds
//! (schemas, channels, metadata, chunk headers, message counts), and the cut is reported as a
//! warning. Every chunk is decoded on its own with its CRC checked first, and no record, chunk
//! or message larger than [`MAX_CHUNK_BYTES`] / [`MAX_MESSAGE_BYTES`] is ever allocated, and
//! no record reaches the `mcap` crate's parser before its length-prefixed fields are checked
//! against its length ([`crate::bounds`], the summary section included), so a
//! crafted or damaged file is an error naming the file and the offset, never a crash or an
//! exhausted memory.

use crate::error::RecordError;
use mcap::records::{self, Record, op};
use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Largest chunk (compressed or decompressed) or other record a recording may hold. The writer
/// closes chunks at 4 MiB; this bounds what a crafted file can make the reader allocate.
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;

/// Largest NF-SLAM message a recording may hold (the writer refuses larger ones).
pub const MAX_MESSAGE_BYTES: u64 = 128 << 20;

/// Opcode and length prefix of every record.
const PREFIX: u64 = 9;

/// A top-level record of the data section: where it is and what it is.
#[derive(Clone, Copy, Debug)]
pub(crate) struct TopRecord {
    pub opcode: u8,
    /// Offset of the opcode byte.
    pub offset: u64,
    /// Length of the body (after the 9-byte prefix).
    pub len: u64,
}

/// One opened file.
pub(crate) struct Segment {
    pub path: PathBuf,
    pub len: u64,
    /// Whether the file was finished (footer and end magic).
    pub finished: bool,
    /// Top-level records of the data section, in file order.
    pub records: Vec<TopRecord>,
    /// The summary: read from the file, or rebuilt from the data section.
    pub summary: mcap::Summary,
    /// Why the file was read only in part (a cut or torn tail).
    pub warning: Option<String>,
}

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

/// Footer record (prefix and 20-byte body) and end magic: the last bytes of a finished file.
const FOOTER_AND_MAGIC: u64 = PREFIX + 20 + 8;

/// Checks every record of the summary section (from the footer's summary start up to the
/// footer) with [`crate::bounds::check_record`] before the mcap crate's summary reader parses
/// them. The summary section holds no chunks (the reader would decompress and parse their
/// records unchecked), so one is an error.
fn check_summary(file: &mut std::fs::File, len: u64) -> Result<(), String> {
    if len < FOOTER_AND_MAGIC + 8 {
        return Ok(()); // the summary reader refuses it
    }
    let footer_at = len - FOOTER_AND_MAGIC;
    let mut footer = [0u8; FOOTER_AND_MAGIC as usize];
    file.seek(SeekFrom::Start(footer_at))
        .and_then(|_| file.read_exact(&mut footer))
        .map_err(|e| e.to_string())?;
    if footer[0] != op::FOOTER {
        return Ok(()); // the summary reader refuses it
    }
    let start = u64::from_le_bytes(footer[9..17].try_into().expect("8 bytes"));
    if start == 0 {
        return Ok(()); // no summary section
    }
    if start < mcap::MAGIC.len() as u64 || start > footer_at {
        return Err(format!(
            "the footer puts the summary section at byte {start}, outside the file's records \
             (the footer is at byte {footer_at})"
        ));
    }
    let mut reader = std::io::BufReader::with_capacity(1 << 16, &mut *file);
    reader
        .seek(SeekFrom::Start(start))
        .map_err(|e| e.to_string())?;
    let mut at = start;
    while at < footer_at {
        let mut prefix = [0u8; PREFIX as usize];
        reader
            .read_exact(&mut prefix)
            .map_err(|e| format!("summary record at byte {at}: {e}"))?;
        let opcode = prefix[0];
        let rlen = u64::from_le_bytes(prefix[1..].try_into().expect("8 bytes"));
        let end = at.checked_add(PREFIX).and_then(|x| x.checked_add(rlen));
        if end.is_none_or(|end| end > footer_at) || rlen > MAX_CHUNK_BYTES {
            return Err(format!(
                "summary record at byte {at} (opcode {opcode:#04x}) claims {rlen} bytes, more \
                 than the {} left before the footer (or the limit of {MAX_CHUNK_BYTES} bytes)",
                footer_at.saturating_sub(at + PREFIX)
            ));
        }
        if opcode == op::CHUNK {
            return Err(format!(
                "summary record at byte {at}: a chunk, which the summary section cannot hold"
            ));
        }
        let mut body = vec![0u8; rlen as usize];
        reader
            .read_exact(&mut body)
            .map_err(|e| format!("summary record at byte {at}: {e}"))?;
        crate::bounds::check_record(opcode, &body)
            .map_err(|e| format!("summary record at byte {at}: {e}"))?;
        at += PREFIX + rlen;
    }
    Ok(())
}

/// The summary section of a finished file, with the mcap crate's sans-io reader, after
/// [`check_summary`].
fn read_summary(file: &mut std::fs::File, len: u64) -> Result<Option<mcap::Summary>, String> {
    use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    check_summary(file, len)?;
    file.seek(SeekFrom::Start(0)).map_err(|e| e.to_string())?;
    let opts = SummaryReaderOptions::default()
        .with_file_size(len)
        .with_record_length_limit(MAX_CHUNK_BYTES as usize);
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

/// Decodes the records inside one chunk record (`bytes`: the whole record, prefix included),
/// CRC checked before any is handed out.
pub(crate) fn chunk_records(
    bytes: &[u8],
    mut f: impl FnMut(u8, &[u8]) -> Result<(), String>,
) -> Result<(), String> {
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let opts = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_prevalidate_chunk_crcs(true)
        .with_record_length_limit(MAX_CHUNK_BYTES as usize);
    let mut reader = LinearReader::new_with_options(opts);
    let mut fed = 0usize;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| e.to_string())? {
            LinearReadEvent::ReadRequest(want) => {
                let k = want.min(bytes.len() - fed);
                reader.insert(k).copy_from_slice(&bytes[fed..fed + k]);
                reader.notify_read(k);
                fed += k;
            }
            LinearReadEvent::Record { data, opcode } => {
                crate::bounds::check_record(opcode, data)?;
                f(opcode, data)?
            }
        }
    }
    Ok(())
}

/// Parses the header of a chunk record body: start and end time, uncompressed size and CRC,
/// compression name, compressed size.
fn chunk_header(body: &[u8]) -> Result<records::ChunkHeader, String> {
    let short = || "chunk header: the record is too short".to_string();
    let u64_at = |at: usize| -> Result<u64, String> {
        Ok(u64::from_le_bytes(
            body.get(at..at + 8)
                .ok_or_else(short)?
                .try_into()
                .expect("8 bytes"),
        ))
    };
    let crc = u32::from_le_bytes(
        body.get(24..28)
            .ok_or_else(short)?
            .try_into()
            .expect("4 bytes"),
    );
    let name_len = u32::from_le_bytes(
        body.get(28..32)
            .ok_or_else(short)?
            .try_into()
            .expect("4 bytes"),
    ) as usize;
    let name = body
        .get(32..32usize.saturating_add(name_len))
        .ok_or_else(short)?;
    let compression = std::str::from_utf8(name)
        .map_err(|_| "chunk header: the compression name is not UTF-8".to_string())?
        .to_string();
    Ok(records::ChunkHeader {
        message_start_time: u64_at(0)?,
        message_end_time: u64_at(8)?,
        uncompressed_size: u64_at(16)?,
        uncompressed_crc: crc,
        compression,
        compressed_size: u64_at(32 + name_len)?,
    })
}

/// What a scan of the data section found (for a file without a usable summary).
#[derive(Default)]
struct Scan {
    schemas: HashMap<u16, Arc<mcap::Schema<'static>>>,
    /// Channel records with their schema id (resolved once every schema is known).
    channels: BTreeMap<u16, (records::Channel, u16)>,
    counts: BTreeMap<u16, u64>,
    chunk_indexes: Vec<records::ChunkIndex>,
    metadata_indexes: Vec<records::MetadataIndex>,
    start: Option<u64>,
    end: Option<u64>,
}

impl Scan {
    fn record(&mut self, opcode: u8, data: &[u8]) -> Result<(), String> {
        match opcode {
            op::SCHEMA | op::CHANNEL | op::MESSAGE => {}
            _ => return Ok(()),
        }
        match crate::bounds::parse_record(opcode, data)? {
            Record::Schema { header, data } => {
                self.schemas.insert(
                    header.id,
                    Arc::new(mcap::Schema {
                        id: header.id,
                        name: header.name,
                        encoding: header.encoding,
                        data: std::borrow::Cow::Owned(data.into_owned()),
                    }),
                );
            }
            Record::Channel(c) => {
                let schema_id = c.schema_id;
                self.channels.insert(c.id, (c, schema_id));
            }
            Record::Message { header, data } => {
                if data.len() as u64 > MAX_MESSAGE_BYTES {
                    return Err(format!(
                        "a message of {} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes",
                        data.len()
                    ));
                }
                *self.counts.entry(header.channel_id).or_default() += 1;
                let t = header.log_time;
                self.start = Some(self.start.map_or(t, |s| s.min(t)));
                self.end = Some(self.end.map_or(t, |e| e.max(t)));
            }
            _ => {}
        }
        Ok(())
    }

    fn into_summary(self) -> mcap::Summary {
        let mut channels = HashMap::new();
        for (id, (c, schema_id)) in self.channels {
            channels.insert(
                id,
                Arc::new(mcap::Channel {
                    id,
                    topic: c.topic,
                    schema: self.schemas.get(&schema_id).cloned(),
                    message_encoding: c.message_encoding,
                    metadata: c.metadata,
                }),
            );
        }
        let stats = records::Statistics {
            message_count: self.counts.values().sum(),
            schema_count: self.schemas.len() as u16,
            channel_count: channels.len() as u32,
            attachment_count: 0,
            metadata_count: self.metadata_indexes.len() as u32,
            chunk_count: self.chunk_indexes.len() as u32,
            message_start_time: self.start.unwrap_or(0),
            message_end_time: self.end.unwrap_or(0),
            channel_message_counts: self.counts,
        };
        mcap::Summary {
            stats: Some(stats),
            channels,
            schemas: self.schemas,
            chunk_indexes: self.chunk_indexes,
            attachment_indexes: Vec::new(),
            metadata_indexes: self.metadata_indexes,
        }
    }
}

impl Segment {
    fn io<'a>(path: &'a Path, op: &'static str) -> impl FnOnce(std::io::Error) -> RecordError + 'a {
        move |source| RecordError::Io {
            path: path.to_path_buf(),
            op,
            source,
        }
    }

    fn corrupt(&self, detail: String) -> RecordError {
        RecordError::Corrupt {
            path: self.path.clone(),
            detail,
        }
    }

    /// Opens one file: magic, then the summary of a finished file, or a scan of the data
    /// section of an unfinished one.
    pub fn open(path: &Path) -> Result<Segment, RecordError> {
        let mut file = std::fs::File::open(path).map_err(Self::io(path, "open recording"))?;
        let len = file
            .metadata()
            .map_err(Self::io(path, "stat recording"))?
            .len();
        let magic = mcap::MAGIC.len() as u64;
        let mut head = vec![0u8; magic.min(len) as usize];
        file.read_exact(&mut head)
            .map_err(Self::io(path, "read recording"))?;
        if !head.starts_with(mcap::MAGIC) {
            if len < magic && len > 0 && mcap::MAGIC.starts_with(&head) {
                return Err(RecordError::Truncated {
                    path: path.to_path_buf(),
                    len: len as usize,
                    detail: "the file ends inside the leading magic".into(),
                });
            }
            return Err(RecordError::NotMcap {
                path: path.to_path_buf(),
                len: len as usize,
            });
        }
        let mut seg = Segment {
            path: path.to_path_buf(),
            len,
            finished: false,
            records: Vec::new(),
            summary: mcap::Summary::default(),
            warning: None,
        };
        let mut tail = vec![0u8; magic as usize];
        let has_end = len >= 2 * magic + PREFIX + 20
            && file
                .seek(SeekFrom::End(-(magic as i64)))
                .and_then(|_| file.read_exact(&mut tail))
                .is_ok()
            && tail == mcap::MAGIC;
        let (records, cut) = seg.walk(&mut file)?;
        seg.records = records;
        if has_end && cut.is_none() {
            seg.finished = true;
            match read_summary(&mut file, len) {
                Ok(Some(s)) => {
                    seg.summary = s;
                    return Ok(seg);
                }
                // A finished file without a summary section (e.g. closed after a full disk):
                // rebuilt from the data section below.
                Ok(None) => {}
                Err(e) => {
                    return Err(seg.corrupt(format!("cannot read the summary section: {e}")));
                }
            }
        } else {
            let at = cut.unwrap_or(len);
            seg.warning = Some(format!(
                "{}: the recorder did not finish this file (cut at byte {at} of {len}); read up \
                 to its last complete chunk (`nfslam recover` writes a finished copy)",
                path.display()
            ));
        }
        seg.summary = seg.scan(&mut file)?;
        Ok(seg)
    }

    /// Walks the top-level records of the data section by their length prefixes. Returns them
    /// and, for a file cut short, the offset of the first incomplete record.
    fn walk(&self, file: &mut std::fs::File) -> Result<(Vec<TopRecord>, Option<u64>), RecordError> {
        let mut out = Vec::new();
        let magic = mcap::MAGIC.len() as u64;
        let mut at = magic;
        let mut reader = std::io::BufReader::with_capacity(1 << 16, &mut *file);
        reader
            .seek(SeekFrom::Start(at))
            .map_err(Self::io(&self.path, "read recording"))?;
        loop {
            if at == self.len {
                return Ok((out, Some(at)));
            }
            let mut prefix = [0u8; PREFIX as usize];
            let got = read_up_to(&mut reader, &mut prefix)
                .map_err(Self::io(&self.path, "read recording"))?;
            if (got as u64) < PREFIX {
                return Ok((out, Some(at)));
            }
            let opcode = prefix[0];
            let len = u64::from_le_bytes(prefix[1..].try_into().expect("8 bytes"));
            if opcode == op::DATA_END || opcode == op::FOOTER {
                return Ok((out, None));
            }
            let end = at.checked_add(PREFIX).and_then(|x| x.checked_add(len));
            match end {
                Some(end) if end <= self.len => {}
                // Longer than what is left: the file was cut inside this record.
                _ => return Ok((out, Some(at))),
            }
            if len > MAX_CHUNK_BYTES {
                return Err(self.corrupt(format!(
                    "record at byte {at} (opcode {opcode:#04x}) is {len} bytes long, more than the \
                     limit of {MAX_CHUNK_BYTES} bytes"
                )));
            }
            out.push(TopRecord {
                opcode,
                offset: at,
                len,
            });
            reader
                .seek_relative(len as i64)
                .map_err(Self::io(&self.path, "read recording"))?;
            at += PREFIX + len;
        }
    }

    /// Reads one whole top-level record (prefix included).
    pub fn read_record(
        &self,
        file: &mut std::fs::File,
        r: &TopRecord,
    ) -> Result<Vec<u8>, RecordError> {
        let mut buf = vec![0u8; (PREFIX + r.len) as usize];
        file.seek(SeekFrom::Start(r.offset))
            .and_then(|_| file.read_exact(&mut buf))
            .map_err(Self::io(&self.path, "read recording"))?;
        Ok(buf)
    }

    /// Rebuilds the summary from the data section. In an unfinished file a damaged last chunk
    /// (a write torn by the crash) ends the readable part with a warning; damage anywhere else
    /// is an error.
    fn scan(&mut self, file: &mut std::fs::File) -> Result<mcap::Summary, RecordError> {
        let mut scan = Scan::default();
        let mut keep = self.records.len();
        for (i, r) in self.records.clone().iter().enumerate() {
            let bytes = self.read_record(file, r)?;
            let body = &bytes[PREFIX as usize..];
            let result = match r.opcode {
                op::CHUNK => self.scan_chunk(r, body, &bytes, &mut scan),
                op::METADATA => {
                    match crate::bounds::parse_record(op::METADATA, body) {
                        Ok(Record::Metadata(m)) => {
                            scan.metadata_indexes.push(records::MetadataIndex {
                                offset: r.offset,
                                length: PREFIX + r.len,
                                name: m.name,
                            })
                        }
                        Ok(_) => {}
                        Err(e) => {
                            return Err(self.corrupt(format!("metadata at byte {}: {e}", r.offset)));
                        }
                    }
                    Ok(())
                }
                other => scan.record(other, body),
            };
            if let Err(e) = result {
                // The last chunk: only its message indexes (or nothing) follow it.
                let last = self.records[i + 1..].iter().all(|r| r.opcode != op::CHUNK);
                if !self.finished && last {
                    keep = i;
                    self.warning = Some(format!(
                        "{}: the recorder did not finish this file and its last chunk (byte {}) \
                         is damaged ({e}); read up to the chunk before it (`nfslam recover` \
                         writes a finished copy)",
                        self.path.display(),
                        r.offset
                    ));
                    break;
                }
                return Err(self.corrupt(format!("record at byte {}: {e}", r.offset)));
            }
        }
        self.records.truncate(keep);
        Ok(scan.into_summary())
    }

    fn scan_chunk(
        &self,
        r: &TopRecord,
        body: &[u8],
        bytes: &[u8],
        scan: &mut Scan,
    ) -> Result<(), String> {
        let header = chunk_header(body)?;
        if header.uncompressed_size > MAX_CHUNK_BYTES {
            return Err(format!(
                "a chunk of {} bytes uncompressed exceeds the limit of {MAX_CHUNK_BYTES} bytes",
                header.uncompressed_size
            ));
        }
        chunk_records(bytes, |opcode, data| scan.record(opcode, data))?;
        scan.chunk_indexes.push(records::ChunkIndex {
            message_start_time: header.message_start_time,
            message_end_time: header.message_end_time,
            chunk_start_offset: r.offset,
            chunk_length: PREFIX + r.len,
            message_index_offsets: BTreeMap::new(),
            message_index_length: 0,
            compression: header.compression,
            compressed_size: header.compressed_size,
            uncompressed_size: header.uncompressed_size,
        });
        Ok(())
    }

    /// Visits every record of the data section in file order, chunks decoded: `f(opcode,
    /// body)` for records inside chunks and top-level records alike.
    pub fn for_each_record(
        &self,
        mut f: impl FnMut(u8, &[u8]) -> Result<(), RecordError>,
    ) -> Result<(), RecordError> {
        let mut file =
            std::fs::File::open(&self.path).map_err(Self::io(&self.path, "open recording"))?;
        for r in &self.records {
            if r.opcode == op::MESSAGE_INDEX {
                continue;
            }
            let bytes = self.read_record(&mut file, r)?;
            if r.opcode == op::CHUNK {
                let mut inner: Result<(), RecordError> = Ok(());
                let header = chunk_header(&bytes[PREFIX as usize..])
                    .map_err(|e| self.corrupt(format!("chunk at byte {}: {e}", r.offset)))?;
                if header.uncompressed_size > MAX_CHUNK_BYTES {
                    return Err(self.corrupt(format!(
                        "chunk at byte {}: {} bytes uncompressed exceed the limit of {MAX_CHUNK_BYTES} bytes",
                        r.offset, header.uncompressed_size
                    )));
                }
                chunk_records(&bytes, |opcode, data| {
                    if opcode == op::MESSAGE && data.len() as u64 > MAX_MESSAGE_BYTES + 22 {
                        return Err(format!(
                            "a message of {} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes",
                            data.len()
                        ));
                    }
                    match f(opcode, data) {
                        Ok(()) => Ok(()),
                        Err(e) => {
                            inner = Err(e);
                            Err(String::new())
                        }
                    }
                })
                .or_else(|e| {
                    inner?;
                    Err(self.corrupt(format!("chunk at byte {}: {e}", r.offset)))
                })?;
            } else {
                let body = &bytes[PREFIX as usize..];
                crate::bounds::check_record(r.opcode, body)
                    .map_err(|e| self.corrupt(format!("record at byte {}: {e}", r.offset)))?;
                f(r.opcode, body)?;
            }
        }
        Ok(())
    }
}
