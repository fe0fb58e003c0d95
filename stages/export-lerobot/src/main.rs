//! `export-lerobot`: canonical episodes → one LeRobot dataset in the format the `lerobot`
//! package on PyPI reads (codebase version `v3.0`, lerobot 0.4.x; `schemas/lerobot.v3.md`):
//!
//! - `meta/info.json`: the features with dtypes, shapes and names (the 54-D state and
//!   action, one video per camera, our extras, lerobot's five defaults), fps, totals;
//! - `data/chunk-CCC/file-FFF.parquet`: one file per episode, rows in global `index`
//!   order; `timestamp` = `frame_index / fps`;
//! - `videos/observation.images.<camera>/chunk-CCC/file-FFF.mp4`: one per episode and
//!   camera, constant frame rate, encoded by ffmpeg (`hp_lerobot`), or copied from the
//!   episode's `lerobot-videos` output (the `videos` input) when that was encoded with the
//!   same parameters at the same size (the same bytes, without encoding again);
//! - `meta/episodes/chunk-000/file-000.parquet`, `meta/tasks.parquet` (the language
//!   descriptions, the task text as the pandas index lerobot reads), `meta/stats.json`
//!   (`stats.rs`);
//! - `hp-export.json`: which of our episodes each `episode_index` is, the parameters,
//!   the ffmpeg that encoded the videos, what was quarantined.
//!
//! Our labels travel as extra columns (`hp.episode_id`, `hp.embodiment`, `hp.task`,
//! `hp.background`, `hp.object`, `hp.placement`, `hp.split`, and the source clock's
//! `hp.t_ns`). An episode that cannot be a LeRobot episode (no frames, non-finite values,
//! another frame rate, no images where the dataset has cameras) is quarantined with its
//! reason and the export goes on. Streams: one episode's frames at a time; the images go
//! from `images.parquet` to ffmpeg as stored.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use hp_core::layout::DIM;
use hp_core::stage::{ById, stage_main};
use hp_core::{
    EpisodeInput, Job, ParamType, PortKind, QuarantineItem, StageDescription, StageError,
    StageKind, StageReport,
};
use hp_episode::{ChannelOrder, EpisodeMeta, Frame};
use hp_lerobot::{Camera, Codec, EpisodeVideos};
use parquet::file::metadata::KeyValue;
use serde_json::{Value, json};

mod stats;
mod table;

use table::Col;

/// The output's schema id: the LeRobot dataset format, codebase version 3.
const SCHEMA: &str = "lerobot/3";
const CODEBASE_VERSION: &str = "v3.0";
/// lerobot's `DEFAULT_CHUNK_SIZE`: files per chunk folder.
const CHUNK: u64 = 1000;

