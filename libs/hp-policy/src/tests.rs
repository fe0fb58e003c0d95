//! Unit tests of the policy: gradients reach every parameter, training is deterministic,
//! and the model equals the PyTorch reference (`scripts/policy_reference.py`, fixtures in
//! `tests/data/policy/`).

use candle_core::{Device, Tensor};

use crate::nn::Dropout;
use crate::params::pattern_tensor;
use crate::{
    AdamW, AdamWConfig, DecoderOutput, FeatureStrategy, Inputs, Loss, Params, Policy, PolicyConfig,
    Target,
};

fn tiny(decoder_output: DecoderOutput) -> PolicyConfig {
    PolicyConfig {
        preset: "tiny".into(),
        hidden_dim: 16,
        nheads: 2,
        enc_layers: 2,
        cvae_enc_layers: 1,
        dec_layers: 3,
        dim_feedforward: 24,
        dropout: 0.1,
        latent_dim: 4,
        chunk: 5,
        state_dim: 54,
        action_dim: 54,
        decoder_output,
        feature_strategy: FeatureStrategy::Linear,
        feature_dim: 6,
        grid: [2, 3],
        cameras: 2,
        camera_pos: crate::CameraPos::Hat,
        kl_weight: 10.0,
        eef_weight: 2.0,
        backbone: crate::Backbone::Dinov2,
        image_size: [0, 0],
    }
}

struct Batch {
    features: Tensor,
    qpos: Tensor,
    actions: Tensor,
    is_pad: Tensor,
    eps: Tensor,
}

impl Batch {
    /// The training inputs (with the target).
    fn inputs(&self) -> Inputs<'_> {
        Inputs {
            features: &self.features,
            qpos: &self.qpos,
            target: Some(Target {
                actions: &self.actions,
                is_pad: &self.is_pad,
                eps: &self.eps,
            }),
        }
    }
}

fn batch(c: &PolicyConfig, b: usize) -> Batch {
    let dev = Device::Cpu;
    let [h, w] = c.grid;
    let mut pad = vec![0u8; b * c.chunk];
    for q in c.chunk - 2..c.chunk {
        pad[(b - 1) * c.chunk + q] = 1;
    }
    let features = match c.backbone {
        crate::Backbone::Dinov2 => [b, c.cameras, c.feature_channels(), h, w],
        crate::Backbone::Resnet18 => [b, c.cameras, 3, c.image_size[0], c.image_size[1]],
    };
    Batch {
        features: pattern_tensor(&features, 1000, 1.0, &dev).unwrap(),
        qpos: pattern_tensor(&[b, c.state_dim], 1001, 1.0, &dev).unwrap(),
        actions: pattern_tensor(&[b, c.chunk, c.action_dim], 1002, 1.0, &dev).unwrap(),
        is_pad: Tensor::from_vec(pad, (b, c.chunk), &dev).unwrap(),
        eps: pattern_tensor(&[b, c.latent_dim], 1003, 1.0, &dev).unwrap(),
    }
}

fn train_step(policy: &Policy, opt: &mut AdamW, bt: &Batch, step: u64) -> f32 {
    let inputs = bt.inputs();
    let mut drop = Dropout::train(policy.config.dropout, 7, step);
    let loss = crate::train_step(policy, opt, &inputs, &mut drop).unwrap();
    loss.total.to_scalar::<f32>().unwrap()
}

