//! `evaluate rollout`: closed-loop rollouts of one model outside a pipeline run, scene by
//! scene. A rollout is a pure function of (checkpoint, scene, loop settings), so the row
//! printed here equals the one `metrics.json`'s `closed_loop.rollouts` holds for the same
//! model and episode (the scene id is the episode id); `--timings` also says where the
//! time went (the closed-loop benchmark, `scripts/bench-rollout.sh`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use candle_core::Device;
use clap::Parser;
use hp_episode::EpisodeMeta;
use serde_json::{Value, json};

use crate::closed::{self, LoopConfig, Timing};
use crate::{AXES, Kind, Model, load_checkpoint, parse_wxh};

#[derive(Parser, Debug)]
#[command(
    name = "evaluate rollout",
    about = "Closed-loop rollouts of one checkpoint (or baseline) in the synthetic world, one JSON line per scene"
)]
pub(crate) struct RolloutArgs {
    /// A `train` checkpoint folder (`<build>/out/<stage>/checkpoint`).
    #[arg(
        long,
        conflicts_with = "baseline",
        required_unless_present = "baseline"
    )]
    checkpoint: Option<PathBuf>,
    /// A baseline instead: `oracle` (the recorded actions) or `hold` (the first configuration).
    #[arg(long)]
    baseline: Option<String>,
    /// The model's name in the printed rows (the `train` stage's name in a pipeline run).
    #[arg(long)]
    name: Option<String>,
    /// The frozen DINOv2 safetensors the checkpoint was trained with (DINOv2 checkpoints).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// A canonical test episode folder; its folder name is the scene id. Repeatable.
    #[arg(long = "episode", required = true)]
    episodes: Vec<PathBuf>,
    /// The raw test logs' folder: `<truth>/<scene id>/truth.json`.
    #[arg(long)]
    truth: PathBuf,
    /// `authors` or `exact` (as the stage's `controller`).
    #[arg(long, default_value = "authors")]
    controller: String,
    #[arg(long, default_value_t = 10)]
    replan_margin: usize,
    /// WxH of the rendered head camera (as the stage's `rollout_camera`).
    #[arg(long, default_value = "640x480")]
    camera: String,
    /// ACT's temporal ensembling weight k (0 = off; as the stage's `temporal_ensemble`).
    #[arg(long, default_value_t = 0.0)]
    temporal_ensemble: f64,
    /// The baselines' chunk length (as the stage's `baseline_chunk`).
    #[arg(long, default_value_t = 20)]
    baseline_chunk: usize,
    /// Also print the time split (render, encode, predict, controller, simulator) and peak memory
    /// as a last JSON line (`{"timings": …}`).
    #[arg(long)]
    timings: bool,
}

pub(crate) fn main(args: &[String]) -> ExitCode {
    let a = match RolloutArgs::try_parse_from(
        std::iter::once("evaluate rollout".to_string()).chain(args.iter().cloned()),
    ) {
        Ok(a) => a,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(1)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    match run(&a) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("evaluate rollout: {e}");
            ExitCode::from(1)
        }
    }
}

fn run(a: &RolloutArgs) -> Result<(), String> {
    let started = std::time::Instant::now();
    let model = match (&a.checkpoint, a.baseline.as_deref()) {
        (Some(p), _) => {
            let name = a.name.clone().unwrap_or_else(|| "checkpoint".into());
            load_checkpoint(p, a.weights.as_deref(), &Device::Cpu, name)
                .map_err(|e| format!("{}: {e}", p.display()))?
        }
        (None, Some(b @ ("oracle" | "hold"))) => Model {
            name: a.name.clone().unwrap_or_else(|| b.to_string()),
            source: format!("baseline:{b}"),
            params: serde_json::Map::new(),
            kind: if b == "oracle" {
                Kind::Oracle
            } else {
                Kind::Hold
            },
            chunk: a.baseline_chunk.max(1),
        },
        (None, Some(other)) => return Err(format!("--baseline `{other}` is not oracle or hold")),
        (None, None) => return Err("name --checkpoint or --baseline".into()),
    };
    let camera = parse_wxh(&a.camera).ok_or("--camera: want WxH, e.g. 640x480")?;
    if !matches!(a.controller.as_str(), "authors" | "exact") {
        return Err(format!(
            "--controller `{}` is not authors or exact",
            a.controller
        ));
    }
    if !(a.temporal_ensemble >= 0.0 && a.temporal_ensemble.is_finite()) {
        return Err("--temporal-ensemble: want a finite k ≥ 0".into());
    }
    let lc = LoopConfig {
        margin: a.replan_margin,
        camera: Some(camera),
        control: a.controller.clone(),
        ensemble_k: (a.temporal_ensemble > 0.0).then_some(a.temporal_ensemble),
    };
    let load_s = started.elapsed().as_secs_f64();
    let mut timing = Timing::default();
    let mut kits: std::collections::BTreeMap<String, hp_world::kit::Kit> = Default::default();
    let loop_start = std::time::Instant::now();
    for dir in &a.episodes {
        let row = one(&model, dir, &a.truth, &lc, &mut kits, &mut timing)
            .map_err(|e| format!("{}: {e}", dir.display()))?;
        println!("{row}");
    }
    if a.timings {
        let wall = loop_start.elapsed().as_secs_f64();
        let mut t = timing.json();
        t["rollouts"] = json!(a.episodes.len());
        t["wall_s"] = json!(wall);
        t["load_s"] = json!(load_s);
        t["rollouts_per_min"] = json!(60.0 * a.episodes.len() as f64 / wall.max(1e-9));
        t["peak_rss_mib"] = json!(peak_rss_mib());
        t["threads"] = json!(std::env::var("RAYON_NUM_THREADS").ok());
        println!("{}", json!({ "timings": t }));
    }
    Ok(())
}

/// One scene's rollout, as `metrics.json`'s row.
fn one(
    model: &Model,
    dir: &Path,
    truth: &Path,
    lc: &LoopConfig,
    kits: &mut std::collections::BTreeMap<String, hp_world::kit::Kit>,
    timing: &mut Timing,
) -> Result<Value, String> {
    let id = dir
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or("no scene id in the folder name")?
        .to_string();
    let meta: EpisodeMeta = hp_episode::read_meta(dir).map_err(|e| e.to_string())?;
    let axis = meta
        .labels
        .split
        .as_deref()
        .and_then(|s| s.strip_prefix("test_"))
        .filter(|a| AXES.contains(a))
        .ok_or("not a test episode (labels `split = test_<axis>`)")?
        .to_string();
    let fp = dir.join(hp_episode::FRAMES_FILE);
    let frames = hp_episode::read_frames(&fp).map_err(|e| format!("{}: {e}", fp.display()))?;
    let tp = truth.join(&id).join("truth.json");
    let v: Value = std::fs::read_to_string(&tp)
        .map_err(|e| e.to_string())
        .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
        .map_err(|e| format!("{}: {e}", tp.display()))?;
    let st = closed::scene_truth(&v).map_err(|e| format!("{}: {e}", tp.display()))?;
    if !kits.contains_key(&meta.embodiment) {
        kits.insert(
            meta.embodiment.clone(),
            hp_world::kit::kit(&meta.embodiment).map_err(|e| e.to_string())?,
        );
    }
    let r = closed::rollout(
        model,
        &kits[&meta.embodiment],
        &st,
        &frames,
        &meta,
        lc,
        timing,
        None,
    )?;
    Ok(closed::row(model, &id, &axis, &st, &r))
}

fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: f64 = s
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some(kib / 1024.0)
}
