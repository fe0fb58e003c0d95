//! ROS 1 bags (format 2.0), read linearly one record at a time: chunks (none, bz2, lz4)
//! are decompressed one at a time, connection records give each topic's type and full
//! definition, and the chunk-info records of the index say how many messages each
//! connection should have. A chunk that cannot be decompressed loses only its own
//! messages; a file cut short keeps everything before the cut.

use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use crate::msgdef::ros2_type_name;
use crate::{Connection, Flow, LogError, MsgEncoding, RawMessage, ReadReport};

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
const OP_MSG: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

type Fields<'a> = Vec<(&'a str, &'a [u8])>;

fn parse_header(buf: &[u8]) -> Result<Fields<'_>, String> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < buf.len() {
        if buf.len() - i < 4 {
            return Err("header field length cut off".into());
        }
        let n = u32::from_le_bytes(buf[i..i + 4].try_into().expect("4 bytes")) as usize;
        i += 4;
        if n > buf.len() - i {
            return Err(format!("header field of {n} bytes exceeds the header"));
        }
        let field = &buf[i..i + n];
        i += n;
        let eq = field
            .iter()
            .position(|&b| b == b'=')
            .ok_or("header field without `=`")?;
        let name = std::str::from_utf8(&field[..eq]).map_err(|_| "header field name not UTF-8")?;
        out.push((name, &field[eq + 1..]));
    }
    Ok(out)
}

fn get<'a>(f: &Fields<'a>, name: &str) -> Option<&'a [u8]> {
    f.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
}

fn get_u32(f: &Fields<'_>, name: &str) -> Option<u32> {
    get(f, name)
        .and_then(|v| v.try_into().ok())
        .map(u32::from_le_bytes)
}

fn get_u64(f: &Fields<'_>, name: &str) -> Option<u64> {
    get(f, name)
        .and_then(|v| v.try_into().ok())
        .map(u64::from_le_bytes)
}

fn get_str<'a>(f: &Fields<'a>, name: &str) -> Option<&'a str> {
    get(f, name).and_then(|v| std::str::from_utf8(v).ok())
}

/// ROS time packed as (u32 sec, u32 nsec) little endian.
fn get_time_ns(f: &Fields<'_>, name: &str) -> Option<u64> {
    let v = get(f, name)?;
    if v.len() != 8 {
        return None;
    }
    let sec = u32::from_le_bytes(v[..4].try_into().ok()?) as u64;
    let ns = u32::from_le_bytes(v[4..].try_into().ok()?) as u64;
    Some(sec * 1_000_000_000 + ns)
}

/// A record inside a chunk: header bytes, data bytes, bytes used.
type InnerRecord<'a> = (&'a [u8], &'a [u8], usize);

/// Read one record from a byte slice.
fn record_in(buf: &[u8]) -> Result<Option<InnerRecord<'_>>, String> {
    if buf.is_empty() {
        return Ok(None);
    }
    let rd = |at: usize| -> Result<usize, String> {
        buf.get(at..at + 4)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize)
            .ok_or_else(|| "record cut off".to_string())
    };
    let hl = rd(0)?;
    let h = buf.get(4..4 + hl).ok_or("record header cut off")?;
    let dl = rd(4 + hl)?;
    let d = buf.get(8 + hl..8 + hl + dl).ok_or("record data cut off")?;
    Ok(Some((h, d, 8 + hl + dl)))
}

struct State<'c> {
    conns: HashMap<u32, Connection>,
    orphans: BTreeMap<u32, u64>,
    expected_by_conn: BTreeMap<u32, u64>,
    on_connection: &'c mut dyn FnMut(&Connection),
}

impl State<'_> {
    fn connection(&mut self, path: &Path, h: &Fields<'_>, data: &[u8], report: &mut ReadReport) {
        let (Some(id), Some(topic)) = (get_u32(h, "conn"), get_str(h, "topic")) else {
            report.problems.push(format!(
                "{}: a connection record without conn/topic",
                path.display()
            ));
            return;
        };
        if self.conns.contains_key(&id) {
            return;
        }
        let d = match parse_header(data) {
            Ok(d) => d,
            Err(e) => {
                report.problems.push(format!(
                    "{}: connection {id} ({topic}): {e}",
                    path.display()
                ));
                return;
            }
        };
        let msgtype = get_str(&d, "type").unwrap_or_default();
        let conn = Connection {
            id,
            topic: topic.to_string(),
            msgtype: ros2_type_name(msgtype),
            encoding: MsgEncoding::Ros1,
            definition: get_str(&d, "message_definition").map(str::to_string),
        };
        report.declare(&conn);
        (self.on_connection)(&conn);
        self.conns.insert(id, conn);
    }
}

/// One outer record read from the file. `complete` is false when the file ends inside it
/// (then `data` holds what there is).
struct OuterRecord {
    header: Vec<u8>,
    data: Vec<u8>,
    complete: bool,
}

