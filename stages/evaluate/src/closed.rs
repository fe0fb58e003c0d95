//! Closed-loop rollouts in the synthetic world (`closed_loop = true`,
//! `schemas/hp.rollout.v1.md`): per (model, test episode), the episode's scene (from the
//! raw log's `truth.json`) in `hp_world::sim`, the robot at the episode's first recorded
//! configuration, driven for the recorded duration plus `LIMIT_TAIL_S`:
//! - a checkpoint: at each replanning step (every `chunk − replan_margin`) the head camera
//!   is rendered at the simulator's state (`hp_world::render`, the robot drawn as in
//!   `synth`'s episodes), the policy predicts a chunk from it and the FK state, and the
//!   chunk's actions go through the exact controller (`hp_world::control`) one per step;
//! - `oracle`: the recorded actions through the same controller (the simulator's check);
//! - `hold`: the first configuration held.
//!
//! A rollout is a pure function of (checkpoint, scene): no randomness, z = 0.

use std::collections::BTreeMap;

use hp_core::kinematics::TipConvention;
use hp_core::layout::DIM;
use hp_episode::Frame;
use hp_policy::vision::Rgb;
use hp_world::control::controller;
use hp_world::kit::{Kit, draw_robot};
use hp_world::render::{self, Backdrop, Camera, Cloth, EYE_OFFSET_M, HEAD_CAMERA_PITCH_RAD};
use hp_world::sim::{Outcome, Scene, Sim, SimConfig};
use nalgebra::{Rotation3, Vector3};
use serde_json::Value;

use crate::{Kind, Model, to54};

/// Seconds a rollout may run past the recorded episode's length.
pub(crate) const LIMIT_TAIL_S: f64 = 3.0;

/// What a test episode's `truth.json` gives a rollout.
pub(crate) struct SceneTruth {
    pub scene: Scene,
    pub q0: Vec<f64>,
    pub duration_s: f64,
}

