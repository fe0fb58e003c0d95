//! Real ROS 1 / ROS 2 bags and MCAP files (copied from `../shared/oracle-data/`, see
//! `tests/data/oracle/SOURCE.md`) against the summaries the official `mcap` reader, Python
//! sqlite3 and rosbags wrote for them: counts, topics, types, every message's time, size
//! and SHA-256, and the first decoded message of each topic.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hp_logs::{Connection, Decoder, Flow, RawMessage, ReadReport};
use serde_json::{Value as J, json};
use sha2::{Digest, Sha256};

use crate::support::repo_root;

fn oracle(rel: &str) -> PathBuf {
    repo_root().join("tests/data/oracle").join(rel)
}

fn expected(path: &Path) -> J {
    let p = PathBuf::from(format!("{}.expected.json", path.display()));
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

struct Msg {
    topic: String,
    conn: u32,
    t: u64,
    len: usize,
    sha: String,
    data: Vec<u8>,
}

struct Read {
    report: ReadReport,
    conns: BTreeMap<u32, Connection>,
    msgs: Vec<Msg>,
}

fn read_all(path: &Path) -> Read {
    let mut conns = BTreeMap::new();
    let mut msgs = Vec::new();
    let report = hp_logs::read(
        path,
        &mut |c: &Connection| {
            conns.insert(c.id, c.clone());
        },
        &mut |c: &Connection, m: RawMessage<'_>| {
            msgs.push(Msg {
                topic: c.topic.clone(),
                conn: c.id,
                t: m.log_time_ns,
                len: m.data.len(),
                sha: hex(&Sha256::digest(m.data)),
                data: m.data.to_vec(),
            });
            Flow::Continue
        },
    )
    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Read {
        report,
        conns,
        msgs,
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Decode a message and add the definition's constants, as rosbags' dataclasses show them.
fn decode_with_constants(conn: &Connection, data: &[u8]) -> J {
    let mut d = Decoder::new(conn);
    let v = d
        .decode(&conn.topic, data)
        .unwrap_or_else(|e| panic!("{}: {e}", conn.topic));
    let mut j = v.to_json();
    add_constants(&mut j, d.registry().unwrap(), &d.registry().unwrap().root);
    j
}

fn add_constants(j: &mut J, reg: &hp_logs::Registry, ty: &str) {
    let def = reg.def(ty);
    let J::Object(map) = j else { return };
    for c in &def.constants {
        map.insert(c.name.clone(), hp_logs::decode::constant_json(c));
    }
    for f in &def.fields {
        if let hp_logs::msgdef::BaseType::Msg(m) = &f.base
            && let Some(v) = map.get_mut(&*f.name)
        {
            match v {
                J::Array(xs) => xs.iter_mut().for_each(|x| add_constants(x, reg, m)),
                x => add_constants(x, reg, m),
            }
        }
    }
}

/// rosbags reads ROS 2 `byte` as int8; the ROS 2 interface spec (and rclpy, rclcpp) make
/// it an octet, which we follow. Map rosbags' negative bytes to their octet values.
fn octets(mut j: J) -> J {
    fn walk(j: &mut J, in_byte_field: bool) {
        match j {
            J::Object(m) => {
                for (k, v) in m.iter_mut() {
                    walk(v, k.starts_with("byte_"));
                }
            }
            J::Array(xs) => xs.iter_mut().for_each(|x| walk(x, in_byte_field)),
            J::Number(n) if in_byte_field && n.as_i64().is_some_and(|i| i < 0) => {
                *j = json!(n.as_i64().unwrap() + 256);
            }
            _ => {}
        }
    }
    walk(&mut j, false);
    j
}

/// The earliest message of `topic` (ties: file order), as rosbags iterates.
fn first_of<'a>(r: &'a Read, topic: &str) -> &'a Msg {
    r.msgs
        .iter()
        .filter(|m| m.topic == topic)
        .min_by_key(|m| m.t)
        .unwrap_or_else(|| panic!("no message on {topic}"))
}

const MCAP_FILES: &[&str] = &[
    "rosbag2/mcap/talker/talker.mcap",
    "rosbag2/mcap/cdr_test/cdr_test_0.mcap",
    "rosbag2/mcap/convert_a/rewriter_a_0.mcap",
    "rosbag2/mcap/bag_with_topics_and_service_events/bag_with_topics_and_service_events.mcap",
    "rosbag2/mcap/test_bag_for_seek/test_bag_for_seek_0.mcap",
];

