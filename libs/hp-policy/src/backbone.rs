//! The trainable ResNet-18 backbone (the original ACT's; `schemas/hp.policy.v1.md`
//! § Backbones): torchvision's `resnet18` up to `layer4` with DETR's `FrozenBatchNorm2d`
//! (fixed affine statistics, eps 1e-5), named as ACT's `state_dict`
//! (`model.backbones.0.0.body.*`, one backbone shared by every camera).
//!
//! DETR's rule decides what trains: `conv1` and `layer1` are frozen, `layer2`–`layer4`
//! train (at their own learning rate); every batch-norm tensor is a buffer. The frozen
//! part is computed from plain tensors, so the backward pass never visits it (candle's
//! max-pool has no backward for a 3×3 window with stride 2, and needs none here).

use candle_core::Tensor;

use crate::params::{Init, ParamSpec};
use crate::{PolicyError, Result};

/// The prefix of every backbone tensor.
pub const PREFIX: &str = "model.backbones.0.0.body.";

/// Output channels of `layer4`.
pub const CHANNELS: usize = 512;

/// The stride of `layer4`'s map: an `H × W` input gives a `⌈H/32⌉ × ⌈W/32⌉` grid.
pub const STRIDE: usize = 32;

const BN_EPS: f64 = 1e-5;

/// The output grid of an `h × w` input (each stride-2 step rounds up, as PyTorch's
/// `⌊(n + 2p − k)/s⌋ + 1` does for these kernels and paddings).
pub fn grid(h: usize, w: usize) -> [usize; 2] {
    [h.div_ceil(STRIDE), w.div_ceil(STRIDE)]
}

fn conv(out: &mut Vec<ParamSpec>, name: String, o: usize, i: usize, k: usize, trainable: bool) {
    out.push(ParamSpec {
        name,
        shape: vec![o, i, k, k],
        // torchvision: kaiming_normal_(mode = "fan_out", nonlinearity = "relu").
        init: Init::KaimingFanOut { fan_out: o * k * k },
        trainable,
    });
}

fn bn(out: &mut Vec<ParamSpec>, prefix: &str, c: usize) {
    for (n, init) in [
        ("weight", Init::Ones),
        ("bias", Init::Zeros),
        ("running_mean", Init::Zeros),
        ("running_var", Init::Ones),
    ] {
        out.push(ParamSpec {
            name: format!("{prefix}.{n}"),
            shape: vec![c],
            init,
            trainable: false,
        });
    }
}

/// Every backbone tensor, in torchvision's module order.
pub fn specs() -> Vec<ParamSpec> {
    let mut out = Vec::new();
    conv(&mut out, format!("{PREFIX}conv1.weight"), 64, 3, 7, false);
    bn(&mut out, &format!("{PREFIX}bn1"), 64);
    let mut cin = 64;
    for (layer, cout) in [(1, 64), (2, 128), (3, 256), (4, 512)] {
        let trainable = layer > 1;
        for block in 0..2 {
            let p = format!("{PREFIX}layer{layer}.{block}");
            let i = if block == 0 { cin } else { cout };
            conv(&mut out, format!("{p}.conv1.weight"), cout, i, 3, trainable);
            bn(&mut out, &format!("{p}.bn1"), cout);
            conv(
                &mut out,
                format!("{p}.conv2.weight"),
                cout,
                cout,
                3,
                trainable,
            );
            bn(&mut out, &format!("{p}.bn2"), cout);
            if block == 0 && layer > 1 {
                conv(
                    &mut out,
                    format!("{p}.downsample.0.weight"),
                    cout,
                    cin,
                    1,
                    trainable,
                );
                bn(&mut out, &format!("{p}.downsample.1"), cout);
            }
        }
        cin = cout;
    }
    out
}

/// Whether `name` is a batch-norm tensor of the backbone.
pub fn is_batch_norm(name: &str) -> bool {
    name.starts_with(PREFIX)
        && [".weight", ".bias", ".running_mean", ".running_var"]
            .iter()
            .any(|s| name.ends_with(s))
        && !name.ends_with("conv1.weight")
        && !name.ends_with("conv2.weight")
        && !name.ends_with("downsample.0.weight")
}

