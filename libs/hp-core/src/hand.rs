//! Inspire hand retargeting: human hand landmarks → the hand's 6 actuated joints, by HAT's
//! vector objective (`hat-reference.md` §5.2).
//!
//! Seven vectors (hand base → the five tips, scales 1.1 ×4 and 1.2; thumb tip → index and
//! middle tips at 1.0), the human's taken from the 25 WebXR landmarks in the hand-base frame.
//! DexPilot projection on the two thumb vectors: a human distance ≤ 0.03 m (left) or
//! ≤ 0.015 m (right) sets the target to 1e-4 (each component) with weight 200. The objective
//! is `E(q) = mean_i w_i · SmoothL1_β(‖v_robot,i(q) − t_i‖)` (β = 0.02), the mimic joints
//! (thumb intermediate 1.6×, distal 2.4× the proximal pitch, each finger's intermediate 1×
//! its proximal) follow their parents through the URDF's `<mimic>`, the URDF bounds hold.
//!
//! The solver is ours: iteratively reweighted Gauss–Newton (the Smooth-L1 as weighted
//! least squares of the 21 residual components, exact for the quadratic part), finite-
//! difference Jacobians (6 joints), an active set for the bounds (a joint at a bound whose
//! gradient pushes outward is held), damping raised until a step decreases the objective,
//! every iterate projected into the bounds. Why not SLSQP (the authors' nlopt): the problem
//! is 6 box-bounded unknowns with a smooth least-squares-like cost, where Gauss–Newton
//! converges in a few iterations without a QP subproblem; the box is the only constraint.
//! The authors' regulariser toward the last solution is theirs too: 2·4e-3·(q − q_last) is
//! added to the gradient (and 2·4e-3·I to the Gauss–Newton matrix) only, so it shapes each
//! step while a step is accepted on `E` alone, as their SLSQP's line search does. (Minimised
//! as a true term 4e-3·‖q − q_last‖² it pulls harder: 1.2 % above dex_retargeting's `E` on
//! one fixture frame.) Restarts from the mid-range and the open hand replace the warm-started
//! solution only when they lower `E` by more than 1 %, so the trajectory stays continuous
//! unless the warm start is stuck in a clearly worse basin. Last, the chosen solution is
//! polished on `E` alone (no regulariser) from where it stands: the regularised descent
//! stops where `∇E + 2·4e-3·(q − q_last)` vanishes, up to 0.2 % above dex_retargeting's `E`
//! and 0.4 % worse at the fingertips on some frames of the fixture; polished, `E` is at or
//! below dex's on every fixture frame and the tip errors at or below its p50 / p95.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::kinematics::{KinError, Robot, Side};
use crate::layout;

/// Landmarks per hand (WebXR order; tips at 4, 9, 14, 19, 24).
pub const LANDMARKS: usize = 25;

/// A robot end of a vector: the hand base or finger tip k (thumb, index, middle, ring, pinky).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum End {
    Base,
    Tip(usize),
}

/// One target vector: robot origin → task, human landmark origin → task, scale, and
/// whether the DexPilot projection applies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VectorSpec {
    pub robot: (End, End),
    pub human: (usize, usize),
    pub scale: f64,
    pub dexpilot: bool,
}

/// HAT's seven vectors (`configs/h1_inspire_sim.yml`).
pub const VECTORS: [VectorSpec; 7] = [
    VectorSpec {
        robot: (End::Base, End::Tip(0)),
        human: (0, 4),
        scale: 1.1,
        dexpilot: false,
    },
    VectorSpec {
        robot: (End::Base, End::Tip(1)),
        human: (0, 9),
        scale: 1.1,
        dexpilot: false,
    },
    VectorSpec {
        robot: (End::Base, End::Tip(2)),
        human: (0, 14),
        scale: 1.1,
        dexpilot: false,
    },
    VectorSpec {
        robot: (End::Base, End::Tip(3)),
        human: (0, 19),
        scale: 1.1,
        dexpilot: false,
    },
    VectorSpec {
        robot: (End::Base, End::Tip(4)),
        human: (0, 24),
        scale: 1.2,
        dexpilot: false,
    },
    VectorSpec {
        robot: (End::Tip(0), End::Tip(1)),
        human: (4, 9),
        scale: 1.0,
        dexpilot: true,
    },
    VectorSpec {
        robot: (End::Tip(0), End::Tip(2)),
        human: (4, 14),
        scale: 1.0,
        dexpilot: true,
    },
];

