//! The policy's configuration (`config.json` of a checkpoint) and its presets
//! (`schemas/hp.policy.v1.md`).

use serde::{Deserialize, Serialize};

/// How the camera features enter the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum FeatureStrategy {
    /// The last layer's patch tokens (C channels).
    #[serde(rename = "ACT_linear")]
    ActLinear,
    /// Patch tokens and the CLS token broadcast to every patch (2C).
    #[serde(rename = "linear")]
    Linear,
    /// Blocks 2, 5, 8, 11, each `[patch, cls]` (8C).
    #[serde(rename = "linear4")]
    Linear4,
}

impl FeatureStrategy {
    /// Channels of the assembled map for a backbone of width `c`.
    pub fn channels(self, c: usize) -> usize {
        match self {
            FeatureStrategy::ActLinear => c,
            FeatureStrategy::Linear => 2 * c,
            FeatureStrategy::Linear4 => 8 * c,
        }
    }
}

/// Which decoder layer's output the action head reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecoderOutput {
    /// The inherited ACT quirk: layer 1 only (layers 2… are computed, with zero gradients).
    First,
    /// The last layer's.
    Last,
}

/// The per-camera position embedding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraPos {
    /// HAT: `pos/2 + k − 0.5` for camera k.
    Hat,
    /// ACT: the same sine embedding for every camera.
    Act,
}

/// Where the image features come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backbone {
    /// Frozen DINOv2 ViT-S/14 outside the model (HAT): the model takes its feature maps.
    #[default]
    Dinov2,
    /// ResNet-18 inside the model (the original ACT), `layer2`–`layer4` trained at
    /// `lr_backbone`: the model takes ImageNet-normalised pixels of `image_size`.
    Resnet18,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub preset: String,
    pub hidden_dim: usize,
    pub nheads: usize,
    pub enc_layers: usize,
    pub cvae_enc_layers: usize,
    pub dec_layers: usize,
    pub dim_feedforward: usize,
    pub dropout: f64,
    pub latent_dim: usize,
    pub chunk: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    pub decoder_output: DecoderOutput,
    pub feature_strategy: FeatureStrategy,
    pub feature_dim: usize,
    pub grid: [usize; 2],
    pub cameras: usize,
    pub camera_pos: CameraPos,
    pub kl_weight: f64,
    pub eef_weight: f64,
    #[serde(default)]
    pub backbone: Backbone,
    /// The pixel input (H, W) of a trainable backbone; `[0, 0]` for DINOv2 features.
    #[serde(default)]
    pub image_size: [usize; 2],
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown preset `{0}` (hat, act, small)")]
    UnknownPreset(String),
    #[error("invalid configuration: {0}")]
    Invalid(String),
}

impl PolicyConfig {
    /// The paper's HAT: the ACT trunk at full size, DINOv2 `linear` features.
    pub fn hat() -> PolicyConfig {
        PolicyConfig {
            preset: "hat".into(),
            hidden_dim: 512,
            nheads: 8,
            enc_layers: 4,
            cvae_enc_layers: 4,
            dec_layers: 7,
            dim_feedforward: 3200,
            dropout: 0.1,
            latent_dim: 32,
            chunk: 100,
            state_dim: 128,
            action_dim: 128,
            decoder_output: DecoderOutput::First,
            feature_strategy: FeatureStrategy::Linear,
            feature_dim: 384,
            grid: [16, 22],
            cameras: 2,
            camera_pos: CameraPos::Hat,
            kl_weight: 10.0,
            eef_weight: 2.0,
            backbone: Backbone::Dinov2,
            image_size: [0, 0],
        }
    }

    /// The ACT baseline: the same trunk (trained on robot data only), patch tokens only.
    pub fn act() -> PolicyConfig {
        PolicyConfig {
            preset: "act".into(),
            feature_strategy: FeatureStrategy::ActLinear,
            ..PolicyConfig::hat()
        }
    }

