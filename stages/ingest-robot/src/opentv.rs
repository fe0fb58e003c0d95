//! The OpenTeleVision teleop HDF5 (`hat-reference.md` §1.4): `/obs/timestamp` (s),
//! `/obs/qpos` (28 values where 26 were meant: two extra waist joints), `/action/cmd/*`
//! (the operator's VR command in the unified frames, as in human recordings), and the
//! side-by-side `_stereo.mp4` with `_vid_timestamps.json`.
//!
//! Frames follow the video. Each takes the qpos row nearest its timestamp (pose times are
//! `trunc(s·1000) − 10 ms`, as `utils_fk` does) for the state (FK, the Inspire hand
//! values mapped back from [0, 1] with 1 = open) and the command nearest it for the
//! action (the authors' robot actions are the VR command, not FK). The order of the 28
//! values is not settled by the authors' code; `teleop_qpos_layout` names each slot.

use std::path::Path;

use hdf5_metno as hdf5;
use hp_capture::{cmd, companion, name_of, video};
use hp_core::kinematics::{Robot, TipConvention};
use hp_core::layout::{self, DIM, INSPIRE_LOWER, INSPIRE_UPPER};
use hp_core::timeline::nearest_where;
use hp_core::{EpisodeInput, StageError, StageReport};
use hp_episode::{ChannelOrder, EpisodeMeta, Frame, ImageRow, ImageWriter, Source};

pub struct Params {
    pub layout: Vec<String>,
    pub hands_normalized: bool,
    pub time_offset_ms: i64,
    pub tol_ns: i64,
    pub tips: TipConvention,
    pub jpeg_quality: u8,
    pub max_gap_frames: usize,
}

