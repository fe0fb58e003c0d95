//! `evaluate`: policies on held-out test episodes, offline, per generalization axis
//! (`hp.evaluate/1`, `schemas/hp.evaluate.v1.md`).
//!
//! A reduce stage. Inputs: the checkpoints of one or more `train` instances (an
//! `artifacts` port: each is a model, named by its stage), the test episodes (canonical
//! episodes labelled `split = test_<axis>`, as `synth --test` writes them), and optionally
//! the raw test logs whose `truth.json` gives each episode's grasp. Named baselines can be
//! added as rows: `oracle` (the recorded actions: zero error, the metrics' own check) and
//! `hold` (the first state forever).
//!
//! Per (model, episode): the policy is queried at the authors' replanning points (every
//! `chunk − replan_margin` frames, z = 0) from the frame's state and images, and each
//! predicted chunk is compared with the recorded actions it covers: L1 (raw and
//! normalized), wrist position (mm) and orientation (deg) errors, fingertip error (mm),
//! hand open/close agreement, and at the grasp frame the predicted wrist against the true
//! grasp point (`goal_mm`) with a success proxy (`goal_mm ≤ success_mm`, hand closed).
//!
//! Outputs: `episodes.parquet` (one row per model and episode), `metrics.json` (tables per
//! axis in the paper's shape — rows models, columns I.D. and each O.O.D. axis — with
//! counts and 95 % Wilson intervals; per task; a 3×3 placement heat map per model) and
//! `report.md` and `report.html` (the same tables with SVG plots: success and goal error per
//! axis, the placement heat maps; self-contained, no script). The tables are grouped in plain Rust, not polars: see ARCHITECTURE.md.

mod cli;
mod closed;
mod html;
mod metrics;
mod sweep;
mod table;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use candle_core::Device;
use hp_core::kinematics::Side;
use hp_core::layout::DIM;
use hp_core::stage::stage_main;
use hp_core::{
    EpisodeInput, Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport,
};
use hp_episode::{ChannelOrder, EpisodeMeta, ImageReader};
use hp_policy::checkpoint::Loaded;
use hp_policy::vision::ImageEncoder;
use serde_json::{Value, json};

use metrics::{EpisodeMetrics, Grasp, score, wilson};

const SCHEMA: &str = "hp.evaluate/1";
const AXES: [&str; 4] = ["id", "ood_background", "ood_object", "ood_placement"];
const AXIS_TITLES: [&str; 4] = [
    "I.D.",
    "O.O.D. background",
    "O.O.D. object",
    "O.O.D. placement",
];

fn description() -> StageDescription {
    StageDescription::new(
        "evaluate",
        1,
        StageKind::Reduce,
        "policies on held-out test episodes: offline metrics and success per generalization axis",
    )
    .optional_input(
        "checkpoints",
        PortKind::Artifacts,
        hp_policy::checkpoint::SCHEMA,
        "train checkpoints, one model each (named by their stage)",
    )
    .input(
        "episodes",
        PortKind::Collection,
        hp_episode::SCHEMA,
        "test episodes (labels `split = test_<axis>`); others are skipped",
    )
    .optional_input(
        "truth",
        PortKind::Collection,
        "raw.robot-log/1",
        "the raw test logs: `truth.json` gives each episode's grasp (synth)",
    )
    .output(
        "report",
        PortKind::Artifact,
        SCHEMA,
        "episodes.parquet, chunks.parquet, metrics.json, report.md, report.html",
    )
    .param(
        "baselines",
        ParamType::StringList,
        Some(json!([])),
        "extra rows: `oracle` (the recorded actions), `hold` (the first state forever)",
    )
    .param(
        "baseline_chunk",
        ParamType::Int,
        Some(json!(100)),
        "the baselines' chunk length (HAT's 100)",
    )
    .param(
        "replan_margin",
        ParamType::Int,
        Some(json!(10)),
        "replan every chunk − margin frames (the authors: 10)",
    )
    .param(
        "success_mm",
        ParamType::Float,
        Some(json!(30.0)),
        "success proxy: the predicted grasp-hand wrist within this of the true grasp point (and the hand closed)",
    )
    .param(
        "record_chunks",
        ParamType::Int,
        Some(json!(4)),
        "test episodes (a seeded sample by id) whose predicted chunks go to chunks.parquet and, with closed_loop, whose rollouts go to rollouts.parquet, for `visualize`",
    )
    .param(
        "weights",
        ParamType::Path,
        Some(json!("")),
        "the frozen DINOv2 safetensors the dinov2 checkpoints were trained with",
    )
    .param(
        "closed_loop",
        ParamType::Bool,
        Some(json!(false)),
        "also roll every model out in the synthetic world's simulator (schemas/hp.rollout.v1.md; needs `truth`)",
    )
    .param(
        "rollout_camera",
        ParamType::String,
        Some(json!("640x480")),
        "WxH of the head camera rendered for closed-loop rollouts (synth's robot_camera), or `recorded`: each test episode's own image size",
    )
    .param(
        "controller",
        ParamType::String,
        Some(json!("authors")),
        "closed-loop controller from actions to joints: authors (their filters and pink steps at 60 Hz, retarget's authors mode) or exact (arm IK to convergence)",
    )
    .param(
        "temporal_ensemble",
        ParamType::Float,
        Some(json!(0.0)),
        "closed loops: 0 = replan every chunk − replan_margin steps; k > 0 = ACT's temporal ensembling (query every step, chunks averaged with weights exp(−k·i), ACT's k = 0.01)",
    )
    .param(
        "sweep",
        ParamType::String,
        Some(json!("")),
        "an embodiment: also plot success against the checkpoints' training episodes of it, a line per stage family",
    )
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("rollout") {
        return cli::main(&args[1..]);
    }
    stage_main(description(), run)
}