    /// Sized for a 2-core CPU: the same structure, narrow and shallow.
    pub fn small() -> PolicyConfig {
        PolicyConfig {
            preset: "small".into(),
            hidden_dim: 64,
            nheads: 4,
            enc_layers: 2,
            cvae_enc_layers: 2,
            dec_layers: 2,
            dim_feedforward: 256,
            chunk: 20,
            feature_strategy: FeatureStrategy::ActLinear,
            // A 112×154 input (half the authors' 224×308): 176 image tokens, not 704.
            grid: [8, 11],
            ..PolicyConfig::hat()
        }
    }

    pub fn preset(name: &str) -> Result<PolicyConfig, ConfigError> {
        match name {
            "hat" => Ok(PolicyConfig::hat()),
            "act" => Ok(PolicyConfig::act()),
            "small" => Ok(PolicyConfig::small()),
            other => Err(ConfigError::UnknownPreset(other.into())),
        }
    }

    /// The original ACT's backbone on `h × w` pixels: ResNet-18, its 512-channel
    /// `layer4` map (patch tokens only, as `ACT_linear`) on a `⌈h/32⌉ × ⌈w/32⌉` grid.
    pub fn with_resnet18(mut self, h: usize, w: usize) -> PolicyConfig {
        self.backbone = Backbone::Resnet18;
        self.image_size = [h, w];
        self.grid = crate::backbone::grid(h, w);
        self.feature_dim = crate::backbone::CHANNELS;
        self.feature_strategy = FeatureStrategy::ActLinear;
        self
    }

    /// Channels of one camera's feature map.
    pub fn feature_channels(&self) -> usize {
        self.feature_strategy.channels(self.feature_dim)
    }

    /// Image tokens of all cameras.
    pub fn image_tokens(&self) -> usize {
        self.grid[0] * self.grid[1] * self.cameras
    }

    /// The two wrists' (position + rot6d) slots of the action vector, for the EEF loss.
    pub fn eef_ranges(&self) -> Result<[(usize, usize); 2], ConfigError> {
        match self.action_dim {
            // hdt/constants.py: OUTPUT_LEFT_EEF = 80:89, OUTPUT_RIGHT_EEF = 30:39.
            128 => Ok([(80, 9), (30, 9)]),
            // The unified space: left rot6d + pos at 6..15, right at 15..24.
            54 => Ok([(6, 9), (15, 9)]),
            n => Err(ConfigError::Invalid(format!(
                "action_dim {n}: the EEF loss needs the 128-D or the 54-D layout"
            ))),
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if self.nheads == 0 || !self.hidden_dim.is_multiple_of(self.nheads) {
            return bad(format!(
                "hidden_dim {} is not a multiple of nheads {}",
                self.hidden_dim, self.nheads
            ));
        }
        if !self.hidden_dim.is_multiple_of(4) {
            return bad(format!(
                "hidden_dim {} must be a multiple of 4 (sine embedding)",
                self.hidden_dim
            ));
        }
        if self.dec_layers == 0 || self.chunk == 0 || self.latent_dim == 0 {
            return bad("dec_layers, chunk and latent_dim must be positive".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout {} is not in [0, 1)", self.dropout));
        }
        if self.cameras == 0 || self.grid[0] == 0 || self.grid[1] == 0 {
            return bad("cameras and grid must be positive".into());
        }
        if self.backbone == Backbone::Resnet18 {
            let [h, w] = self.image_size;
            if h == 0 || w == 0 {
                return bad("the resnet18 backbone needs a positive image_size".into());
            }
            if self.grid != crate::backbone::grid(h, w)
                || self.feature_dim != crate::backbone::CHANNELS
                || self.feature_strategy != FeatureStrategy::ActLinear
            {
                return bad(format!(
                    "the resnet18 backbone on {h}×{w} pixels gives a {:?} grid of {} channels \
                     (ACT_linear); the configuration says {:?}, {}, {:?}",
                    crate::backbone::grid(h, w),
                    crate::backbone::CHANNELS,
                    self.grid,
                    self.feature_dim,
                    self.feature_strategy
                ));
            }
        }
        self.eef_ranges()?;
        Ok(())
    }
}
