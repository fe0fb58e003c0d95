//! `visualize`: Rerun recordings (`.rrd`, Rerun 0.36.3) for reviewers (`hp.visualize/1`).
//!
//! A reduce stage: it sees the whole collection, so the manifest can select which
//! episodes get a recording (`select_ids`, `select_labels`, then a seeded `sample` of
//! what matches, 8 by default) and a 27k-episode rebuild does not write 27k recordings.
//!
//! Per selected episode, `<id>.rrd` (application `hp-visualize`, recording id = the
//! episode id). Timelines: `frame` (sequence, the episode's frame index) and `time`
//! (duration since the first frame); slowed data uses `slow_frame` and `time` (the
//! slowed clock, α times longer); `evaluate`'s recorded rollouts use `rollout_step` and
//! `time` (the simulator's clock, from the episode's first configuration). Entities:
//!
//! | entity | archetype | when |
//! |---|---|---|
//! | `/world` | ViewCoordinates (static, right-handed z-up) | always |
//! | `/world/head`, `/world/left_wrist`, `/world/right_wrist` | Transform3D + TransformAxes3D per frame | always |
//! | `/world/{left,right}_wrist/fingertips` | Points3D, the 5 fingertips of the state | always |
//! | `/world/{left,right}_wrist/hand/joints`, `…/hand/bones` | Points3D (25) + LineStrips3D (5 fingers) | human captures with landmarks |
//! | `/world/robot/skeleton` | LineStrips3D, one segment per URDF joint from FK | robot episodes with joints |
//! | `/world/retarget/skeleton` | LineStrips3D (orange), the retargeted robot by FK | with `retargeted` connected |
//! | `/world/retarget/{left,right}_wrist`, `…/fingertips` | Transform3D + axes, Points3D: the robot's wrists and tips | with `retargeted` |
//! | `/retarget/{left,right}/{pos_err_mm,rot_err_deg}` | Scalars: robot wrist vs the episode's | with `retargeted` |
//! | `/world/predicted/<model>/{left,right}_wrist` | LineStrips3D: a predicted chunk's wrist path, at its replanning frame | with `evaluation` connected, episodes whose chunks it kept |
//! | `/world/recorded/{left,right}_wrist_future` | LineStrips3D: the recorded actions' wrist path over the same frames | same |
//! | `/world/rollout/<model>/skeleton`, `…/object` | LineStrips3D, Points3D per `rollout_step`: the simulated robot by FK and the object | with `evaluation` connected, episodes whose rollouts it recorded (`closed_loop`) |
//! | `/world/rollout/<model>/plan/{left,right}_wrist` | LineStrips3D: the chunk predicted at a replanning step | same, checkpoints |
//! | `/rollout/<model>/camera` | EncodedImage: the rendered head camera every replanning step | same |
//! | `/rollout/<model>/held`, `…/outcome` | Scalars (−1 none, 0 left, 1 right), TextLog at the end | same |
//! | `/cameras/left`, `/cameras/right` | EncodedImage (JPEG) per image | episodes with images |
//! | `/state/<field>` | Scalars, one series per dimension | always |
//! | `/slowed/state/<field>` | Scalars on `slow_frame` | human episodes, with `slowed` connected |
//! | `/augment/v<k>/{left,right}` | EncodedImage at a few frames | with `variants` connected |
//!
//! The 3D world is the unified frame: the head at the origin, wrists head-relative, each
//! hand's landmarks and fingertips in its hand-base frame (children of the wrist).
//! PH2D's R/B-swapped JPEGs are swapped back (decoded, swapped, re-encoded at q75) so
//! reviewers see true colours; other JPEGs are logged as stored.
//!
//! `dataset.rrd` (with `stats` connected): `/stats/<group>/<state|action>/{mean,std}`
//! BarChart (54 values), `/stats/<group>/<state|action>/hist/<field>/<i>` BarChart (the
//! merged histogram), `/coverage/<embodiment>` Tensor 3×3, `/labels/<embodiment>/<kind>`
//! BarChart, `/report` TextDocument (the Markdown report).
//!
//! Every recording carries a blueprint (3D view, cameras, time series side by side).
//! `index.json` lists the recordings; `scripts/check_rrd.py` checks them with the Python
//! SDK of the same version.

/// The Rerun SDK through `re_sdk` and `re_sdk_types` (the crates the umbrella `rerun`
/// re-exports), under the umbrella's paths: `rerun` itself also links the data platform
/// client (`re_redap_client`, `re_auth` and with them aws-lc-sys, the slowest crate of a
/// cold build) and the chunk store, which saving recordings never uses.
mod rerun {
    pub use re_sdk::*;
    pub use re_sdk_types::archetypes::*;
    pub use re_sdk_types::components::{Color, MediaType};
    pub use re_sdk_types::datatypes;
}

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use hp_core::geometry::rotation_from_rot6d;
use hp_core::kinematics::{H1_HEAD_POS_M, Robot, RobotKind};
use hp_core::layout::FIELDS;
use hp_core::rng::Rng;
use hp_core::stage::stage_main;
use hp_core::{
    EpisodeInput, Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport,
};
use hp_episode::{ChannelOrder, EpisodeMeta, Frame, HAND_KEYPOINTS_DIM, ImageReader, jpeg};
use rerun::blueprint::{
    Blueprint, BlueprintActivation, ContainerLike, Horizontal, Spatial2DView, Spatial3DView, Tabs,
    TextDocumentView, TimeSeriesView, Vertical,
};
use rerun::{RecordingStream, RecordingStreamBuilder};
use serde_json::{Value, json};

const SCHEMA: &str = "hp.visualize/1";
const APP: &str = "hp-visualize";
const RERUN_VERSION: &str = "0.36.3";

