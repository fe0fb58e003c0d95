//! Kinematic models of the three humanoids, forward kinematics, and the robot's
//! unified (54-D) state the way the authors compute it.
//!
//! * `h1_inspire_hat` — the H1 with 7-DoF arms + Inspire hands that HAT itself uses
//!   (OpenTeleVision's URDF; tip links included).
//! * `h1_2_inspire` — the Unitree H1_2 + Inspire (7-DoF arms; tip frames added).
//! * `h1_inspire` — the original Unitree H1 + Inspire (5-DoF arms: 4 + wrist roll; tip
//!   frames added).
//!
//! Frames are expressed in the pelvis (root) frame; legs and torso stay at 0 unless given.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

use crate::geometry::{Pose, frame, rot6d_from_rotation, rotation_from_rpy};
use crate::layout;
use crate::urdf::{JointType, Urdf, UrdfError};

/// A pose in the pelvis frame.
pub type LinkPose = Pose<frame::Pelvis, frame::Link>;
/// A parent-link-from-child-link transform (joint origins and motions).
pub type LocalPose = Pose<frame::Link, frame::Link>;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KinError {
    #[error(transparent)]
    Urdf(#[from] UrdfError),
    #[error("unknown joint `{0}`")]
    UnknownJoint(String),
    #[error("unknown frame `{0}`")]
    UnknownFrame(String),
    #[error("unknown robot `{0}` (known: h1_inspire_hat, h1_2_inspire, h1_inspire)")]
    UnknownRobot(String),
    #[error("joint `{joint}` has a non-finite value {value}")]
    NonFinite { joint: String, value: f64 },
    #[error("expected {expected} joint values, found {found}")]
    WrongLength { expected: usize, found: usize },
    #[error("{0}")]
    Model(String),
}

/// The robots the pipeline knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum RobotKind {
    H1InspireHat,
    H1_2Inspire,
    H1Inspire,
}

pub use crate::layout::{FINGERS, Side};

/// The authors' fingertip scales (thumb … pinky), `cet/utils_fk.py`.
pub const HAT_TIP_SCALES: [f64; 5] = [1.1, 1.1, 1.1, 1.1, 1.2];

/// The authors' head position in the pelvis frame, subtracted from robot wrist positions.
pub const H1_HEAD_POS_M: [f64; 3] = [0.2, 0.0, 0.5];

/// Left-hand fingertip offsets (m) from their parent link (thumb: distal, others:
/// intermediate); the right hand negates y. As in the Inspire / HAT URDFs.
pub const TIP_OFFSETS_LEFT_M: [[f64; 3]; 5] = [
    [0.015, -0.013, -0.004],
    [-0.005, -0.04, -0.004],
    [-0.005, -0.045, -0.004],
    [-0.002, -0.04, -0.004],
    [-0.002, -0.032, -0.004],
];

impl RobotKind {
    pub const ALL: [RobotKind; 3] = [
        RobotKind::H1InspireHat,
        RobotKind::H1_2Inspire,
        RobotKind::H1Inspire,
    ];

    pub fn name(self) -> &'static str {
        match self {
            RobotKind::H1InspireHat => "h1_inspire_hat",
            RobotKind::H1_2Inspire => "h1_2_inspire",
            RobotKind::H1Inspire => "h1_inspire",
        }
    }

    pub fn from_name(name: &str) -> Result<RobotKind, KinError> {
        RobotKind::ALL
            .into_iter()
            .find(|r| r.name() == name)
            .ok_or_else(|| KinError::UnknownRobot(name.to_string()))
    }

    /// The URDF text, embedded in the binary (kinematics only; licences beside the files
    /// in `libs/hp-core/robots/`).
    pub fn urdf_text(self) -> &'static str {
        match self {
            RobotKind::H1InspireHat => include_str!("../robots/h1_inspire_hat/h1_inspire.urdf"),
            RobotKind::H1_2Inspire => include_str!("../robots/h1_2_inspire/h1_2.urdf"),
            RobotKind::H1Inspire => include_str!("../robots/h1_inspire/h1_with_hand.urdf"),
        }
    }

    /// Arm degrees of freedom.
    pub fn arm_dof(self) -> usize {
        match self {
            RobotKind::H1Inspire => 5,
            _ => 7,
        }
    }

    pub fn model(self) -> Result<Model, KinError> {
        let urdf = Urdf::parse(self.urdf_text())?;
        let mut m = Model::from_urdf(&urdf)?;
        for side in Side::BOTH {
            for (i, finger) in FINGERS.iter().enumerate() {
                let name = format!("{}_{finger}_tip", side.prefix());
                if m.link_index.contains_key(&name) {
                    continue; // the URDF has it (HAT's)
                }
                let parent = if *finger == "thumb" {
                    format!("{}_thumb_distal", side.prefix())
                } else {
                    format!("{}_{finger}_intermediate", side.prefix())
                };
                let mut o = TIP_OFFSETS_LEFT_M[i];
                if side == Side::Right {
                    o[1] = -o[1];
                }
                m.add_frame(&name, &parent, Vector3::new(o[0], o[1], o[2]))?;
            }
        }
        Ok(m)
    }
}

