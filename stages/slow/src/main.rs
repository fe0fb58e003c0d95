//! `slow`: time-stretch human episodes by α (default 4) so human motion matches robot
//! speed (`hat-reference.md` §3.1).
//!
//! Targets sit at `linspace(0, n − 1, round(α·n))` over the source frames (for α = 4
//! exactly the authors' `4n`); the new time of a target is α times its source time.
//! - `slerp` (default): translations, fingertips and the PH2D extras interpolate
//!   linearly, rotations (head and wrist 6D) are decoded, slerped and encoded, so every
//!   rotation stays orthonormal and turns at constant angular speed between keyframes;
//! - `lerp6d`: the authors' expression, `(a[hi] − a[lo])·(x − lo) + a[lo]` with
//!   `lo = int(x)`, `hi = min(lo + 1, n − 1)`, on every dimension, 6D included, no
//!   re-orthonormalisation (for comparison; bit for bit with their numpy in float64).
//!
//! Images are referenced, not copied: each target shows the nearest source frame's image,
//! and `images.parquet` is the source's file byte for byte. Robot episodes pass through.

use std::collections::BTreeMap;
use std::process::ExitCode;

use hp_core::geometry::{
    quaternion_from_rotation, rot6d_from_rotation, rotation_from_quaternion, rotation_from_rot6d,
    slerp,
};
use hp_core::layout::{self, DIM};
use hp_core::stage::stage_main;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_episode::{Frame, HAT_EXTRAS_DIM};
use serde_json::json;

