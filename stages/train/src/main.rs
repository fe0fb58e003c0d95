//! `train`: HAT / ACT on training shards (`hp.shards/2`) → a checkpoint (`hp.policy/1`).
//!
//! Each step draws a batch by the authors' sampler (human/robot by `human_ratio`, equal per
//! task, equal per episode, start uniform; keyed by seed and step), builds it from the
//! shards' normalized columns (the state, the chunk of `chunk` actions padded past the
//! episode's end, the state zeroed with probability `cond_mask_prob` as the authors'
//! condition dropout) and the frame's image (an augmented variant when the shards carry
//! them), encodes the images with the frozen DINOv2 (cached; the `encode` stage's features
//! stand in for stored images when the optional `features` input is connected and fits) or,
//! with `backbone = resnet18`, hands the pixels to the model's trainable ResNet-18, and
//! takes one AdamW step on L1 + 10·KL + 2·EEF. Validation (every `val_every` steps and before the first) is the
//! masked L1 of the z = 0 prediction on a fixed set of windows of the validation
//! episodes (`split = val`, or a keyed `val_fraction` of each side when none is labelled).
//!
//! Resumable: every `ckpt_every` steps the model, the optimizer state and the log go to the
//! job's scratch folder; a rerun after a kill continues from there and reaches the same
//! weights as an uninterrupted run (every draw is keyed by the step).
//!
//! `train predict --checkpoint DIR --shards DIR --episode ID [--weights FILE]` prints the
//! denormalized chunks at the authors' replanning points (every `chunk − 10` frames).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use candle_core::{DType, Device, Tensor};
use hp_core::rng::Rng;
use hp_core::stage::stage_main;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_policy::checkpoint::{self, CheckpointConfig, Loaded, Normalization, Space};
use hp_policy::nn::Dropout;
use hp_policy::params::normal;
use hp_policy::sampler::{Draw, Episode, Sampler};
use hp_policy::{AdamW, AdamWConfig, Backbone, Inputs, Loss, Params, Policy, PolicyConfig, Target};
use serde_json::{Value, json};

mod data;
mod encoder;

use data::{EpisodeInfo, Store};
use encoder::Encoder;

fn description() -> StageDescription {
    StageDescription::new(
        "train",
        1,
        StageKind::Reduce,
        "train HAT / ACT (CVAE transformer) on normalized training shards",
    )
    .input(
        "shards",
        PortKind::Artifact,
        data::SHARDS_SCHEMA,
        "training shards with state_norm / action_norm",
    )
    .optional_input(
        "features",
        PortKind::Collection,
        hp_dinov2::features::SCHEMA,
        "the encode stage's DINOv2 features (its `grid` = the preset's, the same weights): \
         used for stored images; variants and uncovered episodes are encoded online",
    )
    .output(
        "checkpoint",
        PortKind::Artifact,
        checkpoint::SCHEMA,
        "model.safetensors, config.json, normalization.json, train_log.json",
    )
    .param(
        "preset",
        ParamType::String,
        Some(json!("small")),
        "hat (the paper's), act (same trunk; train it with human_ratio = 0), small (2-core CPU)",
    )
    .param(
        "space",
        ParamType::String,
        Some(json!("hat128")),
        "hat128 (the authors' 128-D vector; the padding counts in the L1) or unified54",
    )
    .param(
        "weights",
        ParamType::Path,
        Some(json!("")),
        "frozen DINOv2 safetensors (facebook/dinov2-small layout; config.json beside it); \
         required with backbone = dinov2",
    )
    .param(
        "backbone",
        ParamType::String,
        Some(json!("dinov2")),
        "dinov2 (HAT: frozen, outside the model) or resnet18 (ACT: trained, layer2–4)",
    )
    .param(
        "image_size",
        ParamType::String,
        Some(json!("96x128")),
        "HxW pixels of the resnet18 input (grid ⌈H/32⌉×⌈W/32⌉; ACT's cameras: 480x640)",
    )
    .param(
        "lr_backbone",
        ParamType::Float,
        Some(json!(1e-5)),
        "AdamW learning rate of the resnet18 backbone (ACT: 1e-5)",
    )
    .param(
        "backbone_weights",
        ParamType::Path,
        Some(json!("")),
        "pretrained ResNet-18 safetensors (torchvision names); empty = torchvision's random init",
    )
    .param("steps", ParamType::Int, Some(json!(200)), "optimizer steps")
    .param(
        "batch",
        ParamType::Int,
        Some(json!(64)),
        "samples per step (the authors: 64)",
    )
    .param(
        "lr",
        ParamType::Float,
        Some(json!(1e-4)),
        "AdamW learning rate (constant)",
    )
    .param(
        "weight_decay",
        ParamType::Float,
        Some(json!(1e-4)),
        "AdamW weight decay",
    )
    .param(
        "seed",
        ParamType::Int,
        Some(json!(0)),
        "every draw: init, sampler, dropout, noise, masks",
    )
    .param(
        "human_ratio",
        ParamType::Float,
        Some(json!(0.5)),
        "share of human samples (0: robot only, the ACT baseline; 1: human only)",
    )
    .param(
        "limit",
        ParamType::StringList,
        Some(json!([])),
        "training episodes kept per embodiment, `<embodiment>=<n>` or `<embodiment>=<p>%` \
         (`human` = every human embodiment; a seeded subset, nested as n grows; validation unchanged)",
    )
    .param(
        "cond_mask_prob",
        ParamType::Float,
        Some(json!(0.1)),
        "probability the state is zeroed (the authors' condition dropout)",
    )
    .param(
        "augment",
        ParamType::Bool,
        Some(json!(true)),
        "use the shards' augmented variants (one drawn per sample) where an image has them",
    )
    .param(
        "chunk",
        ParamType::Int,
        Some(json!(0)),
        "action chunk; 0 = the preset's",
    )
    .param(
        "dropout",
        ParamType::Float,
        Some(json!(-1.0)),
        "dropout; < 0 = the preset's (0.1)",
    )
    .param(
        "val_every",
        ParamType::Int,
        Some(json!(50)),
        "validate every N steps (and before the first)",
    )
    .param(
        "val_samples",
        ParamType::Int,
        Some(json!(32)),
        "fixed validation windows",
    )
    .param(
        "val_fraction",
        ParamType::Float,
        Some(json!(0.1)),
        "held out per side when no episode is labelled split = val",
    )
    .param(
        "ckpt_every",
        ParamType::Int,
        Some(json!(50)),
        "save a resumable checkpoint every N steps",
    )
    .param(
        "log_every",
        ParamType::Int,
        Some(json!(10)),
        "log the loss every N steps",
    )
    .param(
        "device",
        ParamType::String,
        Some(json!("cpu")),
        "cpu, or cuda / cuda:N with a build of `--features cuda` (bit-identical resumes are a CPU guarantee)",
    )
    .param(
        "feature_cache_mb",
        ParamType::Float,
        Some(json!(512.0)),
        "encoded images kept in memory",
    )
    .param(
        "episode_cache_mb",
        ParamType::Float,
        Some(json!(256.0)),
        "episode columns kept in memory",
    )
    .resumable()
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("predict") => return predict_cli(&args[1..]),
        Some("bench") => return bench_cli(&args[1..]),
        _ => {}
    }
    stage_main(description(), run)
}