/// One joint of the model, in traversal order.
#[derive(Clone, Debug)]
pub struct ModelJoint {
    pub name: String,
    pub kind: JointType,
    pub parent_link: usize,
    pub child_link: usize,
    pub origin: LocalPose,
    pub axis: Unit<Vector3<f64>>,
    /// Index into the configuration vector (pinocchio order), for actuated joints.
    pub q_index: Option<usize>,
}

/// A kinematic tree with pinocchio's joint order.
#[derive(Clone, Debug)]
pub struct Model {
    pub name: String,
    pub links: Vec<String>,
    pub link_index: BTreeMap<String, usize>,
    /// All joints, parents before children.
    pub joints: Vec<ModelJoint>,
    /// Actuated joint names in pinocchio order (the configuration vector's order).
    pub q_names: Vec<String>,
    pub q_index: BTreeMap<String, usize>,
    pub limits: Vec<(f64, f64)>,
    /// The URDF's `<limit velocity>` per configuration index, where given.
    pub velocity_limits: Vec<Option<f64>>,
    /// `mimic[i] = Some((source index, multiplier, offset))`.
    pub mimic: Vec<Option<(usize, f64, f64)>>,
    /// Extra fixed frames: name → (parent link, offset in the parent link frame).
    pub frames: BTreeMap<String, (usize, Vector3<f64>)>,
    root: usize,
}

