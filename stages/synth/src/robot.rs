//! Robot episodes: joint trajectories from the domain core's IK on the task waypoints,
//! written as ROS 2 bags (joint states, head-camera JPEGs, teleop commands) with the
//! labels and the ground truth, and optionally again in the OpenTeleVision layout.

use std::path::Path;

use anyhow::{Result, bail};
use hp_core::kinematics::H1_HEAD_POS_M;
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use serde_json::json;

use crate::config::{Config, draw_scene};
use crate::media::{jpeg, write_json};
use crate::opentv::{OtFrame, write_opentv};
use hp_world::kit::{FPS, Kit, draw_robot, full_q};
use hp_world::render::{self, Backdrop, Camera, Cloth};
use hp_world::world::{self, Rng};

/// A training robot episode: `robot/r<idx>_<task>`.
pub(crate) fn robot_episode(k: &Kit, cfg: &Config, idx: usize, out: &Path) -> Result<()> {
    let spec = Spec {
        dist: &cfg.robot,
        stream: 2,
        folder: "robot",
        prefix: format!("{}r{idx:04}", cfg.id_prefix),
        split: None,
    };
    episode(k, cfg, &spec, idx, out)
}

/// A held-out test episode of `axis` (`schemas/synth.md` § Test sets):
/// `robot_test/t<axis>_<idx>_<task>`, labelled `split = test_<axis>`, drawn from its own
/// seed stream so that adding test episodes never changes the training ones.
pub(crate) fn test_episode(
    k: &Kit,
    cfg: &Config,
    axis: usize,
    idx: usize,
    out: &Path,
) -> Result<()> {
    let name = crate::config::AXES
        .get(axis)
        .copied()
        .ok_or_else(|| anyhow::anyhow!("test axis {axis}"))?;
    let dist = cfg.robot.held_out(name)?;
    let spec = Spec {
        dist: &dist,
        stream: 20 + axis as u64,
        folder: "robot_test",
        prefix: format!("{}t{idx:04}_{name}", cfg.id_prefix),
        split: Some(format!("test_{name}")),
    };
    episode(k, cfg, &spec, idx, out)
}

struct Spec<'a> {
    dist: &'a crate::config::Dist,
    stream: u64,
    folder: &'a str,
    prefix: String,
    split: Option<String>,
}

