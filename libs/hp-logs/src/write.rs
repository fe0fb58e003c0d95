//! Writing ROS 2 bags (MCAP storage, CDR) of the message types the pipeline uses: the
//! synthetic world's robot logs. The definitions stored are the bundled standard ones,
//! so any ROS 2 tool (and `rosbags`) decodes them.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::LogError;
use crate::builtin::definition_text;
use crate::msgdef::ros2_type_name;

/// Little-endian CDR with alignment relative to the body (after the 4-byte header).
pub struct Cdr {
    buf: Vec<u8>,
}

impl Default for Cdr {
    fn default() -> Self {
        Cdr::new()
    }
}

impl Cdr {
    pub fn new() -> Cdr {
        Cdr {
            buf: vec![0, 1, 0, 0],
        }
    }

    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }

    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.buf.extend(v.to_le_bytes());
        self
    }

    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend(v.to_le_bytes());
        self
    }

    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.buf.extend(v.to_le_bytes());
        self
    }

    pub fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend(s.as_bytes());
        self.buf.push(0);
        self
    }

    pub fn f64_seq(&mut self, v: &[f64]) -> &mut Self {
        self.u32(v.len() as u32);
        for x in v {
            self.f64(*x);
        }
        self
    }

    pub fn bytes(&mut self, v: &[u8]) -> &mut Self {
        self.u32(v.len() as u32);
        self.buf.extend(v);
        self
    }

    /// `std_msgs/Header`: stamp (sec, nanosec) and frame id.
    pub fn header(&mut self, stamp_ns: i64, frame_id: &str) -> &mut Self {
        self.i32(stamp_ns.div_euclid(1_000_000_000) as i32);
        self.u32(stamp_ns.rem_euclid(1_000_000_000) as u32);
        self.string(frame_id)
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

pub fn joint_state(stamp_ns: i64, names: &[String], position: &[f64]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.header(stamp_ns, "");
    c.u32(names.len() as u32);
    for n in names {
        c.string(n);
    }
    c.f64_seq(position).f64_seq(&[]).f64_seq(&[]);
    c.finish()
}

pub fn compressed_image(stamp_ns: i64, frame_id: &str, format: &str, data: &[u8]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.header(stamp_ns, frame_id).string(format).bytes(data);
    c.finish()
}

pub fn pose_stamped(stamp_ns: i64, frame_id: &str, p: [f64; 3], q_xyzw: [f64; 4]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.header(stamp_ns, frame_id);
    for v in p.iter().chain(&q_xyzw) {
        c.f64(*v);
    }
    c.finish()
}

/// `geometry_msgs/PoseArray`: poses as (position, quaternion x y z w).
pub fn pose_array(stamp_ns: i64, frame_id: &str, poses: &[([f64; 3], [f64; 4])]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.header(stamp_ns, frame_id);
    c.u32(poses.len() as u32);
    for (p, q) in poses {
        for v in p.iter().chain(q) {
            c.f64(*v);
        }
    }
    c.finish()
}

/// `foxglove_msgs/CompressedImage` (timestamp, frame_id, data, format).
pub fn foxglove_compressed_image(
    stamp_ns: i64,
    frame_id: &str,
    format: &str,
    data: &[u8],
) -> Vec<u8> {
    let mut c = Cdr::new();
    c.i32(stamp_ns.div_euclid(1_000_000_000) as i32);
    c.u32(stamp_ns.rem_euclid(1_000_000_000) as u32);
    c.string(frame_id).bytes(data).string(format);
    c.finish()
}

struct Topic {
    channel: u16,
    msgtype: String,
    count: u64,
    seq: u32,
}

/// A ROS 2 bag folder with one MCAP file and `metadata.yaml`.
pub struct Ros2BagWriter {
    dir: PathBuf,
    file_name: String,
    w: mcap::Writer<BufWriter<File>>,
    topics: BTreeMap<String, Topic>,
    schemas: BTreeMap<String, u16>,
    start: Option<u64>,
    end: u64,
}

impl Ros2BagWriter {
    pub fn create(dir: &Path) -> Result<Ros2BagWriter, LogError> {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "bag".into());
        Self::create_file(dir, &format!("{name}_0.mcap"))
    }

    /// An MCAP file `dir/file_name` (call [`Self::finish_mcap_only`] for a plain capture).
    pub fn create_file(dir: &Path, file_name: &str) -> Result<Ros2BagWriter, LogError> {
        std::fs::create_dir_all(dir).map_err(|e| LogError::io(dir, e))?;
        let file_name = file_name.to_string();
        let path = dir.join(&file_name);
        let f = File::create(&path).map_err(|e| LogError::io(&path, e))?;
        let w = mcap::WriteOptions::new()
            .profile("ros2")
            .library("hp-logs")
            .compression(Some(mcap::Compression::Zstd))
            // mcap 0.25 repeats schemas and channels in the summary in HashMap order;
            // `finish` sorts them afterwards (readers such as the official Python one
            // need them there, and two identical bags must be identical bytes).
            .create(BufWriter::new(f))
            .map_err(|e| LogError::container(&path, e.to_string()))?;
        Ok(Ros2BagWriter {
            dir: dir.to_path_buf(),
            file_name,
            w,
            topics: BTreeMap::new(),
            schemas: BTreeMap::new(),
            start: None,
            end: 0,
        })
    }

    /// Declare a topic of a bundled type (`sensor_msgs/msg/JointState`, …).
    pub fn topic(&mut self, topic: &str, msgtype: &str) -> Result<(), LogError> {
        let path = self.dir.join(&self.file_name);
        let full = ros2_type_name(msgtype);
        let schema = match self.schemas.get(&full) {
            Some(&s) => s,
            None => {
                let text = definition_text(&full).ok_or_else(|| {
                    LogError::container(&path, format!("no bundled definition of {full}"))
                })?;
                let s = self
                    .w
                    .add_schema(&full, "ros2msg", text.as_bytes())
                    .map_err(|e| LogError::container(&path, e.to_string()))?;
                self.schemas.insert(full.clone(), s);
                s
            }
        };
        let mut meta = BTreeMap::new();
        meta.insert("offered_qos_profiles".to_string(), String::new());
        let channel = self
            .w
            .add_channel(schema, topic, "cdr", &meta)
            .map_err(|e| LogError::container(&path, e.to_string()))?;
        self.topics.insert(
            topic.to_string(),
            Topic {
                channel,
                msgtype: full,
                count: 0,
                seq: 0,
            },
        );
        Ok(())
    }

    pub fn write(&mut self, topic: &str, log_time_ns: u64, data: &[u8]) -> Result<(), LogError> {
        let path = self.dir.join(&self.file_name);
        let t = self
            .topics
            .get_mut(topic)
            .ok_or_else(|| LogError::container(&path, format!("topic {topic} not declared")))?;
        self.w
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: t.channel,
                    sequence: t.seq,
                    log_time: log_time_ns,
                    publish_time: log_time_ns,
                },
                data,
            )
            .map_err(|e| LogError::container(&path, e.to_string()))?;
        t.seq += 1;
        t.count += 1;
        self.start = Some(self.start.map_or(log_time_ns, |s| s.min(log_time_ns)));
        self.end = self.end.max(log_time_ns);
        Ok(())
    }

    /// Close the MCAP file only (a plain MCAP capture, not a bag folder): returns its path.
    pub fn finish_mcap_only(mut self) -> Result<PathBuf, LogError> {
        let path = self.dir.join(&self.file_name);
        self.w
            .finish()
            .map_err(|e| LogError::container(&path, e.to_string()))?;
        drop(self.w);
        canonical_summary(&path)?;
        Ok(path)
    }

    /// Close the MCAP file and write `metadata.yaml` (rosbag2 format version 5).
    pub fn finish(mut self) -> Result<(), LogError> {
        let path = self.dir.join(&self.file_name);
        self.w
            .finish()
            .map_err(|e| LogError::container(&path, e.to_string()))?;
        let start = self.start.unwrap_or(0);
        let topics = std::mem::take(&mut self.topics);
        let (dir, file_name, end) = (self.dir.clone(), self.file_name.clone(), self.end);
        drop(self);
        canonical_summary(&path)?;
        write_metadata(&dir, &file_name, start, end, &topics)
    }
}

