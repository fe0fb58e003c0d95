//! The authors' raw human recording (`hat-reference.md` §1.1, §2.2): `episode_<k>.hdf5`
//! (`/obs/timestamp`, `/action/cmd/*` already in the processed frame conventions of §1.3),
//! `episode_<k>_meta.json`, `episode_<k>_stereo.mp4`, `episode_<k>_vid_timestamps.json`.
//!
//! Steps, as the authors' post-processing does them, with the repairs it does silently
//! made explicit and counted:
//! 1. tracking loss: pose frames with a zero-determinant or non-finite matrix, non-finite
//!    keypoints, or a wrist moving faster than `max_wrist_speed_m_s` are bad; runs of at
//!    most `max_gap_frames` are interpolated (slerp for rotations, lerp otherwise), runs at
//!    either end held, longer runs quarantine the episode;
//! 2. the video frames, minus the last `drop_tail_s` (the thumbs-up gesture);
//! 3. each video frame matched to the nearest pose timestamp; farther than
//!    `match_tolerance_ms` fails the episode, as theirs does;
//! 4. action = the matched command in the unified space; state[t] = action[t-1]
//!    (state[0] = action[0]) with the head slot zeroed;
//! 5. images: split side by side (mono: left = right), crop 4:3, INTER_AREA 320×240, JPEG.

use std::collections::BTreeMap;
use std::path::Path;

use hdf5_metno as hdf5;
use hp_core::layout::{self, DIM};
use hp_core::timeline::nearest;
use hp_core::{EpisodeInput, StageError, StageReport};
use hp_episode::{ChannelOrder, EpisodeMeta, Frame, ImageRow, ImageWriter, Source};

use hp_capture::cmd::{Pose, repair, unified};
use hp_capture::video;
pub(crate) use hp_capture::{companion, name_of};

pub struct Params {
    pub drop_tail_s: f64,
    pub match_tolerance_ms: f64,
    pub max_gap_frames: usize,
    pub max_wrist_speed_m_s: f64,
    pub jpeg_quality: u8,
    pub skip_description: String,
}

pub fn ingest(
    ep: &EpisodeInput,
    file: &hdf5::File,
    out_dir: &Path,
    prm: &Params,
    report: &mut StageReport,
) -> Result<(), StageError> {
    let h5name = name_of(&ep.path);
    let bad = |f: &str, frame: Option<u64>, why: String| StageError::bad_input(f, frame, why);

    // Meta and language.
    let meta_path = companion(ep, "meta", "_meta.json");
    let meta_text = std::fs::read_to_string(&meta_path)
        .map_err(|e| bad(&name_of(&meta_path), None, format!("unreadable: {e}")))?;
    let meta_json: serde_json::Value = serde_json::from_str(&meta_text)
        .map_err(|e| bad(&name_of(&meta_path), None, format!("not JSON: {e}")))?;
    let description = meta_json["description"].as_str().map(str::to_string);
    if description.as_deref() == Some(prm.skip_description.as_str()) {
        return Err(bad(
            &name_of(&meta_path),
            None,
            format!(
                "described as \"{}\": skipped, as the authors do",
                prm.skip_description
            ),
        ));
    }

    // Poses (the processed cmd frames), None where tracking was lost.
    let (ts, poses) =
        hp_capture::cmd::load(file, "").map_err(|e| bad(&h5name, e.frame, e.reason))?;
    // Video frames and their timestamps.
    let vts_path = companion(ep, "video_timestamps", "_vid_timestamps.json");
    let vname_ts = name_of(&vts_path);
    let vts_json: serde_json::Value = std::fs::read_to_string(&vts_path)
        .map_err(|e| bad(&vname_ts, None, format!("unreadable: {e}")))
        .and_then(|t| {
            serde_json::from_str(&t).map_err(|e| bad(&vname_ts, None, format!("not JSON: {e}")))
        })?;
    let vts: Vec<f64> = vts_json["video_frame_timestamps"]
        .as_array()
        .and_then(|a| a.iter().map(|v| v.as_f64()).collect())
        .ok_or_else(|| {
            bad(
                &vname_ts,
                None,
                "no `video_frame_timestamps` number list".into(),
            )
        })?;
    let video_path = companion(ep, "video", "_stereo.mp4");
    let vname = name_of(&video_path);
    let frames_in = video::Frames::open(&video_path).map_err(|e| bad(&vname, None, e))?;
    let (w, h) = (frames_in.width, frames_in.height);
    let stereo = video::is_side_by_side(w, h);
    if h * 4 / 3 > if stereo { w / 2 } else { w } {
        return Err(bad(
            &vname,
            None,
            format!("{w}x{h} is narrower than 4:3 per eye"),
        ));
    }
    let mut src = Mp4 {
        frames: frames_in,
        w,
        h,
        stereo,
        quality: prm.jpeg_quality,
        name: vname.clone(),
    };
    let mut source = Source {
        format: "hat-recording".into(),
        ..Default::default()
    };
    for p in [&ep.path, &meta_path, &video_path, &vts_path] {
        let (_, d) = hp_core::digest::hash_file_bytes(p).map_err(|e| StageError::io(p, e))?;
        source.files.insert(name_of(p), d.to_string());
    }
    if let Some(obj) = meta_json.as_object() {
        source.attrs = obj
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect::<BTreeMap<_, _>>();
    }
    let names = Names {
        poses: h5name.clone(),
        frames: vname_ts,
        video: vname,
    };
    assemble(
        ep,
        out_dir,
        prm,
        report,
        &ts,
        poses,
        &vts,
        &mut src,
        stereo,
        source,
        description,
        &names,
    )
}

