//! A native MCAP capture (`schemas/synth.md`): what a headset app records, before the
//! authors' conventions are applied. ROS 2 CDR messages, decoded by the schemas in the
//! file:
//! - `/xr/head` `geometry_msgs/PoseStamped`: the head in the y-up XR world;
//! - `/xr/left_hand`, `/xr/right_hand` `geometry_msgs/PoseArray`: the 25 WebXR joints
//!   (joint 0 = the wrist, whose orientation is the tracked wrist frame); an empty array
//!   or a zero quaternion is lost tracking;
//! - `/camera/left/compressed`, `/camera/right/compressed` `foxglove_msgs/CompressedImage`:
//!   320×240 JPEG, kept as stored (never re-encoded).
//!
//! The conventions (y-up → z-up, hand → Inspire, head translation subtracted, landmarks
//! in the hand-base frame) are applied here by hp-core's `human` module; the rest is the
//! shared path of `recording::assemble`.

use std::collections::BTreeMap;
use std::path::Path;

use hp_core::geometry::{Pose as GPose, frame};
use hp_core::human;
use hp_core::timeline::nearest;
use hp_core::{EpisodeInput, StageError, StageReport};
use hp_episode::Source;
use hp_logs::{Connection, Decoder, Flow, RawMessage};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::recording::{self, FrameSource, Names, Params, StereoJpeg, name_of};
use hp_capture::cmd::Pose;

const HEAD: &str = "/xr/head";
const HANDS: [&str; 2] = ["/xr/left_hand", "/xr/right_hand"];
const CAMS: [&str; 2] = ["/camera/left/compressed", "/camera/right/compressed"];

type Xr = ([f64; 3], [f64; 4]);

fn rot(q: &[f64; 4]) -> Option<UnitQuaternion<f64>> {
    let raw = Quaternion::new(q[3], q[0], q[1], q[2]);
    (raw.coords.iter().all(|v| v.is_finite()) && raw.norm() > 0.5)
        .then(|| UnitQuaternion::from_quaternion(raw))
}

struct Stored {
    left: Vec<(i64, Vec<u8>)>,
    right: Vec<(i64, Vec<u8>)>,
    tol_ns: i64,
}

impl FrameSource for Stored {
    fn next(&mut self, i: usize) -> Result<Option<StereoJpeg>, StageError> {
        let Some((t, l)) = self.left.get(i) else {
            return Ok(None);
        };
        let r = self
            .right
            .iter()
            .min_by_key(|(tr, _)| (tr - t).abs())
            .filter(|(tr, _)| (tr - t).abs() <= self.tol_ns)
            .map(|(_, b)| b.clone());
        Ok(Some((l.clone(), r)))
    }
}

