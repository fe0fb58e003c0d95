//! `retarget`: a canonical episode's human-centric wrist trajectory (the 54-D `state` or
//! `action`) onto a humanoid's arms, and how well it fits, frame by frame
//! (`hp.retarget/1`).
//!
//! Each frame's two wrist poses (the head offset added back, as the authors' IK target)
//! are solved by the domain core's IK (`hp_core::ik`: damped least squares, position :
//! orientation 10 : 1 as pink's `FrameTask`, joint limits never left), warm-started from
//! the previous frame's solution. Mode `exact` solves every frame to convergence. The
//! forward kinematics of the solution then gives the error against the target.
//!
//! Output (map, one per episode): `retarget.parquet`, one row per frame: `t_ns`, the arm
//! joints (`q_left`, `q_right`, in the order `retarget.json` names), the wrist position
//! (mm) and orientation (deg) errors per side (null where the target was not a valid pose),
//! how many arm joints sit at a URDF limit, `unreachable` (an error above the thresholds),
//! `bad_target` (why a frame's target was unusable: NaN, a degenerate rot6d); where the
//! episode has human hand landmarks, both Inspire hands (`hp_core::hand`: HAT's 7-vector
//! objective, DexPilot projection, warm-started), their objective and fingertip vector
//! errors (mm), and the 26-D Inspire-order vector the authors deploy (`qpos26`); and
//! `retarget.json`, the episode's summary (error quantiles, counts, peak joint speeds,
//! hand error quantiles, `followable`). Bad targets are counted and skipped (the warm start carries over); the
//! episode goes on. With `quarantine_unfollowable`, an episode above
//! `max_unreachable_fraction` is quarantined with that reason.
//!
//! Mode `authors` is their deployment controller instead (`hat-reference.md` §5.1–5.2):
//! the wrist targets through `LPConstrainedSE3Filter(0.5)`, one pink step per frame
//! (`ArmChain::pink_step`, checked against pink itself) from the previous output, the
//! output low-pass `interp(q_prev, q, 0.5)`; the landmarks through `LPFilter(0.5)`, the
//! hands warm-started without restarts and low-passed by 0.5. One controller step per
//! episode frame, whatever the episode's rate (the authors run at 60 Hz); the errors are
//! against the unfiltered targets, so they show what the robot did.
//!
//! Joint speeds are judged against the URDF's `<limit velocity>` (`over_velocity` per
//! frame; the summary's peak speed over the limit and peak accelerations: the URDFs give no
//! acceleration limits).
//!
//! Hands come from the human landmarks where the episode has them, else from the 54-D
//! vector's five fingertips per hand (robots, policy predictions): HAT's vectors use only
//! the wrist and the tips.
//!
//! Beside the table, the folder holds the retargeted trajectory as a canonical episode of
//! the robot (`episode.json`, `frames.parquet`: the full joint configuration and the
//! robot's unified state by FK), which `visualize` draws beside the human it came from.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::process::ExitCode;
use std::sync::Arc;

use hp_core::filters::LowPass;
use hp_core::geometry::angle_between;
use hp_core::hand::{HandOptions, HandRetargeter, HandSolution};
use hp_core::ik::{ArmChain, AuthorsArm, IkOptions, TargetMap};
use hp_core::kinematics::{Robot, RobotKind, Side, TipConvention};
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_episode::ListCol;
use parquet::basic::Compression;
use parquet::column::writer::ColumnWriter;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;
use serde_json::{Value, json};

const SCHEMA: &str = "hp.retarget/1";

