//! From human-centric actions to the simulator's joint targets: the unified 54-D action
//! (wrist poses relative to the head, fingertips in the hand-base frame) onto the robot
//! of the world. Arms: the arm IK, solved to convergence and warm-started along the
//! rollout (`retarget`'s `exact` mode, with the settings `synth` records its robot
//! episodes with). Hands: this world's hands have one degree of freedom (closure, see
//! `kit::hand_q`), so each hand's closure is the one whose fingertips (in the tip
//! convention the episodes were ingested with) are nearest the action's, on a 0.01 grid.
//! The authors' controller (`retarget`'s `authors` mode) is not here yet.

use hp_core::geometry::rotation_from_rot6d;
use hp_core::ik::IkOptions;
use hp_core::kinematics::{H1_HEAD_POS_M, KinError, LinkPose, Side, TipConvention};
use hp_core::layout;
use nalgebra::Vector3;

use crate::kit::{Kit, full_q, ik_options};

/// Closure grid steps.
const STEPS: usize = 100;

pub struct ExactController<'k> {
    kit: &'k Kit,
    opts: IkOptions,
    q_arm: [Vec<f64>; 2],
    /// Per side, the fingertips (5 × xyz) at closure k / STEPS.
    tips: [Vec<[f64; 15]>; 2],
    /// Steps whose IK stopped farther than 1 cm from the action's wrist.
    pub unreachable_steps: usize,
    pub steps: usize,
}

impl<'k> ExactController<'k> {
    /// Warm-started from the arm joints of `q0` (a full configuration).
    pub fn new(kit: &'k Kit, q0: &[f64], tips: TipConvention) -> Result<Self, KinError> {
        let names = &kit.robot.model.q_names;
        let mut q_arm = [Vec::new(), Vec::new()];
        for (s, qa) in q_arm.iter_mut().enumerate() {
            for n in &kit.arms[s].names {
                let i = names
                    .iter()
                    .position(|x| x == n)
                    .ok_or_else(|| KinError::UnknownJoint(n.clone()))?;
                qa.push(q0[i]);
            }
        }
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
        Ok(ExactController {
            kit,
            opts: ik_options(kit),
            q_arm,
            tips: table,
            unreachable_steps: 0,
            steps: 0,
        })
    }

    /// The full joint target for one action. Non-finite actions keep the last arm
    /// solution (and count as unreachable).
    pub fn target(&mut self, u: &[f64; layout::DIM]) -> Result<Vec<f64>, KinError> {
        self.steps += 1;
        let head = Vector3::from(H1_HEAD_POS_M);
        let mut closure = [0.0; 2];
        let mut bad = false;
        for (s, side) in Side::BOTH.into_iter().enumerate() {
            let r = layout::wrist_rot6d(side);
            let p = layout::wrist_pos(side);
            let pos = Vector3::new(u[p.offset], u[p.offset + 1], u[p.offset + 2]) + head;
            match rotation_from_rot6d(&u[r.offset..r.offset + 6]) {
                Ok(rot) if pos.iter().all(|x| x.is_finite()) => {
                    let sol = self.kit.arms[s].solve(
                        &LinkPose::new(rot, pos),
                        Some(&self.q_arm[s]),
                        &self.opts,
                    );
                    match sol {
                        Ok(sol) => {
                            bad |= sol.position_residual_m > 0.01;
                            self.q_arm[s] = sol.q;
                        }
                        Err(_) => bad = true,
                    }
                }
                _ => bad = true,
            }
            let mut best = (f64::INFINITY, 0usize);
            for (k, t) in self.tips[s].iter().enumerate() {
                let mut e = 0.0;
                for f in 0..5 {
                    let fd = layout::fingertip(side, f);
                    for a in 0..3 {
                        e += (u[fd.offset + a] - t[3 * f + a]).powi(2);
                    }
                }
                if e < best.0 {
                    best = (e, k);
                }
            }
            closure[s] = best.1 as f64 / STEPS as f64;
        }
        if bad {
            self.unreachable_steps += 1;
        }
        full_q(self.kit, &self.q_arm, closure)
    }
}