pub fn ingest(
    ep: &EpisodeInput,
    out_dir: &Path,
    prm: &Params,
    report: &mut StageReport,
) -> Result<(), StageError> {
    let name = name_of(&ep.path);
    let bad = |frame: Option<u64>, why: String| StageError::bad_input(&name, frame, why);
    let mut decoders: BTreeMap<u32, Decoder> = BTreeMap::new();
    let mut head: Vec<(i64, Option<Xr>)> = Vec::new();
    let mut hands: [Vec<(i64, Vec<Xr>)>; 2] = [Vec::new(), Vec::new()];
    let mut cams: [Vec<(i64, Vec<u8>)>; 2] = [Vec::new(), Vec::new()];
    let mut undecodable = 0u64;
    let mut bad_time = 0u64;
    let mut on_msg = |c: &Connection, m: RawMessage<'_>| -> Flow {
        let known = c.topic == HEAD
            || HANDS.contains(&c.topic.as_str())
            || CAMS.contains(&c.topic.as_str());
        if !known {
            return Flow::Continue;
        }
        let dec = decoders.entry(c.id).or_insert_with(|| Decoder::new(c));
        let Ok(v) = dec.decode(&c.topic, m.data) else {
            undecodable += 1;
            return Flow::Continue;
        };
        // The header stamp when set (> 0), else the log time where it fits the i64 clock
        // (< 2^63 ns); a message with neither has no time and is counted, not used.
        let t_log = i64::try_from(m.log_time_ns).ok();
        let mut when = |stamp: Option<i64>| {
            let t = stamp.filter(|&s| s > 0).or(t_log);
            bad_time += u64::from(t.is_none());
            t
        };
        if c.topic == HEAD {
            match hp_logs::typed::pose_stamped(&v) {
                Ok(p) => {
                    if let Some(t) = when(p.stamp_ns) {
                        head.push((t, Some((p.position_m, p.orientation_xyzw))));
                    }
                }
                Err(_) => undecodable += 1,
            }
        } else if let Some(k) = HANDS.iter().position(|t| *t == c.topic) {
            match hp_logs::typed::pose_array(&v) {
                Ok((stamp, poses)) => {
                    if let Some(t) = when(stamp) {
                        hands[k].push((t, poses));
                    }
                }
                Err(_) => undecodable += 1,
            }
        } else if let Some(k) = CAMS.iter().position(|t| *t == c.topic) {
            match hp_logs::typed::any_compressed_image(v) {
                Ok(img) => {
                    if let Some(t) = when(img.stamp_ns) {
                        cams[k].push((t, img.data));
                    }
                }
                Err(_) => undecodable += 1,
            }
        }
        Flow::Continue
    };
    let log =
        hp_logs::read(&ep.path, &mut |_| {}, &mut on_msg).map_err(|e| bad(None, e.to_string()))?;
    for p in &log.problems {
        report
            .warnings
            .push(p.replace(&format!("{}", ep.path.display()), &name));
    }
    if log.truncated {
        report.count("captures_truncated", 1);
    }
    report.count("messages_undecodable", undecodable);
    report.count("messages_without_time", bad_time);
    for (t, v) in [
        (HEAD, head.len()),
        (HANDS[0], hands[0].len()),
        (HANDS[1], hands[1].len()),
        (CAMS[0], cams[0].len()),
    ] {
        if v == 0 {
            return Err(bad(None, format!("no readable messages on {t}")));
        }
    }
    head.sort_by_key(|h| h.0);
    for h in &mut hands {
        h.sort_by_key(|x| x.0);
    }
    for c in &mut cams {
        c.sort_by_key(|x| x.0);
    }
    if let Some(i) = (1..head.len()).find(|&i| head[i].0 <= head[i - 1].0) {
        return Err(bad(
            Some(i as u64),
            format!("{HEAD} stamps go backwards or repeat"),
        ));
    }
    if let Some((k, _)) = cams
        .iter()
        .flatten()
        .enumerate()
        .find(|(_, (_, b))| hp_episode::jpeg_size(b) != Some((320, 240)))
    {
        return Err(bad(
            Some(k as u64),
            "native capture images must be 320x240 JPEGs (resizing them is not supported yet)"
                .into(),
        ));
    }
    // Each head sample is a pose frame; hands are matched by stamp (20 ms).
    let near = |xs: &[(i64, Vec<Xr>)], t: i64| -> Option<Vec<Xr>> {
        nearest(xs, t, |x| x.0)
            .filter(|&(_, d)| d <= 20_000_000)
            .map(|(i, _)| xs[i].1.clone())
    };
    let mut ts = Vec::with_capacity(head.len());
    let mut poses: Vec<Option<Pose>> = Vec::with_capacity(head.len());
    for (t, h) in &head {
        ts.push(*t as f64 * 1e-9);
        poses.push((|| {
            let (hp, hq) = (*h)?;
            let head_xr: GPose<frame::XrWorld, frame::Head> =
                GPose::new(rot(&hq)?.to_rotation_matrix(), Vector3::from(hp));
            if !hp.iter().all(|v| v.is_finite()) {
                return None;
            }
            let world_head = human::head_in_world(&head_xr);
            let mut mats = [(*world_head.rotation.matrix(), world_head.translation_m); 3];
            let mut kps = [[Vector3::zeros(); 25]; 2];
            for s in 0..2 {
                let joints = near(&hands[s], *t)?;
                if joints.len() != human::WEBXR_JOINTS {
                    return None;
                }
                let (wp, wq) = joints[0];
                let wrist_xr: GPose<frame::XrWorld, frame::XrWrist> =
                    GPose::new(rot(&wq)?.to_rotation_matrix(), Vector3::from(wp));
                let pts: Vec<Vector3<f64>> =
                    joints.iter().map(|(p, _)| Vector3::from(*p)).collect();
                if !pts.iter().all(|p| p.iter().all(|v| v.is_finite())) {
                    return None;
                }
                let base = human::wrist_in_unified(&wrist_xr, &world_head);
                mats[1 + s] = (*base.rotation.matrix(), base.translation_m);
                for (dst, src) in kps[s]
                    .iter_mut()
                    .zip(human::landmarks_in_hand_base(&wrist_xr, &pts))
                {
                    *dst = src;
                }
            }
            Some(Pose { mats, kps })
        })());
    }
    let vts: Vec<f64> = cams[0].iter().map(|(t, _)| *t as f64 * 1e-9).collect();
    let stereo = !cams[1].is_empty();
    let [left, right] = cams;
    let mut src = Stored {
        left,
        right,
        tol_ns: (prm.match_tolerance_ms * 1e6) as i64,
    };
    let mut source = Source {
        format: log.format.clone(),
        ..Default::default()
    };
    let (_, d) =
        hp_core::digest::hash_file_bytes(&ep.path).map_err(|e| StageError::io(&ep.path, e))?;
    source.files.insert(name.clone(), d.to_string());
    let names = Names {
        poses: name.clone(),
        frames: name.clone(),
        video: name.clone(),
    };
    recording::assemble(
        ep, out_dir, prm, report, &ts, poses, &vts, &mut src, stereo, source, None, &names,
    )
}