fn read_record(
    f: &mut (impl Read + Seek),
    pos: u64,
    len: u64,
) -> std::io::Result<Option<OuterRecord>> {
    let mut len4 = [0u8; 4];
    match read_full(f, &mut len4)? {
        0 => return Ok(None),
        4 => {}
        _ => {
            return Ok(Some(OuterRecord {
                header: Vec::new(),
                data: Vec::new(),
                complete: false,
            }));
        }
    }
    let hl = u32::from_le_bytes(len4) as u64;
    if hl > len.saturating_sub(pos + 4) {
        return Ok(Some(OuterRecord {
            header: Vec::new(),
            data: Vec::new(),
            complete: false,
        }));
    }
    let mut header = vec![0u8; hl as usize];
    f.read_exact(&mut header)?;
    if read_full(f, &mut len4)? < 4 {
        return Ok(Some(OuterRecord {
            header,
            data: Vec::new(),
            complete: false,
        }));
    }
    let dl = u32::from_le_bytes(len4) as u64;
    let avail = len.saturating_sub(pos + 8 + hl);
    let mut data = vec![0u8; dl.min(avail) as usize];
    let got = read_full(f, &mut data)?;
    data.truncate(got);
    Ok(Some(OuterRecord {
        header,
        data,
        complete: got as u64 == dl,
    }))
}

pub fn read(
    path: &Path,
    on_connection: &mut dyn FnMut(&Connection),
    on_message: &mut dyn FnMut(&Connection, RawMessage<'_>) -> Flow,
) -> Result<ReadReport, LogError> {
    let io = |e| LogError::io(path, e);
    let mut f = std::io::BufReader::new(std::fs::File::open(path).map_err(io)?);
    let len = std::fs::metadata(path).map_err(io)?.len();
    let mut report = ReadReport {
        format: "rosbag1".into(),
        files: vec![path.display().to_string()],
        ..Default::default()
    };
    let mut magic = [0u8; 13];
    if f.read_exact(&mut magic).is_err() || magic != MAGIC {
        return Err(LogError::container(path, "not a ROS 1 bag (format 2.0)"));
    }
    let mut st = State {
        conns: HashMap::new(),
        orphans: BTreeMap::new(),
        expected_by_conn: BTreeMap::new(),
        on_connection,
    };
    // The bag header says where the index (connections + chunk infos) starts. Read it
    // first, as rosbag does, so a damaged chunk cannot hide a connection.
    let mut index_pos: Option<u64> = None;
    let first = read_record(&mut f, MAGIC.len() as u64, len).map_err(io)?;
    let mut data_start = MAGIC.len() as u64;
    if let Some(rec) = &first
        && rec.complete
        && let Ok(h) = parse_header(&rec.header)
        && get(&h, "op").and_then(|v| v.first().copied()) == Some(OP_BAG_HEADER)
    {
        index_pos = get_u64(&h, "index_pos");
        report.chunks_expected = get_u32(&h, "chunk_count").map(u64::from);
        data_start += 8 + rec.header.len() as u64 + rec.data.len() as u64;
    }
    let mut saw_chunk_info = false;
    let index_ok = index_pos.is_some_and(|p| p >= data_start && p < len);
    if index_ok {
        let ip = index_pos.unwrap_or(0);
        f.seek(SeekFrom::Start(ip)).map_err(io)?;
        let mut pos = ip;
        while let Some(rec) = read_record(&mut f, pos, len).map_err(io)? {
            if !rec.complete {
                report.problems.push(format!(
                    "{}: the index ends in the middle of the record at byte {pos}",
                    path.display()
                ));
                break;
            }
            pos += 8 + rec.header.len() as u64 + rec.data.len() as u64;
            let Ok(h) = parse_header(&rec.header) else {
                report.problems.push(format!(
                    "{}: index record at byte {pos} does not parse",
                    path.display()
                ));
                break;
            };
            match get(&h, "op").and_then(|v| v.first().copied()) {
                Some(OP_CONNECTION) => st.connection(path, &h, &rec.data, &mut report),
                Some(OP_CHUNK_INFO) => {
                    saw_chunk_info = true;
                    for e in rec.data.chunks_exact(8) {
                        let c = u32::from_le_bytes(e[..4].try_into().expect("4 bytes"));
                        let n = u32::from_le_bytes(e[4..].try_into().expect("4 bytes")) as u64;
                        *st.expected_by_conn.entry(c).or_insert(0) += n;
                    }
                }
                _ => {}
            }
        }
    } else if let Some(ip) = index_pos
        && ip > len
    {
        report.truncated = true;
        report.problems.push(format!(
            "{}: the bag header puts the index at byte {ip}, past the end ({len}): the file was cut or not closed",
            path.display()
        ));
    }
    // The data section: chunks (and, in unchunked bags, bare messages).
    let data_end = if index_ok {
        index_pos.unwrap_or(len)
    } else {
        len
    };
    f.seek(SeekFrom::Start(data_start)).map_err(io)?;
    let mut pos = data_start;
    'records: while pos < data_end {
        let Some(rec) = read_record(&mut f, pos, len).map_err(io)? else {
            break;
        };
        let rec_pos = pos;
        pos += 8 + rec.header.len() as u64 + rec.data.len() as u64;
        if !rec.complete {
            report.truncated = true;
            report.problems.push(format!(
                "{}: the file ends in the middle of the record at byte {rec_pos} (file is {len} bytes): truncated",
                path.display()
            ));
        }
        let h = match parse_header(&rec.header) {
            Ok(h) => h,
            Err(e) => {
                report.problems.push(format!(
                    "{}: record at byte {rec_pos}: {e}; reading stopped",
                    path.display()
                ));
                report.truncated = true;
                break;
            }
        };
        match get(&h, "op").and_then(|v| v.first().copied()) {
            Some(OP_CONNECTION) if rec.complete => st.connection(path, &h, &rec.data, &mut report),
            Some(OP_MSG)
                if rec.complete
                    && message(path, &h, &rec.data, &mut st, &mut report, on_message)?
                        == Flow::Stop =>
            {
                return Ok(report);
            }
            Some(OP_CHUNK) => {
                let compression = get_str(&h, "compression").unwrap_or("");
                let size = get_u32(&h, "size").unwrap_or(0) as usize;
                // A cut uncompressed chunk still yields the records before the cut.
                let inner = if !rec.complete && compression == "none" {
                    Ok(rec.data)
                } else if !rec.complete {
                    Err("cut short by the end of the file".to_string())
                } else {
                    decompress(compression, &rec.data, size)
                };
                let inner = match inner {
                    Ok(b) => b,
                    Err(e) => {
                        report.problems.push(format!(
                            "{}: chunk at byte {rec_pos} ({compression}): {e}; its messages are lost",
                            path.display()
                        ));
                        continue;
                    }
                };
                if rec.complete {
                    report.chunks_read += 1;
                }
                let mut at = 0;
                loop {
                    match record_in(&inner[at..]) {
                        Ok(None) => break,
                        Ok(Some((ih, id, used))) => {
                            at += used;
                            let ih = match parse_header(ih) {
                                Ok(h) => h,
                                Err(e) => {
                                    report.problems.push(format!(
                                        "{}: chunk at byte {rec_pos}: inner record: {e}; rest of chunk lost",
                                        path.display()
                                    ));
                                    break;
                                }
                            };
                            match get(&ih, "op").and_then(|v| v.first().copied()) {
                                Some(OP_CONNECTION) => st.connection(path, &ih, id, &mut report),
                                Some(OP_MSG)
                                    if message(
                                        path,
                                        &ih,
                                        id,
                                        &mut st,
                                        &mut report,
                                        on_message,
                                    )? == Flow::Stop =>
                                {
                                    break 'records;
                                }
                                _ => {}
                            }
                        }
                        Err(e) => {
                            if rec.complete {
                                report.problems.push(format!(
                                    "{}: chunk at byte {rec_pos}: {e} at offset {at} of {}; rest of chunk lost",
                                    path.display(),
                                    inner.len()
                                ));
                            }
                            break;
                        }
                    }
                }
            }
            _ => {}
        }
        if !rec.complete {
            break;
        }
    }
    if saw_chunk_info {
        for (c, n) in &st.expected_by_conn {
            if let Some(conn) = st.conns.get(c) {
                let s = report.topics.entry(conn.topic.clone()).or_default();
                *s.expected.get_or_insert(0) += n;
            }
        }
    } else if report.messages > 0 {
        report.problems.push(format!(
            "{}: no index (chunk info records): counts cannot be checked",
            path.display()
        ));
    }
    for (c, n) in &st.orphans {
        report.problems.push(format!(
            "{}: {n} messages on connection {c}, which is never declared (skipped)",
            path.display()
        ));
    }
    report.settle_expectations();
    Ok(report)
}