/// A row of the tables: a checkpoint or a baseline.
enum Kind {
    Checkpoint(Box<(Loaded, ImageEncoder)>),
    Oracle,
    Hold,
}

struct Model {
    name: String,
    source: String,
    /// A matrix instance's parameters (how the manifest expanded its `train` stage).
    params: serde_json::Map<String, Value>,
    kind: Kind,
    chunk: usize,
}

impl Model {
    /// The row label: the name, with a matrix instance's parameters.
    fn label(&self) -> String {
        if self.params.is_empty() {
            return self.name.clone();
        }
        let p: Vec<String> = self
            .params
            .iter()
            .map(|(k, v)| match v {
                // Strings bare (`normalization=shared`), other values as JSON.
                Value::String(s) => format!("{k}={s}"),
                v => format!("{k}={v}"),
            })
            .collect();
        format!("{} ({})", self.name, p.join(", "))
    }
}

/// One (model, episode) result with the episode's labels.
struct Row {
    model: usize,
    episode: String,
    axis: usize,
    task: Option<String>,
    background: Option<String>,
    object: Option<String>,
    placement: Option<u8>,
    m: EpisodeMetrics,
}

fn to54(v: &[f32]) -> [f64; DIM] {
    std::array::from_fn(|k| v.get(k).map_or(f64::NAN, |x| f64::from(*x)))
}

/// The raw test logs' `truth.json` files (those that have one): (episode id, path, JSON).
fn truth_files(job: &Job) -> Result<Vec<(String, PathBuf, Value)>, StageError> {
    let mut out = Vec::new();
    if !job.has_input("truth") {
        return Ok(out);
    }
    for e in job.collection("truth")? {
        let e = e?;
        let p = e.path.join("truth.json");
        if !p.is_file() {
            continue;
        }
        let v: Value = std::fs::read_to_string(&p)
            .map_err(|x| x.to_string())
            .and_then(|t| serde_json::from_str(&t).map_err(|x| x.to_string()))
            .map_err(|x| StageError::bad_input(&p, None, x))?;
        out.push((e.id, p, v));
    }
    Ok(out)
}

/// The grasps of the raw test logs (`truth.json`'s `grasp`), by episode id.
fn read_truth(logs: &[(String, PathBuf, Value)]) -> Result<BTreeMap<String, Grasp>, StageError> {
    let mut out = BTreeMap::new();
    for (id, p, v) in logs {
        let g = &v["grasp"];
        if g.is_null() {
            continue;
        }
        let bad = |what: &str| StageError::bad_input(p, None, format!("grasp: {what}"));
        let frame = g["frame"].as_u64().ok_or_else(|| bad("no `frame`"))? as usize;
        let side = match g["hand"].as_str() {
            Some("left") => Side::Left,
            Some("right") => Side::Right,
            _ => return Err(bad("`hand` is not left or right")),
        };
        let pos: Vec<f64> = g["wrist_pos_m_unified"]
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default();
        let wrist_pos_m: [f64; 3] = pos
            .try_into()
            .map_err(|_| bad("`wrist_pos_m_unified` is not 3 numbers"))?;
        out.insert(
            id.clone(),
            Grasp {
                frame,
                side,
                wrist_pos_m,
            },
        );
    }
    Ok(out)
}

fn models(job: &Job) -> Result<Vec<Model>, StageError> {
    let mut out = Vec::new();
    let device = Device::Cpu;
    let weights = PathBuf::from(job.param_str("weights")?);
    if job.has_input("checkpoints") {
        for item in job.artifact_inputs("checkpoints")? {
            let w = (!weights.as_os_str().is_empty()).then_some(weights.as_path());
            let name = item
                .source
                .rsplit_once('.')
                .map_or(item.source.as_str(), |(stage, _)| stage)
                .to_string();
            let mut m = load_checkpoint(&item.path, w, &device, name)
                .map_err(|e| StageError::bad_input(&item.path, None, e))?;
            m.source = item.source.clone();
            m.params = item.params.clone().into_iter().collect();
            out.push(m);
        }
    }
    let chunk = job.param_i64("baseline_chunk")?.max(1) as usize;
    for b in job.param_str_list("baselines")? {
        let kind = match b.as_str() {
            "oracle" => Kind::Oracle,
            "hold" => Kind::Hold,
            other => {
                return Err(StageError::internal(format!(
                    "parameter `baselines`: `{other}` is not oracle or hold"
                )));
            }
        };
        out.push(Model {
            name: b.clone(),
            source: format!("baseline:{b}"),
            params: serde_json::Map::new(),
            kind,
            chunk,
        });
    }
    if out.is_empty() {
        return Err(StageError::internal(
            "nothing to evaluate: connect `checkpoints` or name `baselines`",
        ));
    }
    Ok(out)
}