/// The backbone's forward pass: `(N, 3, H, W)` ImageNet-normalised pixels →
/// `(N, 512, ⌈H/32⌉, ⌈W/32⌉)`. `get` returns a tensor by its full name.
pub fn forward<'a>(x: &Tensor, get: &dyn Fn(&str) -> Result<&'a Tensor>) -> Result<Tensor> {
    let conv = |x: &Tensor, name: &str, pad: usize, stride: usize| -> Result<Tensor> {
        Ok(x.conv2d(get(&format!("{PREFIX}{name}.weight"))?, pad, stride, 1, 1)?)
    };
    // FrozenBatchNorm2d: scale = w·rsqrt(var + eps), shift = b − mean·scale.
    let bn = |x: &Tensor, name: &str| -> Result<Tensor> {
        let t = |s: &str| get(&format!("{PREFIX}{name}.{s}"));
        let scale = (t("weight")? * (t("running_var")? + BN_EPS)?.sqrt()?.recip()?)?;
        let shift = (t("bias")? - (t("running_mean")? * &scale)?)?;
        let c = scale.dim(0)?;
        Ok(x.broadcast_mul(&scale.reshape((1, c, 1, 1))?)?
            .broadcast_add(&shift.reshape((1, c, 1, 1))?)?)
    };
    if x.rank() != 4 || x.dim(1)? != 3 {
        return Err(PolicyError::Input(format!(
            "the ResNet-18 backbone takes (N, 3, H, W) pixels, got {:?}",
            x.dims()
        )));
    }
    let x = bn(&conv(x, "conv1", 3, 2)?, "bn1")?.relu()?;
    // MaxPool2d(3, 2, padding 1): after the ReLU every value is ≥ 0, so zero padding
    // equals PyTorch's −∞ padding.
    let x = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    let mut x = x.max_pool2d_with_stride(3, 2)?;
    for layer in 1..=4 {
        for block in 0..2 {
            let p = format!("layer{layer}.{block}");
            let stride = if block == 0 && layer > 1 { 2 } else { 1 };
            let h = bn(
                &conv(&x, &format!("{p}.conv1"), 1, stride)?,
                &format!("{p}.bn1"),
            )?
            .relu()?;
            let h = bn(&conv(&h, &format!("{p}.conv2"), 1, 1)?, &format!("{p}.bn2"))?;
            let identity = if block == 0 && layer > 1 {
                bn(
                    &conv(&x, &format!("{p}.downsample.0"), 0, 2)?,
                    &format!("{p}.downsample.1"),
                )?
            } else {
                x.clone()
            };
            x = (h + identity)?.relu()?;
        }
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_specs_are_resnet18_up_to_layer4() {
        let s = specs();
        let conv_params: usize = s
            .iter()
            .filter(|p| !is_batch_norm(&p.name))
            .map(|p| p.shape.iter().product::<usize>())
            .sum();
        // torchvision resnet18: 11,689,512 parameters; fc (513,000) and the batch norms
        // (9,600) are not convolutions.
        assert_eq!(conv_params, 11_689_512 - 513_000 - 9_600);
        let trainable: Vec<&str> = s
            .iter()
            .filter(|p| p.trainable)
            .map(|p| p.name.as_str())
            .collect();
        assert!(
            trainable
                .iter()
                .all(|n| !n.contains("layer1.") && !n.ends_with("body.conv1.weight"))
        );
        assert!(trainable.contains(&"model.backbones.0.0.body.layer2.0.downsample.0.weight"));
        assert!(is_batch_norm(
            "model.backbones.0.0.body.layer3.0.downsample.1.running_var"
        ));
        assert!(!is_batch_norm(
            "model.backbones.0.0.body.layer3.0.downsample.0.weight"
        ));
        assert_eq!(grid(96, 128), [3, 4]);
        assert_eq!(grid(112, 154), [4, 5]);
    }
}
