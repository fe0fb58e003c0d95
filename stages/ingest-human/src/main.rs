//! `ingest-human`: human demonstrations → canonical episodes (`hp.episode/1`).
//!
//! Reads now: **PH2D processed HDF5** (`processed_episode_<k>.hdf5`, the authors' layout:
//! 128-D `action` / `observation.state`, zero-padded JPEG rows stored with R and B
//! swapped, `description` / `embodiment` / `sim` attributes), losslessly: the 54-D
//! fields plus the 35 other slots of the 128-D vector, JPEG bytes as stored (padding
//! removed, row length kept), the channel order recorded. Robot PH2D files (ids not
//! starting with 1) read the same way; their embodiment comes from the attribute.
//!
//! And the authors' **raw recording layout** (`episode_<k>.hdf5` with `/obs/timestamp`
//! and `/action/cmd/*`, `_meta.json`, the side-by-side `_stereo.mp4` decoded by ffmpeg,
//! `_vid_timestamps.json`): see `recording.rs`.
//!
//! And a **native MCAP capture** (raw y-up XR poses + stored 320×240 JPEG stereo;
//! `schemas/synth.md`): see `native.rs`.

mod native;
mod recording;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::ExitCode;

use hdf5_metno as hdf5;
use hp_core::h5shape::{self, DatasetInfo};
use hp_core::kinematics::{Robot, RobotKind, TipConvention};
use hp_core::layout::{self, DIM, HAT_DIM};
use hp_core::stage::stage_main;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_episode::{ChannelOrder, EpisodeMeta, Frame, HAT_EXTRAS_DIM, ImageRow, ImageWriter, Source};
use serde_json::json;

fn description() -> StageDescription {
    StageDescription::new(
        "ingest-human",
        // 4: frames.parquet without dictionary pages (the same values, other bytes).
        4,
        StageKind::Map,
        "human demonstrations (PH2D processed HDF5, the authors' raw recordings) -> canonical episodes",
    )
    .input(
        "captures",
        PortKind::Episode,
        "raw.human-capture/1",
        "one capture per episode: a PH2D processed_episode_<k>.hdf5",
    )
    .output(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "canonical episode (frames.parquet, images.parquet, episode.json)",
    )
    .param(
        "fps",
        ParamType::Float,
        Some(json!(30.0)),
        "frame rate of files without timestamps (PH2D): t_ns = i / fps",
    )
    .param(
        "execution_jump_m",
        ParamType::Float,
        Some(json!(0.1)),
        "a wrist moving farther than this between two frames starts a new execution",
    )
    .param(
        "drop_tail_s",
        ParamType::Float,
        Some(json!(3.0)),
        "recordings: seconds of video dropped at the end (the stop gesture)",
    )
    .param(
        "match_tolerance_ms",
        ParamType::Float,
        Some(json!(200.0)),
        "recordings: a video frame farther than this from every pose fails the episode",
    )
    .param(
        "max_gap_frames",
        ParamType::Int,
        Some(json!(10)),
        "recordings: longest run of lost-tracking pose frames that is interpolated",
    )
    .param(
        "max_wrist_speed_m_s",
        ParamType::Float,
        Some(json!(10.0)),
        "recordings: a wrist faster than this between pose frames is a tracking error",
    )
    .param(
        "jpeg_quality",
        ParamType::Int,
        Some(json!(50)),
        "recordings: JPEG quality of the 320x240 frames (the authors: 50)",
    )
    .param(
        "qpos_state",
        ParamType::String,
        Some(json!("fk")),
        "PH2D robot files that store raw joint positions as state (qpos in [100:126], the 54-D state zero): `fk` computes the unified state by forward kinematics of those joints (the head slot from the command, as the authors do), `keep` keeps the stored zeros",
    )
    .param(
        "qpos_hands_normalized",
        ParamType::Bool,
        Some(json!(true)),
        "the Inspire hand joints in stored qpos are normalised to [0, 1] with 1 = open (the real robot's convention), mapped back by q = (1 - x)(upper - lower) + lower",
    )
    .param(
        "tips",
        ParamType::String,
        Some(json!("hat")),
        "fingertip convention of a state computed by FK: `hat` (the authors' hand-only model) or `clean` (the actual hand-base frame); see schemas/hp.unified-space.v1.json",
    )
    .param(
        "skip_description",
        ParamType::String,
        Some(json!("drop")),
        "episodes whose description is exactly this are skipped (quarantined as such)",
    )
}

