//! A checkpoint folder (`schemas/hp.policy.v1.md` § Checkpoint): `model.safetensors`
//! (PyTorch names), `config.json` (the model configuration plus the training record), and
//! `normalization.json` (`hp.normalization/1`, from the shards) to map predictions back.
//! [`Loaded::predict`] is the inference every later stage uses.

use std::path::Path;

use candle_core::{Device, Tensor};
use hp_core::layout::{self, DIM, HAT_DIM};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::nn::Dropout;
use crate::{Inputs, Params, Policy, PolicyConfig, PolicyError, Result};

pub const SCHEMA: &str = "hp.policy/1";
/// `normalization.json` is the shards' (`hp_stats::normalization`), copied as it is.
pub use hp_stats::normalization::{
    GroupTables, Mode as NormMode, Normalization, SCHEMA as NORMALIZATION_SCHEMA, Table,
};

/// Which vector the model reads and predicts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Space {
    /// The authors' zero-padded 128-D vector (the padding counts in the L1 denominator).
    Hat128,
    /// Our 54-D unified space.
    Unified54,
}

impl Space {
    pub fn from_name(s: &str) -> Option<Space> {
        match s {
            "hat128" => Some(Space::Hat128),
            "unified54" => Some(Space::Unified54),
            _ => None,
        }
    }

    pub fn dim(self) -> usize {
        match self {
            Space::Hat128 => HAT_DIM,
            Space::Unified54 => DIM,
        }
    }

    /// A normalized 54-D vector in this space (128-D: the 54 slots, zeros elsewhere).
    pub fn embed(self, u: &[f32]) -> Result<Vec<f32>> {
        match self {
            Space::Unified54 => Ok(u.to_vec()),
            Space::Hat128 => Ok(layout::to_hat128(u, &layout::HatExtras::default())
                .map_err(|e| PolicyError::Input(e.to_string()))?
                .to_vec()),
        }
    }

    /// Back to the 54 unified dimensions.
    pub fn unified(self, v: &[f32]) -> Result<Vec<f32>> {
        match self {
            Space::Unified54 => Ok(v.to_vec()),
            Space::Hat128 => {
                if v.len() != HAT_DIM {
                    return Err(PolicyError::Input(format!(
                        "a {}-D vector is not the 128-D one",
                        v.len()
                    )));
                }
                let mut u = vec![0.0; DIM];
                for f in layout::FIELDS.iter() {
                    u[f.offset..f.offset + f.len]
                        .copy_from_slice(&v[f.hat128_offset..f.hat128_offset + f.len]);
                }
                Ok(u)
            }
        }
    }
}

/// A checkpoint's `config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointConfig {
    pub schema: String,
    pub model: PolicyConfig,
    pub space: Space,
    pub step: u64,
    /// What it was trained on and with (shards and stats digests, the encoder's digest,
    /// the training parameters).
    pub provenance: Value,
}

/// A loaded checkpoint: the model, its space and normalization.
pub struct Loaded {
    pub policy: Policy,
    pub config: CheckpointConfig,
    pub norm: Normalization,
}

/// A predicted action chunk in both layouts.
pub struct Prediction {
    /// (Q, 54), denormalized.
    pub unified: Vec<Vec<f32>>,
    /// (Q, 128): the 54 slots placed in the authors' vector, zeros elsewhere.
    pub hat128: Vec<[f32; HAT_DIM]>,
}

pub fn save(
    dir: &Path,
    params: &Params,
    config: &CheckpointConfig,
    norm: &Normalization,
) -> Result<()> {
    std::fs::create_dir_all(dir)
        .map_err(|e| PolicyError::Checkpoint(format!("{}: {e}", dir.display())))?;
    params.save(&dir.join("model.safetensors"))?;
    write_json(&dir.join("config.json"), config)?;
    write_json(&dir.join("normalization.json"), norm)
}

fn write_json<T: Serialize>(p: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v)
        .map_err(|e| PolicyError::Checkpoint(format!("{}: {e}", p.display())))?;
    std::fs::write(p, text + "\n")
        .map_err(|e| PolicyError::Checkpoint(format!("{}: {e}", p.display())))
}

impl Loaded {
    pub fn load(dir: &Path, device: &Device) -> Result<Loaded> {
        let p = dir.join("config.json");
        let text = std::fs::read_to_string(&p)
            .map_err(|e| PolicyError::Checkpoint(format!("{}: {e}", p.display())))?;
        let config: CheckpointConfig = serde_json::from_str(&text)
            .map_err(|e| PolicyError::Checkpoint(format!("{}: {e}", p.display())))?;
        hp_core::schema::check_compatible(SCHEMA, &config.schema)
            .map_err(|e| PolicyError::Checkpoint(format!("{}: {e}", p.display())))?;
        let params = Params::load(&config.model, &dir.join("model.safetensors"), device)?;
        let norm = Normalization::read(&dir.join("normalization.json"))
            .map_err(|e| PolicyError::Checkpoint(e.to_string()))?;
        Ok(Loaded {
            policy: Policy::new(config.model.clone(), params)?,
            config,
            norm,
        })
    }

    /// The action chunk for one frame: `features` (K, C_in, h, w) and the raw 54-D state
    /// of an `embodiment` (normalized here, as in training), z = 0.
    pub fn predict(
        &self,
        features: &Tensor,
        state: &[f64],
        embodiment: &str,
    ) -> Result<Prediction> {
        let g = self.norm.group(embodiment).map_err(PolicyError::Input)?;
        self.predict_normalized(features, &self.norm.normalize(&g.state, state), embodiment)
    }

    /// [`Loaded::predict`] from a state already normalized as the shards store it
    /// (`state_norm`), so it is not mapped back and forth.
    pub fn predict_normalized(
        &self,
        features: &Tensor,
        state_norm: &[f32],
        embodiment: &str,
    ) -> Result<Prediction> {
        let g = self.norm.group(embodiment).map_err(PolicyError::Input)?;
        let s = self.config.space.embed(state_norm)?;
        let dev = features.device();
        let qpos = Tensor::from_vec(s, (1, self.config.model.state_dim), dev)?;
        let out = self.policy.forward(
            &Inputs {
                features: &features.unsqueeze(0)?,
                qpos: &qpos,
                target: None,
            },
            &mut Dropout::off(),
        )?;
        let rows: Vec<Vec<f32>> = out.a_hat.squeeze(0)?.to_vec2()?;
        let mut unified = Vec::with_capacity(rows.len());
        let mut hat128 = Vec::with_capacity(rows.len());
        for r in rows {
            let u = self
                .norm
                .denormalize(&g.action, &self.config.space.unified(&r)?);
            let h = layout::to_hat128(&u, &layout::HatExtras::default())
                .map_err(|e| PolicyError::Input(e.to_string()))?;
            unified.push(u);
            hat128.push(h);
        }
        Ok(Prediction { unified, hat128 })
    }
}