fn description() -> StageDescription {
    StageDescription::new(
        "visualize",
        4,
        StageKind::Reduce,
        "Rerun recordings of selected episodes and of the dataset statistics",
    )
    .input(
        "episodes",
        PortKind::Collection,
        hp_episode::SCHEMA,
        "canonical episodes",
    )
    .optional_input(
        "slowed",
        PortKind::Collection,
        hp_episode::SCHEMA,
        "the slow stage's output, shown beside the raw timeline",
    )
    .optional_input(
        "variants",
        PortKind::Collection,
        "hp.augment/1",
        "the augment stage's output (a few frames' variants are shown)",
    )
    .optional_input(
        "retargeted",
        PortKind::Collection,
        "hp.retarget/1",
        "the retarget stage's output: the robot drawn beside the episode's hands and wrists",
    )
    .optional_input(
        "evaluation",
        PortKind::Artifact,
        "hp.evaluate/1",
        "the evaluate stage's report: its recorded chunks drawn over the episode's actions, and its recorded closed-loop rollouts",
    )
    .optional_input(
        "stats",
        PortKind::Artifact,
        "hp.stats/1",
        "the stats stage's report (dataset.rrd)",
    )
    .output(
        "recordings",
        PortKind::Artifact,
        SCHEMA,
        "<episode>.rrd, dataset.rrd and index.json",
    )
    .param(
        "select_ids",
        ParamType::StringList,
        Some(json!([])),
        "episodes that always get a recording",
    )
    .param(
        "select_labels",
        ParamType::StringList,
        Some(json!([])),
        "`key=value` filters, all must hold (keys: embodiment, task, background, object, placement, split)",
    )
    .param(
        "sample",
        ParamType::Int,
        Some(json!(8)),
        "how many of the matching episodes to record, drawn with `seed` (0 = all)",
    )
    .param("seed", ParamType::Int, Some(json!(0)), "seed of the sample")
    .param(
        "augment_frames",
        ParamType::Int,
        Some(json!(3)),
        "frames whose augmentation variants are shown",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

fn rr_err(path: &Path) -> impl Fn(rerun::RecordingStreamError) -> StageError + '_ {
    move |e| StageError::internal(format!("{}: {e}", path.display()))
}

/// The value of a label key for an episode (`None`: the episode lacks it).
fn label_of(meta: &EpisodeMeta, key: &str) -> Result<Option<String>, StageError> {
    let l = &meta.labels;
    Ok(match key {
        "embodiment" => Some(meta.embodiment.clone()),
        "task" => meta.task.clone().or_else(|| l.task.clone()),
        "background" => l.background.clone(),
        "object" => l.object.clone(),
        "placement" => l.placement.map(|p| p.to_string()),
        "split" => l.split.clone(),
        other => {
            return Err(StageError::internal(format!(
                "parameter `select_labels`: unknown key `{other}` (embodiment, task, background, object, placement, split)"
            )));
        }
    })
}

/// Which episodes get a recording: explicit ids, then a seeded sample of the matches.
/// The episodes to record and how many reached the stage. Streams the collection:
/// beside the explicit ids, only the `sample` best sample keys are kept.
fn select(job: &Job) -> Result<(Vec<(EpisodeInput, EpisodeMeta)>, u64), StageError> {
    let ids = job.param_str_list("select_ids")?;
    let filters: Vec<(String, String)> = job
        .param_str_list("select_labels")?
        .iter()
        .map(|f| {
            f.split_once('=')
                .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
                .ok_or_else(|| {
                    StageError::internal(format!(
                        "parameter `select_labels`: `{f}` is not `key=value`"
                    ))
                })
        })
        .collect::<Result<_, _>>()?;
    let sample = job.param_i64("sample")?;
    let seed = job.param_i64("seed")? as u64;
    let mut picked = Vec::new();
    let mut matching: BTreeMap<(u64, String), (EpisodeInput, EpisodeMeta)> = BTreeMap::new();
    let mut total = 0;
    for ep in job.collection("episodes")? {
        let ep = ep?;
        total += 1;
        let meta = hp_episode::read_meta(&ep.path)
            .map_err(|e| StageError::bad_input(&ep.path, None, e.to_string()))?;
        if ids.contains(&ep.id) {
            picked.push((ep, meta));
            continue;
        }
        let mut ok = true;
        for (k, v) in &filters {
            ok &= label_of(&meta, k)?.as_deref() == Some(v.as_str());
        }
        if ok {
            // The sample key: a hash of (seed, id), independent of the listing order.
            let key = Rng::keyed(seed, ep.id.as_bytes(), 0, 0).next_u64();
            matching.insert((key, ep.id.clone()), (ep, meta));
            if sample > 0 && matching.len() > sample as usize {
                matching.pop_last();
            }
        }
    }
    for id in &ids {
        if !picked.iter().any(|(e, _)| &e.id == id) {
            return Err(StageError::internal(format!(
                "parameter `select_ids`: no episode `{id}` reaches this stage"
            )));
        }
    }
    picked.extend(matching.into_values());
    picked.sort_by(|a, b| a.0.id.cmp(&b.0.id));
    Ok((picked, total))
}

fn f32x3(v: &[f64]) -> [f32; 3] {
    [v[0] as f32, v[1] as f32, v[2] as f32]
}

/// A transform from a 6D rotation and a translation; identity where the 6D is zero
/// (the zeroed head slot of human states) or does not decode.
fn transform(rot6d: &[f64], t: [f32; 3]) -> rerun::Transform3D {
    let cols = match rotation_from_rot6d(rot6d) {
        Ok(r) => {
            let m = r.matrix();
            std::array::from_fn(|c| std::array::from_fn(|r| m[(r, c)] as f32))
        }
        Err(_) => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };
    rerun::Transform3D::from_translation_mat3x3(t, cols)
}

fn field(name: &str) -> std::ops::Range<usize> {
    let f = hp_core::layout::field(name).expect("layout field");
    f.offset..f.offset + f.len
}

/// The JPEG bytes to log: as stored, or R/B swapped back for PH2D's order.
fn display_jpeg(bytes: &[u8], order: ChannelOrder) -> Result<Vec<u8>, jpeg::JpegError> {
    match order {
        ChannelOrder::Rgb => Ok(bytes.to_vec()),
        ChannelOrder::Bgr => {
            let mut img = jpeg::decode_rgb(bytes)?;
            jpeg::swap_rb(&mut img.px);
            jpeg::encode_rgb(&img.px, img.w, img.h, 75)
        }
    }
}

fn encoded(bytes: Vec<u8>) -> rerun::EncodedImage {
    rerun::EncodedImage::from_file_contents(bytes).with_media_type(rerun::MediaType::JPEG)
}

/// The per-field time series of a 54-D series.
fn log_series(
    rec: &RecordingStream,
    prefix: &str,
    v: &[f64; hp_core::layout::DIM],
) -> rerun::RecordingStreamResult<()> {
    for f in &FIELDS {
        rec.log(
            format!("{prefix}/{}", f.name),
            &rerun::Scalars::new(v[f.offset..f.offset + f.len].iter().copied()),
        )?;
    }
    Ok(())
}

/// One segment per URDF joint (parent link origin → child link origin), in the
/// unified frame (pelvis minus the authors' head position).
fn skeleton(robot: &Robot, q: &[f64]) -> Option<Vec<Vec<[f32; 3]>>> {
    let poses = robot.model.link_poses(q).ok()?;
    let head = H1_HEAD_POS_M;
    let p = |i: usize| {
        let t = poses[i].translation_m;
        [
            (t.x - head[0]) as f32,
            (t.y - head[1]) as f32,
            (t.z - head[2]) as f32,
        ]
    };
    Some(
        robot
            .model
            .joints
            .iter()
            .map(|j| vec![p(j.parent_link), p(j.child_link)])
            .filter(|s| s[0] != s[1])
            .collect(),
    )
}

struct Extra<'a> {
    slowed: Option<&'a Path>,
    retargeted: Option<&'a Path>,
    /// This episode's predicted chunks (`evaluate`'s chunks.parquet): (model, frame, Q × 54).
    chunks: &'a [(String, usize, Vec<f64>)],
    /// This episode's recorded closed-loop rollouts (`evaluate`'s rollouts.parquet).
    rollouts: &'a [RolloutRec],
    variants: Option<&'a Path>,
    augment_frames: usize,
}