/// One frame's left JPEG and, for stereo, the right.
pub(crate) type StereoJpeg = (Vec<u8>, Option<Vec<u8>>);

/// Where the frames' images come from.
pub(crate) trait FrameSource {
    /// The next frame's left and right JPEG, or `None` when the images end.
    fn next(&mut self, i: usize) -> Result<Option<StereoJpeg>, StageError>;
}

/// The authors' side-by-side mp4: decoded, split, cropped, resized, JPEG-encoded.
struct Mp4 {
    frames: video::Frames,
    w: usize,
    h: usize,
    stereo: bool,
    quality: u8,
    name: String,
}

impl FrameSource for Mp4 {
    fn next(&mut self, i: usize) -> Result<Option<StereoJpeg>, StageError> {
        let Some(rgb) = self
            .frames
            .next_frame()
            .map_err(|e| StageError::bad_input(&self.name, Some(i as u64), e))?
        else {
            return Ok(None);
        };
        let enc = |right: bool| {
            let eye = video::eye_320x240(rgb, self.w, self.h, right);
            hp_episode::jpeg::encode_rgb(&eye, video::OUT_W, video::OUT_H, self.quality)
                .map_err(StageError::from_error)
        };
        let left = enc(false)?;
        let right = if self.stereo { Some(enc(true)?) } else { None };
        Ok(Some((left, right)))
    }
}

/// File names for error messages: of the poses, of the frame timestamps, of the images.
pub(crate) struct Names {
    pub poses: String,
    pub frames: String,
    pub video: String,
}

