//! From human-centric actions to the simulator's joint targets: the unified 54-D action
//! (wrist poses relative to the head, fingertips in the hand-base frame) onto the robot
//! of the world, by one of two controllers (`Controller`):
//! - `exact` (`ExactController`): the arm IK solved to convergence and warm-started along
//!   the rollout (`retarget`'s `exact` mode, with the settings `synth` records its robot
//!   episodes with);
//! - `authors` (`AuthorsController`): their deployment controller (`retarget`'s `authors`
//!   mode, `hp_core::ik::AuthorsArm`: wrist filter, one pink step, output low-pass) at
//!   their 60 Hz, so `AUTHORS_HZ × dt` ticks per simulator step on the step's action; the
//!   fingertips through their `LPFilter(0.5)` each tick.
//!
//! Hands: this world's hands have one degree of freedom (closure, see `kit::hand_q`), so
//! each hand's closure is the one whose fingertips (in the tip convention the episodes
//! were ingested with) are nearest the action's, on a 0.01 grid; the authors' controller
//! low-passes it by 0.5 per tick as their hand output.

use hp_core::filters::LowPass;
use hp_core::ik::{AuthorsArm, IkError, IkOptions};
use hp_core::kinematics::{KinError, Side, TipConvention};
use hp_core::layout;

use crate::kit::{Kit, full_q, ik_options};

/// Closure grid steps.
const STEPS: usize = 100;

/// The authors' control rate (Hz), `hat-reference.md` §5.
pub const AUTHORS_HZ: f64 = 60.0;

/// A step counts as unreachable when the controller's wrist ends farther than this from
/// the action's: `exact` after solving to convergence, `authors` after its ticks (where it
/// also includes the lag of a low-passed controller behind a moving target).
pub const EXACT_UNREACHABLE_M: f64 = 0.01;
pub const AUTHORS_UNREACHABLE_M: f64 = 0.05;

/// Why a controller could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    #[error("controller `{0}` (want exact or authors)")]
    Unknown(String),
    #[error(transparent)]
    Kinematics(#[from] KinError),
    #[error("authors controller: {0}")]
    Ik(#[from] IkError),
}

/// Actions in, joint targets out, with the count of steps whose wrist target was missed.
pub trait Controller {
    /// The full joint target for one action (one simulator step). Non-finite or degenerate
    /// actions keep the last arm joints (and count as unreachable).
    fn target(&mut self, u: &[f64; layout::DIM]) -> Result<Vec<f64>, KinError>;
    /// (steps, unreachable steps) so far.
    fn counts(&self) -> (usize, usize);
}

/// The named controller, starting at the full configuration `q0`; `dt_s` the simulator's
/// step.
pub fn controller<'k>(
    name: &str,
    kit: &'k Kit,
    q0: &[f64],
    tips: TipConvention,
    dt_s: f64,
) -> Result<Box<dyn Controller + 'k>, ControlError> {
    match name {
        "exact" => Ok(Box::new(ExactController::new(kit, q0, tips)?)),
        "authors" => Ok(Box::new(AuthorsController::new(kit, q0, tips, dt_s)?)),
        other => Err(ControlError::Unknown(other.to_string())),
    }
}

/// Per side, the fingertips (5 × xyz, hand-base frame) at closure k / STEPS.
struct ClosureFit {
    tips: [Vec<[f64; 15]>; 2],
}

impl ClosureFit {
    fn new(kit: &Kit, tips: TipConvention) -> Result<Self, KinError> {
        let mut table = [Vec::new(), Vec::new()];
        for k in 0..=STEPS {
            let c = k as f64 / STEPS as f64;
            let q = full_q(kit, &kit.rest_q, [c, c])?;
            let u = kit
                .robot
                .unified_state(&q, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0], tips)?;
            for (s, side) in Side::BOTH.into_iter().enumerate() {
                let mut t = [0.0; 15];
                for f in 0..5 {
                    let fd = layout::fingertip(side, f);
                    t[3 * f..3 * f + 3].copy_from_slice(&u[fd.offset..fd.offset + 3]);
                }
                table[s].push(t);
            }
        }
        Ok(ClosureFit { tips: table })
    }

    /// The closure whose fingertips are nearest `tips` (5 × xyz) on side `s`.
    fn closure(&self, s: usize, tips: &[f64]) -> f64 {
        let mut best = (f64::INFINITY, 0usize);
        for (k, t) in self.tips[s].iter().enumerate() {
            let e: f64 = t.iter().zip(tips).map(|(a, b)| (a - b).powi(2)).sum();
            if e < best.0 {
                best = (e, k);
            }
        }
        best.1 as f64 / STEPS as f64
    }
}

/// The action's fingertips of side `s` (5 × xyz).
fn action_tips(u: &[f64; layout::DIM], side: Side) -> [f64; 15] {
    let mut t = [0.0; 15];
    for f in 0..5 {
        let fd = layout::fingertip(side, f);
        t[3 * f..3 * f + 3].copy_from_slice(&u[fd.offset..fd.offset + 3]);
    }
    t
}

