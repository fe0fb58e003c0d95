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

/// The hash-seeded ViT-S/14 weights of `scripts/dinov2_fixtures.py --case vits-seeded`,
/// regenerated bit for bit (the definition, in words, is `generator` in vits-seeded.json).
mod seeded {
    pub const SEED: u64 = 0x005E_EDD1_0002;
    const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;
    /// (kind, offset, half-width): dyadic, so exact in f32.
    pub const KINDS: [(&str, f32, f32); 5] = [
        ("token", 0.0, 0.25),
        ("layer_scale", 0.5, 0.375),
        ("ln_weight", 1.0, 0.125),
        ("bias", 0.0, 0.03125),
        ("weight", 0.0, 0.0625),
    ];
    const CHECKER: usize = 40;

    /// The splitmix64 finaliser.
    fn mix64(mut z: u64) -> u64 {
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn fnv1a64(name: &str) -> u64 {
        name.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01B3)
        })
    }

    /// Element i of `name`'s stream: the (i+1)-th splitmix64 output from the tensor's key.
    fn stream(name: &str, n: usize) -> impl Iterator<Item = u64> {
        let key = mix64(fnv1a64(name) ^ mix64(SEED));
        (1..=n as u64).map(move |i| mix64(key.wrapping_add(i.wrapping_mul(GAMMA))))
    }

    pub fn kind(name: &str) -> &'static str {
        if matches!(
            name,
            "embeddings.cls_token" | "embeddings.mask_token" | "embeddings.position_embeddings"
        ) {
            "token"
        } else if name.ends_with(".lambda1") {
            "layer_scale"
        } else if name.ends_with(".norm1.weight")
            || name.ends_with(".norm2.weight")
            || name == "layernorm.weight"
        {
            "ln_weight"
        } else if name.ends_with(".bias") {
            "bias"
        } else {
            assert!(name.ends_with(".weight"), "unclassified tensor {name}");
            "weight"
        }
    }

    pub fn tensor(name: &str, n: usize) -> Vec<f32> {
        let k = kind(name);
        let &(_, offset, half) = KINDS.iter().find(|(n, ..)| *n == k).unwrap();
        stream(name, n)
            .map(|u| {
                let s = ((u >> 40) as i64 - (1 << 23)) as f32 / (1u32 << 23) as f32;
                offset + half * s
            })
            .collect()
    }

    /// uint8 HWC: the stream's top byte on odd checker cells, integer gradients elsewhere.
    pub fn image(h: usize, w: usize) -> Vec<u8> {
        let noise: Vec<u8> = stream(&format!("image_{h}x{w}"), h * w * 3)
            .map(|u| (u >> 56) as u8)
            .collect();
        let mut img = Vec::with_capacity(h * w * 3);
        for y in 0..h {
            for x in 0..w {
                let smooth = [
                    x * 255 / (w - 1),
                    y * 255 / (h - 1),
                    (x + y) * 255 / (w + h - 2),
                ];
                for (c, s) in smooth.into_iter().enumerate() {
                    let odd = (x / CHECKER + y / CHECKER) % 2 == 1;
                    img.push(if odd {
                        noise[(y * w + x) * 3 + c]
                    } else {
                        s as u8
                    });
                }
            }
        }
        img
    }

    /// (Σ bits, Σ bits·(i+1) mod 2^64) of the f32 bit patterns, as the script writes them.
    pub fn checksum(v: &[f32]) -> (u64, u64) {
        v.iter().enumerate().fold((0u64, 0u64), |(s, ws), (i, x)| {
            let b = u64::from(x.to_bits());
            (s + b, ws.wrapping_add(b.wrapping_mul(i as u64 + 1)))
        })
    }

    /// (Σ bytes, Σ bytes·(i+1)).
    pub fn byte_checksum(v: &[u8]) -> (u64, u64) {
        v.iter().enumerate().fold((0u64, 0u64), |(s, ws), (i, &x)| {
            (s + u64::from(x), ws + u64::from(x) * (i as u64 + 1))
        })
    }
}

