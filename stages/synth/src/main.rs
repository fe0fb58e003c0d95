//! `synth`: the synthetic world that makes the demo's and the tests' raw captures, in the
//! formats real labs have (layout: `schemas/synth.md`).
//!
//! ```text
//! synth generate --out DIR [--config synth.toml] [--human N] [--robot M] [--seed S] [--skip-existing]
//! synth generate --out DIR --ph2d-numeric --human 27000 --robot 500   # benchmark data, no images
//! ```
//!
//! - human episodes: the authors' recording layout (`episode_0.hdf5`, `_meta.json`,
//!   side-by-side 2560×720 `_stereo.mp4` through ffmpeg, `_vid_timestamps.json`), at
//!   human speed (about 4× faster than the robot, varying per episode), with a 3 s
//!   stop gesture at the end, optional tracking dropouts;
//! - robot episodes: H1_2 + Inspire joint trajectories from the domain core's IK on the
//!   same task waypoints at robot speed, as ROS 2 bags (MCAP): `/joint_states` 50 Hz,
//!   `/cam/left/compressed` 30 Hz (640×480 JPEG), teleop commands 30 Hz;
//! - beside each episode, `<stem>.labels.json` (task, embodiment, background, object,
//!   placement, description) and `<stem>.truth.json` (what it was made from); a robot
//!   bag folder holds them as `labels.json` and `truth.json`.
//!
//! Every draw is seeded by (seed, episode); two runs write identical files.

mod render;
mod world;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use hp_core::geometry::{rot6d_from_rotation, rotation_from_rpy};
use hp_core::ik::{ArmChain, IkOptions};
use hp_core::kinematics::{FINGERS, H1_HEAD_POS_M, Robot, RobotKind, Side};
use hp_core::layout;
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::json;

use render::{Camera, Cloth};
use world::{HandPose, Rng, Table, Trajectory};

#[derive(Parser)]
#[command(
    name = "synth",
    about = "the synthetic world: raw human captures and robot logs in real formats"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write episodes into OUT/human/… and OUT/robot/….
    Generate {
        #[arg(long)]
        out: PathBuf,
        /// TOML with the distributions (defaults: the paper's protocol, see `Config`).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        human: Option<usize>,
        #[arg(long)]
        robot: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
        /// Worker threads (default: the cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// Keep episodes whose files exist already (they are deterministic): only new
        /// indices are written, as new captures arrive in a lab.
        #[arg(long)]
        skip_existing: bool,
        /// Benchmark mode: PH2D-sized numeric data, no rendering — every episode as a
        /// PH2D processed HDF5 (128-D action/state from the same trajectories, robot
        /// states from the targets without IK, no images) under OUT/ph2d/<task>/.
        #[arg(long)]
        ph2d_numeric: bool,
    },
}

/// The distributions, set per embodiment.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Dist {
    episodes: usize,
    tasks: Vec<String>,
    backgrounds: Vec<String>,
    objects: Vec<String>,
    cells: Vec<u8>,
    /// Relative weights of `cells` (default: uniform).
    cell_weights: Vec<f64>,
}

