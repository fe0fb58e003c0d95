//! The robot kit both embodiments share (the robot, its arm chains, the rest poses, the
//! table in front of it), the hand geometry from its FK (fingertips, the 25 WebXR
//! joints), and the pose encodings the writers store: the unified 54-D vector and the
//! authors' row-major 4×4 matrix.

use std::collections::BTreeMap;

use hp_core::geometry::rot6d_from_rotation;
use hp_core::ik::ArmChain;
use hp_core::kinematics::{FINGERS, KinError, Robot, RobotKind, Side};
use hp_core::layout;
use nalgebra::{Rotation3, Unit, Vector3};

use crate::render::{self, Camera};
use crate::world::{HandPose, Rng, Table, Trajectory};

type Result<T> = std::result::Result<T, KinError>;

/// The robot and the rest poses both embodiments start from.
pub struct Kit {
    pub robot: Robot,
    pub arms: [ArmChain; 2],
    pub rest_q: [Vec<f64>; 2],
    pub rest: [HandPose; 2],
    /// The axis (in the right hand's frame) a pour turns the hand about: the hand's x on
    /// the H1_2, the forearm roll on the two H1s (see `kit`).
    pub pour_axis: Unit<Vector3<f64>>,
    pub table: Table,
}

impl Kit {
    /// `Trajectory::plan` from this kit's rest poses with its pour axis.
    pub fn plan(
        &self,
        task: &str,
        object_m: Vector3<f64>,
        height_m: f64,
        speed: f64,
        rng: &mut Rng,
    ) -> Trajectory {
        Trajectory::plan(
            task,
            object_m,
            height_m,
            self.rest,
            &self.pour_axis,
            speed,
            rng,
        )
    }
}

pub fn kit(kind: &str) -> Result<Kit> {
    let robot = Robot::new(RobotKind::from_name(kind)?)?;
    let arms = [
        ArmChain::new(&robot, Side::Left, None)?,
        ArmChain::new(&robot, Side::Right, None)?,
    ];
    // A ready pose: elbows bent, hands in front of the body, raised enough that every
    // cell of the table below is inside the arms' workspace (`tests/it/rollout.rs`
    // checks the IK residuals along every task plan).
    let dof = robot.kind.arm_dof();
    let ready = |side: Side| -> Vec<f64> {
        let s = if side == Side::Left { 1.0 } else { -1.0 };
        let mut q = vec![-0.5, 0.25 * s, 0.0, 1.0, 0.0, 0.0, 0.0];
        q.truncate(dof);
        q
    };
    let rest_q = [ready(Side::Left), ready(Side::Right)];
    let mut rest = [HandPose {
        pos_m: Vector3::zeros(),
        rot: Rotation3::identity(),
        closure: 0.0,
    }; 2];
    for k in 0..2 {
        let p = arms[k].fk(&rest_q[k]);
        rest[k] = HandPose {
            pos_m: p.translation_m,
            rot: p.rotation,
            closure: 0.0,
        };
    }
    // The table 6 cm below the ready hands, its grid 15 cm nearer than the right hand and
    // centred 20 cm right of the body's midline (the right hand grasps): further forward,
    // lower or centred on the body, the far cells are 10–25 cm out of reach.
    let r = rest[1].pos_m;
    let table = Table {
        z_m: r.z - 0.06,
        grid_center: Vector3::new(r.x - 0.15, -0.2, r.z - 0.06),
        cell_m: 0.10,
    };
    // H1_2's wrist pitches the hand through a pour about its x everywhere on the table;
    // the H1 (no wrist pitch) and HAT's H1 (wrist pitch −0.47..0.35 rad) cannot there
    // (IK 27–48 mm off at the far cells), so they pour by rolling the forearm (the fifth
    // arm joint of each: the H1's hand joint, HAT's elbow roll), as a person does.
    let pour_axis = match robot.kind {
        RobotKind::H1_2Inspire => Vector3::x_axis(),
        _ => arms[1].axis_in_hand(&rest_q[1], 4).ok_or_else(|| {
            KinError::Model(format!(
                "{kind}: the right arm has no fifth joint (the forearm roll a pour turns)"
            ))
        })?,
    };
    Ok(Kit {
        robot,
        arms,
        rest_q,
        rest,
        pour_axis,
        table,
    })
}

/// The arm IK settings the robot episodes are solved with: the solver's defaults, and
/// for 5-DoF arms (which cannot hold an arbitrary orientation) and HAT's H1 (whose wrist
/// pitches −0.47..0.35 rad only: holding the plan's orientation left its hand a median
/// 8 mm, at worst 58 mm, from the plan) the position first (orientation weight 0.1), so
/// the hand reaches where the plan puts it.
pub fn ik_options(k: &Kit) -> hp_core::ik::IkOptions {
    let dof = k.arms[0].dof();
    let mut o = hp_core::ik::IkOptions::for_dof(dof);
    if dof < 6 || k.robot.kind == RobotKind::H1InspireHat {
        o.orientation_weight = 0.1;
    }
    o
}

/// Robot hand joints (HAND_ORDER) for a closure in [0, 1].
pub fn hand_q(closure: f64) -> [f64; 6] {
    let f = 0.1 + 1.35 * closure;
    [f, f, f, f, 1.0, 0.05 + 0.4 * closure]
}

