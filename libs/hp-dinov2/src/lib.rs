//! `hp-dinov2`: frozen DINOv2 features in Rust (the `encode` stage and, later, `train`).
//!
//! The model follows the Hugging Face `transformers` DINOv2 (the parity reference):
//! LayerNorm eps 1e-6, exact (erf) GELU, eager attention, layer scale on both residual
//! branches, position embeddings interpolated bicubically (A = −0.75, `align_corners =
//! False`, no antialiasing) to the patch grid with the CLS row unchanged, and
//! `hidden_states[k + 1]` = the output of block k. Weights come from a local safetensors
//! file in the `facebook/dinov2-small` key layout; nothing is ever downloaded.

pub mod dinov2;
pub mod features;
pub mod interp;
pub mod preprocess;

pub use dinov2::{Dinov2, Dinov2Config, Features, WeightsError};

#[cfg(test)]
mod tests;