fn episode_blueprint(
    stereo: bool,
    slowed: bool,
    retarget: bool,
    variants: usize,
    rollouts: &[&str],
) -> Blueprint {
    let mut cams: Vec<ContainerLike> = vec![
        Spatial2DView::new("left camera")
            .with_origin("/cameras/left")
            .into(),
    ];
    if stereo {
        cams.push(
            Spatial2DView::new("right camera")
                .with_origin("/cameras/right")
                .into(),
        );
    }
    let mut right: Vec<ContainerLike> = vec![Horizontal::new(cams).into()];
    let mut series: Vec<ContainerLike> =
        vec![TimeSeriesView::new("state").with_origin("/state").into()];
    if slowed {
        series.push(
            TimeSeriesView::new("slowed state")
                .with_origin("/slowed/state")
                .into(),
        );
    }
    if retarget {
        series.push(
            TimeSeriesView::new("retargeting error")
                .with_origin("/retarget")
                .into(),
        );
    }
    right.push(Horizontal::new(series).into());
    if variants > 0 {
        let views: Vec<ContainerLike> = (0..variants)
            .map(|k| {
                Spatial2DView::new(format!("augment v{k}"))
                    .with_origin(format!("/augment/v{k}"))
                    .into()
            })
            .collect();
        right.push(Horizontal::new(views).into());
    }
    if !rollouts.is_empty() {
        let views: Vec<ContainerLike> = rollouts
            .iter()
            .map(|m| {
                Spatial2DView::new(format!("rollout {m}: head camera"))
                    .with_origin(format!("/rollout/{m}/camera"))
                    .into()
            })
            .collect();
        right.push(Horizontal::new(views).into());
    }
    Blueprint::new(Horizontal::new([
        Spatial3DView::new("3D (unified frame)")
            .with_origin("/world")
            .into(),
        Vertical::new(right).into(),
    ]))
}

