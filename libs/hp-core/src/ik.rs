//! Inverse kinematics for one arm to a hand-base pose target.
//!
//! Damped, weighted least squares (Levenberg–Marquardt) on the arm's joints with the
//! rest of the robot locked: position and orientation errors weighted 10 : 1 as the
//! authors' IK (pink `FrameTask` costs), a small posture term toward a neutral pose and
//! adaptive damping; every step is projected into the joint limits, so no solution ever
//! leaves them. Warm-start from the previous solution along a trajectory. On the 5-DoF H1
//! arm the orientation is only partly reachable: the solver converges to the weighted
//! optimum and reports the residual.

use nalgebra::{Rotation3, Unit, Vector3};

use crate::geometry::{GeomError, Pose, frame, rotation_from_rot6d};
use crate::kinematics::{H1_HEAD_POS_M, KinError, LinkPose, LocalPose, Robot, Side, joint_motion};
use crate::layout;

const MAX_DOF: usize = 7;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error(transparent)]
    Kinematics(#[from] KinError),
    #[error(transparent)]
    Geometry(#[from] GeomError),
    #[error("the target is not finite")]
    NonFiniteTarget,
    #[error("initial guess: expected {expected} arm joint values, found {found}")]
    WrongLength { expected: usize, found: usize },
    #[error("initial guess for `{joint}` is not finite")]
    NonFinite { joint: String },
}

/// Solver settings (defaults follow the authors' task costs).
#[derive(Clone, Debug)]
pub struct IkOptions {
    pub position_weight: f64,
    pub orientation_weight: f64,
    pub posture_weight: f64,
    pub max_iterations: usize,
    pub position_tolerance_m: f64,
    pub orientation_tolerance_rad: f64,
    /// Restart from a spread of seeds when a start stalls away from the target.
    pub restarts: bool,
}

impl IkOptions {
    /// Defaults for an arm with `dof` joints: 100 iterations for 6+ DoF; under-actuated
    /// arms (the 5-DoF H1) get 1,000, since their weighted cost has more local minima
    /// (a shoulder-yaw/wrist-roll flip by π) and need more restarts.
    pub fn for_dof(dof: usize) -> IkOptions {
        IkOptions {
            max_iterations: if dof >= 6 { 100 } else { 1000 },
            ..IkOptions::default()
        }
    }
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            position_weight: 10.0,
            orientation_weight: 1.0,
            posture_weight: 1e-6,
            max_iterations: 100,
            position_tolerance_m: 1e-5,
            orientation_tolerance_rad: 1e-4,
            restarts: true,
        }
    }
}

/// The authors' arm controller (pink) settings, `hat-reference.md` §5.1.
#[derive(Clone, Debug, PartialEq)]
pub struct PinkOptions {
    pub position_cost: f64,
    pub orientation_cost: f64,
    pub lm_damping: f64,
    pub gain: f64,
    pub posture_cost: f64,
    /// The posture target (arm joints); empty = 0.
    pub posture: Vec<f64>,
    pub damping_cost: f64,
    /// pink's `solve_ik(damping = 1e-12)`.
    pub tikhonov: f64,
    /// `ConfigurationLimit(config_limit_gain = 0.5)`: each step covers at most this share of
    /// the distance to a limit.
    pub limit_gain: f64,
    pub dt: f64,
}

impl Default for PinkOptions {
    fn default() -> Self {
        PinkOptions {
            position_cost: 10.0,
            orientation_cost: 1.0,
            lm_damping: 1e-2,
            gain: 0.5,
            posture_cost: 1e-3,
            posture: Vec::new(),
            damping_cost: 0.1,
            tikhonov: 1e-12,
            limit_gain: 0.5,
            dt: 1.0 / 60.0,
        }
    }
}

