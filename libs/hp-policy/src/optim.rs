//! AdamW with PyTorch's single-tensor semantics (`torch.optim.AdamW`, the CPU default):
//! per parameter its own step count, `m ← lerp(m, g, 1 − β₁)`, `v ← β₂v + (1 − β₂)g²`,
//! `θ ← θ(1 − lr·λ)`, `θ ← θ − (lr/(1 − β₁ᵗ))·m / (√v/√(1 − β₂ᵗ) + ε)`. A parameter
//! without a gradient is left alone. The state is plain tensors, so it is saved and
//! restored exactly (resume after a kill).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};

use crate::{PolicyError, Result};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// The learning rate of the trainable backbone's parameters (`model.backbones.*`, a
    /// second PyTorch parameter group with the same betas, eps and decay).
    pub lr_backbone: f64,
}

impl Default for AdamWConfig {
    /// The authors': lr 1e-4, weight decay 1e-4, PyTorch's betas and eps.
    fn default() -> Self {
        AdamWConfig {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
            // ACT's ResNet-18 (DINOv2 is frozen outside the model: lr_backbone = 0 there).
            lr_backbone: 1e-5,
        }
    }
}

struct Slot {
    step: u64,
    m: Tensor,
    v: Tensor,
}

pub struct AdamW {
    pub config: AdamWConfig,
    slots: BTreeMap<String, Slot>,
}

impl AdamW {
    pub fn new(config: AdamWConfig) -> AdamW {
        AdamW {
            config,
            slots: BTreeMap::new(),
        }
    }

    /// One update of every parameter that has a gradient.
    pub fn step(&mut self, vars: &BTreeMap<String, Var>, grads: &GradStore) -> Result<()> {
        let c = self.config;
        for (name, var) in vars {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // A leaf's gradient can still record the ops that made it (a convolution's
            // kernel gradient is a convolution of the forward activations): detached, the
            // moments do not keep every step's graph alive (426 MB a step on ResNet-18).
            let g = &g.detach();
            let slot = match self.slots.get_mut(name) {
                Some(s) => s,
                None => self.slots.entry(name.clone()).or_insert(Slot {
                    step: 0,
                    m: g.zeros_like()?,
                    v: g.zeros_like()?,
                }),
            };
            slot.step += 1;
            let t = slot.step as i32;
            let lr = if name.starts_with(crate::backbone::PREFIX) {
                c.lr_backbone
            } else {
                c.lr
            };
            let theta = (var.as_tensor() * (1.0 - lr * c.weight_decay))?;
            // torch: exp_avg.lerp_(grad, 1 − β₁) = m + (1 − β₁)(g − m).
            slot.m = (&slot.m + ((g - &slot.m)? * (1.0 - c.beta1))?)?;
            slot.v = ((&slot.v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let bc1 = 1.0 - c.beta1.powi(t);
            let bc2_sqrt = (1.0 - c.beta2.powi(t)).sqrt();
            let denom = ((slot.v.sqrt()? / bc2_sqrt)? + c.eps)?;
            let update = ((&slot.m / denom)? * (lr / bc1))?;
            var.set(&(theta - update)?)?;
        }
        Ok(())
    }

    /// The moments and step counts, as tensors named `m.<param>`, `v.<param>` and
    /// `step.<param>` (a 1-element u32 pair: low, high).
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (name, s) in &self.slots {
            out.insert(format!("m.{name}"), s.m.clone());
            out.insert(format!("v.{name}"), s.v.clone());
            let step = [(s.step & 0xffff_ffff) as u32, (s.step >> 32) as u32];
            out.insert(
                format!("step.{name}"),
                Tensor::from_slice(&step, 2, s.m.device())?,
            );
        }
        Ok(out)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.state_tensors()?, path)?;
        Ok(())
    }

    pub fn load(config: AdamWConfig, path: &Path, device: &Device) -> Result<AdamW> {
        let mut map = candle_core::safetensors::load(path, device).map_err(|e| {
            PolicyError::Checkpoint(format!(
                "{}: cannot read optimizer state: {e}",
                path.display()
            ))
        })?;
        let names: Vec<String> = map
            .keys()
            .filter_map(|k| k.strip_prefix("m.").map(str::to_string))
            .collect();
        let mut slots = BTreeMap::new();
        for name in names {
            let bad = |what: &str| {
                PolicyError::Checkpoint(format!("{}: `{what}.{name}` missing", path.display()))
            };
            let m = map.remove(&format!("m.{name}")).ok_or_else(|| bad("m"))?;
            let v = map.remove(&format!("v.{name}")).ok_or_else(|| bad("v"))?;
            let st = map
                .remove(&format!("step.{name}"))
                .ok_or_else(|| bad("step"))?
                .to_vec1::<u32>()?;
            if st.len() != 2 {
                return Err(bad("step"));
            }
            let step = u64::from(st[0]) | (u64::from(st[1]) << 32);
            slots.insert(name, Slot { step, m, v });
        }
        if let Some(extra) = map.keys().min() {
            return Err(PolicyError::Checkpoint(format!(
                "{}: unexpected tensor `{extra}` in the optimizer state",
                path.display()
            )));
        }
        Ok(AdamW { config, slots })
    }
}
