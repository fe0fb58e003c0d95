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
mod params;
mod read;
mod sync;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use hp_core::kinematics::H1_HEAD_POS_M;
use hp_core::layout::{self, DIM, Side};
use hp_core::stage::stage_main;
use hp_core::timeline::nearest;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_episode::{ChannelOrder, EpisodeMeta, Frame, ImageRow, ImageWriter, Source};
use hp_logs::Flow;
use serde_json::json;

use crate::params::Params;
use crate::read::{check_readable, relative};

fn description() -> StageDescription {
    StageDescription::new(
        "ingest-robot",
        // 2: fingertips by the authors' hand-only model (the arm no longer moves them).
        // 3: frames.parquet without dictionary pages (the same values, other bytes).
        3,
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
        "fingertip convention: `hat` (the authors' hand-only model, arm locked at 0, scale quirk) or `clean` (the actual hand-base frame); see schemas/hp.unified-space.v1.json",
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

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("logs")?;
    let input = ep.path.clone();
    let prm = Params::from_job(job)?;
    let file_label = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    if is_hdf5(&input) {
        let file = hdf5_metno::File::open(&input).map_err(|e| {
            StageError::bad_input(&file_label, None, format!("HDF5 cannot be opened: {e}"))
        })?;
        let otv = opentv::Params {
            layout: job.param_str_list("teleop_qpos_layout")?,
            hands_normalized: job.param_bool("teleop_hands_normalized")?,
            time_offset_ms: job.param_i64("teleop_time_offset_ms")?,
            tol_ns: prm.tol_ns,
            tips: prm.tips,
            jpeg_quality: prm.jpeg_quality,
            max_gap_frames: 10,
        };
        return opentv::ingest(
            ep,
            &file,
            &prm.robot,
            job.output_dir("episodes")?,
            &otv,
            report,
        );
    }
    let qpos26_names = prm.robot.qpos26_names().map_err(StageError::from_error)?;
    let mut s = read::read(&input, &file_label, &prm, &qpos26_names)?;
    for p in &s.log.problems {
        report.warnings.push(relative(p, &input));
    }
    report.warnings.append(&mut s.notes);
    check_readable(&s.log, prm.min_fraction, &file_label)?;
    for (what, n) in &s.bad_msgs {
        report
            .warnings
            .push(format!("{n} messages skipped: {}", relative(what, &input)));
        report.count("messages_undecodable", *n);
    }
    let joint_topic = &prm.topics.joints;
    if s.joints.is_empty() {
        let have: Vec<&String> = s.log.topics.keys().collect();
        let why = match s
            .bad_msgs
            .keys()
            .find(|k| k.starts_with(&format!("{joint_topic}:")))
        {
            Some(first) => format!(
                "no usable joint states: all {} on {joint_topic} rejected ({})",
                s.rejected.joint_states, first
            ),
            None => format!("no messages on {joint_topic} (topics: {have:?})"),
        };
        return Err(StageError::bad_input(&file_label, None, why));
    }
    for (k, t) in prm.topics.images.iter().enumerate() {
        if s.cams[k].is_empty() {
            return Err(StageError::bad_input(
                &file_label,
                None,
                format!("no readable images on {t}"),
            ));
        }
    }
    let dup = s
        .joints
        .windows(2)
        .filter(|w| w[0].t_ns == w[1].t_ns)
        .count();
    if dup > 0 {
        report.count("joint_states_duplicate_time", dup as u64);
    }
    let synced = sync::frames(&s, &prm, &file_label)?;
    report.count("frames_unsynced", synced.unsynced);
    report.count("images_undecodable", synced.bad_jpeg);
    if synced.frames.len() < 2 {
        return Err(StageError::bad_input(
            &file_label,
            None,
            format!(
                "only {} frames could be synchronised (images {}, joint states {}, {} beyond {} ms, {} undecodable images)",
                synced.frames.len(),
                s.cams.first().map_or(0, Vec::len),
                s.joints.len(),
                synced.unsynced,
                prm.tol_ns as f64 / 1e6,
                synced.bad_jpeg,
            ),
        ));
    }
    write_episode(
        job,
        ep,
        &prm,
        &mut s,
        &synced,
        &qpos26_names,
        &file_label,
        report,
    )
}

/// States by forward kinematics, actions from the next state and the commands, the
/// images in frame order, and the sidecar.
#[allow(clippy::too_many_arguments)]
fn write_episode(
    job: &Job,
    ep: &hp_core::EpisodeInput,
    prm: &Params,
    s: &mut read::Streams,
    synced: &sync::Synced,
    qpos26_names: &[Option<String>],
    file_label: &str,
    report: &mut StageReport,
) -> Result<(), StageError> {
    let input = &ep.path;
    let pending = &synced.frames;
    let tol_ns = prm.tol_ns;
    let cmds = &s.commands;
    // The head slot from the head command when present (the robot has no head link).
    let identity6 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let head_at = |t: i64| -> [f64; 6] {
        match nearest(&cmds.head, t, |p| p.t_ns) {
            Some((i, d)) if d <= tol_ns => cmds.head[i].rot6d,
            _ => identity6,
        }
    };
    let mut states: Vec<[f64; DIM]> = Vec::with_capacity(pending.len());
    for (fi, p) in pending.iter().enumerate() {
        let st = prm
            .robot
            .unified_state(&s.joints[p.joint].q, head_at(p.t_ns), prm.tips)
            .map_err(|e| StageError::bad_input(file_label, Some(fi as u64), e.to_string()))?;
        states.push(st);
    }
    let mut commanded = 0u64;
    let out_dir = job.output_dir("episodes")?.to_path_buf();
    let mut images = ImageWriter::create(&out_dir.join(hp_episode::IMAGES_FILE))
        .map_err(StageError::from_error)?;
    let t0 = pending[0].t_ns;
    let mut frames: Vec<Frame> = Vec::with_capacity(pending.len());
    for (fi, p) in pending.iter().enumerate() {
        // The action at frame i: the state of frame i+1 (the last frame repeats itself).
        let mut action = states[(fi + 1).min(states.len() - 1)];
        if prm.use_commands {
            let mut any = false;
            for (side, series) in [
                (Side::Left, &cmds.left_wrist),
                (Side::Right, &cmds.right_wrist),
            ] {
                if let Some((ci, d)) = nearest(series, p.t_ns, |c| c.t_ns)
                    && d <= tol_ns
                {
                    let c = &series[ci];
                    let rot = layout::wrist_rot6d(side);
                    let pos = layout::wrist_pos(side);
                    action[rot.offset..rot.offset + 6].copy_from_slice(&c.rot6d);
                    for a in 0..3 {
                        action[pos.offset + a] = c.position_m[a] - H1_HEAD_POS_M[a];
                    }
                    any = true;
                }
            }
            if let Some((ci, d)) = nearest(&cmds.head, p.t_ns, |c| c.t_ns)
                && d <= tol_ns
            {
                action[0..6].copy_from_slice(&cmds.head[ci].rot6d);
            }
            commanded += any as u64;
        }
        let image = match p.left {
            Some(li) => {
                let row = ImageRow {
                    t_ns: s.cams[0][li].t_ns - t0,
                    left: std::mem::take(&mut s.cams[0][li].data),
                    right: p.right.map(|ri| s.cams[1][ri].data.clone()),
                };
                Some(images.push(row).map_err(StageError::from_error)?)
            }
            None => None,
        };
        frames.push(Frame {
            t_ns: p.t_ns - t0,
            state: states[fi],
            action,
            joint_pos: Some(s.joints[p.joint].qpos26.clone()),
            image,
            state_hat_extras: None,
            action_hat_extras: None,
            hand_keypoints: None,
        });
    }
    let n_images = images.finish().map_err(StageError::from_error)?;
    report.count("frames_written", frames.len() as u64);
    report.count("frames_with_command", commanded);

    let mut source = Source {
        format: s.log.format.clone(),
        ..Default::default()
    };
    for f in source_files(input)? {
        let (_, d) = hp_core::digest::hash_file_bytes(&f).map_err(|e| StageError::io(&f, e))?;
        let name = f
            .strip_prefix(input.parent().unwrap_or(Path::new("")))
            .unwrap_or(&f)
            .display()
            .to_string();
        source.files.insert(name, d.to_string());
    }
    let mut meta = EpisodeMeta::new(&ep.id, prm.kind.name(), source);
    let labels = hp_episode::merged_labels(ep)
        .map_err(|e| StageError::bad_input(&ep.path, None, e.to_string()))?;
    meta.task = labels.task.clone();
    meta.description = labels.description.clone();
    meta.labels = labels;
    meta.t0_ns = t0;
    meta.images = n_images;
    meta.cameras = match prm.topics.images.len() {
        0 => vec![],
        1 => vec!["left".into()],
        _ => vec!["left".into(), "right".into()],
    };
    meta.image_channel_order = ChannelOrder::Rgb;
    meta.image_size = synced.image_size.map(|(w, h)| [w, h]);
    meta.joint_names = qpos26_names
        .iter()
        .enumerate()
        .map(|(k, n)| n.clone().unwrap_or_else(|| format!("unused_{k}")))
        .collect();
    let r = &s.rejected;
    for (name, n) in [
        ("frames_unsynced", synced.unsynced),
        ("joint_states_rejected", r.joint_states),
        ("images_rejected", r.images),
        ("commands_rejected", r.commands),
        ("joint_stamps_out_of_order", s.joint_stamps_out_of_order),
        ("images_undecodable", synced.bad_jpeg),
        ("messages_lost", s.log.lost_messages.unwrap_or(0)),
    ] {
        meta.repairs.insert(name.into(), n);
    }
    hp_episode::finish_episode(&out_dir, meta, &frames).map_err(StageError::from_error)?;
    Ok(())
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