/// One episode's recording; returns its `index.json` entry.
fn record_episode(
    ep: &EpisodeInput,
    meta: &EpisodeMeta,
    out: &Path,
    extra: &Extra,
) -> Result<Value, StageError> {
    let dir = &ep.path;
    let frames_path = dir.join(hp_episode::FRAMES_FILE);
    let frames = hp_episode::read_frames(&frames_path)
        .map_err(|e| StageError::bad_input(&frames_path, None, e.to_string()))?;
    let file = format!("{}.rrd", ep.id);
    let path = out.join(&file);
    // Ids may hold folders (`h0000_pour/episode_0`): keep them as folders.
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| StageError::io(parent, e))?;
    }
    let rerr = rr_err(&path);
    let rec = RecordingStreamBuilder::new(APP)
        .recording_id(ep.id.clone())
        .save(&path)
        .map_err(&rerr)?;
    // No wall-clock timeline: the recording depends on the data only.
    rec.set_log_time_enabled(false);
    let stereo = meta.cameras.len() > 1;
    // Augment variants first (to size the blueprint).
    let mut variants: BTreeMap<i32, Vec<hp_augment::table::Row>> = BTreeMap::new();
    let mut k_variants = 0usize;
    if let Some(vp) = extra.variants {
        // The augmented image rows follow from the sidecar (every `every`-th of
        // `images`); pick a few evenly spaced ones and read only their rows.
        let sp = vp.join("augment.json");
        let side: Value = std::fs::read_to_string(&sp)
            .map_err(|e| e.to_string())
            .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
            .map_err(|e| StageError::bad_input(&sp, None, e))?;
        let (n_images, every) = match (side["images"].as_u64(), side["every"].as_u64()) {
            (Some(n), Some(e)) if e > 0 => (n, e),
            _ => {
                return Err(StageError::bad_input(
                    &sp,
                    None,
                    "no `images` / `every` counts",
                ));
            }
        };
        let images: Vec<i32> = (0..n_images)
            .step_by(every as usize)
            .map(|i| i as i32)
            .collect();
        let n = extra.augment_frames.min(images.len());
        let want: Vec<i32> = (0..n)
            .map(|i| images[i * images.len() / n.max(1)])
            .collect();
        let p = vp.join("augment.parquet");
        let mut r =
            hp_augment::table::Reader::open(&p).map_err(|e| StageError::bad_input(&p, None, e))?;
        while let Some(g) = r
            .next_group()
            .map_err(|e| StageError::bad_input(&p, None, e))?
        {
            for row in g {
                if want.contains(&row.image) {
                    k_variants = k_variants.max(row.variant as usize + 1);
                    variants.entry(row.image).or_default().push(row);
                }
            }
        }
    }
    let slowed = match extra.slowed {
        Some(sp) => {
            let p = sp.join(hp_episode::FRAMES_FILE);
            Some(
                hp_episode::read_frames(&p)
                    .map_err(|e| StageError::bad_input(&p, None, e.to_string()))?,
            )
        }
        None => None,
    };
    // The retargeted robot (`hp.retarget/1`: a canonical episode of the robot beside the
    // table), frame for frame with this episode.
    let retarget = match extra.retargeted {
        Some(rp) => {
            let rmeta = hp_episode::read_meta(rp)
                .map_err(|e| StageError::bad_input(rp, None, e.to_string()))?;
            let p = rp.join(hp_episode::FRAMES_FILE);
            let rframes = hp_episode::read_frames(&p)
                .map_err(|e| StageError::bad_input(&p, None, e.to_string()))?;
            if rframes.len() != frames.len() {
                return Err(StageError::bad_input(
                    &p,
                    None,
                    format!(
                        "{} retargeted frames for an episode of {}",
                        rframes.len(),
                        frames.len()
                    ),
                ));
            }
            let rrobot = RobotKind::from_name(&rmeta.embodiment)
                .and_then(Robot::new)
                .map_err(|e| StageError::bad_input(rp, None, e.to_string()))?;
            // The canonical episode names every URDF joint in the model's order: checked
            // once here, not per frame.
            let same_joints = rmeta.joint_names == rrobot.model.q_names;
            Some((rmeta, rframes, rrobot, same_joints))
        }
        None => None,
    };
    Blueprint::send(
        &episode_blueprint(
            stereo,
            slowed.is_some(),
            retarget.is_some(),
            k_variants,
            &extra
                .rollouts
                .iter()
                .map(|r| r.model.as_str())
                .collect::<Vec<_>>(),
        ),
        &rec,
        BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    )
    .map_err(&rerr)?;
    rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())
        .map_err(&rerr)?;
    let robot = if meta.is_human() {
        None
    } else {
        RobotKind::from_name(&meta.embodiment)
            .ok()
            .and_then(|k| Robot::new(k).ok())
    };
    // The configuration: named raw joints (ROS logs, OpenTeleVision), else the 26 qpos
    // slots PH2D keeps in the 128-D vector (the state's extras 9..35; no extras = all
    // 35 were zero, i.e. the zero configuration).
    let ph2d = meta.source.format == "ph2d-hdf5";
    let q_of = |f: &Frame| -> Option<Vec<f64>> {
        let robot = robot.as_ref()?;
        if let Some(jp) = f.joint_pos.as_ref() {
            let mut q = vec![0.0; robot.model.nq()];
            for (name, v) in meta.joint_names.iter().zip(jp) {
                if let Some(&i) = robot.model.q_index.get(name) {
                    q[i] = *v;
                }
            }
            return Some(q);
        }
        if !ph2d {
            return None;
        }
        let x = f
            .state_hat_extras
            .unwrap_or([0.0; hp_episode::HAT_EXTRAS_DIM]);
        robot.q_from_qpos26(&x[9..35]).ok()
    };
    let images_path = dir.join(hp_episode::IMAGES_FILE);
    let mut reader = if meta.images > 0 {
        Some(
            ImageReader::open(&images_path)
                .map_err(|e| StageError::bad_input(&images_path, None, e.to_string()))?,
        )
    } else {
        None
    };
    let mut next_image = 0u32;
    let (mut hands, mut skel, mut images_logged, mut aug_frames) = (false, false, 0u64, Vec::new());
    for (i, f) in frames.iter().enumerate() {
        rec.set_time_sequence("frame", i as i64);
        rec.set_duration_secs("time", f.t_ns as f64 * 1e-9);
        let s = &f.state;
        rec.log("world/head", &transform(&s[field("head_rot6d")], [0.0; 3]))
            .map_err(&rerr)?;
        for side in ["left", "right"] {
            let wrist = format!("world/{side}_wrist");
            let pos = f32x3(&s[field(&format!("{side}_wrist_pos_m"))]);
            rec.log(
                wrist.as_str(),
                &transform(&s[field(&format!("{side}_wrist_rot6d"))], pos),
            )
            .map_err(&rerr)?;
            rec.log(wrist.as_str(), &rerun::TransformAxes3D::new(0.08))
                .map_err(&rerr)?;
            let tips: Vec<[f32; 3]> = ["thumb", "index", "middle", "ring", "pinky"]
                .iter()
                .map(|t| f32x3(&s[field(&format!("{side}_{t}_tip_pos_m"))]))
                .collect();
            rec.log(
                format!("{wrist}/fingertips"),
                &rerun::Points3D::new(tips).with_radii([0.008]),
            )
            .map_err(&rerr)?;
        }
        if let Some(kp) = f
            .hand_keypoints
            .as_ref()
            .filter(|k| k.len() == HAND_KEYPOINTS_DIM)
        {
            hands = true;
            for (h, side) in ["left", "right"].iter().enumerate() {
                let pts: Vec<[f32; 3]> = (0..25)
                    .map(|j| f32x3(&kp[(h * 25 + j) * 3..(h * 25 + j) * 3 + 3]))
                    .collect();
                let bones: Vec<Vec<[f32; 3]>> = hp_core::human::FINGER_CHAINS
                    .iter()
                    .map(|c| c.iter().map(|&j| pts[j]).collect())
                    .collect();
                rec.log(
                    format!("world/{side}_wrist/hand/joints"),
                    &rerun::Points3D::new(pts).with_radii([0.005]),
                )
                .map_err(&rerr)?;
                rec.log(
                    format!("world/{side}_wrist/hand/bones"),
                    &rerun::LineStrips3D::new(bones).with_radii([0.002]),
                )
                .map_err(&rerr)?;
            }
        }
        if let Some(strips) = q_of(f).and_then(|q| skeleton(robot.as_ref()?, &q)) {
            skel = true;
            rec.log(
                "world/robot/skeleton",
                &rerun::LineStrips3D::new(strips).with_radii([0.006]),
            )
            .map_err(&rerr)?;
        }
        // The frame's image, the first time a frame shows it.
        if let (Some(row), Some(r)) = (f.image, reader.as_mut())
            && row >= next_image
        {
            let mut img = None;
            while next_image <= row {
                img = r.next_row().map_err(|e| {
                    StageError::bad_input(&images_path, Some(i as u64), e.to_string())
                })?;
                next_image += 1;
            }
            let img = img.ok_or_else(|| {
                StageError::bad_input(&images_path, Some(i as u64), "image row past the end")
            })?;
            let bad = |e: jpeg::JpegError| {
                StageError::bad_input(&images_path, Some(i as u64), e.to_string())
            };
            rec.log(
                "cameras/left",
                &encoded(display_jpeg(&img.left, meta.image_channel_order).map_err(bad)?),
            )
            .map_err(&rerr)?;
            if let Some(right) = &img.right {
                rec.log(
                    "cameras/right",
                    &encoded(display_jpeg(right, meta.image_channel_order).map_err(bad)?),
                )
                .map_err(&rerr)?;
            }
            images_logged += 1;
            if let Some(rows) = variants.remove(&(row as i32)) {
                aug_frames.push(i as u64);
                for v in rows {
                    let bad = |e: jpeg::JpegError| {
                        StageError::bad_input(&images_path, Some(i as u64), e.to_string())
                    };
                    let k = v.variant;
                    rec.log(
                        format!("augment/v{k}/left"),
                        &encoded(display_jpeg(&v.left, meta.image_channel_order).map_err(bad)?),
                    )
                    .map_err(&rerr)?;
                    if let Some(right) = &v.right {
                        rec.log(
                            format!("augment/v{k}/right"),
                            &encoded(display_jpeg(right, meta.image_channel_order).map_err(bad)?),
                        )
                        .map_err(&rerr)?;
                    }
                }
            }
        }
        if let Some((_, rframes, rrobot, same_joints)) = &retarget {
            let rf = &rframes[i];
            if let Some(strips) = rf
                .joint_pos
                .as_ref()
                .filter(|_| *same_joints)
                .and_then(|q| skeleton(rrobot, q))
            {
                rec.log(
                    "world/retarget/skeleton",
                    &rerun::LineStrips3D::new(strips)
                        .with_radii([0.006])
                        .with_colors([rerun::Color::from_rgb(255, 140, 0)]),
                )
                .map_err(&rerr)?;
            }
            let r = &rf.state;
            for side in ["left", "right"] {
                let wrist = format!("world/retarget/{side}_wrist");
                let pos_f = field(&format!("{side}_wrist_pos_m"));
                let rot_f = field(&format!("{side}_wrist_rot6d"));
                rec.log(
                    wrist.as_str(),
                    &transform(&r[rot_f.clone()], f32x3(&r[pos_f.clone()])),
                )
                .map_err(&rerr)?;
                rec.log(wrist.as_str(), &rerun::TransformAxes3D::new(0.05))
                    .map_err(&rerr)?;
                let tips: Vec<[f32; 3]> = ["thumb", "index", "middle", "ring", "pinky"]
                    .iter()
                    .map(|t| f32x3(&r[field(&format!("{side}_{t}_tip_pos_m"))]))
                    .collect();
                rec.log(
                    format!("{wrist}/fingertips"),
                    &rerun::Points3D::new(tips)
                        .with_radii([0.006])
                        .with_colors([rerun::Color::from_rgb(255, 140, 0)]),
                )
                .map_err(&rerr)?;
                // How far the robot's wrist is from this episode's (the followed state).
                let d_mm = (0..3)
                    .map(|k| (r[pos_f.start + k] - s[pos_f.start + k]).powi(2))
                    .sum::<f64>()
                    .sqrt()
                    * 1e3;
                let deg = match (
                    rotation_from_rot6d(&r[rot_f.clone()]),
                    rotation_from_rot6d(&s[rot_f]),
                ) {
                    (Ok(a), Ok(b)) => hp_core::geometry::angle_between(&a, &b).to_degrees(),
                    _ => f64::NAN,
                };
                for (name, v) in [("pos_err_mm", d_mm), ("rot_err_deg", deg)] {
                    if v.is_finite() {
                        rec.log(
                            format!("retarget/{side}/{name}"),
                            &rerun::Scalars::single(v),
                        )
                        .map_err(&rerr)?;
                    }
                }
            }
        }
        // Predicted chunks at their replanning frame: each model's wrist paths beside
        // the recorded actions' paths over the same frames.
        let here: Vec<&(String, usize, Vec<f64>)> =
            extra.chunks.iter().filter(|c| c.1 == i).collect();
        if !here.is_empty() {
            let q = here[0].2.len() / hp_core::layout::DIM;
            for side in ["left", "right"] {
                let pos = field(&format!("{side}_wrist_pos_m"));
                let future: Vec<[f32; 3]> = frames[i..(i + q).min(frames.len())]
                    .iter()
                    .map(|f| f32x3(&f.action[pos.clone()]))
                    .collect();
                rec.log(
                    format!("world/recorded/{side}_wrist_future"),
                    &rerun::LineStrips3D::new([future])
                        .with_radii([0.003])
                        .with_colors([rerun::Color::from_rgb(40, 40, 40)]),
                )
                .map_err(&rerr)?;
                for (k, (model, _, chunk)) in here.iter().enumerate() {
                    let path: Vec<[f32; 3]> = chunk
                        .chunks_exact(hp_core::layout::DIM)
                        .map(|u| f32x3(&u[pos.clone()]))
                        .collect();
                    let c = CHUNK_COLOURS[k % CHUNK_COLOURS.len()];
                    rec.log(
                        format!("world/predicted/{model}/{side}_wrist"),
                        &rerun::LineStrips3D::new([path])
                            .with_radii([0.003])
                            .with_colors([rerun::Color::from_rgb(c[0], c[1], c[2])]),
                    )
                    .map_err(&rerr)?;
                }
            }
        }
        log_series(&rec, "state", s).map_err(&rerr)?;
    }
    if let Some(sl) = &slowed {
        for (j, f) in sl.iter().enumerate() {
            rec.set_time_sequence("slow_frame", j as i64);
            rec.set_duration_secs("time", f.t_ns as f64 * 1e-9);
            log_series(&rec, "slowed/state", &f.state).map_err(&rerr)?;
        }
    }
    // Closed-loop rollouts in the same world, on their own step timeline (`time` shared:
    // a rollout starts at the episode's first configuration).
    let mut rollouts_index = serde_json::Map::new();
    for r in extra.rollouts {
        let m = &r.model;
        let (mut images, mut plans) = (0usize, 0usize);
        for (k, st) in r.steps.iter().enumerate() {
            rec.set_time_sequence("rollout_step", k as i64);
            rec.set_duration_secs("time", st.t_ns as f64 * 1e-9);
            if let Some(strips) = robot.as_ref().and_then(|rb| skeleton(rb, &st.q)) {
                rec.log(
                    format!("world/rollout/{m}/skeleton"),
                    &rerun::LineStrips3D::new(strips)
                        .with_radii([0.006])
                        .with_colors([rerun::Color::from_rgb(58, 157, 93)]),
                )
                .map_err(&rerr)?;
            }
            let o = st.object_m;
            rec.log(
                format!("world/rollout/{m}/object"),
                &rerun::Points3D::new([[
                    (o[0] - H1_HEAD_POS_M[0]) as f32,
                    (o[1] - H1_HEAD_POS_M[1]) as f32,
                    (o[2] - H1_HEAD_POS_M[2]) as f32,
                ]])
                .with_radii([0.02]),
            )
            .map_err(&rerr)?;
            rec.log(
                format!("rollout/{m}/held"),
                &rerun::Scalars::single(f64::from(st.held)),
            )
            .map_err(&rerr)?;
            if !st.plan.is_empty() {
                plans += 1;
                for side in ["left", "right"] {
                    let pos = field(&format!("{side}_wrist_pos_m"));
                    let path: Vec<[f32; 3]> = st
                        .plan
                        .chunks_exact(hp_core::layout::DIM)
                        .map(|u| f32x3(&u[pos.clone()]))
                        .collect();
                    rec.log(
                        format!("world/rollout/{m}/plan/{side}_wrist"),
                        &rerun::LineStrips3D::new([path]).with_radii([0.003]),
                    )
                    .map_err(&rerr)?;
                }
            }
            if !st.jpeg.is_empty() {
                images += 1;
                rec.log(format!("rollout/{m}/camera"), &encoded(st.jpeg.clone()))
                    .map_err(&rerr)?;
            }
        }
        rec.log(
            format!("rollout/{m}/outcome"),
            &rerun::TextLog::new(format!("{m}: {}", r.outcome)),
        )
        .map_err(&rerr)?;
        rollouts_index.insert(
            m.clone(),
            json!({"steps": r.steps.len(), "images": images, "plans": plans, "outcome": r.outcome}),
        );
    }
    rec.flush_blocking()
        .map_err(|e| StageError::internal(format!("{}: {e}", path.display())))?;
    drop(rec);
    let jpeg_bytes = std::fs::metadata(&images_path).map_or(0, |m| m.len());
    let mut predicted_models: Vec<&str> = extra.chunks.iter().map(|c| c.0.as_str()).collect();
    predicted_models.dedup();
    let mut predicted_points: BTreeMap<&str, usize> = BTreeMap::new();
    for c in extra.chunks {
        *predicted_points.entry(c.0.as_str()).or_default() += 1;
    }
    // The recorded path is drawn once per frame that has any model's chunk.
    let recorded_points = extra
        .chunks
        .iter()
        .map(|c| c.1)
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    Ok(json!({
        "file": file,
        "episode": ep.id,
        // By content digest, not path: the index holds no path of this machine.
        "episode_digest": ep.digest,
        "embodiment": meta.embodiment,
        "frames": frames.len(),
        "images": images_logged,
        "hand_keypoints": hands,
        "robot_skeleton": skel,
        "slowed_frames": slowed.as_ref().map(Vec::len),
        "retargeted_to": retarget.as_ref().map(|(m, _, _, _)| m.embodiment.clone()),
        "predicted_models": predicted_models,
        "predicted_points": predicted_points,
        "recorded_points": recorded_points,
        "rollouts": rollouts_index,
        "augment_frames": aug_frames,
        "variants": k_variants,
        "images_parquet_bytes": jpeg_bytes,
        "recoded_jpeg": meta.image_channel_order == ChannelOrder::Bgr,
    }))
}