/// The seeded key that picks the episodes whose chunks (and rollouts) are recorded.
fn chunk_key(id: &str) -> u64 {
    hp_core::rng::Rng::keyed(0, id.as_bytes(), 0, 0).next_u64()
}

/// A checkpoint folder as a model named `name` (its encoder from `weights` where the
/// checkpoint uses DINOv2).
fn load_checkpoint(
    path: &Path,
    weights: Option<&Path>,
    device: &Device,
    name: String,
) -> Result<Model, String> {
    let loaded = Loaded::load(path, device).map_err(|e| e.to_string())?;
    let enc = ImageEncoder::for_model(&loaded.config.model, weights, device)
        .map_err(|e| format!("{e} (parameter `weights`)"))?;
    Ok(Model {
        name,
        source: path.display().to_string(),
        params: serde_json::Map::new(),
        chunk: loaded.config.model.chunk,
        kind: Kind::Checkpoint(Box::new((loaded, enc))),
    })
}

/// The JPEGs of the image rows in `rows` (sorted), read in one pass.
type Jpegs = BTreeMap<u32, (Vec<u8>, Option<Vec<u8>>)>;

fn read_images(dir: &Path, rows: &[u32]) -> Result<Jpegs, StageError> {
    let mut out = BTreeMap::new();
    if rows.is_empty() {
        return Ok(out);
    }
    let p = dir.join(hp_episode::IMAGES_FILE);
    let mut r =
        ImageReader::open(&p).map_err(|e| StageError::bad_input(&p, None, e.to_string()))?;
    let last = *rows.iter().max().unwrap_or(&0);
    let mut i = 0u32;
    while i <= last {
        let Some(row) = r
            .next_row()
            .map_err(|e| StageError::bad_input(&p, None, e.to_string()))?
        else {
            return Err(StageError::bad_input(
                &p,
                None,
                format!("image row {last} past the end ({i} rows)"),
            ));
        };
        if rows.binary_search(&i).is_ok() {
            out.insert(i, (row.left, row.right));
        }
        i += 1;
    }
    Ok(out)
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let out = job.output_dir("report")?;
    let models = models(job)?;
    let logs = truth_files(job)?;
    let truth = read_truth(&logs)?;
    let margin = job.param_i64("replan_margin")?.max(0) as usize;
    let success_mm = job.param_f64("success_mm")?;
    let mut rows: Vec<Row> = Vec::new();
    let mut skipped = 0u64;
    // The predicted chunks of a seeded sample of episodes (the smallest keys), for
    // `visualize`: (key, id) → [(model, t, chunk)].
    let keep = job.param_i64("record_chunks")?.max(0) as usize;
    let mut kept: table::KeptChunks = BTreeMap::new();
    // Read leniently: a job planned by a `pipeline` that described an older `evaluate`
    // (a run already under way when the binary was rebuilt) lacks them.
    let closed_loop = job
        .params
        .get("closed_loop")
        .and_then(Value::as_bool)
        .unwrap_or(false);
    let camera = match job
        .params
        .get("rollout_camera")
        .and_then(Value::as_str)
        .unwrap_or("640x480")
    {
        "recorded" => None,
        wxh => Some(parse_wxh(wxh).ok_or_else(|| {
            StageError::internal(
                "parameter `rollout_camera`: want WxH (e.g. 640x480) or `recorded`",
            )
        })?),
    };
    let control = job
        .params
        .get("controller")
        .and_then(Value::as_str)
        .unwrap_or("authors")
        .to_string();
    if !matches!(control.as_str(), "authors" | "exact") {
        return Err(StageError::internal(format!(
            "parameter `controller`: `{control}` is not authors or exact"
        )));
    }
    let ensemble = job
        .params
        .get("temporal_ensemble")
        .and_then(Value::as_f64)
        .unwrap_or(0.0);
    if !(ensemble >= 0.0 && ensemble.is_finite()) {
        return Err(StageError::internal(format!(
            "parameter `temporal_ensemble`: {ensemble} is not a finite k ≥ 0"
        )));
    }
    let lc = closed::LoopConfig {
        margin,
        camera,
        control: control.clone(),
        ensemble_k: (ensemble > 0.0).then_some(ensemble),
    };
    let mut timing = closed::Timing::default();
    if closed_loop && !job.has_input("truth") {
        return Err(StageError::internal(
            "closed_loop needs the raw test logs: connect `truth`",
        ));
    }
    let scenes = if closed_loop {
        read_scenes(&logs)?
    } else {
        BTreeMap::new()
    };
    let mut kits: BTreeMap<String, hp_world::kit::Kit> = BTreeMap::new();
    let mut rollouts: Vec<(usize, usize, closed::Rollout)> = Vec::new();
    let mut rollout_rows: Vec<Value> = Vec::new();
    let episodes: Vec<(EpisodeInput, EpisodeMeta)> = job
        .collection("episodes")?
        .map(|e| {
            let e = e?;
            let meta: EpisodeMeta = hp_episode::read_meta(&e.path)
                .map_err(|x| StageError::bad_input(&e.path, None, x.to_string()))?;
            Ok((e, meta))
        })
        .collect::<Result<_, StageError>>()?;
    // The episodes whose predicted chunks are kept: a seeded sample, the `record_chunks`
    // smallest keys among the test episodes (only they carry their chunks to the merge);
    // with closed loops, their rollouts are recorded too.
    let kept_ids: std::collections::BTreeSet<String> = {
        let mut keys: Vec<(u64, &str)> = episodes
            .iter()
            .filter(|(_, m)| test_axis(m).is_some())
            .map(|(e, _)| (chunk_key(&e.id), e.id.as_str()))
            .collect();
        keys.sort_unstable();
        keys.into_iter()
            .take(keep)
            .map(|(_, id)| id.to_string())
            .collect()
    };
    let traced = if closed_loop {
        kept_ids.clone()
    } else {
        Default::default()
    };
    // Every embodiment's robot kit, built once (the rollouts share them).
    if closed_loop {
        for (e, meta) in &episodes {
            if test_axis(meta).is_none() || kits.contains_key(&meta.embodiment) {
                continue;
            }
            let k = hp_world::kit::kit(&meta.embodiment)
                .map_err(|x| StageError::bad_input(&e.path, None, format!("closed_loop: {x}")))?;
            kits.insert(meta.embodiment.clone(), k);
        }
    }
    let ctx = EpisodeCtx {
        models: &models,
        truth: &truth,
        scenes: &scenes,
        kits: &kits,
        lc: &lc,
        traced: &traced,
        kept_ids: &kept_ids,
        closed_loop,
        margin,
        success_mm,
    };
    // The test episodes side by side on the stage's threads (`RAYON_NUM_THREADS`, which
    // `pipeline` sets: all the cores when nothing else runs, as after a new capture), then
    // merged in episode order: the outputs are the same bytes at any thread count, and
    // the first failing episode in that order is the error.
    let per_episode: Vec<Result<Option<EpisodeOut>, StageError>> = {
        use rayon::prelude::*;
        episodes
            .par_iter()
            .with_max_len(1)
            .map(|(e, meta)| evaluate_episode(&ctx, e, meta))
            .collect()
    };
    let mut traces: Vec<table::RolloutTrace> = Vec::new();
    for out in per_episode {
        let Some(out) = out? else {
            skipped += 1;
            continue;
        };
        timing.add(&out.timing);
        rollout_rows.extend(out.rollout_rows);
        traces.extend(out.traces);
        report.count("rollouts", out.rollouts.len() as u64);
        rollouts.extend(out.rollouts);
        if let Some((key, chunks)) = out.kept {
            kept.entry(key).or_default().extend(chunks);
        }
        while kept.len() > keep {
            kept.pop_last();
        }
        for row in out.rows {
            report.count("predictions", row.m.points);
            rows.push(row);
        }
        report.count("episodes", 1);
    }
    report.count("episodes_not_test", skipped);
    if rows.is_empty() {
        return Err(StageError::bad_input(
            PathBuf::from("episodes"),
            None,
            format!("no test episodes (labels `split = test_<axis>`); {skipped} others skipped"),
        ));
    }
    rows.sort_by(|a, b| (a.model, &a.episode).cmp(&(b.model, &b.episode)));
    table::write_episodes(&out.join("episodes.parquet"), &rows, &models)?;
    table::write_chunks(&out.join("chunks.parquet"), kept)?;
    traces.sort_by(|a, b| (&a.episode, &a.model).cmp(&(&b.episode, &b.model)));
    table::write_rollouts(&out.join("rollouts.parquet"), &traces)?;
    let mut metrics = summarize(&rows, &models, job, &truth)?;
    if closed_loop {
        tracing::info!(
            "closed loop: {} rollouts, {} steps, {} policy queries; render {:.1} s, encode {:.1} s, predict {:.1} s, controller {:.1} s, simulator {:.1} s",
            rollouts.len(),
            timing.steps,
            timing.queries,
            timing.render_s,
            timing.encode_s,
            timing.predict_s,
            timing.control_s,
            timing.sim_s
        );
        metrics["closed_loop"] = json!({
            "temporal_ensemble": lc.ensemble_k,
            "time_limit": format!("the recorded duration + {} s", closed::LIMIT_TAIL_S),
            "controller": match control.as_str() {
                "exact" => "exact (arm IK to convergence, closure fitted to the fingertips)",
                _ => "authors (wrist filter, pink steps and output low-pass at 60 Hz; fingertip low-pass, closure fitted)",
            },
            "by_axis": closed::tables(&models, &rollouts, &AXES),
            "by_task": closed::tables_by_task(&models, &rollouts, &AXES),
            "placement_heatmap": closed::heatmap(&models, &rollouts),
            "rollouts": rollout_rows,
        });
    }
    let sweep_of = job.param_str("sweep")?;
    if !sweep_of.is_empty() {
        metrics["sweep"] =
            sweep::sweep(sweep_of, &models, &metrics["by_axis"]).map_err(StageError::internal)?;
    }
    let p = out.join("metrics.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&metrics).map_err(StageError::from_error)? + "\n",
    )
    .map_err(|x| StageError::io(&p, x))?;
    let p = out.join("report.md");
    std::fs::write(&p, report_md(&metrics, &models)).map_err(|x| StageError::io(&p, x))?;
    let names: Vec<(String, String)> = models.iter().map(|m| (m.name.clone(), m.label())).collect();
    let p = out.join("report.html");
    std::fs::write(&p, html::report_html(&metrics, &names, &pct, &num))
        .map_err(|x| StageError::io(&p, x))?;
    Ok(())
}