fn description() -> StageDescription {
    StageDescription::new(
        "retarget",
        // 4: frames.parquet without dictionary pages (the same values, other bytes).
        4,
        StageKind::Map,
        "human-centric wrist trajectories onto a humanoid's arms (IK), with per-frame errors",
    )
    .input(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "canonical episode (human, robot, or predicted)",
    )
    .output(
        "retarget",
        PortKind::Episode,
        SCHEMA,
        "retarget.parquet (per frame) and retarget.json (summary)",
    )
    .param(
        "robot",
        ParamType::String,
        Some(json!("auto")),
        "h1_inspire_hat, h1_2_inspire, h1_inspire; auto = the episode's robot, h1_inspire_hat for humans",
    )
    .param(
        "mode",
        ParamType::String,
        Some(json!("exact")),
        "exact: every frame solved to convergence, warm-started; authors: their controller (wrist filter \
         LPConstrainedSE3(wrist_filter), one pink step per frame at gain 0.5, output low-pass \
         output_filter; landmarks LPFilter(fingertip_filter), hands warm-started without restarts, \
         output low-pass output_filter; all 0.5 as theirs)",
    )
    .param(
        "source",
        ParamType::String,
        Some(json!("state")),
        "which 54-D vector to follow: state or action",
    )
    .param(
        "unreachable_mm",
        ParamType::Float,
        Some(json!(10.0)),
        "a frame is unreachable above this wrist position error",
    )
    .param(
        "unreachable_deg",
        ParamType::Float,
        Some(json!(10.0)),
        "… or above this wrist orientation error",
    )
    .param(
        "max_unreachable_fraction",
        ParamType::Float,
        Some(json!(0.05)),
        "an episode with more unreachable (or bad) frames is not followable",
    )
    .param(
        "tips",
        ParamType::String,
        Some(json!("hat")),
        "fingertip convention of the retargeted episode's FK state: `hat` (the authors' hand-only model) or `clean` (as ingest-robot's `tips`)",
    )
    .param(
        "head_offset_m",
        ParamType::FloatList,
        Some(json!(hp_core::kinematics::H1_HEAD_POS_M)),
        "the head position in the pelvis frame, added to a wrist position to make the IK target (the authors' head_pos)",
    )
    .param(
        "scaling",
        ParamType::Float,
        Some(json!(1.0)),
        "wrist x and y are multiplied by this before the head offset is added (the authors' scaling_factor)",
    )
    .param(
        "wrist_filter",
        ParamType::Float,
        Some(json!(0.5)),
        "authors mode: alpha of the wrist targets' LPConstrainedSE3Filter",
    )
    .param(
        "fingertip_filter",
        ParamType::Float,
        Some(json!(0.5)),
        "authors mode: alpha of the hand landmarks' LPFilter",
    )
    .param(
        "output_filter",
        ParamType::Float,
        Some(json!(0.5)),
        "authors mode: alpha of the output low-pass interp(q_prev, q, alpha), arms and hands",
    )
    .param(
        "quarantine_unfollowable",
        ParamType::Bool,
        Some(json!(false)),
        "quarantine episodes that are not followable (else only label them)",
    )
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("bench") {
        return match bench(&args[1..]) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("retarget bench: {e}");
                ExitCode::from(1)
            }
        };
    }
    hp_core::stage::stage_main(description(), run)
}

/// `retarget bench [--arms FILE] [--hands FILE] [--repeats N]`: the same frames as
/// `scripts/bench_retarget.py` (pink arms, dex_retargeting hands), one JSON line each:
/// frames/s (median of N passes after a warm-up) and peak RSS, one thread.
fn bench(args: &[String]) -> Result<(), String> {
    let get = |flag: &str, d: &str| -> String {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
            .unwrap_or_else(|| d.to_string())
    };
    let repeats: usize = get("--repeats", "5")
        .parse()
        .map_err(|e| format!("--repeats: {e}"))?;
    let read = |p: &str| -> Result<Value, String> {
        let t = std::fs::read_to_string(p).map_err(|e| format!("{p}: {e}"))?;
        serde_json::from_str(&t).map_err(|e| format!("{p}: {e}"))
    };
    let arms_file = read(&get("--arms", "tests/data/retarget/arm_targets.json"))?;
    let hands_file = read(&get("--hands", "tests/data/retarget/inspire_vectors.json"))?;
    let robot = Robot::new(RobotKind::H1InspireHat).map_err(|e| e.to_string())?;
    let peak = || -> f64 {
        std::fs::read_to_string("/proc/self/status")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("VmHWM:"))
                    .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
            })
            .unwrap_or(0.0)
            / 1024.0
    };
    let median = |mut v: Vec<f64>| -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let nums = |v: &Value| -> Vec<f64> {
        v.as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default()
    };
    // Arms: both sides, warm-started along the 200 targets, frame 0 from the neutral pose.
    let mut targets = Vec::new();
    for side in [Side::Left, Side::Right] {
        let s = &arms_file["sides"][side.name()];
        let arm = ArmChain::new(&robot, side, None).map_err(|e| e.to_string())?;
        let mut poses = Vec::new();
        for (p, r) in s["position"]
            .as_array()
            .into_iter()
            .flatten()
            .zip(s["rotation"].as_array().into_iter().flatten())
        {
            let (p, r) = (nums(p), nums(r));
            if p.len() != 3 || r.len() != 9 {
                return Err(format!(
                    "{} target: position {} and rotation {} values, expected 3 and 9",
                    side.name(),
                    p.len(),
                    r.len()
                ));
            }
            let m = nalgebra::Matrix3::from_row_slice(&r);
            let rot = hp_core::geometry::rotation_from_matrix(&m).map_err(|e| e.to_string())?;
            poses.push(hp_core::kinematics::LinkPose::new(
                rot,
                nalgebra::Vector3::new(p[0], p[1], p[2]),
            ));
        }
        targets.push((arm, poses));
    }
    let mut times = Vec::new();
    let (mut converged, mut frames, mut iterations) = (0usize, 0usize, Vec::new());
    for pass in 0..=repeats {
        let t0 = std::time::Instant::now();
        for (arm, poses) in &targets {
            let opts = IkOptions::for_dof(arm.dof());
            let mut warm: Option<Vec<f64>> = None;
            for t in poses {
                let sol = arm
                    .solve(t, warm.as_deref(), &opts)
                    .map_err(|e| e.to_string())?;
                if pass == 0 {
                    frames += 1;
                    converged += sol.converged as usize;
                    iterations.push(sol.iterations as f64);
                }
                warm = Some(sol.q);
            }
        }
        if pass > 0 {
            times.push(frames as f64 / t0.elapsed().as_secs_f64());
        }
    }
    println!(
        "{}",
        json!({"bench": "retarget", "impl": "rust", "what": "arms_exact", "frames": frames,
               "frames_per_s": median(times), "converged_fraction": converged as f64 / frames as f64,
               "iterations_median": median(iterations), "peak_rss_mib": peak(), "threads": 1})
    );
    // Hands: 49 + 49 fixture frames, warm-started per hand, each pass from the mid-range.
    let mut times = Vec::new();
    let mut n = 0;
    for pass in 0..=repeats {
        let t0 = std::time::Instant::now();
        let mut count = 0;
        for side in [Side::Left, Side::Right] {
            let hr = HandRetargeter::new(&robot, side).map_err(|e| e.to_string())?;
            let opts = HandOptions::for_side(side);
            let mut last = None;
            for f in hands_file["hands"][side.name()]["frames"]
                .as_array()
                .into_iter()
                .flatten()
            {
                let lm: Vec<f64> = f["landmarks"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .flat_map(nums)
                    .collect();
                let s = hr
                    .solve(&lm, last.as_ref(), &opts)
                    .map_err(|e| e.to_string())?;
                last = Some(s.q);
                count += 1;
            }
        }
        n = count;
        if pass > 0 {
            times.push(count as f64 / t0.elapsed().as_secs_f64());
        }
    }
    println!(
        "{}",
        json!({"bench": "retarget", "impl": "rust", "what": "hands", "frames": n,
               "frames_per_s": median(times), "peak_rss_mib": peak(), "threads": 1})
    );
    Ok(())
}

