//! The synthetic world end to end: `synth` writes human recordings and robot bags,
//! `manifests/demo.toml` ingests them, and the canonical episodes reproduce synth's own
//! ground truth (human ≤ 1e-6; robot exactly the written joints and their FK).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use hp_core::kinematics::{Robot, RobotKind, TipConvention};
use serde_json::Value as J;

use crate::support::{Case, bin_dir, pipeline_bin, repo_root, synth};

fn read_json(p: &Path) -> J {
    serde_json::from_str(
        &std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
    )
    .unwrap()
}

fn demo_case(name: &str, synth_args: &[&str]) -> Case {
    let case = Case::new(name);
    let args: Vec<&str> = synth_args
        .iter()
        .copied()
        .chain(crate::support::SMALL_CAMERAS)
        .collect();
    synth(&case.dir.join("data/synth"), &args);
    std::fs::create_dir_all(case.dir.join("manifests")).unwrap();
    crate::support::tiny_dinov2(&case.dir.join("data/dinov2-tiny"));
    std::fs::write(
        case.dir.join("manifests/demo.toml"),
        crate::support::demo_without_test_set(),
    )
    .unwrap();
    let o = Command::new(pipeline_bin())
        .current_dir(&case.dir)
        .args(["-m", "manifests/demo.toml", "run"])
        .args(crate::support::demo_stages_but(&["train"]))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    case
}

fn files(dir: &Path, rel: &str, out: &mut BTreeMap<String, Vec<u8>>) {
    let mut es: Vec<_> = std::fs::read_dir(dir).unwrap().flatten().collect();
    es.sort_by_key(|e| e.file_name());
    for e in es {
        let r = format!("{rel}/{}", e.file_name().to_string_lossy());
        if e.path().is_dir() {
            files(&e.path(), &r, out);
        } else {
            out.insert(r, std::fs::read(e.path()).unwrap());
        }
    }
}

