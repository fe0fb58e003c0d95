//! `slow` on PH2D episodes: the slerp mode keeps rotations orthonormal at constant
//! angular speed, `lerp6d` equals the authors' formula bit for bit (numpy,
//! `scripts/slow_fixtures.py`), images are referenced and never copied, robots pass.

use std::path::PathBuf;

use hp_core::geometry::{angle_between, rotation_from_rot6d};
use hp_core::layout;
use serde_json::Value as J;

use crate::support::{Case, repo_root};

/// `name`: each test its own folder (tests run in parallel threads of one process, and a
/// shared folder was removed under the other test's feet).
fn run_case(name: &str) -> Case {
    let ph2d = repo_root().join("tests/data/ph2d");
    let case = Case::new(name);
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.ph2d]
paths = [{:?}, {:?}]
schema = "raw.human-capture/1"
[stages.ingest]
uses = "ingest-human"
inputs = {{ captures = "inputs.ph2d" }}
[stages.slow]
uses = "slow"
inputs = {{ episodes = "ingest.episodes" }}
[stages.lerp]
uses = "slow"
inputs = {{ episodes = "ingest.episodes" }}
params = {{ mode = "lerp6d" }}
[stages.lerp25]
uses = "slow"
inputs = {{ episodes = "ingest.episodes" }}
params = {{ mode = "lerp6d", alpha = 2.5 }}
"#,
        ph2d.join("1501-pouring_fixture_human/processed_episode_0.hdf5")
            .display()
            .to_string(),
        ph2d.join("302-grasp_fixture_robot/processed_episode_1.hdf5")
            .display()
            .to_string(),
    ));
    case.pipeline(&["run"]).ok();
    case
}

fn ep(case: &Case, stage: &str, id: &str) -> PathBuf {
    case.dir
        .join("build/out")
        .join(stage)
        .join("episodes")
        .join(id)
}

#[test]
fn slerp_keeps_rotations_orthonormal_at_constant_angular_speed() {
    let case = run_case("slow-slerp");
    let src = hp_episode::read_frames(
        &ep(&case, "ingest", "processed_episode_0").join(hp_episode::FRAMES_FILE),
    )
    .unwrap();
    let out = hp_episode::read_frames(
        &ep(&case, "slow", "processed_episode_0").join(hp_episode::FRAMES_FILE),
    )
    .unwrap();
    let n = src.len();
    assert_eq!(out.len(), 4 * n);
    let (mut worst_orth, mut worst_speed) = (0.0f64, 0.0f64);
    for (j, f) in out.iter().enumerate() {
        let x = j as f64 * (n - 1) as f64 / (4 * n - 1) as f64;
        let lo = (x.floor() as usize).min(n - 2);
        let w = x - lo as f64;
        for name in ["head_rot6d", "left_wrist_rot6d", "right_wrist_rot6d"] {
            let fl = layout::field(name).unwrap();
            let r = &f.action[fl.offset..fl.offset + 6];
            let (a, b) = (&r[0..3], &r[3..6]);
            let dot = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(x, y)| x * y).sum::<f64>();
            worst_orth = worst_orth
                .max((dot(a, a) - 1.0).abs())
                .max((dot(b, b) - 1.0).abs())
                .max(dot(a, b).abs());
            let ra = rotation_from_rot6d(&src[lo].action[fl.offset..fl.offset + 6]).unwrap();
            let rb = rotation_from_rot6d(&src[lo + 1].action[fl.offset..fl.offset + 6]).unwrap();
            let rj = rotation_from_rot6d(r).unwrap();
            worst_speed =
                worst_speed.max((angle_between(&ra, &rj) - w * angle_between(&ra, &rb)).abs());
        }
        assert_eq!(f.image, src[((x + 0.5).floor() as usize).min(n - 1)].image);
        assert_eq!(
            &f.state[0..6],
            &[0.0; 6],
            "the zeroed head slot of human states stays zero"
        );
    }
    assert!(worst_orth <= 1e-9, "orthonormality off by {worst_orth}");
    assert!(worst_speed <= 1e-9, "angular speed off by {worst_speed}");
    // Images are the source's file, byte for byte; the robot episode passes through.
    for stage in ["slow", "lerp"] {
        for id in ["processed_episode_0", "processed_episode_1"] {
            let a = std::fs::read(ep(&case, "ingest", id).join(hp_episode::IMAGES_FILE)).unwrap();
            let b = std::fs::read(ep(&case, stage, id).join(hp_episode::IMAGES_FILE)).unwrap();
            assert!(a == b, "{stage} {id}: images.parquet was rewritten");
        }
        let a =
            std::fs::read(ep(&case, "ingest", "processed_episode_1").join(hp_episode::FRAMES_FILE))
                .unwrap();
        let b =
            std::fs::read(ep(&case, stage, "processed_episode_1").join(hp_episode::FRAMES_FILE))
                .unwrap();
        assert!(a == b, "{stage}: the robot episode changed");
    }
    let meta = hp_episode::read_meta(&ep(&case, "slow", "processed_episode_0")).unwrap();
    assert_eq!(meta.transforms[0]["alpha"], 4.0);
    assert_eq!(meta.transforms[0]["mode"], "slerp");
}

#[test]
fn lerp6d_equals_the_authors_formula_bit_for_bit() {
    let path = repo_root().join("tests/data/slow/lerp6d.json");
    let e: J = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let case = run_case("slow-lerp6d");
    for c in e["cases"].as_array().unwrap() {
        let stage = if c["alpha"].as_f64().unwrap() == 4.0 {
            "lerp"
        } else {
            "lerp25"
        };
        let out = hp_episode::read_frames(
            &ep(&case, stage, "processed_episode_0").join(hp_episode::FRAMES_FILE),
        )
        .unwrap();
        assert_eq!(out.len() as u64, c["m"].as_u64().unwrap());
        for (key, pick) in [("action", 0), ("state", 1)] {
            for (j, f) in out.iter().enumerate() {
                let v = if pick == 0 {
                    hp_episode::hat128(&f.action, f.action_hat_extras.as_ref())
                } else {
                    hp_episode::hat128(&f.state, f.state_hat_extras.as_ref())
                };
                for (k, want) in c[key][j].as_array().unwrap().iter().enumerate() {
                    let want = want.as_f64().unwrap();
                    assert_eq!(
                        v[k].to_bits(),
                        want.to_bits(),
                        "{stage} {key}[{j}][{k}]: {} vs {want}",
                        v[k]
                    );
                }
            }
        }
    }
}
