//! `hp-policy`: the HAT / ACT policy in candle (`schemas/hp.policy.v1.md`): the CVAE
//! transformer, its loss, AdamW with PyTorch's semantics, checkpoints with PyTorch's
//! parameter names. Shared by `train` and the stages after it (predict, retarget,
//! evaluate, rollout).
//!
//! Every op used in training has a backward pass (`nn.rs` explains why candle-nn's fused
//! LayerNorm and softmax are not used), and every random draw (initialisation, dropout,
//! the CVAE noise) comes from `hp_core::rng` keyed by the seed, so training on the CPU is
//! a pure function of its inputs.

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod ensemble;
pub mod features;
pub mod loss;
pub mod model;
pub mod nn;
pub mod optim;
pub mod params;
pub mod sampler;
pub mod vision;

pub use config::{Backbone, CameraPos, DecoderOutput, FeatureStrategy, PolicyConfig};
pub use loss::Loss;
pub use model::{Inputs, Outputs, Policy, Target};
pub use optim::{AdamW, AdamWConfig};
pub use params::Params;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("input: {0}")]
    Input(String),
}

pub type Result<T, E = PolicyError> = std::result::Result<T, E>;

/// One training step: the forward pass with `dropout`, the loss, its gradients and one
/// AdamW update. `inputs` must carry the target (actions, padding, noise).
pub fn train_step(
    policy: &Policy,
    opt: &mut AdamW,
    inputs: &Inputs<'_>,
    dropout: &mut nn::Dropout,
) -> Result<Loss> {
    let target = inputs
        .target
        .as_ref()
        .ok_or_else(|| PolicyError::Input("a training step needs the target".into()))?;
    let out = policy.forward(inputs, dropout)?;
    let loss = Loss::compute(&policy.config, &out, target.actions, target.is_pad)?;
    let grads = loss.total.backward()?;
    opt.step(&policy.params.vars, &grads)?;
    Ok(loss)
}

#[cfg(test)]
mod tests;