#[test]
fn mcap_files_match_the_official_reader_and_rosbags() {
    for rel in MCAP_FILES {
        let path = oracle(rel);
        let e = expected(&path);
        let r = read_all(&path);
        let stats = &e["statistics"];
        assert_eq!(r.report.messages, stats["message_count"], "{rel}");
        assert_eq!(
            r.report.lost_messages,
            Some(0),
            "{rel}: {:?}",
            r.report.problems
        );
        assert!(!r.report.truncated, "{rel}");
        assert_eq!(
            r.report.format,
            format!("mcap/{}", e["header"]["profile"].as_str().unwrap())
        );
        let times: Vec<u64> = e["messages_in_log_time_order"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m["log_time"].as_u64().unwrap())
            .collect();
        assert_eq!(r.report.start_ns, times.iter().copied().min(), "{rel}");
        assert_eq!(r.report.end_ns, times.iter().copied().max(), "{rel}");
        // convert_a's statistics claim a start of 1 ms although a message sits at 0:
        // `mcap doctor` flags that, and so do we.
        let stats_agree = r.report.start_ns == stats["message_start_time"].as_u64()
            && r.report.end_ns == stats["message_end_time"].as_u64();
        let flagged = r
            .report
            .problems
            .iter()
            .any(|p| p.contains("statistics record says"));
        assert_eq!(flagged, !stats_agree, "{rel}: {:?}", r.report.problems);
        // Channels: topic and type (through the schema) per channel id.
        for (id, ch) in e["channels"].as_object().unwrap() {
            let id: u32 = id.parse().unwrap();
            let c = &r.conns[&id];
            assert_eq!(c.topic, ch["topic"], "{rel}");
            let schema = &e["schemas"][ch["schema_id"].to_string()];
            assert_eq!(
                c.msgtype,
                hp_logs::msgdef::ros2_type_name(schema["name"].as_str().unwrap()),
                "{rel}"
            );
        }
        // Every message, in log-time order: channel, time, size and content hash.
        let mut ours: Vec<&Msg> = r.msgs.iter().collect();
        ours.sort_by_key(|m| m.t);
        let theirs = e["messages_in_log_time_order"].as_array().unwrap();
        assert_eq!(ours.len(), theirs.len(), "{rel}");
        for (o, t) in ours.iter().zip(theirs) {
            assert_eq!(o.conn as u64, t["channel_id"].as_u64().unwrap(), "{rel}");
            assert_eq!(o.t, t["log_time"].as_u64().unwrap(), "{rel}");
            assert_eq!(o.len as u64, t["data_len"].as_u64().unwrap(), "{rel}");
            assert_eq!(o.sha, t["data_sha256"].as_str().unwrap(), "{rel}");
        }
        // The first message of each topic, decoded by the schema in the file.
        for (topic, want) in e["first_message_per_topic_decoded"].as_object().unwrap() {
            let m = first_of(&r, topic);
            assert_eq!(m.t, want["log_time"].as_u64().unwrap());
            let conn = &r.conns[&m.conn];
            assert_eq!(conn.msgtype, want["msgtype"], "{rel} {topic}");
            let got = decode_with_constants(conn, &m.data);
            match want.get("msg") {
                Some(msg) => assert_eq!(got, octets(msg.clone()), "{rel} {topic}"),
                // rosbags cannot decode service events; we can, by the file's schema.
                None => assert!(got["info"]["event_type"].is_u64(), "{rel} {topic}: {got}"),
            }
        }
    }
}