/// One frame's result.
struct Row {
    t_ns: i64,
    q: [Vec<f64>; 2],
    pos_err_mm: [Option<f64>; 2],
    rot_err_deg: [Option<f64>; 2],
    at_limit: i32,
    unreachable: bool,
    bad_target: Option<String>,
    /// Per hand, where the frame has landmarks.
    hands: [Option<HandSolution>; 2],
    /// The 26-D Inspire-order vector (arms + hands), where both hands were solved.
    qpos26: Option<Vec<f64>>,
    /// Arm joints moving faster than their URDF velocity limit since the previous frame.
    over_velocity: i32,
    /// The hands were solved from the 54-D fingertips (no landmarks).
    hands_from_tips: bool,
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("episodes")?;
    let dir = &ep.path;
    let meta =
        hp_episode::read_meta(dir).map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    let wanted = job.param_str("robot")?;
    let robot_name = match wanted {
        "auto" if RobotKind::from_name(&meta.embodiment).is_ok() => meta.embodiment.as_str(),
        "auto" => "h1_inspire_hat",
        other => other,
    };
    let kind = RobotKind::from_name(robot_name)
        .map_err(|e| StageError::internal(format!("parameter `robot`: {e}")))?;
    let mode = job.param_str("mode")?;
    let authors = match mode {
        "exact" => false,
        "authors" => true,
        other => {
            return Err(StageError::internal(format!(
                "parameter `mode`: `{other}` is not exact or authors"
            )));
        }
    };
    let source = job.param_str("source")?;
    if source != "state" && source != "action" {
        return Err(StageError::internal(format!(
            "parameter `source`: `{source}` is not state or action"
        )));
    }
    let thr_mm = job.param_f64("unreachable_mm")?;
    let thr_deg = job.param_f64("unreachable_deg")?;
    let tips = match job.param_str("tips")? {
        t @ ("hat" | "clean") => TipConvention::from_name(t).unwrap_or(TipConvention::HatQuirk),
        other => {
            return Err(StageError::internal(format!(
                "parameter `tips`: `{other}` is not hat or clean"
            )));
        }
    };
    let head = job.param_f64_list("head_offset_m")?;
    let target_map = TargetMap {
        head_offset_m: match head[..] {
            [x, y, z] if head.iter().all(|v| v.is_finite()) => [x, y, z],
            _ => {
                return Err(StageError::internal(format!(
                    "parameter `head_offset_m` must be 3 finite numbers, not {head:?}"
                )));
            }
        },
        scaling: job.param_f64("scaling")?,
    };
    if !(target_map.scaling.is_finite() && target_map.scaling > 0.0) {
        return Err(StageError::internal(format!(
            "parameter `scaling` must be > 0, not {}",
            target_map.scaling
        )));
    }
    let alpha = |name: &str| -> Result<f64, StageError> {
        let a = job.param_f64(name)?;
        if a > 0.0 && a <= 1.0 {
            Ok(a)
        } else {
            Err(StageError::internal(format!(
                "parameter `{name}` must be in (0, 1], not {a}"
            )))
        }
    };
    let (wrist_alpha, tip_alpha, out_alpha) = (
        alpha("wrist_filter")?,
        alpha("fingertip_filter")?,
        alpha("output_filter")?,
    );
    let robot = Robot::new(kind).map_err(StageError::from_error)?;
    let arms = [
        ArmChain::new(&robot, Side::Left, None).map_err(StageError::from_error)?,
        ArmChain::new(&robot, Side::Right, None).map_err(StageError::from_error)?,
    ];
    let opts: Vec<IkOptions> = arms.iter().map(|a| IkOptions::for_dof(a.dof())).collect();
    let frames_path = dir.join(hp_episode::FRAMES_FILE);
    let frames = hp_episode::read_frames(&frames_path)
        .map_err(|e| StageError::bad_input(&frames_path, None, e.to_string()))?;
    // Hands: from the human landmarks (25 per hand, hand-base frame) where the episode has
    // them, else from the 54-D vector's fingertips (robots, predictions): the 7 vectors
    // only use the wrist (the hand-base origin) and the five tips.
    let hands = [
        HandRetargeter::new(&robot, Side::Left).map_err(StageError::from_error)?,
        HandRetargeter::new(&robot, Side::Right).map_err(StageError::from_error)?,
    ];
    let hand_opts = [
        HandOptions::for_side(Side::Left),
        HandOptions::for_side(Side::Right),
    ];
    let qpos26_names = robot.qpos26_names().map_err(StageError::from_error)?;
    let mut hand_warm: [Option<[f64; 6]>; 2] = [None, None];
    // The authors' controller (`hp_core::ik::AuthorsArm`): arms start at q = 0 clamped
    // into the limits, as their body; the landmarks' low-pass.
    let authors_arm = |a: &ArmChain| {
        AuthorsArm::with_filters(a, &vec![0.0; a.dof()], wrist_alpha, out_alpha)
            .map_err(StageError::from_error)
    };
    let mut ctrl = [authors_arm(&arms[0])?, authors_arm(&arms[1])?];
    let mut landmark_filter = [LowPass::new(tip_alpha), LowPass::new(tip_alpha)];

