//! Length fields of MCAP records checked against the record that holds them, before the
//! `mcap` crate parses it.
//!
//! mcap 0.25 reads every string and byte array of a record by its u32/u64 length prefix
//! and reserves that many bytes before it reads them (binrw's `count`), whatever the
//! record's own length: a 14 KB file whose channel topic claims 543 MB made the reader
//! allocate 543 MB (found by `scripts/fuzz.sh`, target `mcap`; the input is
//! `tests/data/fuzz/mcap/`). The summary reader parses the summary's records the same
//! way, and the chunk reader loads a chunk header of `36 + compression length` bytes.
//!
//! So: [`fields`] walks the length-prefixed fields of one record body (the layouts of
//! the MCAP specification) and says which one does not fit; [`walk`] does that for every
//! top-level record of a file (chunk headers and attachments read in part, message and
//! chunk bodies skipped) and checks that the footer's summary offsets point at records.

use std::io::{Read, Seek, SeekFrom};

use mcap::records::op;

/// Walks one entry of a map.
type Entry = fn(&mut Fields<'_>) -> Result<(), String>;

/// A cursor over one record body that checks every length against what is left.
struct Fields<'a> {
    b: &'a [u8],
    at: usize,
}

impl Fields<'_> {
    fn left(&self) -> usize {
        self.b.len() - self.at
    }

    fn skip(&mut self, n: u64, what: &str) -> Result<(), String> {
        let left = self.left();
        match usize::try_from(n) {
            Ok(n) if n <= left => {
                self.at += n;
                Ok(())
            }
            _ => Err(format!(
                "{what} claims {n} bytes, {left} are left in the record"
            )),
        }
    }

    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let at = self.at;
        self.skip(4, what)?;
        let mut le = [0u8; 4];
        le.copy_from_slice(&self.b[at..at + 4]);
        Ok(u32::from_le_bytes(le))
    }

    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let at = self.at;
        self.skip(8, what)?;
        let mut le = [0u8; 8];
        le.copy_from_slice(&self.b[at..at + 8]);
        Ok(u64::from_le_bytes(le))
    }

    /// A string or byte array with a u32 length prefix.
    fn prefixed32(&mut self, what: &str) -> Result<(), String> {
        let n = self.u32(what)?;
        self.skip(u64::from(n), what)
    }

    fn prefixed64(&mut self, what: &str) -> Result<(), String> {
        let n = self.u64(what)?;
        self.skip(n, what)
    }

    /// A map or array with a u32 byte-length prefix; `entry` walks one entry of it.
    fn sized(&mut self, what: &str, entry: Option<Entry>) -> Result<(), String> {
        let n = self.u32(what)?;
        let start = self.at;
        self.skip(u64::from(n), what)?;
        if let Some(entry) = entry {
            let mut sub = Fields {
                b: &self.b[..self.at],
                at: start,
            };
            while sub.left() > 0 {
                entry(&mut sub).map_err(|e| format!("{what}: {e}"))?;
            }
        }
        Ok(())
    }
}

fn string_pair(f: &mut Fields<'_>) -> Result<(), String> {
    f.prefixed32("a key")?;
    f.prefixed32("a value")
}