/// After one step, every parameter in the loss's graph gets a non-zero gradient (a
/// LayerNorm or softmax without a backward would leave everything upstream of it at
/// zero), except what ACT's structure zeroes in PyTorch too: `is_pad_head` has none (not
/// in the loss); decoder layer 1's self-attention sees an all-zero target, so its packed
/// in-projection weight never gets a gradient; under `first`, decoder layers 2… get exact
/// zeros.
#[test]
fn every_parameter_gets_a_gradient() {
    let cases = [
        tiny(DecoderOutput::First),
        tiny(DecoderOutput::Last),
        // The trainable ResNet-18: layer2–4 get gradients, conv1/layer1/batch norms are
        // buffers (DETR's rule) and get none.
        tiny(DecoderOutput::Last).with_resnet18(64, 96),
    ];
    for c in cases {
        let dec = c.decoder_output;
        let policy = Policy::new(c.clone(), Params::init(&c, 3, &Device::Cpu).unwrap()).unwrap();
        let bt = batch(&c, 3);
        // At initialisation the attention biases are 0, which zeroes a few more gradients
        // for that one step; after it they are not.
        let mut opt = AdamW::new(AdamWConfig {
            lr: 1e-3,
            ..AdamWConfig::default()
        });
        train_step(&policy, &mut opt, &bt, 0);
        let inputs = bt.inputs();
        let out = policy.forward(&inputs, &mut Dropout::off()).unwrap();
        let loss = Loss::compute(&c, &out, &bt.actions, &bt.is_pad).unwrap();
        let grads = loss.total.backward().unwrap();
        let mut zero = Vec::new();
        let mut none = Vec::new();
        let mut smallest = f32::INFINITY;
        for (name, var) in &policy.params.vars {
            match grads.get(var.as_tensor()) {
                None => none.push(name.clone()),
                Some(g) => {
                    let m = g.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
                    // Structural zeros come out as exact zeros or rounding (softmax
                    // weights summing to 1 ± ε); real gradients here are ≥ 1e-4.
                    let m = m.to_scalar::<f32>().unwrap();
                    if m < 1e-7 {
                        zero.push(name.clone());
                    } else {
                        smallest = smallest.min(m);
                    }
                }
            }
        }
        assert_eq!(
            none,
            ["model.is_pad_head.bias", "model.is_pad_head.weight"],
            "{dec:?}"
        );
        let structural = "model.transformer.decoder.layers.0.self_attn.in_proj_weight";
        let want: Vec<&String> = policy
            .params
            .vars
            .keys()
            .filter(|n| {
                *n == structural
                    || (dec == DecoderOutput::First
                        && n.starts_with("model.transformer.decoder.layers.")
                        && !n.starts_with("model.transformer.decoder.layers.0."))
            })
            .collect();
        assert_eq!(
            zero.iter().collect::<Vec<_>>(),
            want,
            "{dec:?}: zero gradients"
        );
        assert!(
            smallest > 1e-5,
            "{dec:?}: the smallest real gradient is {smallest}"
        );
        if c.backbone == crate::Backbone::Resnet18 {
            let prefix = crate::backbone::PREFIX;
            let trained = policy.params.vars.keys().filter(|n| n.starts_with(prefix));
            assert_eq!(
                trained.count(),
                15,
                "layer2–4: 2 blocks × 2 convs + downsample"
            );
            let frozen = policy
                .params
                .buffers
                .keys()
                .filter(|n| n.starts_with(prefix));
            // conv1 + bn1, layer1 (2 × (2 convs + 2 batch norms of 4)), layers 2–4 (5 batch norms of 4).
            assert_eq!(frozen.count(), 1 + 4 + 2 * (2 + 2 * 4) + 3 * 5 * 4);
        }
    }
}

/// A fixed seed gives bit-identical weights (dropout on), and a different dropout seed
/// different ones.
#[test]
fn training_is_deterministic() {
    let c = tiny(DecoderOutput::First);
    let run = |seed: u64| {
        let policy = Policy::new(c.clone(), Params::init(&c, 5, &Device::Cpu).unwrap()).unwrap();
        let mut opt = AdamW::new(AdamWConfig {
            lr: 1e-3,
            ..AdamWConfig::default()
        });
        let bt = batch(&c, 2);
        let mut losses = Vec::new();
        for step in 0..4 {
            let inputs = bt.inputs();
            let mut drop = Dropout::train(c.dropout, seed, step);
            let loss = crate::train_step(&policy, &mut opt, &inputs, &mut drop).unwrap();
            losses.push(loss.total.to_scalar::<f32>().unwrap());
        }
        let w: Vec<f32> = policy.params.vars["model.action_head.weight"]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        (losses, w)
    };
    let (a, b) = (run(1), run(1));
    assert_eq!(a, b);
    assert_ne!(run(2).1, a.1, "dropout depends on its seed");
    assert!(a.0[3] < a.0[0], "the loss goes down: {:?}", a.0);
}