#[test]
fn sqlite3_bags_match_python_sqlite_and_rosbags() {
    for rel in [
        "rosbag2/sqlite3/talker/talker.db3",
        "rosbag2/sqlite3/cdr_test/cdr_test_0.db3",
    ] {
        let path = oracle(rel);
        let e = expected(&path);
        let r = read_all(&path);
        for t in e["topics"].as_object().unwrap().values() {
            let c = r.conns.values().find(|c| c.topic == t["name"]).unwrap();
            assert_eq!(c.msgtype, t["type"], "{rel}");
        }
        let theirs = e["messages_in_time_order"].as_array().unwrap();
        assert_eq!(r.msgs.len(), theirs.len(), "{rel}");
        for (o, t) in r.msgs.iter().zip(theirs) {
            assert_eq!(o.topic, t["topic"], "{rel}");
            assert_eq!(o.t, t["timestamp"].as_u64().unwrap(), "{rel}");
            assert_eq!(o.len as u64, t["data_len"].as_u64().unwrap(), "{rel}");
            assert_eq!(o.sha, t["data_sha256"].as_str().unwrap(), "{rel}");
        }
        for (topic, want) in e["first_message_per_topic_decoded"].as_object().unwrap() {
            let m = first_of(&r, topic);
            assert_eq!(m.t, want["timestamp"].as_u64().unwrap());
            let got = decode_with_constants(&r.conns[&m.conn], &m.data);
            assert_eq!(got, octets(want["msg"].clone()), "{rel} {topic}");
        }
    }
}

#[test]
fn talker_db3_definition_stub_falls_back_to_the_bundled_log_type() {
    // talker.db3 stores `uint8 level` as the whole definition of rcl_interfaces/msg/Log;
    // decoding with it leaves 170 bytes unread, so the bundled definition is used, and said.
    let r = read_all(&oracle("rosbag2/sqlite3/talker/talker.db3"));
    let m = first_of(&r, "/rosout");
    let mut d = Decoder::new(&r.conns[&m.conn]);
    let v = d.decode("/rosout", &m.data).unwrap();
    assert_eq!(v.field("name").unwrap().as_str(), Some("minimal_publisher"));
    assert_eq!(d.notes.len(), 1, "{:?}", d.notes);
    assert!(
        d.notes[0].contains("does not fit its data"),
        "{}",
        d.notes[0]
    );
}

#[test]
fn ros2_bag_folders_check_counts_against_metadata_yaml() {
    for rel in [
        "rosbag2/mcap/talker",
        "rosbag2/sqlite3/talker",
        "rosbag2/mcap/cdr_test",
        "rosbag2/sqlite3/cdr_test",
    ] {
        let r = read_all(&oracle(rel));
        assert_eq!(
            r.report.lost_messages,
            Some(0),
            "{rel}: {:?}",
            r.report.problems
        );
        for s in r.report.topics.values() {
            assert_eq!(Some(s.count), s.expected, "{rel}");
        }
    }
    let r = read_all(&oracle("rosbag2/mcap/talker"));
    assert_eq!(r.report.topics["/topic"].count, 10);
    let hz = r.report.topics["/topic"].rate_hz().unwrap();
    assert!((hz - 2.0).abs() < 0.05, "{hz}");
}

#[test]
fn ros1_bags_match_rosbags() {
    for rel in [
        "rosbag.js/example.bag",
        "rosbag.js/example-bz2.bag",
        "rosbag.js/example-lz4.bag",
        "rosbag.js/example-unsorted-chunks.bag",
        "rosbag.js/no-messages.bag",
    ] {
        let path = oracle(rel);
        let e = expected(&path);
        let r = read_all(&path);
        assert_eq!(r.report.messages, e["message_count"], "{rel}");
        assert_eq!(
            r.report.lost_messages.unwrap_or(0),
            0,
            "{rel}: {:?}",
            r.report.problems
        );
        assert!(!r.report.truncated, "{rel}");
        if r.report.messages > 0 {
            assert_eq!(r.report.start_ns, e["start_time_ns"].as_u64(), "{rel}");
            // rosbags' end time is exclusive: the last message's time + 1 ns.
            assert_eq!(
                r.report.end_ns.map(|t| t + 1),
                e["end_time_ns"].as_u64(),
                "{rel}"
            );
        }
        for (topic, t) in e["topics"].as_object().unwrap() {
            let s = &r.report.topics[topic];
            assert_eq!(s.msgtype, t["msgtype"], "{rel} {topic}");
            assert_eq!(s.count, t["count"].as_u64().unwrap(), "{rel} {topic}");
            assert_eq!(s.first_log_time_ns, t["first_log_time_ns"].as_u64());
            assert_eq!(s.last_log_time_ns, t["last_log_time_ns"].as_u64());
            let n_conns = r.conns.values().filter(|c| &c.topic == topic).count();
            assert_eq!(json!(n_conns), t["connections"], "{rel} {topic}");
        }
        for (topic, want) in e["first_message_per_topic"].as_object().unwrap() {
            let m = first_of(&r, topic);
            assert_eq!(m.t, want["log_time_ns"].as_u64().unwrap(), "{rel} {topic}");
            assert_eq!(m.len as u64, want["raw_len"].as_u64().unwrap());
            let got = decode_with_constants(&r.conns[&m.conn], &m.data);
            assert_eq!(got, want["msg"], "{rel} {topic}");
        }
    }
}