/// `min ½xᵀHx + cᵀx` subject to `lo ≤ x ≤ hi` (H symmetric positive definite, small n), by
/// a primal active set: solve the free joints with the others at their bounds, pin the
/// free ones that leave the box, release the pinned ones whose multiplier has the wrong
/// sign; at most a few passes for 7 joints.
pub fn box_qp(
    h: &nalgebra::DMatrix<f64>,
    c: &nalgebra::DVector<f64>,
    lo: &[f64],
    hi: &[f64],
) -> Vec<f64> {
    let n = c.len();
    // 0 free, -1 at lo, +1 at hi.
    let mut state = vec![0i8; n];
    let mut x = vec![0.0; n];
    for _ in 0..4 * n + 4 {
        let free: Vec<usize> = (0..n).filter(|&i| state[i] == 0).collect();
        for i in 0..n {
            x[i] = match state[i] {
                -1 => lo[i],
                1 => hi[i],
                _ => x[i],
            };
        }
        if !free.is_empty() {
            let m = free.len();
            let mut hf = nalgebra::DMatrix::<f64>::zeros(m, m);
            let mut rhs = nalgebra::DVector::<f64>::zeros(m);
            for (p, &i) in free.iter().enumerate() {
                rhs[p] = -c[i];
                for j in 0..n {
                    if state[j] != 0 {
                        rhs[p] -= h[(i, j)] * x[j];
                    }
                }
                for (q, &j) in free.iter().enumerate() {
                    hf[(p, q)] = h[(i, j)];
                }
            }
            if let Some(ch) = hf.cholesky() {
                let sol = ch.solve(&rhs);
                for (p, &i) in free.iter().enumerate() {
                    x[i] = sol[p];
                }
            }
        }
        // Pin the worst violation first, then check multipliers.
        let viol = free
            .iter()
            .map(|&i| (i, (lo[i] - x[i]).max(x[i] - hi[i])))
            .filter(|&(_, v)| v > 1e-15)
            .max_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, _)) = viol {
            state[i] = if x[i] < lo[i] { -1 } else { 1 };
            continue;
        }
        let grad: Vec<f64> = (0..n)
            .map(|i| (0..n).map(|j| h[(i, j)] * x[j]).sum::<f64>() + c[i])
            .collect();
        let wrong = (0..n)
            .filter(|&i| (state[i] == -1 && grad[i] < -1e-15) || (state[i] == 1 && grad[i] > 1e-15))
            .max_by(|&a, &b| grad[a].abs().total_cmp(&grad[b].abs()));
        match wrong {
            Some(i) => state[i] = 0,
            None => break,
        }
    }
    x
}

#[derive(Clone, Debug, PartialEq)]
pub struct IkSolution {
    /// Arm joint values, shoulder first (the arm's joint order).
    pub q: Vec<f64>,
    pub position_residual_m: f64,
    pub orientation_residual_rad: f64,
    pub iterations: usize,
    /// Both residuals within tolerance.
    pub converged: bool,
    /// Arm joints that sit at a limit.
    pub at_limit: Vec<String>,
}

struct Segment {
    pre: LocalPose,
    axis: Unit<Vector3<f64>>,
}

/// One arm, from the pelvis to the hand base, with everything else locked.
pub struct ArmChain {
    pub side: Side,
    pub names: Vec<String>,
    pub limits: Vec<(f64, f64)>,
    /// The URDF's velocity limits (rad/s), where given.
    pub velocity_limits: Vec<Option<f64>>,
    segments: Vec<Segment>,
    tip: LocalPose,
    neutral: Vec<f64>,
}

impl ArmChain {
    /// The arm of `robot` on `side`; joints outside the arm are locked at the values of
    /// `locked` (full configuration, pinocchio order) or at 0.
    pub fn new(robot: &Robot, side: Side, locked: Option<&[f64]>) -> Result<ArmChain, KinError> {
        let model = &robot.model;
        let arm = robot.arm_joints(side)?;
        let chain = model.chain_joints(model.root_link(), &robot.hand_base(side))?;
        let mut segments = Vec::new();
        let mut acc = LocalPose::identity();
        for j in chain {
            let mj = &model.joints[j];
            match mj.q_index {
                Some(qi) if arm.contains(&qi) => {
                    segments.push(Segment {
                        pre: acc * mj.origin,
                        axis: mj.axis,
                    });
                    acc = LocalPose::identity();
                }
                qi => {
                    let v = qi
                        .and_then(|i| locked.and_then(|l| l.get(i).copied()))
                        .unwrap_or(0.0);
                    acc = acc * mj.origin * joint_motion(mj, v);
                }
            }
        }
        let names: Vec<String> = arm.iter().map(|&i| model.q_names[i].clone()).collect();
        let limits: Vec<(f64, f64)> = arm.iter().map(|&i| model.limits[i]).collect();
        let velocity_limits = arm.iter().map(|&i| model.velocity_limits[i]).collect();
        let neutral = limits
            .iter()
            .map(|&(lo, hi)| 0.0f64.clamp(lo, hi))
            .collect();
        Ok(ArmChain {
            side,
            names,
            limits,
            velocity_limits,
            segments,
            tip: acc,
            neutral,
        })
    }