/// The optimizer state round-trips: saving after step 2 and resuming gives step 4's
/// weights bit for bit.
#[test]
fn optimizer_state_resumes_exactly() {
    let c = tiny(DecoderOutput::First);
    let dir = std::env::temp_dir().join(format!("hp-policy-resume-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bt = batch(&c, 2);
    let cfg = AdamWConfig {
        lr: 1e-3,
        ..AdamWConfig::default()
    };
    let straight = Policy::new(c.clone(), Params::init(&c, 9, &Device::Cpu).unwrap()).unwrap();
    let mut opt = AdamW::new(cfg);
    for s in 0..4 {
        train_step(&straight, &mut opt, &bt, s);
    }
    let first = Policy::new(c.clone(), Params::init(&c, 9, &Device::Cpu).unwrap()).unwrap();
    let mut opt = AdamW::new(cfg);
    for s in 0..2 {
        train_step(&first, &mut opt, &bt, s);
    }
    first.params.save(&dir.join("model.safetensors")).unwrap();
    opt.save(&dir.join("optimizer.safetensors")).unwrap();
    drop(first);
    let params = Params::load(&c, &dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let resumed = Policy::new(c.clone(), params).unwrap();
    let mut opt = AdamW::load(cfg, &dir.join("optimizer.safetensors"), &Device::Cpu).unwrap();
    for s in 2..4 {
        train_step(&resumed, &mut opt, &bt, s);
    }
    for (name, v) in &straight.params.vars {
        let a: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = resumed.params.vars[name]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(a, b, "{name}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A checkpoint of another configuration is a precise error.
#[test]
fn a_wrong_checkpoint_is_a_precise_error() {
    let c = tiny(DecoderOutput::First);
    let dir = std::env::temp_dir().join(format!("hp-policy-wrong-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("model.safetensors");
    Params::init(&c, 1, &Device::Cpu).unwrap().save(&p).unwrap();
    let other = PolicyConfig {
        dim_feedforward: 32,
        ..c.clone()
    };
    let e = Params::load(&other, &p, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("linear1.weight") && e.contains("expected [32, 16]"),
        "{e}"
    );
    let fewer = PolicyConfig {
        enc_layers: 1,
        ..c.clone()
    };
    let e = Params::load(&fewer, &p, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("unexpected tensor `model.transformer.encoder.layers.1"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------- PyTorch parity

use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/policy")
}

fn json(name: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixtures().join(name)).unwrap()).unwrap()
}

fn load(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(name), &Device::Cpu).unwrap()
}

fn vals(t: &Tensor) -> Vec<f32> {
    t.to_dtype(candle_core::DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    f64::from(vals(t)[0])
}

/// Elements of a parameter whose gradient is zero in exact arithmetic (the reference's
/// `noise_driven`: "[a:b] …" over a 1-D tensor, "rows [a:b] …" over a 2-D one).
fn noise_mask(spec: Option<&serde_json::Value>, shape: &[usize]) -> Vec<bool> {
    let n: usize = shape.iter().product();
    let mut mask = vec![false; n];
    let Some(s) = spec.and_then(|v| v.as_str()) else {
        return mask;
    };
    let inner = &s[s.find('[').unwrap() + 1..s.find(']').unwrap()];
    let (a, b) = inner.split_once(':').unwrap();
    let (a, b): (usize, usize) = (a.parse().unwrap(), b.parse().unwrap());
    let row: usize = if s.starts_with("rows") {
        shape[1..].iter().product()
    } else {
        1
    };
    for m in &mut mask[a * row..b * row] {
        *m = true;
    }
    mask
}

fn config_from(v: &serde_json::Value) -> PolicyConfig {
    let mut v = v.clone();
    v.as_object_mut()
        .unwrap()
        .entry("preset")
        .or_insert(serde_json::json!("parity"));
    serde_json::from_value(v).unwrap()
}

/// The small case against `scripts/policy_reference.py`: the forward pass, the loss terms,
/// every gradient, and the weights after 20 AdamW steps.
#[test]
fn small_policy_equals_pytorch() {
    let meta = json("small.expected.json");
    let c = config_from(&json("small.config.json"));
    let params =
        Params::load(&c, &fixtures().join("small.init.safetensors"), &Device::Cpu).unwrap();
    let policy = Policy::new(c.clone(), params).unwrap();
    let batch = load("small.batch.safetensors");
    let want = load("small.expected.safetensors");
    let eps_all = &batch["eps"];
    let (features, qpos, actions, is_pad) = (
        &batch["features"],
        &batch["qpos"],
        &batch["actions"],
        &batch["is_pad"],
    );
    let forward = |eps: &Tensor| {
        let out = policy
            .forward(
                &Inputs {
                    features,
                    qpos,
                    target: Some(Target {
                        actions,
                        is_pad,
                        eps,
                    }),
                },
                &mut Dropout::off(),
            )
            .unwrap();
        let loss = Loss::compute(&c, &out, actions, is_pad).unwrap();
        (out, loss)
    };
    let (out, loss) = forward(&eps_all.get(0).unwrap());
    let close = |got: &Tensor, name: &str, atol: f32| {
        let (g, w) = (vals(got), vals(&want[name]));
        assert_eq!(g.len(), w.len(), "{name}");
        let d = g
            .iter()
            .zip(&w)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(d <= atol, "{name}: max |Δ| = {d:e}");
        d
    };
    let mut worst_fwd = 0.0f32;
    worst_fwd = worst_fwd.max(close(&out.a_hat, "a_hat", 1e-5));
    worst_fwd = worst_fwd.max(close(&out.is_pad_hat, "is_pad_hat", 1e-5));
    worst_fwd = worst_fwd.max(close(out.mu.as_ref().unwrap(), "mu", 1e-5));
    worst_fwd = worst_fwd.max(close(out.logvar.as_ref().unwrap(), "logvar", 1e-5));
    let infer = policy
        .forward(
            &Inputs {
                features,
                qpos,
                target: None,
            },
            &mut Dropout::off(),
        )
        .unwrap();
    worst_fwd = worst_fwd.max(close(&infer.a_hat, "a_hat_infer", 1e-5));
    for (name, t) in [
        ("l1", &loss.l1),
        ("kl", &loss.kl),
        ("eef", &loss.eef),
        ("loss", &loss.total),
    ] {
        let (g, w) = (scalar(t), scalar(&want[name]));
        assert!(
            (g - w).abs() <= 1e-5 * w.abs().max(1e-3),
            "{name}: {g} vs {w}"
        );
    }
    // Every gradient: within 1e-4 of the tensor's largest (elements with an exactly zero
    // gradient in exact arithmetic compared absolutely).
    let grads = loss.total.backward().unwrap();
    let no_grad: Vec<&str> = meta["no_grad"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let mut worst_grad = 0.0f32;
    for (name, var) in &policy.params.vars {
        let g = grads.get(var.as_tensor());
        let key = format!("grad.{name}");
        if no_grad.contains(&name.as_str()) {
            assert!(
                g.is_none() && !want.contains_key(&key),
                "{name} has no gradient in PyTorch"
            );
            continue;
        }
        let (g, w) = (
            vals(g.unwrap_or_else(|| panic!("{name}: no gradient"))),
            vals(&want[&key]),
        );
        let noise = noise_mask(meta["noise_driven"].get(name), var.dims());
        let scale = w.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        for (i, (a, b)) in g.iter().zip(&w).enumerate() {
            let d = (a - b).abs();
            if noise[i] {
                assert!(d <= 1e-5, "{name}[{i}] (noise-driven): {a} vs {b}");
            } else {
                let rel = d / scale.max(1e-12);
                worst_grad = worst_grad.max(rel);
                assert!(
                    d <= 1e-4 * scale + 1e-7,
                    "{name}[{i}]: {a} vs {b} (scale {scale})"
                );
            }
        }
    }
    // 20 AdamW steps on the same batch, each with its own noise.
    let o = &meta["optimizer"];
    let mut opt = AdamW::new(AdamWConfig {
        lr: o["lr"].as_f64().unwrap(),
        beta1: o["betas"][0].as_f64().unwrap(),
        beta2: o["betas"][1].as_f64().unwrap(),
        eps: o["eps"].as_f64().unwrap(),
        weight_decay: o["weight_decay"].as_f64().unwrap(),
        ..AdamWConfig::default()
    });
    let losses = vals(&want["losses"]);
    let steps = losses.len();
    let mut worst_loss = 0.0f64;
    for (t, want_loss) in losses.iter().enumerate() {
        let (_, l) = forward(&eps_all.get(t).unwrap());
        let got = scalar(&l.total);
        let rel = (got - f64::from(*want_loss)).abs() / f64::from(want_loss.abs());
        worst_loss = worst_loss.max(rel);
        assert!(rel <= 1e-5, "step {t}: loss {got} vs {want_loss}");
        let grads = l.total.backward().unwrap();
        opt.step(&policy.params.vars, &grads).unwrap();
    }
    let lr = o["lr"].as_f64().unwrap() as f32;
    let mut worst_w = 0.0f32;
    for (name, var) in &policy.params.vars {
        let (g, w) = (vals(var.as_tensor()), vals(&want[&format!("final.{name}")]));
        let noise = noise_mask(meta["noise_driven"].get(name), var.dims());
        for (i, (a, b)) in g.iter().zip(&w).enumerate() {
            let d = (a - b).abs();
            if noise[i] {
                assert!(
                    d <= 2.0 * lr * steps as f32,
                    "{name}[{i}] (noise-driven): {a} vs {b}"
                );
            } else {
                worst_w = worst_w.max(d);
                assert!(d <= 1e-5, "{name}[{i}] after {steps} steps: {a} vs {b}");
            }
        }
    }
    eprintln!(
        "small policy vs PyTorch: forward {worst_fwd:e}, gradients {worst_grad:e} of the \
         largest, losses {worst_loss:e} relative, weights after {steps} steps {worst_w:e}"
    );
}

/// One full-size `hat` step (73 M parameters, the `pattern` weights and batch, so nothing
/// large is committed) against PyTorch: loss terms, outputs, every gradient (sum, L2 and
/// samples) and the weights after one AdamW step.
/// One `pattern` case of the reference (`hat1`, `resnet1`): the forward pass, the loss
/// terms, every gradient's sum, L2 and samples, the parameters' samples after one AdamW
/// step, and the total loss of `meta["losses"]` steps when listed. `input` names the
/// image input (`features` or `pixels`), `pad_last` the padded steps of sample 1.
fn pattern_case(meta: &serde_json::Value, input: &str, pad_last: usize) -> (usize, f64) {
    let c = config_from(&meta["config"]);
    let dev = Device::Cpu;
    let params = Params::pattern(&c, &dev).unwrap();
    let policy = Policy::new(c.clone(), params).unwrap();
    let sh = &meta["batch"]["shapes"];
    let shape = |k: &str| -> Vec<usize> {
        sh[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect()
    };
    let keys = &meta["batch"]["pattern_keys"];
    let pat = |k: &str| pattern_tensor(&shape(k), keys[k].as_u64().unwrap(), 1.0, &dev).unwrap();
    let (features, qpos, actions, eps) = (pat(input), pat("qpos"), pat("actions"), pat("eps"));
    let q = c.chunk;
    let mut pad = vec![0u8; 2 * q];
    for p in &mut pad[2 * q - pad_last..] {
        *p = 1;
    }
    let is_pad = Tensor::from_vec(pad, (2, q), &dev).unwrap();
    let inputs = Inputs {
        features: &features,
        qpos: &qpos,
        target: Some(Target {
            actions: &actions,
            is_pad: &is_pad,
            eps: &eps,
        }),
    };
    let out = policy.forward(&inputs, &mut Dropout::off()).unwrap();
    let loss = Loss::compute(&c, &out, &actions, &is_pad).unwrap();
    for (name, t) in [
        ("l1", &loss.l1),
        ("kl", &loss.kl),
        ("eef", &loss.eef),
        ("loss", &loss.total),
    ] {
        let (g, w) = (scalar(t), meta["loss"][name].as_f64().unwrap());
        assert!((g - w).abs() <= 1e-5 * w.abs(), "{name}: {g} vs {w}");
    }
    let samples = |t: &Tensor, want: &serde_json::Value, what: &str, atol: f64| {
        let v = vals(t);
        let sum: f64 = v.iter().map(|&x| f64::from(x)).sum();
        let ws = want["sum"].as_f64().unwrap();
        assert!(
            (sum - ws).abs() <= 1e-4 * ws.abs().max(1.0),
            "{what} sum {sum} vs {ws}"
        );
        for (j, w) in want["samples"].as_array().unwrap().iter().enumerate() {
            let i = (j as u64 * 2654435761 + 12345) % v.len() as u64;
            let d = (f64::from(v[i as usize]) - w.as_f64().unwrap()).abs();
            assert!(d <= atol, "{what}[{i}]: {} vs {w}", v[i as usize]);
        }
    };
    samples(&out.a_hat, &meta["a_hat"], "a_hat", 1e-5);
    samples(&out.is_pad_hat, &meta["is_pad_hat"], "is_pad_hat", 1e-5);
    samples(out.mu.as_ref().unwrap(), &meta["mu"], "mu", 1e-5);
    samples(
        out.logvar.as_ref().unwrap(),
        &meta["logvar"],
        "logvar",
        1e-5,
    );
    let grads = loss.total.backward().unwrap();
    let mut opt = AdamW::new(AdamWConfig::default());
    let mut worst = 0.0f64;
    let mut checked = 0;
    let mut grad_of = HashMap::new();
    for (name, var) in &policy.params.vars {
        let p = &meta["parameters"][name];
        match grads.get(var.as_tensor()) {
            None => assert!(p["grad_sum"].is_null(), "{name}: PyTorch has a gradient"),
            Some(g) => {
                let v = vals(g);
                let scale = p["grad_max_abs"].as_f64().unwrap().max(1e-30);
                let sum: f64 = v.iter().map(|&x| f64::from(x)).sum();
                let l2: f64 = v
                    .iter()
                    .map(|&x| f64::from(x) * f64::from(x))
                    .sum::<f64>()
                    .sqrt();
                let noise = noise_mask(meta["noise_driven"].get(name), var.dims());
                let n_noise = noise.iter().filter(|m| **m).count();
                let ws = p["grad_sum"].as_f64().unwrap();
                let wl = p["grad_l2"].as_f64().unwrap();
                if n_noise == 0 {
                    // A sum of N elements: rounding grows with √N.
                    let tol = 1e-4 * scale * (v.len() as f64).sqrt();
                    assert!((sum - ws).abs() <= tol, "{name}: grad sum {sum} vs {ws}");
                    assert!(
                        (l2 - wl).abs() <= 1e-4 * wl.max(scale),
                        "{name}: grad L2 {l2} vs {wl}"
                    );
                }
                for (j, w) in p["grad_samples"].as_array().unwrap().iter().enumerate() {
                    let i = ((j as u64 * 2654435761 + 12345) % v.len() as u64) as usize;
                    let d = (f64::from(v[i]) - w.as_f64().unwrap()).abs();
                    if noise[i] {
                        assert!(d <= 1e-5 * scale.max(1.0), "{name}[{i}] (noise-driven)");
                    } else {
                        worst = worst.max(d / scale);
                        assert!(
                            d <= 1e-4 * scale,
                            "{name}[{i}]: grad {} vs {w} (scale {scale})",
                            v[i]
                        );
                    }
                    checked += 1;
                }
                grad_of.insert(name.clone(), ());
            }
        }
    }
    opt.step(&policy.params.vars, &grads).unwrap();
    for (name, var) in &policy.params.vars {
        let p = &meta["parameters"][name];
        let v = vals(var.as_tensor());
        let stable = p["param_samples_stable"].as_array().unwrap();
        for (j, w) in p["param_samples"].as_array().unwrap().iter().enumerate() {
            let i = ((j as u64 * 2654435761 + 12345) % v.len() as u64) as usize;
            let d = (f64::from(v[i]) - w.as_f64().unwrap()).abs();
            let tol = if stable[j].as_bool().unwrap() {
                1e-6
            } else {
                2e-4
            };
            assert!(d <= tol, "{name}[{i}] after one step: {} vs {w}", v[i]);
        }
    }
    // Further steps: the total loss before each update.
    if let Some(losses) = meta["losses"].as_array() {
        for (t, w) in losses.iter().enumerate().skip(1) {
            let out = policy.forward(&inputs, &mut Dropout::off()).unwrap();
            let loss = Loss::compute(&c, &out, &actions, &is_pad).unwrap();
            let (g, w) = (scalar(&loss.total), w.as_f64().unwrap());
            assert!(
                (g - w).abs() <= 1e-5 * w.abs(),
                "loss at step {t}: {g} vs {w}"
            );
            let grads = loss.total.backward().unwrap();
            opt.step(&policy.params.vars, &grads).unwrap();
        }
    }
    (checked, worst)
}

#[test]
fn full_hat_step_equals_pytorch() {
    let meta = json("hat1.expected.json");
    let c = config_from(&meta["config"]);
    assert_eq!(
        Params::pattern(&c, &Device::Cpu).unwrap().numel(),
        73_120_833
    );
    let (checked, worst) = pattern_case(&meta, "features", 30);
    assert!(checked > 1500);
    eprintln!(
        "full hat step vs PyTorch: {checked} gradient samples, worst {worst:e} of the tensor's largest"
    );
}

/// The trainable ResNet-18 (ACT's backbone) against torchvision's: its `layer4` map, the
/// loss, every gradient (conv1/layer1 frozen: none, as `requires_grad = False`), one step
/// of the two-group AdamW (backbone at `lr_backbone`), and the loss over five steps.
#[test]
fn resnet_backbone_equals_torchvision() {
    let meta = json("resnet1.expected.json");
    let c = config_from(&meta["config"]);
    let dev = Device::Cpu;
    let params = Params::pattern(&c, &dev).unwrap();
    let get = |n: &str| params.get(n);
    let shape: Vec<usize> = meta["batch"]["shapes"]["pixels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let pixels = pattern_tensor(&shape, 1000, 1.0, &dev).unwrap();
    let cam0 = pixels.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let map = crate::backbone::forward(&cam0, &get).unwrap();
    let want = &meta["backbone_out_cam0"];
    let v = vals(&map);
    let sum: f64 = v.iter().map(|&x| f64::from(x)).sum();
    let ws = want["sum"].as_f64().unwrap();
    assert!(
        (sum - ws).abs() <= 1e-5 * ws.abs(),
        "layer4 sum {sum} vs {ws}"
    );
    for (j, w) in want["samples"].as_array().unwrap().iter().enumerate() {
        let i = ((j as u64 * 2654435761 + 12345) % v.len() as u64) as usize;
        let w = w.as_f64().unwrap();
        assert!(
            (f64::from(v[i]) - w).abs() <= 1e-5 * w.abs().max(1.0),
            "layer4[{i}]"
        );
    }
    let (checked, worst) = pattern_case(&meta, "pixels", 2);
    assert!(checked > 500, "{checked}");
    eprintln!("resnet18 vs torchvision: {checked} gradient samples, worst {worst:e}");
}

/// A checkpoint folder round-trips (the loaded model predicts what the saved one did, and
/// the denormalized chunk is the inverse of the shards' normalization), and is left in
/// `target/policy-checkpoint/` with a prediction for `scripts/policy_reference.py
/// check-checkpoint` (PyTorch loading it strictly, without our code).
#[test]
fn checkpoints_round_trip_and_load_into_pytorch() {
    let mut c = tiny(DecoderOutput::First);
    c.state_dim = 128;
    c.action_dim = 128;
    checkpoint_case(&c, "policy-checkpoint");
    // With the trainable ResNet-18: its parameters and batch-norm buffers travel too.
    checkpoint_case(
        &c.clone().with_resnet18(64, 96),
        "policy-checkpoint-resnet18",
    );
}

fn checkpoint_case(c: &PolicyConfig, name: &str) {
    use crate::checkpoint::{
        self, CheckpointConfig, GroupTables, Loaded, Normalization, Space, Table,
    };
    let c = c.clone();
    let dev = Device::Cpu;
    let params = Params::init(&c, 21, &dev).unwrap();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../target")
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    let table = |k: f64| Table {
        mean: (0..54).map(|i| k * i as f64 / 54.0).collect(),
        std_clipped: (0..54).map(|i| 0.5 + i as f64 / 100.0).collect(),
    };
    let norm = Normalization {
        schema: checkpoint::NORMALIZATION_SCHEMA.into(),
        mode: checkpoint::NormMode::PerEmbodiment,
        eps: 1e-6,
        formula: "(x - mean) / (std_clipped + eps), f32".into(),
        stats_digest: "0".repeat(64),
        groups: [(
            "human".to_string(),
            GroupTables {
                state: table(0.1),
                action: table(-0.2),
            },
        )]
        .into_iter()
        .collect(),
    };
    let cfg = CheckpointConfig {
        schema: checkpoint::SCHEMA.into(),
        model: c.clone(),
        space: Space::Hat128,
        step: 7,
        provenance: serde_json::json!({}),
    };
    checkpoint::save(&dir, &params, &cfg, &norm).unwrap();
    let loaded = Loaded::load(&dir, &dev).unwrap();
    let bt = batch(&c, 1);
    let features = bt.features.get(0).unwrap();
    let state: Vec<f64> = (0..54).map(|i| (i as f64 * 0.37).sin()).collect();
    let p = loaded.predict(&features, &state, "human").unwrap();
    assert_eq!(p.unified.len(), c.chunk);
    // The same forward by hand: normalized state in the 128-D slots, then denormalized.
    let g = &norm.groups["human"];
    let s128 = Space::Hat128
        .embed(&norm.normalize(&g.state, &state))
        .unwrap();
    let qpos = Tensor::from_vec(s128, (1, 128), &dev).unwrap();
    let policy = Policy::new(c.clone(), params).unwrap();
    let out = policy
        .forward(
            &Inputs {
                features: &features.unsqueeze(0).unwrap(),
                qpos: &qpos,
                target: None,
            },
            &mut Dropout::off(),
        )
        .unwrap();
    let rows: Vec<Vec<f32>> = out.a_hat.squeeze(0).unwrap().to_vec2().unwrap();
    for (r, u) in rows.iter().zip(&p.unified) {
        let back = norm.denormalize(&g.action, &Space::Hat128.unified(r).unwrap());
        assert_eq!(&back, u);
    }
    // What PyTorch must predict from the same files.
    let inputs: HashMap<String, Tensor> = [
        ("features".to_string(), features.unsqueeze(0).unwrap()),
        ("qpos".to_string(), qpos.clone()),
    ]
    .into_iter()
    .collect();
    candle_core::safetensors::save(&inputs, dir.join("predict_inputs.safetensors")).unwrap();
    let outputs: HashMap<String, Tensor> = [("a_hat".to_string(), out.a_hat)].into_iter().collect();
    candle_core::safetensors::save(&outputs, dir.join("predict_outputs.safetensors")).unwrap();
    // A wrong checkpoint folder is a precise error.
    std::fs::remove_file(dir.join("normalization.json")).unwrap();
    let e = Loaded::load(&dir, &dev).err().unwrap().to_string();
    assert!(e.contains("normalization.json"), "{e}");
    checkpoint::save(&dir, &policy.params, &cfg, &norm).unwrap();
}

/// The optimizer's moments hold no autograd history: a leaf's gradient can record the ops
/// that made it (a convolution's kernel gradient convolves the forward activations), and
/// moments built from it kept every step's graph alive (+426 MB a step on ResNet-18
/// before the fix).
#[test]
fn optimizer_state_keeps_no_graph() {
    let c = tiny(DecoderOutput::Last).with_resnet18(32, 32);
    let policy = Policy::new(c.clone(), Params::init(&c, 3, &Device::Cpu).unwrap()).unwrap();
    let bt = batch(&c, 2);
    let mut opt = AdamW::new(AdamWConfig::default());
    train_step(&policy, &mut opt, &bt, 0);
    let state = opt.state_tensors().unwrap();
    assert!(state.len() > 100);
    let tracking: Vec<&String> = state
        .iter()
        .filter(|(_, t)| t.track_op())
        .map(|(k, _)| k)
        .collect();
    assert!(tracking.is_empty(), "moments with a graph: {tracking:?}");
}

/// A pretrained ResNet-18 file in torchvision's names (what `torch.save(resnet18().
/// state_dict())` + safetensors gives, `fc.*` and `num_batches_tracked` included) replaces
/// every backbone tensor, trainable or buffer; a file of another network is refused.
#[test]
fn pretrained_backbone_weights_load_by_torchvision_names() {
    let c = tiny(DecoderOutput::Last).with_resnet18(32, 32);
    let dev = Device::Cpu;
    let src = Params::pattern(&c, &dev).unwrap();
    let prefix = crate::backbone::PREFIX;
    let mut file: HashMap<String, Tensor> = HashMap::new();
    for (k, v) in &src.vars {
        if let Some(short) = k.strip_prefix(prefix) {
            file.insert(short.to_string(), v.as_tensor().clone());
        }
    }
    for (k, v) in &src.buffers {
        if let Some(short) = k.strip_prefix(prefix) {
            file.insert(short.to_string(), v.clone());
        }
    }
    file.insert(
        "fc.weight".into(),
        Tensor::zeros((1000, 512), candle_core::DType::F32, &dev).unwrap(),
    );
    file.insert(
        "bn1.num_batches_tracked".into(),
        Tensor::zeros(1, candle_core::DType::I64, &dev).unwrap(),
    );
    let dir = std::env::temp_dir().join(format!("hp-policy-resnet-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("resnet18.safetensors");
    candle_core::safetensors::save(&file, &path).unwrap();
    let mut p = Params::init(&c, 5, &dev).unwrap();
    assert_eq!(
        p.load_backbone(&c, &path).unwrap(),
        crate::backbone::specs().len()
    );
    for name in [
        "model.backbones.0.0.body.layer4.1.conv2.weight",
        "model.backbones.0.0.body.bn1.running_var",
        "model.backbones.0.0.body.conv1.weight",
    ] {
        let d = crate::nn::max_abs_diff(p.get(name).unwrap(), src.get(name).unwrap()).unwrap();
        assert_eq!(d, 0.0, "{name}");
    }
    assert!(
        p.vars
            .contains_key("model.backbones.0.0.body.layer4.1.conv2.weight"),
        "still trainable"
    );
    file.insert(
        "layer1.2.conv1.weight".into(),
        Tensor::zeros((64, 64, 3, 3), candle_core::DType::F32, &dev).unwrap(),
    );
    candle_core::safetensors::save(&file, &path).unwrap();
    let e = p.load_backbone(&c, &path).err().unwrap().to_string();
    assert!(
        e.contains("unexpected tensor `layer1.2.conv1.weight`"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
