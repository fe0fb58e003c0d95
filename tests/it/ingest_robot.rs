//! `ingest-robot` end to end through `pipeline`, on H1_2 teleop logs that rosbags wrote
//! (`scripts/robot_bag_fixtures.py`) in all five containers: the canonical episodes hold
//! exactly the joints, images and commands of `tests/data/robot/truth.json`, states are
//! the domain core's FK of those joints, and every container gives the same bytes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hp_core::geometry::{quaternion_from_wxyz, rot6d_from_rotation, rotation_from_quaternion};
use hp_core::kinematics::{H1_HEAD_POS_M, Robot, RobotKind, TipConvention};
use hp_core::layout;
use serde_json::Value as J;
use sha2::{Digest, Sha256};

use crate::support::{Case, repo_root};

const CONTAINERS: &[&str] = &[
    "h1_2_mcap",
    "h1_2_sqlite3",
    "h1_2_none.bag",
    "h1_2_bz2.bag",
    "h1_2_lz4.bag",
];

fn robot_data() -> PathBuf {
    repo_root().join("tests/data/robot")
}

fn truth() -> J {
    serde_json::from_str(&std::fs::read_to_string(robot_data().join("truth.json")).unwrap())
        .unwrap()
}

fn manifest(paths: &[PathBuf], extra: &str) -> String {
    let list: Vec<String> = paths
        .iter()
        .map(|p| format!("{:?}", p.display().to_string()))
        .collect();
    format!(
        r#"schema = "hp.manifest/1"

[inputs.logs]
paths = [{}]
schema = "raw.robot-log/1"
labels = {{ embodiment = "h1_2_inspire", task = "pour", description = "pour water into the cup" }}

[stages.ingest]
uses = "ingest-robot"
inputs = {{ logs = "inputs.logs" }}
{extra}
"#,
        list.join(", ")
    )
}

fn episode_dir(case: &Case, id: &str) -> PathBuf {
    case.dir.join("build/out/ingest/episodes").join(id)
}

