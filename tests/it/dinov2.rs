//! DINOv2 in candle against PyTorch + transformers (fixtures from scripts/dinov2_fixtures.py).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use encode::dinov2::{Dinov2, Dinov2Config, WeightsError, max_abs_diff, normalize_u8_hwc};

use crate::support::repo_root;

fn load_io(path: &Path) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

/// Compare every output the pipeline can ask for, at both resolutions; returns the worst
/// absolute difference.
fn parity(dir: &Path, case: &str, config: &Dinov2Config) -> f32 {
    let dev = Device::Cpu;
    let model = Dinov2::load(&dir.join(format!("{case}.model.safetensors")), config, &dev).unwrap();
    let io = load_io(&dir.join(format!("{case}.io.safetensors")));
    let mut worst = 0.0f32;
    for res in ["224x308", "224x224"] {
        let img = &io[&format!("image_{res}")];
        let (b, h, w, _) = img.dims4().unwrap();
        let bytes: Vec<u8> = img.flatten_all().unwrap().to_vec1::<u8>().unwrap();
        let pixels = normalize_u8_hwc(&bytes, b, h, w, &dev).unwrap();
        if let Some(want) = io.get(&format!("pixels_{res}")) {
            // The committed tiny case keeps the first image's pixels only.
            let n = want.dims()[0];
            let ours = pixels.narrow(0, 0, n).unwrap();
            assert_eq!(
                max_abs_diff(&ours, want).unwrap(),
                0.0,
                "normalisation is bit-exact"
            );
        }
        let (gh, gw) = (h / 14, w / 14);
        if let Some(want) = io.get(&format!("pos_interp_{res}")) {
            let pos = model.position_embedding(gh, gw).unwrap();
            let patch_rows = pos.narrow(1, 1, gh * gw).unwrap();
            let d = max_abs_diff(&patch_rows, want).unwrap();
            assert!(
                d <= 1e-5,
                "{case} {res}: interpolated position embedding differs by {d}"
            );
        }
        let f = model.forward(&pixels, &[2, 5, 8, 11]).unwrap();
        let mut check = |name: String, got: &Tensor| {
            let d = max_abs_diff(got, &io[&name]).unwrap();
            assert!(d <= 1e-4, "{case} {name}: max |Δ| = {d}");
            worst = worst.max(d);
        };
        check(format!("patch_{res}"), &f.patch);
        check(format!("cls_{res}"), &f.cls);
        for (k, p, c) in &f.intermediate {
            check(format!("inter{k}_patch_{res}"), p);
            check(format!("inter{k}_cls_{res}"), c);
        }
    }
    worst
}

#[test]
fn tiny_dinov2_equals_pytorch() {
    let dir = repo_root().join("tests/data/dinov2");
    let cfg = Dinov2Config {
        hidden_size: 32,
        num_layers: 12,
        num_heads: 2,
        patch_size: 14,
        mlp_hidden: 128,
        pos_grid: 4,
        layer_norm_eps: 1e-6,
    };
    let worst = parity(&dir, "tiny", &cfg);
    eprintln!("tiny DINOv2 vs PyTorch: worst |Δ| = {worst:e}");
}