    pub fn dof(&self) -> usize {
        self.segments.len()
    }

    /// Joint `k`'s axis in the hand-base frame at arm values `q` (turning the hand about
    /// it needs that one joint alone).
    pub fn axis_in_hand(&self, q: &[f64], k: usize) -> Option<Unit<Vector3<f64>>> {
        if k >= self.dof() || q.len() != self.dof() {
            return None;
        }
        let mut t = LinkPose::identity();
        let mut axis = Vector3::zeros();
        for (i, s) in self.segments.iter().enumerate() {
            t = t * s.pre;
            if i == k {
                axis = t.rotation * s.axis.into_inner();
            }
            t = t * Pose::new(Rotation3::from_axis_angle(&s.axis, q[i]), Vector3::zeros());
        }
        let end = t * self.tip;
        Some(Unit::new_normalize(end.rotation.inverse() * axis))
    }

    /// Forward kinematics of the hand base (pelvis frame) for arm values `q`.
    pub fn fk(&self, q: &[f64]) -> LinkPose {
        let mut t = LinkPose::identity();
        for (k, s) in self.segments.iter().enumerate() {
            t = t * s.pre * Pose::new(Rotation3::from_axis_angle(&s.axis, q[k]), Vector3::zeros());
        }
        t * self.tip
    }

    /// FK plus the geometric Jacobian columns (linear; angular) in the pelvis frame.
    fn fk_jacobian(&self, q: &[f64], jac: &mut [[f64; 6]; MAX_DOF]) -> LinkPose {
        let mut t = LinkPose::identity();
        let mut axes = [Vector3::zeros(); MAX_DOF];
        let mut origins = [Vector3::zeros(); MAX_DOF];
        for (k, s) in self.segments.iter().enumerate() {
            t = t * s.pre;
            axes[k] = t.rotation * s.axis.into_inner();
            origins[k] = t.translation_m;
            t = t * Pose::new(Rotation3::from_axis_angle(&s.axis, q[k]), Vector3::zeros());
        }
        let end = t * self.tip;
        for k in 0..self.dof() {
            let v = axes[k].cross(&(end.translation_m - origins[k]));
            jac[k] = [v[0], v[1], v[2], axes[k][0], axes[k][1], axes[k][2]];
        }
        end
    }

    /// A hand-base target from a unified state (the authors add the head offset back).
    pub fn target_from_unified(&self, u: &[f64]) -> Result<LinkPose, IkError> {
        self.target_from_unified_with(u, &TargetMap::default())
    }

    /// A hand-base target from a unified state through `map` (the authors'
    /// `PinkMotionControl`: x and y scaled, then the head position added).
    pub fn target_from_unified_with(
        &self,
        u: &[f64],
        map: &TargetMap,
    ) -> Result<LinkPose, IkError> {
        if u.len() != layout::DIM {
            return Err(IkError::WrongLength {
                expected: layout::DIM,
                found: u.len(),
            });
        }
        let rot = layout::wrist_rot6d(self.side);
        let pos = layout::wrist_pos(self.side);
        let r = rotation_from_rot6d(&u[rot.offset..rot.offset + 6])?;
        let p = Vector3::new(
            map.scaling * u[pos.offset],
            map.scaling * u[pos.offset + 1],
            u[pos.offset + 2],
        ) + Vector3::from(map.head_offset_m);
        if !p.iter().all(|v| v.is_finite()) {
            return Err(IkError::NonFiniteTarget);
        }
        Ok(Pose::new(r, p))
    }