impl Default for Dist {
    fn default() -> Self {
        Dist {
            episodes: 0,
            tasks: world::TASKS.iter().map(|s| s.to_string()).collect(),
            backgrounds: world::BACKGROUNDS.iter().map(|s| s.to_string()).collect(),
            objects: world::OBJECTS.iter().map(|s| s.to_string()).collect(),
            cells: (0..9).collect(),
            cell_weights: vec![],
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Config {
    seed: u64,
    /// Human speed over robot speed, drawn per episode in this range (the paper: ≈ 4).
    human_speedup: (f64, f64),
    /// Probability per pose frame that tracking drops out (1–4 frames of zero matrices).
    dropout_rate: f64,
    /// Largest upper-body (head) sway of a human episode, m; 0 turns it off.
    sway_m: f64,
    /// Robot head camera (width, height); the focal length scales with the width.
    robot_camera: (usize, usize),
    /// Also write each robot episode in the OpenTeleVision teleop HDF5 layout (+ mp4).
    robot_opentv: bool,
    /// The robot: `h1_2_inspire` (7-DoF arms) or `h1_inspire` (5-DoF arms).
    robot_kind: String,
    /// Human capture formats: `hat` (the authors' recording layout), `mcap` (a native
    /// capture: raw y-up XR poses + 320x240 JPEG stereo), or `both`.
    human_format: String,
    human: Dist,
    robot: Dist,
}

impl Default for Config {
    fn default() -> Self {
        // The paper's protocol: robot data narrow (one background, few objects, two
        // cells with a 50/10 imbalance), human data broad.
        Config {
            seed: 1,
            human_speedup: (3.0, 5.0),
            dropout_rate: 0.0,
            human_format: "both".into(),
            sway_m: 0.03,
            robot_camera: (640, 480),
            robot_opentv: false,
            robot_kind: "h1_2_inspire".into(),
            human: Dist {
                episodes: 200,
                ..Dist::default()
            },
            robot: Dist {
                episodes: 40,
                backgrounds: vec!["wooden".into()],
                objects: vec!["can".into(), "cup".into()],
                cells: vec![3, 5],
                cell_weights: vec![50.0, 10.0],
                ..Dist::default()
            },
        }
    }
}

/// One episode's scene.
#[derive(Clone, Debug, Serialize)]
struct Scene {
    task: String,
    background: String,
    object: String,
    placement: u8,
    description: String,
}

fn draw_scene(d: &Dist, rng: &mut Rng) -> Scene {
    let task = rng.pick(&d.tasks).clone();
    let background = rng.pick(&d.backgrounds).clone();
    let object = if task == "pour" && d.objects.iter().any(|o| o == "bottle") {
        "bottle".to_string()
    } else {
        rng.pick(&d.objects).clone()
    };
    let w = if d.cell_weights.len() == d.cells.len() {
        d.cell_weights.clone()
    } else {
        vec![1.0; d.cells.len()]
    };
    let placement = d.cells[rng.weighted(&w)];
    let description = world::description(&task, &object);
    Scene {
        task,
        background,
        object,
        placement,
        description,
    }
}

/// The robot and the rest poses both embodiments start from.
struct Kit {
    robot: Robot,
    arms: [ArmChain; 2],
    rest_q: [Vec<f64>; 2],
    rest: [HandPose; 2],
    table: Table,
}

fn kit(kind: &str) -> Result<Kit> {
    let robot = Robot::new(RobotKind::from_name(kind)?)?;
    let arms = [
        ArmChain::new(&robot, Side::Left, None)?,
        ArmChain::new(&robot, Side::Right, None)?,
    ];
    // A ready pose: elbows bent, hands in front of the body.
    let dof = robot.kind.arm_dof();
    let ready = |side: Side| -> Vec<f64> {
        let s = if side == Side::Left { 1.0 } else { -1.0 };
        let mut q = vec![-0.35, 0.25 * s, 0.0, 1.0, 0.0, 0.0, 0.0];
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
    let r = rest[1].pos_m;
    let table = Table {
        z_m: r.z - 0.16,
        grid_center: Vector3::new(r.x + 0.08, 0.0, r.z - 0.16),
        cell_m: 0.10,
    };
    Ok(Kit {
        robot,
        arms,
        rest_q,
        rest,
        table,
    })
}

/// Robot hand joints (HAND_ORDER) for a closure in [0, 1].
fn hand_q(closure: f64) -> [f64; 6] {
    let f = 0.1 + 1.35 * closure;
    [f, f, f, f, 1.0, 0.05 + 0.4 * closure]
}

/// The full configuration for arm and hand values of both sides.
fn full_q(k: &Kit, arm: &[Vec<f64>; 2], closure: [f64; 2]) -> Result<Vec<f64>> {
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
fn tips_in_base(k: &Kit, side: Side, closure: f64) -> Result<[Vector3<f64>; 5]> {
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
fn webxr_joints(tips: &[Vector3<f64>; 5]) -> [Vector3<f64>; 25] {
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

const FPS: f64 = 30.0;
const TAIL_S: f64 = 3.0;
const T0_S: f64 = 1_739_000_000.0;

fn rot6(r: &Rotation3<f64>) -> [f64; 6] {
    rot6d_from_rotation(r)
}

/// The unified 54-D vector of a human pose (what ingest must reproduce).
fn human_unified(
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

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string(v)?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
}

fn human_episode(k: &Kit, cfg: &Config, idx: usize, out: &Path) -> Result<()> {
    let mut rng = Rng::derive(cfg.seed, 1, idx as u64);
    let sc = draw_scene(&cfg.human, &mut rng);
    let look = world::look(&sc.object);
    let obj0 = k.table.cell_center(sc.placement)
        + Vector3::new(rng.range(-0.02, 0.02), rng.range(-0.02, 0.02), 0.0);
    let speedup = rng.range(cfg.human_speedup.0, cfg.human_speedup.1);
    let traj = Trajectory::plan(
        &sc.task,
        obj0,
        look.height_m,
        k.rest,
        1.0 / speedup,
        &mut rng,
    );
    let n_frames = ((traj.duration_s + TAIL_S) * FPS).ceil() as usize;
    let sway = rng.range(0.0, cfg.sway_m);
    let sway_f = rng.range(0.2, 0.5);
    let head_pos0 = Vector3::from(H1_HEAD_POS_M);

    let dir = out.join("human").join(format!("h{idx:04}_{}", sc.task));
    std::fs::create_dir_all(&dir)?;
    let stem = "episode_0";
    let mut ts = Vec::with_capacity(n_frames);
    let mut head_mat = Vec::with_capacity(n_frames * 16);
    let mut wrist_mat = [
        Vec::with_capacity(n_frames * 16),
        Vec::with_capacity(n_frames * 16),
    ];
    let mut keypoints = [
        Vec::with_capacity(n_frames * 75),
        Vec::with_capacity(n_frames * 75),
    ];
    let mut truth_u = Vec::with_capacity(n_frames);
    let mut dropped = Vec::new();
    let mut gaps = Vec::new();
    let mut drop_left = 0usize;
    let mut drop_gap = false;
    let mut vid_ts = Vec::with_capacity(n_frames);
    let tip_cache: Vec<[[Vector3<f64>; 5]; 2]> = (0..=20)
        .map(|c| -> Result<_> {
            let c = c as f64 / 20.0;
            Ok([
                tips_in_base(k, Side::Left, c)?,
                tips_in_base(k, Side::Right, c)?,
            ])
        })
        .collect::<Result<_>>()?;
    let cloth = Cloth::new(&sc.background);
    let (w, h) = (1280usize, 720usize);
    let want_hat = cfg.human_format != "mcap";
    let mut ffmpeg = if want_hat {
        Some(mp4_writer(
            &dir.join(format!("{stem}_stereo.mp4")),
            2 * w,
            h,
        )?)
    } else {
        None
    };
    let mut stdin = match ffmpeg.as_mut() {
        Some(f) => Some(f.stdin.take().context("ffmpeg stdin")?),
        None => None,
    };
    let mut img = vec![0u8; 2 * w * h * 3];
    let mut native = if cfg.human_format == "mcap" || cfg.human_format == "both" {
        let mut nw = hp_logs::write::Ros2BagWriter::create_file(&dir, &format!("{stem}.mcap"))?;
        nw.topic("/xr/head", "geometry_msgs/PoseStamped")?;
        nw.topic("/xr/left_hand", "geometry_msgs/PoseArray")?;
        nw.topic("/xr/right_hand", "geometry_msgs/PoseArray")?;
        nw.topic("/camera/left/compressed", "foxglove_msgs/CompressedImage")?;
        nw.topic("/camera/right/compressed", "foxglove_msgs/CompressedImage")?;
        Some(nw)
    } else {
        None
    };
    let mut small = vec![0u8; 320 * 240 * 3];
    for i in 0..n_frames {
        let t = i as f64 / FPS;
        let ta = t.min(traj.duration_s);
        let hands = traj.hands(ta);
        let head_rot = rotation_from_rpy(
            0.0,
            sway * 0.5 * (t * sway_f * 6.3).sin(),
            sway * (t * sway_f * 4.1).cos(),
        );
        let head_pos = head_pos0 + Vector3::new(0.0, sway * (t * sway_f * 3.0).sin(), 0.0);
        let c = |x: f64| (x.clamp(0.0, 1.0) * 20.0).round() as usize;
        let tips = [
            tip_cache[c(hands[0].closure)][0],
            tip_cache[c(hands[1].closure)][1],
        ];
        let wrists = [
            (hands[0].rot, hands[0].pos_m - head_pos),
            (hands[1].rot, hands[1].pos_m - head_pos),
        ];
        vid_ts.push(T0_S + t + 0.004 + 0.002 * ((i * 7919 % 13) as f64 / 13.0));
        // Tracking dropouts, half of each kind: zero matrices (what the authors' capture
        // writes when tracking is lost) or a short gap (no pose frames recorded).
        if drop_left == 0
            && cfg.dropout_rate > 0.0
            && i > 2
            && i + 8 < n_frames
            && rng.f64() < cfg.dropout_rate
        {
            drop_left = 1 + (rng.next_u64() % 4) as usize;
            drop_gap = rng.f64() < 0.5;
        }
        let dropping = drop_left > 0;
        drop_left = drop_left.saturating_sub(1);
        let gap = dropping && drop_gap;
        let lost = dropping && !drop_gap;
        if lost {
            dropped.push(ts.len());
        }
        if gap {
            gaps.push(i);
        } else {
            truth_u.push(human_unified(&head_rot, &wrists, &tips));
            ts.push(T0_S + t);
        }
        if !gap {
            head_mat.extend(mat4(&head_rot, &head_pos));
        }
        for s in 0..2 {
            if gap {
                continue;
            }
            if lost && s == 1 {
                wrist_mat[s].extend([0.0; 16]);
            } else {
                wrist_mat[s].extend(mat4(&wrists[s].0, &wrists[s].1));
            }
            for p in webxr_joints(&tips[s]) {
                keypoints[s].extend([p.x, p.y, p.z]);
            }
        }
        if let Some(nw) = native.as_mut() {
            // Raw XR (y-up) poses, as a headset app records them: the inverse of the
            // authors' conventions (hat-reference §1.3).
            let g = hp_core::geometry::xr_yup_to_zup();
            let h2i = hp_core::geometry::hand_to_inspire();
            let to_xr = |r: &Rotation3<f64>, p: &Vector3<f64>| -> ([f64; 3], [f64; 4]) {
                let rx = g.inverse() * r * g;
                let px = g.inverse() * p;
                let q = UnitQuaternion::from_rotation_matrix(&rx);
                ([px.x, px.y, px.z], [q.i, q.j, q.k, q.w])
            };
            let t_ns = ((T0_S + t) * 1e9).round() as i64;
            let (hp, hq) = to_xr(&head_rot, &head_pos);
            if !gap {
                nw.write(
                    "/xr/head",
                    t_ns as u64,
                    &hp_logs::write::pose_stamped(t_ns, "xr_world", hp, hq),
                )?;
                for (s, topic) in [(0usize, "/xr/left_hand"), (1, "/xr/right_hand")] {
                    let mut poses = Vec::with_capacity(25);
                    if !(lost && s == 1) {
                        // The tracked wrist frame: world_from_base · hand2inspire⁻¹.
                        let wrist_rot = hands[s].rot * h2i.inverse();
                        for p in webxr_joints(&tips[s]).iter() {
                            let world = hands[s].pos_m + hands[s].rot * p;
                            let (pp, pq) = to_xr(&wrist_rot, &world);
                            poses.push((pp, pq));
                        }
                    }
                    nw.write(
                        topic,
                        t_ns as u64,
                        &hp_logs::write::pose_array(t_ns, "xr_world", &poses),
                    )?;
                }
            }
            let scam = Camera::looking(320, 240, 640.0 / 3.0, head_pos, &head_rot, 0.9);
            for (eye, topic) in [
                (-0.06, "/camera/left/compressed"),
                (0.06, "/camera/right/compressed"),
            ] {
                let ec = scam.offset(eye);
                draw_human_view(
                    &mut small,
                    320,
                    0,
                    &ec,
                    k,
                    &cloth,
                    &look,
                    &traj.object(ta),
                    &hands,
                    &tips,
                );
                let vt = ((vid_ts[i]) * 1e9).round() as i64;
                let jp = jpeg(&small, 320, 240, 90)?;
                nw.write(
                    topic,
                    vt as u64,
                    &hp_logs::write::foxglove_compressed_image(vt, topic, "jpeg", &jp),
                )?;
            }
        }
        if !want_hat {
            continue;
        }
        // The stereo frame: both eyes, the object and both hands.
        let cam = Camera::looking(w, h, 640.0, head_pos, &head_rot, 0.9);
        for (eye, x0) in [(-0.06, 0usize), (0.06, w)] {
            let ec = cam.offset(eye);
            draw_human_view(
                &mut img,
                2 * w,
                x0,
                &ec,
                k,
                &cloth,
                &look,
                &traj.object(ta),
                &hands,
                &tips,
            );
        }
        if let Some(si) = stdin.as_mut() {
            si.write_all(&img).context("writing frames to ffmpeg")?;
        }
    }
    drop(stdin);
    if let Some(mut f) = ffmpeg
        && !f.wait()?.success()
    {
        bail!("ffmpeg failed writing {}", dir.display());
    }
    if let Some(nw) = native {
        nw.finish_mcap_only()?;
    }
    if want_hat {
        write_hat(
            &dir,
            stem,
            &ts,
            &head_mat,
            &wrist_mat,
            &keypoints,
            &sc.description,
            &vid_ts,
        )?;
    }
    write_json(
        &dir.join(format!("{stem}.labels.json")),
        &json!({"task": sc.task, "embodiment": "human", "background": sc.background, "object": sc.object,
                "placement": sc.placement, "description": sc.description}),
    )?;
    write_json(
        &dir.join(format!("{stem}.truth.json")),
        &json!({"kind": "human", "scene": sc, "speedup": speedup, "duration_s": traj.duration_s,
                "pose_t_s": ts, "video_t_s": vid_ts,
                "unified": truth_u.iter().map(|u| u.to_vec()).collect::<Vec<_>>(), "dropout_frames": dropped, "gap_video_frames": gaps}),
    )?;
    Ok(())
}

/// The authors' recording files: HDF5, meta, video timestamps (the mp4 is written
/// while rendering).
#[allow(clippy::too_many_arguments)]
fn write_hat(
    dir: &Path,
    stem: &str,
    ts: &[f64],
    head_mat: &[f64],
    wrist_mat: &[Vec<f64>; 2],
    keypoints: &[Vec<f64>; 2],
    description: &str,
    vid_ts: &[f64],
) -> Result<()> {
    let n_frames = ts.len();
    let f = hdf5_metno::File::create(dir.join(format!("{stem}.hdf5")))?;
    f.new_dataset::<f64>()
        .shape([n_frames])
        .create("obs/timestamp")?
        .write_raw(ts)?;
    let cmd = f.create_group("action/cmd")?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 4, 4])
        .create("head_mat")?
        .write_raw(head_mat)?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 4, 4])
        .create("rel_left_wrist_mat")?
        .write_raw(&wrist_mat[0])?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 4, 4])
        .create("rel_right_wrist_mat")?
        .write_raw(&wrist_mat[1])?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 25, 3])
        .create("rel_left_hand_keypoints")?
        .write_raw(&keypoints[0])?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 25, 3])
        .create("rel_right_hand_keypoints")?
        .write_raw(&keypoints[1])?;
    drop(f);
    write_json(
        &dir.join(format!("{stem}_meta.json")),
        &json!({"description": description, "embodiment": "human_zed", "num_prop_frames": n_frames,
                "time_start": ts[0], "time_end": ts[n_frames - 1], "total_time": ts[n_frames - 1] - ts[0]}),
    )?;
    write_json(
        &dir.join(format!("{stem}_vid_timestamps.json")),
        &json!({"video_frame_timestamps": vid_ts}),
    )?;
    Ok(())
}

