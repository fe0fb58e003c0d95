//! One pass over a ROS log: the joint states, camera images and teleop commands the
//! episode is made of, decoded by the file's own definitions; everything else unread.
//! Messages that do not decode are counted per topic and reason, not fatal.

use std::collections::BTreeMap;
use std::path::Path;

use hp_core::StageError;
use hp_core::geometry::{quaternion_from_wxyz, rot6d_from_rotation, rotation_from_quaternion};
use hp_logs::{Connection, Decoder, Flow, RawMessage, ReadReport};

use crate::params::Params;

pub struct JointSample {
    pub t_ns: i64,
    /// Configuration (URDF joint order of the model), mimic joints applied.
    pub q: Vec<f64>,
    pub qpos26: Vec<f64>,
}

pub struct PoseSample {
    pub t_ns: i64,
    pub position_m: [f64; 3],
    pub rot6d: [f64; 6],
}

pub struct ImageSample {
    pub t_ns: i64,
    pub data: Vec<u8>,
}

/// The teleoperator's commands (`geometry_msgs/PoseStamped`).
#[derive(Default)]
pub struct Commands {
    pub left_wrist: Vec<PoseSample>,
    pub right_wrist: Vec<PoseSample>,
    pub head: Vec<PoseSample>,
}

/// Messages rejected, per kind (the episode's `repairs`).
#[derive(Default)]
pub struct Rejected {
    pub joint_states: u64,
    pub images: u64,
    pub commands: u64,
}

/// What one pass over the log found, each series sorted by time.
pub struct Streams {
    pub joints: Vec<JointSample>,
    /// Per image topic (left, then right).
    pub cams: Vec<Vec<ImageSample>>,
    pub commands: Commands,
    pub rejected: Rejected,
    pub joint_stamps_out_of_order: u64,
    /// Undecodable messages by "topic: reason".
    pub bad_msgs: BTreeMap<String, u64>,
    pub log: ReadReport,
    /// Notes of the decoders (definitions missing or replaced).
    pub notes: Vec<String>,
}

/// Message time for synchronisation: the header stamp when set, else the log time. A log
/// time past the i64 nanosecond clock (≥ 2^63 ns, year 2262) is not a time: the message is
/// rejected (times stay in 0..=i64::MAX, so their differences never overflow).
fn msg_time(stamp: Option<i64>, log_ns: u64) -> Result<i64, String> {
    match stamp {
        Some(s) if s > 0 => Ok(s),
        _ => i64::try_from(log_ns).map_err(|_| {
            format!("no header stamp and log time {log_ns} ns is past the i64 clock (≥ 2^63 ns)")
        }),
    }
}

struct Collector<'a> {
    prm: &'a Params,
    file_label: &'a str,
    needed: Vec<String>,
    qpos26_names: &'a [Option<String>],
    decoders: BTreeMap<u32, Decoder>,
    joints: Vec<JointSample>,
    cams: Vec<Vec<ImageSample>>,
    commands: Commands,
    rejected: Rejected,
    out_of_order: u64,
    last_joint_t: Option<i64>,
    bad_msgs: BTreeMap<String, u64>,
    /// The first fatal problem (a joint the model needs is missing): reading stops.
    fatal: Option<StageError>,
}