    let mut warm: [Option<Vec<f64>>; 2] = [None, None];
    let mut rows: Vec<Row> = Vec::with_capacity(frames.len());
    let mut bad_frames = 0u64;
    for (i, f) in frames.iter().enumerate() {
        let u = if source == "state" {
            &f.state
        } else {
            &f.action
        };
        let mut row = Row {
            t_ns: f.t_ns,
            q: [Vec::new(), Vec::new()],
            pos_err_mm: [None, None],
            rot_err_deg: [None, None],
            at_limit: 0,
            unreachable: false,
            bad_target: None,
            hands: [None, None],
            qpos26: None,
            over_velocity: 0,
            hands_from_tips: false,
        };
        for (s, arm) in arms.iter().enumerate() {
            let side = arm.side.name();
            let target = match arm.target_from_unified_with(u, &target_map) {
                Ok(t) => t,
                Err(e) => {
                    row.bad_target = Some(format!("{side} wrist: {e}"));
                    row.q[s] = warm[s].clone().unwrap_or_default();
                    continue;
                }
            };
            let sol = if authors {
                match ctrl[s].step(arm, &target) {
                    Ok(q) => {
                        let q = q.to_vec();
                        let at_limit = q
                            .iter()
                            .zip(&arm.limits)
                            .zip(&arm.names)
                            .filter(|((v, (lo, hi)), _)| **v <= lo + 1e-9 || **v >= hi - 1e-9)
                            .map(|(_, n)| n.clone())
                            .collect();
                        hp_core::ik::IkSolution {
                            q,
                            position_residual_m: f64::NAN,
                            orientation_residual_rad: f64::NAN,
                            iterations: 1,
                            converged: false,
                            at_limit,
                        }
                    }
                    Err(e) => {
                        row.bad_target = Some(format!("{side} wrist: {e}"));
                        row.q[s] = ctrl[s].q.clone();
                        continue;
                    }
                }
            } else {
                match arm.solve(&target, warm[s].as_deref(), &opts[s]) {
                    Ok(sol) => sol,
                    Err(e) => {
                        row.bad_target = Some(format!("{side} wrist: {e}"));
                        row.q[s] = warm[s].clone().unwrap_or_default();
                        continue;
                    }
                }
            };
            let fk = arm.fk(&sol.q);
            let pos = (fk.translation_m - target.translation_m).norm() * 1000.0;
            let rot = angle_between(&fk.rotation, &target.rotation).to_degrees();
            row.pos_err_mm[s] = Some(pos);
            row.rot_err_deg[s] = Some(rot);
            row.unreachable |= !(pos <= thr_mm && rot <= thr_deg);
            row.at_limit += sol.at_limit.len() as i32;
            row.q[s] = sol.q.clone();
            warm[s] = Some(sol.q);
        }
        if let Some(prev) = rows.last() {
            let dt = (row.t_ns - prev.t_ns) as f64 * 1e-9;
            for (s, arm) in arms.iter().enumerate() {
                // Both frames need a solution (a run of bad frames at the start has none).
                if dt <= 0.0 || prev.q[s].len() != arm.dof() || row.q[s].len() != arm.dof() {
                    continue;
                }
                for (k, lim) in arm.velocity_limits.iter().enumerate() {
                    let speed = (row.q[s][k] - prev.q[s][k]).abs() / dt;
                    if lim.is_some_and(|l| speed > l) {
                        row.over_velocity += 1;
                    }
                }
            }
        }
        {
            let hr = &hands;
            let per = 3 * hp_core::hand::LANDMARKS;
            let from_tips = f.hand_keypoints.is_none();
            let kp: Vec<f64> = match &f.hand_keypoints {
                Some(kp) => kp.clone(),
                None => landmarks_from_tips(u),
            };
            for s in 0..2 {
                let raw = kp.get(s * per..(s + 1) * per).unwrap_or(&[]);
                let filtered;
                let lm = if authors && raw.iter().all(|v| v.is_finite()) {
                    filtered = landmark_filter[s].next(raw);
                    &filtered[..]
                } else {
                    raw
                };
                let mut o = hand_opts[s].clone();
                o.restarts = !authors;
                let solved = hr[s].solve(lm, hand_warm[s].as_ref(), &o).and_then(|sol| {
                    match (authors, hand_warm[s]) {
                        // The authors' output low-pass interp(q_last, q*, 0.5).
                        (true, Some(last)) => {
                            let q =
                                std::array::from_fn(|k| last[k] + out_alpha * (sol.q[k] - last[k]));
                            hr[s].evaluate(lm, q, &o)
                        }
                        _ => Ok(sol),
                    }
                });
                match solved {
                    Ok(sol) => {
                        hand_warm[s] = Some(sol.q);
                        row.hands[s] = Some(sol);
                        row.hands_from_tips = from_tips;
                    }
                    Err(e) => {
                        row.bad_target
                            .get_or_insert_with(|| format!("{} hand: {e}", hr[s].side.name()));
                    }
                }
            }
            if let [Some(l), Some(r)] = &row.hands {
                row.qpos26 = Some(qpos26(&qpos26_names, &arms, &row.q, [&l.q, &r.q]));
            }
        }
        if let Some(why) = &row.bad_target {
            bad_frames += 1;
            if bad_frames <= 5 {
                tracing::warn!("{}: frame {i}: {why}", frames_path.display());
            }
        }
        rows.push(row);
    }