/// `dataset.rrd` from the stats report.
fn record_dataset(stats_dir: &Path, out: &Path) -> Result<(), StageError> {
    let sp = stats_dir.join("stats.json");
    let stats: Value = serde_json::from_str(
        &std::fs::read_to_string(&sp)
            .map_err(|e| StageError::bad_input(&sp, None, e.to_string()))?,
    )
    .map_err(|e| StageError::bad_input(&sp, None, e.to_string()))?;
    let hp = stats_dir.join("histograms.json");
    let hist: Value = match std::fs::read_to_string(&hp) {
        Ok(t) => {
            serde_json::from_str(&t).map_err(|e| StageError::bad_input(&hp, None, e.to_string()))?
        }
        Err(_) => Value::Null,
    };
    let path = out.join("dataset.rrd");
    let rerr = rr_err(&path);
    let rec = RecordingStreamBuilder::new(APP)
        .recording_id("dataset")
        .save(&path)
        .map_err(&rerr)?;
    rec.set_log_time_enabled(false);
    let groups = stats["groups"].as_object().cloned().unwrap_or_default();
    let mut tabs: Vec<ContainerLike> = Vec::new();
    for g in groups.keys() {
        tabs.push(
            Vertical::new([
                rerun::blueprint::BarChartView::new(format!("{g} state mean"))
                    .with_origin(format!("/stats/{g}/state/mean"))
                    .into(),
                rerun::blueprint::BarChartView::new(format!("{g} state std"))
                    .with_origin(format!("/stats/{g}/state/std"))
                    .into(),
                rerun::blueprint::BarChartView::new(format!("{g} action mean"))
                    .with_origin(format!("/stats/{g}/action/mean"))
                    .into(),
                rerun::blueprint::BarChartView::new(format!("{g} action std"))
                    .with_origin(format!("/stats/{g}/action/std"))
                    .into(),
            ])
            .into(),
        );
    }
    let bp = Blueprint::new(Horizontal::new([
        TextDocumentView::new("report")
            .with_origin("/report")
            .into(),
        Tabs::new(tabs).into(),
    ]));
    bp.send(
        &rec,
        BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    )
    .map_err(&rerr)?;
    let nums = |v: &Value| -> Vec<f64> {
        v.as_array()
            .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
            .unwrap_or_default()
    };
    for (g, gv) in &groups {
        for kind in ["state", "action"] {
            let t = &gv[kind];
            rec.log_static(
                format!("stats/{g}/{kind}/mean"),
                &rerun::BarChart::new(nums(&t["mean"])),
            )
            .map_err(&rerr)?;
            rec.log_static(
                format!("stats/{g}/{kind}/std"),
                &rerun::BarChart::new(nums(&t["std_n1"])),
            )
            .map_err(&rerr)?;
            if let Some(dims) = hist["groups"][g][kind].as_array() {
                for f in &FIELDS {
                    for i in 0..f.len {
                        let h = &dims[f.offset + i];
                        let counts = nums(&h["counts"]);
                        if counts.is_empty() {
                            continue;
                        }
                        rec.log_static(
                            format!("stats/{g}/{kind}/hist/{}/{i}", f.name),
                            &rerun::BarChart::new(counts),
                        )
                        .map_err(&rerr)?;
                    }
                }
            }
        }
    }
    if let Some(cov) = stats["placement_coverage"].as_object() {
        for (e, cells) in cov {
            let c: Vec<u64> = cells
                .as_array()
                .map(|a| a.iter().map(|x| x.as_u64().unwrap_or(0)).collect())
                .unwrap_or_default();
            if c.len() == 9 {
                let data = rerun::datatypes::TensorData::new(
                    vec![3u64, 3],
                    rerun::datatypes::TensorBuffer::U64(c.into()),
                );
                rec.log_static(format!("coverage/{e}"), &rerun::Tensor::new(data))
                    .map_err(&rerr)?;
            }
        }
    }
    if let Some(labels) = stats["labels"].as_object() {
        for (e, kinds) in labels {
            for (k, vals) in kinds.as_object().into_iter().flatten() {
                let counts: Vec<f64> = vals
                    .as_object()
                    .map(|m| m.values().map(|v| v.as_f64().unwrap_or(0.0)).collect())
                    .unwrap_or_default();
                rec.log_static(format!("labels/{e}/{k}"), &rerun::BarChart::new(counts))
                    .map_err(&rerr)?;
            }
        }
    }
    let md = std::fs::read_to_string(stats_dir.join("report.md")).unwrap_or_default();
    rec.log_static("report", &rerun::TextDocument::from_markdown(md))
        .map_err(&rerr)?;
    rec.flush_blocking()
        .map_err(|e| StageError::internal(format!("{}: {e}", path.display())))?;
    Ok(())
}

