//! `kin`: the domain core's kinematics from the command line, for users and for checks.
//!
//! ```text
//! echo '{"robot":"h1_2_inspire","q":{"left_elbow_joint":0.5}}' | kin fk
//! echo '{"robot":"h1_2_inspire","side":"left","target":{"p":[0.3,0.2,0.1],"R":[[1,0,0],[0,1,0],[0,0,1]]}}' | kin ik
//! kin robot h1_inspire_hat        # joint orders, limits, the 26-D layout
//! kin bench-ik                    # warm-started IK solves per second, one core
//! ```
//!
//! Exit codes: 0 ok, 1 bad input (the message names the field, joint or frame), 2 internal.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use clap::{Parser, Subcommand};
use nalgebra::{Matrix3, Vector3};
use serde_json::{Value, json};

use hp_core::geometry::{Pose, rotation_from_matrix};
use hp_core::ik::{ArmChain, IkOptions, IkSolution};
use hp_core::kinematics::{FINGERS, LinkPose, Robot, RobotKind, Side, TipConvention};

#[derive(Parser)]
#[command(
    name = "kin",
    version,
    about = "Forward and inverse kinematics of the humanoids (JSON on stdin)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Forward kinematics: {"robot", "q": {joint: rad} | "qpos26": [26], "frames"?: [..],
    /// "tips"?: "hat"|"clean", "head_rot6d"?: [6]} -> frame poses and the unified state.
    Fk,
    /// Inverse kinematics of one arm: {"robot", "side", "target": {"p", "R"} | "targets":
    /// [...], "q0"?: {joint: rad}, "max_iterations"?} -> joint values and residuals.
    Ik,
    /// Describe a robot: joint orders (pinocchio and URDF file), limits, 26-D layout.
    Robot { name: String },
    /// Benchmark: warm-started IK solves per second on one core, per robot.
    BenchIk {
        #[arg(long, default_value_t = 20000)]
        n: usize,
    },
}

/// Bad input (exit 1) as opposed to an internal error (exit 2).
#[derive(Debug)]
struct BadInput(String);

impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

fn bad(msg: impl Into<String>) -> anyhow::Error {
    anyhow!(BadInput(msg.into()))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(v) => {
            let mut out = std::io::stdout().lock();
            match serde_json::to_string_pretty(&v).map(|s| writeln!(out, "{s}")) {
                Ok(Ok(())) => ExitCode::SUCCESS,
                _ => ExitCode::from(2),
            }
        }
        Err(e) => {
            eprintln!("kin: {e:#}");
            if e.downcast_ref::<BadInput>().is_some() {
                ExitCode::from(1)
            } else {
                ExitCode::from(2)
            }
        }
    }
}

fn read_stdin() -> Result<Value> {
    let mut s = String::new();
    std::io::stdin()
        .read_to_string(&mut s)
        .context("reading stdin")?;
    serde_json::from_str(&s).map_err(|e| bad(format!("stdin is not JSON: {e}")))
}

fn robot_of(v: &Value) -> Result<Robot> {
    let name = v["robot"]
        .as_str()
        .ok_or_else(|| bad("`robot` (string) is required"))?;
    let kind = RobotKind::from_name(name).map_err(|e| bad(e.to_string()))?;
    Robot::new(kind).context("building the robot model")
}

fn joint_map(v: &Value, what: &str) -> Result<BTreeMap<String, f64>> {
    let obj = v
        .as_object()
        .ok_or_else(|| bad(format!("`{what}` must be an object joint -> radians")))?;
    obj.iter()
        .map(|(k, x)| {
            x.as_f64()
                .map(|f| (k.clone(), f))
                .ok_or_else(|| bad(format!("`{what}.{k}` is not a number")))
        })
        .collect()
}

fn numbers(v: &Value, what: &str, n: usize) -> Result<Vec<f64>> {
    let a = v
        .as_array()
        .ok_or_else(|| bad(format!("`{what}` must be an array of {n} numbers")))?;
    if a.len() != n {
        bail!(bad(format!(
            "`{what}` has {} values, expected {n}",
            a.len()
        )));
    }
    a.iter()
        .enumerate()
        .map(|(i, x)| {
            x.as_f64()
                .ok_or_else(|| bad(format!("`{what}[{i}]` is not a number")))
        })
        .collect()
}

fn pose_json(p: &LinkPose) -> Value {
    let m = p.rotation.matrix();
    json!({
        "p": p.translation_m.as_slice(),
        "R": (0..3).map(|i| (0..3).map(|j| m[(i, j)]).collect::<Vec<_>>()).collect::<Vec<_>>(),
    })
}