    let out = job.output_dir("retarget")?;
    write_table(&out.join("retarget.parquet"), &rows, &arms)?;
    let heads: Vec<[f64; 6]> = frames
        .iter()
        .map(|f| {
            let u = if source == "state" {
                &f.state
            } else {
                &f.action
            };
            std::array::from_fn(|k| u[k])
        })
        .collect();
    write_episode(
        out,
        &meta,
        &robot,
        &arms,
        &rows,
        &heads,
        tips,
        [mode, source],
    )?;
    let summary = summarize(&rows, &arms, bad_frames, job)?;
    let followable = summary["followable"].as_bool().unwrap_or(false);
    let side = json!({
        "schema": SCHEMA, "episode": ep.id, "embodiment": meta.embodiment,
        "robot": kind.name(), "mode": mode, "source": source,
        "thresholds": {"unreachable_mm": thr_mm, "unreachable_deg": thr_deg,
                       "max_unreachable_fraction": job.param_f64("max_unreachable_fraction")?},
        "target_map": {"head_offset_m": target_map.head_offset_m, "scaling": target_map.scaling},
        "filters": if authors {
            json!({"wrist": wrist_alpha, "fingertips": tip_alpha, "output": out_alpha})
        } else {
            json!(null)
        },
        "joints": {"left": arms[0].names, "right": arms[1].names},
        "summary": summary,
    });
    let p = out.join("retarget.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&side).map_err(StageError::from_error)? + "\n",
    )
    .map_err(|e| StageError::io(&p, e))?;
    let n = rows.len() as u64;
    let unreachable = rows.iter().filter(|r| r.unreachable).count() as u64;
    report.count("frames", n);
    report.count("frames_bad_target", bad_frames);
    report.count("frames_unreachable", unreachable);
    report.count("episodes_followable", followable as u64);
    if !followable && job.param_bool("quarantine_unfollowable")? {
        return Err(StageError::bad_input(
            dir,
            None,
            format!(
                "{} cannot follow this episode: {unreachable} unreachable and {bad_frames} bad of {n} frames",
                kind.name()
            ),
        ));
    }
    Ok(())
}