/// The paths of the chosen episodes in another collection port (streamed).
fn by_id(
    job: &Job,
    port: &str,
    chosen: &[(EpisodeInput, EpisodeMeta)],
) -> Result<BTreeMap<String, PathBuf>, StageError> {
    let mut out = BTreeMap::new();
    if !job.has_input(port) {
        return Ok(out);
    }
    for e in job.collection(port)? {
        let e = e?;
        if chosen.iter().any(|(c, _)| c.id == e.id) {
            out.insert(e.id, e.path);
        }
    }
    Ok(out)
}

/// The colours of the models' predicted paths (the recorded path is dark grey).
const CHUNK_COLOURS: [[u8; 3]; 4] = [[27, 108, 168], [224, 123, 57], [58, 157, 93], [178, 58, 72]];

/// `evaluate`'s recorded chunks of the chosen episodes: id → [(model, frame, Q × 54)], in
/// the file's order (models as evaluate lists them, frames ascending).
type Chunks = BTreeMap<String, Vec<(String, usize, Vec<f64>)>>;

fn read_chunks(job: &Job, chosen: &[(EpisodeInput, EpisodeMeta)]) -> Result<Chunks, StageError> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::{Field, RowAccessor};
    let mut out: Chunks = BTreeMap::new();
    if !job.has_input("evaluation") {
        return Ok(out);
    }
    let p = job.artifact_input("evaluation")?.join("chunks.parquet");
    let bad = |e: String| StageError::bad_input(&p, None, e);
    let f = std::fs::File::open(&p).map_err(|e| StageError::io(&p, e))?;
    let r = SerializedFileReader::new(f).map_err(|e| bad(e.to_string()))?;
    for row in r.get_row_iter(None).map_err(|e| bad(e.to_string()))? {
        let row = row.map_err(|e| bad(e.to_string()))?;
        let episode = row.get_string(1).map_err(|e| bad(e.to_string()))?;
        if !chosen.iter().any(|(c, _)| &c.id == episode) {
            continue;
        }
        let model = row.get_string(0).map_err(|e| bad(e.to_string()))?.clone();
        let frame = row.get_long(2).map_err(|e| bad(e.to_string()))?;
        let list = row.get_list(3).map_err(|e| bad(e.to_string()))?;
        let values: Vec<f64> = list
            .elements()
            .iter()
            .map(|v| match v {
                Field::Double(x) => Ok(*x),
                other => Err(bad(format!("chunk value {other:?}"))),
            })
            .collect::<Result<_, _>>()?;
        if values.is_empty() || !values.len().is_multiple_of(hp_core::layout::DIM) || frame < 0 {
            return Err(bad(format!(
                "a chunk of {} values at frame {frame}",
                values.len()
            )));
        }
        out.entry(episode.clone())
            .or_default()
            .push((model, frame as usize, values));
    }
    Ok(out)
}

