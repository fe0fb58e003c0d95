//! The OpenTeleVision teleop layout of a robot episode: its HDF5, a side-by-side stereo
//! mp4 of the head camera, the video timestamps, the meta and the ground truth.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, bail};
use hp_core::kinematics::{H1_HEAD_POS_M, Side};
use hp_core::layout;
use nalgebra::{Rotation3, Vector3};
use serde_json::json;

use crate::media::{mp4_writer, write_json};
use hp_world::kit::draw_robot;
use hp_world::kit::{Kit, full_q, hand_q, human_unified, mat4, tips_in_base, webxr_joints};
use hp_world::render::{self, Backdrop, Camera, Cloth};
use hp_world::world::{self, HandPose, Table, Trajectory};

/// One head-camera frame of a robot episode, for the OpenTeleVision copy: time since the
/// episode start (ns), arm joints, hand closures, and the commanded hand poses.
pub(crate) type OtFrame = (i64, [Vec<f64>; 2], [f64; 2], [HandPose; 2]);

/// The same robot episode in the OpenTeleVision teleop layout (hat-reference §1.4):
/// `/obs/timestamp` 10 ms late (ingest subtracts it, as utils_fk does), `/obs/qpos` 28
/// values (L arm, R arm, L hand, R hand in [0, 1] with 1 = open, 2 waist slots at 0),
/// `/obs/qvel`, `/action/joint_pos` (the next qpos), `/action/cmd/*` (the teleoperator's
/// command in the unified frames), and a side-by-side 2560x720 mp4 of the head camera.
pub(crate) fn write_opentv(
    k: &Kit,
    out: &Path,
    name: &str,
    t0_ns: i64,
    frames: &[OtFrame],
    scene: (&Table, &Cloth, &world::Look, &Trajectory),
) -> Result<()> {
    let dir = out.join("robot_opentv").join(name);
    std::fs::create_dir_all(&dir)?;
    let n = frames.len();
    let a = OtArrays::from_frames(k, t0_ns, frames)?;
    a.write_hdf5(&dir.join("episode_0.hdf5"))?;
    // The side-by-side video of the head camera.
    let vts = write_video(&dir, k, t0_ns, frames, scene)?;
    write_json(
        &dir.join("episode_0_vid_timestamps.json"),
        &json!({"video_frame_timestamps": vts}),
    )?;
    write_json(
        &dir.join("episode_0_meta.json"),
        &json!({"embodiment": k.robot.kind.name(), "num_prop_frames": n}),
    )?;
    write_json(
        &dir.join("episode_0.truth.json"),
        &json!({"kind": "robot-opentv", "qpos26": a.truth_q26, "cmd_unified": a.truth_u, "video_t_s": vts}),
    )?;
    Ok(())
}

/// The episode's OpenTeleVision arrays (row-major, one row per camera frame) and the
/// ground truth beside them: the 26 robot joints and the command's unified vector.
struct OtArrays {
    ts: Vec<f64>,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    head_mat: Vec<f64>,
    wrist: [Vec<f64>; 2],
    kps: [Vec<f64>; 2],
    truth_q26: Vec<Vec<f64>>,
    truth_u: Vec<Vec<f64>>,
}

impl OtArrays {
    fn from_frames(k: &Kit, t0_ns: i64, frames: &[OtFrame]) -> Result<OtArrays> {
        let n = frames.len();
        let head = Vector3::from(H1_HEAD_POS_M);
        let norm = |q: &[f64; 6]| -> [f64; 6] {
            std::array::from_fn(|j| {
                1.0 - (q[j] - layout::INSPIRE_LOWER[j])
                    / (layout::INSPIRE_UPPER[j] - layout::INSPIRE_LOWER[j])
            })
        };
        let mut ts = Vec::with_capacity(n);
        let mut qpos: Vec<f64> = Vec::with_capacity(n * 28);
        let mut qvel: Vec<f64> = Vec::with_capacity(n * 14);
        let mut head_mat = Vec::with_capacity(n * 16);
        let mut wrist = [Vec::with_capacity(n * 16), Vec::with_capacity(n * 16)];
        let mut kps = [Vec::with_capacity(n * 75), Vec::with_capacity(n * 75)];
        let mut truth_q26 = Vec::with_capacity(n);
        let mut truth_u = Vec::with_capacity(n);
        for (i, (t_rel, arm, closure, hands)) in frames.iter().enumerate() {
            ts.push((t0_ns + t_rel) as f64 * 1e-9 + 0.010);
            let hq = [hand_q(closure[0]), hand_q(closure[1])];
            let mut row: Vec<f64> = Vec::with_capacity(28);
            row.extend(&arm[0]);
            row.extend(&arm[1]);
            row.extend(norm(&hq[0]));
            row.extend(norm(&hq[1]));
            row.extend([0.0, 0.0]);
            qpos.extend(&row);
            let prev = &frames[i.saturating_sub(1)];
            let dt = ((t_rel - prev.0) as f64 * 1e-9).max(1e-9);
            for (now, before) in arm.iter().zip(&prev.1) {
                for (a, b) in now.iter().zip(before) {
                    qvel.push(if i == 0 { 0.0 } else { (a - b) / dt });
                }
            }
            let mut q26: Vec<f64> = Vec::with_capacity(26);
            q26.extend(&arm[0]);
            q26.extend(hq[0]);
            q26.extend(&arm[1]);
            q26.extend(hq[1]);
            truth_q26.push(q26);
            head_mat.extend(mat4(&Rotation3::identity(), &head));
            let c = |x: f64| x.clamp(0.0, 1.0);
            let tips = [
                tips_in_base(k, Side::Left, c(closure[0]))?,
                tips_in_base(k, Side::Right, c(closure[1]))?,
            ];
            let wr = [
                (hands[0].rot, hands[0].pos_m - head),
                (hands[1].rot, hands[1].pos_m - head),
            ];
            for s in 0..2 {
                wrist[s].extend(mat4(&wr[s].0, &wr[s].1));
                for p in webxr_joints(&tips[s]) {
                    kps[s].extend([p.x, p.y, p.z]);
                }
            }
            truth_u.push(human_unified(&Rotation3::identity(), &wr, &tips).to_vec());
        }
        Ok(OtArrays {
            ts,
            qpos,
            qvel,
            head_mat,
            wrist,
            kps,
            truth_q26,
            truth_u,
        })
    }