/// The arm joints of each side in a full configuration.
fn arm_joints(kit: &Kit, q: &[f64]) -> Result<[Vec<f64>; 2], KinError> {
    let names = &kit.robot.model.q_names;
    let mut q_arm = [Vec::new(), Vec::new()];
    for (s, qa) in q_arm.iter_mut().enumerate() {
        for n in &kit.arms[s].names {
            let i = names
                .iter()
                .position(|x| x == n)
                .ok_or_else(|| KinError::UnknownJoint(n.clone()))?;
            qa.push(q.get(i).copied().unwrap_or(0.0));
        }
    }
    Ok(q_arm)
}

pub struct ExactController<'k> {
    kit: &'k Kit,
    opts: IkOptions,
    q_arm: [Vec<f64>; 2],
    fit: ClosureFit,
    /// Steps whose IK stopped farther than `EXACT_UNREACHABLE_M` from the action's wrist.
    pub unreachable_steps: usize,
    pub steps: usize,
}

impl<'k> ExactController<'k> {
    /// Warm-started from the arm joints of `q0` (a full configuration).
    pub fn new(kit: &'k Kit, q0: &[f64], tips: TipConvention) -> Result<Self, KinError> {
        Ok(ExactController {
            kit,
            opts: ik_options(kit),
            q_arm: arm_joints(kit, q0)?,
            fit: ClosureFit::new(kit, tips)?,
            unreachable_steps: 0,
            steps: 0,
        })
    }
}

impl Controller for ExactController<'_> {
    fn target(&mut self, u: &[f64; layout::DIM]) -> Result<Vec<f64>, KinError> {
        self.steps += 1;
        let mut closure = [0.0; 2];
        let mut bad = false;
        for (s, side) in Side::BOTH.into_iter().enumerate() {
            let arm = &self.kit.arms[s];
            match arm.target_from_unified(u) {
                Ok(t) => match arm.solve(&t, Some(&self.q_arm[s]), &self.opts) {
                    Ok(sol) => {
                        bad |= sol.position_residual_m > EXACT_UNREACHABLE_M;
                        self.q_arm[s] = sol.q;
                    }
                    Err(_) => bad = true,
                },
                Err(_) => bad = true,
            }
            closure[s] = self.fit.closure(s, &action_tips(u, side));
        }
        if bad {
            self.unreachable_steps += 1;
        }
        full_q(self.kit, &self.q_arm, closure)
    }

    fn counts(&self) -> (usize, usize) {
        (self.steps, self.unreachable_steps)
    }
}

pub struct AuthorsController<'k> {
    kit: &'k Kit,
    arms: [AuthorsArm; 2],
    tip_filter: [LowPass; 2],
    closure: [f64; 2],
    fit: ClosureFit,
    ticks: usize,
    pub unreachable_steps: usize,
    pub steps: usize,
}

impl<'k> AuthorsController<'k> {
    /// Starting at `q0` (the robot's configuration when the rollout begins), with
    /// `round(AUTHORS_HZ × dt_s)` ticks (at least one) per simulator step.
    pub fn new(kit: &'k Kit, q0: &[f64], tips: TipConvention, dt_s: f64) -> Result<Self, KinError> {
        let qa = arm_joints(kit, q0)?;
        let arm = |s: usize| {
            AuthorsArm::new(&kit.arms[s], &qa[s])
                .map_err(|e| KinError::Model(format!("authors controller: {e}")))
        };
        let fit = ClosureFit::new(kit, tips)?;
        // The closures of q0: its fingertips fitted.
        let u0 = kit
            .robot
            .unified_state(q0, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0], tips)?;
        let closure = [
            fit.closure(0, &action_tips(&u0, Side::Left)),
            fit.closure(1, &action_tips(&u0, Side::Right)),
        ];
        Ok(AuthorsController {
            kit,
            arms: [arm(0)?, arm(1)?],
            tip_filter: [LowPass::new(0.5), LowPass::new(0.5)],
            closure,
            fit,
            ticks: ((AUTHORS_HZ * dt_s).round() as usize).max(1),
            unreachable_steps: 0,
            steps: 0,
        })
    }
}

impl Controller for AuthorsController<'_> {
    fn target(&mut self, u: &[f64; layout::DIM]) -> Result<Vec<f64>, KinError> {
        self.steps += 1;
        let mut bad = false;
        for (s, side) in Side::BOTH.into_iter().enumerate() {
            let arm = &self.kit.arms[s];
            let target = arm.target_from_unified(u).ok();
            let raw = action_tips(u, side);
            let finite = raw.iter().all(|v| v.is_finite());
            for _ in 0..self.ticks {
                if let Some(t) = &target
                    && self.arms[s].step(arm, t).is_err()
                {
                    bad = true;
                }
                if finite {
                    let tips = self.tip_filter[s].next(&raw);
                    let c = self.fit.closure(s, &tips);
                    self.closure[s] += 0.5 * (c - self.closure[s]);
                }
            }
            match &target {
                Some(t) => {
                    let end = arm.fk(&self.arms[s].q);
                    bad |= (end.translation_m - t.translation_m).norm() > AUTHORS_UNREACHABLE_M;
                }
                None => bad = true,
            }
        }
        if bad {
            self.unreachable_steps += 1;
        }
        let q_arm = [self.arms[0].q.clone(), self.arms[1].q.clone()];
        full_q(self.kit, &q_arm, self.closure)
    }

    fn counts(&self) -> (usize, usize) {
        (self.steps, self.unreachable_steps)
    }
}