/// One eye of the human view: the scene and both hands (their 25 joints and bones).
#[allow(clippy::too_many_arguments)]
fn draw_human_view(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    k: &Kit,
    cloth: &Cloth,
    look: &world::Look,
    object_m: &Vector3<f64>,
    hands: &[HandPose; 2],
    tips: &[[Vector3<f64>; 5]; 2],
) {
    render::scene(img, stride, x0, cam, &k.table, cloth, look, object_m);
    for s in 0..2 {
        let pts: Vec<Vector3<f64>> = webxr_joints(&tips[s])
            .iter()
            .map(|p| hands[s].pos_m + hands[s].rot * p)
            .collect();
        render::skeleton(
            img,
            stride,
            x0,
            cam,
            &pts,
            &hp_core::human::HAND_BONES,
            0.009,
            [225, 180, 150],
        );
    }
}

fn robot_episode(k: &Kit, cfg: &Config, idx: usize, out: &Path) -> Result<()> {
    let mut rng = Rng::derive(cfg.seed, 2, idx as u64);
    let sc = draw_scene(&cfg.robot, &mut rng);
    let look = world::look(&sc.object);
    let obj0 = k.table.cell_center(sc.placement)
        + Vector3::new(rng.range(-0.02, 0.02), rng.range(-0.02, 0.02), 0.0);
    let traj = Trajectory::plan(&sc.task, obj0, look.height_m, k.rest, 1.0, &mut rng);
    let t0_ns: i64 = 1_700_000_000_000_000_000 + idx as i64 * 1_000_000_000_000;
    let dir = out.join("robot");
    std::fs::create_dir_all(&dir)?;
    let name = format!("r{idx:04}_{}", sc.task);
    let bag = dir.join(&name);
    if bag.exists() {
        std::fs::remove_dir_all(&bag)?;
    }
    let mut w = hp_logs::write::Ros2BagWriter::create(&bag)?;
    w.topic("/joint_states", "sensor_msgs/JointState")?;
    w.topic("/cam/left/compressed", "sensor_msgs/CompressedImage")?;
    for t in ["/teleop/left_wrist", "/teleop/right_wrist", "/teleop/head"] {
        w.topic(t, "geometry_msgs/PoseStamped")?;
    }
    let names = k.robot.model.q_names.clone();
    let opts = IkOptions::for_dof(k.arms[0].dof());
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
        0.9,
    );
    let mut img = vec![0u8; cw * ch * 3];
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
            // The head camera sees the robot's arms and hands where FK puts them.
            render::scene(
                &mut img,
                cw,
                0,
                &cam,
                &k.table,
                &cloth,
                &look,
                &traj.object(t),
            );
            if let Some(q) = &last_q {
                draw_robot(&mut img, cw, 0, &cam, k, q)?;
            }
            ot.push((
                t_rel,
                q_arm.clone(),
                [hands[0].closure, hands[1].closure],
                hands,
            ));
            let jpeg = jpeg(&img, cw, ch, 90)?;
            let stamp = t_ns - 5_000_000;
            w.write(
                "/cam/left/compressed",
                t_ns as u64,
                &hp_logs::write::compressed_image(stamp, "cam_left", "jpeg", &jpeg),
            )?;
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
            &json!({"task": sc.task, "embodiment": k.robot.kind.name(), "background": sc.background, "object": sc.object,
                    "placement": sc.placement, "description": sc.description}),
        )?;
    }
    write_json(
        &bag.join("labels.json"),
        &json!({"task": sc.task, "embodiment": k.robot.kind.name(), "background": sc.background, "object": sc.object,
                "placement": sc.placement, "description": sc.description}),
    )?;
    write_json(
        &bag.join("truth.json"),
        &json!({"kind": "robot", "scene": sc, "duration_s": traj.duration_s, "joint_names": names,
                "joint_states": js_truth, "ik_worst_position_residual_m": ik_worst}),
    )?;
    Ok(())
}

