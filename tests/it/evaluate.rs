//! `evaluate`: offline metrics per (model, episode) and the per-axis tables. The metrics
//! are checked against a numpy transcription on hand-made episodes
//! (`scripts/evaluate_reference.py` → `tests/data/evaluate/cases.json`): the recorded
//! actions (`oracle`) score zero error and full success, the first state forever (`hold`)
//! scores what numpy says.

use std::collections::BTreeMap;
use std::path::Path;

use parquet::record::Field;
use serde_json::Value as J;

use crate::support::{Case, parquet_rows as table, repo_root};

fn f64_of(f: &Field) -> Option<f64> {
    match f {
        Field::Double(x) => Some(*x),
        Field::Null => None,
        other => panic!("not a double: {other:?}"),
    }
}

/// Write the fixture's episodes as canonical episodes (`eps/<id>`) and their truth as raw
/// logs (`truth/<id>/truth.json`).
fn write_cases(case: &Case, fx: &J) {
    for e in fx["episodes"].as_array().unwrap() {
        let id = e["id"].as_str().unwrap();
        let dir = case.dir.join("eps").join(id);
        std::fs::create_dir_all(&dir).unwrap();
        let vecs = |k: &str| -> Vec<[f64; 54]> {
            e[k].as_array()
                .unwrap()
                .iter()
                .map(|r| {
                    let v: Vec<f64> = r
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap())
                        .collect();
                    v.try_into().unwrap()
                })
                .collect()
        };
        let (state, action) = (vecs("state"), vecs("action"));
        let frames: Vec<hp_episode::Frame> = state
            .iter()
            .zip(&action)
            .enumerate()
            .map(|(i, (s, a))| hp_episode::Frame {
                t_ns: i as i64 * 33_333_333,
                state: *s,
                action: *a,
                joint_pos: None,
                image: None,
                state_hat_extras: None,
                action_hat_extras: None,
                hand_keypoints: None,
            })
            .collect();
        let mut meta = hp_episode::EpisodeMeta::new(
            id,
            "h1_2_inspire",
            hp_episode::Source {
                format: "test".into(),
                ..Default::default()
            },
        );
        meta.task = e["task"].as_str().map(str::to_string);
        meta.labels.task = meta.task.clone();
        meta.labels.split = e["split"].as_str().map(str::to_string);
        meta.labels.background = e["background"].as_str().map(str::to_string);
        meta.labels.object = e["object"].as_str().map(str::to_string);
        meta.labels.placement = e["placement"].as_u64().map(|p| p as u8);
        hp_episode::finish_episode(&dir, meta, &frames).unwrap();
        case.write(
            &format!("truth/{id}/truth.json"),
            &serde_json::json!({"kind": "robot", "grasp": e["grasp"]}).to_string(),
        );
    }
}

/// A case with the fixture's episodes and truth, evaluated by the baselines with the
/// fixture's parameters; returns the fixture.
fn fixture_case(name: &str) -> (Case, J) {
    let fx: J = serde_json::from_str(
        &std::fs::read_to_string(repo_root().join("tests/data/evaluate/cases.json")).unwrap(),
    )
    .unwrap();
    let case = Case::new(name);
    write_cases(&case, &fx);
    let p = &fx["params"];
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.tests]
glob = "eps/*"
schema = "hp.episode/1"
[inputs.truth]
glob = "truth/*"
schema = "raw.robot-log/1"
[stages.evaluate]
uses = "evaluate"
inputs = {{ episodes = "inputs.tests", truth = "inputs.truth" }}
params = {{ baselines = ["oracle", "hold"], baseline_chunk = {}, replan_margin = {}, success_mm = {} }}
"#,
        p["baseline_chunk"], p["replan_margin"], p["success_mm"]
    ));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    (case, fx)
}