struct Settings {
    model: PolicyConfig,
    space: Space,
    steps: u64,
    batch: u64,
    seed: u64,
    cond_mask_prob: f64,
    augment: bool,
    val_every: u64,
    ckpt_every: u64,
    log_every: u64,
    adam: AdamWConfig,
}

fn positive(job: &Job, name: &str) -> Result<u64, StageError> {
    let v = job.param_i64(name)?;
    u64::try_from(v)
        .ok()
        .filter(|&v| v > 0)
        .ok_or_else(|| StageError::internal(format!("parameter `{name}` must be > 0, got {v}")))
}

/// Split the episodes: `split = val` is validation; anything else but `train` or none is
/// held out of both; without any `val` label, a keyed `fraction` of each side (at least
/// one where a side has two or more episodes) is validation.
fn split(episodes: &[EpisodeInfo], fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let labelled = episodes.iter().any(|e| e.split.as_deref() == Some("val"));
    let usable = |e: &EpisodeInfo| matches!(e.split.as_deref(), None | Some("train") | Some("val"));
    if labelled {
        let (val, train) = (0..episodes.len())
            .filter(|&i| usable(&episodes[i]))
            .partition(|&i| episodes[i].split.as_deref() == Some("val"));
        return (train, val);
    }
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for human in [true, false] {
        let mut side: Vec<(u64, usize)> = (0..episodes.len())
            .filter(|&i| usable(&episodes[i]) && episodes[i].is_human() == human)
            .map(|i| {
                (
                    Rng::keyed(seed, episodes[i].id.as_bytes(), 0, 0).next_u64(),
                    i,
                )
            })
            .collect();
        side.sort();
        let n_val = if side.len() >= 2 {
            ((side.len() as f64 * fraction).round() as usize).clamp(1, side.len() - 1)
        } else {
            0
        };
        for (k, (_, i)) in side.into_iter().enumerate() {
            if k < n_val {
                val.push(i)
            } else {
                train.push(i)
            }
        }
    }
    train.sort();
    val.sort();
    (train, val)
}

/// A `limit` rule: the embodiment it keeps a subset of, and how many.
#[derive(Debug, PartialEq)]
enum Keep {
    Count(usize),
    Percent(f64),
}

fn parse_limit(rules: &[String]) -> Result<Vec<(String, Keep)>, String> {
    let mut out: Vec<(String, Keep)> = Vec::new();
    for r in rules {
        let bad = || format!("`limit` entry `{r}`: want `<embodiment>=<n>` or `<embodiment>=<p>%`");
        let (who, n) = r.split_once('=').ok_or_else(bad)?;
        let (who, n) = (who.trim(), n.trim());
        if who.is_empty() {
            return Err(bad());
        }
        let keep = match n.strip_suffix('%') {
            Some(p) => {
                let p: f64 = p.trim().parse().map_err(|_| bad())?;
                if !(0.0..=100.0).contains(&p) {
                    return Err(format!("`limit` entry `{r}`: a percentage in [0, 100]"));
                }
                Keep::Percent(p)
            }
            None => Keep::Count(n.parse().map_err(|_| bad())?),
        };
        if out.iter().any(|(w, _)| w == who) {
            return Err(format!("`limit`: `{who}` appears twice"));
        }
        out.push((who.to_string(), keep));
    }
    Ok(out)
}