type OtFrame = (i64, [Vec<f64>; 2], [f64; 2], [HandPose; 2]);

/// A pose as the authors' recordings store it: a row-major 4×4 matrix.
fn mat4(r: &Rotation3<f64>, p: &Vector3<f64>) -> [f64; 16] {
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

/// An ffmpeg process that turns raw RGB frames (`w × h`, 30 fps) on its stdin into an
/// mpeg4 mp4 like the authors' `mp4v`, with bit-exact flags so reruns give equal bytes.
fn mp4_writer(path: &Path, w: usize, h: usize) -> Result<std::process::Child> {
    Command::new("ffmpeg")
        .args([
            "-y",
            "-v",
            "error",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-s",
            &format!("{w}x{h}"),
            "-r",
            "30",
            "-i",
            "-",
        ])
        .args([
            "-c:v",
            "mpeg4",
            "-q:v",
            "6",
            "-pix_fmt",
            "yuv420p",
            "-fflags",
            "+bitexact",
            "-flags:v",
            "+bitexact",
            "-map_metadata",
            "-1",
        ])
        .arg(path)
        .stdin(Stdio::piped())
        .spawn()
        .context("running ffmpeg (install it: apt-get install ffmpeg)")
}

/// The robot's arms and hands as FK puts them, drawn into a camera view.
fn draw_robot(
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

/// The same robot episode in the OpenTeleVision teleop layout (hat-reference §1.4):
/// `/obs/timestamp` 10 ms late (ingest subtracts it, as utils_fk does), `/obs/qpos` 28
/// values (L arm, R arm, L hand, R hand in [0, 1] with 1 = open, 2 waist slots at 0),
/// `/obs/qvel`, `/action/joint_pos` (the next qpos), `/action/cmd/*` (the teleoperator's
/// command in the unified frames), and a side-by-side 2560x720 mp4 of the head camera.
fn write_opentv(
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
    let mut joint_pos = qpos[28..].to_vec();
    joint_pos.extend_from_slice(&qpos[qpos.len() - 28..]);
    let f = hdf5_metno::File::create(dir.join("episode_0.hdf5"))?;
    f.new_dataset::<f64>()
        .shape([n])
        .create("obs/timestamp")?
        .write_raw(&ts)?;
    f.new_dataset::<f64>()
        .shape([n, 28])
        .create("obs/qpos")?
        .write_raw(&qpos)?;
    f.new_dataset::<f64>()
        .shape([n, 14])
        .create("obs/qvel")?
        .write_raw(&qvel)?;
    f.new_dataset::<f64>()
        .shape([n, 28])
        .create("action/joint_pos")?
        .write_raw(&joint_pos)?;
    let cmd = f.group("action")?.create_group("cmd")?;
    cmd.new_dataset::<f64>()
        .shape([n, 4, 4])
        .create("head_mat")?
        .write_raw(&head_mat)?;
    cmd.new_dataset::<f64>()
        .shape([n, 4, 4])
        .create("rel_left_wrist_mat")?
        .write_raw(&wrist[0])?;
    cmd.new_dataset::<f64>()
        .shape([n, 4, 4])
        .create("rel_right_wrist_mat")?
        .write_raw(&wrist[1])?;
    cmd.new_dataset::<f64>()
        .shape([n, 25, 3])
        .create("rel_left_hand_keypoints")?
        .write_raw(&kps[0])?;
    cmd.new_dataset::<f64>()
        .shape([n, 25, 3])
        .create("rel_right_hand_keypoints")?
        .write_raw(&kps[1])?;
    drop(f);
    // The side-by-side video of the head camera.
    let (w, h) = (1280usize, 720usize);
    let (table, cloth, look, traj) = scene;
    let mut ff = mp4_writer(&dir.join("episode_0_stereo.mp4"), 2 * w, h)?;
    let mut stdin = ff.stdin.take().context("ffmpeg stdin")?;
    let mut img = vec![0u8; 2 * w * h * 3];
    let cam = Camera::looking(w, h, 640.0, head, &Rotation3::identity(), 0.9);
    let mut vts = Vec::with_capacity(n);
    for (t_rel, arm, closure, _) in frames {
        let q = full_q(k, arm, *closure)?;
        for (eye, x0) in [(-0.06, 0usize), (0.06, w)] {
            let ec = cam.offset(eye);
            render::scene(
                &mut img,
                2 * w,
                x0,
                &ec,
                table,
                cloth,
                look,
                &traj.object(*t_rel as f64 * 1e-9),
            );
            draw_robot(&mut img, 2 * w, x0, &ec, k, &q)?;
        }
        stdin.write_all(&img)?;
        vts.push((t0_ns + t_rel) as f64 * 1e-9);
    }
    drop(stdin);
    if !ff.wait()?.success() {
        bail!("ffmpeg failed writing {}", dir.display());
    }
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
        &json!({"kind": "robot-opentv", "qpos26": truth_q26, "cmd_unified": truth_u, "video_t_s": vts}),
    )?;
    Ok(())
}

fn jpeg(rgb: &[u8], w: usize, h: usize, q: u8) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    jpeg_encoder::Encoder::new(&mut buf, q).encode(
        rgb,
        w as u16,
        h as u16,
        jpeg_encoder::ColorType::Rgb,
    )?;
    Ok(buf)
}

