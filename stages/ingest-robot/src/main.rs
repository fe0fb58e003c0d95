//! `ingest-robot`: humanoid teleop logs (ROS 2 bags in MCAP or sqlite3, ROS 1 bags, plain
//! MCAP) → canonical episodes (`hp.episode/1`).
//!
//! One frame per camera image (or per joint state when the log has no camera): the joint
//! state nearest in time gives the measured joints (kept raw in `joint_pos`, qpos26 order)
//! and the state (forward kinematics into the 54-D space, as the authors compute it);
//! the action is the next frame's state with the wrists and head replaced by the
//! teleoperator's commands where the log has them (`action = "command"`), or the next
//! state alone (`action = "next_state"`). Every decode uses the definitions in the file.
//!
//! And the OpenTeleVision teleop HDF5 layout with its stereo mp4 (`opentv.rs`).
//!
//! `ingest-robot info LOG` prints what `mcap info` / `mcap doctor` would say, for any
//! supported container, as JSON.

mod opentv;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use hp_core::geometry::{quaternion_from_wxyz, rot6d_from_rotation, rotation_from_quaternion};
use hp_core::kinematics::{H1_HEAD_POS_M, Robot, RobotKind, TipConvention};
use hp_core::layout::{self, DIM};
use hp_core::stage::stage_main;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_episode::{ChannelOrder, EpisodeMeta, Frame, ImageRow, ImageWriter, Source};
use hp_logs::{Connection, Decoder, Flow, RawMessage, ReadReport};
use serde_json::json;

fn description() -> StageDescription {
    StageDescription::new(
        "ingest-robot",
        1,
        StageKind::Map,
        "teleop logs (ROS 2 bag MCAP/sqlite3, ROS 1 bag, MCAP, OpenTeleVision HDF5) -> canonical episodes",
    )
    .input(
        "logs",
        PortKind::Episode,
        "raw.robot-log/1",
        "one log per episode: a ROS 2 bag folder, a .bag, .mcap or .db3 file",
    )
    .output(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "canonical episode (frames.parquet, images.parquet, episode.json)",
    )
    .param(
        "robot",
        ParamType::String,
        Some(json!("h1_2_inspire")),
        "robot model: h1_2_inspire, h1_inspire, h1_inspire_hat",
    )
    .param(
        "joint_topic",
        ParamType::String,
        Some(json!("/joint_states")),
        "sensor_msgs/JointState topic of the measured joints",
    )
    .param(
        "joint_map",
        ParamType::StringList,
        Some(json!([])),
        "renames, `log_name=urdf_name`, for logs whose joint names differ from the URDF",
    )
    .param(
        "image_topics",
        ParamType::StringList,
        Some(json!(["/cam/left/compressed"])),
        "camera topics (sensor_msgs/CompressedImage, or raw sensor_msgs/Image): [left] or [left, right]; [] for none",
    )
    .param(
        "left_wrist_cmd_topic",
        ParamType::String,
        Some(json!("/teleop/left_wrist")),
        "geometry_msgs/PoseStamped: commanded left hand-base pose in the pelvis frame",
    )
    .param(
        "right_wrist_cmd_topic",
        ParamType::String,
        Some(json!("/teleop/right_wrist")),
        "same for the right hand",
    )
    .param(
        "head_cmd_topic",
        ParamType::String,
        Some(json!("/teleop/head")),
        "geometry_msgs/PoseStamped: commanded head orientation (the head slot of state and action)",
    )
    .param(
        "action",
        ParamType::String,
        Some(json!("command")),
        "`command` (teleop commands where present, else next state) or `next_state`",
    )
    .param(
        "sync_tolerance_ms",
        ParamType::Float,
        Some(json!(50.0)),
        "largest |image time - joint state time| (and command time) accepted for a frame",
    )
    .param(
        "min_readable_fraction",
        ParamType::Float,
        Some(json!(0.95)),
        "quarantine the episode when fewer of the messages the log promises are readable",
    )
    .param(
        "teleop_qpos_layout",
        ParamType::StringList,
        Some(json!(["left_shoulder_pitch_joint", "left_shoulder_roll_joint", "left_shoulder_yaw_joint", "left_elbow_joint", "left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint", "right_shoulder_pitch_joint", "right_shoulder_roll_joint", "right_shoulder_yaw_joint", "right_elbow_joint", "right_wrist_roll_joint", "right_wrist_pitch_joint", "right_wrist_yaw_joint", "L_index_proximal_joint", "L_middle_proximal_joint", "L_pinky_proximal_joint", "L_ring_proximal_joint", "L_thumb_proximal_yaw_joint", "L_thumb_proximal_pitch_joint", "R_index_proximal_joint", "R_middle_proximal_joint", "R_pinky_proximal_joint", "R_ring_proximal_joint", "R_thumb_proximal_yaw_joint", "R_thumb_proximal_pitch_joint", "waist_0", "waist_1"])),
        "OpenTeleVision HDF5: the joint in each of the 28 `/obs/qpos` slots (the authors' order is not settled)",
    )
    .param(
        "teleop_hands_normalized",
        ParamType::Bool,
        Some(json!(true)),
        "OpenTeleVision HDF5: hand slots hold Inspire commands in [0, 1], 1 = open (mapped back to radians)",
    )
    .param(
        "teleop_time_offset_ms",
        ParamType::Int,
        Some(json!(-10)),
        "OpenTeleVision HDF5: added to trunc(/obs/timestamp in ms), as the authors' utils_fk does",
    )
    .param(
        "jpeg_quality",
        ParamType::Int,
        Some(json!(50)),
        "JPEG quality where images are encoded here (OpenTeleVision mp4 frames, raw sensor_msgs/Image)",
    )
    .param(
        "tips",
        ParamType::String,
        Some(json!("hat")),
        "fingertip convention: `hat` (the authors' scale quirk) or `clean`",
    )
}

