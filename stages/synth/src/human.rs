//! Human episodes: the authors' recording layout (HDF5, meta, side-by-side stereo mp4,
//! video timestamps) and the native capture (an MCAP of raw XR poses and JPEG stereo),
//! with the labels and the ground truth beside them.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, bail};
use hp_core::geometry::rotation_from_rpy;
use hp_core::kinematics::{H1_HEAD_POS_M, Side};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use serde_json::json;

use crate::config::{Config, draw_scene};
use crate::media::{jpeg, mp4_writer, write_json};
use hp_world::kit::{FPS, Kit, human_unified, mat4, tips_in_base, webxr_joints};
use hp_world::render::{self, Camera, Cloth};
use hp_world::world::{self, HandPose, Look, Rng};

const TAIL_S: f64 = 3.0;
const T0_S: f64 = 1_739_000_000.0;

pub(crate) fn human_episode(k: &Kit, cfg: &Config, idx: usize, out: &Path) -> Result<()> {
    let mut rng = Rng::derive(cfg.seed, 1, idx as u64);
    let sc = draw_scene(&cfg.human, &mut rng);
    let look = world::look(&sc.object);
    let obj0 = k.table.cell_center(sc.placement)
        + Vector3::new(rng.range(-0.02, 0.02), rng.range(-0.02, 0.02), 0.0);
    let speedup = rng.range(cfg.human_speedup.0, cfg.human_speedup.1);
    let traj = k.plan(&sc.task, obj0, look.height_m, 1.0 / speedup, &mut rng);
    let n_frames = ((traj.duration_s + TAIL_S) * FPS).ceil() as usize;
    let sway = rng.range(0.0, cfg.sway_m);
    let sway_f = rng.range(0.2, 0.5);
    let head_pos0 = Vector3::from(H1_HEAD_POS_M);

    let dir = out
        .join("human")
        .join(format!("{}h{idx:04}_{}", cfg.id_prefix, sc.task));
    std::fs::create_dir_all(&dir)?;
    let stem = "episode_0";
    let mut poses = Poses::with_capacity(n_frames);
    let mut dropouts = Dropouts {
        rate: cfg.dropout_rate,
        left: 0,
        gap: false,
    };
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
    let stage = Stage {
        k,
        cloth: Cloth::new(&sc.background),
        look,
    };
    let (w, h) = cfg.human_camera;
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
        Some(native_writer(&dir, stem)?)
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
        vid_ts.push(T0_S + t + 0.004 + 0.002 * ((i * 7919 % 13) as f64 / 13.0));
        let frame = Frame {
            t,
            video_t: vid_ts[i],
            head_rot,
            head_pos,
            hands,
            tips,
            object_m: traj.object(ta),
        };
        let (gap, lost) = dropouts.next(&mut rng, i, n_frames);
        poses.record(i, &frame, gap, lost);
        if let Some(nw) = native.as_mut() {
            write_native_frame(nw, &mut small, &stage, &frame, gap, lost)?;
        }
        if !want_hat {
            continue;
        }
        // The stereo frame: both eyes, the object and both hands.
        let cam = Camera::looking(
            w,
            h,
            640.0 * w as f64 / 1280.0,
            head_pos,
            &head_rot,
            render::HEAD_CAMERA_PITCH_RAD,
        );
        for (eye, x0) in [(-render::EYE_OFFSET_M, 0usize), (render::EYE_OFFSET_M, w)] {
            let ec = cam.offset(eye);
            draw_human_view(&mut img, 2 * w, x0, &ec, &stage, &frame);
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
        write_hat(&dir, stem, &poses, &sc.description, &vid_ts)?;
    }
    write_json(
        &dir.join(format!("{stem}.labels.json")),
        &sc.labels("human"),
    )?;
    write_json(
        &dir.join(format!("{stem}.truth.json")),
        &json!({"kind": "human", "scene": sc, "speedup": speedup, "duration_s": traj.duration_s,
                "pose_t_s": poses.ts, "video_t_s": vid_ts,
                "unified": poses.truth_u.iter().map(|u| u.to_vec()).collect::<Vec<_>>(), "dropout_frames": poses.dropped, "gap_video_frames": poses.gaps}),
    )?;
    Ok(())
}

