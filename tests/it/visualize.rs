//! `visualize`: Rerun recordings of a selection of episodes (human raw recordings with
//! 25-joint hands, slowed and augmented; a robot bag with its FK skeleton; PH2D) and of
//! the dataset statistics, with the retargeted robot beside each episode. The Python `rerun-sdk` of the same version checks entity
//! paths, archetypes, timelines and row counts (`scripts/check_rrd.py`) when a Python
//! with it is present (`HP_PYTHON`, or the `target/py-check` venv `scripts/test.sh`
//! makes); the Rust side checks the index, the selection and the files.

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value as J;

use crate::support::{Case, repo_root};

fn manifest(case: &Case, params: &str) {
    let root = repo_root().join("tests/data");
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.rec]
paths = [{rec:?}]
schema = "raw.human-capture/1"
with = {{ meta = "{{stem}}_meta.json", video = "{{stem}}_stereo.mp4", video_timestamps = "{{stem}}_vid_timestamps.json" }}
[inputs.ph2d]
paths = [{ph2d:?}]
schema = "raw.human-capture/1"
[inputs.bag]
paths = [{bag:?}]
schema = "raw.robot-log/1"
[stages.human]
uses = "ingest-human"
inputs = {{ captures = ["inputs.rec", "inputs.ph2d"] }}
[stages.robot]
uses = "ingest-robot"
inputs = {{ logs = "inputs.bag" }}
params = {{ robot = "h1_2_inspire" }}
[stages.slow]
uses = "slow"
inputs = {{ episodes = "human.episodes" }}
[stages.augment]
uses = "augment"
inputs = {{ episodes = ["human.episodes", "robot.episodes"] }}
params = {{ every = 5 }}
[stages.episode-stats]
uses = "episode-stats"
inputs = {{ episodes = ["human.episodes", "robot.episodes"] }}
[stages.stats]
uses = "stats"
inputs = {{ stats = "episode-stats.stats" }}
[stages.retarget]
uses = "retarget"
inputs = {{ episodes = ["human.episodes", "robot.episodes"] }}
[stages.visualize]
uses = "visualize"
inputs = {{ episodes = ["human.episodes", "robot.episodes"], slowed = "slow.episodes", variants = "augment.variants", stats = "stats.report", retargeted = "retarget.retarget" }}
params = {params}
"#,
        rec = root
            .join("hat-recording/1900_hatrec_stereo-2025_02_11-22_20_48/episode_0.hdf5")
            .display()
            .to_string(),
        ph2d = root
            .join("ph2d/302-grasp_fixture_robot/processed_episode_0.hdf5")
            .display()
            .to_string(),
        bag = root.join("synth-ros/robot/r0000_cup_passing").display().to_string(),
    ));
}

fn index(case: &Case) -> J {
    serde_json::from_str(&case.read("build/out/visualize/recordings/index.json")).unwrap()
}

/// A Python that has `rerun-sdk` 0.36.3, if any.
fn python() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("HP_PYTHON").map(PathBuf::from),
        Some(repo_root().join("target/py-check/bin/python")),
    ];
    candidates.into_iter().flatten().find(|p| {
        Command::new(p)
            .args([
                "-c",
                "import rerun, sys; sys.exit(rerun.__version__ != '0.36.3')",
            ])
            .status()
            .is_ok_and(|s| s.success())
    })
}

