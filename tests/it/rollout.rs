//! The kinematic simulator of the synthetic world (`hp_world::sim`, for the closed-loop
//! rollouts of issue 19): replaying the recorded joints of held-out robot episodes, and
//! their recorded actions through the exact controller (`hp_world::control`), succeeds on
//! ≥ 95 % of them on all three robots (the simulator's grasp and success rules agree with the
//! data); the first configuration held forever succeeds on none; a rollout is a pure
//! function of its inputs. And the world's geometry: every task plan is reachable.

use std::path::Path;

use hp_core::kinematics::TipConvention;
use hp_world::control::controller;
use hp_world::sim::{Outcome, Scene, Sim, SimConfig, replay};
use nalgebra::Vector3;
use serde_json::Value as J;

use crate::support::{Case, synth};

/// Recorded joints as (t_s, full configuration).
type Joints = Vec<(f64, Vec<f64>)>;

/// (name, scene, the recorded joints, the robot) of every test episode in `world`.
fn episodes(world: &Path) -> Vec<(String, Scene, Joints, String)> {
    let mut out = Vec::new();
    let mut dirs: Vec<_> = std::fs::read_dir(world.join("robot_test"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    dirs.sort();
    for d in dirs {
        let truth: J =
            serde_json::from_str(&std::fs::read_to_string(d.join("truth.json")).unwrap()).unwrap();
        let labels: J =
            serde_json::from_str(&std::fs::read_to_string(d.join("labels.json")).unwrap()).unwrap();
        let sc = &truth["scene"];
        let o: Vec<f64> = truth["object_rest_m_pelvis"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let scene = Scene {
            task: sc["task"].as_str().unwrap().into(),
            object: sc["object"].as_str().unwrap().into(),
            background: sc["background"].as_str().unwrap().into(),
            placement: sc["placement"].as_u64().unwrap() as u8,
            object_rest_m: Vector3::new(o[0], o[1], o[2]),
        };
        let js = truth["joint_states"].as_array().unwrap();
        let t0 = js[0]["t_ns"].as_i64().unwrap();
        let samples = js
            .iter()
            .map(|s| {
                (
                    (s["t_ns"].as_i64().unwrap() - t0) as f64 * 1e-9,
                    s["position"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap())
                        .collect(),
                )
            })
            .collect();
        let name = d.file_name().unwrap().to_string_lossy().to_string();
        out.push((
            name,
            scene,
            samples,
            labels["embodiment"].as_str().unwrap().to_string(),
        ));
    }
    out
}

/// The three test worlds (H1_2, the 5-DoF H1, HAT's H1) and the ingest stage of each.
const WORLDS: [(&str, &str); 3] = [("h1_2", "a"), ("h1", "b"), ("hat", "c")];

/// A test world of robot `kind` (small camera, no training episodes) in `case.dir/<world>`.
fn synth_robot(case: &Case, world: &str, kind: &str, test: u32, seed: u32) {
    let cfg = case.dir.join(format!("{world}.toml"));
    std::fs::write(
        &cfg,
        format!("robot_kind = \"{kind}\"\nrobot_camera = [64, 48]\n"),
    )
    .unwrap();
    synth(
        &case.dir.join(world),
        &[
            "--config",
            &cfg.display().to_string(),
            "--human",
            "0",
            "--robot",
            "0",
            "--test",
            &test.to_string(),
            "--seed",
            &seed.to_string(),
        ],
    );
}

#[test]
fn replaying_recorded_joints_succeeds_and_holding_still_does_not() {
    let case = Case::new("rollout-sim");
    synth_robot(&case, "h1_2", "h1_2_inspire", 4, 11);
    synth_robot(&case, "h1", "h1_inspire", 3, 12);
    // HAT's own H1 (7-DoF arms, OpenTeleVision's URDF).
    synth_robot(&case, "hat", "h1_inspire_hat", 2, 13);
    let mut results = Vec::new();
    for world in WORLDS.map(|w| w.0) {
        for (name, scene, samples, robot) in episodes(&case.dir.join(world)) {
            let kit = hp_world::kit::kit(&robot).unwrap();
            let duration = samples.last().unwrap().0;
            let limit = duration + 1.5;
            let (got, steps) =
                replay(&kit, scene.clone(), SimConfig::default(), &samples, limit).unwrap();
            // Pure: the same inputs, the same outcome and step count.
            let again = replay(&kit, scene.clone(), SimConfig::default(), &samples, limit).unwrap();
            assert_eq!((got, steps), again, "{name}");
            // The first configuration held forever.
            let still = vec![samples[0].clone()];
            let (held, _) =
                replay(&kit, scene.clone(), SimConfig::default(), &still, limit).unwrap();
            eprintln!(
                "{world}/{name} ({}): replay {} in {steps} steps; hold {}",
                scene.task,
                got.name(),
                held.name()
            );
            results.push((format!("{world}/{name}"), scene.task.clone(), got, held));
        }
    }
    assert_eq!(results.len(), 4 * 4 + 3 * 4 + 2 * 4);
    // Every episode counts, the 5-DoF H1's pours too (they turn the hand about its wrist
    // roll, `Kit::pour_axis`).
    let ok = results.iter().filter(|r| r.2 == Outcome::Success).count();
    let failed: Vec<_> = results.iter().filter(|r| r.2 != Outcome::Success).collect();
    eprintln!("replay: {ok} of {} succeed", results.len());
    assert!(
        ok as f64 >= 0.95 * results.len() as f64,
        "replay succeeded on {ok} of {}: {failed:?}",
        results.len()
    );
    assert!(
        ["h1/", "hat/"].iter().all(|w| results
            .iter()
            .any(|r| r.0.starts_with(w) && r.1 == "pour" && r.2 == Outcome::Success)),
        "no pour of the 5-DoF H1 or of HAT's H1 was replayed: {results:?}"
    );
    let tasks: std::collections::BTreeSet<&str> = results.iter().map(|r| r.1.as_str()).collect();
    assert!(tasks.len() >= 3, "{tasks:?}");
    assert!(
        results.iter().all(|r| r.3 == Outcome::NoGrasp),
        "holding the first configuration: {:?}",
        results
            .iter()
            .filter(|r| r.3 != Outcome::NoGrasp)
            .collect::<Vec<_>>()
    );
    // The recorded *actions* (what a policy outputs), ingested as training would see them,
    // through the exact controller (arm IK + closure fit) into the simulator.
    case.manifest(
        r#"schema = "hp.manifest/1"
[inputs.a]
glob = "h1_2/robot_test/*"
schema = "raw.robot-log/1"
with = { labels = "{stem}/labels.json" }
[inputs.b]
glob = "h1/robot_test/*"
schema = "raw.robot-log/1"
with = { labels = "{stem}/labels.json" }
[inputs.c]
glob = "hat/robot_test/*"
schema = "raw.robot-log/1"
with = { labels = "{stem}/labels.json" }
[stages.a]
uses = "ingest-robot"
inputs = { logs = "inputs.a" }
params = { robot = "h1_2_inspire" }
[stages.b]
uses = "ingest-robot"
inputs = { logs = "inputs.b" }
params = { robot = "h1_inspire" }
[stages.c]
uses = "ingest-robot"
inputs = { logs = "inputs.c" }
params = { robot = "h1_inspire_hat" }
"#,
    );
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    // Both controllers: the exact one (arm IK to convergence) and the authors' (filters,
    // pink steps at 60 Hz, low-passes), which lags behind the actions.
    for name in ["exact", "authors"] {
        let by_action = replay_actions(&case, name);
        let counted: Vec<_> = by_action.iter().collect();
        let ok = counted.iter().filter(|r| r.2 == Outcome::Success).count();
        eprintln!(
            "actions, {name} controller: {ok} of {} succeed",
            counted.len()
        );
        assert!(
            ok as f64 >= 0.95 * counted.len() as f64,
            "replaying the recorded actions through the {name} controller succeeded on {ok} of {}: {:?}",
            counted.len(),
            counted
                .iter()
                .filter(|r| r.2 != Outcome::Success)
                .collect::<Vec<_>>()
        );
    }
}

/// Each ingested robot test episode's recorded actions through controller `name` into
/// the simulator: (world/episode, task, outcome), checked reproducible.
fn replay_actions(case: &Case, name: &str) -> Vec<(String, String, Outcome)> {
    let mut by_action = Vec::new();
    for (world, stage) in WORLDS {
        for (ep, scene, samples, robot) in episodes(&case.dir.join(world)) {
            let kit = hp_world::kit::kit(&robot).unwrap();
            let dir = case
                .dir
                .join("build/out")
                .join(stage)
                .join("episodes")
                .join(&ep);
            let frames = hp_episode::read_frames(&dir.join("frames.parquet")).unwrap();
            let run = || {
                let cfg = SimConfig::default();
                let mut ctl =
                    controller(name, &kit, &samples[0].1, TipConvention::HatQuirk, cfg.dt_s)
                        .unwrap();
                let mut sim = Sim::new(&kit, scene.clone(), cfg, &samples[0].1).unwrap();
                let mut last = samples[0].1.clone();
                for f in &frames {
                    last = ctl.target(&f.action).unwrap();
                    sim.step(&last);
                    if sim.succeeded() {
                        break;
                    }
                }
                // The time limit: the recorded duration + 1.5 s, the last action held.
                let tail = frames.last().map(|f| f.action);
                while !sim.succeeded() && sim.t_s() < frames.len() as f64 / 30.0 + 1.5 {
                    if let Some(u) = &tail {
                        last = ctl.target(u).unwrap();
                    }
                    sim.step(&last);
                }
                let (steps, unreachable) = ctl.counts();
                (sim.outcome(), unreachable, steps)
            };
            let (got, unreachable, steps) = run();
            assert_eq!(run(), (got, unreachable, steps), "{ep}: not reproducible");
            eprintln!(
                "{world}/{ep} ({}), {name}: actions {} ({unreachable} of {steps} steps unreachable)",
                scene.task,
                got.name()
            );
            by_action.push((format!("{world}/{ep}"), scene.task.clone(), got));
        }
    }
    by_action
}

/// The world's geometry: along every task plan at every placement cell, with the
/// tallest and the shortest object, warm-started as `synth` solves its robot episodes,
/// the arm IK reaches the planned hand positions (the table was placed by this scan:
/// before it, the far cells were 10–25 cm out of reach and the recorded joints of robot
/// episodes never reached the object).
#[test]
fn every_task_plan_is_inside_the_arms_workspace() {
    use hp_world::world::{OBJECTS, Rng, TASKS, look};
    for (robot, bound_mm) in [
        ("h1_2_inspire", 25.0),
        ("h1_inspire", 10.0),
        ("h1_inspire_hat", 25.0),
    ] {
        let k = hp_world::kit::kit(robot).unwrap();
        let opts = hp_world::kit::ik_options(&k);
        let heights: Vec<f64> = OBJECTS.iter().map(|o| look(o).height_m).collect();
        let mut all = Vec::new();
        for task in TASKS {
            for cell in 0..9u8 {
                for h in heights.iter().copied() {
                    let mut rng = Rng::derive(1, 2, u64::from(cell));
                    let traj = k.plan(task, k.table.cell_center(cell), h, 1.0, &mut rng);
                    let mut q = k.rest_q.clone();
                    let mut worst = 0.0f64;
                    let n = (traj.duration_s * 10.0).ceil() as usize;
                    for i in 0..=n {
                        let hands = traj.hands(i as f64 / 10.0);
                        for s in 0..2 {
                            let t =
                                hp_core::kinematics::LinkPose::new(hands[s].rot, hands[s].pos_m);
                            let sol = k.arms[s].solve(&t, Some(&q[s]), &opts).unwrap();
                            worst = worst.max(sol.position_residual_m);
                            q[s] = sol.q;
                        }
                    }
                    all.push((1000.0 * worst, task, cell));
                    if 1000.0 * worst > bound_mm {
                        eprintln!(
                            "  {robot} {task} cell {cell} h {h}: {:.1} mm",
                            1000.0 * worst
                        );
                    }
                }
            }
        }
        all.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (med, max) = (all[all.len() / 2].0, all[all.len() - 1]);
        eprintln!(
            "{robot}: worst IK residual per plan: median {med:.1} mm, max {:.1} mm ({} cell {})",
            max.0, max.1, max.2
        );
        assert!(max.0 <= bound_mm, "{robot}: {max:?}");
    }
}