fn parse_pose(v: &Value, what: &str) -> Result<LinkPose> {
    let p = numbers(&v["p"], &format!("{what}.p"), 3)?;
    let r = v["R"]
        .as_array()
        .ok_or_else(|| bad(format!("`{what}.R` must be 3 rows of 3 numbers")))?;
    if r.len() != 3 {
        bail!(bad(format!("`{what}.R` has {} rows, expected 3", r.len())));
    }
    let mut m = Matrix3::zeros();
    for (i, row) in r.iter().enumerate() {
        let row = numbers(row, &format!("{what}.R[{i}]"), 3)?;
        for j in 0..3 {
            m[(i, j)] = row[j];
        }
    }
    let rot = rotation_from_matrix(&m).map_err(|e| bad(format!("`{what}.R`: {e}")))?;
    if p.iter().any(|x| !x.is_finite()) {
        bail!(bad(format!("`{what}.p` is not finite")));
    }
    Ok(Pose::new(rot, Vector3::new(p[0], p[1], p[2])))
}

fn run(cli: Cli) -> Result<Value> {
    match cli.cmd {
        Cmd::Fk => fk(&read_stdin()?),
        Cmd::Ik => ik(&read_stdin()?),
        Cmd::Robot { name } => describe(&name),
        Cmd::BenchIk { n } => bench(n),
    }
}