impl Model {
    pub fn from_urdf(urdf: &Urdf) -> Result<Model, KinError> {
        let links = urdf.links.clone();
        let link_index: BTreeMap<String, usize> = links
            .iter()
            .enumerate()
            .map(|(i, l)| (l.clone(), i))
            .collect();
        let order = urdf.traversal_order();
        let mut joints = Vec::with_capacity(order.len());
        let mut q_names = Vec::new();
        let mut limits = Vec::new();
        let mut velocity_limits = Vec::new();
        for j in &order {
            let q_index = j.kind.is_actuated().then(|| {
                q_names.push(j.name.clone());
                limits.push(j.limit.unwrap_or((0.0, 0.0)));
                velocity_limits.push(j.velocity);
                q_names.len() - 1
            });
            joints.push(ModelJoint {
                name: j.name.clone(),
                kind: j.kind,
                parent_link: link_index[&j.parent],
                child_link: link_index[&j.child],
                origin: Pose::new(
                    rotation_from_rpy(j.origin_rpy[0], j.origin_rpy[1], j.origin_rpy[2]),
                    j.origin_xyz,
                ),
                axis: Unit::new_normalize(j.axis),
                q_index,
            });
        }
        let q_index: BTreeMap<String, usize> = q_names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), i))
            .collect();
        let mut mimic = vec![None; q_names.len()];
        for j in &urdf.joints {
            if let (Some(m), Some(&i)) = (&j.mimic, q_index.get(&j.name)) {
                let src = *q_index
                    .get(&m.joint)
                    .ok_or_else(|| KinError::UnknownJoint(m.joint.clone()))?;
                mimic[i] = Some((src, m.multiplier, m.offset));
            }
        }
        Ok(Model {
            name: urdf.name.clone(),
            root: link_index[&urdf.root],
            links,
            link_index,
            joints,
            q_names,
            q_index,
            limits,
            velocity_limits,
            mimic,
            frames: BTreeMap::new(),
        })
    }

    pub fn nq(&self) -> usize {
        self.q_names.len()
    }

    /// The root link (the robots' pelvis).
    pub fn root_link(&self) -> &str {
        &self.links[self.root]
    }

    /// Add a fixed frame rigidly attached to `parent_link` at `offset_m`.
    pub fn add_frame(
        &mut self,
        name: &str,
        parent_link: &str,
        offset_m: Vector3<f64>,
    ) -> Result<(), KinError> {
        let p = *self
            .link_index
            .get(parent_link)
            .ok_or_else(|| KinError::UnknownFrame(parent_link.to_string()))?;
        if self.link_index.contains_key(name) || self.frames.contains_key(name) {
            return Err(KinError::Model(format!("frame `{name}` exists already")));
        }
        self.frames.insert(name.to_string(), (p, offset_m));
        Ok(())
    }

    /// A configuration from joint names (unnamed joints 0), validated.
    pub fn q_from_names(&self, values: &BTreeMap<String, f64>) -> Result<Vec<f64>, KinError> {
        let mut q = vec![0.0; self.nq()];
        for (name, &v) in values {
            let &i = self
                .q_index
                .get(name)
                .ok_or_else(|| KinError::UnknownJoint(name.clone()))?;
            if !v.is_finite() {
                return Err(KinError::NonFinite {
                    joint: name.clone(),
                    value: v,
                });
            }
            q[i] = v;
        }
        Ok(q)
    }

    fn check_q(&self, q: &[f64]) -> Result<(), KinError> {
        if q.len() != self.nq() {
            return Err(KinError::WrongLength {
                expected: self.nq(),
                found: q.len(),
            });
        }
        if let Some(i) = q.iter().position(|v| !v.is_finite()) {
            return Err(KinError::NonFinite {
                joint: self.q_names[i].clone(),
                value: q[i],
            });
        }
        Ok(())
    }

    /// Set every mimic joint from its source: `q[i] = m·q[src] + offset`.
    pub fn apply_mimic(&self, q: &mut [f64]) {
        for i in 0..q.len().min(self.mimic.len()) {
            if let Some((src, m, o)) = self.mimic[i] {
                q[i] = m * q[src] + o;
            }
        }
    }

    /// The pose of every link in the root frame.
    pub fn link_poses(&self, q: &[f64]) -> Result<Vec<LinkPose>, KinError> {
        self.check_q(q)?;
        let mut poses = vec![LinkPose::identity(); self.links.len()];
        for j in &self.joints {
            let motion = joint_motion(j, j.q_index.map_or(0.0, |i| q[i]));
            poses[j.child_link] = poses[j.parent_link] * j.origin * motion;
        }
        Ok(poses)
    }

    /// The joints (indices into `joints`, tree order) on the paths from the root to the
    /// links or extra frames `names`: what [`Model::link_poses_along`] needs for them.
    pub fn joints_above(&self, names: &[&str]) -> Result<Vec<usize>, KinError> {
        let mut wanted = vec![false; self.links.len()];
        for name in names {
            let link = match self.link_index.get(*name) {
                Some(&i) => i,
                None => {
                    self.frames
                        .get(*name)
                        .ok_or_else(|| KinError::UnknownFrame(name.to_string()))?
                        .0
                }
            };
            wanted[link] = true;
        }
        // Children after parents: walking the joints backwards marks each wanted link's
        // parent before that parent's own joint is reached.
        let mut out = Vec::new();
        for (k, j) in self.joints.iter().enumerate().rev() {
            if wanted[j.child_link] {
                wanted[j.parent_link] = true;
                out.push(k);
            }
        }
        out.reverse();
        Ok(out)
    }

    /// [`Model::link_poses`] for the links that `joints` (from [`Model::joints_above`])
    /// reach, the same numbers (the same products in the same order); every other link's
    /// pose is left at the identity. A hand's fingertips need a fifth of a humanoid's
    /// joints.
    pub fn link_poses_along(&self, q: &[f64], joints: &[usize]) -> Result<Vec<LinkPose>, KinError> {
        self.check_q(q)?;
        let mut poses = vec![LinkPose::identity(); self.links.len()];
        for &k in joints {
            let j = &self.joints[k];
            let motion = joint_motion(j, j.q_index.map_or(0.0, |i| q[i]));
            poses[j.child_link] = poses[j.parent_link] * j.origin * motion;
        }
        Ok(poses)
    }

    /// The pose of a link or extra frame, given all link poses.
    pub fn frame_pose(&self, poses: &[LinkPose], name: &str) -> Result<LinkPose, KinError> {
        if let Some(&i) = self.link_index.get(name) {
            return Ok(poses[i]);
        }
        let (p, off) = self
            .frames
            .get(name)
            .ok_or_else(|| KinError::UnknownFrame(name.to_string()))?;
        let base = poses[*p];
        Ok(Pose::new(base.rotation, base.transform_point(off)))
    }

    /// The configuration indices of every actuated joint below `link` (its subtree).
    pub fn subtree_q_indices(&self, link: &str) -> Result<Vec<usize>, KinError> {
        let root = *self
            .link_index
            .get(link)
            .ok_or_else(|| KinError::UnknownFrame(link.to_string()))?;
        let mut below = vec![false; self.links.len()];
        below[root] = true;
        let mut out = Vec::new();
        // Joints are in tree order: a parent link is reached before its children.
        for j in &self.joints {
            if below[j.parent_link] {
                below[j.child_link] = true;
                out.extend(j.q_index);
            }
        }
        Ok(out)
    }

    /// The actuated joints on the path from `from_link` down to `to_link`, top-down.
    pub fn chain_joints(&self, from_link: &str, to_link: &str) -> Result<Vec<usize>, KinError> {
        let from = *self
            .link_index
            .get(from_link)
            .ok_or_else(|| KinError::UnknownFrame(from_link.to_string()))?;
        let mut cur = *self
            .link_index
            .get(to_link)
            .ok_or_else(|| KinError::UnknownFrame(to_link.to_string()))?;
        let mut out = Vec::new();
        while cur != from {
            let j = self
                .joints
                .iter()
                .position(|j| j.child_link == cur)
                .ok_or_else(|| {
                    KinError::Model(format!("`{to_link}` is not below `{from_link}`"))
                })?;
            out.push(j);
            cur = self.joints[j].parent_link;
        }
        out.reverse();
        Ok(out)
    }
}

