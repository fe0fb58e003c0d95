//! MCAP files, streamed record by record (one chunk in memory at a time) with the official
//! `mcap` crate's sans-io reader, plus the checks of `mcap doctor` that matter for
//! ingest: the summary's statistics against what was read, channels without schemas,
//! messages on undeclared channels, redefined ids, truncation and CRC failures.

use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Seek};
use std::path::Path;

use mcap::McapError;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};

use crate::mcapcheck;
use crate::msgdef::ros2_type_name;
use crate::{Connection, Flow, LogError, MsgEncoding, RawMessage, ReadReport};

/// Read the summary section (via the footer) if the file has one. Only after every
/// top-level record's length fields were found to fit and the footer's offsets point at
/// records ([`mcapcheck::walk`]): the summary reader allocates by those fields.
pub fn read_summary(path: &Path) -> Result<Option<mcap::Summary>, LogError> {
    let mut f = std::fs::File::open(path).map_err(|e| LogError::io(path, e))?;
    let len = f.metadata().map_err(|e| LogError::io(path, e))?.len();
    let walk = mcapcheck::walk(&mut f, len, record_limit(len) as u64)
        .map_err(|e| LogError::io(path, e))?;
    if let Some((at, why)) = walk.bad {
        return Err(LogError::container(
            path,
            format!("summary: not read, the {why} at byte {at}"),
        ));
    }
    if !walk.summary_ok {
        return Err(LogError::container(
            path,
            "summary: not read, no footer whose offsets point at records",
        ));
    }
    f.rewind().map_err(|e| LogError::io(path, e))?;
    let mut r =
        SummaryReader::new_with_options(SummaryReaderOptions::default().with_file_size(len));
    while let Some(ev) = r.next_event() {
        match ev.map_err(|e| LogError::container(path, format!("summary: {e}")))? {
            SummaryReadEvent::ReadRequest(n) => {
                let got = f.read(r.insert(n)).map_err(|e| LogError::io(path, e))?;
                r.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = f.seek(to).map_err(|e| LogError::io(path, e))?;
                r.notify_seeked(pos);
            }
        }
    }
    Ok(r.finish())
}