/// Check the length-prefixed fields of one record body. `Ok` means every length fits
/// inside the body (the record may still be invalid in other ways: the parser says).
pub fn fields(opcode: u8, body: &[u8]) -> Result<(), String> {
    let mut f = Fields { b: body, at: 0 };
    let r = match opcode {
        op::HEADER => f
            .prefixed32("the profile")
            .and_then(|_| f.prefixed32("the library")),
        op::SCHEMA => f
            .skip(2, "the id")
            .and_then(|_| f.prefixed32("the name"))
            .and_then(|_| f.prefixed32("the encoding"))
            .and_then(|_| f.prefixed32("the data")),
        op::CHANNEL => f
            .skip(4, "the ids")
            .and_then(|_| f.prefixed32("the topic"))
            .and_then(|_| f.prefixed32("the message encoding"))
            .and_then(|_| f.sized("the metadata", Some(string_pair))),
        op::CHUNK => f
            .skip(28, "the chunk header")
            .and_then(|_| f.prefixed32("the compression"))
            .and_then(|_| f.prefixed64("the records")),
        op::MESSAGE_INDEX => f
            .skip(2, "the channel id")
            .and_then(|_| f.sized("the index entries", None)),
        op::CHUNK_INDEX => f
            .skip(32, "the chunk index header")
            .and_then(|_| f.sized("the message index offsets", None))
            .and_then(|_| f.skip(8, "the message index length"))
            .and_then(|_| f.prefixed32("the compression")),
        op::ATTACHMENT => f
            .skip(16, "the times")
            .and_then(|_| f.prefixed32("the name"))
            .and_then(|_| f.prefixed32("the media type"))
            .and_then(|_| f.prefixed64("the data")),
        op::ATTACHMENT_INDEX => f
            .skip(40, "the attachment index header")
            .and_then(|_| f.prefixed32("the name"))
            .and_then(|_| f.prefixed32("the media type")),
        op::STATISTICS => f
            .skip(42, "the counts")
            .and_then(|_| f.sized("the channel message counts", None)),
        op::METADATA => f
            .prefixed32("the name")
            .and_then(|_| f.sized("the metadata", Some(string_pair))),
        op::METADATA_INDEX => f
            .skip(16, "the offset and length")
            .and_then(|_| f.prefixed32("the name")),
        // Messages (the rest is data), the footer, summary offsets, data end: no lengths.
        _ => Ok(()),
    };
    r.map_err(|e| format!("record (opcode {opcode:#04x}): {e}"))
}

/// The records inside an uncompressed chunk: each opcode and length fits in what is left.
fn chunk_framing(records: &[u8]) -> Result<(), String> {
    let mut f = Fields { b: records, at: 0 };
    while f.left() > 0 {
        f.skip(1, "an inner record's opcode")
            .and_then(|_| f.prefixed64("an inner record"))
            .map_err(|e| format!("record (opcode {:#04x}): {e}", op::CHUNK))?;
    }
    Ok(())
}

/// A compressed chunk's records decode to exactly `want` bytes (at most `limit` decoded).
/// Compressions the reader does not know are left to it (it names them).
fn chunk_decodes(name: &[u8], data: &[u8], want: u64, limit: u64) -> Result<(), String> {
    use std::io::Read as _;
    if want > limit {
        return Ok(()); // the reader refuses it before allocating, and says so
    }
    let cap = want.saturating_add(1);
    let mut out = Vec::new();
    let got = match name {
        b"zstd" => {
            zstd::stream::read::Decoder::new(data).and_then(|d| d.take(cap).read_to_end(&mut out))
        }
        b"lz4" => lz4_flex::frame::FrameDecoder::new(data)
            .take(cap)
            .read_to_end(&mut out),
        _ => return Ok(()),
    };
    let what = String::from_utf8_lossy(name);
    match got.map(|n| n as u64) {
        // The records inside must be framed within it too: the reader's decompression
        // loop asks for a record's full length and spins when the chunk cannot give it.
        Ok(n) if n == want => chunk_framing(&out),
        Ok(n) if n > want => Err(format!(
            "record (opcode {:#04x}): the {what} data decodes to more than the {want} bytes the chunk states",
            op::CHUNK
        )),
        Ok(n) => Err(format!(
            "record (opcode {:#04x}): the {what} data decodes to {n} bytes, the chunk states {want}",
            op::CHUNK
        )),
        Err(e) => Err(format!(
            "record (opcode {:#04x}): the {what} data does not decode: {e}",
            op::CHUNK
        )),
    }
}