pub(crate) fn joint_motion(j: &ModelJoint, q: f64) -> LocalPose {
    match j.kind {
        JointType::Revolute | JointType::Continuous => {
            Pose::new(Rotation3::from_axis_angle(&j.axis, q), Vector3::zeros())
        }
        JointType::Prismatic => Pose::new(Rotation3::identity(), j.axis.into_inner() * q),
        JointType::Fixed => LocalPose::identity(),
    }
}

/// How robot fingertips enter the unified state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TipConvention {
    /// The authors' `HandInterface` (`cet/utils_fk.py`): a hand-only model in which the
    /// 12 joints below the hand base are free and every other joint (the arm included)
    /// is locked at 0; the hand-base pose `(t₀, R₀)` is taken at that model's neutral
    /// configuration; per frame `tip = R₀ᵀ (p / scale − t₀)` with `p` the tip's
    /// pelvis-frame position in that model (row vector times R₀ in their code; the scale
    /// divides `p` before `t₀` is subtracted). The values depend on the hand joints only.
    HatQuirk,
    /// The geometrically clean variant: the tip in the actual hand-base frame of the
    /// full model, `R_baseᵀ (p − t_base)`, no scale.
    Clean,
}

impl TipConvention {
    pub fn from_name(s: &str) -> Option<TipConvention> {
        match s {
            "hat" | "hat-quirk" => Some(TipConvention::HatQuirk),
            "clean" => Some(TipConvention::Clean),
            _ => None,
        }
    }
}

/// A robot model with the names the pipeline needs.
#[derive(Clone, Debug)]
pub struct Robot {
    pub kind: RobotKind,
    pub model: Model,
}

impl Robot {
    pub fn new(kind: RobotKind) -> Result<Robot, KinError> {
        Ok(Robot {
            kind,
            model: kind.model()?,
        })
    }

    pub fn hand_base(&self, side: Side) -> String {
        format!("{}_hand_base_link", side.prefix())
    }

    pub fn tip_frame(&self, side: Side, finger: usize) -> String {
        format!("{}_{}_tip", side.prefix(), FINGERS[finger])
    }

    /// The arm's actuated joints (configuration indices), shoulder first.
    pub fn arm_joints(&self, side: Side) -> Result<Vec<usize>, KinError> {
        let chain = self
            .model
            .chain_joints("torso_link", &self.hand_base(side))?;
        let arm: Vec<usize> = chain
            .into_iter()
            .filter_map(|j| self.model.joints[j].q_index)
            .collect();
        if arm.len() != self.kind.arm_dof() {
            return Err(KinError::Model(format!(
                "{}: {} arm joints found, expected {}",
                self.kind.name(),
                arm.len(),
                self.kind.arm_dof()
            )));
        }
        Ok(arm)
    }

    /// The six independent hand joints in the authors' order (index, middle, pinky, ring,
    /// thumb_yaw, thumb_pitch).
    pub fn hand_joints(&self, side: Side) -> Result<Vec<usize>, KinError> {
        layout::HAND_ORDER
            .iter()
            .map(|n| {
                let name = format!("{}_{n}_joint", side.prefix());
                self.model
                    .q_index
                    .get(&name)
                    .copied()
                    .ok_or(KinError::UnknownJoint(name))
            })
            .collect()
    }