impl Collector<'_> {
    fn bad(&mut self, topic: &str, why: impl std::fmt::Display) {
        *self.bad_msgs.entry(format!("{topic}: {why}")).or_insert(0) += 1;
    }

    fn message(&mut self, c: &Connection, m: RawMessage<'_>) -> Flow {
        let topics = &self.prm.topics;
        if !topics.wanted(&c.topic) {
            return Flow::Continue;
        }
        let dec = self.decoders.entry(c.id).or_insert_with(|| Decoder::new(c));
        let value = match dec.decode(&c.topic, m.data) {
            Ok(v) => v,
            Err(e) => {
                self.bad(&c.topic, e);
                if c.topic == topics.joints {
                    self.rejected.joint_states += 1;
                } else if topics.images.contains(&c.topic) {
                    self.rejected.images += 1;
                } else {
                    self.rejected.commands += 1;
                }
                return Flow::Continue;
            }
        };
        if c.topic == topics.joints {
            self.joint_state(c, &value, m.log_time_ns)
        } else if let Some(k) = topics.images.iter().position(|t| *t == c.topic) {
            self.image(c, k, value, m.log_time_ns);
            Flow::Continue
        } else {
            self.command(c, &value, m.log_time_ns);
            Flow::Continue
        }
    }

    fn joint_state(&mut self, c: &Connection, value: &hp_logs::Value, log_ns: u64) -> Flow {
        let robot = &self.prm.robot;
        let js = match hp_logs::typed::joint_state(value) {
            Ok(js) => js,
            Err(e) => {
                self.bad(&c.topic, e);
                self.rejected.joint_states += 1;
                return Flow::Continue;
            }
        };
        let t = match msg_time(js.stamp_ns, log_ns) {
            Ok(t) => t,
            Err(e) => {
                self.bad(&c.topic, e);
                self.rejected.joint_states += 1;
                return Flow::Continue;
            }
        };
        if self.last_joint_t.is_some_and(|l| t < l) {
            self.out_of_order += 1;
        }
        self.last_joint_t = Some(t);
        let mut by_name: BTreeMap<String, f64> = BTreeMap::new();
        for (n, v) in js.name.iter().zip(&js.position) {
            let n = self.prm.rename.get(n).cloned().unwrap_or_else(|| n.clone());
            if robot.model.q_index.contains_key(&n) {
                by_name.insert(n, *v);
            }
        }
        if let Some(missing) = self.needed.iter().find(|n| !by_name.contains_key(*n)) {
            self.fatal.get_or_insert_with(|| {
                StageError::bad_input(
                    self.file_label,
                    Some(self.joints.len() as u64),
                    format!(
                        "{}: joint `{missing}` is missing from the JointState (has {} joints; map names with `joint_map`)",
                        c.topic,
                        js.name.len()
                    ),
                )
            });
            return Flow::Stop;
        }
        if let Some((n, v)) = by_name.iter().find(|(_, v)| !v.is_finite()) {
            let why = format!("joint `{n}` is {v}");
            self.bad(&c.topic, why);
            self.rejected.joint_states += 1;
            return Flow::Continue;
        }
        let mut q = match robot.model.q_from_names(&by_name) {
            Ok(q) => q,
            Err(e) => {
                self.bad(&c.topic, e);
                self.rejected.joint_states += 1;
                return Flow::Continue;
            }
        };
        robot.model.apply_mimic(&mut q);
        let qpos26 = self
            .qpos26_names
            .iter()
            .map(|n| n.as_ref().map_or(0.0, |n| by_name[n]))
            .collect();
        self.joints.push(JointSample { t_ns: t, q, qpos26 });
        Flow::Continue
    }

    fn image(&mut self, c: &Connection, k: usize, value: hp_logs::Value, log_ns: u64) {
        let img = if c.msgtype.ends_with("/Image") {
            // Raw sensor_msgs/Image: encoded once to JPEG (the only re-encode).
            let quality = self.prm.jpeg_quality;
            hp_logs::typed::raw_image(value).and_then(|r| {
                let rgb = raw_to_rgb(&r)?;
                let jpeg = hp_episode::jpeg::encode_rgb(
                    &rgb,
                    r.width as usize,
                    r.height as usize,
                    quality,
                )
                .map_err(|e| e.to_string())?;
                Ok(hp_logs::typed::CompressedImage {
                    stamp_ns: r.stamp_ns,
                    format: "jpeg".into(),
                    data: jpeg,
                })
            })
        } else {
            hp_logs::typed::compressed_image(value)
        };
        match img.and_then(|img| Ok((msg_time(img.stamp_ns, log_ns)?, img))) {
            Ok((t_ns, img)) => self.cams[k].push(ImageSample {
                t_ns,
                data: img.data,
            }),
            Err(e) => {
                self.bad(&c.topic, e);
                self.rejected.images += 1;
            }
        }
    }

    fn command(&mut self, c: &Connection, value: &hp_logs::Value, log_ns: u64) {
        let p = match hp_logs::typed::pose_stamped(value) {
            Ok(p) => p,
            Err(e) => {
                self.bad(&c.topic, e);
                self.rejected.commands += 1;
                return;
            }
        };
        let o = p.orientation_xyzw;
        let Ok(quat) = quaternion_from_wxyz(&[o[3], o[0], o[1], o[2]]) else {
            self.bad(&c.topic, "zero or non-finite quaternion");
            self.rejected.commands += 1;
            return;
        };
        if !p.position_m.iter().all(|v| v.is_finite()) {
            self.bad(&c.topic, "non-finite position");
            self.rejected.commands += 1;
            return;
        }
        let t_ns = match msg_time(p.stamp_ns, log_ns) {
            Ok(t) => t,
            Err(e) => {
                self.bad(&c.topic, e);
                self.rejected.commands += 1;
                return;
            }
        };
        let sample = PoseSample {
            t_ns,
            position_m: p.position_m,
            rot6d: rot6d_from_rotation(&rotation_from_quaternion(&quat)),
        };
        let topics = &self.prm.topics;
        let series = if c.topic == topics.left_wrist_cmd {
            &mut self.commands.left_wrist
        } else if c.topic == topics.right_wrist_cmd {
            &mut self.commands.right_wrist
        } else {
            &mut self.commands.head
        };
        series.push(sample);
    }
}