/// Sort the summary's Schema and Channel records by id (each group keeps its place and
/// length, so the summary offsets stay valid) and recompute the summary CRC.
fn canonical_summary(path: &Path) -> Result<(), LogError> {
    let err = |why: &str| LogError::container(path, format!("canonical summary: {why}"));
    let mut b = std::fs::read(path).map_err(|e| LogError::io(path, e))?;
    let n = b.len();
    // Footer: opcode, length, summary_start, summary_offset_start, summary_crc; then magic.
    if n < 8 + 29 {
        return Err(err("file too short"));
    }
    let f = n - 8 - 29;
    if b[f] != 0x02 {
        return Err(err("no footer"));
    }
    let u64_at = |b: &[u8], i: usize| u64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"));
    let summary_start = u64_at(&b, f + 9) as usize;
    if summary_start == 0 || summary_start > f {
        return Ok(());
    }
    // Walk the summary records; collect consecutive runs of schema (0x03) and channel
    // (0x04) records.
    let mut i = summary_start;
    // (opcode, offset of the run, its records as (id, bytes))
    type Run = (u8, usize, Vec<(u64, Vec<u8>)>);
    let mut runs: Vec<Run> = Vec::new();
    let mut prev: Option<u8> = None;
    while i < f {
        let op = b[i];
        let len = u64_at(&b, i + 1) as usize;
        let end = i + 9 + len;
        if end > f || len < 2 {
            return Err(err("a record runs past the footer"));
        }
        if op == 0x03 || op == 0x04 {
            // Both records start with their u16 id.
            let id = u16::from_le_bytes([b[i + 9], b[i + 10]]) as u64;
            let rec = (id, b[i..end].to_vec());
            match runs.last_mut() {
                Some((o, _, recs)) if *o == op && prev == Some(op) => recs.push(rec),
                _ => runs.push((op, i, vec![rec])),
            }
        }
        prev = Some(op);
        i = end;
    }
    for (_, at, mut recs) in runs {
        recs.sort_by_key(|(id, _)| *id);
        let mut pos = at;
        for (_, r) in recs {
            b[pos..pos + r.len()].copy_from_slice(&r);
            pos += r.len();
        }
    }
    let crc = crc32fast::hash(&b[summary_start..f + 1 + 8 + 8 + 8]);
    b[f + 25..f + 29].copy_from_slice(&crc.to_le_bytes());
    std::fs::write(path, b).map_err(|e| LogError::io(path, e))
}