/// Where the 26 stored qpos values sit in [`Frame::state_hat_extras`] (after the head
/// position and the two keypoint-0 slots).
const QPOS_EXTRAS: std::ops::Range<usize> = 9..HAT_EXTRAS_DIM;

fn main() -> ExitCode {
    hdf5::silence_errors(true);
    stage_main(description(), run)
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("captures")?;
    // A folder (an upstream stage's output, e.g. export-ph2d) holding one capture file.
    let path = if ep.path.is_dir() {
        let mut files: Vec<_> = std::fs::read_dir(&ep.path)
            .map_err(|e| StageError::io(&ep.path, e))?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "hdf5" || x == "mcap"))
            .collect();
        files.sort();
        match files.as_slice() {
            [one] => one.clone(),
            _ => {
                return Err(StageError::bad_input(
                    &ep.path,
                    None,
                    format!(
                        "a capture folder must hold exactly one .hdf5 or .mcap file, it holds {}",
                        files.len()
                    ),
                ));
            }
        }
    } else {
        ep.path.clone()
    };
    let mut resolved = ep.clone();
    resolved.path = path.clone();
    let ep = &resolved;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let bad = |frame: Option<u64>, why: String| StageError::bad_input(&name, frame, why);
    let head = read_head(&path).map_err(|e| bad(None, e))?;
    if head.starts_with(b"\x89MCAP") {
        return native::ingest(ep, job.output_dir("episodes")?, &human_params(job)?, report);
    }
    if !head.starts_with(b"\x89HDF\r\n\x1a\n") {
        return Err(bad(None, "not an HDF5 file (bad signature)".into()));
    }
    let file =
        hdf5::File::open(&path).map_err(|e| bad(None, format!("HDF5 cannot be opened: {e}")))?;
    if file.link_exists("obs") || file.link_exists("action") && file.link_exists("action/cmd") {
        let out_dir = job.output_dir("episodes")?.to_path_buf();
        return recording::ingest(ep, &file, &out_dir, &human_params(job)?, report);
    }
    let fps = job.param_f64("fps")?;
    if !fps.is_finite() || fps <= 0.0 {
        return Err(StageError::internal("parameter `fps` must be > 0"));
    }
    let jump_m = job.param_f64("execution_jump_m")?;
    let skip = job.param_str("skip_description")?;

    // Attributes.
    let mut attrs: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    for a in file.attr_names().map_err(|e| bad(None, e.to_string()))? {
        let at = file
            .attr(&a)
            .map_err(|e| bad(None, format!("attribute `{a}`: {e}")))?;
        let v = if let Ok(s) = at.read_scalar::<hdf5::types::VarLenUnicode>() {
            json!(s.as_str())
        } else if let Ok(s) = at.read_scalar::<hdf5::types::VarLenAscii>() {
            json!(s.as_str())
        } else if let Ok(b) = at.read_scalar::<bool>() {
            json!(b)
        } else if let Ok(x) = at.read_scalar::<i64>() {
            json!(x)
        } else if let Ok(x) = at.read_scalar::<f64>() {
            json!(x)
        } else {
            report
                .warnings
                .push(format!("attribute `{a}` has a type that is not kept"));
            continue;
        };
        attrs.insert(a, v);
    }
    let description = attrs
        .get("description")
        .and_then(|v| v.as_str())
        .map(str::to_string);
    if description.as_deref() == Some(skip) {
        return Err(bad(
            None,
            format!("described as \"{skip}\": skipped, as the authors do"),
        ));
    }
    let raw_embodiment = attrs
        .get("embodiment")
        .and_then(|v| v.as_str())
        .map(str::to_string)
        .or_else(|| ep.labels.embodiment.clone())
        .ok_or_else(|| {
            bad(
                None,
                "no `embodiment` attribute and no embodiment label".into(),
            )
        })?;
    let embodiment = canonical_embodiment(&raw_embodiment);

    // Every dataset's size as the header states it, checked before anything is read
    // (`hp_core::h5shape`: a sparse dataset of a few bytes can declare terabytes).
    let info = |key: &str| -> Result<Option<(hdf5::Dataset, DatasetInfo)>, StageError> {
        if !file.link_exists(key) {
            return Ok(None);
        }
        let d = file
            .dataset(key)
            .map_err(|e| bad(None, format!("`{key}`: {e}")))?;
        let dt = d.dtype().map_err(|e| bad(None, format!("`{key}`: {e}")))?;
        let i = DatasetInfo {
            shape: d.shape().iter().map(|&x| x as u64).collect(),
            elem_bytes: dt.size() as u64,
            storage_bytes: d.storage_size(),
        };
        Ok(Some((d, i)))
    };
    let table = |key: &str| {
        info(key)?.ok_or_else(|| {
            bad(
                None,
                format!("no `{key}` dataset: not a PH2D processed file"),
            )
        })
    };
    let (action_d, action_i) = table("action")?;
    let (state_d, state_i) = table("observation.state")?;
    let cams = ["observation.image.left", "observation.image.right"];
    let image_ds = [info(cams[0])?, info(cams[1])?];
    let shapes = h5shape::ph2d_shapes(
        &action_i,
        &state_i,
        HAT_DIM as u64,
        [
            image_ds[0].as_ref().map(|x| &x.1),
            image_ds[1].as_ref().map(|x| &x.1),
        ],
    )
    .map_err(|e| bad(None, e))?;
    let n = shapes.frames;
    let read_f32 = |key: &str, d: &hdf5::Dataset| {
        d.read_raw::<f32>()
            .map_err(|e| bad(None, format!("`{key}`: {e}")))
    };
    let action = read_f32("action", &action_d)?;
    let state = read_f32("observation.state", &state_d)?;
    let split = |v: &[f32],
                 key: &str,
                 i: usize|
     -> Result<([f64; DIM], Option<[f64; HAT_EXTRAS_DIM]>), StageError> {
        let row = &v[i * HAT_DIM..(i + 1) * HAT_DIM];
        if let Some(k) = row.iter().position(|x| !x.is_finite()) {
            return Err(bad(Some(i as u64), format!("`{key}`[{k}] is {}", row[k])));
        }
        let (u, e) =
            layout::from_hat128(row).map_err(|e| bad(Some(i as u64), format!("`{key}`: {e}")))?;
        let mut extras = [0.0f64; HAT_EXTRAS_DIM];
        let parts = e
            .head_pos
            .iter()
            .chain(&e.left_keypoint0)
            .chain(&e.right_keypoint0)
            .chain(&e.qpos);
        for (dst, src) in extras.iter_mut().zip(parts) {
            *dst = *src as f64;
        }
        let any = extras.iter().any(|x| x.to_bits() != 0);
        Ok((u.map(|x| x as f64), any.then_some(extras)))
    };

    // The other robot-state option (`hat-reference.md` §2.5): raw qpos in [100:126] with
    // the 54-D state all zero. With `qpos_state = "fk"` the unified state becomes the FK of
    // those joints, as every other robot episode's state is (`ingest-robot`).
    let qpos_fk = match job.param_str("qpos_state")? {
        "keep" => None,
        "fk" => {
            let mut stores_qpos = true;
            let mut any_qpos = false;
            for i in 0..n {
                let (s, sx) = split(&state, "observation.state", i)?;
                stores_qpos &= s.iter().all(|x| *x == 0.0);
                any_qpos |= sx.is_some_and(|x| x[QPOS_EXTRAS].iter().any(|v| *v != 0.0));
            }
            match RobotKind::from_name(&embodiment) {
                Ok(kind) if stores_qpos && any_qpos => {
                    let robot = Robot::new(kind).map_err(StageError::from_error)?;
                    let names = robot.qpos26_names().map_err(StageError::from_error)?;
                    let tips = job.param_str("tips")?;
                    let tips = TipConvention::from_name(tips).ok_or_else(|| {
                        StageError::internal(format!(
                            "parameter `tips` must be `hat` or `clean`, not `{tips}`"
                        ))
                    })?;
                    Some((robot, names, tips, job.param_bool("qpos_hands_normalized")?))
                }
                Err(_) if stores_qpos && any_qpos => {
                    report.warnings.push(format!(
                        "the state is raw qpos but `{embodiment}` is not a robot this pipeline has a model of: kept as stored"
                    ));
                    None
                }
                _ => None,
            }
        }
        other => {
            return Err(StageError::internal(format!(
                "parameter `qpos_state` must be `fk` or `keep`, not `{other}`"
            )));
        }
    };

    // Images: one JPEG per row, zero-padded; mono files repeat left as right.
    let mut rows: Vec<Option<(usize, Vec<u8>)>> = Vec::new();
    for (k, d) in image_ds.iter().enumerate() {
        let (Some((d, _)), Some(len)) = (d, shapes.image_row_len[k]) else {
            rows.push(None);
            continue;
        };
        let v = d
            .read_raw::<u8>()
            .map_err(|e| bad(None, format!("`{}`: {e}", cams[k])))?;
        rows.push(Some((len, v)));
    }
    let jpeg = |cam: usize, i: usize| -> Result<Option<Vec<u8>>, StageError> {
        let Some((len, v)) = &rows[cam] else {
            return Ok(None);
        };
        let row = &v[i * len..(i + 1) * len];
        let end = row.iter().rposition(|&b| b != 0).map_or(0, |p| p + 1);
        let bytes = &row[..end];
        if !bytes.ends_with(&[0xff, 0xd9]) || hp_episode::jpeg_size(bytes).is_none() {
            return Err(bad(
                Some(i as u64),
                format!(
                    "`{}` row {i} is not a JPEG ({} bytes before the padding)",
                    cams[cam],
                    bytes.len()
                ),
            ));
        }
        Ok(Some(bytes.to_vec()))
    };
    let out_dir = job.output_dir("episodes")?.to_path_buf();
    let mut images = ImageWriter::create(&out_dir.join(hp_episode::IMAGES_FILE))
        .map_err(StageError::from_error)?;
    let mono = match (&rows[0], &rows[1]) {
        (Some((la, a)), Some((lb, b))) => la == lb && a == b,
        (Some(_), None) => true,
        _ => false,
    };
    let mut size: Option<(u32, u32)> = None;
    let mut frames = Vec::with_capacity(n);
    let dt_ns = 1e9 / fps;
    for i in 0..n {
        let (a, ax) = split(&action, "action", i)?;
        let (mut s, sx) = split(&state, "observation.state", i)?;
        let mut joint_pos = None;
        if let Some((robot, _, tips, hands_normalized)) = &qpos_fk {
            let stored = sx.map_or([0.0; 26], |x| {
                std::array::from_fn(|k| x[QPOS_EXTRAS.start + k])
            });
            // Hand slots 7..13 and 20..26 of the 26-D vector, in HAND_ORDER.
            let v: [f64; 26] = std::array::from_fn(|k| {
                let hand = k % 13;
                if *hands_normalized && hand >= 7 {
                    let j = hand - 7;
                    (1.0 - stored[k]) * (layout::INSPIRE_UPPER[j] - layout::INSPIRE_LOWER[j])
                        + layout::INSPIRE_LOWER[j]
                } else {
                    stored[k]
                }
            });
            let q = robot
                .q_from_qpos26(&v)
                .map_err(|e| bad(Some(i as u64), format!("qpos state: {e}")))?;
            let head6: [f64; 6] = std::array::from_fn(|k| a[k]);
            s = robot
                .unified_state(&q, head6, *tips)
                .map_err(|e| bad(Some(i as u64), format!("FK of the qpos state: {e}")))?;
            joint_pos = Some(v.to_vec());
        }
        let image = match jpeg(0, i)? {
            Some(left) => {
                let sz = hp_episode::jpeg_size(&left).expect("checked");
                if size.is_some_and(|s| s != sz) {
                    return Err(bad(
                        Some(i as u64),
                        format!("image size changes to {}x{}", sz.0, sz.1),
                    ));
                }
                size = Some(sz);
                let right = if mono { None } else { jpeg(1, i)? };
                let t_ns = (i as f64 * dt_ns).round() as i64;
                Some(
                    images
                        .push(ImageRow { t_ns, left, right })
                        .map_err(StageError::from_error)?,
                )
            }
            None => None,
        };
        frames.push(Frame {
            t_ns: (i as f64 * dt_ns).round() as i64,
            state: s,
            action: a,
            joint_pos,
            image,
            state_hat_extras: sx,
            action_hat_extras: ax,
            hand_keypoints: None,
        });
    }
    let n_images = images.finish().map_err(StageError::from_error)?;

    // Several executions in one file: a jump of either wrist between two frames.
    let mut executions = 1u32;
    for w in frames.windows(2) {
        let jumped = layout::Side::BOTH.iter().any(|&side| {
            let f = layout::wrist_pos(side);
            let d2: f64 = (0..3)
                .map(|k| (w[1].action[f.offset + k] - w[0].action[f.offset + k]).powi(2))
                .sum();
            d2.sqrt() > jump_m
        });
        executions += jumped as u32;
    }
    if executions > 1 {
        report.count("episodes_with_several_executions", 1);
    }

    let mut source = Source {
        format: "ph2d-hdf5".into(),
        attrs,
        ..Default::default()
    };
    let (_, d) = hp_core::digest::hash_file_bytes(&path).map_err(|e| StageError::io(&path, e))?;
    source.files.insert(name.clone(), d.to_string());
    let mut meta = EpisodeMeta::new(&ep.id, &embodiment, source);
    let labels = hp_episode::merged_labels(ep)
        .map_err(|e| StageError::bad_input(&ep.path, None, e.to_string()))?;
    meta.task = labels.task.clone();
    meta.description = labels.description.clone().or(description);
    meta.labels = labels;
    meta.images = n_images;
    meta.cameras = match (&rows[0], mono) {
        (None, _) => vec![],
        (Some(_), true) => vec!["left".into()],
        (Some(_), false) => vec!["left".into(), "right".into()],
    };
    meta.image_channel_order = ChannelOrder::Bgr;
    meta.image_size = size.map(|(w, h)| [w, h]);
    meta.jpeg_row_len = rows.iter().flatten().map(|(l, _)| *l as u64).collect();
    meta.executions = executions;
    if let Some((_, names, _, hands_normalized)) = &qpos_fk {
        meta.joint_names = names
            .iter()
            .enumerate()
            .map(|(k, n)| n.clone().unwrap_or_else(|| format!("unused_{k}")))
            .collect();
        meta.transforms.push(json!({
            "stage": "ingest-human",
            "state": "fk_of_stored_qpos",
            "tips": job.param_str("tips")?,
            "hands_normalized": hands_normalized,
            "head": "command",
        }));
        report.count("frames_state_from_qpos", frames.len() as u64);
    }
    report.count("frames_written", frames.len() as u64);
    hp_episode::finish_episode(&out_dir, meta, &frames).map_err(StageError::from_error)?;
    Ok(())
}