    /// Solve for `target`, starting from `q0` (warm start) or the neutral pose.
    pub fn solve(
        &self,
        target: &LinkPose,
        q0: Option<&[f64]>,
        opts: &IkOptions,
    ) -> Result<IkSolution, IkError> {
        let n = self.dof();
        if !target
            .translation_m
            .iter()
            .chain(target.rotation.matrix().iter())
            .all(|v| v.is_finite())
        {
            return Err(IkError::NonFiniteTarget);
        }
        let start: Vec<f64> = match q0 {
            Some(q) => {
                if q.len() != n {
                    return Err(IkError::WrongLength {
                        expected: n,
                        found: q.len(),
                    });
                }
                if let Some(i) = q.iter().position(|v| !v.is_finite()) {
                    return Err(IkError::NonFinite {
                        joint: self.names[i].clone(),
                    });
                }
                q.iter()
                    .zip(&self.limits)
                    .map(|(v, &(lo, hi))| v.clamp(lo, hi))
                    .collect()
            }
            None => self.neutral.clone(),
        };
        let mut best = (f64::INFINITY, start.clone(), 0.0, 0.0);
        let mut used = 0;
        let mut seed = 0usize;
        let mut q = start;
        while used < opts.max_iterations {
            let budget = if opts.restarts {
                (opts.max_iterations - used).min(10)
            } else {
                opts.max_iterations - used
            };
            let (qs, it, pe, re, cost) = self.lm(target, q, budget, opts);
            used += it.max(1);
            if cost < best.0 {
                best = (cost, qs.clone(), pe, re);
            }
            if (pe <= opts.position_tolerance_m && re <= opts.orientation_tolerance_rad)
                || !opts.restarts
            {
                break;
            }
            // Restart from the next seed (a deterministic spread over the limits): short
            // runs from many seeds beat long runs that crawl in a narrow valley.
            seed += 1;
            q = self.seed_config(seed);
        }
        let (_, q, pe, re) = best;
        let at_limit = q
            .iter()
            .zip(&self.limits)
            .zip(&self.names)
            .filter(|((v, (lo, hi)), _)| (**v - lo).abs() < 1e-9 || (**v - hi).abs() < 1e-9)
            .map(|(_, n)| n.clone())
            .collect();
        Ok(IkSolution {
            converged: pe <= opts.position_tolerance_m && re <= opts.orientation_tolerance_rad,
            q,
            position_residual_m: pe,
            orientation_residual_rad: re,
            iterations: used,
            at_limit,
        })
    }

