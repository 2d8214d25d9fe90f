//! Bounds of the length-prefixed fields of an MCAP record, checked before the `mcap` crate
//! parses it.
//!
//! `mcap` (0.26, through `binrw`) reserves a string's claimed length before it reads the
//! string, so a record whose string claims 4 GiB makes it allocate 4 GiB before it finds the
//! record too short (a fuzz finding: `fuzz/regressions/mcap_reader/`). Here every string,
//! map and byte array of every record type the format defines is checked against what is
//! left of the record's own body; only a record that passes is handed to
//! [`mcap::parse_record`] ([`parse_record`]). Trailing bytes after the known fields are
//! allowed (the format may grow fields), as `mcap` allows them.

use mcap::records::{Record, op};

/// A cursor over one record body that refuses to read past its end.
struct Fields<'a> {
    record: &'static str,
    body: &'a [u8],
    at: usize,
    /// Where the innermost enclosing field (the record, or a map) ends.
    end: usize,
}

impl Fields<'_> {
    fn left(&self) -> usize {
        self.end - self.at
    }

    fn skip(&mut self, n: u64, field: &str) -> Result<(), String> {
        let left = self.left();
        if n > left as u64 {
            let of = if self.end == self.body.len() {
                format!("the record's {} bytes", self.body.len())
            } else {
                "the enclosing map".to_string()
            };
            return Err(format!(
                "{} record: {field} needs {n} bytes, but only {left} of {of} remain",
                self.record
            ));
        }
        self.at += n as usize;
        Ok(())
    }

    fn uint(&mut self, size: usize, field: &str) -> Result<u64, String> {
        let start = self.at;
        self.skip(size as u64, field)?;
        let mut le = [0u8; 8];
        le[..size].copy_from_slice(&self.body[start..start + size]);
        Ok(u64::from_le_bytes(le))
    }

    /// A length-prefixed (u32) byte string.
    fn string(&mut self, field: &str) -> Result<(), String> {
        let n = self.uint(4, &format!("the length of {field}"))?;
        self.skip(n, &format!("{field} (a string of {n} bytes)"))
    }

    /// A u32-prefixed byte array.
    fn bytes32(&mut self, field: &str) -> Result<(), String> {
        let n = self.uint(4, &format!("the length of {field}"))?;
        self.skip(n, &format!("{field} ({n} bytes)"))
    }

    /// A map (or array) whose u32 prefix counts bytes; `entry` checks one entry. The entries
    /// must end exactly where the prefix says.
    fn map(
        &mut self,
        field: &str,
        mut entry: impl FnMut(&mut Self) -> Result<(), String>,
    ) -> Result<(), String> {
        let n = self.uint(4, &format!("the length of {field}"))?;
        let start = self.at;
        self.skip(n, &format!("{field} ({n} bytes)"))?;
        // Entries are read within the map's bytes only.
        let outer = std::mem::replace(&mut self.end, self.at);
        self.at = start;
        while self.at < self.end {
            entry(self).map_err(|e| format!("{e} (inside {field})"))?;
        }
        self.end = outer;
        Ok(())
    }

    fn string_map(&mut self, field: &str) -> Result<(), String> {
        self.map(field, |f| {
            f.string("a key")?;
            f.string("a value")
        })
    }

    /// A map or array of fixed-size entries.
    fn fixed_map(&mut self, field: &str, entry: u64) -> Result<(), String> {
        self.map(field, |f| f.skip(entry, "an entry"))
    }
}

/// Checks every length-prefixed field of a record body (without its opcode and length
/// prefix) against the body's length. Unknown opcodes pass (`mcap` keeps them as bytes).
pub(crate) fn check_record(opcode: u8, body: &[u8]) -> Result<(), String> {
    let name = match opcode {
        op::HEADER => "header",
        op::FOOTER => "footer",
        op::SCHEMA => "schema",
        op::CHANNEL => "channel",
        op::MESSAGE => "message",
        op::CHUNK => "chunk",
        op::MESSAGE_INDEX => "message index",
        op::CHUNK_INDEX => "chunk index",
        op::ATTACHMENT => "attachment",
        op::ATTACHMENT_INDEX => "attachment index",
        op::STATISTICS => "statistics",
        op::METADATA => "metadata",
        op::METADATA_INDEX => "metadata index",
        op::SUMMARY_OFFSET => "summary offset",
        op::DATA_END => "data end",
        _ => return Ok(()),
    };
    let mut f = Fields {
        record: name,
        body,
        at: 0,
        end: body.len(),
    };
    match opcode {
        op::HEADER => {
            f.string("the profile")?;
            f.string("the library")?;
        }
        op::FOOTER => f.skip(8 + 8 + 4, "the summary start, offset start and CRC")?,
        op::SCHEMA => {
            f.skip(2, "the id")?;
            f.string("the name")?;
            f.string("the encoding")?;
            f.bytes32("the schema data")?;
        }
        op::CHANNEL => {
            f.skip(2 + 2, "the id and schema id")?;
            f.string("the topic")?;
            f.string("the message encoding")?;
            f.string_map("the metadata")?;
        }
        op::MESSAGE => f.skip(2 + 4 + 8 + 8, "the message header")?,
        op::CHUNK => {
            f.skip(8 + 8 + 8 + 4, "the times, uncompressed size and CRC")?;
            f.string("the compression")?;
            let n = f.uint(8, "the compressed size")?;
            f.skip(n, &format!("the compressed records ({n} bytes)"))?;
        }
        op::MESSAGE_INDEX => {
            f.skip(2, "the channel id")?;
            f.fixed_map("the index entries", 16)?;
        }
        op::CHUNK_INDEX => {
            f.skip(8 + 8 + 8 + 8, "the times, chunk offset and length")?;
            f.fixed_map("the message index offsets", 2 + 8)?;
            f.skip(8, "the message index length")?;
            f.string("the compression")?;
            f.skip(8 + 8, "the compressed and uncompressed sizes")?;
        }
        op::ATTACHMENT => {
            f.skip(8 + 8, "the log and create times")?;
            f.string("the name")?;
            f.string("the media type")?;
            let n = f.uint(8, "the data length")?;
            f.skip(n, &format!("the data ({n} bytes)"))?;
            f.skip(4, "the CRC")?;
        }
        op::ATTACHMENT_INDEX => {
            f.skip(8 * 5, "the offset, length, times and data size")?;
            f.string("the name")?;
            f.string("the media type")?;
        }
        op::STATISTICS => {
            f.skip(8 + 2 + 4 * 4 + 8 + 8, "the counts and times")?;
            f.fixed_map("the channel message counts", 2 + 8)?;
        }
        op::METADATA => {
            f.string("the name")?;
            f.string_map("the metadata")?;
        }
        op::METADATA_INDEX => {
            f.skip(8 + 8, "the offset and length")?;
            f.string("the name")?;
        }
        op::SUMMARY_OFFSET => f.skip(1 + 8 + 8, "the group opcode, start and length")?,
        op::DATA_END => f.skip(4, "the data section CRC")?,
        _ => unreachable!("opcode matched above"),
    }
    Ok(())
}

