//! A kinematic simulator of the synthetic world, honest about what it is: no physics, no
//! contacts, no collisions. The robot follows joint targets within its URDF velocity
//! limits; the object sits on the table at its placement until a hand closes within a
//! grasp radius of the point `synth`'s task plans grasp it at, then moves rigidly with
//! that hand (translation only, as in `synth`), passes to the other hand when that one
//! closes on its own grasp point, and drops back onto the table when its holder opens.
//! Success rules per task are stated in `schemas/hp.rollout.v1.md` and in [`SimConfig`].

use hp_core::kinematics::{KinError, Side};
use hp_core::layout;
use nalgebra::{Rotation3, Vector3};

use crate::kit::Kit;
use crate::world::{self, HandPose};

/// What a rollout ends with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Outcome {
    Success,
    /// No hand ever closed on a grasp point.
    NoGrasp,
    /// The object was held, then released before the task was done.
    Drop,
    /// Held at the time limit but the task's condition never held long enough (not
    /// lifted, not poured, not passed).
    WrongPlace,
    /// The time limit passed with the object still held and the task under way (used by
    /// callers that stop a rollout early; the simulator itself reports `WrongPlace`).
    Timeout,
    /// The controller could not reach its targets on too many steps (set by the caller).
    Unreachable,
}

impl Outcome {
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::NoGrasp => "no_grasp",
            Outcome::Drop => "drop",
            Outcome::WrongPlace => "wrong_place",
            Outcome::Timeout => "timeout",
            Outcome::Unreachable => "unreachable",
        }
    }
}

/// The thresholds of the grasp and success rules.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// Control period (s); the camera rate of the robot episodes by default.
    pub dt_s: f64,
    /// A hand grasps when its closure reaches `close_at` within this of its grasp point.
    pub grasp_radius_m: f64,
    pub close_at: f64,
    /// The holder lets go when its closure falls below this (hysteresis).
    pub open_at: f64,
    /// Grasp and lift, pour: the object this far above its rest height.
    pub lift_m: f64,
    /// Cup passing: the object held by the left hand this far above its rest height, the
    /// right hand open.
    pub pass_lift_m: f64,
    /// Pour: the holding hand turned this far from its orientation at the grasp while
    /// the object is lifted.
    pub pour_tilt_deg: f64,
    /// The success condition must hold this long.
    pub hold_s: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            dt_s: 1.0 / crate::kit::FPS,
            grasp_radius_m: 0.03,
            // The Inspire URDF limits the fingers to 0.5 rad/s: a one-second closing (the
            // task plans') reaches closure ≈ 0.37 before the hand moves on, so contact
            // is a third closed, and letting go a fifth.
            close_at: 0.3,
            open_at: 0.2,
            lift_m: 0.08,
            pass_lift_m: 0.05,
            pour_tilt_deg: 60.0,
            hold_s: 0.5,
        }
    }
}

/// The scene a rollout runs in (what `truth.json` records of a synth episode).
#[derive(Clone, Debug)]
pub struct Scene {
    pub task: String,
    pub object: String,
    pub background: String,
    pub placement: u8,
    /// The object's rest position on the table (pelvis frame, m).
    pub object_rest_m: Vector3<f64>,
}

/// What one step did.
#[derive(Clone, Debug)]
pub struct StepInfo {
    pub t_s: f64,
    pub hands: [HandPose; 2],
    pub object_m: Vector3<f64>,
    /// The hand holding the object (0 left, 1 right).
    pub holder: Option<usize>,
    /// Joints whose motion the velocity limit cut this step.
    pub velocity_limited: usize,
}

#[derive(Clone, Copy, Debug)]
struct Hold {
    hand: usize,
    /// object − hand at the grasp.
    offset_m: Vector3<f64>,
    rot_at_grasp: Rotation3<f64>,
}

/// The grasp point of `hand` for `task`, relative to the object's position, as
/// `world::Trajectory::plan` places the hand (translation only).
pub fn grasp_offset(task: &str, hand: usize, height_m: f64) -> Option<Vector3<f64>> {
    let side_off = Vector3::new(-0.02, 0.09, 0.0);
    match (task, hand) {
        ("grasp_vertical", 1) => Some(Vector3::new(0.0, 0.0, height_m.min(0.14) + 0.03)),
        ("grasp_horizontal" | "pour" | "cup_passing", 1) => {
            Some(Vector3::new(0.0, 0.0, height_m * 0.55) + side_off)
        }
        // Cup passing: the left hand takes the object where the plan puts it, beside the
        // right hand's grip (`side_off` twice plus the plan's 0.18 m to the left).
        ("cup_passing", 0) => {
            Some(Vector3::new(0.0, 0.0, height_m * 0.55) + side_off + Vector3::new(0.0, 0.18, 0.0))
        }
        _ => None,
    }
}