    /// One step of the authors' arm controller (pink's differential IK as HAT configures
    /// it, `hat-reference.md` §5.1): the QP `min ½ΔqᵀHΔq + cᵀΔq` over the arm joints with
    /// `0.5·(lower − q) ≤ Δq ≤ 0.5·(upper − q)`, where the frame task (body twist error
    /// `e = log6(T_b⁻¹T_t)`, Jacobian `J = −Jlog6(T_t⁻¹T_b)·J_body`, weights `W` = position
    /// cost ×3, orientation cost ×3, `μ = lm_damping·‖W·gain·e‖²`) gives
    /// `H = (WJ)ᵀWJ + μI`, `c = (W·gain·e)ᵀWJ`, the posture task `cost²·I` and
    /// `cost²·(q − q_posture)`, the damping task `cost²·I`, and pink's Tikhonov 1e-12·I.
    /// `Jlog6` is taken by central differences of our `log6` (right perturbation).
    /// Returns `Δq` (the velocity is `Δq/dt`); the caller integrates `q + Δq`.
    pub fn pink_step(
        &self,
        q: &[f64],
        target: &LinkPose,
        c: &PinkOptions,
    ) -> Result<Vec<f64>, IkError> {
        use crate::filters::{exp6, log6};
        use nalgebra::{DMatrix, DVector, Matrix6, Vector6};
        let n = self.dof();
        if q.len() != n {
            return Err(IkError::WrongLength {
                expected: n,
                found: q.len(),
            });
        }
        let mut jac = [[0.0; 6]; MAX_DOF];
        let tb = self.fk_jacobian(q, &mut jac);
        let rt = tb.rotation.matrix().transpose();
        // Body Jacobian: the world-aligned columns rotated into the frame.
        let mut jb = DMatrix::<f64>::zeros(6, n);
        for k in 0..n {
            let lin = rt * Vector3::new(jac[k][0], jac[k][1], jac[k][2]);
            let ang = rt * Vector3::new(jac[k][3], jac[k][4], jac[k][5]);
            for a in 0..3 {
                jb[(a, k)] = lin[a];
                jb[(3 + a, k)] = ang[a];
            }
        }
        let e = log6(&(tb.inverse() * *target));
        let ttb = target.inverse() * tb;
        let h = 1e-6;
        let mut jlog = Matrix6::<f64>::zeros();
        for a in 0..6 {
            let mut d = Vector6::zeros();
            d[a] = h;
            let plus = log6(&(ttb * exp6::<frame::Link, frame::Link>(&d)));
            let minus = log6(&(ttb * exp6::<frame::Link, frame::Link>(&(-d))));
            jlog.set_column(a, &((plus - minus) / (2.0 * h)));
        }
        let jtask = -(DMatrix::from_iterator(6, 6, jlog.iter().copied())) * &jb;
        let w = [
            c.position_cost,
            c.position_cost,
            c.position_cost,
            c.orientation_cost,
            c.orientation_cost,
            c.orientation_cost,
        ];
        let mut wj = jtask.clone();
        let mut we = DVector::<f64>::zeros(6);
        for a in 0..6 {
            for k in 0..n {
                wj[(a, k)] *= w[a];
            }
            we[a] = -w[a] * c.gain * e[a];
        }
        let mu = c.lm_damping * we.dot(&we);
        let mut hm = wj.transpose() * &wj + DMatrix::identity(n, n) * (mu + c.tikhonov);
        let mut cv = -(wj.transpose() * &we);
        let cp2 = c.posture_cost * c.posture_cost;
        for k in 0..n {
            hm[(k, k)] += cp2 + c.damping_cost * c.damping_cost;
            cv[k] += cp2 * (q[k] - c.posture.get(k).copied().unwrap_or(0.0));
        }
        let lo: Vec<f64> = (0..n)
            .map(|k| c.limit_gain * (self.limits[k].0 - q[k]))
            .collect();
        let hi: Vec<f64> = (0..n)
            .map(|k| c.limit_gain * (self.limits[k].1 - q[k]))
            .collect();
        Ok(box_qp(&hm, &cv, &lo, &hi))
    }

    /// Solve the damped normal equations with an active set: a joint at a limit whose
    /// step points outward is held fixed and the others are re-solved (projected Newton),
    /// so one pinned wrist joint does not stall the whole arm.
    fn bounded_step(
        &self,
        h: &[[f64; MAX_DOF]; MAX_DOF],
        g: &[f64; MAX_DOF],
        q: &[f64],
        n: usize,
    ) -> Option<[f64; MAX_DOF]> {
        let mut free = [true; MAX_DOF];
        for _ in 0..=n {
            let idx: Vec<usize> = (0..n).filter(|&a| free[a]).collect();
            let m = idx.len();
            let mut hr = [[0.0; MAX_DOF]; MAX_DOF];
            let mut gr = [0.0; MAX_DOF];
            for (i, &a) in idx.iter().enumerate() {
                gr[i] = g[a];
                for (j, &b) in idx.iter().enumerate() {
                    hr[i][j] = h[a][b];
                }
            }
            let xr = if m == 0 {
                [0.0; MAX_DOF]
            } else {
                cholesky_solve(&hr, &gr, m)?
            };
            let mut step = [0.0; MAX_DOF];
            for (i, &a) in idx.iter().enumerate() {
                step[a] = xr[i];
            }
            let mut changed = false;
            for &a in &idx {
                let (lo, hi) = self.limits[a];
                let eps = 1e-12 * (hi - lo).max(1.0);
                if (q[a] <= lo + eps && step[a] < 0.0) || (q[a] >= hi - eps && step[a] > 0.0) {
                    free[a] = false;
                    changed = true;
                }
            }
            if !changed {
                return Some(step);
            }
        }
        None
    }