    /// The teleop HDF5; `/action/joint_pos` is the next frame's qpos (the last repeats).
    fn write_hdf5(&self, path: &Path) -> Result<()> {
        let n = self.ts.len();
        let qpos = &self.qpos;
        let mut joint_pos = qpos[28..].to_vec();
        joint_pos.extend_from_slice(&qpos[qpos.len() - 28..]);
        let f = hdf5_metno::File::create(path)?;
        f.new_dataset::<f64>()
            .shape([n])
            .create("obs/timestamp")?
            .write_raw(&self.ts)?;
        f.new_dataset::<f64>()
            .shape([n, 28])
            .create("obs/qpos")?
            .write_raw(qpos)?;
        f.new_dataset::<f64>()
            .shape([n, 14])
            .create("obs/qvel")?
            .write_raw(&self.qvel)?;
        f.new_dataset::<f64>()
            .shape([n, 28])
            .create("action/joint_pos")?
            .write_raw(&joint_pos)?;
        let cmd = f.group("action")?.create_group("cmd")?;
        cmd.new_dataset::<f64>()
            .shape([n, 4, 4])
            .create("head_mat")?
            .write_raw(&self.head_mat)?;
        cmd.new_dataset::<f64>()
            .shape([n, 4, 4])
            .create("rel_left_wrist_mat")?
            .write_raw(&self.wrist[0])?;
        cmd.new_dataset::<f64>()
            .shape([n, 4, 4])
            .create("rel_right_wrist_mat")?
            .write_raw(&self.wrist[1])?;
        cmd.new_dataset::<f64>()
            .shape([n, 25, 3])
            .create("rel_left_hand_keypoints")?
            .write_raw(&self.kps[0])?;
        cmd.new_dataset::<f64>()
            .shape([n, 25, 3])
            .create("rel_right_hand_keypoints")?
            .write_raw(&self.kps[1])?;
        Ok(())
    }
}

/// The side-by-side 2560x720 mp4 of the head camera (the robot where FK puts it); returns
/// each frame's time, s.
fn write_video(
    dir: &Path,
    k: &Kit,
    t0_ns: i64,
    frames: &[OtFrame],
    scene: (&Table, &Cloth, &world::Look, &Trajectory),
) -> Result<Vec<f64>> {
    let (w, h) = (1280usize, 720usize);
    let (table, cloth, look, traj) = scene;
    let head = Vector3::from(H1_HEAD_POS_M);
    let mut ff = mp4_writer(&dir.join("episode_0_stereo.mp4"), 2 * w, h)?;
    let mut stdin = ff.stdin.take().context("ffmpeg stdin")?;
    let mut img = vec![0u8; 2 * w * h * 3];
    let cam = Camera::looking(
        w,
        h,
        640.0,
        head,
        &Rotation3::identity(),
        render::HEAD_CAMERA_PITCH_RAD,
    );
    // The head does not move: each eye's table and wall are drawn once.
    let eyes: Vec<(Backdrop, usize)> = [(-render::EYE_OFFSET_M, 0usize), (render::EYE_OFFSET_M, w)]
        .into_iter()
        .map(|(eye, x0)| (Backdrop::new(&cam.offset(eye), table, cloth), x0))
        .collect();
    let mut vts = Vec::with_capacity(frames.len());
    for (t_rel, arm, closure, _) in frames {
        let q = full_q(k, arm, *closure)?;
        for (back, x0) in &eyes {
            let object_m = traj.object(*t_rel as f64 * 1e-9);
            render::scene_over(&mut img, 2 * w, *x0, back, look, &object_m);
            draw_robot(&mut img, 2 * w, *x0, back.camera(), k, &q)?;
        }
        stdin.write_all(&img)?;
        vts.push((t0_ns + t_rel) as f64 * 1e-9);
    }
    drop(stdin);
    if !ff.wait()?.success() {
        bail!("ffmpeg failed writing {}", dir.display());
    }
    Ok(vts)
}