/// The retargeted trajectory as a canonical episode of the robot (`hp.episode/1` in the
/// same folder): `joint_pos` the full configuration (every URDF joint, `joint_names`;
/// arms from the rows, hands from their solutions with the mimic joints expanded, both
/// carried over frames without a solution, the zero configuration clamped into the
/// limits before the first), `state` the robot's unified state by FK of it (the head slot
/// from the followed vector: the robot has no head link), `action` the next frame's state
/// (the last frame's own), no images.
#[allow(clippy::too_many_arguments)]
fn write_episode(
    out: &Path,
    src: &hp_episode::EpisodeMeta,
    robot: &Robot,
    arms: &[ArmChain; 2],
    rows: &[Row],
    heads: &[[f64; 6]],
    tips: TipConvention,
    [mode, source]: [&str; 2],
) -> Result<(), StageError> {
    let model = &robot.model;
    let index = |name: &str| -> Result<usize, StageError> {
        model.q_index.get(name).copied().ok_or_else(|| {
            StageError::internal(format!("{}: no joint `{name}`", robot.kind.name()))
        })
    };
    let arm_idx: Vec<Vec<usize>> = arms
        .iter()
        .map(|a| a.names.iter().map(|n| index(n)).collect())
        .collect::<Result<_, _>>()?;
    let hand_idx: Vec<Vec<usize>> = [Side::Left, Side::Right]
        .iter()
        .map(|s| {
            hp_core::hand::joint_names(*s)
                .iter()
                .map(|n| index(n))
                .collect()
        })
        .collect::<Result<_, _>>()?;
    let mut q = vec![0.0f64; model.nq()];
    for (s, arm) in arms.iter().enumerate() {
        for (k, &i) in arm_idx[s].iter().enumerate() {
            q[i] = 0.0f64.clamp(arm.limits[k].0, arm.limits[k].1);
        }
    }
    let mut frames = Vec::with_capacity(rows.len());
    for (r, head) in rows.iter().zip(heads) {
        for s in 0..2 {
            if r.q[s].len() == arm_idx[s].len() {
                for (&i, v) in arm_idx[s].iter().zip(&r.q[s]) {
                    q[i] = *v;
                }
            }
            if let Some(h) = &r.hands[s] {
                for (&i, v) in hand_idx[s].iter().zip(&h.q) {
                    q[i] = *v;
                }
            }
        }
        model.apply_mimic(&mut q);
        // A non-unit head rot6d (a bad frame) takes the identity: the state stays valid.
        let head = if hp_core::geometry::rotation_from_rot6d(head).is_ok() {
            *head
        } else {
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        };
        let state = robot
            .unified_state(&q, head, tips)
            .map_err(StageError::from_error)?;
        frames.push(hp_episode::Frame {
            t_ns: r.t_ns,
            state,
            action: state,
            joint_pos: Some(q.clone()),
            image: None,
            state_hat_extras: None,
            action_hat_extras: None,
            hand_keypoints: None,
        });
    }
    for i in 1..frames.len() {
        frames[i - 1].action = frames[i].state;
    }
    let mut meta = src.clone();
    meta.embodiment = robot.kind.name().to_string();
    if meta.labels.embodiment.is_some() {
        meta.labels.embodiment = Some(meta.embodiment.clone());
    }
    meta.images = 0;
    meta.cameras.clear();
    meta.image_size = None;
    meta.jpeg_row_len.clear();
    meta.joint_names = model.q_names.clone();
    meta.digests.clear();
    meta.transforms.push(json!({
        "stage": "retarget", "from_embodiment": src.embodiment, "robot": robot.kind.name(),
        "mode": mode, "source": source,
        "tips": match tips { TipConvention::HatQuirk => "hat", TipConvention::Clean => "clean" },
    }));
    hp_episode::finish_episode(out, meta, &frames)
        .map_err(|e| StageError::internal(e.to_string()))?;
    Ok(())
}

/// 2 × 25 landmarks (hand-base frames) from a 54-D vector: the wrist at the origin, the
/// five fingertips at WebXR joints 4, 9, 14, 19, 24, the others unused (zero).
fn landmarks_from_tips(u: &[f64; hp_core::layout::DIM]) -> Vec<f64> {
    let per = 3 * hp_core::hand::LANDMARKS;
    let mut out = vec![0.0; 2 * per];
    for (s, side) in [Side::Left, Side::Right].into_iter().enumerate() {
        for k in 0..5 {
            let f = hp_core::layout::fingertip(side, k);
            let j = 4 + 5 * k;
            out[s * per + 3 * j..s * per + 3 * j + 3].copy_from_slice(&u[f.offset..f.offset + 3]);
        }
    }
    out
}

/// The 26-D vector in `names`' order (per side 7 arm slots, a 5-DoF arm's last ones 0,
/// then the 6 hand joints).
fn qpos26(
    names: &[Option<String>],
    arms: &[ArmChain; 2],
    q_arm: &[Vec<f64>; 2],
    q_hand: [&[f64; 6]; 2],
) -> Vec<f64> {
    let hand_names = [
        hp_core::hand::joint_names(Side::Left),
        hp_core::hand::joint_names(Side::Right),
    ];
    names
        .iter()
        .map(|n| {
            let Some(n) = n else { return 0.0 };
            for s in 0..2 {
                if let Some(k) = arms[s].names.iter().position(|a| a == n) {
                    return q_arm[s].get(k).copied().unwrap_or(0.0);
                }
                if let Some(k) = hand_names[s].iter().position(|a| a == n) {
                    return q_hand[s][k];
                }
            }
            0.0
        })
        .collect()
}

