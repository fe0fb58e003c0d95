//! The offline metrics of one (policy, episode) pair and the interval of a success rate
//! (`schemas/hp.evaluate.v1.md` gives the definitions; `scripts/evaluate_reference.py`
//! is their numpy transcription).

use hp_core::geometry::{angle_between, rotation_from_rot6d};
use hp_core::kinematics::Side;
use hp_core::layout::{self, DIM};

/// A recorded hand whose closure varies less than this (m) over the episode has no
/// open/closed labels: its agreement is not scored.
pub const MIN_CLOSURE_RANGE_M: f64 = 0.005;

/// How open a hand is: the mean distance (m) of its five fingertips from the hand base
/// (the 54-D vector holds them in the hand-base frame).
pub fn closure_m(u: &[f64; DIM], side: Side) -> f64 {
    (0..5)
        .map(|k| {
            let f = layout::fingertip(side, k);
            (0..3).map(|a| u[f.offset + a].powi(2)).sum::<f64>().sqrt()
        })
        .sum::<f64>()
        / 5.0
}

/// Per hand, the open/closed threshold of an episode: the midpoint of its recorded
/// closure range, `None` when the range is under [`MIN_CLOSURE_RANGE_M`].
pub fn closure_thresholds(actions: &[[f64; DIM]]) -> [Option<f64>; 2] {
    let mut out = [None, None];
    for (s, side) in Side::BOTH.into_iter().enumerate() {
        let c: Vec<f64> = actions.iter().map(|a| closure_m(a, side)).collect();
        let lo = c.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = c.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if hi - lo >= MIN_CLOSURE_RANGE_M {
            out[s] = Some(0.5 * (lo + hi));
        }
    }
    out
}

/// The grasp the episode's truth gives: its frame, the hand, the wrist position in the
/// unified space.
#[derive(Clone, Copy, Debug)]
pub struct Grasp {
    pub frame: usize,
    pub side: Side,
    pub wrist_pos_m: [f64; 3],
}

/// Maps a 54-D action into the normalized space.
pub type Normalize<'a> = &'a dyn Fn(&[f64; DIM]) -> Vec<f32>;

/// One (policy, episode) pair's metrics (means over every compared step).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeMetrics {
    /// Replanning points the policy was queried at.
    pub points: u64,
    /// Predicted steps compared with a recorded action.
    pub steps: u64,
    /// Mean |prediction − action| over steps × 54 dimensions, raw units.
    pub l1: f64,
    /// The same in the normalized space (the checkpoint's action statistics).
    pub l1_norm: Option<f64>,
    /// Mean wrist position error, mm (steps × 2 wrists).
    pub wrist_pos_mm: f64,
    /// Mean wrist orientation error, degrees (steps × 2 wrists).
    pub wrist_rot_deg: f64,
    /// Mean fingertip error in the hand-base frame, mm (steps × 10 tips).
    pub tip_mm: f64,
    /// Fraction of (step, hand) pairs whose open/closed state agrees with the action.
    pub hand_agreement: Option<f64>,
    /// Predicted grasp-hand wrist at the grasp frame vs the true grasp point, mm.
    pub goal_mm: Option<f64>,
    /// Whether the predicted grasp hand is closed at the grasp frame.
    pub grasp_closed: Option<bool>,
    /// `goal_mm ≤ success_mm`, and the hand closed where that is scored.
    pub success: Option<bool>,
}

/// The angle between two rot6d rotations (degrees); NaN when one is degenerate.
fn rot_err_deg(a: &[f64], b: &[f64]) -> f64 {
    match (rotation_from_rot6d(a), rotation_from_rot6d(b)) {
        (Ok(a), Ok(b)) => angle_between(&a, &b).to_degrees(),
        _ => f64::NAN,
    }
}

fn dist_mm(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
        * 1e3
}