#[derive(Clone, Debug, PartialEq)]
pub struct HandOptions {
    pub beta: f64,
    /// DexPilot: human thumb-vector length at or below which the target collapses.
    pub projection_threshold_m: f64,
    pub projected_target: f64,
    pub projected_weight: f64,
    /// Weight of ‖q − q_last‖² (the authors' gradient-only 2·4e-3·(q − q_last)).
    pub regularizer: f64,
    pub max_iterations: usize,
    /// Also solve from the mid-range and the open hand; keep the best.
    pub restarts: bool,
}

impl HandOptions {
    /// The authors' settings for `side` (projection 0.03 m left, 0.015 m right).
    pub fn for_side(side: Side) -> HandOptions {
        HandOptions {
            beta: 0.02,
            projection_threshold_m: if side == Side::Left { 0.03 } else { 0.015 },
            projected_target: 1e-4,
            projected_weight: 200.0,
            regularizer: 4e-3,
            max_iterations: 100,
            restarts: true,
        }
    }
}

/// The targets of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Targets {
    pub t: [Vector3<f64>; 7],
    pub w: [f64; 7],
    pub projected: [bool; 7],
    /// The unprojected, scaled human vectors `s_i·v_h,i` (the fingertip errors' reference).
    pub scaled: [Vector3<f64>; 7],
}