fn keyset(r: &Read) -> std::collections::BTreeSet<(String, u64, String)> {
    r.msgs
        .iter()
        .map(|m| (m.topic.clone(), m.t, m.sha.clone()))
        .collect()
}

#[test]
fn a_cut_ros1_bag_keeps_everything_before_the_cut() {
    let full = read_all(&oracle("rosbag.js/example.bag"));
    let bytes = std::fs::read(oracle("rosbag.js/example.bag")).unwrap();
    let case = crate::support::Case::new("cut-bag");
    let cut = case.dir.join("cut.bag");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let r = read_all(&cut);
    assert!(r.report.truncated);
    assert!(
        r.report.messages > 4000 && r.report.messages < 8647,
        "{}",
        r.report.messages
    );
    assert!(keyset(&r).is_subset(&keyset(&full)));
    let p = r.report.problems.join("\n");
    assert!(p.contains("cut.bag") && p.contains("truncated"), "{p}");
    assert!(p.contains("past the end"), "{p}");
}

#[test]
fn a_damaged_chunk_loses_only_its_own_messages() {
    // example-unsorted-chunks.bag: three uncompressed chunks of one message each. The
    // second chunk's record starts at byte 4441 with a 41-byte header, so its data (the
    // first inner record's header length) starts at 4441 + 4 + 41 + 4 = 4490.
    let path = oracle("rosbag.js/example-unsorted-chunks.bag");
    let mut bytes = std::fs::read(&path).unwrap();
    let inner_len = u32::from_le_bytes(bytes[4490..4494].try_into().unwrap());
    assert!(inner_len < 51, "the layout assumption holds: {inner_len}");
    bytes[4490..4494].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
    let case = crate::support::Case::new("chunk-damage");
    let bad = case.dir.join("damaged.bag");
    std::fs::write(&bad, &bytes).unwrap();
    let r = read_all(&bad);
    assert!(!r.report.truncated, "{:?}", r.report.problems);
    assert_eq!(r.report.messages, 2);
    assert_eq!(r.report.lost_messages, Some(1));
    let p = r.report.problems.join("\n");
    assert!(
        p.contains("chunk at byte 4441") && p.contains("rest of chunk lost"),
        "{p}"
    );
    assert!(
        p.contains("topic foo: 2 of 3 messages readable (1 lost)"),
        "{p}"
    );
    let full = read_all(&path);
    assert!(keyset(&r).is_subset(&keyset(&full)));
}

#[test]
fn a_damaged_bz2_chunk_is_reported_not_fatal() {
    // example-bz2.bag holds all its messages in one bz2 chunk: damage there loses them
    // all, and the index (read first) still says exactly how many per topic.
    let path = oracle("rosbag.js/example-bz2.bag");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 16] {
        *b ^= 0x5a;
    }
    let case = crate::support::Case::new("bz2-damage");
    let bad = case.dir.join("damaged.bag");
    std::fs::write(&bad, &bytes).unwrap();
    let r = read_all(&bad);
    assert_eq!(r.report.lost_messages, Some(8647 - r.report.messages));
    assert_eq!(r.report.topics["/tf"].expected, Some(2688));
    let p = r.report.problems.join("\n");
    assert!(p.contains("chunk at byte 4117 (bz2)"), "{p}");
}