#[test]
fn metrics_match_their_numpy_transcription() {
    let (case, fx) = fixture_case("evaluate-metrics");
    let out = case.dir.join("build/out/evaluate/report");
    let rows = table(&out.join("episodes.parquet"));
    let want = &fx["expected"];
    assert_eq!(
        rows.len(),
        8,
        "2 models × 4 test episodes (the training episode is skipped)"
    );
    let close = |a: f64, b: f64, what: &str| {
        assert!(
            (a - b).abs() <= 1e-9 * b.abs().max(1.0),
            "{what}: ours {a} vs numpy {b}"
        );
    };
    for row in &rows {
        let model = match &row["model"] {
            Field::Str(s) => s.clone(),
            f => panic!("{f:?}"),
        };
        let ep = match &row["episode"] {
            Field::Str(s) => s.clone(),
            f => panic!("{f:?}"),
        };
        let w = &want[&model]["episodes"][&ep];
        let what = format!("{model} {ep}");
        for k in ["l1", "wrist_pos_mm", "tip_mm", "goal_mm"] {
            close(
                f64_of(&row[k]).unwrap(),
                w[k].as_f64().unwrap(),
                &format!("{what} {k}"),
            );
        }
        // arccos near 1 loses digits on either side: orientation to 1e-6 degrees.
        let rot = f64_of(&row["wrist_rot_deg"]).unwrap();
        assert!(
            (rot - w["wrist_rot_deg"].as_f64().unwrap()).abs() <= 1e-6,
            "{what} wrist_rot_deg {rot} vs {}",
            w["wrist_rot_deg"]
        );
        match (f64_of(&row["hand_agreement"]), w["hand_agreement"].as_f64()) {
            (Some(a), Some(b)) => close(a, b, &format!("{what} hand_agreement")),
            (a, b) => assert_eq!(a, b, "{what} hand_agreement"),
        }
        for k in ["points", "steps"] {
            assert_eq!(row[k], Field::Long(w[k].as_i64().unwrap()), "{what} {k}");
        }
        assert_eq!(
            row["success"],
            Field::Bool(w["success"].as_bool().unwrap()),
            "{what}"
        );
        if model == "oracle" {
            for k in ["l1", "wrist_pos_mm", "tip_mm"] {
                assert_eq!(
                    f64_of(&row[k]),
                    Some(0.0),
                    "{what} {k}: the recorded actions"
                );
            }
            // acos of a trace within 1e-16 of 3: 1.5e-8 rad.
            assert!(rot <= 1e-6, "{what} wrist_rot_deg {rot}");
            assert_eq!(row["success"], Field::Bool(true));
        }
    }
    let m: J =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["schema"], "hp.evaluate/1");
    assert_eq!(m["episodes"], 4);
    for model in ["oracle", "hold"] {
        for (axis, cell) in want[model]["by_axis"].as_object().unwrap() {
            let got = &m["by_axis"][model][axis];
            assert_eq!(got["episodes"], cell["episodes"], "{model} {axis}");
            assert_eq!(got["successes"], cell["successes"], "{model} {axis}");
            for (a, b) in got["wilson95"]
                .as_array()
                .unwrap()
                .iter()
                .zip(cell["wilson95"].as_array().unwrap())
            {
                close(
                    a.as_f64().unwrap(),
                    b.as_f64().unwrap(),
                    &format!("{model} {axis} wilson"),
                );
            }
            for k in ["goal_mm", "l1"] {
                close(
                    got[k].as_f64().unwrap(),
                    cell[k].as_f64().unwrap(),
                    &format!("{model} {axis} {k}"),
                );
            }
        }
    }
    assert!(
        m["by_axis"]["hold"].get("ood_object").is_none(),
        "no such test episode"
    );
    // The report in the paper's shape: models as rows, I.D. and the O.O.D. axes as columns.
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| model | I.D. | O.O.D. background | O.O.D. object | O.O.D. placement |"),
        "{md}"
    );
    assert!(md.contains("| oracle | 2/2 = 100 %"), "{md}");
    let last: J = serde_json::from_str(&case.read("build/reports/last-run.json")).unwrap();
    eprintln!("{}", serde_json::to_string(&last["stages"]).unwrap());
}