/// The full configuration for arm and hand values of both sides.
pub fn full_q(k: &Kit, arm: &[Vec<f64>; 2], closure: [f64; 2]) -> Result<Vec<f64>> {
    let mut by_name = BTreeMap::new();
    for (s, side) in [Side::Left, Side::Right].into_iter().enumerate() {
        for (name, v) in k.arms[s].names.iter().zip(&arm[s]) {
            by_name.insert(name.clone(), *v);
        }
        for (j, n) in layout::HAND_ORDER.iter().enumerate() {
            by_name.insert(
                format!("{}_{n}_joint", side.prefix()),
                hand_q(closure[s])[j],
            );
        }
    }
    let mut q = k.robot.model.q_from_names(&by_name)?;
    k.robot.model.apply_mimic(&mut q);
    Ok(q)
}

/// Fingertips in the hand-base frame for a closure (from the robot hand's FK, so human
/// and robot hands share one geometry).
pub fn tips_in_base(k: &Kit, side: Side, closure: f64) -> Result<[Vector3<f64>; 5]> {
    let q = full_q(k, &k.rest_q.clone(), [closure, closure])?;
    let poses = k.robot.model.link_poses(&q)?;
    let base = k.robot.model.frame_pose(&poses, &k.robot.hand_base(side))?;
    let mut out = [Vector3::zeros(); 5];
    for (i, o) in out.iter_mut().enumerate() {
        let t = k
            .robot
            .model
            .frame_pose(&poses, &k.robot.tip_frame(side, i))?
            .translation_m;
        *o = base.rotation.inverse() * (t - base.translation_m);
    }
    Ok(out)
}

/// The 25 WebXR joints in the hand-base frame from the five tips: 0 wrist at the origin,
/// each finger's joints along a slightly bent line to its tip.
pub fn webxr_joints(tips: &[Vector3<f64>; 5]) -> [Vector3<f64>; 25] {
    let mut j = [Vector3::zeros(); 25];
    let normal = tips[1]
        .cross(&tips[4])
        .try_normalize(1e-9)
        .unwrap_or(Vector3::z());
    // WebXR order: thumb 1–4, index 5–9, middle 10–14, ring 15–19, pinky 20–24;
    // `tips` is thumb, index, middle, ring, pinky.
    let mut at = 1;
    for (f, tip) in tips.iter().enumerate() {
        let fracs: &[f64] = if f == 0 {
            &[0.3, 0.55, 0.8, 1.0]
        } else {
            &[0.2, 0.45, 0.65, 0.83, 1.0]
        };
        for &s in fracs {
            j[at] = tip * s + normal * (0.012 * (std::f64::consts::PI * s).sin());
            at += 1;
        }
    }
    j
}

pub const FPS: f64 = 30.0;

fn rot6(r: &Rotation3<f64>) -> [f64; 6] {
    rot6d_from_rotation(r)
}

/// The unified 54-D vector of a human pose (what ingest must reproduce).
pub fn human_unified(
    head: &Rotation3<f64>,
    wrists: &[(Rotation3<f64>, Vector3<f64>); 2],
    tips: &[[Vector3<f64>; 5]; 2],
) -> [f64; 54] {
    let mut u = [0.0; 54];
    let put = |u: &mut [f64; 54], n: &str, v: &[f64]| {
        let f = layout::field(n).expect("field");
        u[f.offset..f.offset + f.len].copy_from_slice(v);
    };
    put(&mut u, "head_rot6d", &rot6(head));
    for (s, side) in ["left", "right"].iter().enumerate() {
        put(&mut u, &format!("{side}_wrist_rot6d"), &rot6(&wrists[s].0));
        put(
            &mut u,
            &format!("{side}_wrist_pos_m"),
            wrists[s].1.as_slice(),
        );
        for (i, finger) in FINGERS.iter().enumerate() {
            put(
                &mut u,
                &format!("{side}_{finger}_tip_pos_m"),
                tips[s][i].as_slice(),
            );
        }
    }
    u
}

/// A pose as the authors' recordings store it: a row-major 4×4 matrix.
pub fn mat4(r: &Rotation3<f64>, p: &Vector3<f64>) -> [f64; 16] {
    let m = r.matrix();
    [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        p.x,
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)],
        p.y,
        m[(2, 0)],
        m[(2, 1)],
        m[(2, 2)],
        p.z,
        0.0,
        0.0,
        0.0,
        1.0,
    ]
}

/// The robot's arms and hands as FK puts them, drawn into a camera view.
pub fn draw_robot(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    k: &Kit,
    q: &[f64],
) -> Result<()> {
    let poses = k.robot.model.link_poses(q)?;
    for side in [Side::Left, Side::Right] {
        let links: Vec<String> = ["shoulder_pitch_link", "elbow_link", "wrist_yaw_link"]
            .iter()
            .map(|l| format!("{}_{l}", side.name()))
            .chain([k.robot.hand_base(side)])
            .chain((0..5).map(|f| k.robot.tip_frame(side, f)))
            .collect();
        let pts: Vec<Vector3<f64>> = links
            .iter()
            .filter_map(|l| {
                k.robot
                    .model
                    .frame_pose(&poses, l)
                    .ok()
                    .map(|x| x.translation_m)
            })
            .collect();
        if pts.len() == 9 {
            let bones = [
                (0, 1),
                (1, 2),
                (2, 3),
                (3, 4),
                (3, 5),
                (3, 6),
                (3, 7),
                (3, 8),
            ];
            render::skeleton(img, stride, x0, cam, &pts, &bones, 0.014, [120, 125, 135]);
        }
    }
    Ok(())
}