/// The axis of a test episode (`split = test_<axis>`), `None` for any other.
fn test_axis(meta: &EpisodeMeta) -> Option<usize> {
    meta.labels
        .split
        .as_deref()
        .and_then(|s| s.strip_prefix("test_"))
        .and_then(|a| AXES.iter().position(|x| *x == a))
}

/// What every episode's evaluation reads.
struct EpisodeCtx<'a> {
    models: &'a [Model],
    truth: &'a BTreeMap<String, Grasp>,
    scenes: &'a BTreeMap<String, closed::SceneTruth>,
    kits: &'a BTreeMap<String, hp_world::kit::Kit>,
    lc: &'a closed::LoopConfig,
    traced: &'a std::collections::BTreeSet<String>,
    kept_ids: &'a std::collections::BTreeSet<String>,
    closed_loop: bool,
    margin: usize,
    success_mm: f64,
}

/// An episode's predicted chunks: (model, frame, chunk).
type ModelChunks = Vec<(String, usize, Vec<[f64; DIM]>)>;

/// One test episode's share of the outputs, merged in episode order.
struct EpisodeOut {
    rows: Vec<Row>,
    rollout_rows: Vec<Value>,
    rollouts: Vec<(usize, usize, closed::Rollout)>,
    traces: Vec<table::RolloutTrace>,
    /// Its predicted chunks under its sample key, when it is one of the kept sample.
    kept: Option<((u64, String), ModelChunks)>,
    timing: closed::Timing,
}