    /// Names of the 26-D robot joint vector: L arm, L hand, R arm, R hand. The 5-DoF H1
    /// fills its arm slots 0–4 and leaves 5–6 as `None`.
    pub fn qpos26_names(&self) -> Result<Vec<Option<String>>, KinError> {
        let mut out = Vec::with_capacity(26);
        for side in Side::BOTH {
            let arm = self.arm_joints(side)?;
            for k in 0..7 {
                out.push(arm.get(k).map(|&i| self.model.q_names[i].clone()));
            }
            for i in self.hand_joints(side)? {
                out.push(Some(self.model.q_names[i].clone()));
            }
        }
        Ok(out)
    }

    /// A full configuration from the 26-D vector, mimic joints expanded
    /// (`generate_full_qpos`); legs and torso at 0.
    pub fn q_from_qpos26(&self, v: &[f64]) -> Result<Vec<f64>, KinError> {
        if v.len() != layout::ROBOT_JOINT_DIM {
            return Err(KinError::WrongLength {
                expected: layout::ROBOT_JOINT_DIM,
                found: v.len(),
            });
        }
        let names = self.qpos26_names()?;
        let mut q = vec![0.0; self.model.nq()];
        for (k, n) in names.iter().enumerate() {
            if !v[k].is_finite() {
                return Err(KinError::NonFinite {
                    joint: n.clone().unwrap_or_else(|| format!("qpos26[{k}]")),
                    value: v[k],
                });
            }
            if let Some(n) = n {
                q[self.model.q_index[n]] = v[k];
            }
        }
        self.model.apply_mimic(&mut q);
        Ok(q)
    }

    /// The robot's unified 54-D state from a full configuration, as the authors compute
    /// it: wrists are the hand-base poses in the pelvis frame minus [`H1_HEAD_POS_M`],
    /// fingertips in the hand-base frame by `tips`, the head slot from `head_rot6d`
    /// (the robot has no head link; the authors take it from the command).
    pub fn unified_state(
        &self,
        q: &[f64],
        head_rot6d: [f64; 6],
        tips: TipConvention,
    ) -> Result<[f64; 54], KinError> {
        let poses = self.model.link_poses(q)?;
        let mut u = [0.0; 54];
        u[0..6].copy_from_slice(&head_rot6d);
        let head = Vector3::from(H1_HEAD_POS_M);
        for side in Side::BOTH {
            let base = self.model.frame_pose(&poses, &self.hand_base(side))?;
            let rot = layout::wrist_rot6d(side);
            let pos = layout::wrist_pos(side);
            u[rot.offset..rot.offset + 6].copy_from_slice(&rot6d_from_rotation(&base.rotation));
            let p = base.translation_m - head;
            u[pos.offset..pos.offset + 3].copy_from_slice(p.as_slice());
            let tips_local = match tips {
                TipConvention::HatQuirk => self.hand_only_tips(side, q)?,
                TipConvention::Clean => {
                    let rt: Matrix3<f64> = base.rotation.matrix().transpose();
                    let mut out = [Vector3::zeros(); 5];
                    for (i, o) in out.iter_mut().enumerate() {
                        let tip = self.model.frame_pose(&poses, &self.tip_frame(side, i))?;
                        *o = rt * (tip.translation_m - base.translation_m);
                    }
                    out
                }
            };
            for (i, local) in tips_local.iter().enumerate() {
                let f = layout::fingertip(side, i);
                u[f.offset..f.offset + 3].copy_from_slice(local.as_slice());
            }
        }
        Ok(u)
    }

    /// The authors' fingertips ([`TipConvention::HatQuirk`]): the hand joints of `side`
    /// from `q`, every other joint at 0 (their reduced model), the hand base at that
    /// neutral pose, `R₀ᵀ (p / scale − t₀)`.
    pub fn hand_only_tips(&self, side: Side, q: &[f64]) -> Result<[Vector3<f64>; 5], KinError> {
        if q.len() != self.model.nq() {
            return Err(KinError::WrongLength {
                expected: self.model.nq(),
                found: q.len(),
            });
        }
        let mut qh = vec![0.0; q.len()];
        for i in self.model.subtree_q_indices(&self.hand_base(side))? {
            qh[i] = q[i];
        }
        let poses = self.model.link_poses(&qh)?;
        // The hand joints lie below the base: its pose here is the neutral one.
        let base = self.model.frame_pose(&poses, &self.hand_base(side))?;
        let rt: Matrix3<f64> = base.rotation.matrix().transpose();
        let mut out = [Vector3::zeros(); 5];
        for (i, (o, scale)) in out.iter_mut().zip(HAT_TIP_SCALES).enumerate() {
            let p = self
                .model
                .frame_pose(&poses, &self.tip_frame(side, i))?
                .translation_m;
            *o = rt * (p / scale - base.translation_m);
        }
        Ok(out)
    }
}