/// What every view of a human episode shares: the kit (table, hand geometry), the
/// tablecloth and the object's look.
struct Stage<'a> {
    k: &'a Kit,
    cloth: Cloth,
    look: Look,
}

/// One video frame of a human episode: its time and its video timestamp (s), the head,
/// the hands (with their fingertips in the hand-base frame) and the object.
struct Frame {
    t: f64,
    video_t: f64,
    head_rot: Rotation3<f64>,
    head_pos: Vector3<f64>,
    hands: [HandPose; 2],
    tips: [[Vector3<f64>; 5]; 2],
    object_m: Vector3<f64>,
}

/// Tracking dropouts, half of each kind: zero matrices (what the authors' capture
/// writes when tracking is lost) or a short gap (no pose frames recorded).
struct Dropouts {
    /// Probability per pose frame that a dropout starts.
    rate: f64,
    /// Frames left in the current dropout.
    left: usize,
    /// Whether the current dropout is a gap (else: lost).
    gap: bool,
}

impl Dropouts {
    /// Whether video frame `i` of `n` falls in a gap, and whether its tracking is lost.
    fn next(&mut self, rng: &mut Rng, i: usize, n: usize) -> (bool, bool) {
        if self.left == 0 && self.rate > 0.0 && i > 2 && i + 8 < n && rng.f64() < self.rate {
            self.left = 1 + (rng.next_u64() % 4) as usize;
            self.gap = rng.f64() < 0.5;
        }
        let dropping = self.left > 0;
        self.left = self.left.saturating_sub(1);
        (dropping && self.gap, dropping && !self.gap)
    }
}

/// The pose streams of the authors' layout (times, head and wrist matrices, hand
/// keypoints) and the ground truth beside them.
struct Poses {
    ts: Vec<f64>,
    head_mat: Vec<f64>,
    wrist_mat: [Vec<f64>; 2],
    keypoints: [Vec<f64>; 2],
    truth_u: Vec<[f64; 54]>,
    /// Pose frames whose tracking was lost.
    dropped: Vec<usize>,
    /// Video frames without a pose frame.
    gaps: Vec<usize>,
}

impl Poses {
    fn with_capacity(n_frames: usize) -> Poses {
        Poses {
            ts: Vec::with_capacity(n_frames),
            head_mat: Vec::with_capacity(n_frames * 16),
            wrist_mat: [
                Vec::with_capacity(n_frames * 16),
                Vec::with_capacity(n_frames * 16),
            ],
            keypoints: [
                Vec::with_capacity(n_frames * 75),
                Vec::with_capacity(n_frames * 75),
            ],
            truth_u: Vec::with_capacity(n_frames),
            dropped: Vec::new(),
            gaps: Vec::new(),
        }
    }

    /// Video frame `i`: no pose frame in a gap; zero matrices for the right wrist
    /// while tracking is lost.
    fn record(&mut self, i: usize, f: &Frame, gap: bool, lost: bool) {
        let wrists = [
            (f.hands[0].rot, f.hands[0].pos_m - f.head_pos),
            (f.hands[1].rot, f.hands[1].pos_m - f.head_pos),
        ];
        if lost {
            self.dropped.push(self.ts.len());
        }
        if gap {
            self.gaps.push(i);
            return;
        }
        self.truth_u
            .push(human_unified(&f.head_rot, &wrists, &f.tips));
        self.ts.push(T0_S + f.t);
        self.head_mat.extend(mat4(&f.head_rot, &f.head_pos));
        for (s, (rot, pos)) in wrists.iter().enumerate() {
            if lost && s == 1 {
                self.wrist_mat[s].extend([0.0; 16]);
            } else {
                self.wrist_mat[s].extend(mat4(rot, pos));
            }
            for p in webxr_joints(&f.tips[s]) {
                self.keypoints[s].extend([p.x, p.y, p.z]);
            }
        }
    }
}