/// One recorded rollout of `evaluate` (`rollouts.parquet`).
struct RolloutRec {
    model: String,
    outcome: String,
    steps: Vec<RolloutStep>,
}

struct RolloutStep {
    t_ns: i64,
    q: Vec<f64>,
    object_m: [f64; 3],
    held: i32,
    /// Q × 54, empty where the step has no plan.
    plan: Vec<f64>,
    /// JPEG, empty where the step has no image.
    jpeg: Vec<u8>,
}

/// `evaluate`'s recorded rollouts of the chosen episodes: id → rollouts in the file's
/// order (models as evaluate lists them, steps ascending). None where the evaluation has
/// no `rollouts.parquet` (a report from before closed loops).
fn read_rollouts(
    job: &Job,
    chosen: &[(EpisodeInput, EpisodeMeta)],
) -> Result<BTreeMap<String, Vec<RolloutRec>>, StageError> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::{Field, List, RowAccessor};
    let mut out: BTreeMap<String, Vec<RolloutRec>> = BTreeMap::new();
    if !job.has_input("evaluation") {
        return Ok(out);
    }
    let p = job.artifact_input("evaluation")?.join("rollouts.parquet");
    if !p.is_file() {
        return Ok(out);
    }
    let bad = |e: String| StageError::bad_input(&p, None, e);
    let f = std::fs::File::open(&p).map_err(|e| StageError::io(&p, e))?;
    let r = SerializedFileReader::new(f).map_err(|e| bad(e.to_string()))?;
    let doubles = |l: &List| -> Result<Vec<f64>, StageError> {
        l.elements()
            .iter()
            .map(|v| match v {
                Field::Double(x) => Ok(*x),
                other => Err(bad(format!("rollout value {other:?}"))),
            })
            .collect()
    };
    for (i, row) in r
        .get_row_iter(None)
        .map_err(|e| bad(e.to_string()))?
        .enumerate()
    {
        let row = row.map_err(|e| bad(e.to_string()))?;
        let e = |x: parquet::errors::ParquetError| {
            StageError::bad_input(&p, Some(i as u64), x.to_string())
        };
        let episode = row.get_string(1).map_err(e)?;
        if !chosen.iter().any(|(c, _)| &c.id == episode) {
            continue;
        }
        let model = row.get_string(0).map_err(e)?;
        let step = row.get_long(2).map_err(e)?;
        let object = doubles(row.get_list(5).map_err(e)?)?;
        let object_m: [f64; 3] = object
            .try_into()
            .map_err(|_| StageError::bad_input(&p, Some(i as u64), "object_m is not 3 numbers"))?;
        let plan = doubles(row.get_list(7).map_err(e)?)?;
        if !plan.len().is_multiple_of(hp_core::layout::DIM) {
            return Err(StageError::bad_input(
                &p,
                Some(i as u64),
                format!("a plan of {} values", plan.len()),
            ));
        }
        let st = RolloutStep {
            t_ns: row.get_long(3).map_err(e)?,
            q: doubles(row.get_list(4).map_err(e)?)?,
            object_m,
            held: row.get_int(6).map_err(e)?,
            plan,
            jpeg: row.get_bytes(8).map_err(e)?.data().to_vec(),
        };
        let list = out.entry(episode.clone()).or_default();
        match list.last_mut() {
            Some(r) if &r.model == model && step > 0 => r.steps.push(st),
            _ => list.push(RolloutRec {
                model: model.clone(),
                outcome: row.get_string(9).map_err(e)?.clone(),
                steps: vec![st],
            }),
        }
    }
    Ok(out)
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let out = job.output_dir("recordings")?;
    let (chosen, total) = select(job)?;
    let chunks = read_chunks(job, &chosen)?;
    let rollouts = read_rollouts(job, &chosen)?;
    let slowed = by_id(job, "slowed", &chosen)?;
    let variants = by_id(job, "variants", &chosen)?;
    let retargeted = by_id(job, "retargeted", &chosen)?;
    let augment_frames = job.param_i64("augment_frames")?.max(0) as usize;
    let mut entries = Vec::new();
    for (ep, meta) in &chosen {
        let extra = Extra {
            slowed: slowed
                .get(&ep.id)
                .map(PathBuf::as_path)
                .filter(|_| meta.is_human()),
            variants: variants.get(&ep.id).map(PathBuf::as_path),
            retargeted: retargeted.get(&ep.id).map(PathBuf::as_path),
            chunks: chunks.get(&ep.id).map_or(&[], Vec::as_slice),
            rollouts: rollouts.get(&ep.id).map_or(&[], Vec::as_slice),
            augment_frames,
        };
        let e = record_episode(ep, meta, out, &extra)?;
        report.count("frames", e["frames"].as_u64().unwrap_or(0));
        entries.push(e);
    }
    let dataset = if job.has_input("stats") {
        let a = job.artifact_input("stats")?;
        record_dataset(a, out)?;
        Some("dataset.rrd")
    } else {
        None
    };
    report.count("recordings", entries.len() as u64);
    let index = json!({
        "schema": SCHEMA,
        "rerun": RERUN_VERSION,
        "dataset": dataset,
        "selected_of": total,
        "recordings": entries,
    });
    let p = out.join("index.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&index).map_err(StageError::internal)? + "\n",
    )
    .map_err(|e| StageError::io(&p, e))
}
