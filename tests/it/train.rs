//! `train` through the pipeline: on the synthetic world the `small` preset halves the
//! validation L1; a fixed seed gives byte-identical checkpoints; a run killed with SIGKILL
//! (the stage process and `pipeline`) and rerun reaches the same checkpoint as an
//! uninterrupted one; the checkpoint folder is complete.

use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value as J;

use crate::support::{Case, bin_dir, repo_root};

/// ingest → slow → stats → augment → shard → train, over `glob` (`raw.human-capture/1`
/// PH2D files) or the demo's synthetic world (`demo`).
fn manifest(case: &Case, inputs: &str, train: &str) {
    crate::support::tiny_dinov2(&case.dir.join("weights"));
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
{inputs}
[stages.slow]
uses = "slow"
inputs = {{ episodes = "human.episodes" }}
[stages.episode-stats]
uses = "episode-stats"
inputs = {{ episodes = ["human.episodes", "robot.episodes"] }}
[stages.stats]
uses = "stats"
inputs = {{ stats = "episode-stats.stats" }}
[stages.augment]
uses = "augment"
inputs = {{ episodes = ["human.episodes", "robot.episodes"] }}
params = {{ variants = 2, every = 4 }}
[stages.shard]
uses = "shard"
inputs = {{ episodes = ["slow.episodes", "robot.episodes"], stats = "stats.report", variants = "augment.variants" }}
[stages.train]
uses = "train"
inputs = {{ shards = "shard.shards" }}
params = {{ weights = "weights/model.safetensors", preset = "small", {train} }}
"#
    ));
}

fn ph2d_inputs() -> String {
    let g = |pat: &str| {
        repo_root()
            .join("tests/data/ph2d")
            .join(pat)
            .display()
            .to_string()
    };
    format!(
        r#"[inputs.hph2d]
glob = {:?}
schema = "raw.human-capture/1"
[inputs.rph2d]
glob = {:?}
schema = "raw.human-capture/1"
[stages.human]
uses = "ingest-human"
inputs = {{ captures = "inputs.hph2d" }}
[stages.robot]
uses = "ingest-human"
inputs = {{ captures = "inputs.rph2d" }}"#,
        g("1*/processed_episode_*.hdf5"),
        g("[34]*/processed_episode_*.hdf5")
    )
}

fn log(case: &Case) -> Vec<J> {
    let v: J =
        serde_json::from_str(&case.read("build/out/train/checkpoint/train_log.json")).unwrap();
    v["log"].as_array().unwrap().clone()
}

const SHORT: &str =
    "steps = 30, batch = 4, val_every = 10, ckpt_every = 10, log_every = 10, val_samples = 4";