/// Read one MCAP file on its own: expectations come from its summary.
pub fn read(
    path: &Path,
    on_connection: &mut dyn FnMut(&Connection),
    on_message: &mut dyn FnMut(&Connection, RawMessage<'_>) -> Flow,
) -> Result<ReadReport, LogError> {
    let mut report = ReadReport {
        format: "mcap".into(),
        files: vec![path.display().to_string()],
        ..Default::default()
    };
    let mut stats_span = None;
    let mut by_channel: BTreeMap<u16, u64> = BTreeMap::new();
    match read_summary(path) {
        Ok(Some(s)) => {
            stats_span = s
                .stats
                .as_ref()
                .map(|st| (st.message_start_time, st.message_end_time, st.message_count));
            if let Some(st) = &s.stats {
                by_channel = st.channel_message_counts.clone();
            } else {
                report.problems.push(format!(
                    "{}: the summary has no statistics record",
                    path.display()
                ));
            }
        }
        Ok(None) => report.problems.push(format!(
            "{}: no summary section (counts cannot be checked)",
            path.display()
        )),
        Err(e) => report
            .problems
            .push(format!("{e} (the file is truncated or was not closed)")),
    }
    let topics = stream(path, 0, &mut report, on_connection, on_message)?;
    // The statistics count by channel; the summary need not repeat the channels, so
    // topics come from the channel records read in the data section.
    for (ch, n) in by_channel {
        let topic = topics
            .get(&ch)
            .cloned()
            .unwrap_or_else(|| format!("<undeclared channel {ch}>"));
        let ts = report.topics.entry(topic).or_default();
        *ts.expected.get_or_insert(0) += n;
    }
    if let (Some((start, end, n)), Some(first), Some(last)) =
        (stats_span, report.start_ns, report.end_ns)
        && n > 0
        && (start, end) != (first, last)
    {
        report.problems.push(format!(
            "{}: the statistics record says messages span {start}..{end} ns, the messages span {first}..{last} ns",
            path.display()
        ));
    }
    report.settle_expectations();
    Ok(report)
}

/// The largest MCAP record (or uncompressed chunk) read: 256 MiB. Writers chunk at about
/// 1 MiB (the official default 768 KiB); a single message above this is not a teleop log.
pub const MAX_RECORD_BYTES: usize = 256 << 20;

/// Every record's length and every chunk's uncompressed size is checked against this
/// before the reader allocates: 64 × the file (compressed chunks), at least 1 MiB, at most
/// `MAX_RECORD_BYTES` (decompression bombs, absurd length fields).
fn record_limit(file_len: u64) -> usize {
    usize::try_from(file_len)
        .unwrap_or(usize::MAX)
        .saturating_mul(64)
        .clamp(1 << 20, MAX_RECORD_BYTES)
}

/// Stream the records of one MCAP file into `report`. Connection ids are
/// `id_base + channel id`, so several files of one bag do not collide.
pub(crate) fn stream(
    path: &Path,
    id_base: u32,
    report: &mut ReadReport,
    on_connection: &mut dyn FnMut(&Connection),
    on_message: &mut dyn FnMut(&Connection, RawMessage<'_>) -> Flow,
) -> Result<BTreeMap<u16, String>, LogError> {
    let mut f = std::fs::File::open(path).map_err(|e| LogError::io(path, e))?;
    let len = f.metadata().map_err(|e| LogError::io(path, e))?.len();
    let limit = record_limit(len);
    // The reader is fed the bytes before the first top-level record whose length fields
    // do not fit (records inside chunks are checked one by one below).
    let walk = mcapcheck::walk(&mut f, len, limit as u64).map_err(|e| LogError::io(path, e))?;
    f.rewind().map_err(|e| LogError::io(path, e))?;
    let feed_end = walk.bad.as_ref().map_or(len, |(at, _)| *at);
    if let Some((at, why)) = &walk.bad {
        report.truncated = true;
        report.problems.push(format!(
            "{}: the {why} at byte {at} (damaged); reading stopped there",
            path.display()
        ));
    }
    let mut r = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(limit),
    );
    let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
    let mut channels: HashMap<u16, Connection> = HashMap::new();
    let mut fed: u64 = 0;
    let mut unknown_channel_msgs: BTreeMap<u16, u64> = BTreeMap::new();
    loop {
        let ev = match r.next_event() {
            None => break,
            Some(ev) => ev,
        };
        let ev = match ev {
            Ok(ev) => ev,
            Err(e) => {
                report.truncated = true;
                // Reading stopped at the damaged record the walk found: already said.
                if walk.bad.is_none() || fed < feed_end {
                    report.problems.push(describe_stop(path, fed, len, &e));
                }
                break;
            }
        };
        match ev {
            LinearReadEvent::ReadRequest(n) => {
                // Never more than the bytes left to feed: the reader sizes its buffer by
                // the request, and a request comes from a length field (a chunk header
                // claiming a 4 GiB compression name asked for 4 GiB; `tests/data/fuzz`).
                let room = usize::try_from(feed_end.saturating_sub(fed)).unwrap_or(usize::MAX);
                let got = if room == 0 {
                    0
                } else {
                    let buf = r.insert(n.min(room));
                    f.read(buf).map_err(|e| LogError::io(path, e))?
                };
                r.notify_read(got);
                fed += got as u64;
            }
            LinearReadEvent::Record { data, opcode } => {
                if let Err(why) = mcapcheck::fields(opcode, data) {
                    report.truncated = true;
                    report.problems.push(format!(
                        "{}: the {why} before byte {fed} (damaged); reading stopped",
                        path.display()
                    ));
                    break;
                }
                let rec = match mcap::parse_record(opcode, data) {
                    Ok(rec) => rec,
                    Err(e) => {
                        report.truncated = true;
                        report.problems.push(format!(
                            "{}: record (opcode {opcode:#04x}) before byte {fed} does not parse: {e}; reading stopped",
                            path.display()
                        ));
                        break;
                    }
                };
                match rec {
                    Record::Header(h) if !h.profile.is_empty() => {
                        report.format = format!("mcap/{}", h.profile);
                    }
                    Record::Schema { header, data } => {
                        let new = (header.name.clone(), header.encoding.clone(), data.to_vec());
                        if let Some(old) = schemas.get(&header.id) {
                            if *old != new {
                                report.problems.push(format!(
                                    "{}: schema {} is defined twice with different content",
                                    path.display(),
                                    header.id
                                ));
                            }
                            continue;
                        }
                        schemas.insert(header.id, new);
                    }
                    Record::Channel(ch) => {
                        if channels.contains_key(&ch.id) {
                            continue;
                        }
                        let (msgtype, definition) = if ch.schema_id == 0 {
                            (String::new(), None)
                        } else if let Some((name, enc, data)) = schemas.get(&ch.schema_id) {
                            let def = match enc.as_str() {
                                "ros2msg" | "ros1msg" => {
                                    Some(String::from_utf8_lossy(data).into_owned())
                                }
                                other => {
                                    report.problems.push(format!(
                                        "{}: topic {}: schema encoding `{other}` is not decoded here",
                                        path.display(),
                                        ch.topic
                                    ));
                                    None
                                }
                            };
                            (ros2_type_name(name), def)
                        } else {
                            report.problems.push(format!(
                                "{}: channel {} ({}) refers to schema {}, which is not defined before it",
                                path.display(),
                                ch.id,
                                ch.topic,
                                ch.schema_id
                            ));
                            (String::new(), None)
                        };
                        let encoding = match ch.message_encoding.as_str() {
                            "cdr" => MsgEncoding::Cdr,
                            "ros1" => MsgEncoding::Ros1,
                            _ => MsgEncoding::Other,
                        };
                        let conn = Connection {
                            id: id_base + ch.id as u32,
                            topic: ch.topic.clone(),
                            msgtype,
                            encoding,
                            definition,
                        };
                        report.declare(&conn);
                        on_connection(&conn);
                        channels.insert(ch.id, conn);
                    }
                    Record::Message { header, data } => {
                        let Some(conn) = channels.get(&header.channel_id) else {
                            *unknown_channel_msgs.entry(header.channel_id).or_insert(0) += 1;
                            continue;
                        };
                        report.record(conn, header.log_time);
                        let flow = on_message(
                            conn,
                            RawMessage {
                                conn: conn.id,
                                log_time_ns: header.log_time,
                                data: &data,
                            },
                        );
                        if flow == Flow::Stop {
                            return Ok(topics_of(&channels));
                        }
                    }
                    _ => {}
                }
            }
        }
    }
    for (ch, n) in unknown_channel_msgs {
        report.problems.push(format!(
            "{}: {n} messages on channel {ch}, which is never declared (skipped)",
            path.display()
        ));
    }
    Ok(topics_of(&channels))
}

fn topics_of(channels: &HashMap<u16, Connection>) -> BTreeMap<u16, String> {
    channels
        .iter()
        .map(|(&id, c)| (id, c.topic.clone()))
        .collect()
}

fn describe_stop(path: &Path, fed: u64, len: u64, e: &McapError) -> String {
    let what = match e {
        McapError::UnexpectedEof => {
            "the file ends in the middle of a record (truncated)".to_string()
        }
        McapError::BadMagic => "bad magic bytes (not MCAP, or damaged)".to_string(),
        McapError::BadChunkCrc { .. } => format!("a chunk is damaged: {e}"),
        McapError::ChunkTooLarge(n) => format!(
            "a chunk claims {n} bytes, over the bound of 64 × the file size and at most {MAX_RECORD_BYTES} (damaged, or a decompression bomb)"
        ),
        McapError::RecordTooLarge { opcode, len } => format!(
            "a record (opcode {opcode:#04x}) claims {len} bytes, over the bound of 64 × the file size and at most {MAX_RECORD_BYTES} (damaged)"
        ),
        other => other.to_string(),
    };
    format!(
        "{}: reading stopped after {fed} of {len} bytes: {what}",
        path.display()
    )
}