/// [`mcap::parse_record`] of a record whose fields passed [`check_record`].
pub(crate) fn parse_record(opcode: u8, body: &[u8]) -> Result<Record<'_>, String> {
    check_record(opcode, body)?;
    mcap::parse_record(opcode, body).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn string(s: &[u8]) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s);
        v
    }

    fn metadata(name: &[u8], pairs: &[(&[u8], &[u8])]) -> Vec<u8> {
        let mut map = Vec::new();
        for (k, v) in pairs {
            map.extend(string(k));
            map.extend(string(v));
        }
        let mut body = string(name);
        body.extend((map.len() as u32).to_le_bytes());
        body.extend(map);
        body
    }

    #[test]
    fn a_well_formed_record_passes_and_parses() {
        let body = metadata(b"nfslam.run", &[(b"source", b"kitti"), (b"config", b"")]);
        match parse_record(op::METADATA, &body).expect("well formed") {
            Record::Metadata(m) => {
                assert_eq!(m.name, "nfslam.run");
                assert_eq!(m.metadata["source"], "kitti");
                assert_eq!(m.metadata["config"], "");
            }
            other => panic!("parsed as {other:?}"),
        }
    }

    #[test]
    fn a_string_longer_than_its_record_is_refused_by_name() {
        let mut body = metadata(b"nfslam.run", &[(b"source", b"kitti")]);
        // The value's length (after name, map length, key) claims 4 227 858 179 bytes.
        let at = 4 + 10 + 4 + 4 + 6;
        body[at..at + 4].copy_from_slice(&4_227_858_179u32.to_le_bytes());
        let e = check_record(op::METADATA, &body).unwrap_err();
        assert!(
            e.contains("metadata record") && e.contains("4227858179") && e.contains("a value"),
            "{e}"
        );
    }

    #[test]
    fn map_entries_that_overrun_the_map_length_are_refused() {
        let mut body = metadata(b"m", &[(b"k", b"v")]);
        // Map length 1 byte: the first key already runs past it.
        let at = 4 + 1;
        body[at..at + 4].copy_from_slice(&1u32.to_le_bytes());
        body.extend(b"padding bytes after the map");
        let e = check_record(op::METADATA, &body).unwrap_err();
        assert!(e.contains("inside the metadata"), "{e}");
    }

    #[test]
    fn an_attachment_without_room_for_its_crc_is_refused() {
        // `mcap::parse_record` slices `body[header..len - 4]`, which panics when the CRC is
        // missing; the check refuses it first.
        let mut body = vec![0u8; 16];
        body.extend(string(b"a"));
        body.extend(string(b"b"));
        body.extend(0u64.to_le_bytes());
        body.extend([0u8; 2]);
        let e = check_record(op::ATTACHMENT, &body).unwrap_err();
        assert!(e.contains("the CRC"), "{e}");
        body.extend([0u8; 2]);
        check_record(op::ATTACHMENT, &body).expect("room for the CRC");
    }

    #[test]
    fn truncated_fixed_fields_and_unknown_opcodes() {
        assert!(check_record(op::MESSAGE, &[0u8; 21]).is_err());
        check_record(op::MESSAGE, &[0u8; 22]).expect("an empty message");
        check_record(0x80, &[1, 2, 3]).expect("unknown opcodes are opaque");
        let mut chunk = vec![0u8; 28];
        chunk.extend(string(b"zstd"));
        chunk.extend(100u64.to_le_bytes());
        chunk.extend([0u8; 99]);
        assert!(
            check_record(op::CHUNK, &chunk)
                .unwrap_err()
                .contains("compressed records")
        );
    }
}