#[derive(Clone, Debug, PartialEq)]
pub struct HandSolution {
    /// The 6 actuated joints in [`layout::HAND_ORDER`].
    pub q: [f64; 6],
    /// `E(q)` (without the regulariser).
    pub objective: f64,
    /// ‖v_robot,i − s_i·v_human,i‖ for the five base → tip vectors, mm.
    pub tip_err_mm: [f64; 5],
    pub projected: [bool; 7],
    pub iterations: usize,
    /// Joints at a bound.
    pub at_limit: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum HandError {
    #[error(transparent)]
    Kinematics(#[from] KinError),
    #[error("landmark {index} is not finite")]
    NonFinite { index: usize },
    #[error("expected {expected} landmark values, found {found}")]
    WrongLength { expected: usize, found: usize },
}

/// One Inspire hand of a robot.
pub struct HandRetargeter {
    pub side: Side,
    robot: Robot,
    q_index: [usize; 6],
    pub bounds: [(f64, f64); 6],
    base: String,
    tips: [String; 5],
    /// The joints from the root to the hand base and the tips ([`Model::joints_above`]).
    fk_joints: Vec<usize>,
}

type Vec6 = SVector<f64, 6>;
type Mat6 = SMatrix<f64, 6, 6>;

fn smooth_l1(d: f64, beta: f64) -> f64 {
    if d < beta {
        0.5 * d * d / beta
    } else {
        d - 0.5 * beta
    }
}

impl HandRetargeter {
    pub fn new(robot: &Robot, side: Side) -> Result<HandRetargeter, HandError> {
        let idx = robot.hand_joints(side)?;
        let mut q_index = [0; 6];
        let mut bounds = [(0.0, 0.0); 6];
        for (k, &i) in idx.iter().enumerate() {
            q_index[k] = i;
            bounds[k] = robot.model.limits[i];
        }
        let tips: [String; 5] = std::array::from_fn(|k| robot.tip_frame(side, k));
        let base = robot.hand_base(side);
        let mut frames: Vec<&str> = tips.iter().map(String::as_str).collect();
        frames.push(&base);
        let fk_joints = robot.model.joints_above(&frames)?;
        Ok(HandRetargeter {
            side,
            robot: robot.clone(),
            q_index,
            bounds,
            fk_joints,
            base,
            tips,
        })
    }

    /// The middle of each joint's range (the authors' and dex_retargeting's first guess).
    pub fn mid_range(&self) -> [f64; 6] {
        std::array::from_fn(|k| 0.5 * (self.bounds[k].0 + self.bounds[k].1))
    }

    /// The five tips in the hand-base frame for actuated joints `x` (mimic applied).
    pub fn tips(&self, x: &[f64; 6]) -> Result<[Vector3<f64>; 5], HandError> {
        let m = &self.robot.model;
        let mut q = vec![0.0; m.nq()];
        for (k, &i) in self.q_index.iter().enumerate() {
            q[i] = x[k];
        }
        m.apply_mimic(&mut q);
        let poses = m.link_poses_along(&q, &self.fk_joints)?;
        let base = m.frame_pose(&poses, &self.base)?;
        let rt: Matrix3<f64> = base.rotation.matrix().transpose();
        let mut out = [Vector3::zeros(); 5];
        for (k, o) in out.iter_mut().enumerate() {
            let tip = m.frame_pose(&poses, &self.tips[k])?;
            *o = rt * (tip.translation_m - base.translation_m);
        }
        Ok(out)
    }

    /// The seven robot vectors at `x`.
    pub fn robot_vectors(&self, x: &[f64; 6]) -> Result<[Vector3<f64>; 7], HandError> {
        let tips = self.tips(x)?;
        let at = |e: End| match e {
            End::Base => Vector3::zeros(),
            End::Tip(k) => tips[k],
        };
        Ok(std::array::from_fn(|i| {
            at(VECTORS[i].robot.1) - at(VECTORS[i].robot.0)
        }))
    }

    /// A frame's targets from 25 landmarks (xyz, hand-base frame, metres).
    pub fn targets(&self, landmarks: &[f64], opts: &HandOptions) -> Result<Targets, HandError> {
        if landmarks.len() != 3 * LANDMARKS {
            return Err(HandError::WrongLength {
                expected: 3 * LANDMARKS,
                found: landmarks.len(),
            });
        }
        if let Some(i) = landmarks.iter().position(|v| !v.is_finite()) {
            return Err(HandError::NonFinite { index: i / 3 });
        }
        let lm =
            |j: usize| Vector3::new(landmarks[3 * j], landmarks[3 * j + 1], landmarks[3 * j + 2]);
        let mut t = [Vector3::zeros(); 7];
        let mut w = [1.0; 7];
        let mut projected = [false; 7];
        let mut scaled = [Vector3::zeros(); 7];
        for (i, v) in VECTORS.iter().enumerate() {
            let h = lm(v.human.1) - lm(v.human.0);
            scaled[i] = h * v.scale;
            if v.dexpilot && h.norm() <= opts.projection_threshold_m {
                t[i] = Vector3::repeat(opts.projected_target);
                w[i] = opts.projected_weight;
                projected[i] = true;
            } else {
                t[i] = scaled[i];
            }
        }
        Ok(Targets {
            t,
            w,
            projected,
            scaled,
        })
    }

    /// `E(x)` for `targets`.
    pub fn objective(
        &self,
        x: &[f64; 6],
        tg: &Targets,
        opts: &HandOptions,
    ) -> Result<f64, HandError> {
        let v = self.robot_vectors(x)?;
        Ok((0..7)
            .map(|i| tg.w[i] * smooth_l1((v[i] - tg.t[i]).norm(), opts.beta))
            .sum::<f64>()
            / 7.0)
    }

    fn clamp(&self, x: &mut [f64; 6]) {
        for (k, v) in x.iter_mut().enumerate() {
            *v = v.clamp(self.bounds[k].0, self.bounds[k].1);
        }
    }

    /// Descend `E` from `start`, the regulariser toward `last` in the step only.
    fn descend(
        &self,
        start: [f64; 6],
        last: &[f64; 6],
        tg: &Targets,
        opts: &HandOptions,
    ) -> Result<([f64; 6], usize), HandError> {
        let mut x = start;
        self.clamp(&mut x);
        let mut f = self.objective(&x, tg, opts)?;
        let mut damping = 1e-6;
        let mut it = 0;
        while it < opts.max_iterations {
            it += 1;
            let v = self.robot_vectors(&x)?;
            // Forward-difference Jacobians of the seven vectors.
            let h = 1e-7;
            let mut jac = [[Vector3::zeros(); 6]; 7];
            for k in 0..6 {
                let mut xp = x;
                let step = if x[k] + h > self.bounds[k].1 { -h } else { h };
                xp[k] += step;
                let vp = self.robot_vectors(&xp)?;
                for i in 0..7 {
                    jac[i][k] = (vp[i] - v[i]) / step;
                }
            }
            let mut g = Vec6::zeros();
            let mut hess = Mat6::zeros();
            for i in 0..7 {
                let r = v[i] - tg.t[i];
                let d = r.norm();
                let c = tg.w[i] / 7.0
                    * if d < opts.beta {
                        1.0 / opts.beta
                    } else {
                        1.0 / d.max(1e-12)
                    };
                for a in 0..6 {
                    g[a] += c * jac[i][a].dot(&r);
                    for b in 0..6 {
                        hess[(a, b)] += c * jac[i][a].dot(&jac[i][b]);
                    }
                }
            }
            for a in 0..6 {
                g[a] += 2.0 * opts.regularizer * (x[a] - last[a]);
                hess[(a, a)] += 2.0 * opts.regularizer;
            }
            // Active set: a joint at a bound whose descent direction leaves the box is held.
            let free: Vec<usize> = (0..6)
                .filter(|&a| {
                    let (lo, hi) = self.bounds[a];
                    !((x[a] <= lo && g[a] > 0.0) || (x[a] >= hi && g[a] < 0.0))
                })
                .collect();
            if free.is_empty() || free.iter().all(|&a| g[a].abs() < 1e-12) {
                break;
            }
            let mut improved = false;
            for _ in 0..30 {
                let n = free.len();
                let mut hf = nalgebra::DMatrix::<f64>::zeros(n, n);
                let mut gf = nalgebra::DVector::<f64>::zeros(n);
                for (p, &a) in free.iter().enumerate() {
                    gf[p] = g[a];
                    for (q, &b) in free.iter().enumerate() {
                        hf[(p, q)] = hess[(a, b)];
                    }
                    hf[(p, p)] += damping * (1.0 + hess[(a, a)]);
                }
                let Some(step) = hf.cholesky().map(|c| c.solve(&(-gf))) else {
                    damping *= 10.0;
                    continue;
                };
                let mut xn = x;
                for (p, &a) in free.iter().enumerate() {
                    xn[a] += step[p];
                }
                self.clamp(&mut xn);
                let fn_ = self.objective(&xn, tg, opts)?;
                if fn_ < f {
                    let gain = f - fn_;
                    x = xn;
                    f = fn_;
                    damping = (damping / 10.0).max(1e-9);
                    improved = gain > 1e-13;
                    break;
                }
                damping *= 10.0;
            }
            if !improved {
                break;
            }
        }
        Ok((x, it))
    }

    /// Solve one frame: warm-started from `last` (else the mid-range), with restarts.
    pub fn solve(
        &self,
        landmarks: &[f64],
        last: Option<&[f64; 6]>,
        opts: &HandOptions,
    ) -> Result<HandSolution, HandError> {
        let tg = self.targets(landmarks, opts)?;
        let mid = self.mid_range();
        let anchor = last.copied().unwrap_or(mid);
        let mut starts = vec![anchor];
        if opts.restarts {
            starts.push(mid);
            starts.push(std::array::from_fn(|k| self.bounds[k].0));
        }
        let mut best: Option<([f64; 6], f64)> = None;
        let mut iterations = 0;
        for s in starts {
            let (x, it) = self.descend(s, &anchor, &tg, opts)?;
            iterations += it;
            let f = self.objective(&x, &tg, opts)?;
            // The warm start (first) stays unless a restart is clearly better.
            if best.as_ref().is_none_or(|b| f < 0.99 * b.1) {
                best = Some((x, f));
            }
        }
        let (x, _) = best.expect("at least one start");
        // The regulariser has shaped the path; the solution is where `E` itself stops
        // decreasing, nearest that path (the same basin, so the trajectory stays smooth).
        let polish = HandOptions {
            regularizer: 0.0,
            ..opts.clone()
        };
        let (x, it) = self.descend(x, &x, &tg, &polish)?;
        iterations += it;
        let mut s = self.evaluate_targets(&tg, x, opts)?;
        s.iterations = iterations;
        Ok(s)
    }

    /// The objective, fingertip errors and limits at given joints `x` (e.g. after the
    /// authors' output low-pass).
    pub fn evaluate(
        &self,
        landmarks: &[f64],
        x: [f64; 6],
        opts: &HandOptions,
    ) -> Result<HandSolution, HandError> {
        let tg = self.targets(landmarks, opts)?;
        self.evaluate_targets(&tg, x, opts)
    }

    fn evaluate_targets(
        &self,
        tg: &Targets,
        x: [f64; 6],
        opts: &HandOptions,
    ) -> Result<HandSolution, HandError> {
        let v = self.robot_vectors(&x)?;
        let tip_err_mm = std::array::from_fn(|i| (v[i] - tg.scaled[i]).norm() * 1000.0);
        let at_limit = (0..6)
            .filter(|&k| x[k] <= self.bounds[k].0 + 1e-9 || x[k] >= self.bounds[k].1 - 1e-9)
            .count();
        Ok(HandSolution {
            q: x,
            objective: self.objective(&x, tg, opts)?,
            tip_err_mm,
            projected: tg.projected,
            iterations: 0,
            at_limit,
        })
    }
}

/// The 6 actuated hand joints' names of `side`, in the solution's order.
pub fn joint_names(side: Side) -> [String; 6] {
    std::array::from_fn(|k| format!("{}_{}_joint", side.prefix(), layout::HAND_ORDER[k]))
}