/// Read the log at `input` once. Fatal: an unreadable container, a joint the model
/// needs missing from a JointState.
pub fn read(
    input: &Path,
    file_label: &str,
    prm: &Params,
    qpos26_names: &[Option<String>],
) -> Result<Streams, StageError> {
    let mut col = Collector {
        prm,
        file_label,
        needed: qpos26_names.iter().flatten().cloned().collect(),
        qpos26_names,
        decoders: BTreeMap::new(),
        joints: Vec::new(),
        cams: prm.topics.images.iter().map(|_| Vec::new()).collect(),
        commands: Commands::default(),
        rejected: Rejected::default(),
        out_of_order: 0,
        last_joint_t: None,
        bad_msgs: BTreeMap::new(),
        fatal: None,
    };
    let log = hp_logs::read(input, &mut |_: &Connection| {}, &mut |c, m| {
        col.message(c, m)
    })
    .map_err(|e| StageError::bad_input(file_label, None, relative(&e.to_string(), input)))?;
    if let Some(e) = col.fatal {
        return Err(e);
    }
    let mut joints = col.joints;
    let mut cams = col.cams;
    let mut commands = col.commands;
    // ROS 1 chunks and multi-file bags need not be in time order.
    joints.sort_by_key(|j| j.t_ns);
    for c in &mut cams {
        c.sort_by_key(|i| i.t_ns);
    }
    for c in [
        &mut commands.left_wrist,
        &mut commands.right_wrist,
        &mut commands.head,
    ] {
        c.sort_by_key(|p| p.t_ns);
    }
    let notes = col
        .decoders
        .values()
        .flat_map(|d| d.notes.iter().cloned())
        .collect();
    Ok(Streams {
        joints,
        cams,
        commands,
        rejected: col.rejected,
        joint_stamps_out_of_order: col.out_of_order,
        bad_msgs: col.bad_msgs,
        log,
        notes,
    })
}

/// Show paths relative to the episode input, so outputs do not depend on where it lives.
pub fn relative(msg: &str, input: &Path) -> String {
    let base = input.parent().unwrap_or(Path::new(""));
    let base = base.display().to_string();
    if base.is_empty() {
        return msg.to_string();
    }
    msg.replace(&format!("{base}/"), "")
}

/// A raw `sensor_msgs/Image` as packed RGB (rgb8, bgr8, rgba8, bgra8, mono8).
fn raw_to_rgb(r: &hp_logs::typed::RawImage) -> Result<Vec<u8>, String> {
    let (w, h, step) = (r.width as usize, r.height as usize, r.step as usize);
    if w == 0 || h == 0 || w > 8192 || h > 8192 {
        return Err(format!("{w}x{h} is not a plausible image"));
    }
    let (bpp, order): (usize, [usize; 3]) = match r.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" => (1, [0, 0, 0]),
        other => {
            return Err(format!(
                "image encoding `{other}` is not supported (rgb8, bgr8, rgba8, bgra8, mono8)"
            ));
        }
    };
    if step < w * bpp {
        return Err(format!(
            "step {step} is shorter than {w} pixels of {bpp} bytes"
        ));
    }
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &r.data[y * step..y * step + w * bpp];
        for px in row.chunks(bpp) {
            out.extend(order.map(|c| px[c]));
        }
    }
    Ok(out)
}

/// Enough of the log is readable: messages (or chunks, when the index is lost) against
/// what the container says it holds.
pub fn check_readable(log: &ReadReport, min_fraction: f64, file: &str) -> Result<(), StageError> {
    let expected: u64 = log.topics.values().filter_map(|s| s.expected).sum();
    let (read, total, what) = if expected > 0 {
        let read: u64 = log
            .topics
            .values()
            .filter(|s| s.expected.is_some())
            .map(|s| s.count.min(s.expected.unwrap_or(0)))
            .sum();
        (read, expected, "messages")
    } else if let Some(chunks) = log.chunks_expected.filter(|&c| c > 0) {
        // The index is gone (a cut file): the header's chunk count still measures the loss.
        (log.chunks_read.min(chunks), chunks, "chunks")
    } else if log.truncated {
        if min_fraction > 0.0 {
            return Err(StageError::bad_input(
                file,
                None,
                format!(
                    "the log is truncated and holds no index to measure the loss ({} messages readable): {}",
                    log.messages,
                    log.problems.first().map(String::as_str).unwrap_or("")
                ),
            ));
        }
        return Ok(());
    } else {
        return Ok(());
    };
    let frac = read as f64 / total as f64;
    if frac < min_fraction {
        return Err(StageError::bad_input(
            file,
            None,
            format!(
                "only {read} of {total} {what} are readable ({:.1} % < {:.1} %): {}",
                frac * 100.0,
                min_fraction * 100.0,
                log.problems.first().map(String::as_str).unwrap_or("")
            ),
        ));
    }
    Ok(())
}