/// What [`walk`] found in a file's top-level records.
#[derive(Debug, Default)]
pub struct Walk {
    /// Where the first record with a field that does not fit starts (the reader is fed
    /// only the bytes before it), and why; `None` when every record fits.
    pub bad: Option<(u64, String)>,
    /// The footer's summary offsets point at record starts (or are 0), and no record
    /// before the footer is damaged: the summary reader may run.
    pub summary_ok: bool,
}

/// The most bytes of one top-level record read into memory to check it: the same bound
/// as the stream's record length limit, and never more than the file holds.
fn body<R: Read>(r: &mut R, len: u64, limit: u64) -> std::io::Result<Option<Vec<u8>>> {
    if len > limit {
        return Ok(None);
    }
    let mut b = Vec::new();
    r.take(len).read_to_end(&mut b)?;
    Ok((b.len() as u64 == len).then_some(b))
}

/// Walk the top-level records of an MCAP file of `file_len` bytes. Truncation and
/// records longer than `limit` end the walk quietly (the stream reports them).
pub fn walk<R: Read + Seek>(r: &mut R, file_len: u64, limit: u64) -> std::io::Result<Walk> {
    let mut out = Walk::default();
    let mut starts = std::collections::BTreeSet::new();
    let mut pos: u64 = 8; // the magic
    let mut footer = None;
    r.seek(SeekFrom::Start(pos))?;
    loop {
        let mut head = [0u8; 9];
        if file_len.saturating_sub(pos) < 9 || r.read_exact(&mut head).is_err() {
            break;
        }
        let opcode = head[0];
        let mut le = [0u8; 8];
        le.copy_from_slice(&head[1..]);
        let len = u64::from_le_bytes(le);
        let body_start = pos + 9;
        // A record past the end of the file is truncation (the stream says), but a chunk
        // is still checked as far as the file holds it: the reader decompresses what is
        // there (a chunk stating 8,224 bytes of zstd in 0 hung it, in a cut file).
        let end = body_start.saturating_add(len);
        let fits = end <= file_len;
        if !fits && opcode != op::CHUNK {
            break;
        }
        starts.insert(pos);
        let checked = match opcode {
            op::MESSAGE => Ok(()),
            op::CHUNK => {
                // The header only: 28 fixed bytes, the compression, the records' length.
                let mut h = [0u8; 32];
                if body_start + 32 > file_len {
                    break;
                }
                if len < 32 {
                    Err(format!(
                        "record (opcode {opcode:#04x}): a chunk of {len} bytes"
                    ))
                } else {
                    r.read_exact(&mut h)?;
                    let mut c = [0u8; 4];
                    c.copy_from_slice(&h[28..32]);
                    let clen = u64::from(u32::from_le_bytes(c));
                    if clen.saturating_add(40) > len {
                        Err(format!(
                            "record (opcode {opcode:#04x}): the compression claims {clen} bytes, {} are left in the record",
                            len - 32
                        ))
                    } else if body_start + 40 + clen > file_len {
                        break;
                    } else {
                        r.seek(SeekFrom::Current(clen as i64))?;
                        let mut n = [0u8; 8];
                        r.read_exact(&mut n)?;
                        let rec = u64::from_le_bytes(n);
                        let left = len - 40 - clen;
                        if rec > left {
                            Err(format!(
                                "record (opcode {opcode:#04x}): the records claim {rec} bytes, {left} are left in the record"
                            ))
                        } else if clen > 0 && rec <= limit {
                            // A compressed chunk: mcap 0.25's reader loops forever when the
                            // data runs out before the stated uncompressed size (found by
                            // the fuzzer: a 6 KB file hung it). Decode it once here.
                            let mut name = vec![0u8; clen as usize];
                            r.seek(SeekFrom::Start(pos + 9 + 32))?;
                            r.read_exact(&mut name)?;
                            r.seek(SeekFrom::Current(8))?;
                            let mut size = [0u8; 8];
                            size.copy_from_slice(&h[16..24]);
                            let want = u64::from_le_bytes(size);
                            match body(r, rec, limit)? {
                                Some(b) => chunk_decodes(&name, &b, want, limit),
                                None => break,
                            }
                        } else if clen == 0 && rec <= limit {
                            // An uncompressed chunk: the reader subtracts each inner
                            // record's length from what the chunk has left, unchecked
                            // (an overflow panic in debug builds: found by the fuzzer).
                            match body(r, rec, limit)? {
                                Some(b) => chunk_framing(&b),
                                None => break,
                            }
                        } else {
                            Ok(())
                        }
                    }
                }
            }
            op::ATTACHMENT => {
                // Everything but the data: read up to the data's length prefix.
                let want = len.min(limit).min(1 << 20);
                match body(r, want, limit)? {
                    Some(b) => {
                        let mut f = Fields { b: &b, at: 0 };
                        f.skip(16, "the times")
                            .and_then(|_| f.prefixed32("the name"))
                            .and_then(|_| f.prefixed32("the media type"))
                            .and_then(|_| f.u64("the data length"))
                            .and_then(|n| {
                                let left = len - f.at as u64;
                                if n > left {
                                    Err(format!(
                                        "the data claims {n} bytes, {left} are left in the record"
                                    ))
                                } else {
                                    Ok(())
                                }
                            })
                            .map_err(|e| format!("record (opcode {opcode:#04x}): {e}"))
                    }
                    None => break,
                }
            }
            _ => match body(r, len, limit)? {
                Some(b) => {
                    if opcode == op::FOOTER && b.len() >= 16 {
                        let mut a = [0u8; 8];
                        a.copy_from_slice(&b[..8]);
                        let mut o = [0u8; 8];
                        o.copy_from_slice(&b[8..16]);
                        footer = Some((u64::from_le_bytes(a), u64::from_le_bytes(o)));
                    }
                    fields(opcode, &b)
                }
                None => break,
            },
        };
        if let Err(e) = checked {
            out.bad = Some((pos, e));
            return Ok(out);
        }
        if !fits {
            break;
        }
        pos = end;
        r.seek(SeekFrom::Start(pos))?;
    }
    out.summary_ok = match footer {
        Some((summary, offsets)) => [summary, offsets]
            .iter()
            .all(|&o| o == 0 || starts.contains(&o)),
        None => false,
    };
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn channel(topic_len: u32, topic: &[u8]) -> Vec<u8> {
        let mut b = vec![1, 0, 1, 0];
        b.extend_from_slice(&topic_len.to_le_bytes());
        b.extend_from_slice(topic);
        b.extend_from_slice(&3u32.to_le_bytes());
        b.extend_from_slice(b"cdr");
        b.extend_from_slice(&0u32.to_le_bytes()); // empty metadata
        b
    }

    #[test]
    fn a_length_past_its_record_is_named_and_a_fitting_one_passes() {
        assert_eq!(fields(op::CHANNEL, &channel(2, b"/a")), Ok(()));
        let e = fields(op::CHANNEL, &channel(543_519_865, b"/a")).unwrap_err();
        assert_eq!(
            e,
            "record (opcode 0x04): the topic claims 543519865 bytes, 13 are left in the record"
        );
        // A metadata map whose entry's key runs past the map's own byte length.
        let mut b = channel(2, b"/a");
        b.truncate(b.len() - 4);
        b.extend_from_slice(&8u32.to_le_bytes());
        b.extend_from_slice(&100u32.to_le_bytes());
        b.extend_from_slice(b"abcd");
        let e = fields(op::CHANNEL, &b).unwrap_err();
        assert!(
            e.contains("the metadata: a key claims 100 bytes, 4 are left"),
            "{e}"
        );
        // Messages carry no lengths; a short fixed header is the parser's to refuse.
        assert_eq!(fields(op::MESSAGE, &[0; 3]), Ok(()));
    }
}