    fn seed_config(&self, k: usize) -> Vec<f64> {
        // Halton-like low-discrepancy points, deterministic.
        const PRIMES: [usize; MAX_DOF] = [2, 3, 5, 7, 11, 13, 17];
        self.limits
            .iter()
            .enumerate()
            .map(|(i, &(lo, hi))| {
                let (mut f, mut r, mut x) = (1.0, 0.0, k);
                while x > 0 {
                    f /= PRIMES[i] as f64;
                    r += f * (x % PRIMES[i]) as f64;
                    x /= PRIMES[i];
                }
                lo + (hi - lo) * (0.1 + 0.8 * r)
            })
            .collect()
    }

    fn errors(&self, target: &LinkPose, pose: &LinkPose) -> ([f64; 6], f64, f64) {
        let ep = target.translation_m - pose.translation_m;
        let er = (target.rotation * pose.rotation.inverse()).scaled_axis();
        (
            [ep[0], ep[1], ep[2], er[0], er[1], er[2]],
            ep.norm(),
            er.norm(),
        )
    }

    /// One Levenberg–Marquardt run, until converged, out of budget or at a (weighted,
    /// projected) optimum: (q, iterations, position error, rotation error, cost).
    fn lm(
        &self,
        target: &LinkPose,
        mut q: Vec<f64>,
        budget: usize,
        o: &IkOptions,
    ) -> (Vec<f64>, usize, f64, f64, f64) {
        let n = self.dof();
        let w = [
            o.position_weight,
            o.position_weight,
            o.position_weight,
            o.orientation_weight,
            o.orientation_weight,
            o.orientation_weight,
        ];
        let w2: Vec<f64> = w.iter().map(|x| x * x).collect();
        let mut jac = [[0.0; 6]; MAX_DOF];
        let pose = self.fk_jacobian(&q, &mut jac);
        let (mut e, mut pe, mut re) = self.errors(target, &pose);
        let cost_of = |e: &[f64; 6], q: &[f64]| -> f64 {
            let task: f64 = (0..6).map(|i| w2[i] * e[i] * e[i]).sum();
            let post: f64 = q
                .iter()
                .zip(&self.neutral)
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            task + o.posture_weight * post
        };
        let mut cost = cost_of(&e, &q);
        let mut lambda = 1e-3;
        let mut it = 0;
        while it < budget {
            if pe <= o.position_tolerance_m && re <= o.orientation_tolerance_rad {
                break;
            }
            it += 1;
            // H = Jᵀ W² J + (λ + μ) I ; g = Jᵀ W² e − μ (q − q_neutral)
            let mut h = [[0.0; MAX_DOF]; MAX_DOF];
            let mut g = [0.0; MAX_DOF];
            for a in 0..n {
                for b in a..n {
                    let s: f64 = (0..6).map(|i| jac[a][i] * w2[i] * jac[b][i]).sum();
                    h[a][b] = s;
                    h[b][a] = s;
                }
                g[a] = (0..6).map(|i| jac[a][i] * w2[i] * e[i]).sum::<f64>()
                    - o.posture_weight * (q[a] - self.neutral[a]);
            }
            let mut accepted = false;
            for _ in 0..8 {
                let mut hd = h;
                for (a, row) in hd.iter_mut().enumerate().take(n) {
                    row[a] += lambda * (1.0 + h[a][a]) + o.posture_weight;
                }
                let Some(step) = self.bounded_step(&hd, &g, &q, n) else {
                    lambda *= 10.0;
                    continue;
                };
                let q_new: Vec<f64> = (0..n)
                    .map(|a| (q[a] + step[a]).clamp(self.limits[a].0, self.limits[a].1))
                    .collect();
                let mut jac_new = [[0.0; 6]; MAX_DOF];
                let pose_new = self.fk_jacobian(&q_new, &mut jac_new);
                let (e_new, pe_new, re_new) = self.errors(target, &pose_new);
                let cost_new = cost_of(&e_new, &q_new);
                if cost_new < cost {
                    let gain = cost - cost_new;
                    q = q_new;
                    jac = jac_new;
                    (e, pe, re) = (e_new, pe_new, re_new);
                    cost = cost_new;
                    lambda = (lambda * 0.2).max(1e-12);
                    accepted = gain > 1e-15 * cost.max(1e-30);
                    break;
                }
                lambda *= 5.0;
            }
            if !accepted {
                break; // at the (weighted, projected) optimum
            }
        }
        (q, it, pe, re, cost)
    }
}