/// The scene of one raw test log, or why it has none.
pub(crate) fn scene_truth(v: &Value) -> Result<SceneTruth, String> {
    let sc = &v["scene"];
    let s = |k: &str| -> Result<String, String> {
        sc[k]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| format!("scene.{k} missing"))
    };
    let o: Vec<f64> = v["object_rest_m_pelvis"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default();
    if o.len() != 3 {
        return Err(
            "object_rest_m_pelvis is not 3 numbers (a world from before the simulator)".into(),
        );
    }
    let q0: Vec<f64> = v["joint_states"][0]["position"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .ok_or("joint_states[0].position missing")?;
    Ok(SceneTruth {
        scene: Scene {
            task: s("task")?,
            object: s("object")?,
            background: s("background")?,
            placement: sc["placement"].as_u64().ok_or("scene.placement missing")? as u8,
            object_rest_m: Vector3::new(o[0], o[1], o[2]),
        },
        q0,
        duration_s: v["duration_s"].as_f64().ok_or("duration_s missing")?,
    })
}

pub(crate) struct Rollout {
    pub outcome: Outcome,
    /// The scene's task.
    pub task: String,
    /// The scene's placement cell (0..=8, row-major, rows away from the body).
    pub placement: u8,
    pub steps: usize,
    pub unreachable_steps: usize,
    /// Policy queries (renders, encodes, predictions).
    pub queries: usize,
}

/// How the loop runs, the same for every rollout of a stage run.
#[derive(Clone, Debug)]
pub(crate) struct LoopConfig {
    /// Replan every `chunk − margin` steps (without temporal ensembling).
    pub margin: usize,
    /// The head camera's (width, height); `None`: each test episode's recorded image size.
    pub camera: Option<(usize, usize)>,
    /// `authors` or `exact` (`hp_world::control::controller`).
    pub control: String,
    /// Temporal ensembling (ACT's): query the policy every step and act on the average of
    /// every chunk's prediction for this step, weighted `exp(−k·i)`, i = 0 the oldest.
    pub ensemble_k: Option<f64>,
}

/// Where a rollout's time goes (seconds), for `evaluate rollout --timings` and the stage's
/// log; never written into outputs.
#[derive(Clone, Debug, Default)]
pub(crate) struct Timing {
    pub render_s: f64,
    /// Image encoding (DINOv2 / ResNet-18 feature maps).
    pub encode_s: f64,
    /// The transformer's prediction (and the FK state it reads).
    pub predict_s: f64,
    pub control_s: f64,
    pub sim_s: f64,
    pub queries: usize,
    pub steps: usize,
}

impl Timing {
    /// Another episode's time added in.
    pub fn add(&mut self, o: &Timing) {
        self.render_s += o.render_s;
        self.encode_s += o.encode_s;
        self.predict_s += o.predict_s;
        self.control_s += o.control_s;
        self.sim_s += o.sim_s;
        self.queries += o.queries;
        self.steps += o.steps;
    }

    pub fn json(&self) -> Value {
        serde_json::json!({"render_s": self.render_s, "encode_s": self.encode_s, "predict_s": self.predict_s,
            "controller_s": self.control_s, "simulator_s": self.sim_s,
            "policy_queries": self.queries, "steps": self.steps})
    }
}

/// A recorded rollout (for `visualize`): the simulator's state before every step and at
/// the end, and every `chunk − replan_margin` steps the head camera (JPEG) and, for a
/// checkpoint, the chunk it predicted there.
#[derive(Default)]
pub(crate) struct Trace {
    pub steps: Vec<TraceStep>,
}

pub(crate) struct TraceStep {
    /// The full configuration (the robot's URDF joints, in `Robot::model.q_names` order).
    pub q: Vec<f64>,
    /// The object's position (m, pelvis frame).
    pub object_m: [f64; 3],
    /// The hand holding the object (0 left, 1 right).
    pub held: Option<usize>,
    pub plan: Option<Vec<[f64; DIM]>>,
    pub jpeg: Option<Vec<u8>>,
}

/// JPEG quality of the recorded head-camera images.
const TRACE_JPEG_QUALITY: u8 = 75;

/// One rollout of `model` in `st`'s scene. `frames` are the recorded episode's (the
/// oracle's actions, the head orientation of the state). With `trace`, the rollout is
/// recorded into it (the same rollout: recording changes nothing it computes).
#[allow(clippy::too_many_arguments)]
pub(crate) fn rollout(
    model: &Model,
    kit: &Kit,
    st: &SceneTruth,
    frames: &[Frame],
    meta: &hp_episode::EpisodeMeta,
    lc: &LoopConfig,
    timing: &mut Timing,
    mut trace: Option<&mut Trace>,
) -> Result<Rollout, String> {
    let tips = TipConvention::HatQuirk;
    let cfg = SimConfig::default();
    let mut ctl =
        controller(&lc.control, kit, &st.q0, tips, cfg.dt_s).map_err(|e| e.to_string())?;
    let mut sim = Sim::new(kit, st.scene.clone(), cfg, &st.q0).map_err(|e| e.to_string())?;
    let limit = st.duration_s + LIMIT_TAIL_S;
    let head_rot6d: [f64; 6] = std::array::from_fn(|k| frames.first().map_or(0.0, |f| f.state[k]));
    let (cw, ch) = match lc.camera {
        Some(c) => c,
        None => meta
            .image_size
            .map(|[w, h]| (w as usize, h as usize))
            .filter(|&(w, h)| w > 0 && h > 0 && w <= 4096 && h <= 4096)
            .ok_or("rollout_camera = recorded: the test episode records no image size")?,
    };
    let cam = Camera::looking(
        cw,
        ch,
        400.0 * cw as f64 / 640.0,
        Vector3::from(hp_core::kinematics::H1_HEAD_POS_M),
        &Rotation3::identity(),
        HEAD_CAMERA_PITCH_RAD,
    );
    let cloth = Cloth::new(&st.scene.background);
    let look = hp_world::world::look(&st.scene.object);
    // The head camera as the test episode has it: a stereo pair (eyes ±EYE_OFFSET_M),
    // or the left eye alone.
    // The head does not move: each eye's table and wall are drawn once per rollout.
    let eyes: Vec<(&str, Backdrop)> = [("left", -EYE_OFFSET_M), ("right", EYE_OFFSET_M)]
        .into_iter()
        .filter(|(name, _)| meta.cameras.iter().any(|c| c == name))
        .map(|(name, off)| (name, Backdrop::new(&cam.offset(off), &kit.table, &cloth)))
        .collect();
    if eyes.is_empty() {
        return Err(format!(
            "the test episode's cameras {:?} have no `left`",
            meta.cameras
        ));
    }
    let mut imgs = vec![vec![0u8; cw * ch * 3]; eyes.len()];
    let nominal = model.chunk.saturating_sub(lc.margin).max(1);
    let every = match lc.ensemble_k {
        Some(_) => 1,
        None => nominal,
    };
    let draw = |imgs: &mut [Vec<u8>], sim: &Sim| -> Result<(), String> {
        for (img, (_, back)) in imgs.iter_mut().zip(&eyes) {
            render::scene_over(img, cw, 0, back, &look, &sim.object_m());
            draw_robot(img, cw, 0, back.camera(), kit, sim.q()).map_err(|e| e.to_string())?;
        }
        Ok(())
    };
    // The live chunks: (the step they were predicted at, the chunk).
    let mut chunks: Vec<(usize, Vec<[f64; DIM]>)> = Vec::new();
    let mut step = 0usize;
    let mut queries = 0usize;
    let mut target = st.q0.clone();
    let clock = std::time::Instant::now;
    while sim.t_s() + 1e-9 < limit && !sim.succeeded() {
        let mut rendered = false;
        let mut planned: Option<Vec<[f64; DIM]>> = None;
        let action: Option<[f64; DIM]> = match &model.kind {
            Kind::Hold => None,
            // The recorded actions, the last one held past the episode's end.
            Kind::Oracle => frames.get(step).or(frames.last()).map(|f| f.action),
            Kind::Checkpoint(b) => {
                let stale = chunks.last().is_none_or(|(s, c)| step >= s + c.len());
                if step.is_multiple_of(every) || stale {
                    let (loaded, enc) = &**b;
                    let t0 = clock();
                    draw(&mut imgs, &sim)?;
                    rendered = true;
                    let t1 = clock();
                    let views: Vec<Rgb> = eyes
                        .iter()
                        .zip(&imgs)
                        .map(|((name, _), img)| Rgb {
                            camera: name,
                            h: ch,
                            w: cw,
                            px: img,
                        })
                        .collect();
                    let maps = enc
                        .maps_rgb(&loaded.config.model, &views, false)
                        .map_err(|e| e.to_string())?;
                    let t2 = clock();
                    let state = kit
                        .robot
                        .unified_state(sim.q(), head_rot6d, tips)
                        .map_err(|e| e.to_string())?;
                    let p = loaded
                        .predict(&maps, &state, &meta.embodiment)
                        .map_err(|e| format!("model `{}`: {e}", model.name))?;
                    timing.render_s += (t1 - t0).as_secs_f64();
                    timing.encode_s += (t2 - t1).as_secs_f64();
                    timing.predict_s += t2.elapsed().as_secs_f64();
                    queries += 1;
                    if lc.ensemble_k.is_none() {
                        chunks.clear();
                    }
                    let c: Vec<[f64; DIM]> = p.unified.iter().map(|u| to54(u)).collect();
                    if trace.is_some() {
                        planned = Some(c.clone());
                    }
                    chunks.push((step, c));
                }
                match lc.ensemble_k {
                    None => chunks
                        .last()
                        .and_then(|(s, c)| c.get(step - s).or(c.last()).copied()),
                    Some(k) => {
                        chunks.retain(|(s, c)| step < s + c.len());
                        hp_policy::ensemble::temporal_ensemble(&chunks, step, k)
                    }
                }
            }
        };
        if let Some(tr) = trace.as_deref_mut() {
            let (plan, jpeg) = if step.is_multiple_of(nominal) {
                if !rendered {
                    draw(&mut imgs, &sim)?;
                }
                let j = hp_episode::jpeg::encode_rgb(&imgs[0], cw, ch, TRACE_JPEG_QUALITY)
                    .map_err(|e| e.to_string())?;
                (planned, Some(j))
            } else {
                (None, None)
            };
            tr.steps.push(trace_step(&sim, plan, jpeg));
        }
        if let Some(u) = action {
            let t0 = clock();
            target = ctl.target(&u).map_err(|e| e.to_string())?;
            timing.control_s += t0.elapsed().as_secs_f64();
        }
        let t0 = clock();
        sim.step(&target);
        timing.sim_s += t0.elapsed().as_secs_f64();
        step += 1;
    }
    if let Some(tr) = trace {
        tr.steps.push(trace_step(&sim, None, None));
    }
    timing.queries += queries;
    timing.steps += step;
    // A failed rollout whose controller missed most of its targets is `unreachable`.
    let (ctl_steps, unreachable_steps) = ctl.counts();
    let outcome = match sim.outcome() {
        Outcome::Success => Outcome::Success,
        _ if 2 * unreachable_steps > ctl_steps.max(1) => Outcome::Unreachable,
        o => o,
    };
    Ok(Rollout {
        outcome,
        task: st.scene.task.clone(),
        placement: st.scene.placement,
        steps: step,
        unreachable_steps,
        queries,
    })
}

fn trace_step(sim: &Sim, plan: Option<Vec<[f64; DIM]>>, jpeg: Option<Vec<u8>>) -> TraceStep {
    let o = sim.object_m();
    TraceStep {
        q: sim.q().to_vec(),
        object_m: [o.x, o.y, o.z],
        held: sim.held(),
        plan,
        jpeg,
    }
}

/// A rollout as `metrics.json`'s `closed_loop.rollouts` row (and `evaluate rollout`'s line).
pub(crate) fn row(model: &Model, episode: &str, axis: &str, st: &SceneTruth, r: &Rollout) -> Value {
    serde_json::json!({"model": model.name, "episode": episode, "axis": axis,
        "task": st.scene.task, "placement": st.scene.placement, "outcome": r.outcome.name(),
        "steps": r.steps, "unreachable_steps": r.unreachable_steps, "policy_queries": r.queries})
}

/// Success per model and axis (and `all`), with Wilson intervals and outcome counts.
pub(crate) fn tables(models: &[Model], rows: &[(usize, usize, Rollout)], axes: &[&str]) -> Value {
    let mut out = serde_json::Map::new();
    for (k, m) in models.iter().enumerate() {
        out.insert(
            m.name.clone(),
            axis_cells(rows.iter().filter(|r| r.0 == k), axes),
        );
    }
    Value::Object(out)
}

/// Success per model, task and axis (and `all`), the cells as `tables`'.
pub(crate) fn tables_by_task(
    models: &[Model],
    rows: &[(usize, usize, Rollout)],
    axes: &[&str],
) -> Value {
    let mut out = serde_json::Map::new();
    for (k, m) in models.iter().enumerate() {
        let tasks: std::collections::BTreeSet<&str> = rows
            .iter()
            .filter(|r| r.0 == k)
            .map(|r| r.2.task.as_str())
            .collect();
        let mut per = serde_json::Map::new();
        for t in tasks {
            per.insert(
                t.to_string(),
                axis_cells(rows.iter().filter(|r| r.0 == k && r.2.task == t), axes),
            );
        }
        out.insert(m.name.clone(), Value::Object(per));
    }
    Value::Object(out)
}

/// `{axis | "all": {rollouts, successes, rate, wilson95, outcomes}}` of some rollouts
/// (axes without any left out).
fn axis_cells<'a>(
    rows: impl Iterator<Item = &'a (usize, usize, Rollout)> + Clone,
    axes: &[&str],
) -> Value {
    let mut per = serde_json::Map::new();
    for (a, name) in axes
        .iter()
        .enumerate()
        .map(|(a, n)| (Some(a), *n))
        .chain([(None, "all")])
    {
        let sel: Vec<&Rollout> = rows
            .clone()
            .filter(|r| a.is_none_or(|a| r.1 == a))
            .map(|r| &r.2)
            .collect();
        if sel.is_empty() {
            continue;
        }
        let n = sel.len() as u64;
        let s = sel.iter().filter(|r| r.outcome == Outcome::Success).count() as u64;
        let mut outcomes: BTreeMap<&str, u64> = BTreeMap::new();
        for r in &sel {
            *outcomes.entry(r.outcome.name()).or_default() += 1;
        }
        per.insert(
            name.to_string(),
            serde_json::json!({"rollouts": n, "successes": s, "rate": s as f64 / n as f64,
                "wilson95": crate::metrics::wilson(s, n).map(|(lo, hi)| [lo, hi]), "outcomes": outcomes}),
        );
    }
    Value::Object(per)
}

/// Closed-loop success per placement cell: per model a 3×3 grid (row-major, rows away
/// from the body) of `{successes, rollouts, rate}`.
pub(crate) fn heatmap(models: &[Model], rows: &[(usize, usize, Rollout)]) -> Value {
    let mut out = serde_json::Map::new();
    for (k, m) in models.iter().enumerate() {
        let grid: Vec<Vec<Value>> = (0..3u8)
            .map(|r| {
                (0..3u8)
                    .map(|c| {
                        let sel: Vec<&Rollout> = rows
                            .iter()
                            .filter(|x| x.0 == k && x.2.placement == 3 * r + c)
                            .map(|x| &x.2)
                            .collect();
                        let n = sel.len() as u64;
                        let s = sel.iter().filter(|x| x.outcome == Outcome::Success).count() as u64;
                        serde_json::json!({"successes": s, "rollouts": n,
                            "rate": (n > 0).then(|| s as f64 / n as f64)})
                    })
                    .collect()
            })
            .collect();
        out.insert(m.name.clone(), serde_json::json!(grid));
    }
    Value::Object(out)
}
