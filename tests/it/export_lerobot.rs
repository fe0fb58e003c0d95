//! `export-lerobot`: slowed human and robot episodes of a synthetic world → one LeRobot
//! dataset (codebase v3.0). The inventory is asserted in full (every file kind, every
//! frame, every video frame at pts k / fps), the values are the episodes' float32 values,
//! a second run gives the same bytes, and episodes at another frame rate are
//! quarantined with the reason while the export goes on. (lerobot itself opens the
//! export in `scripts/check_lerobot.py`; this test stays Python-free.)

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use parquet::record::Field;
use serde_json::Value as J;

use crate::support::{Case, parquet_rows as rows};

fn long(f: &Field) -> i64 {
    match f {
        Field::Long(x) => *x,
        other => panic!("not an int64: {other:?}"),
    }
}

fn floats(f: &Field) -> Vec<f32> {
    match f {
        Field::ListInternal(l) => l
            .elements()
            .iter()
            .map(|e| match e {
                Field::Float(x) => *x,
                other => panic!("not a float: {other:?}"),
            })
            .collect(),
        other => panic!("not a list: {other:?}"),
    }
}

fn string(f: &Field) -> Option<String> {
    match f {
        Field::Str(s) => Some(s.clone()),
        Field::Null => None,
        other => panic!("not a string: {other:?}"),
    }
}