/// Apply `limit` to the training episodes: per rule, the embodiment's episodes in a keyed
/// order (seeded like the split, so a smaller subset is inside a larger one), the first
/// `n` (or `p` % rounded) kept. Returns the kept indices, sorted, and per rule the
/// embodiment, how many it kept and of how many.
fn apply_limit(
    episodes: &[EpisodeInfo],
    train: Vec<usize>,
    rules: &[(String, Keep)],
    seed: u64,
) -> (Vec<usize>, Vec<(String, usize, usize)>) {
    let matches = |who: &str, e: &EpisodeInfo| {
        if who == "human" {
            e.is_human()
        } else {
            e.embodiment == who
        }
    };
    let mut drop = std::collections::BTreeSet::new();
    let mut lines = Vec::new();
    for (who, keep) in rules {
        let mut side: Vec<(u64, usize)> = train
            .iter()
            .copied()
            .filter(|&i| matches(who, &episodes[i]))
            .map(|i| {
                (
                    Rng::keyed(seed, episodes[i].id.as_bytes(), 1, 0).next_u64(),
                    i,
                )
            })
            .collect();
        side.sort();
        let n = match keep {
            Keep::Count(n) => (*n).min(side.len()),
            Keep::Percent(p) => ((side.len() as f64 * p / 100.0).round() as usize).min(side.len()),
        };
        lines.push((who.clone(), n, side.len()));
        drop.extend(side[n..].iter().map(|&(_, i)| i));
    }
    let kept = train.into_iter().filter(|i| !drop.contains(i)).collect();
    (kept, lines)
}

/// One batch as tensors.
struct Batch {
    features: Tensor,
    qpos: Tensor,
    actions: Tensor,
    is_pad: Tensor,
    eps: Tensor,
}

/// Build the samples `draws` (episode indices into the store's index) of step `step`.
#[allow(clippy::too_many_arguments)]
fn build(
    store: &mut Store,
    enc: &mut Encoder,
    s: &Settings,
    draws: &[Draw],
    step: u64,
    training: bool,
    device: &Device,
) -> Result<Batch, StageError> {
    let c = &s.model;
    let (q, dim) = (c.chunk, s.space.dim());
    let b = draws.len();
    let mut maps = Vec::with_capacity(b);
    let mut qpos = Vec::with_capacity(b * dim);
    let mut actions = Vec::with_capacity(b * q * dim);
    let mut is_pad = Vec::with_capacity(b * q);
    let mut eps = Vec::with_capacity(b * c.latent_dim);
    for (k, d) in draws.iter().enumerate() {
        let info = store.index.episodes[d.episode].clone();
        let ep = store.episode(d.episode)?;
        let t = d.start as usize;
        let mut rng = Rng::keyed(s.seed, b"sample", step, k as u64);
        let masked = training && rng.f64() < s.cond_mask_prob;
        let state = if masked { [0.0; 54] } else { ep.state_norm[t] };
        qpos.extend(s.space.embed(&state).map_err(StageError::from_error)?);
        for j in 0..q {
            match ep.action_norm.get(t + j) {
                Some(a) => {
                    actions.extend(s.space.embed(a).map_err(StageError::from_error)?);
                    is_pad.push(0u8);
                }
                None => {
                    actions.extend(std::iter::repeat_n(0.0f32, dim));
                    is_pad.push(1u8);
                }
            }
        }
        let row = ep.image[t].ok_or_else(|| {
            StageError::bad_input(
                &store.index.files[info.shard].0,
                Some(t as u64),
                format!("episode `{}` frame {t} has no image", info.id),
            )
        })?;
        let n_var = ep.variants[t];
        let variant = if training && s.augment && n_var > 0 {
            1 + (rng.next_u64() % n_var as u64) as i32
        } else {
            0
        };
        let at = row.checked_add(variant).filter(|&r| r >= 0).ok_or_else(|| {
            StageError::bad_input(
                &store.index.files[info.shard].0,
                Some(t as u64),
                format!("episode `{}` frame {t}: image row {row} + variant {variant} is out of range", info.id),
            )
        })?;
        maps.push(enc.maps(store, c, (&info.id, info.shard), at, info.bgr)?);
        for _ in 0..c.latent_dim {
            eps.push(normal(&mut rng) as f32);
        }
    }
    let maps: Vec<&Tensor> = maps.iter().map(|m| m.as_ref()).collect();
    let e = StageError::from_error;
    Ok(Batch {
        features: Tensor::stack(&maps, 0).map_err(e)?,
        qpos: Tensor::from_vec(qpos, (b, dim), device).map_err(e)?,
        actions: Tensor::from_vec(actions, (b, q, dim), device).map_err(e)?,
        is_pad: Tensor::from_vec(is_pad, (b, q), device).map_err(e)?,
        eps: Tensor::from_vec(eps, (b, c.latent_dim), device).map_err(e)?,
    })
}

fn scalar(t: &Tensor) -> Result<f64, StageError> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.to_scalar::<f64>())
        .map_err(StageError::from_error)
}

/// The validation batches: the fixed windows, `batch` at a time.
fn build_val(
    store: &mut Store,
    enc: &mut Encoder,
    s: &Settings,
    windows: &[Draw],
    device: &Device,
) -> Result<Vec<(Batch, usize)>, StageError> {
    windows
        .chunks(s.batch as usize)
        .map(|chunk| Ok((build(store, enc, s, chunk, 0, false, device)?, chunk.len())))
        .collect()
}