#[test]
fn a_cut_mcap_in_a_bag_folder_reports_the_loss_from_metadata_yaml() {
    let case = crate::support::Case::new("cut-mcap");
    let dir = case.dir.join("bag");
    std::fs::create_dir_all(&dir).unwrap();
    let src = oracle("rosbag2/mcap/cdr_test");
    std::fs::copy(src.join("metadata.yaml"), dir.join("metadata.yaml")).unwrap();
    let bytes = std::fs::read(src.join("cdr_test_0.mcap")).unwrap();
    std::fs::write(dir.join("cdr_test_0.mcap"), &bytes[..bytes.len() / 2]).unwrap();
    let r = read_all(&dir);
    assert!(r.report.truncated);
    // The only chunk is cut: the messages before the cut are read, metadata.yaml says how
    // many the rest were.
    let lost = r.report.lost_messages.unwrap();
    assert!(lost > 0 && r.report.messages > 0, "{lost}");
    assert_eq!(r.report.messages + lost, 7);
    let full = read_all(&src);
    assert!(keyset(&r).is_subset(&keyset(&full)));
    let p = r.report.problems.join("\n");
    assert!(p.contains("reading stopped after"), "{p}");
    assert!(p.contains("messages readable"), "{p}");
}

#[test]
fn garbage_and_empty_files_are_clear_errors() {
    let case = crate::support::Case::new("log-garbage");
    let g = case.dir.join("garbage.mcap");
    std::fs::write(&g, b"this is not a log file at all").unwrap();
    let e = hp_logs::read(&g, &mut |_| {}, &mut |_, _| Flow::Continue).unwrap_err();
    assert!(
        e.to_string().contains("garbage.mcap") && e.to_string().contains("magic"),
        "{e}"
    );
    let z = case.dir.join("empty.bag");
    std::fs::write(&z, b"").unwrap();
    let e = hp_logs::read(&z, &mut |_| {}, &mut |_, _| Flow::Continue).unwrap_err();
    assert!(e.to_string().contains("empty file"), "{e}");
    // MCAP magic, then garbage: the header record does not parse; nothing panics.
    let m = case.dir.join("bad-body.mcap");
    let mut b = b"\x89MCAP0\r\n".to_vec();
    b.extend([
        0x01, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x7f, 1, 2, 3,
    ]);
    std::fs::write(&m, &b).unwrap();
    let r = read_all(&m);
    assert_eq!(r.report.messages, 0);
    assert!(r.report.truncated, "{:?}", r.report.problems);
}

/// A decompression bomb: an MCAP file of 17 MiB (a 17 MiB private record pads it) whose
/// one chunk (with a CRC, so the reader decompresses it whole to check it) claims 1 GiB
/// uncompressed. Record and chunk sizes are bounded by 256 MiB
/// (and by 64 × the file size), checked before anything is allocated: reading stops with
/// the record named too large, never allocating the claimed gigabyte.
#[test]
fn an_mcap_chunk_claiming_a_gigabyte_is_refused_before_allocating() {
    let dir = std::env::temp_dir().join(format!("hp-mcap-bomb-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bomb.mcap");
    let mut b: Vec<u8> = b"\x89MCAP0\r\n".to_vec();
    let record = |b: &mut Vec<u8>, op: u8, body: &[u8]| {
        b.push(op);
        b.extend((body.len() as u64).to_le_bytes());
        b.extend(body);
    };
    let string = |s: &str| {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend(s.as_bytes());
        v
    };
    // Header: profile, library.
    let mut h = string("ros2");
    h.extend(string("test"));
    record(&mut b, 0x01, &h);
    // A private record (opcode ≥ 0x80, skipped by readers) of 17 MiB.
    record(&mut b, 0x80, &vec![0u8; 17 << 20]);
    // Chunk: start, end, uncompressed size (1 GiB), crc, compression, records.
    let mut c = Vec::new();
    c.extend(0u64.to_le_bytes());
    c.extend(1u64.to_le_bytes());
    c.extend((1u64 << 30).to_le_bytes());
    c.extend(0xDEAD_BEEFu32.to_le_bytes());
    c.extend(string("zstd"));
    let junk = [0x28u8, 0xB5, 0x2F, 0xFD, 0, 0, 0, 0];
    c.extend((junk.len() as u64).to_le_bytes());
    c.extend(junk);
    record(&mut b, 0x06, &c);
    std::fs::write(&path, &b).unwrap();
    let report = hp_logs::read(&path, &mut |_| {}, &mut |_, _| Flow::Continue).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert!(report.truncated, "{:?}", report.problems);
    let why = report.problems.join("; ");
    assert!(
        why.contains("a chunk claims 1073741824 bytes, over the bound"),
        "{why}"
    );
}