fn description() -> StageDescription {
    let d = StageDescription::new(
        "export-lerobot",
        1,
        StageKind::Reduce,
        "canonical episodes -> a LeRobot dataset (codebase v3.0, lerobot 0.4 on PyPI)",
    )
    .input(
        "episodes",
        PortKind::Collection,
        hp_episode::SCHEMA,
        "canonical episodes (robot episodes, human or slowed human episodes)",
    )
    .output(
        "lerobot",
        PortKind::Artifact,
        SCHEMA,
        "a LeRobot dataset folder: LeRobotDataset(repo_id, root=<this folder>)",
    );
    hp_lerobot::codec_params(d)
    .optional_input(
        "videos",
        PortKind::Collection,
        hp_lerobot::VIDEOS_SCHEMA,
        "lerobot-videos outputs, matched to the episodes by id: an episode's videos are copied from there when they were encoded as this export would encode them, else encoded here",
    )
    .param(
        "fps_tolerance",
        ParamType::Float,
        Some(json!(0.05)),
        "an episode whose median frame interval is further than this fraction from 1/fps is quarantined",
    )
    .param(
        "image_size",
        ParamType::IntList,
        Some(json!([])),
        "[width, height] every camera is encoded at; []: the largest the episodes have",
    )
    .param(
        "robot_type",
        ParamType::String,
        Some(json!("")),
        "info.json's robot_type; empty: the episodes' embodiments, sorted, joined by `+`",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

/// A camera of the dataset: its feature key and the size every episode is encoded at.
struct Cam {
    key: String,
    w: u32,
    h: u32,
}

/// What the first pass decides from the episodes' sidecars: the cameras (stereo if any
/// episode is) and the size every episode is encoded at (`image_size`, or the largest
/// the episodes have, so no camera loses resolution).
fn plan_cameras(job: &Job) -> Result<Vec<Cam>, StageError> {
    let mut stereo = false;
    let mut size: Option<(u32, u32)> = None;
    for ep in job.collection("episodes")? {
        let ep: EpisodeInput = ep?;
        let Ok(meta) = hp_episode::read_meta(&ep.path) else {
            continue; // the second pass quarantines it
        };
        if meta.cameras.is_empty() {
            continue;
        }
        stereo |= meta.cameras.iter().any(|c| c == "right");
        let s = hp_lerobot::native_size(&ep.path, &meta);
        if let Some((w, h)) = s
            && size
                .is_none_or(|(bw, bh)| u64::from(w) * u64::from(h) > u64::from(bw) * u64::from(bh))
        {
            size = Some((w, h));
        }
    }
    if let Some(asked) = hp_lerobot::image_size_from_job(job)? {
        size = size.map(|_| asked);
    }
    let Some((w, h)) = size else {
        return Ok(Vec::new());
    };
    // yuv420p needs even sizes.
    let (w, h) = (w & !1, h & !1);
    let names: &[&str] = if stereo {
        &["left", "right"]
    } else {
        &["left"]
    };
    Ok(names
        .iter()
        .map(|n| Cam {
            key: format!("observation.images.{n}"),
            w,
            h,
        })
        .collect())
}

/// Why an episode cannot be a LeRobot episode, before anything of it is written.
fn refuse(
    meta: &EpisodeMeta,
    frames: &[Frame],
    fps: i64,
    tol: f64,
    cams: &[Cam],
) -> Option<(Option<u64>, String)> {
    if frames.is_empty() {
        return Some((None, "no frames".into()));
    }
    if let Some(i) = frames
        .iter()
        .position(|f| f.state.iter().chain(&f.action).any(|v| !v.is_finite()))
    {
        return Some((Some(i as u64), "a non-finite state or action value".into()));
    }
    if !cams.is_empty() && (meta.cameras.is_empty() || frames.iter().all(|f| f.image.is_none())) {
        return Some((
            None,
            "no images: the dataset has cameras and LeRobot needs a frame of each for every frame"
                .into(),
        ));
    }
    if frames.len() > 1 {
        let mut d: Vec<i64> = frames
            .windows(2)
            .map(|w| w[1].t_ns.saturating_sub(w[0].t_ns))
            .collect();
        d.sort_unstable();
        let median_s = d[d.len() / 2] as f64 * 1e-9;
        let want = 1.0 / fps as f64;
        if ((median_s - want) / want).abs() > tol {
            return Some((
                None,
                format!(
                    "median frame interval {:.2} ms, but the dataset's fps = {fps} needs {:.2} ms (fps_tolerance {tol})",
                    median_s * 1e3,
                    want * 1e3
                ),
            ));
        }
    }
    None
}

/// The language description lerobot calls the task.
fn task_text(meta: &EpisodeMeta) -> String {
    meta.description
        .clone()
        .or_else(|| meta.labels.description.clone())
        .or_else(|| meta.task.clone())
        .or_else(|| meta.labels.task.clone())
        .unwrap_or_default()
}

fn chunk_file(e: u64) -> (u64, u64) {
    (e / CHUNK, e % CHUNK)
}

/// Per-episode bookkeeping for `meta/episodes`.
struct EpisodeRow {
    task: String,
    length: u64,
    from: u64,
}

#[derive(Default)]
struct Totals {
    images_held: u64,
    mono_duplicated: u64,
    rescaled: u64,
    swapped: u64,
    /// Videos copied from `lerobot-videos`, and encoded here.
    videos_reused: u64,
    videos_encoded: u64,
}

struct Dataset {
    fps: i64,
    cams: Vec<Cam>,
    codec: Codec,
    tasks: BTreeMap<String, i64>,
    task_order: Vec<String>,
    episodes: Vec<EpisodeRow>,
    /// Each exported episode's id and the BLAKE3 of its `frames.parquet`.
    ids: Vec<(String, String)>,
    embodiments: std::collections::BTreeSet<String>,
    state: stats::Vector,
    action: stats::Vector,
    scalars: BTreeMap<&'static str, stats::Scalar>,
    images: Vec<Camera>,
    totals: Totals,
    warnings: Vec<String>,
}

/// Scalar features with statistics: (key, histogram bin, integer-valued).
const SCALARS: [(&str, f64, bool); 7] = [
    ("hp.placement", 1.0, true),
    ("hp.t_ns", 1e6, true),
    ("timestamp", 1e-4, false),
    ("frame_index", 1.0, true),
    ("episode_index", 1.0, true),
    ("index", 1.0, true),
    ("task_index", 1.0, true),
];

impl Dataset {
    fn scalar(&mut self, key: &str, v: f64) {
        if let Some(s) = self.scalars.get_mut(key) {
            s.add(v);
        }
    }

    /// Write one episode (its data file and videos) as `episode_index` = the next one.
    fn add(
        &mut self,
        root: &Path,
        ep: &EpisodeInput,
        meta: &EpisodeMeta,
        frames: &[Frame],
        pre: Option<&Path>,
    ) -> Result<(), StageError> {
        let e = self.episodes.len() as u64;
        let (chunk, file) = chunk_file(e);
        let n = frames.len();
        let from = self.episodes.last().map_or(0, |r| r.from + r.length);
        let task = task_text(meta);
        let next_task = self.tasks.len() as i64;
        let task_index = *self.tasks.entry(task.clone()).or_insert_with(|| {
            self.task_order.push(task.clone());
            next_task
        });

        // Videos first: every camera's ffmpeg runs while the next frame is read.
        if !self.cams.is_empty() {
            self.encode(root, e, ep, meta, frames, pre)?;
        }

        let fps = self.fps as f64;
        let mut state = hp_episode::ListCol::<f32>::new();
        let mut action = hp_episode::ListCol::<f32>::new();
        let mut rows_s = Vec::with_capacity(n);
        let mut rows_a = Vec::with_capacity(n);
        let mut timestamp = Vec::with_capacity(n);
        let mut t_ns = Vec::with_capacity(n);
        let placement = meta.labels.placement.map_or(-1, i64::from);
        for (k, f) in frames.iter().enumerate() {
            let s: Vec<f32> = f.state.iter().map(|&v| v as f32).collect();
            let a: Vec<f32> = f.action.iter().map(|&v| v as f32).collect();
            state.push(Some(&s), false);
            action.push(Some(&a), false);
            let mut rs = [0.0; DIM];
            let mut ra = [0.0; DIM];
            for i in 0..DIM {
                rs[i] = f64::from(s[i]);
                ra[i] = f64::from(a[i]);
            }
            rows_s.push(rs);
            rows_a.push(ra);
            let ts = (k as f64 / fps) as f32;
            timestamp.push(ts);
            t_ns.push(f.t_ns);
            self.scalar("hp.placement", placement as f64);
            self.scalar("hp.t_ns", f.t_ns as f64);
            self.scalar("timestamp", f64::from(ts));
            self.scalar("frame_index", k as f64);
            self.scalar("episode_index", e as f64);
            self.scalar("index", (from + k as u64) as f64);
            self.scalar("task_index", task_index as f64);
        }
        self.state.add_episode(&rows_s);
        self.action.add_episode(&rows_a);
        let l = &meta.labels;
        let rep = |s: &Option<String>| vec![s.clone(); n];
        let i64s = |f: &dyn Fn(usize) -> i64| (0..n).map(f).collect::<Vec<_>>();
        let columns = vec![
            ("observation.state", Col::F32List(state)),
            ("action", Col::F32List(action)),
            ("hp.episode_id", Col::Str(vec![ep.id.clone(); n])),
            ("hp.embodiment", Col::Str(vec![meta.embodiment.clone(); n])),
            (
                "hp.task",
                Col::OptStr(rep(&l.task.clone().or_else(|| meta.task.clone()))),
            ),
            ("hp.background", Col::OptStr(rep(&l.background))),
            ("hp.object", Col::OptStr(rep(&l.object))),
            ("hp.placement", Col::I64(vec![placement; n])),
            ("hp.split", Col::OptStr(rep(&l.split))),
            ("hp.t_ns", Col::I64(t_ns)),
            ("timestamp", Col::F32(timestamp)),
            ("frame_index", Col::I64(i64s(&|k| k as i64))),
            ("episode_index", Col::I64(vec![e as i64; n])),
            ("index", Col::I64(i64s(&|k| (from + k as u64) as i64))),
            ("task_index", Col::I64(vec![task_index; n])),
        ];
        let path = root.join(format!("data/chunk-{chunk:03}/file-{file:03}.parquet"));
        table::write(&path, &columns, Vec::new())?;
        self.episodes.push(EpisodeRow {
            task,
            length: n as u64,
            from,
        });
        let digest = hp_lerobot::file_digest(meta, hp_episode::FRAMES_FILE);
        self.ids.push((ep.id.clone(), digest));
        self.embodiments.insert(meta.embodiment.clone());
        Ok(())
    }

    /// An episode's videos: copied from its `lerobot-videos` output (`pre`) when that
    /// was encoded exactly as this export would encode it, else encoded here.
    fn encode(
        &mut self,
        root: &Path,
        e: u64,
        ep: &EpisodeInput,
        meta: &EpisodeMeta,
        frames: &[Frame],
        pre: Option<&Path>,
    ) -> Result<(), StageError> {
        let (chunk, file) = chunk_file(e);
        let dir = &ep.path;
        let size = hp_lerobot::native_size(dir, meta);
        let target = (self.cams[0].w, self.cams[0].h);
        let scale = size.filter(|&s| s != target).map(|_| target);
        if scale.is_some() {
            self.totals.rescaled += 1;
        }
        if meta.image_channel_order == ChannelOrder::Bgr {
            self.totals.swapped += 1;
        }
        let stereo_src = meta.cameras.iter().any(|c| c == "right");
        if self.cams.len() > 1 && !stereo_src {
            self.totals.mono_duplicated += 1;
        }
        let outs: Vec<PathBuf> = self
            .cams
            .iter()
            .map(|c| {
                root.join(format!(
                    "videos/{}/chunk-{chunk:03}/file-{file:03}.mp4",
                    c.key
                ))
            })
            .collect();
        if let Some(pre) = pre {
            match self.reusable(pre, ep, meta, frames, target) {
                Ok(v) => {
                    for (ci, out) in outs.iter().enumerate() {
                        // A mono episode's left camera on both, as when encoded here.
                        let k = ci.min(v.files.len() - 1);
                        copy_file(&pre.join(&v.files[k]), out)?;
                        self.images[ci].merge(&v.image_stats[k]);
                    }
                    self.totals.images_held +=
                        frames.iter().filter(|f| f.image.is_none()).count() as u64;
                    self.totals.videos_reused += outs.len() as u64;
                    return Ok(());
                }
                Err(why) => self
                    .warnings
                    .push(format!("{}: videos encoded again: {why}", ep.id)),
            }
        }
        let enc =
            hp_lerobot::encode_episode(dir, meta, frames, &outs, self.fps, &self.codec, scale)?;
        self.totals.images_held += enc.images_held;
        for (st, add) in self.images.iter_mut().zip(&enc.image_stats) {
            st.merge(add);
        }
        self.totals.videos_encoded += outs.len() as u64;
        Ok(())
    }

    /// `pre`'s sidecar, if its videos are what [`Dataset::encode`] would make of this
    /// episode; else why not.
    fn reusable(
        &self,
        pre: &Path,
        ep: &EpisodeInput,
        meta: &EpisodeMeta,
        frames: &[Frame],
        size: (u32, u32),
    ) -> Result<EpisodeVideos, String> {
        let v = EpisodeVideos::read(pre)?;
        let digest = |f: &str| hp_lerobot::file_digest(meta, f);
        let mut differs = Vec::new();
        if v.episode != ep.id {
            differs.push(format!("episode {} (not {})", v.episode, ep.id));
        }
        if v.frames_blake3 != digest(hp_episode::FRAMES_FILE)
            || v.images_blake3 != digest(hp_episode::IMAGES_FILE)
            || v.frames != frames.len() as u64
        {
            differs.push("another version of the episode".into());
        }
        if v.fps != self.fps {
            differs.push(format!("fps {} (here {})", v.fps, self.fps));
        }
        if v.codec != self.codec {
            differs.push(format!("codec {:?} (here {:?})", v.codec, self.codec));
        }
        if (v.width, v.height) != size {
            differs.push(format!(
                "size {}x{} (here {}x{}: give lerobot-videos image_size = [{}, {}])",
                v.width, v.height, size.0, size.1, size.0, size.1
            ));
        }
        if v.files.is_empty() {
            differs.push("no videos".into());
        }
        if differs.is_empty() {
            Ok(v)
        } else {
            Err(differs.join("; "))
        }
    }
}

fn copy_file(from: &Path, to: &Path) -> Result<(), StageError> {
    if let Some(p) = to.parent() {
        std::fs::create_dir_all(p).map_err(|e| StageError::io(p, e))?;
    }
    std::fs::copy(from, to)
        .map(drop)
        .map_err(|e| StageError::io(from, e))
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let (fps, codec) = hp_lerobot::codec_from_job(job)?;
    let tol = job.param_f64("fps_tolerance")?;
    let root = job.output_dir("lerobot")?;
    let cams = plan_cameras(job)?;
    let mut ds = Dataset {
        fps,
        images: cams.iter().map(|_| Camera::new()).collect(),
        cams,
        codec,
        tasks: BTreeMap::new(),
        task_order: Vec::new(),
        episodes: Vec::new(),
        ids: Vec::new(),
        embodiments: Default::default(),
        state: stats::Vector::default(),
        action: stats::Vector::default(),
        scalars: SCALARS
            .iter()
            .map(|&(k, bin, int)| (k, stats::Scalar::new(bin, int)))
            .collect(),
        totals: Totals::default(),
        warnings: Vec::new(),
    };
    let mut pre = if job.has_input("videos") {
        Some(ById::new(job.collection("videos")?))
    } else {
        None
    };
    let mut quarantined = Vec::new();
    for ep in job.collection("episodes")? {
        let ep: EpisodeInput = ep?;
        let dir = &ep.path;
        let quarantine = |frame: Option<u64>, file: &str, reason: String| QuarantineItem {
            item: ep.id.clone(),
            file: Some(file.into()),
            frame,
            reason,
        };
        let meta = match hp_episode::read_meta(dir) {
            Ok(m) => m,
            Err(e) => {
                quarantined.push(quarantine(None, hp_episode::META_FILE, e.to_string()));
                continue;
            }
        };
        let frames = match hp_episode::read_frames(&dir.join(hp_episode::FRAMES_FILE)) {
            Ok(f) => f,
            Err(e) => {
                quarantined.push(quarantine(None, hp_episode::FRAMES_FILE, e.to_string()));
                continue;
            }
        };
        if let Some((frame, reason)) = refuse(&meta, &frames, fps, tol, &ds.cams) {
            quarantined.push(quarantine(frame, hp_episode::FRAMES_FILE, reason));
            continue;
        }
        let pre = match pre.as_mut() {
            Some(p) => p.take(&ep.id)?.map(|v| v.path),
            None => None,
        };
        ds.add(root, &ep, &meta, &frames, pre.as_deref())?;
    }
    for q in &quarantined {
        report.quarantine(q.clone());
    }
    report.count("episodes_exported", ds.episodes.len() as u64);
    report.count(
        "frames_exported",
        ds.episodes.last().map_or(0, |r| r.from + r.length),
    );
    report.count(
        "videos_written",
        ds.episodes.len() as u64 * ds.cams.len() as u64,
    );
    report.count("images_held", ds.totals.images_held);
    report.count("episodes_mono_duplicated", ds.totals.mono_duplicated);
    report.count("episodes_rescaled", ds.totals.rescaled);
    report.count("episodes_rb_swapped", ds.totals.swapped);
    report.count("videos_reused", ds.totals.videos_reused);
    report.count("videos_encoded", ds.totals.videos_encoded);
    report.warnings.append(&mut ds.warnings);
    write_meta(root, ds, job, &quarantined)
}

/// A JSON object with its keys in the given order (`serde_json` sorts them), printed
/// with lerobot's 4-space indent.
enum Ordered {
    Obj(Vec<(String, Ordered)>),
    V(Value),
}

impl Ordered {
    fn write(&self, out: &mut String, indent: usize) {
        match self {
            Ordered::V(v) => out.push_str(&v.to_string()),
            Ordered::Obj(kv) if kv.is_empty() => out.push_str("{}"),
            Ordered::Obj(kv) => {
                out.push_str("{\n");
                for (i, (k, v)) in kv.iter().enumerate() {
                    out.push_str(&" ".repeat(indent + 4));
                    out.push_str(&Value::String(k.clone()).to_string());
                    out.push_str(": ");
                    v.write(out, indent + 4);
                    if i + 1 < kv.len() {
                        out.push(',');
                    }
                    out.push('\n');
                }
                out.push_str(&" ".repeat(indent));
                out.push('}');
            }
        }
    }
}

fn obj(kv: Vec<(&str, Ordered)>) -> Ordered {
    Ordered::Obj(kv.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

fn v(x: Value) -> Ordered {
    Ordered::V(x)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), StageError> {
    if let Some(p) = path.parent() {
        std::fs::create_dir_all(p).map_err(|e| StageError::io(p, e))?;
    }
    std::fs::write(path, bytes).map_err(|e| StageError::io(path, e))
}

/// The names of the 54 dimensions (`layout::FIELDS`: `head_rot6d_0` …).
fn dim_names() -> Vec<String> {
    hp_core::layout::FIELDS
        .iter()
        .flat_map(|f| (0..f.len).map(move |i| format!("{}_{i}", f.name)))
        .collect()
}

fn write_meta(
    root: &Path,
    ds: Dataset,
    job: &Job,
    quarantined: &[QuarantineItem],
) -> Result<(), StageError> {
    let n_ep = ds.episodes.len() as u64;
    let total = ds.episodes.last().map_or(0, |r| r.from + r.length);
    // info.json
    let vector = |names: Vec<String>| {
        obj(vec![
            ("dtype", v(json!("float32"))),
            ("shape", v(json!([DIM]))),
            ("names", v(json!(names))),
        ])
    };
    let scalar = |dtype: &str| {
        obj(vec![
            ("dtype", v(json!(dtype))),
            ("shape", v(json!([1]))),
            ("names", v(Value::Null)),
        ])
    };
    let mut features = vec![
        ("observation.state".to_string(), vector(dim_names())),
        ("action".to_string(), vector(dim_names())),
    ];
    for c in &ds.cams {
        features.push((
            c.key.clone(),
            obj(vec![
                ("dtype", v(json!("video"))),
                ("shape", v(json!([c.h, c.w, 3]))),
                ("names", v(json!(["height", "width", "channels"]))),
                (
                    "info",
                    obj(vec![
                        ("video.height", v(json!(c.h))),
                        ("video.width", v(json!(c.w))),
                        ("video.codec", v(json!(ds.codec.canonical()))),
                        ("video.pix_fmt", v(json!("yuv420p"))),
                        ("video.is_depth_map", v(json!(false))),
                        ("video.fps", v(json!(ds.fps))),
                        ("video.channels", v(json!(3))),
                        ("has_audio", v(json!(false))),
                    ]),
                ),
            ]),
        ));
    }
    for (k, t) in [
        ("hp.episode_id", "string"),
        ("hp.embodiment", "string"),
        ("hp.task", "string"),
        ("hp.background", "string"),
        ("hp.object", "string"),
        ("hp.placement", "int64"),
        ("hp.split", "string"),
        ("hp.t_ns", "int64"),
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        features.push((k.to_string(), scalar(t)));
    }
    let robot_type = match job.param_str("robot_type")? {
        "" => ds.embodiments.iter().cloned().collect::<Vec<_>>().join("+"),
        s => s.to_string(),
    };
    let info = obj(vec![
        ("codebase_version", v(json!(CODEBASE_VERSION))),
        ("robot_type", v(json!(robot_type))),
        ("total_episodes", v(json!(n_ep))),
        ("total_frames", v(json!(total))),
        ("total_tasks", v(json!(ds.task_order.len()))),
        ("chunks_size", v(json!(CHUNK))),
        ("data_files_size_in_mb", v(json!(100))),
        ("video_files_size_in_mb", v(json!(200))),
        ("fps", v(json!(ds.fps))),
        ("splits", v(json!({ "train": format!("0:{n_ep}") }))),
        (
            "data_path",
            v(json!(
                "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
            )),
        ),
        (
            "video_path",
            v(if ds.cams.is_empty() {
                Value::Null
            } else {
                json!("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
            }),
        ),
        ("features", Ordered::Obj(features)),
    ]);
    let mut text = String::new();
    info.write(&mut text, 0);
    write_file(&root.join("meta/info.json"), text.as_bytes())?;

    // stats.json
    let mut st = serde_json::Map::new();
    st.insert("observation.state".into(), ds.state.json());
    st.insert("action".into(), ds.action.json());
    for (c, s) in ds.cams.iter().zip(&ds.images) {
        st.insert(c.key.clone(), s.json());
    }
    for (k, s) in &ds.scalars {
        st.insert((*k).into(), s.json());
    }
    let text = serde_json::to_string_pretty(&Value::Object(st)).map_err(StageError::from_error)?;
    write_file(&root.join("meta/stats.json"), text.as_bytes())?;

    // tasks.parquet: the task text is the pandas index lerobot reads (`tasks.iloc[i].name`).
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "hp export-lerobot"},
        "pandas_version": "2.2.0"
    });
    table::write(
        &root.join("meta/tasks.parquet"),
        &[
            (
                "task_index",
                Col::I64((0..ds.task_order.len() as i64).collect()),
            ),
            ("task", Col::Str(ds.task_order.clone())),
        ],
        vec![KeyValue::new("pandas".into(), pandas.to_string())],
    )?;

    // meta/episodes: one row per episode, in order.
    let eps = &ds.episodes;
    let col_i64 = |f: &dyn Fn(usize, &EpisodeRow) -> i64| {
        Col::I64(eps.iter().enumerate().map(|(i, r)| f(i, r)).collect())
    };
    let mut cols: Vec<(String, Col)> = vec![
        ("episode_index".into(), col_i64(&|i, _| i as i64)),
        (
            "tasks".into(),
            Col::StrList(eps.iter().map(|r| vec![r.task.clone()]).collect()),
        ),
        ("length".into(), col_i64(&|_, r| r.length as i64)),
        (
            "data/chunk_index".into(),
            col_i64(&|i, _| chunk_file(i as u64).0 as i64),
        ),
        (
            "data/file_index".into(),
            col_i64(&|i, _| chunk_file(i as u64).1 as i64),
        ),
        ("dataset_from_index".into(), col_i64(&|_, r| r.from as i64)),
        (
            "dataset_to_index".into(),
            col_i64(&|_, r| (r.from + r.length) as i64),
        ),
    ];
    for c in &ds.cams {
        let k = &c.key;
        cols.push((
            format!("videos/{k}/chunk_index"),
            col_i64(&|i, _| chunk_file(i as u64).0 as i64),
        ));
        cols.push((
            format!("videos/{k}/file_index"),
            col_i64(&|i, _| chunk_file(i as u64).1 as i64),
        ));
        cols.push((
            format!("videos/{k}/from_timestamp"),
            Col::F64(vec![0.0; eps.len()]),
        ));
        cols.push((
            format!("videos/{k}/to_timestamp"),
            Col::F64(
                eps.iter()
                    .map(|r| r.length as f64 / ds.fps as f64)
                    .collect(),
            ),
        ));
    }
    cols.push((
        "meta/episodes/chunk_index".into(),
        Col::I64(vec![0; eps.len()]),
    ));
    cols.push((
        "meta/episodes/file_index".into(),
        Col::I64(vec![0; eps.len()]),
    ));
    table::write(
        &root.join("meta/episodes/chunk-000/file-000.parquet"),
        &cols,
        Vec::new(),
    )?;

    // Our provenance: which episode each index is, how it was made, what was left out.
    let hp = json!({
        "schema": SCHEMA,
        "codebase_version": CODEBASE_VERSION,
        "stage": {"name": job.stage, "version": job.version},
        "params": job.params,
        "ffmpeg": hp_lerobot::video::ffmpeg_version(),
        "cameras": ds.cams.iter().map(|c| json!({"key": c.key, "width": c.w, "height": c.h})).collect::<Vec<_>>(),
        "episodes": ds.ids.iter().enumerate().map(|(i, (id, d))| json!({"episode_index": i, "id": id, "frames_blake3": d})).collect::<Vec<_>>(),
        "quarantined": quarantined.iter().map(|q| json!({"id": q.item, "file": q.file, "frame": q.frame, "reason": q.reason})).collect::<Vec<_>>(),
        "counts": {
            "images_held": ds.totals.images_held,
            "episodes_mono_duplicated": ds.totals.mono_duplicated,
            "episodes_rescaled": ds.totals.rescaled,
            "episodes_rb_swapped": ds.totals.swapped,
        },
    });
    let text = serde_json::to_string_pretty(&hp).map_err(StageError::from_error)?;
    write_file(&root.join("hp-export.json"), text.as_bytes())?;
    Ok(())
}