/// Validation: masked L1 of the z = 0 prediction on the fixed windows' batches.
fn validate(s: &Settings, policy: &Policy, batches: &[(Batch, usize)]) -> Result<f64, StageError> {
    let mut total = 0.0;
    let mut n = 0usize;
    for (bt, len) in batches {
        let out = policy
            .forward(
                &Inputs {
                    features: &bt.features,
                    qpos: &bt.qpos,
                    target: None,
                },
                &mut Dropout::off(),
            )
            .map_err(StageError::from_error)?;
        let l = Loss::compute(&s.model, &out, &bt.actions, &bt.is_pad)
            .map_err(StageError::from_error)?;
        total += scalar(&l.l1)? * *len as f64;
        n += len;
    }
    Ok(total / n.max(1) as f64)
}

/// What the training loop consumes, in its order: the validation batches (before the
/// first step, every `val_every` steps and after the last) and each step's batch.
enum Built {
    Val(Vec<(Batch, usize)>),
    Step(Batch),
}

/// Whether validation follows step `done` (counted from 1).
fn val_due(s: &Settings, done: u64) -> bool {
    done.is_multiple_of(s.val_every) || done == s.steps
}

/// The loop's batches from step `from` on, in the order it consumes them (`None`: the
/// validation set).
fn schedule(s: &Settings, from: u64, has_val: bool) -> Vec<Option<u64>> {
    let mut out = Vec::new();
    if from == 0 && has_val {
        out.push(None);
    }
    for step in from..s.steps {
        out.push(Some(step));
        let done = step + 1;
        if has_val && val_due(s, done) {
            out.push(None);
        }
    }
    out
}

/// Every batch of `schedule` built in turn and handed to `sink`; `false` from the sink
/// stops (it failed, or it stopped consuming).
#[allow(clippy::too_many_arguments)]
fn produce(
    store: &mut Store,
    enc: &mut Encoder,
    s: &Settings,
    plan: &[Option<u64>],
    sampler: &Sampler,
    train_eps: &[usize],
    val_windows: &[Draw],
    device: &Device,
    mut sink: impl FnMut(Result<Built, StageError>) -> bool,
) {
    for w in plan {
        let built = match *w {
            None => build_val(store, enc, s, val_windows, device).map(Built::Val),
            Some(step) => {
                let draws: Vec<Draw> = (0..s.batch)
                    .map(|b| {
                        let d = sampler.draw(step, b);
                        Draw {
                            episode: train_eps[d.episode],
                            start: d.start,
                        }
                    })
                    .collect();
                build(store, enc, s, &draws, step, true, device).map(Built::Step)
            }
        };
        let failed = built.is_err();
        if !sink(built) || failed {
            return;
        }
    }
}

/// What a checkpoint in the scratch folder records besides the tensors.
#[derive(serde::Serialize, serde::Deserialize)]
struct Progress {
    step: u64,
    log: Vec<Value>,
}

fn save_progress(dir: &Path, params: &Params, opt: &AdamW, p: &Progress) -> Result<(), StageError> {
    let next = dir.join("next");
    let _ = std::fs::remove_dir_all(&next);
    std::fs::create_dir_all(&next).map_err(|e| StageError::io(&next, e))?;
    params
        .save(&next.join("model.safetensors"))
        .map_err(StageError::from_error)?;
    opt.save(&next.join("optimizer.safetensors"))
        .map_err(StageError::from_error)?;
    let text = serde_json::to_string(p).map_err(StageError::from_error)?;
    std::fs::write(next.join("progress.json"), text).map_err(|e| StageError::io(&next, e))?;
    let name = format!("step-{:08}", p.step);
    let fin = dir.join(&name);
    let _ = std::fs::remove_dir_all(&fin);
    std::fs::rename(&next, &fin).map_err(|e| StageError::io(&fin, e))?;
    let tmp = dir.join("LATEST.tmp");
    std::fs::write(&tmp, &name).map_err(|e| StageError::io(&tmp, e))?;
    std::fs::rename(&tmp, dir.join("LATEST")).map_err(|e| StageError::io(&tmp, e))?;
    // Older checkpoints are no longer needed.
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            if n.starts_with("step-") && n != name {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    Ok(())
}

fn load_progress(
    dir: &Path,
    c: &PolicyConfig,
    adam: AdamWConfig,
    device: &Device,
) -> Result<Option<(Params, AdamW, Progress)>, StageError> {
    let Ok(name) = std::fs::read_to_string(dir.join("LATEST")) else {
        return Ok(None);
    };
    let d = dir.join(name.trim());
    let params =
        Params::load(c, &d.join("model.safetensors"), device).map_err(StageError::from_error)?;
    let opt = AdamW::load(adam, &d.join("optimizer.safetensors"), device)
        .map_err(StageError::from_error)?;
    let p = d.join("progress.json");
    let text = std::fs::read_to_string(&p).map_err(|e| StageError::io(&p, e))?;
    let progress: Progress = serde_json::from_str(&text).map_err(StageError::from_error)?;
    Ok(Some((params, opt, progress)))
}

/// `cpu`, `cuda` or `cuda:N`; CUDA needs a build with `--features cuda`.
fn device_of(name: &str) -> Result<Device, StageError> {
    let ordinal = match name {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => Some(0),
        other => other
            .strip_prefix("cuda:")
            .and_then(|n| n.parse::<usize>().ok()),
    };
    let ordinal = ordinal.ok_or_else(|| {
        StageError::internal(format!(
            "parameter `device`: `{name}` is not cpu, cuda or cuda:N"
        ))
    })?;
    Device::new_cuda(ordinal).map_err(|e| {
        StageError::internal(format!(
            "parameter `device`: {name}: {e} (CUDA needs `cargo build --features cuda` and a GPU)"
        ))
    })
}

/// The optimizer's side of the loop: one step per step batch, the validation loss per
/// validation set, the log and the resumable checkpoints.
struct Trainer<'a> {
    s: &'a Settings,
    policy: &'a Policy,
    opt: &'a mut AdamW,
    progress: &'a mut Progress,
    scratch: Option<&'a Path>,
    has_val: bool,
    /// A checkpoint is due once the validation after this step is logged (a resumed run
    /// starts after it).
    save_due: bool,
}