fn fk(v: &Value) -> Result<Value> {
    let robot = robot_of(v)?;
    let q = match (&v["q"], &v["qpos26"]) {
        (Value::Null, Value::Null) => vec![0.0; robot.model.nq()],
        (q, Value::Null) => robot
            .model
            .q_from_names(&joint_map(q, "q")?)
            .map_err(|e| bad(e.to_string()))?,
        (Value::Null, p) => robot
            .q_from_qpos26(&numbers(p, "qpos26", 26)?)
            .map_err(|e| bad(e.to_string()))?,
        _ => bail!(bad("give `q` or `qpos26`, not both")),
    };
    let poses = robot.model.link_poses(&q).map_err(|e| bad(e.to_string()))?;
    let frames: Vec<String> = match &v["frames"] {
        Value::Null => Side::BOTH
            .iter()
            .flat_map(|&s| {
                std::iter::once(robot.hand_base(s)).chain(
                    (0..FINGERS.len()).map(move |i| format!("{}_{}_tip", s.prefix(), FINGERS[i])),
                )
            })
            .collect(),
        f => f
            .as_array()
            .ok_or_else(|| bad("`frames` must be an array of names"))?
            .iter()
            .map(|x| {
                x.as_str()
                    .map(str::to_string)
                    .ok_or_else(|| bad("`frames` must hold strings"))
            })
            .collect::<Result<_>>()?,
    };
    let mut out = serde_json::Map::new();
    for f in &frames {
        let p = robot
            .model
            .frame_pose(&poses, f)
            .map_err(|e| bad(e.to_string()))?;
        out.insert(f.clone(), pose_json(&p));
    }
    let tips = match v["tips"].as_str() {
        None => TipConvention::HatQuirk,
        Some(s) => TipConvention::from_name(s)
            .ok_or_else(|| bad(format!("`tips` is `hat` or `clean`, not `{s}`")))?,
    };
    let head = match &v["head_rot6d"] {
        Value::Null => [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        h => numbers(h, "head_rot6d", 6)?.try_into().expect("6 values"),
    };
    let u = robot
        .unified_state(&q, head, tips)
        .map_err(|e| bad(e.to_string()))?;
    Ok(json!({ "robot": robot.kind.name(), "frames": out, "unified_state": u.to_vec() }))
}

fn side_of(v: &Value) -> Result<Side> {
    match v["side"].as_str() {
        Some("left") => Ok(Side::Left),
        Some("right") => Ok(Side::Right),
        _ => Err(bad("`side` is `left` or `right`")),
    }
}

fn solution_json(arm: &ArmChain, s: &IkSolution) -> Value {
    let q: serde_json::Map<String, Value> = arm
        .names
        .iter()
        .cloned()
        .zip(s.q.iter().map(|&x| json!(x)))
        .collect();
    json!({
        "q": q,
        "position_residual_m": s.position_residual_m,
        "orientation_residual_rad": s.orientation_residual_rad,
        "iterations": s.iterations,
        "converged": s.converged,
        "at_limit": s.at_limit,
    })
}

fn ik(v: &Value) -> Result<Value> {
    let robot = robot_of(v)?;
    let side = side_of(v)?;
    let arm = ArmChain::new(&robot, side, None).context("building the arm chain")?;
    let mut opts = IkOptions::for_dof(arm.dof());
    if let Some(n) = v["max_iterations"].as_u64() {
        opts.max_iterations = n as usize;
    }
    let mut warm: Option<Vec<f64>> = match &v["q0"] {
        Value::Null => None,
        q0 => {
            let m = joint_map(q0, "q0")?;
            let mut q = Vec::new();
            for n in &arm.names {
                q.push(
                    *m.get(n)
                        .ok_or_else(|| bad(format!("`q0` lacks arm joint `{n}`")))?,
                );
            }
            if let Some(k) = m.keys().find(|k| !arm.names.contains(k)) {
                bail!(bad(format!(
                    "`q0.{k}` is not a joint of the {} arm",
                    side.name()
                )));
            }
            Some(q)
        }
    };
    let solve = |t: &LinkPose, warm: Option<&[f64]>| {
        arm.solve(t, warm, &opts).map_err(|e| bad(e.to_string()))
    };
    if let Some(list) = v["targets"].as_array() {
        let mut out = Vec::new();
        for (i, t) in list.iter().enumerate() {
            let target = parse_pose(t, &format!("targets[{i}]"))?;
            let s = solve(&target, warm.as_deref())?;
            out.push(solution_json(&arm, &s));
            warm = Some(s.q);
        }
        return Ok(json!({ "robot": robot.kind.name(), "side": side.name(), "solutions": out }));
    }
    let target = parse_pose(&v["target"], "target")?;
    let s = solve(&target, warm.as_deref())?;
    let mut out = solution_json(&arm, &s);
    out["robot"] = json!(robot.kind.name());
    out["side"] = json!(side.name());
    Ok(out)
}

fn describe(name: &str) -> Result<Value> {
    let kind = RobotKind::from_name(name).map_err(|e| bad(e.to_string()))?;
    let robot = Robot::new(kind)?;
    let urdf = hp_core::urdf::Urdf::parse(kind.urdf_text())?;
    let limits: serde_json::Map<String, Value> = robot
        .model
        .q_names
        .iter()
        .zip(&robot.model.limits)
        .map(|(n, (lo, hi))| (n.clone(), json!([lo, hi])))
        .collect();
    Ok(json!({
        "robot": kind.name(),
        "nq": robot.model.nq(),
        "joint_order_pinocchio": robot.model.q_names,
        "joint_order_urdf_file": urdf.file_order(),
        "limits": limits,
        "qpos26": robot.qpos26_names()?,
        "arm_dof": kind.arm_dof(),
    }))
}

/// Solves per second on one core: a smooth trajectory of reachable targets, each solve
/// warm-started from the previous solution; cold solves (neutral start) for contrast.
fn bench(n: usize) -> Result<Value> {
    let mut out = serde_json::Map::new();
    for kind in RobotKind::ALL {
        let robot = Robot::new(kind)?;
        let arm = ArmChain::new(&robot, Side::Left, None)?;
        let opts = IkOptions::for_dof(arm.dof());
        let mid: Vec<f64> = arm.limits.iter().map(|(lo, hi)| 0.5 * (lo + hi)).collect();
        let amp: Vec<f64> = arm.limits.iter().map(|(lo, hi)| 0.25 * (hi - lo)).collect();
        let targets: Vec<LinkPose> = (0..n)
            .map(|k| {
                let t = k as f64 / 60.0; // 60 Hz
                let q: Vec<f64> = (0..arm.dof())
                    .map(|j| mid[j] + amp[j] * (0.7 * t + j as f64).sin())
                    .collect();
                arm.fk(&q)
            })
            .collect();
        let mut warm = arm.solve(&targets[0], None, &opts)?.q;
        let start = Instant::now();
        let (mut iters, mut ok) = (0usize, 0usize);
        for t in &targets {
            let s = arm.solve(t, Some(&warm), &opts)?;
            iters += s.iterations;
            ok += usize::from(
                s.position_residual_m <= 1e-3 && s.orientation_residual_rad <= 1f64.to_radians(),
            );
            warm = s.q;
        }
        let warm_s = start.elapsed().as_secs_f64();
        let cold_n = (n / 20).max(1);
        let start = Instant::now();
        for t in targets.iter().take(cold_n) {
            arm.solve(t, None, &opts)?;
        }
        let cold_s = start.elapsed().as_secs_f64();
        out.insert(
            kind.name().to_string(),
            json!({
                "arm_dof": arm.dof(),
                "warm_solves": n,
                "warm_solves_per_s": n as f64 / warm_s,
                "warm_mean_iterations": iters as f64 / n as f64,
                "warm_within_1mm_1deg": ok as f64 / n as f64,
                "cold_solves_per_s": cold_n as f64 / cold_s,
            }),
        );
    }
    Ok(Value::Object(out))
}