/// The native capture's MCAP with its topics: raw XR poses and JPEG stereo.
fn native_writer(dir: &Path, stem: &str) -> Result<hp_logs::write::Ros2BagWriter> {
    let mut nw = hp_logs::write::Ros2BagWriter::create_file(dir, &format!("{stem}.mcap"))?;
    nw.topic("/xr/head", "geometry_msgs/PoseStamped")?;
    nw.topic("/xr/left_hand", "geometry_msgs/PoseArray")?;
    nw.topic("/xr/right_hand", "geometry_msgs/PoseArray")?;
    nw.topic("/camera/left/compressed", "foxglove_msgs/CompressedImage")?;
    nw.topic("/camera/right/compressed", "foxglove_msgs/CompressedImage")?;
    Ok(nw)
}

/// One frame of the native capture: the head and hand poses (none in a gap, no right
/// hand while tracking is lost) and both eyes as 320x240 JPEGs (`small` is their buffer).
fn write_native_frame(
    nw: &mut hp_logs::write::Ros2BagWriter,
    small: &mut [u8],
    stage: &Stage,
    f: &Frame,
    gap: bool,
    lost: bool,
) -> Result<()> {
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
    let t_ns = ((T0_S + f.t) * 1e9).round() as i64;
    let (hp, hq) = to_xr(&f.head_rot, &f.head_pos);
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
                let wrist_rot = f.hands[s].rot * h2i.inverse();
                for p in webxr_joints(&f.tips[s]).iter() {
                    let world = f.hands[s].pos_m + f.hands[s].rot * p;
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
    let scam = Camera::looking(
        320,
        240,
        640.0 / 3.0,
        f.head_pos,
        &f.head_rot,
        render::HEAD_CAMERA_PITCH_RAD,
    );
    for (eye, topic) in [
        (-0.06, "/camera/left/compressed"),
        (0.06, "/camera/right/compressed"),
    ] {
        let ec = scam.offset(eye);
        draw_human_view(small, 320, 0, &ec, stage, f);
        let vt = ((f.video_t) * 1e9).round() as i64;
        let jp = jpeg(small, 320, 240, 90)?;
        nw.write(
            topic,
            vt as u64,
            &hp_logs::write::foxglove_compressed_image(vt, topic, "jpeg", &jp),
        )?;
    }
    Ok(())
}

/// The authors' recording files: HDF5, meta, video timestamps (the mp4 is written
/// while rendering).
fn write_hat(
    dir: &Path,
    stem: &str,
    poses: &Poses,
    description: &str,
    vid_ts: &[f64],
) -> Result<()> {
    let ts = &poses.ts;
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
        .write_raw(&poses.head_mat)?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 4, 4])
        .create("rel_left_wrist_mat")?
        .write_raw(&poses.wrist_mat[0])?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 4, 4])
        .create("rel_right_wrist_mat")?
        .write_raw(&poses.wrist_mat[1])?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 25, 3])
        .create("rel_left_hand_keypoints")?
        .write_raw(&poses.keypoints[0])?;
    cmd.new_dataset::<f64>()
        .shape([n_frames, 25, 3])
        .create("rel_right_hand_keypoints")?
        .write_raw(&poses.keypoints[1])?;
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
fn draw_human_view(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    stage: &Stage,
    f: &Frame,
) {
    render::scene(
        img,
        stride,
        x0,
        cam,
        &stage.k.table,
        &stage.cloth,
        &stage.look,
        &f.object_m,
    );
    for s in 0..2 {
        let pts: Vec<Vector3<f64>> = webxr_joints(&f.tips[s])
            .iter()
            .map(|p| f.hands[s].pos_m + f.hands[s].rot * p)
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