fn generate(
    out: &Path,
    cfg: &Config,
    jobs: usize,
    skip_existing: bool,
    numeric: bool,
) -> Result<()> {
    let k = kit(&cfg.robot_kind)?;
    let total = cfg.human.episodes + cfg.robot.episodes;
    let next = std::sync::atomic::AtomicUsize::new(0);
    let errors = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..jobs.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= total {
                        break;
                    }
                    let r = if numeric {
                        numeric_episode(&k, cfg, i, out)
                    } else if i < cfg.robot.episodes {
                        if skip_existing
                            && exists(&out.join("robot"), &format!("r{i:04}_"), "truth.json")
                        {
                            continue;
                        }
                        robot_episode(&k, cfg, i, out)
                    } else {
                        let h = i - cfg.robot.episodes;
                        if skip_existing
                            && exists(
                                &out.join("human"),
                                &format!("h{h:04}_"),
                                "episode_0.truth.json",
                            )
                        {
                            continue;
                        }
                        human_episode(&k, cfg, h, out)
                    };
                    if let Err(e) = r {
                        errors
                            .lock()
                            .expect("lock")
                            .push(format!("episode {i}: {e:#}"));
                    }
                }
            });
        }
    });
    let errors = errors.into_inner().expect("lock");
    if let Some(e) = errors.first() {
        bail!("{} episodes failed; first: {e}", errors.len());
    }
    write_json(&out.join("synth.json"), &serde_json::to_value(cfg)?)?;
    if !numeric {
        write_json(&out.join("summary.json"), &summary(out)?)?;
    }
    Ok(())
}