fn episode(k: &Kit, cfg: &Config, spec: &Spec, idx: usize, out: &Path) -> Result<()> {
    let mut rng = Rng::derive(cfg.seed, spec.stream, idx as u64);
    let mut sc = draw_scene(spec.dist, &mut rng);
    sc.split = spec.split.clone();
    let look = world::look(&sc.object);
    let obj0 = k.table.cell_center(sc.placement)
        + Vector3::new(rng.range(-0.02, 0.02), rng.range(-0.02, 0.02), 0.0);
    let traj = k.plan(&sc.task, obj0, look.height_m, 1.0, &mut rng);
    let t0_ns: i64 = 1_700_000_000_000_000_000 + idx as i64 * 1_000_000_000_000;
    let dir = out.join(spec.folder);
    std::fs::create_dir_all(&dir)?;
    let name = format!("{}_{}", spec.prefix, sc.task);
    let bag = dir.join(&name);
    if bag.exists() {
        std::fs::remove_dir_all(&bag)?;
    }
    let mut w = hp_logs::write::Ros2BagWriter::create(&bag)?;
    w.topic("/joint_states", "sensor_msgs/JointState")?;
    w.topic("/cam/left/compressed", "sensor_msgs/CompressedImage")?;
    w.topic("/cam/right/compressed", "sensor_msgs/CompressedImage")?;
    for t in ["/teleop/left_wrist", "/teleop/right_wrist", "/teleop/head"] {
        w.topic(t, "geometry_msgs/PoseStamped")?;
    }
    let names = k.robot.model.q_names.clone();
    let opts = hp_world::kit::ik_options(k);
    let mut q_arm = k.rest_q.clone();
    let head_rot = Rotation3::identity();
    let cloth = Cloth::new(&sc.background);
    let (cw, ch) = cfg.robot_camera;
    let cam = Camera::looking(
        cw,
        ch,
        400.0 * cw as f64 / 640.0,
        Vector3::from(H1_HEAD_POS_M),
        &head_rot,
        render::HEAD_CAMERA_PITCH_RAD,
    );
    let mut img = vec![0u8; cw * ch * 3];
    // The head does not move: each eye's table and wall are drawn once.
    let eye_cams: Vec<(Backdrop, &str, &str)> = [
        (-render::EYE_OFFSET_M, "/cam/left/compressed", "cam_left"),
        (render::EYE_OFFSET_M, "/cam/right/compressed", "cam_right"),
    ]
    .into_iter()
    .map(|(eye, topic, frame_id)| {
        (
            Backdrop::new(&cam.offset(eye), &k.table, &cloth),
            topic,
            frame_id,
        )
    })
    .collect();
    let mut js_truth = Vec::new();
    let mut ik_worst = 0.0f64;
    let n_js = (traj.duration_s * 50.0).ceil() as usize + 1;
    let n_cam = (traj.duration_s * FPS).ceil() as usize + 1;
    // Interleave by time: joint states every 20 ms, camera and commands every 33.3 ms.
    let mut events: Vec<(i64, u8, usize)> =
        (0..n_js).map(|i| (i as i64 * 20_000_000, 0u8, i)).collect();
    events.extend((0..n_cam).map(|i| ((i as f64 * 1e9 / FPS).round() as i64, 1u8, i)));
    events.sort();
    let mut last_q: Option<Vec<f64>> = None;
    // Per camera frame, for the OpenTeleVision copy: time, arm joints, closures, commands.
    let mut ot: Vec<OtFrame> = Vec::new();
    for (t_rel, kind, _) in events {
        let t = t_rel as f64 * 1e-9;
        let hands = traj.hands(t);
        let t_ns = t0_ns + t_rel;
        if kind == 0 {
            for s in 0..2 {
                let target = hp_core::kinematics::LinkPose::new(hands[s].rot, hands[s].pos_m);
                let sol = k.arms[s].solve(&target, Some(&q_arm[s]), &opts)?;
                ik_worst = ik_worst.max(sol.position_residual_m);
                q_arm[s] = sol.q;
            }
            let q = full_q(k, &q_arm, [hands[0].closure, hands[1].closure])?;
            w.write(
                "/joint_states",
                t_ns as u64,
                &hp_logs::write::joint_state(t_ns, &names, &q),
            )?;
            js_truth.push(json!({"t_ns": t_ns, "position": q}));
            last_q = Some(q);
        } else {
            for (s, topic) in [(0, "/teleop/left_wrist"), (1, "/teleop/right_wrist")] {
                let qx = UnitQuaternion::from_rotation_matrix(&hands[s].rot);
                let p = hands[s].pos_m;
                w.write(
                    topic,
                    t_ns as u64,
                    &hp_logs::write::pose_stamped(
                        t_ns,
                        "pelvis",
                        [p.x, p.y, p.z],
                        [qx.i, qx.j, qx.k, qx.w],
                    ),
                )?;
            }
            w.write(
                "/teleop/head",
                t_ns as u64,
                &hp_logs::write::pose_stamped(t_ns, "pelvis", H1_HEAD_POS_M, [0.0, 0.0, 0.0, 1.0]),
            )?;
            // The stereo head camera sees the robot's arms and hands where FK puts them.
            let mut eyes = Vec::with_capacity(2);
            for (back, topic, frame_id) in &eye_cams {
                render::scene_over(&mut img, cw, 0, back, &look, &traj.object(t));
                if let Some(q) = &last_q {
                    draw_robot(&mut img, cw, 0, back.camera(), k, q)?;
                }
                eyes.push((*topic, *frame_id, jpeg(&img, cw, ch, 90)?));
            }
            ot.push((
                t_rel,
                q_arm.clone(),
                [hands[0].closure, hands[1].closure],
                hands,
            ));
            let stamp = t_ns - 5_000_000;
            for (topic, frame_id, jpeg) in eyes {
                w.write(
                    topic,
                    t_ns as u64,
                    &hp_logs::write::compressed_image(stamp, frame_id, "jpeg", &jpeg),
                )?;
            }
        }
    }
    w.finish()?;
    if cfg.robot_opentv {
        if k.robot.kind.arm_dof() != 7 {
            bail!(
                "robot_opentv: the OpenTeleVision 28-value layout needs 7-DoF arms ({})",
                k.robot.kind.name()
            );
        }
        write_opentv(k, out, &name, t0_ns, &ot, (&k.table, &cloth, &look, &traj))?;
        write_json(
            &out.join("robot_opentv")
                .join(&name)
                .join("episode_0.labels.json"),
            &sc.labels(k.robot.kind.name()),
        )?;
    }
    write_json(&bag.join("labels.json"), &sc.labels(k.robot.kind.name()))?;
    // The grasp: the key at which a hand closes on the object, in the pelvis frame and
    // in the unified space (pelvis minus the head position), with the camera frame.
    let grasp = traj.grasp().map(|(t_s, hand, p)| {
        let side = if hand == 0 { "left" } else { "right" };
        json!({"t_s": t_s, "frame": (t_s * FPS).round() as u64, "hand": side,
               "pos_m_pelvis": [p.x, p.y, p.z],
               "wrist_pos_m_unified": [p.x - H1_HEAD_POS_M[0], p.y - H1_HEAD_POS_M[1], p.z - H1_HEAD_POS_M[2]]})
    });
    write_json(
        &bag.join("truth.json"),
        &json!({"kind": "robot", "scene": sc, "duration_s": traj.duration_s, "joint_names": names,
                "object_rest_m_pelvis": [obj0.x, obj0.y, obj0.z],
                "joint_states": js_truth, "ik_worst_position_residual_m": ik_worst, "grasp": grasp}),
    )?;
    Ok(())
}