fn main() -> ExitCode {
    hdf5_metno::silence_errors(true);
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("info") {
        return info(&args[2..]);
    }
    stage_main(description(), run)
}

fn info(paths: &[String]) -> ExitCode {
    hp_core::stage::init_logging();
    if paths.is_empty() {
        eprintln!("usage: ingest-robot info LOG...");
        return ExitCode::from(2);
    }
    let mut worst = 0u8;
    for p in paths {
        match hp_logs::read(Path::new(p), &mut |_| {}, &mut |_, _| Flow::Continue) {
            Ok(r) => {
                let topics: BTreeMap<&String, serde_json::Value> = r
                    .topics
                    .iter()
                    .map(|(t, s)| {
                        (
                            t,
                            json!({"type": s.msgtype, "count": s.count, "expected": s.expected,
                                   "rate_hz": s.rate_hz(), "first_ns": s.first_log_time_ns,
                                   "last_ns": s.last_log_time_ns}),
                        )
                    })
                    .collect();
                let out = json!({"path": p, "format": r.format, "messages": r.messages,
                    "start_ns": r.start_ns, "end_ns": r.end_ns, "topics": topics,
                    "lost_messages": r.lost_messages, "truncated": r.truncated,
                    "problems": r.problems});
                println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
                if !r.problems.is_empty() {
                    worst = worst.max(1);
                }
            }
            Err(e) => {
                eprintln!("error: {e}");
                worst = worst.max(1);
            }
        }
    }
    ExitCode::from(worst)
}

fn str_list(job: &Job, name: &str) -> Result<Vec<String>, StageError> {
    job.param(name)?
        .as_array()
        .and_then(|a| a.iter().map(|v| v.as_str().map(str::to_string)).collect())
        .ok_or_else(|| StageError::internal(format!("parameter `{name}` is not a string list")))
}

struct JointSample {
    t_ns: i64,
    /// Configuration (URDF joint order of the model), mimic joints applied.
    q: Vec<f64>,
    qpos26: Vec<f64>,
}

struct PoseSample {
    t_ns: i64,
    position_m: [f64; 3],
    rot6d: [f64; 6],
}

struct ImageSample {
    t_ns: i64,
    data: Vec<u8>,
}

/// Message time for synchronisation: the header stamp when set, else the log time.
fn msg_time(stamp: Option<i64>, log_ns: u64) -> i64 {
    match stamp {
        Some(s) if s > 0 => s,
        _ => log_ns as i64,
    }
}