/// The ViT-S/14 case runs when its generated files are present:
/// `scripts/dinov2_fixtures.py --case vits` writes them to `target/dinov2-vits/`
/// (or set HP_DINOV2_VITS_DIR).
#[test]
fn vits_dinov2_equals_pytorch_when_generated() {
    let dir = std::env::var_os("HP_DINOV2_VITS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("target/dinov2-vits"));
    if !dir.join("vits.model.safetensors").is_file() {
        eprintln!(
            "skipping the ViT-S parity check: {} has no vits.model.safetensors",
            dir.display()
        );
        return;
    }
    let worst = parity(&dir, "vits", &Dinov2Config::vit_small());
    eprintln!("ViT-S/14 DINOv2 vs PyTorch: worst |Δ| = {worst:e}");
}

#[test]
fn bad_weights_are_precise_errors() {
    let dev = Device::Cpu;
    let case = crate::support::Case::new("dinov2-bad-weights");
    let src = repo_root().join("tests/data/dinov2/tiny.model.safetensors");
    let tensors = candle_core::safetensors::load(&src, &dev).unwrap();
    let cfg = Dinov2Config {
        num_heads: 2,
        ..Dinov2Config::vit_small()
    };
    let write = |name: &str, map: &std::collections::HashMap<String, Tensor>| {
        let p = case.dir.join(name);
        candle_core::safetensors::save(map, &p).unwrap();
        p
    };
    // A missing tensor.
    let mut m = tensors.clone();
    m.remove("encoder.layer.3.mlp.fc2.bias");
    let e = Dinov2::load(&write("missing.safetensors", &m), &cfg, &dev)
        .err()
        .unwrap();
    assert!(
        matches!(&e, WeightsError::Missing { name, .. } if name == "encoder.layer.3.mlp.fc2.bias"),
        "{e}"
    );
    // A wrong shape.
    let mut m = tensors.clone();
    m.insert(
        "encoder.layer.0.mlp.fc1.bias".into(),
        Tensor::zeros(7, candle_core::DType::F32, &dev).unwrap(),
    );
    let e = Dinov2::load(&write("shape.safetensors", &m), &cfg, &dev)
        .err()
        .unwrap();
    assert!(
        e.to_string()
            .contains("`encoder.layer.0.mlp.fc1.bias` has shape [7], expected [128]"),
        "{e}"
    );
    // A wrong dtype.
    let mut m = tensors.clone();
    let ln = m["layernorm.weight"]
        .to_dtype(candle_core::DType::F16)
        .unwrap();
    m.insert("layernorm.weight".into(), ln);
    let e = Dinov2::load(&write("dtype.safetensors", &m), &cfg, &dev)
        .err()
        .unwrap();
    assert!(
        matches!(&e, WeightsError::DType { name, .. } if name == "layernorm.weight"),
        "{e}"
    );
    // An unexpected key (a different model).
    let mut m = tensors.clone();
    m.insert(
        "pooler.dense.weight".into(),
        Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap(),
    );
    let e = Dinov2::load(&write("extra.safetensors", &m), &cfg, &dev)
        .err()
        .unwrap();
    assert!(
        e.to_string()
            .contains("unexpected tensor `pooler.dense.weight`"),
        "{e}"
    );
    // Not a safetensors file, and no file at all.
    case.write("garbage.safetensors", "not a safetensors file");
    let e = Dinov2::load(&case.dir.join("garbage.safetensors"), &cfg, &dev)
        .err()
        .unwrap();
    assert!(matches!(e, WeightsError::Unreadable { .. }), "{e}");
    let e = Dinov2::load(&case.dir.join("nope.safetensors"), &cfg, &dev)
        .err()
        .unwrap();
    assert!(e.to_string().contains("nope.safetensors"), "{e}");
    // A head count that does not divide the width.
    let e = Dinov2::load(
        &src,
        &Dinov2Config {
            num_heads: 5,
            ..cfg.clone()
        },
        &dev,
    )
    .err()
    .unwrap();
    assert!(matches!(e, WeightsError::Config { .. }), "{e}");
    // Inputs the model cannot take are errors, not panics.
    let model = Dinov2::load(&src, &cfg, &dev).unwrap();
    let odd = Tensor::zeros((1, 3, 30, 28), candle_core::DType::F32, &dev).unwrap();
    assert!(model.forward(&odd, &[]).is_err());
    let gray = Tensor::zeros((1, 1, 28, 28), candle_core::DType::F32, &dev).unwrap();
    assert!(model.forward(&gray, &[]).is_err());
    let ok = Tensor::zeros((1, 3, 28, 28), candle_core::DType::F32, &dev).unwrap();
    assert!(model.forward(&ok, &[12]).is_err(), "there is no block 12");
}

/// The authors' 240×320 → 224×308 resize (torchvision `Resize`, antialiased bilinear).
#[test]
fn the_policy_resize_equals_pytorch() {
    let io = load_io(&repo_root().join("tests/data/dinov2/resize.safetensors"));
    let img: Vec<u8> = io["image_240x320"]
        .flatten_all()
        .unwrap()
        .to_vec1::<u8>()
        .unwrap();
    let want: Vec<f32> = io["resized_224x308"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let chw = encode::preprocess::u8_hwc_to_chw(&img, 240, 320, false);
    let got = encode::preprocess::resize_bilinear_aa(&chw, 3, 240, 320, 224, 308);
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 1e-5, "resize differs from PyTorch by {worst}");
    eprintln!("240x320 -> 224x308 resize vs PyTorch: worst |Δ| = {worst:e}");
    // The whole frame path (RGB order, /255, resize, ImageNet normalisation) in one call.
    let pixels =
        encode::preprocess::frame_to_pixels(&img, 240, 320, false, &candle_core::Device::Cpu)
            .unwrap();
    assert_eq!(pixels.dims(), &[1, 3, 224, 308]);
}

/// Features are stored as f16 with their schema id; a round trip is exact to f16 and the
/// bytes depend only on the contents.
#[test]
fn feature_files_are_f16_and_deterministic() {
    use encode::features::{Selection, read, tensors_for, write};
    let dev = Device::Cpu;
    let dir = repo_root().join("tests/data/dinov2");
    let cfg = Dinov2Config {
        num_heads: 2,
        ..Dinov2Config::vit_small()
    };
    let model = Dinov2::load(&dir.join("tiny.model.safetensors"), &cfg, &dev).unwrap();
    let io = load_io(&dir.join("tiny.io.safetensors"));
    let img: Vec<u8> = io["image_224x308"]
        .flatten_all()
        .unwrap()
        .to_vec1::<u8>()
        .unwrap();
    let pixels = normalize_u8_hwc(&img, 2, 224, 308, &dev).unwrap();
    let f = model.forward(&pixels, &[2, 5, 8, 11]).unwrap();
    let sel = Selection::parse(&["patch".into(), "cls".into(), "inter8".into()]).unwrap();
    assert_eq!(sel.describe(), "patch,cls,inter8");
    assert!(Selection::parse(&["pooled".into()]).is_err());
    let t = tensors_for("left", &f, &sel).unwrap();
    assert_eq!(
        t.keys().cloned().collect::<Vec<_>>(),
        [
            "left.cls",
            "left.inter8.cls",
            "left.inter8.patch",
            "left.patch"
        ]
    );
    let case = crate::support::Case::new("features");
    let meta = std::collections::BTreeMap::from([("grid".to_string(), "16,22".to_string())]);
    let (a, b) = (
        case.dir.join("a.safetensors"),
        case.dir.join("b.safetensors"),
    );
    write(&a, &t, &meta).unwrap();
    write(&b, &t, &meta).unwrap();
    assert_eq!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        "byte-identical"
    );
    let (back, m) = read(&a).unwrap();
    assert_eq!(m["schema"], "hp.features/1");
    assert_eq!(back["left.patch"].dtype(), candle_core::DType::F16);
    let d = max_abs_diff(
        &back["left.patch"]
            .to_dtype(candle_core::DType::F32)
            .unwrap(),
        &f.patch,
    )
    .unwrap();
    assert!(d < 1e-2, "f16 rounding only: {d}");
    assert!(
        std::fs::metadata(&a).unwrap().len() < 2 * 2 * 352 * 32 * 2 + 4096,
        "f16, not f32"
    );
}

