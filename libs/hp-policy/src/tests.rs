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
    }
}

struct Batch {
    features: Tensor,
    qpos: Tensor,
    actions: Tensor,
    is_pad: Tensor,
    eps: Tensor,
}

fn batch(c: &PolicyConfig, b: usize) -> Batch {
    let dev = Device::Cpu;
    let [h, w] = c.grid;
    let mut pad = vec![0u8; b * c.chunk];
    for q in c.chunk - 2..c.chunk {
        pad[(b - 1) * c.chunk + q] = 1;
    }
    Batch {
        features: pattern_tensor(&[b, c.cameras, c.feature_channels(), h, w], 1000, 1.0, &dev)
            .unwrap(),
        qpos: pattern_tensor(&[b, c.state_dim], 1001, 1.0, &dev).unwrap(),
        actions: pattern_tensor(&[b, c.chunk, c.action_dim], 1002, 1.0, &dev).unwrap(),
        is_pad: Tensor::from_vec(pad, (b, c.chunk), &dev).unwrap(),
        eps: pattern_tensor(&[b, c.latent_dim], 1003, 1.0, &dev).unwrap(),
    }
}

fn train_step(policy: &Policy, opt: &mut AdamW, bt: &Batch, step: u64) -> f32 {
    let inputs = Inputs {
        features: &bt.features,
        qpos: &bt.qpos,
        target: Some(Target {
            actions: &bt.actions,
            is_pad: &bt.is_pad,
            eps: &bt.eps,
        }),
    };
    let mut drop = Dropout::train(policy.config.dropout, 7, step);
    let out = policy.forward(&inputs, &mut drop).unwrap();
    let loss = Loss::compute(&policy.config, &out, &bt.actions, &bt.is_pad).unwrap();
    let grads = loss.total.backward().unwrap();
    opt.step(&policy.params.vars, &grads).unwrap();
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
    for dec in [DecoderOutput::First, DecoderOutput::Last] {
        let c = tiny(dec);
        let policy = Policy::new(c.clone(), Params::init(&c, 3, &Device::Cpu).unwrap()).unwrap();
        let bt = batch(&c, 3);
        // At initialisation the attention biases are 0, which zeroes a few more gradients
        // for that one step; after it they are not.
        let mut opt = AdamW::new(AdamWConfig {
            lr: 1e-3,
            ..AdamWConfig::default()
        });
        train_step(&policy, &mut opt, &bt, 0);
        let inputs = Inputs {
            features: &bt.features,
            qpos: &bt.qpos,
            target: Some(Target {
                actions: &bt.actions,
                is_pad: &bt.is_pad,
                eps: &bt.eps,
            }),
        };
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
            let inputs = Inputs {
                features: &bt.features,
                qpos: &bt.qpos,
                target: Some(Target {
                    actions: &bt.actions,
                    is_pad: &bt.is_pad,
                    eps: &bt.eps,
                }),
            };
            let mut drop = Dropout::train(c.dropout, seed, step);
            let out = policy.forward(&inputs, &mut drop).unwrap();
            let loss = Loss::compute(&c, &out, &bt.actions, &bt.is_pad).unwrap();
            let grads = loss.total.backward().unwrap();
            opt.step(&policy.params.vars, &grads).unwrap();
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
