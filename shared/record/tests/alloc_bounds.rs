//! No crafted recording makes the reader request an allocation larger than
//! [`MAX_CHUNK_BYTES`]: a counting global allocator records the largest single request while
//! a file is opened, read and recovered. Each case is a string whose length prefix claims
//! ~4 GiB, which the `mcap` crate reserves before it reads the string unless the reader checks
//! it first: in a metadata record of an unfinished file (the cargo-fuzz finding kept in
//! `fuzz/regressions/mcap_reader/`), in the summary section of a finished file, and in a
//! channel record inside a chunk.
//!
//! One test in this binary, so that no other test allocates while it measures.

mod common;
use nfslam_msgs::markers::HealthTopic;
use nfslam_msgs::{Health, HealthArgs, Topic, flatbuffers};
use nfslam_record::{MAX_CHUNK_BYTES, RecordError, Recording, RecordingWriter, WriterOptions};
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The system allocator, remembering the largest single request.
struct Counting;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// A global allocator is unsafe by definition; this one only forwards to `System`.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::SeqCst);
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::SeqCst);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::SeqCst);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// A string length no record of these files can hold (the fuzz finding's: 0xFBFFFF03).
const HUGE: u32 = 4_227_858_179;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nfslam-alloc-bounds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Opens `path` (and, if it opens, reads every message and the summary), then recovers it,
/// returning the largest single allocation requested on the way and the open's outcome.
fn largest_allocation_reading(path: &Path) -> (usize, Result<Recording, RecordError>) {
    LARGEST.store(0, Ordering::SeqCst);
    let opened = Recording::open_file(path);
    if let Ok(rec) = &opened {
        let _ = rec.messages();
        let _ = rec.summary();
    }
    let _ = nfslam_record::recover::recover(path, &tmp("recovered.mcap"));
    (LARGEST.load(Ordering::SeqCst), opened)
}

/// Offset of the first occurrence of `needle` in `hay` at or after `from`.
fn find(hay: &[u8], needle: &[u8], from: usize) -> usize {
    from + hay[from..]
        .windows(needle.len())
        .position(|w| w == needle)
        .expect("needle in file")
}

/// Sets the u32 length prefix of the string `s` (first found at or after `from`) to [`HUGE`].
fn claim_huge(bytes: &mut [u8], s: &[u8], from: usize) -> usize {
    let mut prefixed = (s.len() as u32).to_le_bytes().to_vec();
    prefixed.extend_from_slice(s);
    let at = find(bytes, &prefixed, from);
    bytes[at..at + 4].copy_from_slice(&HUGE.to_le_bytes());
    at
}

/// A small real recording (one message per topic), chunks compressed or not.
fn recording(name: &str, compress: bool) -> Vec<u8> {
    let path = tmp(name);
    let opts = WriterOptions {
        compress,
        foxglove: false,
        ..WriterOptions::default()
    };
    let mut w = RecordingWriter::create_with(&path, &Default::default(), &opts).unwrap();
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let header = common::header(&mut fbb, "mapper", 0, 0, &[]);
    let service = fbb.create_string("mapper");
    let root = Health::create(
        &mut fbb,
        &HealthArgs {
            header: Some(header),
            service: Some(service),
            ..Default::default()
        },
    );
    fbb.finish(root, None);
    w.write(HealthTopic::INFO, fbb.finished_data()).unwrap();
    w.finish().unwrap();
    std::fs::read(&path).unwrap()
}

/// The top-level records of an MCAP file: (opcode, offset, body length).
fn records(bytes: &[u8]) -> Vec<(u8, usize, usize)> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        out.push((bytes[at], at, len));
        if bytes[at] == 0x02 {
            break;
        }
        at += 9 + len;
    }
    out
}

fn assert_under_limit(case: &str, largest: usize) {
    assert!(
        largest as u64 <= MAX_CHUNK_BYTES,
        "{case}: an allocation of {largest} bytes was requested (limit {MAX_CHUNK_BYTES})"
    );
}

#[test]
fn crafted_length_prefixes_never_allocate_beyond_the_limit() {
    // 1. The fuzz finding: an unfinished file whose metadata record (byte 44) holds a value
    //    claiming HUGE bytes.
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/regressions/mcap_reader/metadata-string-4gib-oom");
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(
        &bytes[44 + 9 + 4 + 10 + 4 + 4 + 6..][..4],
        &HUGE.to_le_bytes()
    );
    let (largest, opened) = largest_allocation_reading(&path);
    assert_under_limit("fuzz finding", largest);
    let Err(e) = opened else {
        panic!("the crafted file is refused")
    };
    let msg = e.to_string();
    assert!(matches!(e, RecordError::Corrupt { .. }), "{msg}");
    assert!(
        msg.contains(&path.display().to_string())
            && msg.contains("at byte 44")
            && msg.contains(&HUGE.to_string()),
        "{msg}"
    );

    // 2. A finished file whose summary section's metadata index names `nfslam.run` with a
    //    HUGE length.
    let mut bytes = recording("summary.mcap", true);
    let summary_start = {
        let footer = bytes.len() - 37;
        assert_eq!(bytes[footer], 0x02, "footer");
        u64::from_le_bytes(bytes[footer + 9..footer + 17].try_into().unwrap()) as usize
    };
    let at = claim_huge(&mut bytes, b"nfslam.run", summary_start);
    let path = tmp("summary-patched.mcap");
    std::fs::write(&path, &bytes).unwrap();
    let (largest, opened) = largest_allocation_reading(&path);
    assert_under_limit("summary section", largest);
    let Err(e) = opened else {
        panic!("the crafted summary is refused")
    };
    let msg = e.to_string();
    assert!(
        msg.contains(&path.display().to_string())
            && msg.contains("summary record at byte")
            && msg.contains(&HUGE.to_string()),
        "at {at}: {msg}"
    );

    // 3. An unfinished file (cut after its first chunk) whose chunk holds a channel record
    //    with a metadata key claiming HUGE bytes; the chunk's CRC is zeroed (= not checked)
    //    so that the records reach the parser.
    let mut bytes = recording("chunk.mcap", false);
    let (_, chunk_at, chunk_len) = *records(&bytes)
        .iter()
        .find(|r| r.0 == 0x06)
        .expect("a chunk");
    bytes[chunk_at + 9 + 24..chunk_at + 9 + 28].copy_from_slice(&[0; 4]);
    claim_huge(&mut bytes, b"nfslam.topic_id", chunk_at);
    bytes.truncate(chunk_at + 9 + chunk_len);
    let path = tmp("chunk-patched.mcap");
    std::fs::write(&path, &bytes).unwrap();
    let (largest, opened) = largest_allocation_reading(&path);
    assert_under_limit("record inside a chunk", largest);
    // The damaged chunk is the last of an unfinished file: it is dropped with a warning, or
    // the open fails (no run metadata left); either names the chunk.
    let msg = match opened {
        Ok(rec) => rec.warnings().join("\n"),
        Err(e) => e.to_string(),
    };
    assert!(
        msg.contains(&format!("byte {chunk_at}")) && msg.contains(&HUGE.to_string()),
        "{msg}"
    );
}