/// One episode: every model's rollout (closed loop) and its offline predictions scored.
/// `None`: not a test episode.
fn evaluate_episode(
    ctx: &EpisodeCtx<'_>,
    e: &EpisodeInput,
    meta: &EpisodeMeta,
) -> Result<Option<EpisodeOut>, StageError> {
    let Some(axis) = test_axis(meta) else {
        return Ok(None);
    };
    let models = ctx.models;
    let margin = ctx.margin;
    let mut out = EpisodeOut {
        rows: Vec::new(),
        rollout_rows: Vec::new(),
        rollouts: Vec::new(),
        traces: Vec::new(),
        kept: None,
        timing: closed::Timing::default(),
    };
    let fp = e.path.join(hp_episode::FRAMES_FILE);
    let frames = hp_episode::read_frames(&fp)
        .map_err(|x| StageError::bad_input(&fp, None, x.to_string()))?;
    if frames.is_empty() {
        return Err(StageError::bad_input(&fp, None, "no frames"));
    }
    let actions: Vec<[f64; DIM]> = frames.iter().map(|f| f.action).collect();
    let grasp = ctx.truth.get(&e.id);
    // The image rows every checkpoint's replanning points need, read once.
    let mut need: Vec<u32> = Vec::new();
    for m in models {
        if matches!(m.kind, Kind::Checkpoint(..)) {
            let every = m.chunk.saturating_sub(margin).max(1);
            need.extend(
                (0..frames.len())
                    .step_by(every)
                    .filter_map(|t| frames[t].image),
            );
        }
    }
    need.sort_unstable();
    need.dedup();
    let jpegs = read_images(&e.path, &need)?;
    let bgr = meta.image_channel_order == ChannelOrder::Bgr;
    // Baselines normalize with the first checkpoint's statistics, where there is one.
    let first_norm = models.iter().find_map(|m| match &m.kind {
        Kind::Checkpoint(b) => Some(&b.0.norm),
        _ => None,
    });
    if ctx.closed_loop {
        let st = ctx.scenes.get(&e.id).ok_or_else(|| {
            StageError::bad_input(
                &e.path,
                None,
                format!(
                    "closed_loop: no scene for `{}` among the `truth` logs",
                    e.id
                ),
            )
        })?;
        let kit = ctx.kits.get(&meta.embodiment).ok_or_else(|| {
            StageError::internal(format!("no robot kit for `{}`", meta.embodiment))
        })?;
        for (k, m) in models.iter().enumerate() {
            let mut trace = ctx.traced.contains(&e.id).then(closed::Trace::default);
            let r = closed::rollout(
                m,
                kit,
                st,
                &frames,
                meta,
                ctx.lc,
                &mut out.timing,
                trace.as_mut(),
            )
            .map_err(|x| StageError::bad_input(&e.path, None, format!("closed loop: {x}")))?;
            out.rollout_rows
                .push(closed::row(m, &e.id, AXES[axis], st, &r));
            if let Some(t) = trace {
                out.traces.push(table::RolloutTrace {
                    model: m.name.clone(),
                    episode: e.id.clone(),
                    outcome: r.outcome.name(),
                    trace: t,
                });
            }
            out.rollouts.push((k, axis, r));
        }
    }
    let keep_chunks = ctx.kept_ids.contains(&e.id);
    let mut kept_chunks = Vec::new();
    for (k, m) in models.iter().enumerate() {
        let every = m.chunk.saturating_sub(margin).max(1);
        let mut chunks = Vec::new();
        for t in (0..frames.len()).step_by(every) {
            let chunk: Vec<[f64; DIM]> = match &m.kind {
                Kind::Oracle => (0..m.chunk)
                    .map(|k| actions[(t + k).min(actions.len() - 1)])
                    .collect(),
                Kind::Hold => vec![frames[0].state; m.chunk],
                Kind::Checkpoint(b) => {
                    let (loaded, enc) = &**b;
                    let Some(row) = frames[t].image else {
                        return Err(StageError::bad_input(
                            &fp,
                            Some(t as u64),
                            "a replanning frame without an image",
                        ));
                    };
                    let (left, right) = &jpegs[&row];
                    let maps = enc
                        .maps_jpeg(&loaded.config.model, left, right.as_deref(), bgr)
                        .map_err(|x| {
                            StageError::bad_input(
                                e.path.join(hp_episode::IMAGES_FILE),
                                Some(t as u64),
                                x.to_string(),
                            )
                        })?;
                    let p = loaded
                        .predict(&maps, &frames[t].state, &meta.embodiment)
                        .map_err(|x| {
                            StageError::bad_input(
                                &e.path,
                                Some(t as u64),
                                format!("model `{}`: {x}", m.name),
                            )
                        })?;
                    p.unified.iter().map(|u| to54(u)).collect()
                }
            };
            chunks.push((t, chunk));
        }
        let norm = match &m.kind {
            Kind::Checkpoint(b) => Some(&b.0.norm),
            _ => first_norm,
        };
        let group = match norm {
            Some(n) => Some(n.group(&meta.embodiment).map_err(|x| {
                StageError::bad_input(&e.path, None, format!("model `{}`: {x}", m.name))
            })?),
            None => None,
        };
        let f = |a: &[f64; DIM]| -> Vec<f32> {
            match (norm, group) {
                (Some(n), Some(g)) => n.normalize(&g.action, a),
                _ => Vec::new(),
            }
        };
        let normalize: Option<metrics::Normalize<'_>> = group
            .is_some()
            .then_some(&f as &dyn Fn(&[f64; DIM]) -> Vec<f32>);
        let scored = score(&actions, &chunks, normalize, grasp, ctx.success_mm);
        if keep_chunks {
            kept_chunks.extend(chunks.into_iter().map(|(t, c)| (m.name.clone(), t, c)));
        }
        out.rows.push(Row {
            model: k,
            episode: e.id.clone(),
            axis,
            task: meta.task.clone().or_else(|| meta.labels.task.clone()),
            background: meta.labels.background.clone(),
            object: meta.labels.object.clone(),
            placement: meta.labels.placement,
            m: scored,
        });
    }
    if keep_chunks {
        out.kept = Some(((chunk_key(&e.id), e.id.clone()), kept_chunks));
    }
    Ok(Some(out))
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v
        .filter(|x| x.is_finite())
        .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// One cell of a table: the rows' success counts with the Wilson interval and means.
fn cell(rows: &[&Row]) -> Value {
    let scored: Vec<bool> = rows.iter().filter_map(|r| r.m.success).collect();
    let k = scored.iter().filter(|s| **s).count() as u64;
    let n = scored.len() as u64;
    json!({
        "episodes": rows.len(),
        "scored": n,
        "successes": k,
        "rate": (n > 0).then(|| k as f64 / n as f64),
        "wilson95": wilson(k, n).map(|(lo, hi)| [lo, hi]),
        "goal_mm": mean(rows.iter().filter_map(|r| r.m.goal_mm)),
        "l1": mean(rows.iter().map(|r| r.m.l1)),
        "l1_norm": mean(rows.iter().filter_map(|r| r.m.l1_norm)),
        "wrist_pos_mm": mean(rows.iter().map(|r| r.m.wrist_pos_mm)),
        "wrist_rot_deg": mean(rows.iter().map(|r| r.m.wrist_rot_deg)),
        "tip_mm": mean(rows.iter().map(|r| r.m.tip_mm)),
        "hand_agreement": mean(rows.iter().filter_map(|r| r.m.hand_agreement)),
    })
}

fn summarize(
    rows: &[Row],
    models: &[Model],
    job: &Job,
    truth: &BTreeMap<String, Grasp>,
) -> Result<Value, StageError> {
    let mut by_axis = serde_json::Map::new();
    let mut by_task = serde_json::Map::new();
    let mut heat = serde_json::Map::new();
    for (k, m) in models.iter().enumerate() {
        let mine: Vec<&Row> = rows.iter().filter(|r| r.model == k).collect();
        let mut axes = serde_json::Map::new();
        for (a, name) in AXES.iter().enumerate() {
            let sel: Vec<&Row> = mine.iter().copied().filter(|r| r.axis == a).collect();
            if !sel.is_empty() {
                axes.insert(name.to_string(), cell(&sel));
            }
        }
        axes.insert("all".into(), cell(&mine));
        by_axis.insert(m.name.clone(), Value::Object(axes));
        let mut tasks: BTreeMap<String, serde_json::Map<String, Value>> = BTreeMap::new();
        let task_names: std::collections::BTreeSet<String> =
            mine.iter().filter_map(|r| r.task.clone()).collect();
        for t in &task_names {
            for (a, name) in AXES.iter().enumerate() {
                let sel: Vec<&Row> = mine
                    .iter()
                    .copied()
                    .filter(|r| r.axis == a && r.task.as_deref() == Some(t))
                    .collect();
                if !sel.is_empty() {
                    tasks
                        .entry(t.clone())
                        .or_default()
                        .insert(name.to_string(), cell(&sel));
                }
            }
        }
        by_task.insert(
            m.name.clone(),
            Value::Object(
                tasks
                    .into_iter()
                    .map(|(t, v)| (t, Value::Object(v)))
                    .collect(),
            ),
        );
        // The 3×3 placement grid (row-major cells, rows away from the body).
        let grid: Vec<Vec<Value>> = (0..3u8)
            .map(|r| {
                (0..3u8)
                    .map(|c| {
                        let sel: Vec<&Row> = mine
                            .iter()
                            .copied()
                            .filter(|x| x.placement == Some(3 * r + c))
                            .collect();
                        let v = cell(&sel);
                        json!({"successes": v["successes"], "scored": v["scored"], "rate": v["rate"]})
                    })
                    .collect()
            })
            .collect();
        heat.insert(m.name.clone(), json!(grid));
    }
    let n_eps = rows
        .iter()
        .map(|r| r.episode.as_str())
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    Ok(json!({
        "schema": SCHEMA,
        "models": models.iter().map(|m| json!({
            "name": m.name, "source": m.source, "chunk": m.chunk, "params": m.params, "label": m.label(),
            "kind": match &m.kind { Kind::Checkpoint(..) => "checkpoint", Kind::Oracle => "oracle", Kind::Hold => "hold" },
            "step": match &m.kind { Kind::Checkpoint(b) => json!(b.0.config.step), _ => Value::Null },
            "preset": match &m.kind { Kind::Checkpoint(b) => b.0.config.provenance["params"]["preset"].clone(), _ => Value::Null },
        })).collect::<Vec<_>>(),
        "axes": AXES,
        "episodes": n_eps,
        "episodes_with_truth": rows.iter().filter(|r| r.model == 0 && truth.contains_key(&r.episode)).count(),
        "thresholds": {"success_mm": job.param_f64("success_mm")?, "replan_margin": job.param_i64("replan_margin")?,
                       "min_closure_range_m": metrics::MIN_CLOSURE_RANGE_M},
        "by_axis": by_axis,
        "by_task": by_task,
        "placement_heatmap": heat,
    }))
}

fn pct(v: &Value) -> String {
    match (v["rate"].as_f64(), v["wilson95"].as_array()) {
        (Some(r), Some(w)) => format!(
            "{}/{} = {:.0} % [{:.0}, {:.0}]",
            v["successes"],
            v["scored"],
            100.0 * r,
            100.0 * w[0].as_f64().unwrap_or(0.0),
            100.0 * w[1].as_f64().unwrap_or(0.0)
        ),
        _ => "–".into(),
    }
}

fn num(v: &Value, k: &str, digits: usize) -> String {
    v[k].as_f64()
        .map_or("–".into(), |x| format!("{x:.digits$}"))
}

fn report_md(m: &Value, models: &[Model]) -> String {
    let mut s = String::from("# Evaluation on held-out test episodes\n\n");
    s += &format!(
        "{} test episodes; success proxy: the predicted grasp-hand wrist within {} mm of the \
         true grasp point at the grasp frame, the hand closed. Rates with 95 % Wilson intervals.\n\n",
        m["episodes"], m["thresholds"]["success_mm"]
    );
    let header = |s: &mut String, first: &str| {
        *s += &format!("| {first} | {} |\n", AXIS_TITLES.join(" | "));
        *s += &format!("|---|{}\n", "---|".repeat(AXES.len()));
    };
    let table = |s: &mut String, title: &str, f: &dyn Fn(&Value) -> String| {
        *s += &format!("## {title}\n\n");
        header(s, "model");
        for md in models {
            let row = &m["by_axis"][&md.name];
            let cells: Vec<String> = AXES.iter().map(|a| f(&row[*a])).collect();
            *s += &format!("| {} | {} |\n", md.label(), cells.join(" | "));
        }
        *s += "\n";
    };
    table(&mut s, "Success rate (Table 1)", &pct);
    if m["closed_loop"].is_object() {
        s += "## Closed-loop success\n\nClosed loop in the simulator (schemas/hp.rollout.v1.md): success rate per axis.\n\n";
        let cl = &m["closed_loop"]["by_axis"];
        header(&mut s, "model");
        for md in models {
            let cells: Vec<String> = AXES
                .iter()
                .map(|a| {
                    let c = &cl[&md.name][*a];
                    match (
                        c["successes"].as_u64(),
                        c["rollouts"].as_u64(),
                        c["wilson95"].as_array(),
                    ) {
                        (Some(k), Some(n), Some(w)) => format!(
                            "{k}/{n} = {:.0} % [{:.0}, {:.0}]",
                            100.0 * k as f64 / n as f64,
                            100.0 * w[0].as_f64().unwrap_or(0.0),
                            100.0 * w[1].as_f64().unwrap_or(0.0)
                        ),
                        _ => "–".into(),
                    }
                })
                .collect();
            s += &format!("| {} | {} |\n", md.label(), cells.join(" | "));
        }
        s += "\nClosed-loop success per task (successes/rollouts per axis, then all):\n\n";
        s += "| model | task | I.D. | O.O.D. background | O.O.D. object | O.O.D. placement | all |\n|---|---|---|---|---|---|---|\n";
        for md in models {
            if let Some(tasks) = m["closed_loop"]["by_task"][&md.name].as_object() {
                for (t, row) in tasks {
                    let cells: Vec<String> = AXES
                        .iter()
                        .chain(&["all"])
                        .map(|a| {
                            match (row[*a]["successes"].as_u64(), row[*a]["rollouts"].as_u64()) {
                                (Some(k), Some(n)) => format!("{k}/{n}"),
                                _ => "–".into(),
                            }
                        })
                        .collect();
                    s += &format!("| {} | {t} | {} |\n", md.name, cells.join(" | "));
                }
            }
        }
        s += "\nClosed-loop success per placement cell (rows away from the body, columns left to right):\n\n";
        for md in models {
            s += &format!("{}: ", md.name);
            let grid = &m["closed_loop"]["placement_heatmap"][&md.name];
            let rows: Vec<String> = (0..3)
                .map(|r| {
                    (0..3)
                        .map(|c| {
                            let x = &grid[r][c];
                            format!("{}/{}", x["successes"], x["rollouts"])
                        })
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .collect();
            s += &format!("{}\n\n", rows.join(" | "));
        }
    }
    if m["sweep"].is_object() {
        s += &sweep::sweep_md(&m["sweep"], &pct);
    }
    table(&mut s, "Goal error (mm)", &|v| num(v, "goal_mm", 1));
    table(&mut s, "Normalized L1 of the chunk", &|v| {
        num(v, "l1_norm", 3)
    });
    table(&mut s, "Wrist position error (mm)", &|v| {
        num(v, "wrist_pos_mm", 1)
    });
    table(&mut s, "Wrist orientation error (deg)", &|v| {
        num(v, "wrist_rot_deg", 1)
    });
    table(&mut s, "Fingertip error (mm)", &|v| num(v, "tip_mm", 1));
    table(&mut s, "Hand open/close agreement", &|v| {
        num(v, "hand_agreement", 3)
    });
    s += "## Success rate per task\n\n";
    for md in models {
        s += &format!("### {}\n\n", md.label());
        header(&mut s, "task");
        if let Some(tasks) = m["by_task"][&md.name].as_object() {
            for (t, row) in tasks {
                let cells: Vec<String> = AXES.iter().map(|a| pct(&row[*a])).collect();
                s += &format!("| {t} | {} |\n", cells.join(" | "));
            }
        }
        s += "\n";
    }
    s += "## Success per placement cell (rows away from the body, columns left to right)\n\n";
    for md in models {
        s += &format!(
            "### {}\n\n| | left | centre | right |\n|---|---|---|---|\n",
            md.name
        );
        if let Some(grid) = m["placement_heatmap"][&md.name].as_array() {
            for (r, row) in grid.iter().enumerate() {
                let cells: Vec<String> = row
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|c| match c["rate"].as_f64() {
                        Some(x) => {
                            format!("{:.0} % ({}/{})", 100.0 * x, c["successes"], c["scored"])
                        }
                        None => "–".into(),
                    })
                    .collect();
                s += &format!("| row {r} | {} |\n", cells.join(" | "));
            }
        }
        s += "\n";
    }
    s
}

fn parse_wxh(s: &str) -> Option<(usize, usize)> {
    let (w, h) = s.split_once('x')?;
    let (w, h) = (w.trim().parse().ok()?, h.trim().parse().ok()?);
    (w > 0 && h > 0 && w <= 4096 && h <= 4096).then_some((w, h))
}

/// The scenes of the raw test logs (`truth.json`), by episode id, for closed loops.
fn read_scenes(
    logs: &[(String, PathBuf, Value)],
) -> Result<BTreeMap<String, closed::SceneTruth>, StageError> {
    let mut out = BTreeMap::new();
    for (id, p, v) in logs {
        let st = closed::scene_truth(v).map_err(|x| StageError::bad_input(p, None, x))?;
        out.insert(id.clone(), st);
    }
    Ok(out)
}