fn write_metadata(
    dir: &Path,
    file_name: &str,
    start: u64,
    end: u64,
    topics: &BTreeMap<String, Topic>,
) -> Result<(), LogError> {
    let total: u64 = topics.values().map(|t| t.count).sum();
    let mut y = String::new();
    y.push_str("rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n");
    y.push_str(&format!(
        "  duration:\n    nanoseconds: {}\n  starting_time:\n    nanoseconds_since_epoch: {start}\n  message_count: {total}\n",
        end.saturating_sub(start)
    ));
    y.push_str("  topics_with_message_count:\n");
    for (name, t) in topics {
        y.push_str(&format!(
            "    - topic_metadata:\n        name: {name}\n        type: {}\n        serialization_format: cdr\n        offered_qos_profiles: \"\"\n      message_count: {}\n",
            t.msgtype, t.count
        ));
    }
    y.push_str(&format!(
        "  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n    - {file_name}\n"
    ));
    let mp = dir.join("metadata.yaml");
    std::fs::write(&mp, y).map_err(|e| LogError::io(&mp, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Decoder, Flow, typed};

    #[test]
    fn a_written_bag_reads_back_through_the_schema_it_carries() {
        let dir = std::env::temp_dir().join(format!("hp-logs-write-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = Ros2BagWriter::create(&dir.join("bag")).unwrap();
        w.topic("/js", "sensor_msgs/JointState").unwrap();
        w.topic("/img", "sensor_msgs/CompressedImage").unwrap();
        w.topic("/pose", "geometry_msgs/PoseStamped").unwrap();
        let names = vec!["a".to_string(), "bb".to_string()];
        w.write("/js", 10, &joint_state(-5, &names, &[0.5, -1.25]))
            .unwrap();
        w.write("/img", 11, &compressed_image(7, "cam", "jpeg", &[1, 2, 3]))
            .unwrap();
        w.write(
            "/pose",
            12,
            &pose_stamped(
                1_000_000_007,
                "pelvis",
                [1.0, 2.0, 3.0],
                [0.0, 0.0, 0.6, 0.8],
            ),
        )
        .unwrap();
        w.finish().unwrap();
        let mut got = Vec::new();
        let report = crate::read(&dir.join("bag"), &mut |_| {}, &mut |c, m| {
            let v = Decoder::new(c).decode(&c.topic, m.data).unwrap();
            got.push((c.topic.clone(), v));
            Flow::Continue
        })
        .unwrap();
        assert_eq!(report.lost_messages, Some(0), "{:?}", report.problems);
        let js = typed::joint_state(&got[0].1).unwrap();
        assert_eq!(
            (js.stamp_ns, js.name, js.position),
            (Some(-5), names, vec![0.5, -1.25])
        );
        let img = typed::compressed_image(got[1].1.clone()).unwrap();
        assert_eq!(
            (img.stamp_ns, img.format.as_str(), img.data),
            (Some(7), "jpeg", vec![1, 2, 3])
        );
        let p = typed::pose_stamped(&got[2].1).unwrap();
        assert_eq!(p.stamp_ns, Some(1_000_000_007));
        assert_eq!(
            (p.position_m, p.orientation_xyzw),
            ([1.0, 2.0, 3.0], [0.0, 0.0, 0.6, 0.8])
        );
        assert_eq!(p.frame_id, "pelvis");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