/// ViT-S/14 parity in CI without the 88 MB weights: the weights are regenerated from the
/// seeded hash (checked against the script's checksums first, so a generator mismatch is
/// reported as one) and the outputs compared with the committed `vits-seeded.io.safetensors`.
#[test]
fn vits_seeded_dinov2_equals_pytorch() {
    let dev = Device::Cpu;
    let dir = repo_root().join("tests/data/dinov2");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("vits-seeded.json")).unwrap())
            .unwrap();
    // The generator: its constants, the tensor set, then every tensor's bits.
    assert_eq!(meta["seed"].as_u64(), Some(seeded::SEED), "generator seed");
    for (kind, offset, half) in seeded::KINDS {
        let k = &meta["kinds"][kind];
        assert_eq!(
            (k["offset"].as_f64(), k["half_width"].as_f64()),
            (Some(f64::from(offset)), Some(f64::from(half))),
            "generator constants of kind {kind}"
        );
    }
    let cfg = Dinov2Config::vit_small();
    let expected = crate::dinov2::expected_tensors(&cfg);
    let listed = meta["tensors"].as_object().unwrap();
    let mut names: Vec<&str> = expected.iter().map(|(n, _)| n.as_str()).collect();
    names.sort_unstable();
    assert_eq!(
        listed.keys().map(String::as_str).collect::<Vec<_>>(),
        names,
        "the script's ViT-S/14 tensors are the loader's"
    );
    let mut weights = std::collections::HashMap::new();
    for (name, shape) in &expected {
        let want = &listed[name];
        assert_eq!(want["shape"], serde_json::json!(shape), "{name}: shape");
        assert_eq!(want["kind"], seeded::kind(name), "{name}: kind");
        let v = seeded::tensor(name, shape.iter().product());
        let (bits, weighted) = seeded::checksum(&v);
        assert_eq!(
            (Some(bits), Some(weighted)),
            (
                want["bits_sum"].as_u64(),
                want["bits_weighted_sum"].as_u64()
            ),
            "seeded generator mismatch (not a model mismatch): tensor `{name}`"
        );
        let sum: f64 = v.iter().map(|&x| f64::from(x)).sum();
        let abs: f64 = v.iter().map(|&x| f64::from(x).abs()).sum();
        assert!(
            (sum - want["sum"].as_f64().unwrap()).abs() <= 1e-9 * (1.0 + abs),
            "seeded generator mismatch: tensor `{name}` sums to {sum}"
        );
        if let Some(first) = want.get("first").and_then(|f| f.as_array()) {
            let first: Vec<f32> = first.iter().map(|x| x.as_f64().unwrap() as f32).collect();
            assert_eq!(
                v[..first.len()],
                first[..],
                "seeded generator: {name} starts"
            );
        }
        weights.insert(
            name.clone(),
            Tensor::from_vec(v, shape.clone(), &dev).unwrap(),
        );
    }
    let model = Dinov2::from_tensor_map("seeded ViT-S/14", &weights, &cfg, &dev).unwrap();
    drop(weights);

    let io = load_io(&dir.join("vits-seeded.io.safetensors"));
    let mut worst = 0.0f32;
    for (res, h, w, frame) in [("240x320", 240, 320, true), ("224x224", 224, 224, false)] {
        let img = seeded::image(h, w);
        let want = &meta["images"][res];
        assert_eq!(
            Some(seeded::byte_checksum(&img)),
            want["sum"].as_u64().zip(want["weighted_sum"].as_u64()),
            "seeded generator mismatch: image {res}"
        );
        // The frame goes the pipeline's way (resize to 224×308), the other straight in.
        let pixels = if frame {
            crate::preprocess::frame_to_pixels(&img, h, w, false, &dev).unwrap()
        } else {
            normalize_u8_hwc(&img, 1, h, w, &dev).unwrap()
        };
        let flat = pixels.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let sample: Vec<f32> = flat.into_iter().step_by(101).collect();
        let want: Vec<f32> = io[&format!("pixels_{res}")].to_vec1::<f32>().unwrap();
        assert_eq!(sample.len(), want.len(), "{res}: pixel sample");
        let d = sample
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        // Normalisation alone is bit-exact; the resize is within 1e-5 of PyTorch on [0, 1].
        assert!(
            d <= if frame { 1e-5 } else { 0.0 },
            "{res}: pixels differ by {d}"
        );
        let tokens = &io[&format!("tokens_{res}")];
        let pick = |t: &Tensor| t.index_select(tokens, 1).unwrap();
        let (_, _, ph, pw) = pixels.dims4().unwrap();
        let (gh, gw) = (ph / 14, pw / 14);
        let pos = model.position_embedding(gh, gw).unwrap();
        let d = max_abs_diff(
            &pick(&pos.narrow(1, 1, gh * gw).unwrap()),
            &io[&format!("pos_interp_{res}")],
        )
        .unwrap();
        assert!(
            d <= 1e-5,
            "{res}: interpolated position embedding differs by {d}"
        );
        let f = model.forward(&pixels, &[2, 5, 8, 11]).unwrap();
        let mut check = |name: String, got: &Tensor| {
            let d = max_abs_diff(got, &io[&name]).unwrap();
            // 2e-5, not the random cases' 1e-4: measured worst 5.5e-6 (other machines move
            // it by ~1e-6), and a LayerNorm eps of 1e-5 instead of 1e-6 moves it 1.9e-4.
            assert!(d <= 2e-5, "vits-seeded {name}: max |Δ| = {d}");
            worst = worst.max(d);
        };
        check(format!("patch_{res}"), &pick(&f.patch));
        check(format!("cls_{res}"), &f.cls);
        for (k, p, c) in &f.intermediate {
            check(format!("inter{k}_patch_{res}"), &pick(p));
            check(format!("inter{k}_cls_{res}"), c);
        }
    }
    eprintln!("seeded ViT-S/14 DINOv2 vs PyTorch: worst |Δ| = {worst:e}");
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