/// Index of the sample nearest to `t` in a time-sorted list, with its distance.
fn nearest<T>(xs: &[T], t: i64, time: impl Fn(&T) -> i64) -> Option<(usize, i64)> {
    if xs.is_empty() {
        return None;
    }
    let i = xs.partition_point(|x| time(x) < t);
    let mut best: Option<(usize, i64)> = None;
    for j in [i.saturating_sub(1), i.min(xs.len() - 1)] {
        let d = (time(&xs[j]) - t).abs();
        if best.is_none_or(|(_, bd)| d < bd) {
            best = Some((j, d));
        }
    }
    best
}

/// Show paths relative to the episode input, so outputs do not depend on where it lives.
fn relative(msg: &str, input: &Path) -> String {
    let base = input.parent().unwrap_or(Path::new(""));
    let base = base.display().to_string();
    if base.is_empty() {
        return msg.to_string();
    }
    msg.replace(&format!("{base}/"), "")
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("logs")?;
    let input = ep.path.clone();
    let robot_name = job.param_str("robot")?;
    let kind = RobotKind::from_name(robot_name)
        .map_err(|e| StageError::internal(format!("parameter `robot`: {e}")))?;
    let robot = Robot::new(kind).map_err(|e| StageError::internal(e.to_string()))?;
    let tips = TipConvention::from_name(job.param_str("tips")?)
        .ok_or_else(|| StageError::internal("parameter `tips`: expected `hat` or `clean`"))?;
    let joint_topic = job.param_str("joint_topic")?.to_string();
    let image_topics = str_list(job, "image_topics")?;
    if image_topics.len() > 2 {
        return Err(StageError::internal(
            "parameter `image_topics`: at most two cameras (left, right)",
        ));
    }
    let cmd_topics = [
        job.param_str("left_wrist_cmd_topic")?.to_string(),
        job.param_str("right_wrist_cmd_topic")?.to_string(),
        job.param_str("head_cmd_topic")?.to_string(),
    ];
    let use_commands = match job.param_str("action")? {
        "command" => true,
        "next_state" => false,
        other => {
            return Err(StageError::internal(format!(
                "parameter `action`: `{other}` is not `command` or `next_state`"
            )));
        }
    };
    let tol_ns = (job.param_f64("sync_tolerance_ms")? * 1e6) as i64;
    let min_fraction = job.param_f64("min_readable_fraction")?;
    let raw_quality = job.param_i64("jpeg_quality")?.clamp(1, 100) as u8;
    if is_hdf5(&input) {
        let file_label = input
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let file = hdf5_metno::File::open(&input).map_err(|e| {
            StageError::bad_input(&file_label, None, format!("HDF5 cannot be opened: {e}"))
        })?;
        let prm = opentv::Params {
            layout: str_list(job, "teleop_qpos_layout")?,
            hands_normalized: job.param_bool("teleop_hands_normalized")?,
            time_offset_ms: job.param_i64("teleop_time_offset_ms")?,
            tol_ns,
            tips,
            jpeg_quality: job.param_i64("jpeg_quality")?.clamp(1, 100) as u8,
            max_gap_frames: 10,
        };
        return opentv::ingest(ep, &file, &robot, job.output_dir("episodes")?, &prm, report);
    }
    let mut rename: BTreeMap<String, String> = BTreeMap::new();
    for m in str_list(job, "joint_map")? {
        let (a, b) = m.split_once('=').ok_or_else(|| {
            StageError::internal(format!("parameter `joint_map`: `{m}` is not `from=to`"))
        })?;
        rename.insert(a.trim().to_string(), b.trim().to_string());
    }
    let qpos26_names = robot
        .qpos26_names()
        .map_err(|e| StageError::internal(e.to_string()))?;
    let needed: Vec<String> = qpos26_names.iter().flatten().cloned().collect();

    // One pass over the log: decode the topics we use, keep everything else unread.
    let mut decoders: BTreeMap<u32, Decoder> = BTreeMap::new();
    let mut joints: Vec<JointSample> = Vec::new();
    let mut cams: [Vec<ImageSample>; 2] = [Vec::new(), Vec::new()];
    let mut cmds: [Vec<PoseSample>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let mut first_error: Option<StageError> = None;
    let mut bad_msgs: BTreeMap<String, u64> = BTreeMap::new();
    // Per kind: joint states, images, commands rejected; stamps that went backwards.
    let mut rejected = [0u64; 3];
    let mut out_of_order = 0u64;
    let mut last_joint_t: Option<i64> = None;
    let file_label = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let wanted = |c: &Connection| {
        c.topic == joint_topic || image_topics.contains(&c.topic) || cmd_topics.contains(&c.topic)
    };
    let mut on_conn = |_: &Connection| {};
    let mut on_msg = |c: &Connection, m: RawMessage<'_>| -> Flow {
        if !wanted(c) {
            return Flow::Continue;
        }
        let dec = decoders.entry(c.id).or_insert_with(|| Decoder::new(c));
        let kind = if c.topic == joint_topic {
            0
        } else if image_topics.contains(&c.topic) {
            1
        } else {
            2
        };
        let value = match dec.decode(&c.topic, m.data) {
            Ok(v) => v,
            Err(e) => {
                *bad_msgs.entry(format!("{}: {e}", c.topic)).or_insert(0) += 1;
                rejected[kind] += 1;
                return Flow::Continue;
            }
        };
        if c.topic == joint_topic {
            let js = match hp_logs::typed::joint_state(&value) {
                Ok(js) => js,
                Err(e) => {
                    *bad_msgs.entry(format!("{}: {e}", c.topic)).or_insert(0) += 1;
                    rejected[0] += 1;
                    return Flow::Continue;
                }
            };
            let t = msg_time(js.stamp_ns, m.log_time_ns);
            if last_joint_t.is_some_and(|l| t < l) {
                out_of_order += 1;
            }
            last_joint_t = Some(t);
            let mut by_name: BTreeMap<String, f64> = BTreeMap::new();
            for (n, v) in js.name.iter().zip(&js.position) {
                let n = rename.get(n).cloned().unwrap_or_else(|| n.clone());
                if robot.model.q_index.contains_key(&n) {
                    by_name.insert(n, *v);
                }
            }
            if let Some(missing) = needed.iter().find(|n| !by_name.contains_key(*n)) {
                if first_error.is_none() {
                    first_error = Some(StageError::bad_input(
                        &file_label,
                        Some(joints.len() as u64),
                        format!(
                            "{}: joint `{missing}` is missing from the JointState (has {} joints; map names with `joint_map`)",
                            c.topic,
                            js.name.len()
                        ),
                    ));
                }
                return Flow::Stop;
            }
            if let Some((n, v)) = by_name.iter().find(|(_, v)| !v.is_finite()) {
                *bad_msgs
                    .entry(format!("{}: joint `{n}` is {v}", c.topic))
                    .or_insert(0) += 1;
                rejected[0] += 1;
                return Flow::Continue;
            }
            let mut q = match robot.model.q_from_names(&by_name) {
                Ok(q) => q,
                Err(e) => {
                    *bad_msgs.entry(format!("{}: {e}", c.topic)).or_insert(0) += 1;
                    rejected[0] += 1;
                    return Flow::Continue;
                }
            };
            robot.model.apply_mimic(&mut q);
            let qpos26 = qpos26_names
                .iter()
                .map(|n| n.as_ref().map_or(0.0, |n| by_name[n]))
                .collect();
            joints.push(JointSample { t_ns: t, q, qpos26 });
        } else if let Some(k) = image_topics.iter().position(|t| *t == c.topic) {
            let img = if c.msgtype.ends_with("/Image") {
                // Raw sensor_msgs/Image: encoded once to JPEG (the only re-encode).
                hp_logs::typed::raw_image(value).and_then(|r| {
                    let rgb = raw_to_rgb(&r)?;
                    let jpeg = hp_episode::jpeg::encode_rgb(
                        &rgb,
                        r.width as usize,
                        r.height as usize,
                        raw_quality,
                    )?;
                    Ok(hp_logs::typed::CompressedImage {
                        stamp_ns: r.stamp_ns,
                        format: "jpeg".into(),
                        data: jpeg,
                    })
                })
            } else {
                hp_logs::typed::compressed_image(value)
            };
            match img {
                Ok(img) => cams[k].push(ImageSample {
                    t_ns: msg_time(img.stamp_ns, m.log_time_ns),
                    data: img.data,
                }),
                Err(e) => {
                    *bad_msgs.entry(format!("{}: {e}", c.topic)).or_insert(0) += 1;
                    rejected[1] += 1;
                }
            }
        } else if let Some(k) = cmd_topics.iter().position(|t| *t == c.topic) {
            let p = match hp_logs::typed::pose_stamped(&value) {
                Ok(p) => p,
                Err(e) => {
                    *bad_msgs.entry(format!("{}: {e}", c.topic)).or_insert(0) += 1;
                    rejected[2] += 1;
                    return Flow::Continue;
                }
            };
            let o = p.orientation_xyzw;
            let Ok(quat) = quaternion_from_wxyz(&[o[3], o[0], o[1], o[2]]) else {
                *bad_msgs
                    .entry(format!("{}: zero or non-finite quaternion", c.topic))
                    .or_insert(0) += 1;
                rejected[2] += 1;
                return Flow::Continue;
            };
            if !p.position_m.iter().all(|v| v.is_finite()) {
                *bad_msgs
                    .entry(format!("{}: non-finite position", c.topic))
                    .or_insert(0) += 1;
                rejected[2] += 1;
                return Flow::Continue;
            }
            cmds[k].push(PoseSample {
                t_ns: msg_time(p.stamp_ns, m.log_time_ns),
                position_m: p.position_m,
                rot6d: rot6d_from_rotation(&rotation_from_quaternion(&quat)),
            });
        }
        Flow::Continue
    };
    let log = hp_logs::read(&input, &mut on_conn, &mut on_msg)
        .map_err(|e| StageError::bad_input(&file_label, None, relative(&e.to_string(), &input)))?;
    if let Some(e) = first_error {
        return Err(e);
    }
    for p in &log.problems {
        report.warnings.push(relative(p, &input));
    }
    for d in decoders.values() {
        for n in &d.notes {
            report.warnings.push(n.clone());
        }
    }
    check_readable(&log, min_fraction, &file_label)?;
    for (what, n) in &bad_msgs {
        report
            .warnings
            .push(format!("{n} messages skipped: {}", relative(what, &input)));
        report.count("messages_undecodable", *n);
    }
    if joints.is_empty() {
        let have: Vec<&String> = log.topics.keys().collect();
        let why = match bad_msgs
            .keys()
            .find(|k| k.starts_with(&format!("{joint_topic}:")))
        {
            Some(first) => format!(
                "no usable joint states: all {} on {joint_topic} rejected ({})",
                rejected[0], first
            ),
            None => format!("no messages on {joint_topic} (topics: {have:?})"),
        };
        return Err(StageError::bad_input(&file_label, None, why));
    }
    for (k, t) in image_topics.iter().enumerate() {
        if cams[k].is_empty() {
            return Err(StageError::bad_input(
                &file_label,
                None,
                format!("no readable images on {t}"),
            ));
        }
    }
    // ROS 1 chunks and multi-file bags need not be in time order.
    joints.sort_by_key(|j| j.t_ns);
    for c in &mut cams {
        c.sort_by_key(|i| i.t_ns);
    }
    for c in &mut cmds {
        c.sort_by_key(|p| p.t_ns);
    }
    let dup = joints.windows(2).filter(|w| w[0].t_ns == w[1].t_ns).count();
    if dup > 0 {
        report.count("joint_states_duplicate_time", dup as u64);
    }

    // Frames: one per (left) image, or one per joint state without cameras.
    struct Pending {
        t_ns: i64,
        joint: usize,
        left: Option<usize>,
        right: Option<usize>,
    }
    let mut pending: Vec<Pending> = Vec::new();
    let mut unsynced = 0u64;
    let mut bad_jpeg = 0u64;
    let mut image_size: Option<(u32, u32)> = None;
    if image_topics.is_empty() {
        for (i, j) in joints.iter().enumerate() {
            pending.push(Pending {
                t_ns: j.t_ns,
                joint: i,
                left: None,
                right: None,
            });
        }
    } else {
        for (li, img) in cams[0].iter().enumerate() {
            let Some(size) = hp_episode::jpeg_size(&img.data) else {
                bad_jpeg += 1;
                continue;
            };
            if size.0 > 8192 || size.1 > 8192 {
                bad_jpeg += 1;
                continue;
            }
            if let Some(s) = image_size
                && s != size
            {
                return Err(StageError::bad_input(
                    &file_label,
                    Some(li as u64),
                    format!(
                        "{}: image size changes from {}x{} to {}x{}",
                        image_topics[0], s.0, s.1, size.0, size.1
                    ),
                ));
            }
            image_size = Some(size);
            let Some((ji, d)) = nearest(&joints, img.t_ns, |j| j.t_ns) else {
                continue;
            };
            if d > tol_ns {
                unsynced += 1;
                continue;
            }
            let right = if image_topics.len() == 2 {
                match nearest(&cams[1], img.t_ns, |i| i.t_ns) {
                    Some((ri, d))
                        if d <= tol_ns && hp_episode::jpeg_size(&cams[1][ri].data).is_some() =>
                    {
                        Some(ri)
                    }
                    _ => {
                        unsynced += 1;
                        continue;
                    }
                }
            } else {
                None
            };
            pending.push(Pending {
                t_ns: img.t_ns,
                joint: ji,
                left: Some(li),
                right,
            });
        }
    }
    report.count("frames_unsynced", unsynced);
    report.count("images_undecodable", bad_jpeg);
    if pending.len() < 2 {
        return Err(StageError::bad_input(
            &file_label,
            None,
            format!(
                "only {} frames could be synchronised (images {}, joint states {}, {unsynced} beyond {} ms, {bad_jpeg} undecodable images)",
                pending.len(),
                cams[0].len(),
                joints.len(),
                tol_ns as f64 / 1e6
            ),
        ));
    }

    // States by forward kinematics; the head slot from the head command when present.
    let identity6 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let head_at = |t: i64| -> [f64; 6] {
        match nearest(&cmds[2], t, |p| p.t_ns) {
            Some((i, d)) if d <= tol_ns => cmds[2][i].rot6d,
            _ => identity6,
        }
    };
    let mut states: Vec<[f64; DIM]> = Vec::with_capacity(pending.len());
    for (fi, p) in pending.iter().enumerate() {
        let s = robot
            .unified_state(&joints[p.joint].q, head_at(p.t_ns), tips)
            .map_err(|e| StageError::bad_input(&file_label, Some(fi as u64), e.to_string()))?;
        states.push(s);
    }
    let mut commanded = 0u64;
    let out_dir = job.output_dir("episodes")?.to_path_buf();
    let mut images = ImageWriter::create(&out_dir.join(hp_episode::IMAGES_FILE))
        .map_err(|e| StageError::internal(e.to_string()))?;
    let t0 = pending[0].t_ns;
    let mut frames: Vec<Frame> = Vec::with_capacity(pending.len());
    for (fi, p) in pending.iter().enumerate() {
        // The action at frame i: the state of frame i+1 (the last frame repeats itself).
        let next = states[(fi + 1).min(states.len() - 1)];
        let mut action = next;
        if use_commands {
            let mut any = false;
            for (k, side) in ["left", "right"].iter().enumerate() {
                if let Some((ci, d)) = nearest(&cmds[k], p.t_ns, |c| c.t_ns)
                    && d <= tol_ns
                {
                    let c = &cmds[k][ci];
                    let rot = layout::field(&format!("{side}_wrist_rot6d")).expect("field");
                    let pos = layout::field(&format!("{side}_wrist_pos_m")).expect("field");
                    action[rot.offset..rot.offset + 6].copy_from_slice(&c.rot6d);
                    for a in 0..3 {
                        action[pos.offset + a] = c.position_m[a] - H1_HEAD_POS_M[a];
                    }
                    any = true;
                }
            }
            if let Some((ci, d)) = nearest(&cmds[2], p.t_ns, |c| c.t_ns)
                && d <= tol_ns
            {
                action[0..6].copy_from_slice(&cmds[2][ci].rot6d);
            }
            commanded += any as u64;
        }
        let image = match p.left {
            Some(li) => {
                let row = ImageRow {
                    t_ns: cams[0][li].t_ns - t0,
                    left: std::mem::take(&mut cams[0][li].data),
                    right: p.right.map(|ri| cams[1][ri].data.clone()),
                };
                Some(
                    images
                        .push(row)
                        .map_err(|e| StageError::internal(e.to_string()))?,
                )
            }
            None => None,
        };
        frames.push(Frame {
            t_ns: p.t_ns - t0,
            state: states[fi],
            action,
            joint_pos: Some(joints[p.joint].qpos26.clone()),
            image,
            state_hat_extras: None,
            action_hat_extras: None,
            hand_keypoints: None,
        });
    }
    let n_images = images
        .finish()
        .map_err(|e| StageError::internal(e.to_string()))?;
    report.count("frames_written", frames.len() as u64);
    report.count("frames_with_command", commanded);

    let mut source = Source {
        format: log.format.clone(),
        ..Default::default()
    };
    for f in source_files(&input)? {
        let (_, d) = hp_core::digest::hash_file_bytes(&f).map_err(|e| StageError::io(&f, e))?;
        let name = f
            .strip_prefix(input.parent().unwrap_or(Path::new("")))
            .unwrap_or(&f)
            .display()
            .to_string();
        source.files.insert(name, d.to_string());
    }
    let mut meta = EpisodeMeta::new(&ep.id, kind.name(), source);
    let labels =
        hp_episode::merged_labels(ep).map_err(|e| StageError::bad_input(&ep.path, None, e))?;
    meta.task = labels.task.clone();
    meta.description = labels.description.clone();
    meta.labels = labels;
    meta.t0_ns = t0;
    meta.images = n_images;
    meta.cameras = match image_topics.len() {
        0 => vec![],
        1 => vec!["left".into()],
        _ => vec!["left".into(), "right".into()],
    };
    meta.image_channel_order = ChannelOrder::Rgb;
    meta.image_size = image_size.map(|(w, h)| [w, h]);
    meta.joint_names = qpos26_names
        .iter()
        .enumerate()
        .map(|(k, n)| n.clone().unwrap_or_else(|| format!("unused_{k}")))
        .collect();
    meta.repairs.insert("frames_unsynced".into(), unsynced);
    meta.repairs
        .insert("joint_states_rejected".into(), rejected[0]);
    meta.repairs.insert("images_rejected".into(), rejected[1]);
    meta.repairs.insert("commands_rejected".into(), rejected[2]);
    meta.repairs
        .insert("joint_stamps_out_of_order".into(), out_of_order);
    meta.repairs.insert("images_undecodable".into(), bad_jpeg);
    meta.repairs
        .insert("messages_lost".into(), log.lost_messages.unwrap_or(0));
    hp_episode::finish_episode(&out_dir, meta, &frames)
        .map_err(|e| StageError::internal(e.to_string()))?;
    Ok(())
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

fn is_hdf5(p: &Path) -> bool {
    use std::io::Read;
    let mut b = [0u8; 8];
    p.is_file()
        && std::fs::File::open(p)
            .and_then(|mut f| f.read_exact(&mut b))
            .is_ok()
        && &b == b"\x89HDF\r\n\x1a\n"
}

fn check_readable(log: &ReadReport, min_fraction: f64, file: &str) -> Result<(), StageError> {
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

/// The files that make up a log (a bag folder: metadata.yaml and its storage files).
fn source_files(input: &Path) -> Result<Vec<PathBuf>, StageError> {
    if input.is_dir() {
        let mut v = vec![input.join("metadata.yaml")];
        v.extend(
            hp_logs::bag2::storage_files(input)
                .map_err(|e| StageError::bad_input(input, None, e.to_string()))?
                .into_iter()
                .filter(|p| p.is_file()),
        );
        Ok(v)
    } else {
        Ok(vec![input.to_path_buf()])
    }
}