#[test]
fn training_is_deterministic_and_resumes_after_kill_9() {
    // The thread budget (`RAYON_NUM_THREADS`: candle's matrix products, JPEG decoding)
    // changes no byte: one thread here, two for the second build.
    let run_with_threads = |case: &Case, n: &str| {
        let o = case
            .command(&["run"])
            .env("RAYON_NUM_THREADS", n)
            .output()
            .unwrap();
        crate::support::Run::from(o).ok();
    };
    let a = Case::new("train-a");
    manifest(&a, &ph2d_inputs(), SHORT);
    run_with_threads(&a, "1");
    let ckpt = "build/out/train/checkpoint";
    for f in [
        "model.safetensors",
        "config.json",
        "normalization.json",
        "train_log.json",
    ] {
        assert!(a.dir.join(ckpt).join(f).is_file(), "{f}");
    }
    let cfg: J = serde_json::from_str(&a.read(&format!("{ckpt}/config.json"))).unwrap();
    assert_eq!(cfg["schema"], "hp.policy/1");
    assert_eq!(cfg["step"], 30);
    assert_eq!(cfg["model"]["preset"], "small");
    assert_eq!(
        cfg["provenance"]["stats_digest"].as_str().unwrap().len(),
        64
    );
    // `train predict` on one episode: a denormalized 54-D chunk at every `chunk − 10`
    // frames.
    let shards = std::fs::canonicalize(a.dir.join("build/out/shard/shards")).unwrap();
    let index: J =
        serde_json::from_str(&std::fs::read_to_string(shards.join("index.json")).unwrap()).unwrap();
    let ep = &index["episodes"][0];
    let o = Command::new(bin_dir().join("train"))
        .args(["predict", "--checkpoint"])
        .arg(std::fs::canonicalize(a.dir.join(ckpt)).unwrap())
        .arg("--shards")
        .arg(&shards)
        .args(["--episode", ep["episode"].as_str().unwrap(), "--weights"])
        .arg(a.dir.join("weights/model.safetensors"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let pred: J = serde_json::from_slice(&o.stdout).unwrap();
    let frames = ep["frames"].as_u64().unwrap() as usize;
    let points = pred["points"].as_array().unwrap();
    assert_eq!(pred["replan_every"], 10, "chunk 20 - 10");
    assert_eq!(points.len(), frames.div_ceil(10));
    for p in points {
        let chunk = p["unified"].as_array().unwrap();
        assert_eq!(chunk.len(), 20);
        assert!(chunk.iter().all(|r| {
            r.as_array().unwrap().len() == 54
                && r.as_array()
                    .unwrap()
                    .iter()
                    .all(|v| v.as_f64().is_some_and(f64::is_finite))
        }));
    }
    // A fresh build with the same seed, on two threads: the same bytes.
    let b = Case::new("train-b");
    manifest(&b, &ph2d_inputs(), SHORT);
    run_with_threads(&b, "2");
    assert!(
        !a.read(&format!("{ckpt}/config.json"))
            .contains(&a.dir.display().to_string()),
        "no path of the machine in the checkpoint"
    );
    for f in ["model.safetensors", "config.json", "train_log.json"] {
        assert!(
            a.read_bytes(&format!("{ckpt}/{f}")) == b.read_bytes(&format!("{ckpt}/{f}")),
            "{f}: a fixed seed gives identical checkpoints"
        );
    }
    // Killed (the train process and pipeline, SIGKILL) after its first checkpoint, rerun.
    let k = Case::new("train-kill");
    manifest(&k, &ph2d_inputs(), SHORT);
    k.pipeline(&["run", "shard"]).ok();
    let mut child = k.command(&["run"]).spawn().unwrap();
    let scratch = k.dir.join("build/.hp/scratch");
    let start = Instant::now();
    let latest = loop {
        let found = std::fs::read_dir(&scratch)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path().join("LATEST"))
            .find(|p| p.is_file());
        if let Some(p) = found {
            break p;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no checkpoint in 120 s"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before its first checkpoint"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let pgrep = Command::new("pgrep")
        .args(["-P", &child.id().to_string()])
        .output()
        .unwrap();
    for pid in String::from_utf8_lossy(&pgrep.stdout).split_whitespace() {
        Command::new("kill").args(["-9", pid]).status().unwrap();
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!k.dir.join(ckpt).exists(), "killed before the commit");
    let saved = std::fs::read_to_string(&latest).unwrap();
    k.pipeline(&["run"]).ok();
    let r = k.report();
    assert_eq!(
        r.stage("train")["counters"]["resumed_at_step"]
            .as_u64()
            .map(|s| s > 0),
        Some(true),
        "{saved}"
    );
    for f in ["model.safetensors", "config.json", "train_log.json"] {
        assert!(
            a.read_bytes(&format!("{ckpt}/{f}")) == k.read_bytes(&format!("{ckpt}/{f}")),
            "{f}: resumed from {saved} equals the uninterrupted run"
        );
    }
    assert!(
        !latest.parent().unwrap().exists(),
        "the scratch folder is removed after the commit"
    );
}

/// The synthetic world (human episodes at 3–5× robot speed, slowed by α = 4; the
/// paper's narrow robot and broad human distributions): the `small` preset halves the
/// validation L1 of the z = 0 prediction.
#[test]
fn the_small_preset_learns_on_the_synthetic_world() {
    let case = Case::new("train-synth");
    let head =
        crate::support::synth_world_head(&case, (6, 4, 5), &crate::support::SMALL_CAMERAS, false);
    manifest(
        &case,
        &head,
        "steps = 150, batch = 8, val_every = 50, ckpt_every = 50, log_every = 25, val_samples = 16",
    );
    case.pipeline(&["run"]).ok();
    let vals: Vec<f64> = log(&case)
        .iter()
        .filter_map(|e| e["val_l1"].as_f64())
        .collect();
    let (first, last) = (vals[0], *vals.last().unwrap());
    eprintln!("synthetic world: validation L1 {vals:?}");
    assert!(vals.len() >= 3);
    assert!(
        last < first / 2.0,
        "validation L1 {first} -> {last}: not halved"
    );
}

/// `limit`: a seeded subset of one embodiment's training episodes, nested as it grows
/// (the 1 kept is among the 2 kept), validation untouched, counted in the report; a
/// malformed rule is refused with the entry.
#[test]
fn limit_keeps_a_nested_subset_of_training_episodes() {
    let case = Case::new("train-limit");
    let head =
        crate::support::synth_world_head(&case, (6, 2, 3), &crate::support::SMALL_CAMERAS, false);
    let kept = |limit: &str| -> (Vec<String>, Vec<String>, J) {
        manifest(
            &case,
            &head,
            &format!(
                "steps = 2, batch = 4, val_every = 2, ckpt_every = 2, log_every = 1, val_samples = 2, limit = {limit}"
            ),
        );
        let r = case.pipeline(&["run"]);
        assert_eq!(r.code, 0, "{limit}: {}", r.stderr);
        let v: J =
            serde_json::from_str(&case.read("build/out/train/checkpoint/train_log.json")).unwrap();
        let ids = |side: &str| -> Vec<String> {
            v["episodes"][side]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_str().unwrap().to_string())
                .collect()
        };
        (
            ids("train"),
            ids("val"),
            case.report().stage("train")["counters"].clone(),
        )
    };
    let human = |ids: &[String]| -> Vec<String> {
        ids.iter().filter(|i| i.starts_with('h')).cloned().collect()
    };
    let (all, val_all, _) = kept("[]");
    let (two, val_two, c2) = kept("[\"human=40%\"]");
    let (one, val_one, c1) = kept("[\"human=1\"]");
    assert_eq!(human(&all).len(), 5, "{all:?}");
    assert_eq!(human(&two).len(), 2, "{two:?}");
    assert_eq!(human(&one).len(), 1, "{one:?}");
    assert!(human(&two).iter().all(|i| all.contains(i)));
    assert!(
        human(&one).iter().all(|i| two.contains(i)),
        "{one:?} not in {two:?}"
    );
    // Robots untouched, validation untouched.
    let robots = |ids: &[String]| ids.len() - human(ids).len();
    assert_eq!(
        (robots(&all), robots(&two), robots(&one)),
        (robots(&all), robots(&all), robots(&all))
    );
    assert_eq!(val_all, val_two);
    assert_eq!(val_all, val_one);
    assert_eq!(
        (
            c2["limit_human_kept"].as_u64(),
            c2["limit_human_of"].as_u64()
        ),
        (Some(2), Some(5))
    );
    assert_eq!(c1["limit_human_kept"], 1);
    manifest(&case, &head, &format!("{SHORT}, limit = [\"human=half\"]"));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    let msg = case.report().0["failures"][0]["message"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(msg.contains("`human=half`"), "{msg}");
}

/// The original ACT backbone: ResNet-18 trained inside the step (layer2–4 at
/// `lr_backbone`), on 64×96 pixels so the 2-core CPU can run it; robot data only
/// (`human_ratio = 0`, the ACT baseline). The validation L1 falls, the checkpoint holds
/// the backbone under ACT's names with its batch-norm buffers, and `train predict` needs
/// no encoder weights.
#[test]
fn the_resnet18_backbone_trains_on_the_synthetic_world() {
    let case = Case::new("train-resnet");
    let head =
        crate::support::synth_world_head(&case, (2, 4, 6), &crate::support::SMALL_CAMERAS, false);
    manifest(
        &case,
        &head,
        "backbone = \"resnet18\", image_size = \"64x96\", human_ratio = 0.0, lr = 3e-4, \
         steps = 20, batch = 4, val_every = 10, ckpt_every = 10, log_every = 5, val_samples = 8",
    );
    case.pipeline(&["run"]).ok();
    let vals: Vec<f64> = log(&case)
        .iter()
        .filter_map(|e| e["val_l1"].as_f64())
        .collect();
    eprintln!("resnet18 on the synthetic world: validation L1 {vals:?}");
    assert_eq!(vals.len(), 3);
    assert!(vals[2] < vals[0], "validation L1 {vals:?} did not fall");
    let ck = case.dir.join("build/out/train/checkpoint");
    let cfg: J =
        serde_json::from_str(&case.read("build/out/train/checkpoint/config.json")).unwrap();
    assert_eq!(cfg["model"]["backbone"], "resnet18");
    assert_eq!(cfg["model"]["grid"], serde_json::json!([2, 3]));
    assert!(cfg["provenance"]["backbone_weights_digest"].is_null());
    let bytes = std::fs::read(ck.join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
    for n in [
        "model.backbones.0.0.body.conv1.weight",
        "model.backbones.0.0.body.bn1.running_var",
        "model.backbones.0.0.body.layer4.1.conv2.weight",
        "model.backbones.0.0.body.layer2.0.downsample.1.running_mean",
        "model.input_proj.weight",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} missing");
    }
    assert_eq!(
        st.tensor("model.input_proj.weight").unwrap().shape(),
        [64, 512, 1, 1]
    );
    // Robot episodes only: predict on one, with no --weights.
    let index: J = serde_json::from_str(&case.read("build/out/shard/shards/index.json")).unwrap();
    let ep = index["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["embodiment"] != "human")
        .unwrap();
    let o = Command::new(bin_dir().join("train"))
        .args(["predict", "--checkpoint"])
        .arg(&ck)
        .arg("--shards")
        .arg(case.dir.join("build/out/shard/shards"))
        .args(["--episode", ep["episode"].as_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p: J = serde_json::from_slice(&o.stdout).unwrap();
    assert!(!p["points"].as_array().unwrap().is_empty());
}

/// The `encode` stage's features stand in for the online encoder on stored images (its
/// `grid` = the preset's, the same weights): the run reads them (`features_from_encode`)
/// and, since both paths keep the same f16 features, reaches a bit-identical checkpoint;
/// features of another grid are refused with a warning per episode and encoded online.
#[test]
fn encode_features_are_used_where_they_fit() {
    let with_encode = |case: &Case, grid: &str| {
        manifest(case, &ph2d_inputs(), SHORT);
        let text = case.read("m.toml").replace(
            "inputs = { shards = \"shard.shards\" }",
            "inputs = { shards = \"shard.shards\", features = \"encode.features\" }",
        );
        case.manifest(&format!(
            "{text}[stages.encode]\nuses = \"encode\"\ninputs = {{ episodes = [\"human.episodes\", \"robot.episodes\"] }}\n\
             params = {{ weights = \"weights/model.safetensors\", outputs = [\"patch\"], grid = \"{grid}\" }}\n"
        ));
    };
    let online = Case::new("train-online");
    manifest(&online, &ph2d_inputs(), SHORT);
    online.pipeline(&["run"]).ok();
    let pre = Case::new("train-encoded");
    with_encode(&pre, "8x11");
    pre.pipeline(&["run"]).ok();
    let r = pre.report();
    let train = r.stage("train");
    let used = train["counters"]["features_from_encode"].as_u64().unwrap();
    assert!(used > 0, "{train}");
    assert_eq!(train["warnings"].as_array().unwrap().len(), 0, "{train}");
    let ckpt = "build/out/train/checkpoint/model.safetensors";
    assert!(
        std::fs::read(online.dir.join(ckpt)).unwrap() == std::fs::read(pre.dir.join(ckpt)).unwrap(),
        "encode features and the online encoder give different checkpoints"
    );
    let other = Case::new("train-encoded-16x22");
    with_encode(&other, "16x22");
    other.pipeline(&["run"]).ok();
    let r = other.report();
    let train = r.stage("train");
    assert_eq!(train["counters"]["features_from_encode"], 0);
    let w = train["warnings"].as_array().unwrap();
    assert!(
        !w.is_empty() && w[0].as_str().unwrap().contains("grid 16x22"),
        "{w:?}"
    );
}

/// `device`: a CPU build (what `scripts/test.sh` builds) refuses CUDA with what to do,
/// and a wrong name precisely (exit 2, the manifest's fault, not the data's).
#[test]
fn a_cpu_build_refuses_cuda_precisely() {
    for (device, want) in [
        ("cuda:0", "--features cuda"),
        ("gpu", "not cpu, cuda or cuda:N"),
    ] {
        let case = Case::new(&format!("train-device-{}", device.replace(':', "")));
        manifest(
            &case,
            &ph2d_inputs(),
            &format!("{SHORT}, device = \"{device}\""),
        );
        let run = case.pipeline(&["run"]);
        assert_eq!(run.code, 2, "{}", run.stderr);
        let r = case.report();
        let msg = r.0["failures"][0]["message"].as_str().unwrap().to_string();
        assert!(msg.contains(want), "{device}: {msg}");
    }
}