pub struct Sim<'k> {
    kit: &'k Kit,
    pub scene: Scene,
    pub cfg: SimConfig,
    height_m: f64,
    q: Vec<f64>,
    arm_idx: [Vec<usize>; 2],
    finger_idx: [[usize; 4]; 2],
    vmax: Vec<Option<f64>>,
    object_m: Vector3<f64>,
    hold: Option<Hold>,
    t_s: f64,
    grasped: bool,
    dropped: bool,
    poured: bool,
    ok_for_s: f64,
    succeeded: bool,
}

impl<'k> Sim<'k> {
    /// A simulator at configuration `q0` (the model's full configuration).
    pub fn new(
        kit: &'k Kit,
        scene: Scene,
        cfg: SimConfig,
        q0: &[f64],
    ) -> Result<Sim<'k>, KinError> {
        let names = &kit.robot.model.q_names;
        if q0.len() != names.len() {
            return Err(KinError::WrongLength {
                expected: names.len(),
                found: q0.len(),
            });
        }
        let find = |n: &str| -> Result<usize, KinError> {
            names
                .iter()
                .position(|x| x == n)
                .ok_or_else(|| KinError::UnknownJoint(n.to_string()))
        };
        let mut arm_idx = [Vec::new(), Vec::new()];
        let mut finger_idx = [[0usize; 4]; 2];
        for (s, side) in [Side::Left, Side::Right].into_iter().enumerate() {
            arm_idx[s] = kit.arms[s]
                .names
                .iter()
                .map(|n| find(n))
                .collect::<Result<_, _>>()?;
            for (j, n) in layout::HAND_ORDER.iter().take(4).enumerate() {
                finger_idx[s][j] = find(&format!("{}_{n}_joint", side.prefix()))?;
            }
        }
        let height_m = world::look(&scene.object).height_m;
        Ok(Sim {
            kit,
            object_m: scene.object_rest_m,
            scene,
            cfg,
            height_m,
            q: q0.to_vec(),
            arm_idx,
            finger_idx,
            vmax: kit.robot.model.velocity_limits.clone(),
            hold: None,
            t_s: 0.0,
            grasped: false,
            dropped: false,
            poured: false,
            ok_for_s: 0.0,
            succeeded: false,
        })
    }

    pub fn q(&self) -> &[f64] {
        &self.q
    }

    pub fn t_s(&self) -> f64 {
        self.t_s
    }

    pub fn object_m(&self) -> Vector3<f64> {
        self.object_m
    }

    /// The hand holding the object now (0 left, 1 right), if any.
    pub fn held(&self) -> Option<usize> {
        self.hold.as_ref().map(|h| h.hand)
    }

    /// The hands where FK puts them, with their closure from the finger joints (the
    /// inverse of `kit::hand_q`).
    pub fn hands(&self) -> [HandPose; 2] {
        let mut out = [HandPose {
            pos_m: Vector3::zeros(),
            rot: Rotation3::identity(),
            closure: 0.0,
        }; 2];
        for (s, o) in out.iter_mut().enumerate() {
            let qa: Vec<f64> = self.arm_idx[s].iter().map(|&i| self.q[i]).collect();
            let p = self.kit.arms[s].fk(&qa);
            let c = self.finger_idx[s]
                .iter()
                .map(|&i| (self.q[i] - 0.1) / 1.35)
                .sum::<f64>()
                / 4.0;
            *o = HandPose {
                pos_m: p.translation_m,
                rot: p.rotation,
                closure: c.clamp(0.0, 1.0),
            };
        }
        out
    }

    /// Move toward `target` (a full configuration; non-finite values keep the joint)
    /// for one period within the velocity limits, then apply the grasp and success rules.
    pub fn step(&mut self, target: &[f64]) -> StepInfo {
        let dt = self.cfg.dt_s;
        let mut limited = 0;
        for (i, q) in self.q.iter_mut().enumerate() {
            let Some(&t) = target.get(i) else { continue };
            if !t.is_finite() {
                continue;
            }
            let mut d = t - *q;
            if let Some(Some(v)) = self.vmax.get(i)
                && *v > 0.0
                && d.abs() > v * dt
            {
                d = d.signum() * v * dt;
                limited += 1;
            }
            *q += d;
        }
        self.kit.robot.model.apply_mimic(&mut self.q);
        self.t_s += dt;
        let hands = self.hands();
        self.rules(&hands);
        StepInfo {
            t_s: self.t_s,
            hands,
            object_m: self.object_m,
            holder: self.hold.map(|h| h.hand),
            velocity_limited: limited,
        }
    }

    fn rules(&mut self, hands: &[HandPose; 2]) {
        let cfg = &self.cfg;
        // Grasps first (a hand-over happens while the giver is still closed), then
        // releases, then the carried object follows its holder.
        for (h, hand) in hands.iter().enumerate() {
            if self.hold.is_some_and(|x| x.hand == h) || hand.closure < cfg.close_at {
                continue;
            }
            let Some(off) = grasp_offset(&self.scene.task, h, self.height_m) else {
                continue;
            };
            if (hand.pos_m - (self.object_m + off)).norm() <= cfg.grasp_radius_m {
                self.hold = Some(Hold {
                    hand: h,
                    offset_m: self.object_m - hand.pos_m,
                    rot_at_grasp: hand.rot,
                });
                self.grasped = true;
            }
        }
        if let Some(x) = self.hold
            && hands[x.hand].closure < cfg.open_at
        {
            self.hold = None;
            if !self.succeeded {
                self.dropped = true;
            }
            // It falls onto the table where it is.
            self.object_m.z = self.scene.object_rest_m.z;
        }
        if let Some(x) = self.hold {
            self.object_m = hands[x.hand].pos_m + x.offset_m;
        }
        let lift = self.object_m.z - self.scene.object_rest_m.z;
        let ok = match (self.scene.task.as_str(), self.hold) {
            ("grasp_horizontal" | "grasp_vertical", Some(_)) => lift >= cfg.lift_m,
            ("pour", Some(x)) => {
                let tilt = (x.rot_at_grasp.inverse() * hands[x.hand].rot)
                    .angle()
                    .to_degrees();
                if lift >= cfg.lift_m && tilt >= cfg.pour_tilt_deg {
                    self.poured = true;
                }
                self.poured && lift >= cfg.lift_m
            }
            ("cup_passing", Some(x)) => {
                x.hand == 0 && hands[1].closure < cfg.open_at && lift >= cfg.pass_lift_m
            }
            _ => false,
        };
        if ok && !self.dropped {
            self.ok_for_s += cfg.dt_s;
            if self.ok_for_s + 1e-9 >= cfg.hold_s {
                self.succeeded = true;
            }
        } else {
            self.ok_for_s = 0.0;
        }
    }

    /// Success as soon as the task's condition has held for `hold_s`.
    pub fn succeeded(&self) -> bool {
        self.succeeded
    }

    /// The outcome so far (at the time limit: the rollout's).
    pub fn outcome(&self) -> Outcome {
        if self.succeeded {
            Outcome::Success
        } else if !self.grasped {
            Outcome::NoGrasp
        } else if self.dropped {
            Outcome::Drop
        } else {
            Outcome::WrongPlace
        }
    }
}