/// The pts (s) of every packet of an mp4's video stream, sorted.
fn pts(video: &Path) -> Vec<f64> {
    let o = Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries"])
        .args(["packet=pts_time", "-of", "csv=p=0"])
        .arg(video)
        .output()
        .expect("ffprobe (Debian: ffmpeg) runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut v: Vec<f64> = String::from_utf8(o.stdout)
        .unwrap()
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    v.sort_by(f64::total_cmp);
    v
}

fn manifest(head: &str) -> String {
    format!(
        r#"{head}
[stages.slow]
uses = "slow"
inputs = {{ episodes = "human.episodes" }}

[stages.lerobot]
uses = "export-lerobot"
inputs = {{ episodes = ["slow.episodes", "robot.episodes"] }}
params = {{ x264_preset = "ultrafast" }}

# Each episode's cameras encoded ahead, at the export's size (the robot's 640x480: the
# human episode is scaled), and without a size (each episode's own).
[stages.videos]
uses = "lerobot-videos"
inputs = {{ episodes = ["slow.episodes", "robot.episodes"] }}
params = {{ x264_preset = "ultrafast", image_size = [640, 480] }}

[stages.videos_native]
uses = "lerobot-videos"
inputs = {{ episodes = ["slow.episodes", "robot.episodes"] }}
params = {{ x264_preset = "ultrafast" }}

# The same export again (its own task: the instance is part of the key), copying the
# videos encoded ahead.
[stages.again]
uses = "export-lerobot"
inputs = {{ episodes = ["slow.episodes", "robot.episodes"], videos = "videos.videos" }}
params = {{ x264_preset = "ultrafast" }}

# And from the videos at the episodes' own sizes: the human episode's do not fit, so it
# is encoded again here, with a warning that says which parameter to set.
[stages.partly]
uses = "export-lerobot"
inputs = {{ episodes = ["slow.episodes", "robot.episodes"], videos = "videos_native.videos" }}
params = {{ x264_preset = "ultrafast" }}

# 15 fps: the 30 fps robot episodes do not fit; each is quarantined, the export goes on.
[stages.lerobot15]
uses = "export-lerobot"
inputs = {{ episodes = "robot.episodes" }}
params = {{ fps = 15 }}
"#
    )
}

#[test]
fn lerobot_export_holds_every_frame_and_quarantines_what_it_cannot() {
    let case = Case::new("lerobot");
    let head =
        crate::support::synth_world_head(&case, (1, 2, 12), &["--human-camera", "640x360"], true);
    case.manifest(&manifest(&head));
    case.pipeline(&["run", "lerobot", "again", "partly", "lerobot15"])
        .ok();
    let report = case.report();
    assert_eq!(report.ran_cached("lerobot"), (1, 0));
    // Videos: all encoded by the plain export; all copied by the one wired to videos at
    // its size; the human episode's two encoded again by the one wired to native sizes.
    let counter = |stage: &str, what: &str| report.stage(stage)["counters"][what].as_u64();
    for (stage, reused, encoded) in [("lerobot", 0, 6), ("again", 6, 0), ("partly", 4, 2)] {
        assert_eq!(counter(stage, "videos_reused"), Some(reused), "{stage}");
        assert_eq!(counter(stage, "videos_encoded"), Some(encoded), "{stage}");
    }
    assert_eq!(counter("videos", "videos_written"), Some(6));
    assert_eq!(counter("videos", "episodes_rescaled"), Some(1));
    let warnings = report.stage("partly")["warnings"]
        .as_array()
        .unwrap()
        .clone();
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    let w = warnings[0].as_str().unwrap();
    assert!(
        w.contains("videos encoded again") && w.contains("image_size = [640, 480]"),
        "{w}"
    );
    assert!(
        report.stage("again")["warnings"]
            .as_array()
            .unwrap()
            .is_empty()
    );

    // The 15 fps export: both robot episodes quarantined, with the reason, nothing else.
    let q = report.quarantined();
    assert_eq!(q.len(), 2, "{q:?}");
    for item in &q {
        let reason = item["reason"].as_str().unwrap();
        assert!(
            reason.contains("median frame interval 33.3") && reason.contains("fps = 15"),
            "{reason}"
        );
    }
    let empty: J =
        serde_json::from_str(&case.read("build/out/lerobot15/lerobot/meta/info.json")).unwrap();
    assert_eq!(empty["total_episodes"], 0);

    // The episodes that went in, in order: the slowed human episode, then the robot ones.
    let out = case.dir.join("build/out");
    let root = out.join("lerobot/lerobot");
    let hp: J =
        serde_json::from_str(&case.read("build/out/lerobot/lerobot/hp-export.json")).unwrap();
    let ids: Vec<&str> = hp["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids.len(), 3);
    let dirs: Vec<std::path::PathBuf> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| {
            out.join(if i == 0 { "slow" } else { "robot" })
                .join("episodes")
                .join(id)
        })
        .collect();
    let metas: Vec<hp_episode::EpisodeMeta> = dirs
        .iter()
        .map(|d| hp_episode::read_meta(d).unwrap())
        .collect();
    assert_eq!(metas[0].embodiment, "human");
    assert_eq!(metas[1].embodiment, "h1_2_inspire");
    let frames: Vec<Vec<hp_episode::Frame>> = dirs
        .iter()
        .map(|d| hp_episode::read_frames(&d.join(hp_episode::FRAMES_FILE)).unwrap())
        .collect();
    let total: usize = frames.iter().map(Vec::len).sum();

    // info.json: the version lerobot checks, the totals it trusts, every feature.
    let info: J =
        serde_json::from_str(&case.read("build/out/lerobot/lerobot/meta/info.json")).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_episodes"], 3);
    assert_eq!(info["total_frames"], total as u64);
    assert_eq!(info["fps"], 30);
    assert_eq!(info["robot_type"], "h1_2_inspire+human");
    let features: Vec<&str> = info["features"]
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    for k in [
        "observation.state",
        "action",
        "observation.images.left",
        "observation.images.right",
        "hp.episode_id",
        "hp.embodiment",
        "hp.task",
        "hp.background",
        "hp.object",
        "hp.placement",
        "hp.split",
        "hp.t_ns",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ] {
        assert!(features.contains(&k), "info.json lacks {k}");
    }
    assert_eq!(
        info["features"]["observation.state"]["shape"],
        serde_json::json!([54])
    );
    let cam = &info["features"]["observation.images.left"];
    assert_eq!(cam["dtype"], "video");
    assert_eq!(cam["shape"], serde_json::json!([480, 640, 3]));
    assert_eq!(
        cam["names"],
        serde_json::json!(["height", "width", "channels"])
    );

    // tasks: the language descriptions, first seen first.
    let tasks = rows(&root.join("meta/tasks.parquet"));
    let mut want_tasks: Vec<String> = Vec::new();
    for m in &metas {
        let t = m.description.clone().unwrap();
        if !want_tasks.contains(&t) {
            want_tasks.push(t);
        }
    }
    let got_tasks: Vec<String> = tasks.iter().map(|r| string(&r["task"]).unwrap()).collect();
    assert_eq!(got_tasks, want_tasks);
    assert_eq!(info["total_tasks"], want_tasks.len() as u64);

    // meta/episodes and the data: one file per episode, rows in global index order, the
    // episodes' values as float32, our labels beside them; each camera's mp4 has a frame
    // per row at k / fps (lerobot's decoders allow 1e-4 s).
    let eps = rows(&root.join("meta/episodes/chunk-000/file-000.parquet"));
    assert_eq!(eps.len(), 3);
    let mut index = 0i64;
    for (e, (row, fr)) in eps.iter().zip(&frames).enumerate() {
        let n = fr.len() as i64;
        assert_eq!(long(&row["episode_index"]), e as i64);
        assert_eq!(long(&row["length"]), n);
        assert_eq!(long(&row["dataset_from_index"]), index);
        assert_eq!(long(&row["dataset_to_index"]), index + n);
        let data = rows(&root.join(format!("data/chunk-000/file-{e:03}.parquet")));
        assert_eq!(data.len(), fr.len(), "episode {e}");
        for (k, (r, f)) in data.iter().zip(fr).enumerate() {
            assert_eq!(long(&r["index"]), index + k as i64);
            assert_eq!(long(&r["frame_index"]), k as i64);
            assert_eq!(long(&r["episode_index"]), e as i64);
            assert_eq!(long(&r["hp.t_ns"]), f.t_ns);
            assert_eq!(r["timestamp"], Field::Float((k as f64 / 30.0) as f32));
            let s: Vec<f32> = f.state.iter().map(|&v| v as f32).collect();
            let a: Vec<f32> = f.action.iter().map(|&v| v as f32).collect();
            assert_eq!(floats(&r["observation.state"]), s, "episode {e} frame {k}");
            assert_eq!(floats(&r["action"]), a, "episode {e} frame {k}");
            assert_eq!(string(&r["hp.episode_id"]).as_deref(), Some(ids[e]));
            assert_eq!(
                string(&r["hp.embodiment"]),
                Some(metas[e].embodiment.clone())
            );
            assert_eq!(string(&r["hp.background"]), metas[e].labels.background);
            assert_eq!(
                long(&r["hp.placement"]),
                metas[e].labels.placement.map_or(-1, i64::from)
            );
        }
        for c in ["left", "right"] {
            let key = format!("observation.images.{c}");
            assert_eq!(long(&row[&format!("videos/{key}/file_index")]), e as i64);
            assert_eq!(
                row[&format!("videos/{key}/from_timestamp")],
                Field::Double(0.0)
            );
            let p = pts(&root.join(format!("videos/{key}/chunk-000/file-{e:03}.mp4")));
            assert_eq!(p.len(), fr.len(), "episode {e} {c}: a video frame per row");
            for (k, t) in p.iter().enumerate() {
                assert!(
                    (t - k as f64 / 30.0).abs() < 1e-4,
                    "episode {e} {c} frame {k}: {t}"
                );
            }
        }
        index += n;
    }

    // stats.json: every non-string feature, counts of every frame, images per channel.
    let stats: J =
        serde_json::from_str(&case.read("build/out/lerobot/lerobot/meta/stats.json")).unwrap();
    for (k, f) in info["features"].as_object().unwrap() {
        let s = &stats[k];
        if f["dtype"] == "string" {
            assert!(s.is_null(), "{k}: strings have no statistics");
            continue;
        }
        for stat in [
            "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
        ] {
            assert!(!s[stat].is_null(), "stats.json {k} lacks {stat}");
        }
        if f["dtype"] == "video" {
            assert_eq!(s["mean"].as_array().unwrap().len(), 3);
            assert_eq!(s["mean"][0], serde_json::json!([[s["mean"][0][0][0]]]));
        } else {
            assert_eq!(s["count"], serde_json::json!([total]), "{k}");
        }
    }
    let mean0: f64 = frames
        .iter()
        .flatten()
        .map(|f| f64::from(f.state[12] as f32))
        .sum::<f64>()
        / total as f64;
    let got = stats["observation.state"]["mean"][12].as_f64().unwrap();
    assert!((got - mean0).abs() < 1e-9, "{got} vs {mean0}");

    // Three runs, the same bytes: encoded here, copied, partly copied.
    let tree = |prefix: &str| -> BTreeMap<String, Vec<u8>> {
        case.outputs()
            .into_iter()
            .filter_map(|(k, v)| Some((k.strip_prefix(prefix)?.to_string(), v)))
            .collect()
    };
    let a = tree("/lerobot/");
    assert!(a.len() >= 13, "{:?}", a.keys().collect::<Vec<_>>());
    for other in ["/again/", "/partly/"] {
        let b = tree(other);
        assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
        for (k, v) in &a {
            assert!(v == &b[k], "{k} differs between lerobot and {other}");
        }
    }
}