/// The q-quantile (nearest rank) of `v` (sorted here); `None` when empty.
fn quantile(v: &mut [f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let k = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    Some(v[k])
}

fn summarize(
    rows: &[Row],
    arms: &[ArmChain; 2],
    bad_frames: u64,
    job: &Job,
) -> Result<Value, StageError> {
    let n = rows.len();
    let unreachable = rows.iter().filter(|r| r.unreachable).count();
    let mut per_side = BTreeMap::new();
    for (s, arm) in arms.iter().enumerate() {
        let mut pos: Vec<f64> = rows.iter().filter_map(|r| r.pos_err_mm[s]).collect();
        let mut rot: Vec<f64> = rows.iter().filter_map(|r| r.rot_err_deg[s]).collect();
        // Peak joint speeds (rad/s) between consecutive valid frames.
        let mut speed = vec![0.0f64; arm.dof()];
        for w in rows.windows(2) {
            let dt = (w[1].t_ns - w[0].t_ns) as f64 * 1e-9;
            if dt <= 0.0 || w[0].q[s].len() != arm.dof() || w[1].q[s].len() != arm.dof() {
                continue;
            }
            for (k, sp) in speed.iter_mut().enumerate() {
                *sp = sp.max((w[1].q[s][k] - w[0].q[s][k]).abs() / dt);
            }
        }
        let speeds: BTreeMap<&str, f64> = arm
            .names
            .iter()
            .map(String::as_str)
            .zip(speed.iter().copied())
            .collect();
        // Peak speed over the URDF limit, and peak accelerations (rad/s², three frames).
        let ratio: BTreeMap<&str, Option<f64>> = arm
            .names
            .iter()
            .zip(&arm.velocity_limits)
            .zip(&speed)
            .map(|((n, l), sp)| (n.as_str(), l.filter(|l| *l > 0.0).map(|l| sp / l)))
            .collect();
        let mut acc = vec![0.0f64; arm.dof()];
        for w in rows.windows(3) {
            let (d1, d2) = (
                (w[1].t_ns - w[0].t_ns) as f64 * 1e-9,
                (w[2].t_ns - w[1].t_ns) as f64 * 1e-9,
            );
            if d1 <= 0.0 || d2 <= 0.0 || w.iter().any(|r| r.q[s].len() != arm.dof()) {
                continue;
            }
            for (k, a) in acc.iter_mut().enumerate() {
                let v1 = (w[1].q[s][k] - w[0].q[s][k]) / d1;
                let v2 = (w[2].q[s][k] - w[1].q[s][k]) / d2;
                *a = a.max(((v2 - v1) / (0.5 * (d1 + d2))).abs());
            }
        }
        let accs: BTreeMap<&str, f64> = arm
            .names
            .iter()
            .map(String::as_str)
            .zip(acc.iter().copied())
            .collect();
        per_side.insert(
            arm.side.name(),
            json!({
                "pos_err_mm": {"p50": quantile(&mut pos, 0.5), "p95": quantile(&mut pos, 0.95),
                               "p99": quantile(&mut pos, 0.99), "max": quantile(&mut pos, 1.0)},
                "rot_err_deg": {"p50": quantile(&mut rot, 0.5), "p95": quantile(&mut rot, 0.95),
                                "p99": quantile(&mut rot, 0.99), "max": quantile(&mut rot, 1.0)},
                "peak_joint_speed_rad_s": speeds,
                "peak_speed_over_urdf_limit": ratio,
                "peak_joint_acceleration_rad_s2": accs,
            }),
        );
    }
    let mut hands = BTreeMap::new();
    for (s, side) in ["left", "right"].iter().enumerate() {
        let sols: Vec<&HandSolution> = rows.iter().filter_map(|r| r.hands[s].as_ref()).collect();
        if sols.is_empty() {
            continue;
        }
        let mut tips: Vec<f64> = sols.iter().flat_map(|h| h.tip_err_mm).collect();
        let mut obj: Vec<f64> = sols.iter().map(|h| h.objective).collect();
        hands.insert(
            *side,
            json!({
                "frames": sols.len(),
                "tip_err_mm": {"p50": quantile(&mut tips, 0.5), "p95": quantile(&mut tips, 0.95),
                               "max": quantile(&mut tips, 1.0)},
                "objective": {"p50": quantile(&mut obj, 0.5), "p95": quantile(&mut obj, 0.95)},
                "frames_projected": sols.iter().filter(|h| h.projected.iter().any(|p| *p)).count(),
            }),
        );
    }
    let limit = job.param_f64("max_unreachable_fraction")?;
    let frac = if n == 0 {
        1.0
    } else {
        (unreachable as f64 + bad_frames as f64) / n as f64
    };
    Ok(json!({
        "frames": n,
        "frames_unreachable": unreachable,
        "frames_bad_target": bad_frames,
        "frames_at_limit": rows.iter().filter(|r| r.at_limit > 0).count(),
        "frames_over_velocity": rows.iter().filter(|r| r.over_velocity > 0).count(),
        "hands_from": if rows.iter().any(|r| r.hands_from_tips) { "fingertips" } else { "landmarks" },
        "unfollowable_fraction": frac,
        "followable": n > 0 && frac <= limit,
        "sides": per_side,
        "hands": hands,
    }))
}

const TABLE: &str = "
message hp_retarget {
  REQUIRED INT64 t_ns;
  REQUIRED group q_left (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  REQUIRED group q_right (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL DOUBLE pos_err_mm_left;
  OPTIONAL DOUBLE pos_err_mm_right;
  OPTIONAL DOUBLE rot_err_deg_left;
  OPTIONAL DOUBLE rot_err_deg_right;
  REQUIRED INT32 at_limit;
  REQUIRED BOOLEAN unreachable;
  OPTIONAL BYTE_ARRAY bad_target (UTF8);
  OPTIONAL group q_hand_left (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL group q_hand_right (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL DOUBLE hand_objective_left;
  OPTIONAL DOUBLE hand_objective_right;
  OPTIONAL group tip_err_mm_left (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL group tip_err_mm_right (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL group qpos26 (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  REQUIRED INT32 over_velocity;
}";

fn write_table(path: &Path, rows: &[Row], arms: &[ArmChain; 2]) -> Result<(), StageError> {
    let e =
        |x: parquet::errors::ParquetError| StageError::internal(format!("{}: {x}", path.display()));
    let schema = Arc::new(parse_message_type(TABLE).map_err(e)?);
    let names = json!({"left": arms[0].names, "right": arms[1].names}).to_string();
    let props = WriterProperties::builder()
        .set_created_by("hp retarget (parquet-rs)".into())
        .set_key_value_metadata(Some(vec![
            KeyValue::new("hp.schema".to_string(), SCHEMA.to_string()),
            KeyValue::new("hp.joints".to_string(), names),
        ]))
        .set_compression(Compression::UNCOMPRESSED)
        .build();
    let file = File::create(path).map_err(|x| StageError::io(path, x))?;
    let mut w = SerializedFileWriter::new(file, schema, Arc::new(props)).map_err(e)?;
    let mut g = w.next_row_group().map_err(e)?;
    let t: Vec<i64> = rows.iter().map(|r| r.t_ns).collect();
    let mut q = [ListCol::new(), ListCol::new()];
    for r in rows {
        for (s, col) in q.iter_mut().enumerate() {
            col.push(Some(&r.q[s]), false);
        }
    }
    let opt = |f: &dyn Fn(&Row) -> Option<f64>| -> (Vec<f64>, Vec<i16>) {
        let v = rows.iter().filter_map(f).collect();
        let d = rows.iter().map(|r| f(r).is_some() as i16).collect();
        (v, d)
    };
    let doubles = [
        opt(&|r| r.pos_err_mm[0]),
        opt(&|r| r.pos_err_mm[1]),
        opt(&|r| r.rot_err_deg[0]),
        opt(&|r| r.rot_err_deg[1]),
    ];
    let at_limit: Vec<i32> = rows.iter().map(|r| r.at_limit).collect();
    let over_velocity: Vec<i32> = rows.iter().map(|r| r.over_velocity).collect();
    let unreachable: Vec<bool> = rows.iter().map(|r| r.unreachable).collect();
    let bad: Vec<parquet::data_type::ByteArray> = rows
        .iter()
        .filter_map(|r| r.bad_target.as_ref().map(|s| s.as_bytes().to_vec().into()))
        .collect();
    let bad_def: Vec<i16> = rows.iter().map(|r| r.bad_target.is_some() as i16).collect();
    // Hand columns (10..=16).
    let mut hand_lists: Vec<ListCol> = (0..5).map(|_| ListCol::new()).collect();
    for r in rows {
        for s in 0..2 {
            let h = r.hands[s].as_ref();
            hand_lists[s].push(h.map(|h| &h.q[..]), true);
            hand_lists[2 + s].push(h.map(|h| &h.tip_err_mm[..]), true);
        }
        hand_lists[4].push(r.qpos26.as_deref(), true);
    }
    let hand_obj = [
        opt(&|r| r.hands[0].as_ref().map(|h| h.objective)),
        opt(&|r| r.hands[1].as_ref().map(|h| h.objective)),
    ];
    let mut col = 0;
    while let Some(mut cw) = g.next_column().map_err(e)? {
        let res = match (col, cw.untyped()) {
            (0, ColumnWriter::Int64ColumnWriter(w)) => w.write_batch(&t, None, None).map(|_| ()),
            (1 | 2, w) => q[col - 1].write(w),
            (3..=6, ColumnWriter::DoubleColumnWriter(w)) => {
                let (v, d) = &doubles[col - 3];
                w.write_batch(v, Some(d), None).map(|_| ())
            }
            (7, ColumnWriter::Int32ColumnWriter(w)) => {
                w.write_batch(&at_limit, None, None).map(|_| ())
            }
            (8, ColumnWriter::BoolColumnWriter(w)) => {
                w.write_batch(&unreachable, None, None).map(|_| ())
            }
            (9, ColumnWriter::ByteArrayColumnWriter(w)) => {
                w.write_batch(&bad, Some(&bad_def), None).map(|_| ())
            }
            (10 | 11, w) => hand_lists[col - 10].write(w),
            (12 | 13, ColumnWriter::DoubleColumnWriter(w)) => {
                let (v, d) = &hand_obj[col - 12];
                w.write_batch(v, Some(d), None).map(|_| ())
            }
            (14 | 15, w) => hand_lists[col - 12].write(w),
            (16, w) => hand_lists[4].write(w),
            (17, ColumnWriter::Int32ColumnWriter(w)) => {
                w.write_batch(&over_velocity, None, None).map(|_| ())
            }
            _ => Err(parquet::errors::ParquetError::General(format!(
                "unexpected column {col}"
            ))),
        };
        res.map_err(e)?;
        cw.close().map_err(e)?;
        col += 1;
    }
    g.close().map_err(e)?;
    w.close().map_err(e)?;
    Ok(())
}