#[test]
fn recordings_hold_the_documented_entities_and_the_python_sdk_agrees() {
    let case = Case::new("visualize-all");
    manifest(&case, "{ sample = 0 }");
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let idx = index(&case);
    assert_eq!(idx["schema"], "hp.visualize/1");
    assert_eq!(idx["rerun"], "0.36.3");
    assert_eq!(idx["dataset"], "dataset.rrd");
    let recs = idx["recordings"].as_array().unwrap();
    assert_eq!(recs.len(), 3, "sample = 0 records every episode");
    // No path of this machine in the index: each episode by its store object's digest.
    let text = case.read("build/out/visualize/recordings/index.json");
    assert!(
        !text.contains(&case.dir.display().to_string()),
        "an absolute path in index.json"
    );
    for r in recs {
        let d = r["episode_digest"].as_str().unwrap();
        let obj = case.dir.join("build/.hp/objects").join(&d[..2]).join(d);
        assert!(obj.join("frames.parquet").is_file(), "{}: {d}", r["file"]);
    }
    let by_emb = |e: &str| recs.iter().find(|r| r["embodiment"] == e).unwrap();
    let human = recs
        .iter()
        .find(|r| r["hand_keypoints"] == true)
        .expect("the raw recording's 25-joint hands");
    assert!(human["slowed_frames"].as_u64().unwrap() >= 4 * human["frames"].as_u64().unwrap() - 1);
    assert_eq!(human["variants"], 2);
    assert_eq!(human["augment_frames"].as_array().unwrap().len(), 3);
    let robot = by_emb("h1_2_inspire");
    assert_eq!(robot["robot_skeleton"], true);
    assert_eq!(robot["slowed_frames"], J::Null, "robots are not slowed");
    let ph2d = recs
        .iter()
        .find(|r| r["recoded_jpeg"] == true)
        .expect("PH2D's R/B-swapped JPEGs are shown in true colour");
    assert_eq!(ph2d["hand_keypoints"], false);
    assert_eq!(
        ph2d["robot_skeleton"], true,
        "PH2D robots: FK of the 26 qpos slots"
    );
    // Every episode was retargeted (humans onto HAT's H1, robots onto their own robot):
    // the robot is drawn beside the episode's hands and wrists.
    for r in recs {
        let want = if r["embodiment"] == "human" {
            "h1_inspire_hat"
        } else {
            r["embodiment"].as_str().unwrap()
        };
        assert_eq!(r["retargeted_to"], want, "{}", r["file"]);
    }
    let out = case.dir.join("build/out/visualize/recordings");
    for r in recs {
        let f = out.join(r["file"].as_str().unwrap());
        let head = std::fs::read(&f).unwrap();
        assert_eq!(&head[..4], b"RRF2", "{}: an .rrd file", f.display());
        assert!(
            r.get("bytes").is_none(),
            "the size of an .rrd varies between runs"
        );
        // Size within a small factor of the episode's JPEG bytes.
        let jpeg = r["images_parquet_bytes"].as_u64().unwrap() as f64;
        assert!((head.len() as f64) < 4.0 * jpeg + 2e6, "{}", f.display());
    }
    assert!(out.join("dataset.rrd").exists());
    match python() {
        Some(py) => {
            let o = Command::new(py)
                .arg(repo_root().join("scripts/check_rrd.py"))
                .arg(&out)
                .output()
                .unwrap();
            assert!(
                o.status.success(),
                "check_rrd.py:\n{}\n{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            );
        }
        None => eprintln!(
            "visualize: no Python with rerun-sdk 0.36.3 (set HP_PYTHON or run scripts/test.sh): the SDK check is skipped"
        ),
    }
}

#[test]
fn the_manifest_selects_by_label_by_id_and_by_seeded_sample() {
    let case = Case::new("visualize-select");
    manifest(
        &case,
        r#"{ sample = 1, seed = 3, select_labels = ["embodiment=human"] }"#,
    );
    case.pipeline(&["run"]).ok();
    let recs = index(&case)["recordings"].as_array().unwrap().clone();
    assert_eq!(recs.len(), 1);
    assert_eq!(recs[0]["embodiment"], "human");
    assert_eq!(index(&case)["selected_of"], 3);
    // The same seed picks the same episode; ids are always included.
    let again = Case::new("visualize-select-b");
    manifest(
        &again,
        r#"{ sample = 1, seed = 3, select_labels = ["embodiment=human"], select_ids = ["r0000_cup_passing"] }"#,
    );
    again.pipeline(&["run"]).ok();
    let ids: Vec<String> = index(&again)["recordings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["episode"].as_str().unwrap().to_string())
        .collect();
    assert!(ids.contains(&"r0000_cup_passing".to_string()));
    assert!(ids.contains(&recs[0]["episode"].as_str().unwrap().to_string()));
    assert_eq!(ids.len(), 2);
    // An unknown id is an error that names it.
    let bad = Case::new("visualize-select-bad");
    manifest(&bad, r#"{ select_ids = ["nope"] }"#);
    let r = bad.pipeline(&["run"]);
    assert_ne!(r.code, 0);
    assert!(r.stderr.contains("nope"), "{}", r.stderr);
}