/// Replay a recorded joint trajectory (`(t_s, q)` samples, times ascending from 0)
/// through the simulator: the target at each period is the recording linearly
/// interpolated (the last sample held after its end), for `time_limit_s`, stopping at
/// success. Returns the outcome and the steps taken.
pub fn replay(
    kit: &Kit,
    scene: Scene,
    cfg: SimConfig,
    samples: &[(f64, Vec<f64>)],
    time_limit_s: f64,
) -> Result<(Outcome, usize), KinError> {
    let Some((_, q0)) = samples.first() else {
        return Err(KinError::Model("replay: no joint samples".into()));
    };
    let mut sim = Sim::new(kit, scene, cfg, q0)?;
    let mut steps = 0;
    let mut k = 0;
    let mut target = q0.clone();
    while sim.t_s() + 1e-9 < time_limit_s && !sim.succeeded() {
        let t = sim.t_s() + sim.cfg.dt_s;
        while k + 1 < samples.len() && samples[k + 1].0 <= t {
            k += 1;
        }
        let (ta, qa) = &samples[k];
        match samples.get(k + 1) {
            Some((tb, qb)) if *tb > *ta => {
                let w = ((t - ta) / (tb - ta)).clamp(0.0, 1.0);
                for (i, x) in target.iter_mut().enumerate() {
                    *x = qa[i] + w * (qb[i] - qa[i]);
                }
            }
            _ => target.clone_from(qa),
        }
        sim.step(&target);
        steps += 1;
    }
    Ok((sim.outcome(), steps))
}
