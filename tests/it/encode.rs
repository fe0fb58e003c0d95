//! The `encode` stage through the pipeline: PH2D fixtures through ingest-human (so the
//! JPEGs are stored R/B-swapped), then every frame of every camera in batches, as f16
//! safetensors with the recorded channel order. The model's numerics are the unit tests
//! of `hp-dinov2` (against PyTorch); the channel order's effect on the features is the
//! unit test of the `encode` stage. Read here with the `safetensors` crate, no candle.

use crate::support::repo_root;

#[test]
fn the_encode_stage_writes_features_for_every_frame() {
    let case = crate::support::Case::new("encode-stage");
    let data = repo_root().join("tests/data/dinov2");
    std::fs::create_dir_all(case.dir.join("weights")).unwrap();
    std::fs::copy(
        data.join("tiny.model.safetensors"),
        case.dir.join("weights/model.safetensors"),
    )
    .unwrap();
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("tiny.json")).unwrap()).unwrap();
    std::fs::write(
        case.dir.join("weights/config.json"),
        cfg["config"].to_string(),
    )
    .unwrap();
    let ph2d = repo_root().join("tests/data/ph2d");
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.ph2d]
glob = {:?}
schema = "raw.human-capture/1"
[stages.ingest]
uses = "ingest-human"
inputs = {{ captures = "inputs.ph2d" }}
[stages.encode]
uses = "encode"
inputs = {{ episodes = "ingest.episodes" }}
params = {{ weights = "weights/model.safetensors", outputs = ["patch", "cls", "inter2"], batch = 5 }}
"#,
        format!("{}/*/processed_episode_0.hdf5", ph2d.display()),
    ));
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().0["quarantined"].as_array().unwrap().len(), 0);
    let out = case.dir.join("build/out/encode/features");
    let ids = [
        "1400_grasping_fixture_zed/processed_episode_0",
        "1501-pouring_fixture_human/processed_episode_0",
        "302-grasp_fixture_robot/processed_episode_0",
        "402-pick_fixture_robot/processed_episode_0",
    ];
    for id in ids {
        let episode = case.dir.join("build/out/ingest/episodes").join(id);
        let meta = hp_episode::read_meta(&episode).unwrap();
        let bytes = std::fs::read(out.join(id).join("features.safetensors")).unwrap();
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        // One metadata key, `hp`, holding a JSON object (hp.features/1).
        let md: serde_json::Value =
            serde_json::from_str(&header.metadata().clone().unwrap()["hp"]).unwrap();
        assert_eq!(md["schema"], "hp.features/1");
        assert_eq!(md["frames"], meta.frames.to_string());
        assert_eq!(
            md["channel_order"], "bgr",
            "{id}: PH2D JPEGs are R/B-swapped"
        );
        assert_eq!(md["selection"], "patch,cls,inter2");
        let t = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let n = meta.frames as usize;
        let mut names: Vec<String> = t.names().into_iter().map(str::to_string).collect();
        names.sort();
        let mut want: Vec<String> = meta
            .cameras
            .iter()
            .flat_map(|c| {
                [
                    format!("{c}.cls"),
                    format!("{c}.inter2.cls"),
                    format!("{c}.inter2.patch"),
                    format!("{c}.patch"),
                ]
            })
            .collect();
        want.sort();
        assert_eq!(names, want, "{id}: no more and no fewer tensors");
        for cam in &meta.cameras {
            for (name, shape) in [
                (format!("{cam}.patch"), vec![n, 16 * 22, 32]),
                (format!("{cam}.cls"), vec![n, 32]),
                (format!("{cam}.inter2.patch"), vec![n, 16 * 22, 32]),
                (format!("{cam}.inter2.cls"), vec![n, 32]),
            ] {
                let v = t.tensor(&name).unwrap();
                assert_eq!(v.dtype(), safetensors::Dtype::F16, "{id} {name}");
                assert_eq!(v.shape(), &shape[..], "{id} {name}");
                // Every frame was encoded: no all-zero rows (f16 zero is 0x0000).
                let row = v.data().len() / n;
                for (f, chunk) in v.data().chunks(row).enumerate() {
                    assert!(
                        chunk.iter().any(|&b| b != 0),
                        "{id} {name}: frame {f} is empty"
                    );
                }
            }
        }
    }
}
