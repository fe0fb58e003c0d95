//! `evaluate`: offline metrics per (model, episode) and the per-axis tables. The metrics
//! are checked against a numpy transcription on hand-made episodes
//! (`scripts/evaluate_reference.py` → `tests/data/evaluate/cases.json`): the recorded
//! actions (`oracle`) score zero error and full success, the first state forever (`hold`)
//! scores what numpy says.

use std::collections::BTreeMap;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{Field, Row};
use serde_json::Value as J;

use crate::support::{Case, repo_root};

/// The rows of a flat Parquet table as name → value maps.
fn table(path: &std::path::Path) -> Vec<BTreeMap<String, Field>> {
    let r = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    r.get_row_iter(None)
        .unwrap()
        .map(|row: Result<Row, _>| {
            row.unwrap()
                .get_column_iter()
                .map(|(n, v)| (n.clone(), v.clone()))
                .collect()
        })
        .collect()
}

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

#[test]
fn metrics_match_their_numpy_transcription() {
    let fx: J = serde_json::from_str(
        &std::fs::read_to_string(repo_root().join("tests/data/evaluate/cases.json")).unwrap(),
    )
    .unwrap();
    let case = Case::new("evaluate-metrics");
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