fn human_params(job: &Job) -> Result<recording::Params, StageError> {
    Ok(recording::Params {
        drop_tail_s: job.param_f64("drop_tail_s")?,
        match_tolerance_ms: job.param_f64("match_tolerance_ms")?,
        max_gap_frames: job.param_i64("max_gap_frames")?.max(0) as usize,
        max_wrist_speed_m_s: job.param_f64("max_wrist_speed_m_s")?,
        jpeg_quality: job.param_i64("jpeg_quality")?.clamp(1, 100) as u8,
        skip_description: job.param_str("skip_description")?.to_string(),
    })
}

fn read_head(path: &Path) -> Result<Vec<u8>, String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| format!("unreadable: {e}"))?;
    let mut b = vec![0u8; 8];
    let n = f.read(&mut b).map_err(|e| format!("unreadable: {e}"))?;
    if n == 0 {
        return Err("empty file".into());
    }
    b.truncate(n);
    Ok(b)
}

/// The authors' embodiment strings → ours: anything with "human" is `human` (their rule);
/// robots by model.
fn canonical_embodiment(raw: &str) -> String {
    if raw.contains("human") {
        "human".into()
    } else if raw.starts_with("h1_2") {
        "h1_2_inspire".into()
    } else if raw.starts_with("h1") {
        "h1_inspire".into()
    } else {
        raw.to_string()
    }
}