/// Solve `H x = g` for symmetric positive definite `H` (n ≤ 7) by Cholesky.
#[allow(clippy::needless_range_loop)] // index loops read like the textbook algorithm
fn cholesky_solve(
    h: &[[f64; MAX_DOF]; MAX_DOF],
    g: &[f64; MAX_DOF],
    n: usize,
) -> Option<[f64; MAX_DOF]> {
    let mut l = [[0.0; MAX_DOF]; MAX_DOF];
    for i in 0..n {
        for j in 0..=i {
            let mut s = h[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s <= 0.0 || !s.is_finite() {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0; MAX_DOF];
    for i in 0..n {
        let mut s = g[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0; MAX_DOF];
    for i in (0..n).rev() {
        let mut s = y[i];
        for k in i + 1..n {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    Some(x)
}

/// How a unified wrist position becomes an IK target in the pelvis frame
/// (`hat-reference.md` §5.1): `(s·x, s·y, z) + head_offset_m`.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetMap {
    /// The head position in the pelvis frame the wrists are relative to.
    pub head_offset_m: [f64; 3],
    /// The authors' `scaling_factor`, applied to x and y.
    pub scaling: f64,
}

impl Default for TargetMap {
    /// The authors' values: [`H1_HEAD_POS_M`], scaling 1.
    fn default() -> TargetMap {
        TargetMap {
            head_offset_m: H1_HEAD_POS_M,
            scaling: 1.0,
        }
    }
}

/// The authors' deployment controller for one arm (`hat-reference.md` §5.1–5.2), one
/// control tick at a time: the wrist target through `LPConstrainedSE3Filter(0.5)`, one
/// pink step (`ArmChain::pink_step`) from the controller's last output, then the output
/// low-pass `interp(q_prev, q_prev + Δq, 0.5)`. `retarget`'s `authors` mode and the
/// closed-loop simulator (`hp_world::control`) both drive their arms with it.
#[derive(Clone, Debug)]
pub struct AuthorsArm {
    filter: crate::filters::ConstrainedSe3LowPass<frame::Pelvis, frame::Link>,
    /// The controller's last output (the arm's joints, in `ArmChain::names` order).
    pub q: Vec<f64>,
    pub pink: PinkOptions,
    /// The output low-pass `interp(q_prev, q, output_alpha)` (theirs: 0.5).
    pub output_alpha: f64,
}

impl AuthorsArm {
    /// Starting at `q0` (clamped into the URDF limits), pink's default settings, the
    /// authors' filters (wrist `LPConstrainedSE3Filter(0.5)`, output low-pass 0.5).
    pub fn new(arm: &ArmChain, q0: &[f64]) -> Result<AuthorsArm, IkError> {
        AuthorsArm::with_filters(arm, q0, 0.5, 0.5)
    }

    /// As [`AuthorsArm::new`] with the wrist filter's and the output low-pass's alphas.
    pub fn with_filters(
        arm: &ArmChain,
        q0: &[f64],
        wrist_alpha: f64,
        output_alpha: f64,
    ) -> Result<AuthorsArm, IkError> {
        if q0.len() != arm.dof() {
            return Err(IkError::WrongLength {
                expected: arm.dof(),
                found: q0.len(),
            });
        }
        let q = q0
            .iter()
            .zip(&arm.limits)
            .map(|(v, (lo, hi))| v.clamp(*lo, *hi))
            .collect();
        Ok(AuthorsArm {
            filter: crate::filters::ConstrainedSe3LowPass::new(wrist_alpha),
            q,
            pink: PinkOptions::default(),
            output_alpha,
        })
    }

    /// One tick toward `target` (the unfiltered wrist pose in the pelvis frame); the new
    /// joints. On an error the joints stay where they were (the filter has seen the target).
    pub fn step(&mut self, arm: &ArmChain, target: &LinkPose) -> Result<&[f64], IkError> {
        let filtered = self.filter.next(target);
        let dq = arm.pink_step(&self.q, &filtered, &self.pink)?;
        for (v, d) in self.q.iter_mut().zip(&dq) {
            *v += self.output_alpha * d;
        }
        Ok(&self.q)
    }
}