fn nearest(ts: &[i64], t: i64) -> usize {
    (0..ts.len())
        .min_by_key(|&i| ((ts[i] - t).abs(), i))
        .unwrap()
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn pose_samples(t: &J, topic: &str) -> Vec<(i64, [f64; 3], [f64; 6])> {
    t["poses"][topic]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            let pos: Vec<f64> = p["position_m"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let o: Vec<f64> = p["orientation_xyzw"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let q = quaternion_from_wxyz(&[o[3], o[0], o[1], o[2]]).unwrap();
            (
                p["t_ns"].as_i64().unwrap(),
                [pos[0], pos[1], pos[2]],
                rot6d_from_rotation(&rotation_from_quaternion(&q)),
            )
        })
        .collect()
}

#[test]
fn every_container_ingests_to_the_written_truth() {
    let t = truth();
    let case = Case::new("ingest-robot");
    let paths: Vec<PathBuf> = CONTAINERS.iter().map(|c| robot_data().join(c)).collect();
    case.manifest(&manifest(&paths, ""));
    case.pipeline(&["run"]).ok();

    let robot = Robot::new(RobotKind::H1_2Inspire).unwrap();
    let names: Vec<String> = t["joint_state_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let qpos26: Vec<String> = t["qpos26_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let js = t["joint_states"].as_array().unwrap();
    let js_t: Vec<i64> = js.iter().map(|j| j["t_ns"].as_i64().unwrap()).collect();
    let images = t["images"].as_array().unwrap();
    let left = pose_samples(&t, "/teleop/left_wrist");
    let right = pose_samples(&t, "/teleop/right_wrist");
    let head = pose_samples(&t, "/teleop/head");
    let head_t: Vec<i64> = head.iter().map(|p| p.0).collect();

    let mut reference: Option<(Vec<u8>, Vec<u8>)> = None;
    for c in CONTAINERS {
        let id = c.trim_end_matches(".bag");
        let dir = episode_dir(&case, id);
        let meta = hp_episode::read_meta(&dir).unwrap();
        assert_eq!(meta.embodiment, "h1_2_inspire");
        assert_eq!(meta.description.as_deref(), Some("pour water into the cup"));
        assert_eq!(meta.frames, images.len() as u64, "{c}");
        assert_eq!(meta.image_size, Some([64, 48]));
        assert_eq!(meta.joint_names, qpos26);
        let first_stamp = images[0]["stamp_ns"].as_i64().unwrap();
        assert_eq!(meta.t0_ns, first_stamp, "{c}");
        let frames = hp_episode::read_frames(&dir.join(hp_episode::FRAMES_FILE)).unwrap();
        let mut ir = hp_episode::ImageReader::open(&dir.join(hp_episode::IMAGES_FILE)).unwrap();
        let mut states = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            let stamp = images[i]["stamp_ns"].as_i64().unwrap();
            assert_eq!(f.t_ns, stamp - first_stamp);
            // The image: the written JPEG, byte for byte.
            let row = ir.next_row().unwrap().unwrap();
            assert_eq!(f.image, Some(i as u32));
            assert_eq!(
                hex(&Sha256::digest(&row.left)),
                images[i]["sha256"].as_str().unwrap()
            );
            // The joints: the JointState nearest the image stamp, mapped by name.
            let j = &js[nearest(&js_t, stamp)];
            let pos: Vec<f64> = j["position"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let by_name: BTreeMap<String, f64> = names.iter().cloned().zip(pos).collect();
            let want26: Vec<f64> = qpos26.iter().map(|n| by_name[n]).collect();
            assert_eq!(f.joint_pos.as_deref(), Some(&want26[..]), "{c} frame {i}");
            // The state: FK of those joints, head from the nearest head command.
            let mut q = robot.model.q_from_names(&by_name).unwrap();
            robot.model.apply_mimic(&mut q);
            let h = head[nearest(&head_t, stamp)].2;
            let s = robot.unified_state(&q, h, TipConvention::HatQuirk).unwrap();
            assert_eq!(f.state, s, "{c} frame {i}");
            states.push(s);
            // The action: the wrists are the teleoperator's commands.
            for (side, cmds) in [("left", &left), ("right", &right)] {
                let ct: Vec<i64> = cmds.iter().map(|p| p.0).collect();
                let cmd = cmds[nearest(&ct, stamp)];
                let rot = layout::field(&format!("{side}_wrist_rot6d")).unwrap();
                let p = layout::field(&format!("{side}_wrist_pos_m")).unwrap();
                assert_eq!(f.action[rot.offset..rot.offset + 6], cmd.2);
                for (a, head_m) in H1_HEAD_POS_M.iter().enumerate() {
                    assert_eq!(f.action[p.offset + a], cmd.1[a] - head_m);
                }
            }
        }
        // Fingertips of the action are the next frame's measured ones.
        let tip = layout::field("left_thumb_tip_pos_m").unwrap();
        for i in 0..frames.len() - 1 {
            assert_eq!(
                frames[i].action[tip.offset..tip.offset + 3],
                states[i + 1][tip.offset..tip.offset + 3]
            );
        }
        assert!(ir.next_row().unwrap().is_none());
        // Every container gives the same frames and images, byte for byte.
        let bytes = (
            std::fs::read(dir.join(hp_episode::FRAMES_FILE)).unwrap(),
            std::fs::read(dir.join(hp_episode::IMAGES_FILE)).unwrap(),
        );
        match &reference {
            None => reference = Some(bytes),
            Some(r) => assert!(r == &bytes, "{c} differs from {}", CONTAINERS[0]),
        }
    }
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn bad_logs_are_quarantined_with_reasons_and_the_rest_completes() {
    let case = Case::new("ingest-robot-bad");
    let raw = case.dir.join("raw");
    let good = robot_data().join("h1_2_none.bag");
    let bytes = std::fs::read(&good).unwrap();
    let cut = write(&raw, "cut.bag", &bytes[..bytes.len() / 2]);
    let garbage = write(&raw, "garbage.bag", b"definitely not a bag");
    case.manifest(&manifest(&[good.clone(), cut, garbage], ""));
    let r = case.pipeline(&["run"]);
    assert_eq!(
        r.code, 0,
        "quarantine is not fatal by default: {}",
        r.stderr
    );
    let report = case.report();
    let q = report.quarantined();
    let reason = |id: &str| {
        q.iter()
            .find(|x| x["episode"] == id)
            .map(|x| x["reason"].as_str().unwrap().to_string())
            .unwrap_or_else(|| panic!("{id} not quarantined: {q:?}"))
    };
    assert!(
        reason("garbage").contains("unknown magic bytes"),
        "{}",
        reason("garbage")
    );
    let cut_reason = reason("cut");
    assert!(
        cut_reason.contains("readable") && cut_reason.contains("%"),
        "{cut_reason}"
    );
    assert!(hp_episode::read_meta(&episode_dir(&case, "h1_2_none")).is_ok());
    // A missing joint: the JointState lacks a qpos26 joint unless it is mapped.
    let case = Case::new("ingest-robot-map");
    case.manifest(&manifest(
        &[good],
        "params = { joint_map = [\"left_elbow_joint=nonexistent_joint\"], robot = \"h1_2_inspire\" }",
    ));
    case.pipeline(&["run"]);
    let q = case.report().quarantined();
    let reason = q[0]["reason"].as_str().unwrap();
    assert!(
        reason.contains("joint `left_elbow_joint` is missing"),
        "{reason}"
    );
}

#[test]
fn info_prints_counts_rates_and_problems() {
    let bin = crate::support::bin_dir().join("ingest-robot");
    let out = std::process::Command::new(&bin)
        .arg("info")
        .arg(robot_data().join("h1_2_mcap"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: J = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["topics"]["/joint_states"]["count"], 100);
    assert_eq!(j["topics"]["/joint_states"]["expected"], 100);
    let hz = j["topics"]["/joint_states"]["rate_hz"].as_f64().unwrap();
    assert!((hz - 50.0).abs() < 1e-6, "{hz}");
    assert_eq!(j["lost_messages"], 0);
}

/// The corrupt-input suite for robot logs (`tests/data/robot/corrupt/`, written by
/// rosbags with one defect each, `cases.json`): all in one run, so every bad episode
/// is quarantined or repaired with its reason while the others complete.
#[test]
fn corrupt_robot_logs_are_repaired_or_quarantined_precisely() {
    let dir = robot_data().join("corrupt");
    let cases: J =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let mut names: Vec<&String> = cases.as_object().unwrap().keys().collect();
    names.sort();
    let paths: Vec<PathBuf> = names.iter().map(|n| dir.join(n.as_str())).collect();
    let case = Case::new("ingest-robot-corrupt");
    case.manifest(&manifest(&paths, ""));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let q = case.report().quarantined();
    let reason = |id: &str| -> String {
        q.iter()
            .find(|x| x["episode"] == id)
            .map(|x| x["reason"].as_str().unwrap().to_string())
            .unwrap_or_else(|| panic!("{id} was not quarantined: {q:?}"))
    };
    assert_eq!(q.len(), 4, "{q:?}");
    assert!(reason("no_joint_states").contains("no messages on /joint_states"));
    assert!(reason("empty_topics").contains("no messages on /joint_states"));
    let r = reason("all_nan_joints");
    assert!(
        r.contains("all 50 on /joint_states rejected") && r.contains("`left_elbow_joint` is NaN"),
        "{r}"
    );
    assert!(reason("joint_renamed").contains("joint `left_elbow_joint` is missing"));

    let meta = |id: &str| hp_episode::read_meta(&episode_dir(&case, id)).unwrap();
    let repairs = |id: &str| meta(id).repairs;
    assert_eq!(meta("clean").frames, 30);
    assert!(
        repairs("clean").values().all(|&v| v == 0),
        "{:?}",
        repairs("clean")
    );

    // NaN joints: 10 states rejected; images near them lose their partner, counted.
    let m = meta("nan_joints");
    assert_eq!(m.repairs["joint_states_rejected"], 10);
    assert_eq!(m.frames + m.repairs["frames_unsynced"], 30);

    assert_eq!(repairs("zero_quaternion_cmd")["commands_rejected"], 5);
    let decreases = cases["stamp_reversal.bag"]["details"]["decrease_count"]
        .as_u64()
        .unwrap();
    assert_eq!(
        repairs("stamp_reversal")["joint_stamps_out_of_order"],
        decreases
    );

    // The 420 ms hole in the joint states: exactly the images farther than 50 ms from
    // every remaining joint state are dropped.
    let t = truth();
    let kept: Vec<i64> = cases["stamp_jump.bag"]["details"]["kept_indices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| {
            t["joint_states"][i.as_u64().unwrap() as usize]["t_ns"]
                .as_i64()
                .unwrap()
        })
        .collect();
    let far = (0..30)
        .filter(|&k| {
            let s = t["images"][k]["stamp_ns"].as_i64().unwrap();
            kept.iter().map(|j| (j - s).abs()).min().unwrap() > 50_000_000
        })
        .count() as u64;
    assert!(far > 5, "{far}");
    let m = meta("stamp_jump");
    assert_eq!(m.repairs["frames_unsynced"], far);
    assert_eq!(m.frames, 30 - far);

    assert_eq!(repairs("broken_jpeg")["images_undecodable"], 3);
    assert_eq!(meta("broken_jpeg").frames, 27);
    assert_eq!(repairs("absurd_image_size")["images_undecodable"], 1);
    assert_eq!(meta("absurd_image_size").image_size, Some([64, 48]));

    // The renamed joint ingests once the manifest maps its name.
    let case = Case::new("ingest-robot-renamed");
    case.manifest(&manifest(
        &[dir.join("joint_renamed.bag")],
        "params = { joint_map = [\"l_elbow=left_elbow_joint\"] }",
    ));
    case.pipeline(&["run"]).ok();
    assert_eq!(meta_of(&case, "joint_renamed").frames, 30);
}

fn meta_of(case: &Case, id: &str) -> hp_episode::EpisodeMeta {
    hp_episode::read_meta(&episode_dir(case, id)).unwrap()
}

/// A manifest ingesting the OpenTeleVision sessions under `dir` (`<session>/episode_*.hdf5`
/// with their meta, video and video timestamps).
fn opentv_manifest(dir: &Path) -> String {
    format!(
        r#"schema = "hp.manifest/1"
[inputs.teleop]
glob = {:?}
schema = "raw.robot-log/1"
with = {{ meta = "{{stem}}_meta.json", video = "{{stem}}_stereo.mp4", video_timestamps = "{{stem}}_vid_timestamps.json" }}
[stages.ingest]
uses = "ingest-robot"
inputs = {{ logs = "inputs.teleop" }}
"#,
        format!("{}/*/episode_*.hdf5", dir.display())
    )
}

/// The OpenTeleVision teleop HDF5 (`scripts/opentv_fixtures.py`, h5py + OpenCV): joints
/// from `/obs/qpos` through `teleop_qpos_layout` (hands mapped back from [0, 1]), on the
/// authors' clock (integer ms − 10), actions from the VR command, states their FK.
#[test]
fn opentv_teleop_hdf5_ingests_to_the_written_joints_and_commands() {
    let dir = repo_root().join("tests/data/opentv");
    let e: J =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let case = Case::new("ingest-opentv");
    case.manifest(&opentv_manifest(&dir));
    case.pipeline(&["run"]).ok();
    let robot = Robot::new(RobotKind::H1_2Inspire).unwrap();
    let session = e["session"].as_str().unwrap();
    for (name, ex) in e["episodes"].as_object().unwrap() {
        let ep = case
            .dir
            .join("build/out/ingest/episodes")
            .join(format!("{session}/{name}"));
        let meta = hp_episode::read_meta(&ep).unwrap_or_else(|err| panic!("{name}: {err}"));
        assert_eq!(meta.embodiment, "h1_2_inspire");
        assert_eq!(meta.cameras, vec!["left", "right"]);
        let nan: Vec<u64> = ex["qpos_nan_frame_indices"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(
            meta.repairs["joint_states_rejected"],
            nan.len() as u64,
            "{name}"
        );
        let t_ms: Vec<i64> = ex["timestamps_ms_int64_minus_offset"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_i64().unwrap())
            .collect();
        let vts: Vec<f64> = ex["video_timestamps_s"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let recs = ex["frames"].as_array().unwrap();
        let frames = hp_episode::read_frames(&ep.join(hp_episode::FRAMES_FILE)).unwrap();
        assert_eq!(
            frames.len(),
            vts.len(),
            "{name}: every video frame has poses within 50 ms"
        );
        let mut worst = (0.0f64, 0.0f64);
        for (i, f) in frames.iter().enumerate() {
            let tv = (vts[i] * 1e9).round() as i64;
            let pick = |valid: &dyn Fn(usize) -> bool| {
                (0..t_ms.len())
                    .filter(|&k| valid(k))
                    .min_by_key(|&k| ((t_ms[k] * 1_000_000 - tv).abs(), k))
                    .unwrap()
            };
            let qi = pick(&|k| !nan.contains(&(k as u64)));
            let ci = pick(&|_| true);
            let want_q: Vec<f64> = recs[qi]["qpos26"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let got_q = f.joint_pos.as_ref().unwrap();
            for (a, b) in got_q.iter().zip(&want_q) {
                worst.0 = worst.0.max((a - b).abs());
            }
            for (a, b) in f
                .action
                .iter()
                .zip(recs[ci]["action54"].as_array().unwrap())
            {
                worst.1 = worst.1.max((a - b.as_f64().unwrap()).abs());
            }
            let q = robot.q_from_qpos26(got_q).unwrap();
            let mut head = [0.0; 6];
            head.copy_from_slice(&f.action[0..6]);
            assert_eq!(
                f.state,
                robot
                    .unified_state(&q, head, TipConvention::HatQuirk)
                    .unwrap()
            );
        }
        assert!(worst.0 <= 1e-8 && worst.1 <= 1e-8, "{name}: {worst:?}");
    }
}

/// A raw `sensor_msgs/Image` camera (rgb8, from rosbags): its pixels, as written, are the
/// ones encoded to JPEG once.
#[test]
fn raw_image_topics_are_encoded_once() {
    let t = truth();
    let bag = robot_data().join("h1_2_mcap");
    let case = Case::new("ingest-robot-raw");
    case.manifest(&manifest(
        std::slice::from_ref(&bag),
        "params = { image_topics = [\"/cam/raw\"], jpeg_quality = 95 }",
    ));
    case.pipeline(&["run"]).ok();
    let dir = episode_dir(&case, "h1_2_mcap");
    let meta = hp_episode::read_meta(&dir).unwrap();
    let raws = t["raw_images"].as_array().unwrap();
    assert_eq!(meta.frames as usize, raws.len());
    assert_eq!(meta.image_size, Some([8, 6]));
    // The raw pixels through our decoder are the bytes rosbags wrote (sha256 in truth).
    let mut pixels: Vec<Vec<u8>> = Vec::new();
    hp_logs::read(&bag, &mut |_| {}, &mut |c, m| {
        if c.topic == "/cam/raw" {
            let v = hp_logs::Decoder::new(c).decode(&c.topic, m.data).unwrap();
            pixels.push(hp_logs::typed::raw_image(v).unwrap().data);
        }
        hp_logs::Flow::Continue
    })
    .unwrap();
    let mut ir = hp_episode::ImageReader::open(&dir.join(hp_episode::IMAGES_FILE)).unwrap();
    for (i, raw) in raws.iter().enumerate() {
        assert_eq!(
            hex(&Sha256::digest(&pixels[i])),
            raw["sha256"].as_str().unwrap()
        );
        let row = ir.next_row().unwrap().unwrap();
        let mut d = jpeg_decoder::Decoder::new(&row.left[..]);
        let px = d.decode().unwrap();
        let mad: f64 = px
            .iter()
            .zip(&pixels[i])
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / px.len() as f64;
        assert!(mad < 12.0, "frame {i}: mean abs difference {mad}");
    }
}

/// A small H1_2 robot bag from our own writer, for edge cases the fixture tools cannot
/// write (clocks past i64, escaping paths, mismatched eyes): every URDF joint at 0, a
/// 64×48 grey JPEG, the clock from `TINY_T0`.
struct TinyBag {
    w: hp_logs::write::Ros2BagWriter,
    names: Vec<String>,
    q: Vec<f64>,
    jpeg: Vec<u8>,
}

const TINY_T0: i64 = 1_700_000_000_000_000_000;

impl TinyBag {
    fn create(bag: &Path, cameras: &[&str]) -> TinyBag {
        let names = Robot::new(RobotKind::H1_2Inspire).unwrap().model.q_names;
        let mut w = hp_logs::write::Ros2BagWriter::create(bag).unwrap();
        w.topic("/joint_states", "sensor_msgs/JointState").unwrap();
        for c in cameras {
            w.topic(c, "sensor_msgs/CompressedImage").unwrap();
        }
        let jpeg = hp_episode::jpeg::encode_rgb(&vec![128u8; 64 * 48 * 3], 64, 48, 80).unwrap();
        TinyBag {
            w,
            q: vec![0.0; names.len()],
            names,
            jpeg,
        }
    }

    /// A joint state stamped `stamp_ns`, logged at `log_ns`.
    fn joints(&mut self, stamp_ns: i64, log_ns: u64) {
        let m = hp_logs::write::joint_state(stamp_ns, &self.names, &self.q);
        self.w.write("/joint_states", log_ns, &m).unwrap();
    }

    /// An image on `topic` stamped `stamp_ns`, logged at `log_ns` (the grey JPEG if none).
    fn image(&mut self, topic: &str, stamp_ns: i64, log_ns: u64, jpeg: Option<&[u8]>) {
        let m =
            hp_logs::write::compressed_image(stamp_ns, "cam", "jpeg", jpeg.unwrap_or(&self.jpeg));
        self.w.write(topic, log_ns, &m).unwrap();
    }
}

/// A log time past the i64 nanosecond clock (≥ 2^63 ns) on a message without a header
/// stamp (a joint state, an image and a command): each is rejected, counted and named in a
/// warning; the rest of the log ingests on its own clock. Before the fix the log time
/// wrapped to i64::MIN, paired the two bad messages into the first frame and overflowed
/// `t − t0` (a panic in debug builds, a garbage clock in release).
#[test]
fn log_times_past_the_i64_clock_are_rejected_not_overflowed() {
    let case = Case::new("ingest-robot-log-time");
    let bag = case.dir.join("bags/extreme_log_time");
    let mut tb = TinyBag::create(&bag, &["/cam/left/compressed"]);
    tb.w.topic("/teleop/head", "geometry_msgs/PoseStamped")
        .unwrap();
    let t0 = TINY_T0;
    let mut events: Vec<(i64, u8)> = (0..30).map(|i| (t0 + i * 20_000_000, 0)).collect();
    events.extend((0..18).map(|i| (t0 + i * 33_333_333, 1)));
    events.sort();
    for (t, kind) in events {
        match kind {
            0 => tb.joints(t, t as u64),
            _ => tb.image("/cam/left/compressed", t, t as u64, None),
        }
    }
    // No header stamp (0), the log time past the clock.
    let far = 1u64 << 63;
    tb.joints(0, far);
    tb.image("/cam/left/compressed", 0, far, None);
    let mut w = tb.w;
    w.write(
        "/teleop/head",
        u64::MAX,
        &hp_logs::write::pose_stamped(0, "pelvis", H1_HEAD_POS_M, [0.0, 0.0, 0.0, 1.0]),
    )
    .unwrap();
    w.finish().unwrap();
    case.manifest(&manifest(&[bag], ""));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(case.report().quarantined().is_empty());
    let dir = episode_dir(&case, "extreme_log_time");
    let meta = hp_episode::read_meta(&dir).unwrap();
    assert_eq!(
        meta.repairs["joint_states_rejected"], 1,
        "{:?}",
        meta.repairs
    );
    assert_eq!(meta.repairs["images_rejected"], 1, "{:?}", meta.repairs);
    assert_eq!(meta.repairs["commands_rejected"], 1, "{:?}", meta.repairs);
    assert_eq!(meta.t0_ns, t0);
    let frames = hp_episode::read_frames(&dir.join("frames.parquet")).unwrap();
    assert_eq!(frames.len(), 18);
    assert_eq!(frames[0].t_ns, 0);
    assert!(frames.windows(2).all(|w| w[1].t_ns > w[0].t_ns));
    assert!(frames.last().unwrap().t_ns < 1_000_000_000);
    let warned = std::fs::read_to_string(case.dir.join("build/reports/last-run.json")).unwrap();
    assert!(warned.contains("past the i64 clock"), "{warned}");
}

/// OpenTeleVision clocks that do not fit the i64 nanosecond clock: a teleop timestamp in
/// epoch milliseconds written as seconds (`/obs/timestamp`'s last), and a video timestamp of
/// 1e300 s. Each episode is quarantined with the file and frame named; before the fix
/// `ms × 1e6` overflowed (a panic in debug builds).
#[test]
fn opentv_clocks_past_the_i64_clock_are_quarantined_by_frame() {
    let src = repo_root().join("tests/data/opentv/602-opentv_fixture_h1_2-2025_02_12-10_15_30");
    let case = Case::new("ingest-opentv-clock");
    let dir = case.dir.join("teleop/s");
    std::fs::create_dir_all(&dir).unwrap();
    let mut last = 0;
    for (k, stem) in ["episode_0", "episode_1"].iter().enumerate() {
        for suffix in [".hdf5", "_meta.json", "_stereo.mp4", "_vid_timestamps.json"] {
            std::fs::copy(
                src.join(format!("{stem}{suffix}")),
                dir.join(format!("{stem}{suffix}")),
            )
            .unwrap();
        }
        if k == 0 {
            let f = hdf5_metno::File::open_rw(dir.join("episode_0.hdf5")).unwrap();
            let d = f.dataset("obs/timestamp").unwrap();
            let mut v: Vec<f64> = d.read_raw().unwrap();
            // The last one (the clock still increases).
            *v.last_mut().unwrap() *= 1000.0;
            last = v.len() - 1;
            d.write_raw(&v).unwrap();
        } else {
            let p = dir.join("episode_1_vid_timestamps.json");
            let mut j: J = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            j["video_frame_timestamps"][2] = serde_json::json!(1e300);
            std::fs::write(&p, j.to_string()).unwrap();
        }
    }
    case.manifest(&opentv_manifest(&case.dir.join("teleop")));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let q = case.report().quarantined();
    assert_eq!(q.len(), 2, "{q:?}");
    let item = |id: &str| -> &J {
        q.iter()
            .find(|x| x["episode"] == id)
            .unwrap_or_else(|| panic!("{id} not quarantined: {q:?}"))
    };
    let q0 = item("s/episode_0");
    assert_eq!(
        (&q0["file"], q0["frame"].as_u64()),
        (&J::from("episode_0.hdf5"), Some(last as u64))
    );
    assert!(
        q0["reason"]
            .as_str()
            .unwrap()
            .contains("epoch milliseconds written as seconds"),
        "{q0}"
    );
    let q1 = item("s/episode_1");
    assert_eq!(
        (&q1["file"], q1["frame"].as_u64()),
        (&J::from("episode_1_vid_timestamps.json"), Some(2))
    );
    assert!(
        q1["reason"]
            .as_str()
            .unwrap()
            .contains("video_frame_timestamps[2] = 1e300 s"),
        "{q1}"
    );
}

/// A rosbag2 folder whose `metadata.yaml` lists its data file as `../<file>` (or by an
/// absolute path) would read bytes outside the bag folder, outside the content digest:
/// the episode is quarantined, naming the entry; the same bag with the file inside ingests.
#[test]
fn bag_files_outside_the_bag_folder_are_rejected() {
    let case = Case::new("ingest-robot-escape");
    let write = |bag: &Path| {
        let mut tb = TinyBag::create(bag, &["/cam/left/compressed"]);
        for i in 0..10 {
            let t = TINY_T0 + i * 33_333_333;
            tb.joints(t, t as u64);
            tb.image("/cam/left/compressed", t, t as u64, None);
        }
        tb.w.finish().unwrap();
    };
    let bags = case.dir.join("bags");
    let mut paths = Vec::new();
    for (name, how) in [
        ("inside", None),
        ("dotdot", Some("../")),
        ("absolute", Some("/")),
    ] {
        let bag = bags.join(name);
        write(&bag);
        if let Some(how) = how {
            let meta = bag.join("metadata.yaml");
            let text = std::fs::read_to_string(&meta).unwrap();
            let file = std::fs::read_dir(&bag)
                .unwrap()
                .flatten()
                .map(|e| e.file_name().to_string_lossy().to_string())
                .find(|n| n.ends_with(".mcap"))
                .unwrap();
            // The data file moves out of the folder, metadata.yaml points at it.
            let outside = bags.join(format!("{name}-{file}"));
            std::fs::rename(bag.join(&file), &outside).unwrap();
            let target = match how {
                "../" => format!("../{name}-{file}"),
                _ => outside.display().to_string(),
            };
            assert!(text.contains(&file), "{text}");
            std::fs::write(&meta, text.replace(&file, &target)).unwrap();
        }
        paths.push(bag);
    }
    case.manifest(&manifest(&paths, ""));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let q = case.report().quarantined();
    assert_eq!(q.len(), 2, "{q:?}");
    for id in ["dotdot", "absolute"] {
        let x = q.iter().find(|x| x["episode"] == id).unwrap();
        let why = x["reason"].as_str().unwrap();
        assert!(
            why.contains("relative_file_paths[0]") && why.contains("leaves the bag folder"),
            "{id}: {why}"
        );
    }
    assert_eq!(meta_of(&case, "inside").frames, 10);
}

/// A stereo log whose right-eye JPEG at one frame claims 60000 × 60000 pixels (and
/// another a size unlike the left eye's): those frames are dropped and counted as
/// undecodable, never decoded at the claimed size; the other frames keep both eyes.
#[test]
fn a_right_eye_unlike_the_left_is_dropped_not_decoded() {
    let case = Case::new("ingest-robot-right-eye");
    let bag = case.dir.join("bags/stereo");
    let mut tb = TinyBag::create(&bag, &["/cam/left/compressed", "/cam/right/compressed"]);
    let other = hp_episode::jpeg::encode_rgb(&vec![128u8; 32 * 24 * 3], 32, 24, 80).unwrap();
    let mut absurd = tb.jpeg.clone();
    let sof = absurd.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    absurd[sof + 5..sof + 9].copy_from_slice(&[0xEA, 0x60, 0xEA, 0x60]);
    for i in 0..10 {
        let t = TINY_T0 + i * 33_333_333;
        tb.joints(t, t as u64);
        tb.image("/cam/left/compressed", t, t as u64, None);
        let right = match i {
            4 => Some(&absurd[..]),
            7 => Some(&other[..]),
            _ => None,
        };
        tb.image("/cam/right/compressed", t, t as u64, right);
    }
    tb.w.finish().unwrap();
    case.manifest(&manifest(
        &[bag],
        "params = { image_topics = [\"/cam/left/compressed\", \"/cam/right/compressed\"] }",
    ));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let m = meta_of(&case, "stereo");
    assert_eq!(m.repairs["images_undecodable"], 2, "{:?}", m.repairs);
    assert_eq!(m.frames, 8);
    assert_eq!(m.cameras, vec!["left", "right"]);
    let mut r = hp_episode::ImageReader::open(&episode_dir(&case, "stereo").join("images.parquet"))
        .unwrap();
    let mut n = 0;
    while let Some(row) = r.next_row().unwrap() {
        assert_eq!(
            hp_episode::jpeg_size(row.right.as_ref().unwrap()),
            Some((64, 48))
        );
        n += 1;
    }
    assert_eq!(n, 8);
}