fn message(
    path: &Path,
    h: &Fields<'_>,
    data: &[u8],
    st: &mut State<'_>,
    report: &mut ReadReport,
    on_message: &mut dyn FnMut(&Connection, RawMessage<'_>) -> Flow,
) -> Result<Flow, LogError> {
    let (Some(c), Some(t)) = (get_u32(h, "conn"), get_time_ns(h, "time")) else {
        report.problems.push(format!(
            "{}: a message record without conn/time",
            path.display()
        ));
        return Ok(Flow::Continue);
    };
    let Some(conn) = st.conns.get(&c) else {
        *st.orphans.entry(c).or_insert(0) += 1;
        return Ok(Flow::Continue);
    };
    report.record(conn, t);
    Ok(on_message(
        conn,
        RawMessage {
            conn: c,
            log_time_ns: t,
            data,
        },
    ))
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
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

fn decompress(compression: &str, data: &[u8], size: usize) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(size.min(1 << 28));
    let limit = size as u64 + 1;
    let res = match compression {
        "none" => return Ok(data.to_vec()),
        "bz2" => bzip2::read::BzDecoder::new(data)
            .take(limit)
            .read_to_end(&mut out),
        "lz4" => lz4_flex::frame::FrameDecoder::new(data)
            .take(limit)
            .read_to_end(&mut out),
        other => return Err(format!("unknown chunk compression `{other}`")),
    };
    res.map_err(|e| format!("cannot be decompressed: {e}"))?;
    if out.len() != size {
        return Err(format!(
            "decompresses to {} bytes, the chunk header says {size}",
            out.len()
        ));
    }
    Ok(out)
}