/// What the world holds, from every episode's truth file: per task the mean human and
/// robot completion times and their ratio (the paper's way of choosing alpha), and the
/// label counts per embodiment.
fn summary(out: &Path) -> Result<serde_json::Value> {
    let mut truths = Vec::new();
    for (kind, file) in [("human", "episode_0.truth.json"), ("robot", "truth.json")] {
        let Ok(rd) = std::fs::read_dir(out.join(kind)) else {
            continue;
        };
        let mut dirs: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.join(file).is_file())
            .collect();
        dirs.sort();
        for d in dirs {
            let t: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(d.join(file))?)?;
            truths.push((kind, t));
        }
    }
    let mut durations: BTreeMap<String, [Vec<f64>; 2]> = BTreeMap::new();
    let mut labels: BTreeMap<&str, BTreeMap<String, BTreeMap<String, u64>>> = BTreeMap::new();
    for (kind, t) in &truths {
        let sc = &t["scene"];
        let task = sc["task"].as_str().unwrap_or("?").to_string();
        let d = t["duration_s"].as_f64().unwrap_or(0.0);
        durations.entry(task).or_default()[(*kind == "robot") as usize].push(d);
        for key in ["task", "background", "object", "placement"] {
            let v = match &sc[key] {
                serde_json::Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            *labels
                .entry(kind)
                .or_default()
                .entry(key.to_string())
                .or_default()
                .entry(v)
                .or_insert(0) += 1;
        }
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let per_task: BTreeMap<String, serde_json::Value> = durations
        .iter()
        .map(|(task, [h, r])| {
            let (mh, mr) = (mean(h), mean(r));
            let ratio = match (mh, mr) {
                (Some(h), Some(r)) if h > 0.0 => Some(r / h),
                _ => None,
            };
            (
                task.clone(),
                json!({"human_episodes": h.len(), "robot_episodes": r.len(),
                "human_mean_s": mh, "robot_mean_s": mr, "robot_over_human": ratio}),
            )
        })
        .collect();
    Ok(json!({"episodes": truths.len(), "completion_time": per_task, "labels": labels}))
}

/// One benchmark episode: PH2D processed HDF5, numbers only (human: the unified vector of
/// the trajectory at 30 Hz, state = previous action with the head zeroed; robot: the
/// targets as both, as FK of an exact IK would give them).
fn numeric_episode(k: &Kit, cfg: &Config, i: usize, out: &Path) -> Result<()> {
    let human = i >= cfg.robot.episodes;
    let idx = if human { i - cfg.robot.episodes } else { i };
    let mut rng = Rng::derive(cfg.seed, if human { 1 } else { 2 }, idx as u64);
    let dist = if human { &cfg.human } else { &cfg.robot };
    let sc = draw_scene(dist, &mut rng);
    let look = world::look(&sc.object);
    let obj0 = k.table.cell_center(sc.placement);
    let speed = if human {
        1.0 / rng.range(cfg.human_speedup.0, cfg.human_speedup.1)
    } else {
        1.0
    };
    let traj = Trajectory::plan(&sc.task, obj0, look.height_m, k.rest, speed, &mut rng);
    let n = (traj.duration_s * FPS).ceil() as usize + 1;
    let tips_open = [
        tips_in_base(k, Side::Left, 0.0)?,
        tips_in_base(k, Side::Right, 0.0)?,
    ];
    let tips_closed = [
        tips_in_base(k, Side::Left, 1.0)?,
        tips_in_base(k, Side::Right, 1.0)?,
    ];
    let head = Vector3::from(H1_HEAD_POS_M);
    let mut action = Vec::with_capacity(n * 128);
    let mut units = Vec::with_capacity(n);
    for f in 0..n {
        let hands = traj.hands(f as f64 / FPS);
        let tips: [[Vector3<f64>; 5]; 2] = std::array::from_fn(|s| {
            std::array::from_fn(|t| {
                tips_open[s][t] * (1.0 - hands[s].closure) + tips_closed[s][t] * hands[s].closure
            })
        });
        let wrists = [
            (hands[0].rot, hands[0].pos_m - head),
            (hands[1].rot, hands[1].pos_m - head),
        ];
        units.push(human_unified(&Rotation3::identity(), &wrists, &tips));
    }
    let hat = |u: &[f64; 54]| -> Result<[f32; 128]> {
        let v = layout::to_hat128(u, &layout::HatExtras::default())?;
        Ok(v.map(|x| x as f32))
    };
    let mut state = Vec::with_capacity(n * 128);
    for f in 0..n {
        action.extend(hat(&units[f])?);
        let mut s = if human {
            units[f.saturating_sub(1)]
        } else {
            units[f]
        };
        if human {
            s[0..6].fill(0.0);
        }
        state.extend(hat(&s)?);
    }
    let folder = if human {
        format!("1{:03}-{}_synth_human", sc.placement, sc.task)
    } else {
        format!("3{:03}-{}_synth_robot", sc.placement, sc.task)
    };
    let dir = out.join("ph2d").join(folder);
    std::fs::create_dir_all(&dir)?;
    let f = hdf5_metno::File::create(dir.join(format!("processed_episode_{i}.hdf5")))?;
    f.new_dataset::<f32>()
        .shape([n, 128])
        .create("action")?
        .write_raw(&action)?;
    f.new_dataset::<f32>()
        .shape([n, 128])
        .create("observation.state")?
        .write_raw(&state)?;
    let vs = |v: &str| -> Result<hdf5_metno::types::VarLenUnicode> { Ok(v.parse()?) };
    f.new_attr::<hdf5_metno::types::VarLenUnicode>()
        .create("description")?
        .write_scalar(&vs(&sc.description)?)?;
    let emb = if human {
        "human_synth"
    } else {
        "h1_2_inspire_synth"
    };
    f.new_attr::<hdf5_metno::types::VarLenUnicode>()
        .create("embodiment")?
        .write_scalar(&vs(emb)?)?;
    f.new_attr::<bool>().create("sim")?.write_scalar(&true)?;
    Ok(())
}

/// A config file over the defaults: tables merge key by key, so `[robot] episodes = 1`
/// keeps the robot's narrow distribution.
fn load_config(p: &Path) -> Result<Config> {
    fn merge(base: &mut toml::Value, over: toml::Value) {
        match (base, over) {
            (toml::Value::Table(b), toml::Value::Table(o)) => {
                for (k, v) in o {
                    match b.get_mut(&k) {
                        Some(slot) => merge(slot, v),
                        None => {
                            b.insert(k, v);
                        }
                    }
                }
            }
            (slot, v) => *slot = v,
        }
    }
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let over: toml::Value = toml::from_str(&text).with_context(|| format!("{}", p.display()))?;
    let mut base = toml::Value::try_from(Config::default())?;
    merge(&mut base, over);
    base.try_into().with_context(|| format!("{}", p.display()))
}

/// Whether a folder `dir/<prefix>*/<file>` exists (an episode written before).
fn exists(dir: &Path, prefix: &str, file: &str) -> bool {
    std::fs::read_dir(dir).is_ok_and(|rd| {
        rd.flatten().any(|e| {
            e.file_name().to_string_lossy().starts_with(prefix) && e.path().join(file).is_file()
        })
    })
}

fn main() -> ExitCode {
    hp_core::stage::init_logging();
    hdf5_metno::silence_errors(true);
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Generate {
            ph2d_numeric,
            out,
            config,
            human,
            robot,
            seed,
            jobs,
            skip_existing,
        } => (|| -> Result<()> {
            let mut cfg: Config = match &config {
                Some(p) => load_config(p)?,
                None => Config::default(),
            };
            if let Some(n) = human {
                cfg.human.episodes = n;
            }
            if let Some(n) = robot {
                cfg.robot.episodes = n;
            }
            if let Some(s) = seed {
                cfg.seed = s;
            }
            let jobs =
                jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let start = std::time::Instant::now();
            generate(&out, &cfg, jobs, skip_existing, ph2d_numeric)?;
            tracing::info!(
                "synth: {} human and {} robot episodes in {:.1} s -> {}",
                cfg.human.episodes,
                cfg.robot.episodes,
                start.elapsed().as_secs_f64(),
                out.display()
            );
            Ok(())
        })(),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::from(1)
        }
    }
}
