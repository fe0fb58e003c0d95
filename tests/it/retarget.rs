//! `retarget` (arms, mode `exact`): robot episodes → unified state → IK → FK reproduces
//! the state; human episodes run onto HAT's H1 with their per-frame errors; bad targets
//! (NaN, a degenerate rot6d) are counted per frame and the episode goes on.

use std::collections::BTreeMap;
use std::process::Command;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::RowAccessor;
use serde_json::{Value as J, json};

use crate::support::{Case, bin_dir, repo_root};

/// The folders below `dir` that hold a file `name` (ids with `/` nest their folders).
fn dirs_holding(dir: &std::path::Path, name: &str) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.join(name).is_file() {
            out.push(p);
        } else if p.is_dir() {
            out.extend(dirs_holding(&p, name));
        }
    }
    out
}

/// Every episode output of `stage`: (id, summary, dir).
fn outputs(case: &Case, stage: &str) -> Vec<(String, J, std::path::PathBuf)> {
    let dirs = dirs_holding(
        &case.dir.join("build/out").join(stage).join("retarget"),
        "retarget.json",
    );
    let mut out: Vec<_> = dirs
        .into_iter()
        .map(|d| {
            let v: J =
                serde_json::from_str(&std::fs::read_to_string(d.join("retarget.json")).unwrap())
                    .unwrap();
            (v["episode"].as_str().unwrap().to_string(), v, d)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The synthetic world's H1_2 episodes: their state came from FK of the logged joints, so
/// the arms can reach every frame: FK of the IK solution is within 1 mm and 1° on 99 % of
/// frames (the summary's p99), none is bad, every episode is followable. Human episodes
/// onto HAT's H1 run through with their errors reported.
#[test]
fn robot_states_round_trip_and_humans_get_per_frame_errors() {
    let case = Case::new("retarget");
    let head =
        crate::support::synth_world_head(&case, (2, 3, 8), &crate::support::SMALL_CAMERAS, true);
    case.manifest(&format!(
        "{head}
[stages.retarget]
uses = \"retarget\"
inputs = {{ episodes = \"robot.episodes\" }}
[stages.retarget_human]
uses = \"retarget\"
inputs = {{ episodes = \"human.episodes\" }}
params = {{ robot = \"h1_inspire_hat\" }}
[stages.retarget_authors]
uses = \"retarget\"
inputs = {{ episodes = [\"robot.episodes\", \"human.episodes\"] }}
params = {{ mode = \"authors\", robot = \"h1_inspire_hat\" }}
[stages.retarget_scaled]
uses = \"retarget\"
inputs = {{ episodes = \"robot.episodes\" }}
params = {{ head_offset_m = [0.2, 0.0, 0.51], scaling = 0.98 }}
"
    ));
    case.pipeline(&["run"]).ok();
    let ingested = |id: &str| {
        let p = case.dir.join("build/out/robot/episodes").join(id);
        hp_episode::read_frames(&p.join(hp_episode::FRAMES_FILE)).unwrap()
    };
    let robots = outputs(&case, "retarget");
    assert_eq!(robots.len(), 3);
    for (id, v, _) in &robots {
        let s = &v["summary"];
        assert_eq!(v["robot"], "h1_2_inspire", "{id}");
        assert_eq!(s["frames_bad_target"], 0, "{id}");
        assert_eq!(s["followable"], true, "{id}: {s}");
        assert!(s["frames_over_velocity"].is_u64(), "{id}");
        // Robot episodes have no landmarks: the hands come from the state's fingertips.
        assert_eq!(s["hands_from"], "fingertips", "{id}");
        assert_eq!(s["hands"]["left"]["frames"], s["frames"], "{id}");
        // H1_2's URDF gives every arm joint a velocity limit.
        let ratio = &s["sides"]["right"]["peak_speed_over_urdf_limit"];
        assert!(
            ratio.as_object().unwrap().values().all(J::is_number),
            "{ratio}"
        );
        for side in ["left", "right"] {
            let p99 = s["sides"][side]["pos_err_mm"]["p99"].as_f64().unwrap();
            let r99 = s["sides"][side]["rot_err_deg"]["p99"].as_f64().unwrap();
            assert!(
                p99 <= 1.0 && r99 <= 1.0,
                "{id} {side}: p99 {p99} mm, {r99} deg"
            );
        }
        eprintln!("{id}: {}", s["sides"]);
    }
    // The retargeted episode: the robot's full configuration per frame and its FK state,
    // whose wrists reproduce the followed state within 1 mm on 99 % of frames.
    for (id, _, dir) in &robots {
        let (meta, frames) = retargeted(dir);
        let src = ingested(id);
        assert_eq!(meta["embodiment"], "h1_2_inspire");
        assert_eq!(
            meta["transforms"].as_array().unwrap().last().unwrap()["stage"],
            "retarget"
        );
        assert_eq!(frames.len(), src.len());
        let nq = meta["joint_names"].as_array().unwrap().len();
        let close = frames
            .iter()
            .zip(&src)
            .filter(|(a, b)| {
                assert_eq!(a.joint_pos.as_ref().unwrap().len(), nq);
                wrist_gap(&a.state, &b.state).0 <= 1e-3
            })
            .count();
        assert!(
            close as f64 >= 0.99 * frames.len() as f64,
            "{id}: {close} of {} frames within 1 mm",
            frames.len()
        );
    }
    // The per-frame table: one row per frame, seven joints per arm.
    let (_, v, dir) = &robots[0];
    let table = dir.join("retarget.parquet");
    let r = SerializedFileReader::new(std::fs::File::open(&table).unwrap()).unwrap();
    assert_eq!(
        r.metadata().file_metadata().num_rows(),
        v["summary"]["frames"].as_i64().unwrap()
    );
    let row = r.get_row_iter(None).unwrap().next().unwrap().unwrap();
    assert_eq!(row.get_list(1).unwrap().len(), 7);
    assert!(row.get_double(3).unwrap() <= 1.0, "left error, frame 0");
    assert_eq!(row.get_int(17).unwrap(), 0, "over_velocity, frame 0");
    assert_eq!(
        row.get_list(16).unwrap().len(),
        26,
        "qpos26 of a robot frame"
    );
    let humans = outputs(&case, "retarget_human");
    assert_eq!(humans.len(), 2);
    let t = SerializedFileReader::new(
        std::fs::File::open(humans[0].2.join("retarget.parquet")).unwrap(),
    )
    .unwrap();
    let row = t.get_row_iter(None).unwrap().next().unwrap().unwrap();
    assert_eq!(row.get_list(10).unwrap().len(), 6, "q_hand_left");
    assert_eq!(row.get_list(16).unwrap().len(), 26, "qpos26");
    for (id, v, _) in &humans {
        let s = &v["summary"];
        assert_eq!(v["robot"], "h1_inspire_hat");
        assert!(s["frames"].as_u64().unwrap() > 0);
        assert!(s["sides"]["left"]["pos_err_mm"]["p50"].is_number(), "{id}");
        // Human captures carry hand landmarks: both hands are retargeted on every frame.
        assert_eq!(s["hands_from"], "landmarks", "{id}");
        for side in ["left", "right"] {
            assert_eq!(s["hands"][side]["frames"], s["frames"], "{id} {side} hand");
        }
        eprintln!("human {id} onto h1_inspire_hat: {s}");
    }
    // The authors' controller (filters, one pink step per frame, low-passes) on the same
    // episodes: it runs through, lags the targets, and its hands follow the landmarks.
    let authors = outputs(&case, "retarget_authors");
    assert_eq!(authors.len(), 5);
    for (id, v, _) in &authors {
        let s = &v["summary"];
        assert_eq!(v["mode"], "authors");
        assert_eq!(
            v["filters"],
            json!({"wrist": 0.5, "fingertips": 0.5, "output": 0.5})
        );
        assert_eq!(s["frames_bad_target"], 0, "{id}");
        let p50 = s["sides"]["left"]["pos_err_mm"]["p50"].as_f64().unwrap();
        assert!(p50.is_finite(), "{id}");
        eprintln!("authors mode {id}: {}", s["sides"]);
    }
    // The authors' target map (§5.1): x and y scaled, then the head offset added. With
    // the head 1 cm higher and scaling 0.98 the robot's FK wrists (its state subtracts its
    // own head position, 0.2 / 0 / 0.5) are (0.98 x, 0.98 y, z + 0.01) of the followed
    // state, within 1 mm wherever the stage reports the arm reached its target (synth's
    // horizontal grasp runs near the edge of the H1_2's workspace: 162 of 207 frames).
    let scaled = outputs(&case, "retarget_scaled");
    assert_eq!(scaled.len(), 3);
    for (id, v, dir) in &scaled {
        assert_eq!(
            v["target_map"],
            json!({"head_offset_m": [0.2, 0.0, 0.51], "scaling": 0.98})
        );
        assert_eq!(v["filters"], J::Null);
        let (_, frames) = retargeted(dir);
        let src = ingested(id);
        let mut want = Vec::with_capacity(src.len());
        for f in &src {
            let mut u = f.state;
            for side in hp_core::layout::Side::BOTH {
                let o = hp_core::layout::wrist_pos(side).offset;
                u[o] *= 0.98;
                u[o + 1] *= 0.98;
                u[o + 2] += 0.01;
            }
            want.push(u);
        }
        // Frames the stage reports as reached (both wrists within 0.5 mm of its targets):
        // there its targets must be the scaled, raised ones, not the unscaled ones.
        let t =
            SerializedFileReader::new(std::fs::File::open(dir.join("retarget.parquet")).unwrap())
                .unwrap();
        let reached: Vec<bool> = t
            .get_row_iter(None)
            .unwrap()
            .map(|r| {
                let r = r.unwrap();
                [3, 4]
                    .iter()
                    .all(|&c| r.get_double(c).is_ok_and(|e| e <= 0.5))
            })
            .collect();
        assert_eq!(reached.len(), frames.len());
        let n_reached = reached.iter().filter(|r| **r).count();
        let (mut at_scaled, mut at_unscaled) = (0, 0);
        for ((f, w), (u, r)) in frames.iter().zip(&want).zip(src.iter().zip(&reached)) {
            if *r {
                at_scaled += (wrist_gap(&f.state, w).0 <= 1e-3) as usize;
                at_unscaled += (wrist_gap(&f.state, &u.state).0 <= 1e-3) as usize;
            }
        }
        eprintln!(
            "{id}: {n_reached} of {} frames reached, {at_scaled} at the scaled target",
            frames.len()
        );
        assert!(2 * n_reached >= frames.len(), "{id}: {n_reached} reached");
        assert_eq!(at_scaled, n_reached, "{id}");
        assert_eq!(at_unscaled, 0, "{id}");
    }
}

/// NaN wrists and a zero rot6d are counted per frame with their reason, the warm start
/// carries over, the other frames are solved; quarantining an unfollowable episode names
/// the counts.
#[test]
fn bad_targets_are_counted_and_the_episode_goes_on() {
    let case = Case::new("retarget-bad");
    // A robot episode of the synthetic world, through ingest, as the stage's input.
    let head =
        crate::support::synth_world_head(&case, (1, 1, 9), &crate::support::SMALL_CAMERAS, true);
    case.manifest(&head);
    case.pipeline(&["run"]).ok();
    let robot = std::fs::read_dir(case.dir.join("build/out/robot/episodes"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let ep = case.dir.join("bad-episode");
    std::fs::create_dir_all(&ep).unwrap();
    for f in [hp_episode::META_FILE, hp_episode::IMAGES_FILE] {
        std::fs::copy(robot.join(f), ep.join(f)).unwrap();
    }
    let mut frames = hp_episode::read_frames(&robot.join(hp_episode::FRAMES_FILE)).unwrap();
    let n = frames.len();
    frames[3].state[15] = f64::NAN; // right wrist rot6d
    frames[4].state[22] = f64::INFINITY; // right wrist position (y)
    for v in &mut frames[5].state[6..12] {
        *v = 0.0; // left wrist rot6d: no rotation
    }
    hp_episode::write_frames(&ep.join(hp_episode::FRAMES_FILE), &frames).unwrap();
    let run = |params: J, tag: &str| -> (i32, J) {
        let out = case.dir.join(format!("out-{tag}"));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        let mut p: BTreeMap<String, J> = serde_json::from_value(json!({
            "robot": "auto", "mode": "exact", "source": "state", "unreachable_mm": 10.0,
            "unreachable_deg": 10.0, "max_unreachable_fraction": 0.05,
            "quarantine_unfollowable": false, "tips": "hat", "head_offset_m": [0.2, 0.0, 0.5],
            "scaling": 1.0, "wrist_filter": 0.5, "fingertip_filter": 0.5, "output_filter": 0.5,
        }))
        .unwrap();
        for (k, v) in params.as_object().unwrap() {
            p.insert(k.clone(), v.clone());
        }
        let job = json!({
            "schema": "hp.job/2", "stage": "retarget", "version": 4, "instance": "retarget",
            "kind": "map", "key": "0", "episode": "bad", "params": p,
            "inputs": {"episodes": {"kind": "episode", "episode": {"id": "bad", "path": ep, "digest": "0"}}},
            "outputs": {"retarget": out}, "report": case.dir.join(format!("report-{tag}.json")),
        });
        let jf = case.dir.join(format!("job-{tag}.json"));
        std::fs::write(&jf, job.to_string()).unwrap();
        let o = Command::new(bin_dir().join("retarget"))
            .args(["run", "--job"])
            .arg(&jf)
            .output()
            .unwrap();
        let report: J = serde_json::from_str(
            &std::fs::read_to_string(case.dir.join(format!("report-{tag}.json"))).unwrap(),
        )
        .unwrap();
        let _ = out;
        (o.status.code().unwrap(), report)
    };
    let (code, report) = run(json!({}), "label");
    assert_eq!(code, 0, "{report}");
    assert_eq!(report["counters"]["frames_bad_target"], 3, "{report}");
    assert_eq!(report["counters"]["frames"], n as u64);
    let side: J = serde_json::from_str(
        &std::fs::read_to_string(case.dir.join("out-label/retarget.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(side["summary"]["frames_bad_target"], 3);
    let t = SerializedFileReader::new(
        std::fs::File::open(case.dir.join("out-label/retarget.parquet")).unwrap(),
    )
    .unwrap();
    let rows: Vec<_> = t.get_row_iter(None).unwrap().map(|r| r.unwrap()).collect();
    let why = |i: usize| {
        rows[i]
            .get_string(9)
            .map(|s| s.to_string())
            .unwrap_or_default()
    };
    assert!(why(3).contains("right wrist"), "{}", why(3));
    assert!(
        why(4).contains("right wrist") && why(4).contains("finite"),
        "{}",
        why(4)
    );
    assert!(why(5).contains("left wrist"), "{}", why(5));
    assert!(rows[6].get_string(9).is_err(), "frame 6 is fine");
    assert!(rows[6].get_double(3).unwrap() <= 1.0);
    // Unfollowable by a strict threshold, and quarantined when asked.
    let (code, report) = run(
        json!({"max_unreachable_fraction": 0.0, "quarantine_unfollowable": true}),
        "quarantine",
    );
    assert_eq!(code, 1, "{report}");
    let msg = report.to_string();
    assert!(msg.contains("3 bad of"), "{msg}");
}

/// The Inspire hand against `dex_retargeting` (`scripts/hand_retarget_reference.py`, its
/// VectorOptimizer with HAT's 7 vectors, scales, projection and bounds), on two sets of
/// human hand trajectories: `inspire_vectors.json` (49 frames per hand between the WebXR
/// IWER poses of oracle-data and HAT's gestures, 14 and 12 of them projected) and
/// `inspire_vectors_synth.json` (102 frames per hand of the synthetic world's 25-joint
/// hands, two episodes' `hand_keypoints`). Our FK of the tips equals pinocchio's at its
/// solutions; our targets and projection flags are its; along each trajectory
/// (warm-started, as it is) our objective is ≤ its + 1 % on every frame (measured: worst
/// ratio 0.99998 and 1.0000), and our fingertip errors are no worse at p50 / p95 (mm,
/// ours vs dex: IWER left 20.74 / 62.33 vs 21.10 / 62.33, right 22.43 / 53.64 vs
/// 22.43 / 55.88; synth left 20.66 / 39.95 vs 20.66 / 39.95, right 10.87 / 39.95 vs
/// 10.89 / 39.95).
#[test]
fn hands_match_dex_retargeting() {
    for fixture in ["inspire_vectors.json", "inspire_vectors_synth.json"] {
        hands_match_dex_on(fixture);
    }
}

fn hands_match_dex_on(fixture: &str) {
    use hp_core::hand::{HandOptions, HandRetargeter};
    use hp_core::kinematics::{Robot, RobotKind, Side};
    let path = repo_root().join("tests/data/retarget").join(fixture);
    let fx: J = serde_json::from_str(
        &std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap();
    let robot = Robot::new(RobotKind::from_name("h1_inspire_hat").unwrap()).unwrap();
    let f64s = |v: &J| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    for side in [Side::Left, Side::Right] {
        let h = &fx["hands"][side.name()];
        let hr = HandRetargeter::new(&robot, side).unwrap();
        let opts = HandOptions::for_side(side);
        assert_eq!(
            opts.projection_threshold_m,
            h["projection_threshold_m"].as_f64().unwrap()
        );
        for (k, b) in h["opt_bounds"].as_array().unwrap().iter().enumerate() {
            assert_eq!(
                hr.bounds[k],
                (b[0].as_f64().unwrap(), b[1].as_f64().unwrap()),
                "bound {k}"
            );
        }
        let frames = h["frames"].as_array().unwrap();
        let mut last: Option<[f64; 6]> = None;
        let (mut ours_err, mut dex_err) = (Vec::new(), Vec::new());
        let mut worst_ratio = 0.0f64;
        let mut fk_diff = 0.0f64;
        for f in frames {
            let lm: Vec<f64> = f["landmarks"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(f64s)
                .collect();
            let qd: Vec<f64> = f64s(&f["q_star"]);
            let qd: [f64; 6] = qd.try_into().unwrap();
            // FK at dex's solution.
            let tips = hr.tips(&qd).unwrap();
            for (t, want) in tips.iter().zip(f["robot_tips"].as_array().unwrap()) {
                let w = f64s(want);
                fk_diff = fk_diff.max((0..3).map(|a| (t[a] - w[a]).abs()).fold(0.0, f64::max));
            }
            let tg = hr.targets(&lm, &opts).unwrap();
            let proj: Vec<bool> = f["projected"]
                .as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_bool().unwrap())
                .collect();
            assert_eq!(tg.projected.to_vec(), proj, "frame {}", f["index"]);
            let e_dex = hr.objective(&qd, &tg, &opts).unwrap();
            let want = f["objective_numpy"].as_f64().unwrap();
            assert!(
                (e_dex - want).abs() <= 1e-9 * want.max(1.0),
                "E(q_dex) {e_dex} vs {want}"
            );
            let s = hr.solve(&lm, last.as_ref(), &opts).unwrap();
            let ratio = s.objective / f["objective_dex"].as_f64().unwrap();
            worst_ratio = worst_ratio.max(ratio);
            assert!(
                s.objective <= 1.01 * f["objective_dex"].as_f64().unwrap() + 1e-9,
                "{} frame {}: ours {} vs dex {} (restarts {})",
                side.name(),
                f["index"],
                s.objective,
                f["objective_dex"],
                f["objective_restarts_min"]
            );
            ours_err.extend(s.tip_err_mm);
            dex_err.extend(f64s(&f["tip_vector_err_mm"]));
            last = Some(s.q);
        }
        assert!(
            fk_diff <= 1e-9,
            "{}: tips differ from pinocchio's by {fk_diff} m",
            side.name()
        );
        let q = |v: &mut Vec<f64>, p: f64| {
            v.sort_by(f64::total_cmp);
            v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
        };
        let (o50, o95, d50, d95) = (
            q(&mut ours_err, 0.5),
            q(&mut ours_err, 0.95),
            q(&mut dex_err, 0.5),
            q(&mut dex_err, 0.95),
        );
        eprintln!(
            "{fixture} {}: {} frames; objective ours/dex worst {worst_ratio:.5}; tip errors p50 {o50:.3} vs {d50:.3} mm, p95 {o95:.3} vs {d95:.3} mm; FK {fk_diff:e} m",
            side.name(),
            frames.len()
        );
        // No worse: up to 1 µm, far below what dex's float32 q* moves a tip (~1e-5 mm).
        assert!(
            o50 <= d50 + 1e-3 && o95 <= d95 + 1e-3,
            "{fixture} {}: tip errors worse than dex",
            side.name()
        );
    }
}

/// The authors' input filters (`hp_core::filters`) against a numpy transcription of their
/// equations with pinocchio's SE(3) (`scripts/filters_reference.py`): 80 frames with a
/// tracking glitch that makes the wrist filter clip both its twist speed and acceleration.
#[test]
fn the_authors_filters_match_their_numpy_transcription() {
    use hp_core::filters::{ConstrainedSe3LowPass, LowPass, Se3LowPass};
    use hp_core::geometry::{Pose, frame};
    type P = Pose<frame::Pelvis, frame::Link>;
    let fx: J = serde_json::from_str(
        &std::fs::read_to_string(repo_root().join("tests/data/filters/filters.json")).unwrap(),
    )
    .unwrap();
    let pose = |v: &J| -> P {
        let m = nalgebra::Matrix4::from_fn(|r, c| v[r][c].as_f64().unwrap());
        Pose::from_matrix(&m).unwrap()
    };
    let diff = |a: &P, b: &P| -> f64 { (a.to_matrix() - b.to_matrix()).abs().max() };
    let poses = |k: &str| -> Vec<P> {
        fx["inputs"][k]
            .as_array()
            .unwrap()
            .iter()
            .map(pose)
            .collect()
    };
    let (wrist, head) = (poses("wrist"), poses("head"));
    let out = &fx["outputs"];
    let (mut c, mut s5, mut s9) = (
        ConstrainedSe3LowPass::new(0.5),
        Se3LowPass::new(0.5),
        Se3LowPass::new(0.9),
    );
    let mut worst = 0.0f64;
    for k in 0..wrist.len() {
        worst = worst.max(diff(
            &c.next(&wrist[k]),
            &pose(&out["wrist_constrained_0.5"][k]),
        ));
        worst = worst.max(diff(&s5.next(&wrist[k]), &pose(&out["wrist_se3_0.5"][k])));
        worst = worst.max(diff(&s9.next(&head[k]), &pose(&out["head_se3_0.9"][k])));
    }
    let mut lp = LowPass::new(0.5);
    for (x, want) in fx["inputs"]["tips"]
        .as_array()
        .unwrap()
        .iter()
        .zip(out["tips_lp_0.5"].as_array().unwrap())
    {
        let x: Vec<f64> = x
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for (a, b) in lp.next(&x).iter().zip(want.as_array().unwrap()) {
            worst = worst.max((a - b.as_f64().unwrap()).abs());
        }
    }
    let clipped = fx["wrist_clipped"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|b| b.as_bool().unwrap())
        .count();
    assert!(clipped >= 3, "the fixture must exercise the clips");
    assert!(
        worst <= 1e-9,
        "filters differ from the transcription by {worst}"
    );
    eprintln!(
        "filters vs numpy/pinocchio: worst {worst:e} over {} frames ({clipped} clipped)",
        wrist.len()
    );
}

/// The authors' arm controller step (`ArmChain::pink_step`) against pink 4.4.0 itself
/// (`scripts/pink_step_reference.py`, quadprog): 60 steps per arm from q = 0 along the
/// benchmark targets, each from pink's own `q_before`: the frame error, the velocity and
/// the bounds, including the start-up steps where a joint bound is active.
#[test]
fn the_authors_arm_step_matches_pink() {
    use hp_core::ik::{ArmChain, PinkOptions};
    use hp_core::kinematics::{LinkPose, Robot, RobotKind, Side};
    let fx: J = serde_json::from_str(
        &std::fs::read_to_string(repo_root().join("tests/data/retarget/pink_steps.json")).unwrap(),
    )
    .unwrap();
    let robot = Robot::new(RobotKind::H1InspireHat).unwrap();
    let nums = |v: &J| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let opts = PinkOptions::default();
    let (mut worst, mut active) = (0.0f64, 0);
    for side in [Side::Left, Side::Right] {
        let arm = ArmChain::new(&robot, side, None).unwrap();
        for st in fx["sides"][side.name()]["steps"].as_array().unwrap() {
            let q = nums(&st["q_before"]);
            let p = nums(&st["target_position"]);
            let r = nalgebra::Matrix3::from_row_slice(&nums(&st["target_rotation"]));
            let target = LinkPose::new(
                hp_core::geometry::rotation_from_matrix(&r).unwrap(),
                nalgebra::Vector3::new(p[0], p[1], p[2]),
            );
            let dq = arm.pink_step(&q, &target, &opts).unwrap();
            let v = nums(&st["v"]);
            for (a, b) in dq.iter().zip(&v) {
                worst = worst.max((a / opts.dt - b).abs());
            }
            active += st["bound_active"].as_bool().unwrap() as usize;
        }
    }
    assert!(active >= 2, "the fixture exercises the bounds");
    assert!(worst <= 1e-6, "v differs from pink's by {worst} rad/s");
    eprintln!(
        "pink step: worst |v − v_pink| {worst:e} rad/s over 120 steps ({active} with a bound active)"
    );
}

/// The retargeted episode (`episode.json` + `frames.parquet` beside the table) of `dir`:
/// its sidecar and frames.
fn retargeted(dir: &std::path::Path) -> (J, Vec<hp_episode::Frame>) {
    let meta: J =
        serde_json::from_str(&std::fs::read_to_string(dir.join("episode.json")).unwrap()).unwrap();
    let frames = hp_episode::read_frames(&dir.join("frames.parquet")).unwrap();
    (meta, frames)
}

/// Worst wrist position (m) and rot6d (abs) difference between two 54-D vectors.
fn wrist_gap(a: &[f64; 54], b: &[f64; 54]) -> (f64, f64) {
    let mut pos: f64 = 0.0;
    let mut rot: f64 = 0.0;
    for side in [
        hp_core::kinematics::Side::Left,
        hp_core::kinematics::Side::Right,
    ] {
        let p = hp_core::layout::wrist_pos(side);
        let r = hp_core::layout::wrist_rot6d(side);
        let d: f64 = (0..3)
            .map(|k| (a[p.offset + k] - b[p.offset + k]).powi(2))
            .sum::<f64>()
            .sqrt();
        pos = pos.max(d);
        for k in 0..6 {
            rot = rot.max((a[r.offset + k] - b[r.offset + k]).abs());
        }
    }
    (pos, rot)
}

/// HAT's 5-DoF H1: a 6-D wrist pose fixes its arm (no null space), so IK from the FK of
/// the logged joints must find the logged joints themselves. synth's H1 episodes →
/// ingest (FK) → `retarget` (exact) → the retargeted episode's arm joints equal the logged
/// ones, and its FK state reproduces the ingested wrists; on H1_2 (7-DoF, redundant) only
/// the wrists are compared.
#[test]
fn unique_arm_solutions_recover_the_logged_joints() {
    let case = Case::new("retarget-h1");
    let cfg = case.dir.join("synth.toml");
    std::fs::write(
        &cfg,
        "seed = 11\nrobot_kind = \"h1_inspire\"\nrobot_camera = [64, 48]\n[human]\nepisodes = 0\n[robot]\nepisodes = 3\n",
    )
    .unwrap();
    let o = Command::new(bin_dir().join("synth"))
        .args(["generate", "--out"])
        .arg(case.dir.join("data"))
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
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
[stages.retarget]
uses = "retarget"
inputs = { episodes = "ingest.episodes" }
"#,
    );
    case.pipeline(&["run"]).ok();
    let outs = outputs(&case, "retarget");
    assert_eq!(outs.len(), 3);
    let (mut dq, mut worst_pos, mut worst_rot, mut frames_n) = (Vec::new(), 0.0f64, 0.0f64, 0);
    for (id, v, dir) in &outs {
        assert_eq!(v["robot"], "h1_inspire", "{id}");
        assert_eq!(v["summary"]["frames_bad_target"], 0, "{id}");
        let src_dir = case.dir.join("build/out/ingest/episodes").join(id);
        let src_meta: J =
            serde_json::from_str(&std::fs::read_to_string(src_dir.join("episode.json")).unwrap())
                .unwrap();
        let src = hp_episode::read_frames(&src_dir.join("frames.parquet")).unwrap();
        let (meta, frames) = retargeted(dir);
        assert_eq!(meta["embodiment"], "h1_inspire", "{id}");
        assert_eq!(meta["schema"], "hp.episode/1");
        assert_eq!(frames.len(), src.len(), "{id}");
        let names: Vec<&str> = meta["joint_names"]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_str().unwrap())
            .collect();
        let logged: Vec<&str> = src_meta["joint_names"]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_str().unwrap())
            .collect();
        let arm: Vec<&str> = v["joints"]["left"]
            .as_array()
            .unwrap()
            .iter()
            .chain(v["joints"]["right"].as_array().unwrap())
            .map(|n| n.as_str().unwrap())
            .collect();
        assert_eq!(arm.len(), 10, "two 5-DoF arms");
        for (a, b) in frames.iter().zip(&src) {
            let (qa, qb) = (a.joint_pos.as_ref().unwrap(), b.joint_pos.as_ref().unwrap());
            let mut worst: f64 = 0.0;
            for n in &arm {
                let ia = names.iter().position(|x| x == n).unwrap();
                let ib = logged.iter().position(|x| x == n).unwrap();
                worst = worst.max((qa[ia] - qb[ib]).abs());
            }
            dq.push(worst);
            let (p, r) = wrist_gap(&a.state, &b.state);
            worst_pos = worst_pos.max(p);
            worst_rot = worst_rot.max(r);
            frames_n += 1;
        }
    }
    dq.sort_by(f64::total_cmp);
    let at = |q: f64| dq[((q * dq.len() as f64).ceil() as usize).clamp(1, dq.len()) - 1];
    let (p50, p99, max) = (at(0.5), at(0.99), at(1.0));
    eprintln!(
        "H1 5-DoF over {frames_n} frames: arm joints off the logged ones p50 {p50:.2e} p99 {p99:.2e} max {max:.2e} rad; wrist {:.3} mm, rot6d {worst_rot:.2e}",
        worst_pos * 1e3
    );
    assert!(frames_n > 100);
    // IK stops at 1e-5 m / 1e-4 rad: near the wrist's singular poses that tolerance
    // leaves up to ~1e-3 rad in the joints; the branch is the logged one (a flip is ≥ 0.1).
    assert!(
        p99 <= 2e-3 && max <= 5e-3,
        "arm joints off the logged ones: {p50} {p99} {max} rad"
    );
    assert!(
        worst_pos <= 1e-4 && worst_rot <= 1e-4,
        "{worst_pos} m, {worst_rot}"
    );
}

/// PH2D robot files (`tests/data/ph2d`, written by h5py from `scripts/ph2d_fixtures.py`),
/// one of each of the authors' two robot-state options (`hat-reference.md` §2.5):
/// - the H1_2 file stores raw qpos in 100:126 with the 54-D state zero; `ingest-human`
///   computes the unified state by FK of those joints (`qpos_state = "fk"`, the default),
///   so the file round-trips: FK of the retargeted joints is within 1 mm / 1° of it on
///   ≥ 99 % of frames. Kept as stored (`qpos_state = "keep"`) every frame is a bad target,
///   counted with its reason, and the episode is not followable — a run of bad frames from
///   frame 0 once panicked here (joint speeds between two frames without a solution);
/// - the H1 file's state is a noisy copy of the teleop command, which a 5-DoF arm cannot
///   follow exactly: its errors are reported and the episode labelled.
#[test]
fn ph2d_robot_files_report_what_their_state_allows() {
    let case = Case::new("retarget-ph2d");
    let root = repo_root().join("tests/data/ph2d");
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.h1_2]
paths = [{a:?}]
schema = "raw.human-capture/1"
[inputs.h1]
paths = [{b:?}]
schema = "raw.human-capture/1"
[stages.ph2d_h1_2]
uses = "ingest-human"
inputs = {{ captures = "inputs.h1_2" }}
[stages.ph2d_h1_2_keep]
uses = "ingest-human"
inputs = {{ captures = "inputs.h1_2" }}
params = {{ qpos_state = "keep" }}
[stages.ph2d_h1]
uses = "ingest-human"
inputs = {{ captures = "inputs.h1" }}
[stages.retarget_h1_2]
uses = "retarget"
inputs = {{ episodes = "ph2d_h1_2.episodes" }}
[stages.retarget_h1_2_keep]
uses = "retarget"
inputs = {{ episodes = "ph2d_h1_2_keep.episodes" }}
[stages.retarget_h1]
uses = "retarget"
inputs = {{ episodes = "ph2d_h1.episodes" }}
"#,
        a = root
            .join("402-pick_fixture_robot/processed_episode_0.hdf5")
            .display()
            .to_string(),
        b = root
            .join("302-grasp_fixture_robot/processed_episode_0.hdf5")
            .display()
            .to_string(),
    ));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    // p99 wrist errors: left mm, right mm, left deg, right deg.
    let worst_p99 = |s: &J| -> [f64; 4] {
        [
            ("left", "pos_err_mm"),
            ("right", "pos_err_mm"),
            ("left", "rot_err_deg"),
            ("right", "rot_err_deg"),
        ]
        .map(|(side, k)| s["sides"][side][k]["p99"].as_f64().unwrap())
    };

    // The qpos file, state by FK: joints and transform recorded, every frame followed.
    let ingested = dirs_holding(
        &case.dir.join("build/out/ph2d_h1_2/episodes"),
        "episode.json",
    );
    assert_eq!(ingested.len(), 1);
    let meta: J =
        serde_json::from_str(&std::fs::read_to_string(ingested[0].join("episode.json")).unwrap())
            .unwrap();
    assert_eq!(meta["embodiment"], "h1_2_inspire");
    assert_eq!(meta["joint_names"].as_array().unwrap().len(), 26);
    assert_eq!(
        meta["transforms"][0]["state"], "fk_of_stored_qpos",
        "{meta}"
    );
    let frames = hp_episode::read_frames(&ingested[0].join(hp_episode::FRAMES_FILE)).unwrap();
    for f in &frames {
        let q = f.joint_pos.as_ref().expect("the stored qpos as joints");
        assert_eq!(q.len(), 26);
        // Arms in radians as stored; the Inspire hand mapped back from [0, 1] (1 = open):
        // q = (1 − x)(upper − lower) + lower. The stored values stay in the extras.
        let stored = &f.state_hat_extras.expect("the stored qpos")[9..35];
        for k in 0..26 {
            let j = k % 13;
            let want = if j < 7 {
                stored[k]
            } else {
                let (lo, hi) = (
                    hp_core::layout::INSPIRE_LOWER[j - 7],
                    hp_core::layout::INSPIRE_UPPER[j - 7],
                );
                (1.0 - stored[k]) * (hi - lo) + lo
            };
            assert_eq!(q[k], want, "qpos26[{k}]");
        }
        assert!(f.state.iter().any(|x| *x != 0.0), "FK state");
    }
    let fk = outputs(&case, "retarget_h1_2");
    assert_eq!(fk.len(), 1);
    let s = &fk[0].1["summary"];
    assert_eq!(fk[0].1["robot"], "h1_2_inspire");
    assert_eq!(s["frames_bad_target"], 0, "{s}");
    assert_eq!(s["followable"], true, "{s}");
    let worst = worst_p99(s);
    eprintln!("402 (h1_2_inspire, FK state): p99 mm/mm/deg/deg {worst:?}");
    assert!(worst.iter().all(|w| *w <= 1.0), "{worst:?}");

    // The same file kept as stored: nothing to follow, counted, no panic.
    let keep = outputs(&case, "retarget_h1_2_keep");
    assert_eq!(keep.len(), 1);
    let s = &keep[0].1["summary"];
    assert_eq!(s["frames_bad_target"], s["frames"], "raw-qpos state kept");
    assert_eq!(s["followable"], false);

    // The H1 file: a noisy command a 5-DoF arm cannot follow exactly.
    let h1 = outputs(&case, "retarget_h1");
    assert_eq!(h1.len(), 1);
    let (id, v, _) = &h1[0];
    let s = &v["summary"];
    assert_eq!(v["robot"], "h1_inspire");
    assert_eq!(s["frames_bad_target"], 0, "{id}");
    let worst = worst_p99(s);
    eprintln!("{id} (h1_inspire): p99 mm/mm/deg/deg {worst:?}");
    assert!(
        worst.iter().any(|w| *w > 1.0),
        "{id}: a 5-DoF arm follows a noisy 6-D command exactly? {worst:?}"
    );
}