fn description() -> StageDescription {
    StageDescription::new(
        "slow",
        // 2: frames.parquet without dictionary pages (the same values, other bytes).
        2,
        StageKind::Map,
        "time-stretch human episodes by alpha (slerp or the authors' lerp6d)",
    )
    .input(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "canonical episode",
    )
    .output(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "the slowed episode (robots unchanged)",
    )
    .param(
        "alpha",
        ParamType::Float,
        Some(json!(4.0)),
        "slow-down factor (the paper: 4)",
    )
    .param(
        "alpha_by_task",
        ParamType::StringList,
        Some(json!([])),
        "per-task overrides, `task=alpha` (e.g. the empirical alpha the stats report gives)",
    )
    .param(
        "mode",
        ParamType::String,
        Some(json!("slerp")),
        "`slerp` or `lerp6d` (the authors' plain lerp)",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

const ROTATIONS: [&str; 3] = ["head_rot6d", "left_wrist_rot6d", "right_wrist_rot6d"];

fn lerp(a: f64, b: f64, w: f64) -> f64 {
    a * (1.0 - w) + b * w
}

/// The authors' expression: `(hi − lo)·w + lo`.
fn authors(a: f64, b: f64, w: f64) -> f64 {
    (b - a) * w + a
}

/// One 54-D vector between `a` and `b` at `w`.
fn between(
    a: &[f64; DIM],
    b: &[f64; DIM],
    w: f64,
    slerp_mode: bool,
    degenerate: &mut u64,
) -> [f64; DIM] {
    let mut out = [0.0; DIM];
    for k in 0..DIM {
        out[k] = if slerp_mode {
            lerp(a[k], b[k], w)
        } else {
            authors(a[k], b[k], w)
        };
    }
    if slerp_mode {
        for name in ROTATIONS {
            let f = layout::field(name).expect("field");
            let (ra, rb) = (&a[f.offset..f.offset + 6], &b[f.offset..f.offset + 6]);
            if ra.iter().chain(rb).all(|&v| v == 0.0) {
                continue; // human states carry a zeroed head slot: it stays zero
            }
            match (rotation_from_rot6d(ra), rotation_from_rot6d(rb)) {
                (Ok(x), Ok(y)) => {
                    let q = slerp(
                        &quaternion_from_rotation(&x),
                        &quaternion_from_rotation(&y),
                        w,
                    );
                    out[f.offset..f.offset + 6]
                        .copy_from_slice(&rot6d_from_rotation(&rotation_from_quaternion(&q)));
                }
                _ => *degenerate += 1,
            }
        }
    }
    out
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("episodes")?;
    let dir = &ep.path;
    let out_dir = job.output_dir("episodes")?;
    let mut meta =
        hp_episode::read_meta(dir).map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    let frames = hp_episode::read_frames(&dir.join(hp_episode::FRAMES_FILE))
        .map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    let int = StageError::from_error;
    // The images, byte for byte: slowed frames only point at them.
    std::fs::copy(
        dir.join(hp_episode::IMAGES_FILE),
        out_dir.join(hp_episode::IMAGES_FILE),
    )
    .map_err(int)?;
    if !meta.is_human() {
        report.count("episodes_passed_through", 1);
        hp_episode::finish_episode(out_dir, meta, &frames).map_err(StageError::from_error)?;
        return Ok(());
    }
    let mut alpha = job.param_f64("alpha")?;
    let overrides = job.param_str_list("alpha_by_task")?;
    let mut by_task = BTreeMap::new();
    for o in &overrides {
        let (t, a) = o
            .split_once('=')
            .and_then(|(t, a)| {
                a.trim()
                    .parse::<f64>()
                    .ok()
                    .map(|a| (t.trim().to_string(), a))
            })
            .ok_or_else(|| {
                StageError::internal(format!(
                    "parameter `alpha_by_task`: `{o}` is not `task=alpha`"
                ))
            })?;
        by_task.insert(t, a);
    }
    if let Some(a) = meta.task.as_ref().and_then(|t| by_task.get(t)) {
        alpha = *a;
    }
    if !alpha.is_finite() || alpha <= 0.0 {
        return Err(StageError::internal(format!(
            "alpha must be > 0, got {alpha}"
        )));
    }
    let slerp_mode = match job.param_str("mode")? {
        "slerp" => true,
        "lerp6d" => false,
        other => {
            return Err(StageError::internal(format!(
                "parameter `mode`: `{other}` is not `slerp` or `lerp6d`"
            )));
        }
    };
    let n = frames.len();
    if n < 2 {
        return Err(StageError::bad_input(
            dir,
            None,
            format!("{n} frames: nothing to interpolate"),
        ));
    }
    // Python's round (ties to even), as the authors' `4n` generalises.
    let m = ((alpha * n as f64).round_ties_even() as usize).max(2);
    let step = (n - 1) as f64 / (m - 1) as f64;
    let mut degenerate = 0u64;
    let mut out = Vec::with_capacity(m);
    for j in 0..m {
        // np.linspace(0, n - 1, m): k * step, the last exactly n - 1.
        let x = if j == m - 1 {
            (n - 1) as f64
        } else {
            j as f64 * step
        };
        // slerp: the segment [lo, lo + 1] holding x; lerp6d: the authors' lo = int(x),
        // hi = min(lo + 1, n - 1) (at the end both are the last frame).
        let (lo, hi) = if slerp_mode {
            let lo = (x.floor() as usize).min(n - 2);
            (lo, lo + 1)
        } else {
            let lo = x as usize;
            (lo, (lo + 1).min(n - 1))
        };
        let w = x - lo as f64;
        let (a, b) = (&frames[lo], &frames[hi]);
        let lerp = |p: f64, q: f64, w: f64| {
            if slerp_mode {
                lerp(p, q, w)
            } else {
                authors(p, q, w)
            }
        };
        let extras = |p: &Option<[f64; HAT_EXTRAS_DIM]>,
                      q: &Option<[f64; HAT_EXTRAS_DIM]>|
         -> Option<[f64; HAT_EXTRAS_DIM]> {
            if p.is_none() && q.is_none() {
                return None;
            }
            let (p, q) = (
                p.unwrap_or([0.0; HAT_EXTRAS_DIM]),
                q.unwrap_or([0.0; HAT_EXTRAS_DIM]),
            );
            Some(std::array::from_fn(|k| lerp(p[k], q[k], w)))
        };
        let nearest = &frames[((x + 0.5).floor() as usize).min(n - 1)];
        out.push(Frame {
            t_ns: (alpha * lerp(a.t_ns as f64, b.t_ns as f64, w)).round() as i64,
            state: between(&a.state, &b.state, w, slerp_mode, &mut degenerate),
            action: between(&a.action, &b.action, w, slerp_mode, &mut degenerate),
            joint_pos: match (&a.joint_pos, &b.joint_pos) {
                (Some(p), Some(q)) if p.len() == q.len() => {
                    Some(p.iter().zip(q).map(|(p, q)| lerp(*p, *q, w)).collect())
                }
                _ => None,
            },
            image: nearest.image,
            state_hat_extras: extras(&a.state_hat_extras, &b.state_hat_extras),
            action_hat_extras: extras(&a.action_hat_extras, &b.action_hat_extras),
            hand_keypoints: match (&a.hand_keypoints, &b.hand_keypoints) {
                (Some(p), Some(q)) if p.len() == q.len() => {
                    Some(p.iter().zip(q).map(|(p, q)| lerp(*p, *q, w)).collect())
                }
                _ => None,
            },
        });
    }
    if degenerate > 0 {
        report.warnings.push(format!(
            "{degenerate} rotations could not be decoded: lerped instead"
        ));
    }
    report.count("frames_in", n as u64);
    report.count("frames_out", m as u64);
    meta.transforms.push(json!({"stage": "slow", "alpha": alpha, "mode": if slerp_mode { "slerp" } else { "lerp6d" }, "source_frames": n}));
    meta.digests.clear();
    hp_episode::finish_episode(out_dir, meta, &out).map_err(StageError::from_error)?;
    Ok(())
}