pub fn ingest(
    ep: &EpisodeInput,
    file: &hdf5::File,
    robot: &Robot,
    out_dir: &Path,
    prm: &Params,
    report: &mut StageReport,
) -> Result<(), StageError> {
    let h5 = name_of(&ep.path);
    let bad = |f: &str, frame: Option<u64>, why: String| StageError::bad_input(f, frame, why);
    let (ts_s, poses) = cmd::load(file, "").map_err(|e| bad(&h5, e.frame, e.reason))?;
    let n = ts_s.len();
    let qd = file
        .dataset("obs/qpos")
        .map_err(|_| bad(&h5, None, "no `/obs/qpos` dataset".into()))?;
    let shape = qd.shape();
    if shape.len() != 2 || shape[0] != n || shape[1] != prm.layout.len() {
        return Err(bad(
            &h5,
            None,
            format!(
                "`/obs/qpos` has shape {shape:?}, expected ({n}, {}) as `teleop_qpos_layout` names",
                prm.layout.len()
            ),
        ));
    }
    let qraw = hp_capture::read_checked::<f64>(&qd, "/obs/qpos").map_err(|e| bad(&h5, None, e))?;
    let names26 = robot.qpos26_names().map_err(StageError::from_error)?;
    let slot: Vec<Option<usize>> = names26
        .iter()
        .map(|n| {
            n.as_ref()
                .and_then(|n| prm.layout.iter().position(|l| l == n))
        })
        .collect();
    if let Some(k) = (0..26).find(|&k| names26[k].is_some() && slot[k].is_none()) {
        return Err(StageError::internal(format!(
            "parameter `teleop_qpos_layout` does not name `{}`",
            names26[k].as_deref().unwrap_or("?")
        )));
    }
    let w = prm.layout.len();
    let qpos26: Vec<Option<[f64; 26]>> = (0..n)
        .map(|i| {
            let row = &qraw[i * w..(i + 1) * w];
            let mut v = [0.0; 26];
            for k in 0..26 {
                let Some(s) = slot[k] else { continue };
                let x = row[s];
                if !x.is_finite() {
                    return None;
                }
                // Hand slots: 7..13 and 20..26 of the 26-D vector, in HAND_ORDER.
                let hand = k % 13;
                v[k] = if prm.hands_normalized && hand >= 7 {
                    let j = hand - 7;
                    (1.0 - x) * (INSPIRE_UPPER[j] - INSPIRE_LOWER[j]) + INSPIRE_LOWER[j]
                } else {
                    x
                };
            }
            Some(v)
        })
        .collect();
    let rejected = qpos26.iter().filter(|q| q.is_none()).count() as u64;
    // The authors' clock: integer milliseconds, 10 ms earlier. Clocks are bounded by
    // |t| < 4e9 s (year 2096 as epoch seconds) so that nanoseconds and their differences
    // fit i64: epoch milliseconds written as seconds do not.
    let t_ns: Vec<i64> = ts_s
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let t = (s * 1000.0).trunc();
            (t.is_finite() && t.abs() < 4.0e12)
                .then(|| (t as i64).checked_add(prm.time_offset_ms))
                .flatten()
                .filter(|m| m.abs() < 4_000_000_000_000)
                .map(|m| m * 1_000_000)
                .ok_or_else(|| {
                    bad(
                        &h5,
                        Some(i as u64),
                        format!(
                            "timestamp {s:?} s is not a clock time (|t| < 4e9 s; epoch milliseconds written as seconds?)"
                        ),
                    )
                })
        })
        .collect::<Result<_, _>>()?;
    let mut poses = poses;
    let lost = poses.iter().filter(|p| p.is_none()).count() as u64;
    let (interp, held) = cmd::repair(&mut poses, &ts_s, prm.max_gap_frames).map_err(|(a, b)| {
        bad(
            &h5,
            Some(a as u64),
            format!("the command's tracking is lost for pose frames {a}..={b}"),
        )
    })?;
    let poses: Vec<cmd::Pose> = poses.into_iter().map(|p| p.expect("repaired")).collect();

    let vts_path = companion(ep, "video_timestamps", "_vid_timestamps.json");
    let vts: Vec<f64> = std::fs::read_to_string(&vts_path)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|j| {
            j["video_frame_timestamps"]
                .as_array()
                .and_then(|a| a.iter().map(|v| v.as_f64()).collect())
        })
        .ok_or_else(|| {
            bad(
                &name_of(&vts_path),
                None,
                "unreadable, or no `video_frame_timestamps` list".into(),
            )
        })?;
    if let Some((i, vt)) = vts
        .iter()
        .enumerate()
        .find(|(_, v)| !(v.is_finite() && v.abs() < 4.0e9))
    {
        return Err(bad(
            &name_of(&vts_path),
            Some(i as u64),
            format!("video_frame_timestamps[{i}] = {vt:?} s is not a clock time (|t| < 4e9 s)"),
        ));
    }
    let video_path = companion(ep, "video", "_stereo.mp4");
    let vname = name_of(&video_path);
    let mut frames_in = video::Frames::open(&video_path).map_err(|e| bad(&vname, None, e))?;
    let (vw, vh) = (frames_in.width, frames_in.height);
    let stereo = video::is_side_by_side(vw, vh);
    let mut images = ImageWriter::create(&out_dir.join(hp_episode::IMAGES_FILE))
        .map_err(StageError::from_error)?;
    let mut states: Vec<[f64; DIM]> = Vec::new();
    let mut frames: Vec<Frame> = Vec::new();
    let mut unsynced = 0u64;
    let mut t0: Option<i64> = None;
    for (i, &vt) in vts.iter().enumerate() {
        let Some(rgb) = frames_in
            .next_frame()
            .map_err(|e| bad(&vname, Some(i as u64), e))?
        else {
            break;
        };
        let tv = (vt * 1e9).round() as i64;
        let (Some((qi, dq)), Some((ci, dc))) = (
            nearest_where(&t_ns, tv, |k| qpos26[k].is_some()),
            nearest_where(&t_ns, tv, |_| true),
        ) else {
            unsynced += 1;
            continue;
        };
        if dq > prm.tol_ns || dc > prm.tol_ns {
            unsynced += 1;
            continue;
        }
        let v = qpos26[qi].expect("valid");
        let q = robot
            .q_from_qpos26(&v)
            .map_err(|e| bad(&h5, Some(qi as u64), e.to_string()))?;
        let action = cmd::unified(&poses[ci]);
        let mut head6 = [0.0; 6];
        head6.copy_from_slice(&action[0..6]);
        let state = robot
            .unified_state(&q, head6, prm.tips)
            .map_err(|e| bad(&h5, Some(qi as u64), e.to_string()))?;
        let enc = |right: bool| {
            let eye = video::eye_320x240(rgb, vw, vh, right);
            hp_episode::jpeg::encode_rgb(&eye, video::OUT_W, video::OUT_H, prm.jpeg_quality)
                .map_err(StageError::from_error)
        };
        let left = enc(false)?;
        let right = if stereo { Some(enc(true)?) } else { None };
        let base = *t0.get_or_insert(tv);
        let row = images
            .push(ImageRow {
                t_ns: tv - base,
                left,
                right,
            })
            .map_err(StageError::from_error)?;
        states.push(state);
        frames.push(Frame {
            t_ns: tv - base,
            state,
            action,
            joint_pos: Some(v.to_vec()),
            image: Some(row),
            state_hat_extras: None,
            action_hat_extras: None,
            hand_keypoints: None,
        });
    }
    let n_images = images.finish().map_err(StageError::from_error)?;
    if frames.len() < 2 {
        return Err(bad(
            &vname,
            None,
            format!("only {} frames synchronise with the poses", frames.len()),
        ));
    }
    let meta_path = companion(ep, "meta", "_meta.json");
    let meta_json: Option<serde_json::Value> = std::fs::read_to_string(&meta_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let mut source = Source {
        format: "opentv-hdf5".into(),
        ..Default::default()
    };
    for p in [&ep.path, &video_path, &vts_path, &meta_path] {
        if p.is_file() {
            let (_, d) = hp_core::digest::hash_file_bytes(p).map_err(|e| StageError::io(p, e))?;
            source.files.insert(name_of(p), d.to_string());
        }
    }
    if let Some(obj) = meta_json.as_ref().and_then(|m| m.as_object()) {
        source.attrs = obj.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    }
    let mut meta = EpisodeMeta::new(&ep.id, robot.kind.name(), source);
    let labels = hp_episode::merged_labels(ep)
        .map_err(|e| StageError::bad_input(&h5, None, e.to_string()))?;
    meta.task = labels.task.clone();
    meta.description = labels.description.clone().or_else(|| {
        meta_json
            .as_ref()
            .and_then(|m| m["description"].as_str().map(str::to_string))
    });
    meta.labels = labels;
    meta.t0_ns = t0.unwrap_or(0);
    meta.images = n_images;
    meta.cameras = if stereo {
        vec!["left".into(), "right".into()]
    } else {
        vec!["left".into()]
    };
    meta.image_channel_order = ChannelOrder::Rgb;
    meta.image_size = Some([video::OUT_W as u32, video::OUT_H as u32]);
    meta.joint_names = names26
        .iter()
        .enumerate()
        .map(|(k, n)| n.clone().unwrap_or_else(|| format!("unused_{k}")))
        .collect();
    for (k, v) in [
        ("joint_states_rejected", rejected),
        ("frames_unsynced", unsynced),
        ("poses_tracking_lost", lost),
        ("poses_interpolated", interp),
        ("poses_held", held),
    ] {
        meta.repairs.insert(k.into(), v);
        report.count(k, v);
    }
    report.count("frames_written", frames.len() as u64);
    let _ = layout::DIM;
    hp_episode::finish_episode(out_dir, meta, &frames).map_err(StageError::from_error)?;
    Ok(())
}