impl Trainer<'_> {
    fn consume(&mut self, b: Built) -> Result<(), StageError> {
        let s = self.s;
        let bt = match b {
            Built::Val(batches) => {
                let v = validate(s, self.policy, &batches)?;
                let step = self.progress.step;
                if step > 0 {
                    tracing::info!("step {step}: validation L1 {v:.5}");
                }
                self.progress.log.push(json!({"step": step, "val_l1": v}));
                if self.save_due {
                    self.save_due = false;
                    self.save()?;
                }
                return Ok(());
            }
            Built::Step(bt) => bt,
        };
        let step = self.progress.step;
        let inputs = Inputs {
            features: &bt.features,
            qpos: &bt.qpos,
            target: Some(Target {
                actions: &bt.actions,
                is_pad: &bt.is_pad,
                eps: &bt.eps,
            }),
        };
        let mut drop = Dropout::train(s.model.dropout, s.seed, step);
        let loss = hp_policy::train_step(self.policy, self.opt, &inputs, &mut drop)
            .map_err(StageError::from_error)?;
        self.progress.step += 1;
        let done = self.progress.step;
        if done.is_multiple_of(s.log_every) || done == s.steps {
            let entry = json!({"step": done, "loss": scalar(&loss.total)?, "l1": scalar(&loss.l1)?,
                "kl": scalar(&loss.kl)?, "eef": scalar(&loss.eef)?});
            tracing::info!("{entry}");
            self.progress.log.push(entry);
        }
        if self.scratch.is_some() && done.is_multiple_of(s.ckpt_every) && done < s.steps {
            let val_next = self.has_val && val_due(s, done);
            if val_next {
                self.save_due = true;
            } else {
                self.save()?;
            }
        }
        Ok(())
    }

    fn save(&self) -> Result<(), StageError> {
        match self.scratch {
            Some(dir) => save_progress(dir, &self.policy.params, self.opt, self.progress),
            None => Ok(()),
        }
    }
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let device = device_of(job.param_str("device")?)?;
    let shards = job.artifact_input("shards")?.to_path_buf();
    let weights = PathBuf::from(job.param_str("weights")?);
    let preset = job.param_str("preset")?;
    let mut model = PolicyConfig::preset(preset).map_err(StageError::from_error)?;
    let backbone = job.param_str("backbone")?;
    match backbone {
        "dinov2" => {}
        "resnet18" => {
            let size = job.param_str("image_size")?;
            let bad = || {
                StageError::internal(format!(
                    "parameter `image_size`: `{size}` is not HxW (e.g. 96x128)"
                ))
            };
            let (h, w) = size.split_once('x').ok_or_else(bad)?;
            let (h, w): (usize, usize) = (
                h.trim().parse().map_err(|_| bad())?,
                w.trim().parse().map_err(|_| bad())?,
            );
            if h == 0 || w == 0 || h > 4096 || w > 4096 {
                return Err(bad());
            }
            model = model.with_resnet18(h, w);
        }
        other => {
            return Err(StageError::internal(format!(
                "parameter `backbone`: `{other}` is not dinov2 or resnet18"
            )));
        }
    }
    let space_name = job.param_str("space")?;
    let space = Space::from_name(space_name).ok_or_else(|| {
        StageError::internal(format!(
            "parameter `space`: `{space_name}` is not hat128 or unified54"
        ))
    })?;
    model.state_dim = space.dim();
    model.action_dim = space.dim();
    let chunk = job.param_i64("chunk")?;
    if chunk > 0 {
        model.chunk = chunk as usize;
    }
    let dropout = job.param_f64("dropout")?;
    if dropout >= 0.0 {
        model.dropout = dropout;
    }
    let cache_mb = job.param_f64("feature_cache_mb")?;
    let mut enc = match model.backbone {
        Backbone::Dinov2 => {
            if weights.as_os_str().is_empty() {
                return Err(StageError::internal(
                    "parameter `weights`: the dinov2 backbone needs its safetensors file",
                ));
            }
            let enc = Encoder::load(&weights, model.feature_strategy, cache_mb, &device)?;
            if let Some(m) = &enc.vision.model {
                model.feature_dim = m.config.hidden_size;
            }
            enc
        }
        Backbone::Resnet18 => Encoder::pixels(cache_mb, &device),
    };
    if job.has_input("features") {
        if model.backbone != Backbone::Dinov2 {
            return Err(StageError::internal(
                "input `features`: DINOv2 features, but the backbone is resnet18",
            ));
        }
        let mut files = std::collections::BTreeMap::new();
        for ep in job.collection("features")? {
            let ep = ep?;
            files.insert(ep.id, ep.path.join("features.safetensors"));
        }
        let digest = hp_core::digest::hash_file_bytes(&weights)
            .map_err(|e| StageError::io(&weights, e))?
            .1
            .to_string();
        tracing::info!("encode features for {} episodes", files.len());
        enc.pre = Some(encoder::Precomputed::new(files, digest));
    }
    model.validate().map_err(StageError::from_error)?;
    let backbone_weights = PathBuf::from(job.param_str("backbone_weights")?);
    let s = Settings {
        model: model.clone(),
        space,
        steps: positive(job, "steps")?,
        batch: positive(job, "batch")?,
        seed: job.param_i64("seed")? as u64,
        cond_mask_prob: job.param_f64("cond_mask_prob")?,
        augment: job.param_bool("augment")?,
        val_every: positive(job, "val_every")?,
        ckpt_every: positive(job, "ckpt_every")?,
        log_every: positive(job, "log_every")?,
        adam: AdamWConfig {
            lr: job.param_f64("lr")?,
            weight_decay: job.param_f64("weight_decay")?,
            lr_backbone: job.param_f64("lr_backbone")?,
            ..AdamWConfig::default()
        },
    };
    let index = data::read_index(&shards)?;
    let norm =
        Normalization::read(&shards.join("normalization.json")).map_err(StageError::from_error)?;
    let (train_eps, val_eps) = split(&index.episodes, job.param_f64("val_fraction")?, s.seed);
    let rules = parse_limit(&job.param_str_list("limit")?).map_err(StageError::internal)?;
    let (train_eps, lines) = apply_limit(&index.episodes, train_eps, &rules, s.seed);
    for (who, n, of) in lines {
        tracing::info!("limit {who}: {n} of {of} training episodes");
        report.count(&format!("limit_{who}_kept"), n as u64);
        report.count(&format!("limit_{who}_of"), of as u64);
    }
    report.count("train_episodes", train_eps.len() as u64);
    let as_sampler = |ids: &[usize]| -> Vec<Episode> {
        ids.iter()
            .map(|&i| {
                let e = &index.episodes[i];
                Episode {
                    id: e.id.clone(),
                    human: e.is_human(),
                    task: e.task.clone(),
                    frames: e.frames,
                }
            })
            .collect()
    };
    let (sampler, warning) = Sampler::new(
        &as_sampler(&train_eps),
        job.param_f64("human_ratio")?,
        s.seed,
    )
    .map_err(|e| StageError::bad_input(&shards, None, e.to_string()))?;
    if let Some(w) = warning {
        tracing::warn!("{w}");
        report.warnings.push(w);
    }
    // Fixed validation windows (indices into the index's episodes).
    let val_windows: Vec<Draw> = if val_eps.is_empty() {
        Vec::new()
    } else {
        let (vs, _) = Sampler::new(&as_sampler(&val_eps), 0.5, s.seed ^ 0x5eed)
            .map_err(|e| StageError::bad_input(&shards, None, e.to_string()))?;
        (0..positive(job, "val_samples")?)
            .map(|b| {
                let d = vs.draw(0, b);
                Draw {
                    episode: val_eps[d.episode],
                    start: d.start,
                }
            })
            .collect()
    };
    let mut store = Store::new(
        index,
        (job.param_f64("episode_cache_mb")?.max(0.0) * 1e6) as usize,
    );

    let scratch = job.scratch.clone();
    let _lock = match &scratch {
        Some(dir) => {
            let f = std::fs::File::create(dir.join("LOCK")).map_err(|e| StageError::io(dir, e))?;
            // A killed pipeline's orphaned run may still hold it: wait for it.
            f.lock().map_err(|e| StageError::io(dir, e))?;
            Some(f)
        }
        None => None,
    };
    let resumed = match &scratch {
        Some(dir) => load_progress(dir, &model, s.adam, &device)?,
        None => None,
    };
    let (params, mut opt, mut progress) = match resumed {
        Some((p, o, g)) => {
            tracing::info!("resuming at step {}", g.step);
            report.count("resumed_at_step", g.step);
            (p, o, g)
        }
        None => (
            {
                let mut p =
                    Params::init(&model, s.seed, &device).map_err(StageError::from_error)?;
                if !backbone_weights.as_os_str().is_empty() {
                    let n = p.load_backbone(&model, &backbone_weights).map_err(|e| {
                        StageError::bad_input(&backbone_weights, None, e.to_string())
                    })?;
                    tracing::info!("backbone: {n} tensors from {}", backbone_weights.display());
                }
                p
            },
            AdamW::new(s.adam),
            Progress {
                step: 0,
                log: Vec::new(),
            },
        ),
    };
    let policy = Policy::new(model.clone(), params).map_err(StageError::from_error)?;
    // Batches are built (shard reads, JPEG decoding, the frozen encoder) on a thread of
    // their own, at most two waiting for the optimizer: a data loader with one worker, as
    // PyTorch's `DataLoader(num_workers=1)`. It does about a third of the work, beside the
    // stage's thread budget, and waits whenever it is ahead. Every draw is keyed by its
    // step, so the batches, and the checkpoint, are those of building each batch just
    // before its step (measured: the same bytes as that order's build of stop 39).
    let plan = schedule(&s, progress.step, !val_windows.is_empty());
    let mut trainer = Trainer {
        s: &s,
        policy: &policy,
        opt: &mut opt,
        progress: &mut progress,
        scratch: scratch.as_deref(),
        has_val: !val_windows.is_empty(),
        save_due: false,
    };
    let mut failure: Option<StageError> = None;
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Built, StageError>>(2);
        let (store, enc, plan) = (&mut store, &mut enc, &plan);
        let (sampler, train_eps, val_windows) = (&sampler, &train_eps, &val_windows);
        let (s, device) = (&s, &device);
        scope.spawn(move || {
            produce(
                store,
                enc,
                s,
                plan,
                sampler,
                train_eps,
                val_windows,
                device,
                |b| tx.send(b).is_ok(),
            )
        });
        for _ in 0..plan.len() {
            let next = rx
                .recv()
                .map_err(|_| StageError::internal("the batch thread stopped"))
                .and_then(|b| b);
            if let Err(e) = next.and_then(|b| trainer.consume(b)) {
                failure = Some(e);
                break;
            }
        }
        // Dropping the receiver stops the builder at its next batch.
        drop(rx);
    });
    if let Some(e) = failure {
        return Err(e);
    }
    let out = job.output_dir("checkpoint")?;
    let digest_of = |p: &Path| -> Result<Value, StageError> {
        if p.as_os_str().is_empty() {
            return Ok(Value::Null);
        }
        Ok(json!(
            hp_core::digest::hash_file_bytes(p)
                .map_err(|e| StageError::io(p, e))?
                .1
                .to_string()
        ))
    };
    let weights_digest = digest_of(&weights)?;
    let backbone_digest = digest_of(&backbone_weights)?;
    let shards_digest = job
        .inputs
        .get("shards")
        .and_then(|i| match i {
            hp_core::JobInput::Artifact { digest, .. } => Some(digest.clone()),
            _ => None,
        })
        .unwrap_or_default();
    // The parameters as given, but no path of this machine: the weights by content.
    let mut params_rec = job.params.clone();
    params_rec.remove("weights");
    params_rec.remove("backbone_weights");
    // How many episodes of each embodiment it trained on (`evaluate`'s `sweep` axis).
    let mut by_embodiment: std::collections::BTreeMap<&str, usize> =
        std::collections::BTreeMap::new();
    for &i in &train_eps {
        *by_embodiment
            .entry(store.index.episodes[i].embodiment.as_str())
            .or_default() += 1;
    }
    let cfg = CheckpointConfig {
        schema: checkpoint::SCHEMA.into(),
        model: model.clone(),
        space,
        step: progress.step,
        provenance: json!({
            "shards_digest": shards_digest, "stats_digest": store.index.stats_digest,
            "dinov2_digest": weights_digest, "backbone_weights_digest": backbone_digest,
            "params": params_rec,
            "train_episodes": train_eps.len(), "val_episodes": val_eps.len(),
            "train_episodes_by_embodiment": by_embodiment,
        }),
    };
    checkpoint::save(out, &policy.params, &cfg, &norm).map_err(StageError::from_error)?;
    let log_path = out.join("train_log.json");
    let ids = |v: &[usize]| -> Vec<&str> {
        v.iter()
            .map(|&i| store.index.episodes[i].id.as_str())
            .collect()
    };
    let text = serde_json::to_string_pretty(&json!({
        "schema": "hp.train-log/1",
        "episodes": {"train": ids(&train_eps), "val": ids(&val_eps)},
        "log": progress.log,
    }))
    .map_err(StageError::from_error)?;
    std::fs::write(&log_path, text + "\n").map_err(|e| StageError::io(&log_path, e))?;
    let (hits, misses) = enc.stats();
    report.count("steps", s.steps);
    report.count("parameters", policy.params.numel() as u64);
    report.count("feature_cache_hits", hits);
    report.count("feature_cache_misses", misses);
    if let Some(pre) = &enc.pre {
        report.count("features_from_encode", pre.used);
        report.warnings.extend(pre.warnings.iter().cloned());
    }
    Ok(())
}

