//! DINOv2 in candle against PyTorch + transformers (fixtures from scripts/dinov2_fixtures.py,
//! committed under tests/data/dinov2): unit tests of the library, so candle stays out of the
//! workspace's integration-test binary.

use std::path::{Path, PathBuf};

use crate::dinov2::{Dinov2, Dinov2Config, WeightsError, max_abs_diff, normalize_u8_hwc};
use candle_core::{Device, Tensor};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A fresh scratch folder for one test.
struct Scratch {
    dir: PathBuf,
}

impl Scratch {
    fn new(name: &str) -> Scratch {
        let dir = std::env::temp_dir().join(format!("hp-dinov2-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Scratch { dir }
    }

    fn write(&self, rel: &str, text: &str) {
        std::fs::write(self.dir.join(rel), text).unwrap();
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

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

/// The ViT-S/14 case needs weights too large to commit: `scripts/dinov2_fixtures.py --case
/// vits` writes them to `target/dinov2-vits/` (or set HP_DINOV2_VITS_DIR), then run
/// `cargo test -p hp-dinov2 -- --ignored`. Without the files the test fails.
#[test]
#[ignore = "needs the generated ViT-S/14 fixtures (scripts/dinov2_fixtures.py --case vits)"]
fn vits_dinov2_equals_pytorch() {
    let dir = std::env::var_os("HP_DINOV2_VITS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("target/dinov2-vits"));
    assert!(
        dir.join("vits.model.safetensors").is_file(),
        "{} has no vits.model.safetensors: run scripts/dinov2_fixtures.py --case vits",
        dir.display()
    );
    let worst = parity(&dir, "vits", &Dinov2Config::vit_small());
    eprintln!("ViT-S/14 DINOv2 vs PyTorch: worst |Δ| = {worst:e}");
}

#[test]
fn bad_weights_are_precise_errors() {
    let dev = Device::Cpu;
    let case = Scratch::new("dinov2-bad-weights");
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
    let chw = crate::preprocess::u8_hwc_to_chw(&img, 240, 320, false);
    let got = crate::preprocess::resize_bilinear_aa(&chw, 3, 240, 320, 224, 308);
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 1e-5, "resize differs from PyTorch by {worst}");
    eprintln!("240x320 -> 224x308 resize vs PyTorch: worst |Δ| = {worst:e}");
    // The whole frame path (RGB order, /255, resize, ImageNet normalisation) in one call.
    let pixels =
        crate::preprocess::frame_to_pixels(&img, 240, 320, false, &candle_core::Device::Cpu)
            .unwrap();
    assert_eq!(pixels.dims(), &[1, 3, 224, 308]);
}

/// Features are stored as f16 with their schema id; a round trip is exact to f16 and the
/// bytes depend only on the contents.
#[test]
fn feature_files_are_f16_and_deterministic() {
    use crate::features::{Selection, read, tensors_for, write};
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
    let case = Scratch::new("features");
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