/// A synthetic world (2 human, 2 robot episodes, `test` per axis, `seed`) in
/// `case.dir/world`, the tiny DINOv2 in `data/`, and the demo manifest pointed at them
/// with 3 training steps.
fn demo_with_test_set(case: &Case, test: u32, seed: u32) -> String {
    let o = std::process::Command::new(crate::support::bin_dir().join("synth"))
        .args(["generate", "--out"])
        .arg(case.dir.join("world"))
        .args(["--human", "2", "--robot", "2"])
        .args(["--test", &test.to_string(), "--seed", &seed.to_string()])
        .args(crate::support::SMALL_CAMERAS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    crate::support::tiny_dinov2(&case.dir.join("data/dinov2-tiny"));
    std::fs::read_to_string(repo_root().join("manifests/demo.toml"))
        .unwrap()
        .replace("data/synth/", "world/")
        .replace("[pipeline]\nroot = \"..\"\n", "")
        .replace("steps = 60,", "steps = 3,")
}

/// The demo manifest on a world with a held-out test set, its `train` stage expanded by a
/// `matrix` over two seeds: the instances `train@0`, `train@1` reach `evaluate` through one
/// `artifacts` port (`train.checkpoint` means all of them) beside the baselines; each
/// row is labelled by its parameters; a rerun is cached, and changing one matrix value
/// reruns only its instance and the evaluation. Matrix errors name the manifest line.
#[test]
fn a_matrix_of_train_instances_is_compared_per_axis() {
    let case = Case::new("evaluate-models");
    let demo = demo_with_test_set(&case, 1, 5);
    let demo = demo.replace(
        "baselines = [\"oracle\", \"hold\"]",
        "baselines = [\"oracle\", \"hold\"], sweep = \"h1_2_inspire\"",
    );
    assert!(
        demo.contains("sweep = "),
        "the demo's evaluate params changed"
    );
    let with_matrix = |seeds: &str| {
        demo.replace(
            "[stages.train]\nuses = \"train\"\n",
            &format!("[stages.train]\nuses = \"train\"\nmatrix = {{ seed = {seeds} }}\n"),
        )
    };
    case.manifest(&with_matrix("[0, 7]"));
    let r = case.pipeline(&["run", "evaluate"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let out = case.dir.join("build/out/evaluate/report");
    let m: J =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let names: Vec<&str> = m["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["train@0", "train@1", "oracle", "hold"]);
    assert_eq!(m["models"][1]["source"], "train@1.checkpoint");
    assert_eq!(m["models"][1]["params"], serde_json::json!({"seed": 7}));
    assert_eq!(m["models"][1]["label"], "train@1 (seed=7)");
    assert_eq!(m["models"][0]["kind"], "checkpoint");
    assert_eq!(m["episodes"], 4, "one test episode per axis");
    assert_eq!(m["episodes_with_truth"], 4);
    let rows = table(&out.join("episodes.parquet"));
    assert_eq!(rows.len(), 16);
    for name in &names {
        for axis in ["id", "ood_background", "ood_object", "ood_placement"] {
            let c = &m["by_axis"][name][axis];
            assert_eq!(c["episodes"], 1, "{name} {axis}");
            assert_eq!(c["scored"], 1, "{name} {axis}: the grasp is known");
            assert!(c["l1_norm"].is_number(), "{name} {axis}: {c}");
        }
        let grid = m["placement_heatmap"][name].as_array().unwrap();
        assert_eq!(grid.len(), 3);
        let scored: u64 = grid
            .iter()
            .flat_map(|r| r.as_array().unwrap())
            .map(|c| c["scored"].as_u64().unwrap())
            .sum();
        assert_eq!(scored, 4, "{name}: every test episode in one cell");
    }
    assert_eq!(m["by_axis"]["oracle"]["all"]["successes"], 4);
    assert_eq!(m["by_axis"]["hold"]["all"]["successes"], 0);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| train@1 (seed=7) |"), "{md}");
    // `sweep`: one family (`train`), a point per instance at its count of H1_2 training
    // episodes (from the checkpoint), the baselines left out; drawn in the browser.
    let sw = &m["sweep"];
    assert_eq!(sw["embodiment"], "h1_2_inspire");
    let series = sw["series"].as_array().unwrap();
    assert_eq!(series.len(), 1, "{sw}");
    assert_eq!(series[0]["family"], "train");
    let pts = series[0]["points"].as_array().unwrap();
    assert_eq!(pts.len(), 2, "{sw}");
    for (p, name) in pts.iter().zip(["train@0", "train@1"]) {
        assert_eq!(p["model"], name);
        let cfg: J =
            serde_json::from_str(&case.read(&format!("build/out/{name}/checkpoint/config.json")))
                .unwrap();
        let x = &cfg["provenance"]["train_episodes_by_embodiment"]["h1_2_inspire"];
        assert!(x.as_u64().is_some_and(|x| x >= 1), "{cfg}");
        assert_eq!(&p["x"], x);
        assert_eq!(p["scored"], m["by_axis"][name]["all"]["scored"]);
    }
    assert!(
        md.contains("## Success against training episodes of `h1_2_inspire`"),
        "{md}"
    );
    let (ok, dom, log) = chromium(&case.dir, &out.join("report.html"), &["--dump-dom"]);
    assert!(ok, "{log}");
    for id in ["plot-sweep-success", "plot-sweep-goal"] {
        assert_eq!(dom.matches(&format!("id=\"{id}\"")).count(), 1, "{id}");
    }
    assert_eq!(
        dom.matches("class=\"point\"").count(),
        2 * 2,
        "a marker per point and chart"
    );
    assert!(
        dom.contains(">training episodes of h1_2_inspire<"),
        "x axis label"
    );
    // The two checkpoints differ (seeds), so their rows do.
    let l1 = |model: &str| -> Vec<f64> {
        rows.iter()
            .filter(|r| r["model"] == Field::Str(model.into()))
            .map(|r| f64_of(&r["l1"]).unwrap())
            .collect()
    };
    assert_ne!(l1("train@0"), l1("train@1"));
    let ran = |case: &Case| -> BTreeMap<String, u64> {
        let last: J = serde_json::from_str(&case.read("build/reports/last-run.json")).unwrap();
        last["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| {
                (
                    s["stage"].as_str().unwrap().to_string(),
                    s["ran"].as_u64().unwrap(),
                )
            })
            .collect()
    };
    let before = std::fs::read(out.join("metrics.json")).unwrap();
    let r = case.pipeline(&["run", "evaluate"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let n = ran(&case);
    assert_eq!((n["train@0"], n["train@1"], n["evaluate"]), (0, 0, 0));
    // `pipeline run train` selects the whole family.
    let r = case.pipeline(&["run", "train"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr.contains("train@0") && r.stderr.contains("train@1"),
        "{}",
        r.stderr
    );
    // One matrix value changes: its instance and the evaluation rerun, nothing else.
    case.manifest(&with_matrix("[0, 8]"));
    let r = case.pipeline(&["run", "evaluate"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let n = ran(&case);
    assert_eq!((n["train@0"], n["train@1"], n["evaluate"]), (0, 1, 1));
    assert_ne!(std::fs::read(out.join("metrics.json")).unwrap(), before);
    // Matrix errors name the line.
    for (bad, why) in [("[]", "a non-empty array"), ("[\"x\"]", "parameter `seed`")] {
        case.manifest(&with_matrix(bad));
        let r = case.pipeline(&["run", "evaluate"]);
        assert_ne!(r.code, 0);
        assert!(
            r.stderr.contains("m.toml:") && r.stderr.contains(why),
            "{bad}: {}",
            r.stderr
        );
    }
    case.manifest(&demo.replace(
        "[stages.train]\nuses = \"train\"\n",
        "[stages.train]\nuses = \"train\"\nmatrix = { batch = [4, 8] }\n",
    ));
    let r = case.pipeline(&["run", "evaluate"]);
    assert!(r.stderr.contains("also set in `params`"), "{}", r.stderr);
}

/// `report.html` in a real browser: headless Chromium (Debian's `chromium`, which
/// `scripts/test.sh` installs) loads the page from disk without console errors, and the
/// DOM it builds holds every table and plot: the success and goal charts with a bar per
/// model and axis, axis labels and a legend, one 3×3 heat map per model.
/// `closed_loop = true`: every model also rolls out in the simulator, per test episode:
/// the recorded actions (`oracle`) through the authors' controller succeed, the first state
/// held (`hold`) never grasps, the trained checkpoint's rollouts all end with an outcome;
/// the tables per axis carry Wilson intervals and the report says it. One rollout run
/// alone by its scene id (`evaluate rollout`) gives the same row; temporal ensembling
/// queries every step and is as reproducible.
#[test]
fn closed_loop_rollouts_are_scored_per_axis() {
    let case = Case::new("evaluate-closed");
    let demo = demo_with_test_set(&case, 2, 9);
    assert!(
        demo.contains("closed_loop = true"),
        "the demo's evaluate has closed loops"
    );
    case.manifest(&demo);
    // One thread: the test episodes one after another.
    let with_threads = |n: &str, args: &[&str]| {
        let o = case
            .command(args)
            .env("RAYON_NUM_THREADS", n)
            .output()
            .unwrap();
        let r = crate::support::Run::from(o);
        assert_eq!(r.code, 0, "{}", r.stderr);
    };
    with_threads("1", &["run", "evaluate"]);
    let out = case.dir.join("build/out/evaluate/report");
    let m: J =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let cl = &m["closed_loop"];
    let rows = cl["rollouts"].as_array().unwrap();
    assert_eq!(rows.len(), 3 * 8, "3 models x 8 test episodes: {cl}");
    let all = |model: &str| &cl["by_axis"][model]["all"];
    assert_eq!(all("oracle")["rollouts"], 8);
    let oracle_ok = all("oracle")["successes"].as_u64().unwrap();
    let pours = rows
        .iter()
        .filter(|r| r["model"] == "oracle" && r["task"] == "pour")
        .count();
    eprintln!(
        "closed loop: {}",
        serde_json::to_string(&cl["by_axis"]).unwrap()
    );
    assert!(
        oracle_ok >= 7,
        "the recorded actions succeed in the simulator: {oracle_ok}/8 ({pours} pours)"
    );
    assert_eq!(all("hold")["successes"], 0);
    assert_eq!(all("hold")["outcomes"]["no_grasp"], 8);
    let ckpt = all("train");
    let n: u64 = ckpt["outcomes"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(n, 8, "{ckpt}");
    assert!(
        all("oracle")["wilson95"]
            .as_array()
            .is_some_and(|w| w.len() == 2)
    );
    for axis in ["id", "ood_background", "ood_object", "ood_placement"] {
        assert_eq!(cl["by_axis"]["oracle"][axis]["rollouts"], 2, "{axis}");
    }
    // The placement heat map counts every rollout once, in its scene's cell.
    for model in ["oracle", "hold", "train"] {
        let grid = cl["placement_heatmap"][model].as_array().unwrap();
        let (n, s): (u64, u64) = grid
            .iter()
            .flat_map(|r| r.as_array().unwrap())
            .map(|c| {
                (
                    c["rollouts"].as_u64().unwrap(),
                    c["successes"].as_u64().unwrap(),
                )
            })
            .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        assert_eq!(
            (n, s),
            (8, all(model)["successes"].as_u64().unwrap()),
            "{model}"
        );
    }
    // Per task: the tasks' rollouts and successes add up to the model's.
    for model in ["oracle", "hold", "train"] {
        let tasks = cl["by_task"][model].as_object().unwrap();
        let (n, s) = tasks
            .values()
            .map(|t| {
                (
                    t["all"]["rollouts"].as_u64().unwrap(),
                    t["all"]["successes"].as_u64().unwrap(),
                )
            })
            .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        assert_eq!(
            (n, s),
            (8, all(model)["successes"].as_u64().unwrap()),
            "{model}: {tasks:?}"
        );
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Closed-loop success"), "{md}");
    assert!(md.contains("Closed-loop success per task"), "{md}");
    assert!(
        md.contains("Closed-loop success per placement cell"),
        "{md}"
    );
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(
        html.contains("id=\"table-closed-loop\"") && html.contains("2/2 [34, 100]"),
        "closed loop in report.html"
    );
    // In a real browser: the closed-loop heat maps, one per model, nine cells each.
    let (ok, dom, log) = chromium(&case.dir, &out.join("report.html"), &["--dump-dom"]);
    assert!(ok, "{log}");
    for model in ["train", "oracle", "hold"] {
        assert_eq!(
            dom.matches(&format!("id=\"heatmap-closed-loop-{model}\""))
                .count(),
            1,
            "{model}"
        );
    }
    assert_eq!(
        dom.matches("class=\"cell\"").count(),
        2 * 3 * 9,
        "heat-map cells"
    );
    assert_eq!(
        dom.matches("id=\"table-closed-loop-task\"").count(),
        1,
        "the per-task table"
    );
    // The same rollouts again, on two threads (the episodes side by side): identical,
    // every file.
    let files = || -> Vec<(String, Vec<u8>)> {
        let mut v: Vec<_> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().path())
            .map(|p| {
                let name = p.file_name().unwrap().to_string_lossy().to_string();
                (name, std::fs::read(&p).unwrap())
            })
            .collect();
        v.sort();
        v
    };
    let before = files();
    assert!(
        before.len() >= 6,
        "{:?}",
        before.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    with_threads("2", &["run", "evaluate", "--force"]);
    let after = files();
    assert_eq!(before.len(), after.len());
    for (b, a) in before.iter().zip(&after) {
        assert!(b == a, "{}: the same bytes at one and two threads", b.0);
    }
    // The recorded rollouts (the episodes whose chunks are kept, every model) drawn by
    // `visualize`: the robot every step and the final state (steps + 1), head-camera
    // images, the outcome of the metrics' row.
    let r = case.pipeline(&["run", "visualize-eval"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let index: J = serde_json::from_str(
        &std::fs::read_to_string(
            case.dir
                .join("build/out/visualize-eval/recordings/index.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let mut drawn = 0;
    for rec in index["recordings"].as_array().unwrap() {
        let rolled = rec["rollouts"].as_object().unwrap();
        let chunked = !rec["predicted_models"].as_array().unwrap().is_empty();
        assert_eq!(!rolled.is_empty(), chunked, "{rec}");
        for (model, v) in rolled {
            let row = rows
                .iter()
                .find(|x| x["model"] == model.as_str() && x["episode"] == rec["episode"])
                .unwrap();
            assert_eq!(v["outcome"], row["outcome"], "{model}: {v}");
            assert_eq!(v["steps"].as_u64(), row["steps"].as_u64().map(|s| s + 1));
            assert!(v["images"].as_u64().unwrap() >= 1, "{v}");
            let plans = v["plans"].as_u64().unwrap();
            assert_eq!(plans > 0, model == "train", "{model}: {v}");
            drawn += 1;
        }
        assert!(
            case.dir
                .join("build/out/visualize-eval/recordings")
                .join(rec["file"].as_str().unwrap())
                .is_file()
        );
    }
    assert!(drawn >= 3, "no recorded rollouts drawn: {index}");
    // One rollout alone, by its scene id (the episode id), outside the pipeline: the same
    // row, for the checkpoint and both baselines.
    let episodes = case.dir.join("build/out/robot_test/episodes");
    let scene = rows[0]["episode"].as_str().unwrap();
    let rollout = |model: &[&str], extra: &[&str]| -> Vec<J> {
        let o = std::process::Command::new(crate::support::bin_dir().join("evaluate"))
            .arg("rollout")
            .args(model)
            .arg("--episode")
            .arg(episodes.join(scene))
            .arg("--truth")
            .arg(case.dir.join("world/robot_test"))
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let ckpt_dir = case.dir.join("build/out/train/checkpoint");
    let ckpt_dir = ckpt_dir.to_str().unwrap();
    let weights = case.dir.join("data/dinov2-tiny/model.safetensors");
    let weights = weights.to_str().unwrap();
    let ckpt = [
        "--checkpoint",
        ckpt_dir,
        "--name",
        "train",
        "--weights",
        weights,
    ];
    for (model, args) in [
        ("train", &ckpt[..]),
        ("oracle", &["--baseline", "oracle"][..]),
        ("hold", &["--baseline", "hold"][..]),
    ] {
        let want = rows
            .iter()
            .find(|r| r["model"] == model && r["episode"] == scene)
            .unwrap();
        assert_eq!(&rollout(args, &[])[0], want, "{model} on {scene} alone");
    }
    // Temporal ensembling (ACT's, k = 0.01): the policy is queried every step, and the
    // rollout is as reproducible; `--timings` says where the time went.
    let te = rollout(&ckpt, &["--temporal-ensemble", "0.01", "--timings"]);
    assert_eq!(te.len(), 2, "{te:?}");
    assert_eq!(te[0]["policy_queries"], te[0]["steps"], "{te:?}");
    let t = &te[1]["timings"];
    for k in [
        "render_s",
        "encode_s",
        "predict_s",
        "controller_s",
        "simulator_s",
        "rollouts_per_min",
    ] {
        assert!(t[k].as_f64().is_some_and(|x| x >= 0.0), "{k}: {t}");
    }
    assert_eq!(
        rollout(&ckpt, &["--temporal-ensemble", "0.01"])[0],
        te[0],
        "ensembled rollouts are reproducible"
    );
}

/// Headless Chromium on `page` with `extra` flags: (status ok, DOM on stdout, log).
fn chromium(dir: &Path, page: &Path, extra: &[&str]) -> (bool, String, String) {
    let browser = ["chromium", "chromium-browser"]
        .iter()
        .find(|b| {
            std::process::Command::new(b)
                .arg("--version")
                .output()
                .is_ok_and(|o| o.status.success())
        })
        .expect("no chromium on PATH: `apt-get install chromium` (scripts/test.sh does)");
    let url = format!("file://{}", std::fs::canonicalize(page).unwrap().display());
    let o = std::process::Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--enable-logging=stderr",
            "--v=0",
        ])
        .arg(format!(
            "--user-data-dir={}",
            dir.join("chromium-profile").display()
        ))
        .args(extra)
        .arg(&url)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&o.stderr).to_string();
    for bad in ["Uncaught", ":CONSOLE", "Failed to load", "net::ERR_"] {
        assert!(!log.contains(bad), "the page logged `{bad}`:\n{log}");
    }
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).to_string(),
        log,
    )
}

#[test]
fn the_html_report_renders_in_headless_chromium() {
    let (case, _) = fixture_case("evaluate-html");
    let page = case.dir.join("build/out/evaluate/report/report.html");
    let shot = case.dir.join("report.png");
    let (ok, dom, log) = chromium(&case.dir, &page, &["--dump-dom"]);
    assert!(ok, "{log}");
    let count = |needle: &str| dom.matches(needle).count();
    for id in [
        "table-success",
        "table-goal",
        "table-l1",
        "table-wrist-pos",
        "table-wrist-rot",
        "table-tip",
        "table-hand",
        "plot-success",
        "plot-goal",
        "heatmap-oracle",
        "heatmap-hold",
    ] {
        assert_eq!(count(&format!("id=\"{id}\"")), 1, "{id} in the DOM");
    }
    // 2 models × 3 axes with episodes, in each of the two charts.
    assert_eq!(count("class=\"bar\""), 2 * 2 * 3, "bars");
    assert_eq!(count("class=\"cell\""), 2 * 9, "heat-map cells");
    assert_eq!(count("class=\"legend-entry\""), 2 * 2 + 2 * 3, "legends");
    assert!(count("class=\"axis-label\"") >= 4 + 2, "axis labels");
    assert!(dom.contains(">I.D.<") && dom.contains(">O.O.D. placement<"));
    assert!(dom.contains(">oracle<") && dom.contains(">hold<"));
    // And it paints: a screenshot of the page is a real PNG.
    let (ok, _, log) = chromium(
        &case.dir,
        &page,
        &[
            &format!("--screenshot={}", shot.display()),
            "--window-size=1200,2400",
        ],
    );
    assert!(ok, "{log}");
    let png = std::fs::read(&shot).unwrap();
    assert_eq!(&png[1..4], b"PNG", "screenshot");
    assert!(
        png.len() > 20_000,
        "a near-empty screenshot: {} bytes",
        png.len()
    );
}