#[test]
fn synth_to_ingest_reproduces_the_ground_truth() {
    let case = demo_case(
        "synth-demo",
        &["--human", "3", "--robot", "2", "--seed", "5"],
    );
    let data = case.dir.join("data/synth");
    let out = case.dir.join("build/out");

    // Human: every output frame is the pose nearest its video frame, as written.
    let mut humans: Vec<PathBuf> = std::fs::read_dir(data.join("human"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    humans.sort();
    assert_eq!(humans.len(), 3);
    for dir in &humans {
        let id = format!("{}/episode_0", dir.file_name().unwrap().to_string_lossy());
        let truth = read_json(&dir.join("episode_0.truth.json"));
        let labels = read_json(&dir.join("episode_0.labels.json"));
        let vts: Vec<f64> =
            read_json(&dir.join("episode_0_vid_timestamps.json"))["video_frame_timestamps"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
        let pts: Vec<f64> = truth["pose_t_s"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for stage in ["human", "human_mcap"] {
            let ep = out.join(stage).join("episodes").join(&id);
            let meta = hp_episode::read_meta(&ep).unwrap();
            assert_eq!(meta.embodiment, "human");
            assert_eq!(
                meta.labels.background.as_deref(),
                labels["background"].as_str()
            );
            assert_eq!(
                meta.labels.placement,
                labels["placement"].as_u64().map(|p| p as u8)
            );
            assert_eq!(meta.description.as_deref(), labels["description"].as_str());
            assert_eq!(meta.cameras, vec!["left", "right"]);
            let frames = hp_episode::read_frames(&ep.join(hp_episode::FRAMES_FILE)).unwrap();
            assert_eq!(
                frames.len(),
                vts.len() - 90,
                "{id}: the 3 s stop gesture is dropped"
            );
            let nearest = |t: f64| {
                (0..pts.len())
                    .min_by(|&a, &b| (pts[a] - t).abs().total_cmp(&(pts[b] - t).abs()))
                    .unwrap()
            };
            let mut worst = 0.0f64;
            for (i, f) in frames.iter().enumerate() {
                let j = nearest(vts[i]);
                let want: Vec<f64> = truth["unified"][j]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                for (a, w) in f.action.iter().zip(&want) {
                    worst = worst.max((a - w).abs());
                }
                let jp = nearest(vts[i.saturating_sub(1)]);
                let prev: Vec<f64> = truth["unified"][jp]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                assert_eq!(
                    &f.state[0..6],
                    &[0.0; 6],
                    "the head slot of human states is zero"
                );
                for (s, p) in f.state.iter().zip(&prev).skip(6) {
                    worst = worst.max((s - p).abs());
                }
            }
            assert!(worst <= 1e-6, "{stage} {id}: {worst}");
        }
    }

    // Robot: joints as written, states their FK.
    let mut bags: Vec<PathBuf> = std::fs::read_dir(data.join("robot"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    bags.sort();
    assert_eq!(bags.len(), 2);
    for bag in &bags {
        let id = bag.file_name().unwrap().to_string_lossy().to_string();
        check_robot(
            &out.join("robot/episodes").join(&id),
            &read_json(&bag.join("truth.json")),
        );
    }
}

/// A robot episode holds the joints synth wrote (nearest each image stamp) and their FK.
fn check_robot(ep: &Path, truth: &J) {
    check_robot_kind(ep, truth, RobotKind::H1_2Inspire);
}

fn check_robot_kind(ep: &Path, truth: &J, kind: RobotKind) {
    let robot = Robot::new(kind).unwrap();
    let names: Vec<String> = truth["joint_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let js = truth["joint_states"].as_array().unwrap();
    let meta = hp_episode::read_meta(ep).unwrap();
    assert_eq!(meta.labels.embodiment.as_deref(), Some(kind.name()));
    assert_eq!(meta.embodiment, kind.name());
    assert_eq!(
        meta.labels.background.as_deref(),
        Some("wooden"),
        "the robot data is narrow"
    );
    assert!(matches!(meta.labels.placement, Some(3) | Some(5)));
    let frames = hp_episode::read_frames(&ep.join(hp_episode::FRAMES_FILE)).unwrap();
    assert!(frames.len() > 150, "{}: {}", ep.display(), frames.len());
    for f in &frames {
        // Images are stamped 5 ms before their log time; joint states every 20 ms.
        let stamp = meta.t0_ns + f.t_ns;
        let j = js
            .iter()
            .min_by_key(|j| (j["t_ns"].as_i64().unwrap() - stamp).abs())
            .unwrap();
        let q: Vec<f64> = j["position"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let by_name: BTreeMap<String, f64> = names.iter().cloned().zip(q.iter().copied()).collect();
        let names26: Vec<Option<String>> = robot.qpos26_names().unwrap();
        let want26: Vec<f64> = names26
            .iter()
            .map(|n| n.as_ref().map_or(0.0, |n| by_name[n]))
            .collect();
        assert_eq!(
            f.joint_pos.as_deref(),
            Some(&want26[..]),
            "{}",
            ep.display()
        );
        let mut full = robot.model.q_from_names(&by_name).unwrap();
        robot.model.apply_mimic(&mut full);
        let s = robot
            .unified_state(
                &full,
                [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                TipConvention::HatQuirk,
            )
            .unwrap();
        assert_eq!(f.state, s, "{}", ep.display());
    }
}

/// synth's ROS 2 bag, converted by rosbags to a ROS 1 bag (lz4) and a sqlite3 bag
/// (`scripts/synth_convert_ros.py`, committed in tests/data/synth-ros): all three ingest
/// to the truth and to the same bytes.
#[test]
fn synth_bags_in_every_ros_container_ingest_to_the_truth() {
    let data = repo_root().join("tests/data/synth-ros");
    let name = std::fs::read_dir(data.join("robot"))
        .unwrap()
        .flatten()
        .next()
        .unwrap()
        .file_name()
        .to_string_lossy()
        .to_string();
    let name = name.as_str();
    let case = Case::new("synth-ros");
    let paths = [
        data.join("robot").join(name),
        data.join("robot_ros1").join(format!("{name}.bag")),
        data.join("robot_sqlite3").join(name),
    ];
    let list: Vec<String> = paths
        .iter()
        .map(|p| format!("{:?}", p.display().to_string()))
        .collect();
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.a]
paths = [{}]
schema = "raw.robot-log/1"
with = {{ labels = "{{stem}}/labels.json" }}
[inputs.b]
paths = [{}]
schema = "raw.robot-log/1"
with = {{ labels = "{{stem}}.labels.json" }}
[inputs.c]
paths = [{}]
schema = "raw.robot-log/1"
with = {{ labels = "{{stem}}/labels.json" }}
[stages.a]
uses = "ingest-robot"
inputs = {{ logs = "inputs.a" }}
[stages.b]
uses = "ingest-robot"
inputs = {{ logs = "inputs.b" }}
[stages.c]
uses = "ingest-robot"
inputs = {{ logs = "inputs.c" }}
"#,
        list[0], list[1], list[2]
    ));
    case.pipeline(&["run"]).ok();
    let truth = read_json(&data.join("robot").join(name).join("truth.json"));
    let mut bytes = Vec::new();
    for stage in ["a", "b", "c"] {
        let ep = case
            .dir
            .join("build/out")
            .join(stage)
            .join("episodes")
            .join(name);
        check_robot(&ep, &truth);
        bytes.push((
            std::fs::read(ep.join(hp_episode::FRAMES_FILE)).unwrap(),
            std::fs::read(ep.join(hp_episode::IMAGES_FILE)).unwrap(),
        ));
    }
    assert!(
        bytes[0] == bytes[1] && bytes[1] == bytes[2],
        "the three containers give different episodes"
    );
}

#[test]
fn synth_is_deterministic_and_dropouts_are_repaired_and_counted() {
    let case = Case::new("synth-det");
    let cfg = case.dir.join("synth.toml");
    std::fs::write(
        &cfg,
        // Cameras smaller than the defaults (the same renderer and encoders at any size).
        "seed = 9\ndropout_rate = 0.04\nrobot_camera = [160, 120]\nhuman_camera = [640, 360]\n\
         [human]\nepisodes = 2\n[robot]\nepisodes = 1\n",
    )
    .unwrap();
    let cfg_s = cfg.display().to_string();
    let (a, b) = (case.dir.join("a"), case.dir.join("b"));
    synth(&a, &["--config", &cfg_s, "--jobs", "2"]);
    synth(&b, &["--config", &cfg_s, "--jobs", "1"]);
    let (mut fa, mut fb) = (BTreeMap::new(), BTreeMap::new());
    files(&a, "", &mut fa);
    files(&b, "", &mut fb);
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(v == &fb[k], "{k} differs between two runs");
    }
    // Another seed: other episodes.
    let c = case.dir.join("c");
    synth(&c, &["--config", &cfg_s, "--seed", "10"]);
    let mut fc = BTreeMap::new();
    files(&c, "", &mut fc);
    let hdf5 = |m: &BTreeMap<String, Vec<u8>>| -> Vec<Vec<u8>> {
        m.iter()
            .filter(|(k, _)| k.ends_with(".hdf5"))
            .map(|(_, v)| v.clone())
            .collect()
    };
    let (ha, hc) = (hdf5(&fa), hdf5(&fc));
    assert_eq!(ha.len(), hc.len());
    assert!(
        hc.iter().all(|v| !ha.contains(v)),
        "a different seed must give different episodes"
    );
    let summary = read_json(&a.join("summary.json"));
    assert_eq!(summary["episodes"], 3);
    // Ingest counts every dropped pose frame and interpolates it.
    let case2 = Case::new("synth-dropout");
    std::fs::create_dir_all(case2.dir.join("data")).unwrap();
    std::os::unix::fs::symlink(&a, case2.dir.join("data/synth")).unwrap();
    std::fs::create_dir_all(case2.dir.join("manifests")).unwrap();
    crate::support::tiny_dinov2(&case2.dir.join("data/dinov2-tiny"));
    std::fs::write(
        case2.dir.join("manifests/demo.toml"),
        crate::support::demo_without_test_set(),
    )
    .unwrap();
    let o = Command::new(pipeline_bin())
        .current_dir(&case2.dir)
        .args(["-m", "manifests/demo.toml", "run"])
        .args(crate::support::demo_stages_but(&["train"]))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut total = 0;
    for e in std::fs::read_dir(a.join("human")).unwrap().flatten() {
        let truth = read_json(&e.path().join("episode_0.truth.json"));
        let dropped = truth["dropout_frames"].as_array().unwrap().len() as u64;
        total += dropped;
        let id = format!("{}/episode_0", e.file_name().to_string_lossy());
        let meta =
            hp_episode::read_meta(&case2.dir.join("build/out/human/episodes").join(&id)).unwrap();
        assert_eq!(meta.repairs["poses_tracking_lost"], dropped, "{id}");
        assert_eq!(
            meta.repairs["poses_interpolated"] + meta.repairs["poses_held"],
            dropped,
            "{id}"
        );
    }
    assert!(total > 0, "the configured dropout rate produced dropouts");
    let gaps: usize = std::fs::read_dir(a.join("human"))
        .unwrap()
        .flatten()
        .map(|e| {
            read_json(&e.path().join("episode_0.truth.json"))["gap_video_frames"]
                .as_array()
                .unwrap()
                .len()
        })
        .sum();
    assert!(gaps > 0, "short gaps (unrecorded pose frames) occur too");
}

/// synth's robot episodes in the OpenTeleVision teleop layout (HDF5 + stereo mp4) ingest
/// to the joints and commands they were made from.
#[test]
fn synth_opentv_episodes_ingest_to_the_truth() {
    let case = Case::new("synth-opentv");
    let cfg = case.dir.join("synth.toml");
    std::fs::write(&cfg, "seed = 4\nrobot_opentv = true\nrobot_camera = [64, 48]\n[human]\nepisodes = 0\n[robot]\nepisodes = 1\n").unwrap();
    synth(
        &case.dir.join("data"),
        &["--config", &cfg.display().to_string()],
    );
    case.manifest(
        r#"schema = "hp.manifest/1"
[inputs.teleop]
glob = "data/robot_opentv/*/episode_*.hdf5"
schema = "raw.robot-log/1"
with = { meta = "{stem}_meta.json", video = "{stem}_stereo.mp4", video_timestamps = "{stem}_vid_timestamps.json", labels = "{stem}.labels.json" }
[stages.ingest]
uses = "ingest-robot"
inputs = { logs = "inputs.teleop" }
"#,
    );
    case.pipeline(&["run"]).ok();
    let dirs: Vec<PathBuf> = std::fs::read_dir(case.dir.join("data/robot_opentv"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert_eq!(dirs.len(), 1);
    let name = dirs[0].file_name().unwrap().to_string_lossy().to_string();
    let truth = read_json(&dirs[0].join("episode_0.truth.json"));
    let ep = case
        .dir
        .join("build/out/ingest/episodes")
        .join(&name)
        .join("episode_0");
    let meta = hp_episode::read_meta(&ep).unwrap();
    assert_eq!(meta.labels.background.as_deref(), Some("wooden"));
    let frames = hp_episode::read_frames(&ep.join(hp_episode::FRAMES_FILE)).unwrap();
    let q26 = truth["qpos26"].as_array().unwrap();
    assert_eq!(frames.len(), q26.len());
    let mut worst = 0.0f64;
    for (i, f) in frames.iter().enumerate() {
        for (a, b) in f
            .joint_pos
            .as_ref()
            .unwrap()
            .iter()
            .zip(q26[i].as_array().unwrap())
        {
            worst = worst.max((a - b.as_f64().unwrap()).abs());
        }
        for (a, b) in f
            .action
            .iter()
            .zip(truth["cmd_unified"][i].as_array().unwrap())
        {
            worst = worst.max((a - b.as_f64().unwrap()).abs());
        }
    }
    assert!(worst <= 1e-9, "{worst}");
}

/// The 5-DoF H1 (+ Inspire) through the same IK, bag writer and ingest.
#[test]
fn synth_h1_episodes_ingest_to_their_fk() {
    let case = Case::new("synth-h1");
    let cfg = case.dir.join("synth.toml");
    let text = "seed = 6\nrobot_kind = \"h1_inspire\"\nid_prefix = \"b_\"\nrobot_camera = [64, 48]\n[human]\nepisodes = 0\n[robot]\nepisodes = 1\n";
    // An id prefix that would leave the output folder is refused, naming the file.
    std::fs::write(&cfg, text.replace("\"b_\"", "\"../b_\"")).unwrap();
    let o = Command::new(bin_dir().join("synth"))
        .args(["generate", "--out"])
        .arg(case.dir.join("data"))
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("synth.toml") && err.contains("id_prefix"),
        "{err}"
    );
    // So is a camera no encoder takes: in the file (named), and on the command line.
    std::fs::write(&cfg, text.replace("[64, 48]", "[64, 8]")).unwrap();
    let refused = |args: &[&str]| {
        let o = Command::new(bin_dir().join("synth"))
            .args(["generate", "--out"])
            .arg(case.dir.join("data"))
            .args(args)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let err = refused(&["--config", &cfg.display().to_string()]);
    assert!(
        err.contains("synth.toml") && err.contains("robot_camera 64x8"),
        "{err}"
    );
    let err = refused(&["--human", "1", "--human-camera", "641x360"]);
    assert!(err.contains("human_camera 641x360"), "{err}");
    let err = refused(&["--human", "1", "--human-camera", "360x360"]);
    assert!(err.contains("wider than 5:4"), "{err}");
    assert!(!case.dir.join("data").exists(), "nothing written");
    std::fs::write(&cfg, text).unwrap();
    synth(
        &case.dir.join("data"),
        &["--config", &cfg.display().to_string()],
    );
    case.manifest(
        r#"schema = "hp.manifest/1"
[inputs.bags]
glob = "data/robot/*"
schema = "raw.robot-log/1"
with = { labels = "{stem}/labels.json" }
[stages.ingest]
uses = "ingest-robot"
inputs = { logs = "inputs.bags" }
params = { robot = "h1_inspire" }
"#,
    );
    case.pipeline(&["run"]).ok();
    for e in std::fs::read_dir(case.dir.join("data/robot"))
        .unwrap()
        .flatten()
    {
        let name = e.file_name().to_string_lossy().to_string();
        assert!(
            name.starts_with("b_r0000_"),
            "{name}: the config's id_prefix"
        );
        let truth = read_json(&e.path().join("truth.json"));
        check_robot_kind(
            &case.dir.join("build/out/ingest/episodes").join(&name),
            &truth,
            RobotKind::H1Inspire,
        );
    }
    // `--skip-existing` grows a world by new indices only: the same folder with another
    // world's settings is refused, naming what changed, and nothing is written.
    let first = case
        .dir
        .join("data/robot/b_r0000_grasp_horizontal/truth.json");
    let truth = std::fs::read(&first).unwrap();
    let cfg_s = cfg.display().to_string();
    let grow = ["--skip-existing", "--config", &cfg_s, "--robot", "2"];
    let err = refused(&[&grow[..], &["--robot-camera", "96x72"]].concat());
    assert!(
        err.contains("another world (robot_camera: [64,48] -> [96,72])"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_dir(case.dir.join("data/robot"))
            .unwrap()
            .count(),
        1
    );
    synth(&case.dir.join("data"), &grow);
    assert_eq!(
        std::fs::read_dir(case.dir.join("data/robot"))
            .unwrap()
            .count(),
        2
    );
    assert_eq!(
        std::fs::read(&first).unwrap(),
        truth,
        "the first episode kept"
    );
}