/// The `encode` stage on canonical episodes (PH2D fixtures through ingest-human, so the
/// JPEGs are stored R/B-swapped): every frame of every camera, in batches, f16, with the
/// recorded channel order honoured.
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
    let model = Dinov2::load(
        &case.dir.join("weights/model.safetensors"),
        &Dinov2Config::vit_small(),
        &Device::Cpu,
    )
    .unwrap();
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
        let (t, md) = encode::features::read(&out.join(id).join("features.safetensors")).unwrap();
        assert_eq!(md["frames"], meta.frames.to_string());
        assert_eq!(md["channel_order"], "bgr");
        let n = meta.frames as usize;
        for cam in &meta.cameras {
            assert_eq!(t[&format!("{cam}.patch")].dims(), &[n, 16 * 22, 32]);
            assert_eq!(t[&format!("{cam}.cls")].dims(), &[n, 32]);
            assert_eq!(t[&format!("{cam}.inter2.patch")].dims(), &[n, 16 * 22, 32]);
        }
        // Frame 3 recomputed by hand: decode, swap R/B as recorded, forward.
        let mut ir = hp_episode::ImageReader::open(&episode.join(hp_episode::IMAGES_FILE)).unwrap();
        let row = (0..4)
            .map(|_| ir.next_row().unwrap().unwrap())
            .last()
            .unwrap();
        let mut d = jpeg_decoder::Decoder::new(&row.left[..]);
        let px = d.decode().unwrap();
        let err = |bgr: bool| {
            let x = encode::preprocess::frame_to_pixels(&px, 240, 320, bgr, &Device::Cpu).unwrap();
            let f = model.forward(&x, &[]).unwrap();
            let got = t["left.cls"]
                .narrow(0, 3, 1)
                .unwrap()
                .to_dtype(candle_core::DType::F32)
                .unwrap();
            max_abs_diff(&got, &f.cls).unwrap()
        };
        let (right_order, wrong_order) = (err(true), err(false));
        assert!(right_order < 5e-3, "{id}: {right_order}");
        assert!(
            wrong_order > 20.0 * right_order,
            "{id}: the channel order matters ({wrong_order} vs {right_order})"
        );
    }
}