/// `train predict --checkpoint DIR --shards DIR --episode ID [--weights FILE]`.
fn predict_cli(args: &[String]) -> ExitCode {
    hp_core::stage::init_logging();
    let get = |flag: &str| -> Option<String> {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let (Some(ckpt), Some(shards), Some(id)) =
        (get("--checkpoint"), get("--shards"), get("--episode"))
    else {
        eprintln!(
            "usage: train predict --checkpoint DIR --shards DIR --episode ID [--weights FILE] \
             (the DINOv2 weights; not for a resnet18 checkpoint)"
        );
        return ExitCode::from(2);
    };
    let weights = get("--weights").unwrap_or_default();
    match predict(
        Path::new(&ckpt),
        Path::new(&shards),
        &id,
        Path::new(&weights),
    ) {
        Ok(v) => {
            println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(match e {
                StageError::BadInput { .. } => 1,
                _ => 2,
            })
        }
    }
}

fn predict(ckpt: &Path, shards: &Path, id: &str, weights: &Path) -> Result<Value, StageError> {
    let device = Device::Cpu;
    let loaded = Loaded::load(ckpt, &device).map_err(StageError::from_error)?;
    let c = loaded.config.model.clone();
    let mut enc = match c.backbone {
        Backbone::Resnet18 => Encoder::pixels(64.0, &device),
        Backbone::Dinov2 if weights.as_os_str().is_empty() => {
            return Err(StageError::internal(
                "a dinov2 checkpoint needs --weights (the frozen encoder)",
            ));
        }
        Backbone::Dinov2 => Encoder::load(weights, c.feature_strategy, 64.0, &device)?,
    };
    let index = data::read_index(shards)?;
    let i = index
        .episodes
        .iter()
        .position(|e| e.id == id)
        .ok_or_else(|| {
            StageError::bad_input(shards, None, format!("no episode `{id}` in the shards"))
        })?;
    let info = index.episodes[i].clone();
    let mut store = Store::new(index, 64 << 20);
    let ep = store.episode(i)?;
    let every = c.chunk.saturating_sub(10).max(1);
    let mut points = Vec::new();
    for t in (0..info.frames as usize).step_by(every) {
        let row =
            ep.image[t].ok_or_else(|| StageError::bad_input(shards, Some(t as u64), "no image"))?;
        let maps = enc.maps(&mut store, &c, (&info.id, info.shard), row, info.bgr)?;
        // The shards store the normalized state: predict from it as it is.
        let p = loaded
            .predict_normalized(&maps, &ep.state_norm[t], &info.embodiment)
            .map_err(StageError::from_error)?;
        points.push(json!({"frame": t, "unified": p.unified}));
    }
    Ok(json!({"episode": id, "replan_every": every, "chunk": c.chunk, "points": points}))
}

/// `train bench --preset small|hat|act [--resnet18 HxW] --batch N --steps N`: forward + backward + AdamW
/// step time on a fixed random batch of the preset's shapes (dropout on), and the peak
/// RSS, as one JSON line: the same measurement as `scripts/policy_reference.py bench`.
fn bench_cli(args: &[String]) -> ExitCode {
    let get = |flag: &str, d: &str| -> String {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
            .unwrap_or_else(|| d.to_string())
    };
    let run = || -> Result<Value, hp_policy::PolicyError> {
        let mut c = PolicyConfig::preset(&get("--preset", "small"))?;
        if let Some((h, w)) = get("--resnet18", "").split_once('x') {
            // The trainable ResNet-18 on HxW pixels instead of DINOv2 features.
            c = c.with_resnet18(h.parse().unwrap_or(96), w.parse().unwrap_or(128));
        }
        let batch: usize = get("--batch", "64").parse().unwrap_or(64);
        let steps: usize = get("--steps", "5").parse().unwrap_or(5);
        let dev = Device::Cpu;
        let [h, w] = c.grid;
        let pat = |shape: &[usize], k: u64| hp_policy::params::pattern_tensor(shape, k, 1.0, &dev);
        let input = match c.backbone {
            Backbone::Dinov2 => [batch, c.cameras, c.feature_channels(), h, w],
            Backbone::Resnet18 => [batch, c.cameras, 3, c.image_size[0], c.image_size[1]],
        };
        let features = pat(&input, 1000)?;
        let qpos = pat(&[batch, c.state_dim], 1001)?;
        let actions = pat(&[batch, c.chunk, c.action_dim], 1002)?;
        let mut pad = vec![0u8; batch * c.chunk];
        for b in batch / 2..batch {
            for q in c.chunk - c.chunk / 4..c.chunk {
                pad[b * c.chunk + q] = 1;
            }
        }
        let is_pad = Tensor::from_vec(pad, (batch, c.chunk), &dev)?;
        let policy = Policy::new(c.clone(), Params::init(&c, 0, &dev)?)?;
        let mut opt = AdamW::new(AdamWConfig::default());
        let mut times = Vec::new();
        for step in 0..=steps {
            let eps = pat(&[batch, c.latent_dim], 1003 + step as u64)?;
            let t0 = std::time::Instant::now();
            let inputs = Inputs {
                features: &features,
                qpos: &qpos,
                target: Some(Target {
                    actions: &actions,
                    is_pad: &is_pad,
                    eps: &eps,
                }),
            };
            let mut drop = Dropout::train(c.dropout, 0, step as u64);
            hp_policy::train_step(&policy, &mut opt, &inputs, &mut drop)?;
            times.push(t0.elapsed().as_secs_f64());
        }
        let mut measured = times[1..].to_vec();
        measured.sort_by(f64::total_cmp);
        let peak_kib = std::fs::read_to_string("/proc/self/status")
            .ok()
            .and_then(|s| {
                s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                    l.split_whitespace()
                        .nth(1)
                        .and_then(|v| v.parse::<f64>().ok())
                })
            })
            .unwrap_or(0.0);
        Ok(json!({
            "bench": "train", "impl": "rust-candle", "device": "cpu", "preset": c.preset,
            "backbone": c.backbone, "image_size": c.image_size,
            "batch": batch, "steps": steps,
            "threads": std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into()),
            "step_s_median": measured[measured.len() / 2],
            "step_s": &times[1..], "warmup_s": times[0],
            "peak_rss_mib": peak_kib / 1024.0, "params": policy.params.numel(), "dropout": c.dropout,
        }))
    };
    match run() {
        Ok(v) => {
            println!("{v}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