/// The metrics of `chunks` (one per replanning point: `(t, predicted actions)`) against
/// the recorded `actions`; `normalize` maps a 54-D action into the normalized space.
pub fn score(
    actions: &[[f64; DIM]],
    chunks: &[(usize, Vec<[f64; DIM]>)],
    normalize: Option<Normalize<'_>>,
    grasp: Option<&Grasp>,
    success_mm: f64,
) -> EpisodeMetrics {
    let thr = closure_thresholds(actions);
    let mut m = EpisodeMetrics {
        points: chunks.len() as u64,
        ..EpisodeMetrics::default()
    };
    let (mut l1, mut l1n, mut pos, mut rot, mut tip) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut agree, mut scored) = (0u64, 0u64);
    let (mut rot_n, mut steps) = (0u64, 0u64);
    for (t, chunk) in chunks {
        for (k, p) in chunk.iter().enumerate() {
            let Some(a) = actions.get(t + k) else { break };
            steps += 1;
            l1 += p.iter().zip(a).map(|(x, y)| (x - y).abs()).sum::<f64>() / DIM as f64;
            if let Some(f) = normalize {
                let (pn, an) = (f(p), f(a));
                l1n += pn
                    .iter()
                    .zip(&an)
                    .map(|(x, y)| f64::from((x - y).abs()))
                    .sum::<f64>()
                    / DIM as f64;
            }
            for (s, side) in Side::BOTH.into_iter().enumerate() {
                let wp = layout::wrist_pos(side);
                let wr = layout::wrist_rot6d(side);
                pos += dist_mm(&p[wp.offset..wp.offset + 3], &a[wp.offset..wp.offset + 3]);
                let r = rot_err_deg(&p[wr.offset..wr.offset + 6], &a[wr.offset..wr.offset + 6]);
                if r.is_finite() {
                    rot += r;
                    rot_n += 1;
                }
                for f in 0..5 {
                    let o = layout::fingertip(side, f).offset;
                    tip += dist_mm(&p[o..o + 3], &a[o..o + 3]);
                }
                if let Some(th) = thr[s] {
                    scored += 1;
                    agree += ((closure_m(p, side) < th) == (closure_m(a, side) < th)) as u64;
                }
            }
        }
    }
    m.steps = steps;
    if steps > 0 {
        let n = steps as f64;
        m.l1 = l1 / n;
        m.l1_norm = normalize.map(|_| l1n / n);
        m.wrist_pos_mm = pos / (2.0 * n);
        m.wrist_rot_deg = if rot_n > 0 {
            rot / rot_n as f64
        } else {
            f64::NAN
        };
        m.tip_mm = tip / (10.0 * n);
    }
    m.hand_agreement = (scored > 0).then(|| agree as f64 / scored as f64);
    if let Some(g) = grasp {
        // The prediction that covers the grasp frame: the last point at or before it
        // whose chunk reaches it.
        let cover = chunks
            .iter()
            .filter(|(t, c)| *t <= g.frame && g.frame - t < c.len())
            .max_by_key(|(t, _)| *t);
        if let Some((t, c)) = cover {
            let p = &c[g.frame - t];
            let wp = layout::wrist_pos(g.side);
            let goal = dist_mm(&p[wp.offset..wp.offset + 3], &g.wrist_pos_m);
            m.goal_mm = Some(goal);
            let s = Side::BOTH.iter().position(|x| *x == g.side).unwrap_or(1);
            m.grasp_closed = thr[s].map(|th| closure_m(p, g.side) < th);
            m.success = Some(goal <= success_mm && m.grasp_closed.unwrap_or(true));
        }
    }
    m
}

/// The 95 % Wilson score interval of `k` successes in `n` trials (z = 1.959964).
pub fn wilson(k: u64, n: u64) -> Option<(f64, f64)> {
    if n == 0 {
        return None;
    }
    let z = 1.959_963_984_540_054_f64;
    let (n, p) = (n as f64, k as f64 / n as f64);
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / (1.0 + z2 / n);
    Some(((centre - half).max(0.0), (centre + half).min(1.0)))
}