/// The steps every human capture shares once its poses (in the processed cmd frames, or
/// `None` where tracking was lost) and frame times are known: jump detection, repair,
/// tail drop, matching, 54-D action/state, images, the sidecar.
#[allow(clippy::too_many_arguments)]
pub(crate) fn assemble(
    ep: &EpisodeInput,
    out_dir: &Path,
    prm: &Params,
    report: &mut StageReport,
    ts: &[f64],
    mut poses: Vec<Option<Pose>>,
    vts: &[f64],
    src: &mut dyn FrameSource,
    stereo: bool,
    mut source: Source,
    description: Option<String>,
    names: &Names,
) -> Result<(), StageError> {
    let bad = |f: &str, frame: Option<u64>, why: String| StageError::bad_input(f, frame, why);
    let n = ts.len();
    let lost = poses.iter().filter(|p| p.is_none()).count() as u64;
    // Impossible jumps: a wrist faster than the limit relative to the last good frame.
    let mut jumps = 0u64;
    let mut last: Option<usize> = None;
    for i in 0..n {
        let Some(p) = &poses[i] else { continue };
        if let Some(j) = last {
            let q = poses[j].as_ref().expect("last good");
            let dt = ts[i] - ts[j];
            let fast =
                (1..3).any(|k| (p.mats[k].1 - q.mats[k].1).norm() > prm.max_wrist_speed_m_s * dt);
            if fast {
                poses[i] = None;
                jumps += 1;
                continue;
            }
        }
        last = Some(i);
    }
    let (interpolated, held) = repair(&mut poses, ts, prm.max_gap_frames).map_err(|(a, b)| {
        bad(
            &names.poses,
            Some(a as u64),
            format!(
                "tracking lost for {} pose frames ({a}..={b}), more than max_gap_frames = {}",
                b - a + 1,
                prm.max_gap_frames
            ),
        )
    })?;
    let poses: Vec<Pose> = poses.into_iter().map(|p| p.expect("repaired")).collect();
    let fps = if vts.len() > 1 {
        (vts.len() - 1) as f64 / (vts[vts.len() - 1] - vts[0])
    } else {
        30.0
    };
    let drop = (prm.drop_tail_s * fps).round() as usize;
    let keep = vts.len().saturating_sub(drop);
    if keep < 2 {
        return Err(bad(
            &names.frames,
            None,
            format!(
                "{} frames: nothing left after dropping the last {} s",
                vts.len(),
                prm.drop_tail_s
            ),
        ));
    }
    // Match every kept frame first (a failure must not leave half an episode).
    let tol = prm.match_tolerance_ms / 1e3;
    let mut matched = Vec::with_capacity(keep);
    for (i, &t) in vts.iter().take(keep).enumerate() {
        let (best, dt) = nearest(ts, t, |&x| x).expect("poses are not empty");
        if dt > tol {
            return Err(bad(
                &names.frames,
                Some(i as u64),
                format!(
                    "video frame {i} is {:.0} ms from the nearest pose (limit {} ms)",
                    dt * 1e3,
                    prm.match_tolerance_ms
                ),
            ));
        }
        matched.push(best);
    }
    let actions: Vec<[f64; DIM]> = matched.iter().map(|&j| unified(&poses[j])).collect();
    let mut images = ImageWriter::create(&out_dir.join(hp_episode::IMAGES_FILE))
        .map_err(StageError::from_error)?;
    let t0 = vts[0];
    let mut frames = Vec::with_capacity(keep);
    let mut decoded = 0usize;
    for i in 0..keep {
        let Some((left, right)) = src.next(i)? else {
            break;
        };
        decoded += 1;
        let t_ns = ((vts[i] - t0) * 1e9).round() as i64;
        let row = images
            .push(ImageRow { t_ns, left, right })
            .map_err(StageError::from_error)?;
        let mut state = if i == 0 { actions[0] } else { actions[i - 1] };
        let head = layout::field("head_rot6d").expect("field");
        state[head.offset..head.offset + head.len].fill(0.0);
        frames.push(Frame {
            t_ns,
            state,
            action: actions[i],
            joint_pos: None,
            image: Some(row),
            state_hat_extras: None,
            action_hat_extras: None,
            hand_keypoints: Some(
                poses[matched[i]]
                    .kps
                    .iter()
                    .flatten()
                    .flat_map(|p| [p.x, p.y, p.z])
                    .collect(),
            ),
        });
    }
    let n_images = images.finish().map_err(StageError::from_error)?;
    if decoded < keep {
        report.warnings.push(format!(
            "{}: {decoded} frames of images, {keep} timestamps (after the tail drop): the images end first; so does the episode",
            names.video
        ));
    }
    if decoded < 2 {
        return Err(bad(
            &names.video,
            None,
            format!("only {decoded} frames of images decode"),
        ));
    }
    let last_t = vts[decoded - 1];
    let poses_unused = ts.iter().filter(|&&t| t > last_t + tol).count() as u64;
    let counts = [
        ("poses_tracking_lost", lost),
        ("poses_impossible_jump", jumps),
        ("poses_interpolated", interpolated),
        ("poses_held", held),
        ("video_frames_dropped_tail", drop.min(vts.len()) as u64),
        ("video_frames_missing", (keep - decoded) as u64),
    ];
    for (k, v) in counts {
        report.count(k, v);
    }
    report.count("poses_after_video", poses_unused);
    source
        .attrs
        .entry("hp.fps".into())
        .or_insert(serde_json::json!(fps));
    let mut meta = EpisodeMeta::new(&ep.id, "human", source);
    let labels = hp_episode::merged_labels(ep)
        .map_err(|e| StageError::bad_input(&names.poses, None, e.to_string()))?;
    meta.task = labels.task.clone();
    meta.description = labels.description.clone().or(description);
    meta.labels = labels;
    meta.t0_ns = (t0 * 1e9).round() as i64;
    meta.images = n_images;
    meta.cameras = if stereo {
        vec!["left".into(), "right".into()]
    } else {
        vec!["left".into()]
    };
    meta.image_channel_order = ChannelOrder::Rgb;
    meta.image_size = Some([video::OUT_W as u32, video::OUT_H as u32]);
    for (k, v) in counts {
        meta.repairs.insert(k.into(), v);
    }
    report.count("frames_written", frames.len() as u64);
    hp_episode::finish_episode(out_dir, meta, &frames).map_err(StageError::from_error)?;
    Ok(())
}
