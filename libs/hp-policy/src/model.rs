//! The DETR-VAE forward pass (`schemas/hp.policy.v1.md` § Forward), batch first.

use candle_core::{DType, Device, Tensor};

use crate::config::{Backbone, CameraPos, DecoderOutput, PolicyConfig};
use crate::nn::{AttentionWeights, Dropout, attention, layer_norm, linear, padding_mask};
use crate::params::{POS_TABLE, Params};
use crate::{PolicyError, Result};

const LN_EPS: f64 = 1e-5;

/// One batch of model inputs.
pub struct Inputs<'a> {
    /// (B, K, C_in, h, w) feature maps; for a trainable backbone (`resnet18`) the
    /// (B, K, 3, H, W) ImageNet-normalised pixels instead.
    pub features: &'a Tensor,
    /// (B, S).
    pub qpos: &'a Tensor,
    /// Training: (B, Q, A) normalized actions, (B, Q) padding flags (1 = pad) and (B, L)
    /// standard normal noise. `None`: inference (z = 0).
    pub target: Option<Target<'a>>,
}

pub struct Target<'a> {
    pub actions: &'a Tensor,
    pub is_pad: &'a Tensor,
    pub eps: &'a Tensor,
}

pub struct Outputs {
    /// (B, Q, A).
    pub a_hat: Tensor,
    /// (B, Q, 1).
    pub is_pad_hat: Tensor,
    /// (B, L) each, training only.
    pub mu: Option<Tensor>,
    pub logvar: Option<Tensor>,
}

/// DETR's normalized sine embedding of an (h, w) grid: (h, w, D) with D/2 y channels then
/// D/2 x channels, computed in f32 as PyTorch does.
pub fn sine_position(h: usize, w: usize, d: usize) -> Vec<f32> {
    let npf = d / 2;
    let scale = 2.0 * std::f32::consts::PI;
    let eps = 1e-6f32;
    let dim_t: Vec<f32> = (0..npf)
        .map(|j| 10000f32.powf((2 * (j / 2)) as f32 / npf as f32))
        .collect();
    let mut out = Vec::with_capacity(h * w * d);
    for i in 0..h {
        let y = (i + 1) as f32 / (h as f32 + eps) * scale;
        for j in 0..w {
            let x = (j + 1) as f32 / (w as f32 + eps) * scale;
            for coord in [y, x] {
                for (c, t) in dim_t.iter().enumerate() {
                    let a = coord / t;
                    out.push(if c % 2 == 0 { a.sin() } else { a.cos() });
                }
            }
        }
    }
    out
}

/// The image tokens' positions, (h·K·w, D): per camera the sine embedding (modified per
/// camera for HAT), concatenated along the width, row-major.
pub fn image_positions(c: &PolicyConfig, device: &Device) -> Result<Tensor> {
    let [h, w] = c.grid;
    let d = c.hidden_dim;
    let base = sine_position(h, w, d);
    let mut out = Vec::with_capacity(h * c.cameras * w * d);
    for i in 0..h {
        for k in 0..c.cameras {
            for j in 0..w {
                let p = &base[(i * w + j) * d..(i * w + j + 1) * d];
                match c.camera_pos {
                    CameraPos::Act => out.extend_from_slice(p),
                    CameraPos::Hat => out.extend(p.iter().map(|v| v / 2.0 + k as f32 - 0.5)),
                }
            }
        }
    }
    Ok(Tensor::from_vec(out, (h * c.cameras * w, d), device)?)
}

/// The model: a configuration and its parameters.
pub struct Policy {
    pub config: PolicyConfig,
    pub params: Params,
    image_pos: Tensor,
}

impl Policy {
    pub fn new(config: PolicyConfig, params: Params) -> Result<Policy> {
        config.validate()?;
        let device = params.get(POS_TABLE)?.device().clone();
        let image_pos = image_positions(&config, &device)?;
        Ok(Policy {
            config,
            params,
            image_pos,
        })
    }

    fn p(&self, name: &str) -> Result<&Tensor> {
        self.params.get(name)
    }

    fn lin(&self, x: &Tensor, prefix: &str) -> Result<Tensor> {
        linear(
            x,
            self.p(&format!("{prefix}.weight"))?,
            Some(self.p(&format!("{prefix}.bias"))?),
        )
    }

    fn norm(&self, x: &Tensor, prefix: &str) -> Result<Tensor> {
        layer_norm(
            x,
            self.p(&format!("{prefix}.weight"))?,
            self.p(&format!("{prefix}.bias"))?,
            LN_EPS,
        )
    }

    fn attn(
        &self,
        prefix: &str,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<&Tensor>,
        drop: &mut Dropout,
    ) -> Result<Tensor> {
        let w = AttentionWeights {
            in_proj_weight: self.p(&format!("{prefix}.in_proj_weight"))?,
            in_proj_bias: self.p(&format!("{prefix}.in_proj_bias"))?,
            out_proj_weight: self.p(&format!("{prefix}.out_proj.weight"))?,
            out_proj_bias: self.p(&format!("{prefix}.out_proj.bias"))?,
        };
        attention(q, k, v, &w, self.config.nheads, mask, drop)
    }

    fn ffn(&self, prefix: &str, x: &Tensor, drop: &mut Dropout) -> Result<Tensor> {
        let h = self.lin(x, &format!("{prefix}.linear1"))?.relu()?;
        let h = drop.apply(&h)?;
        self.lin(&h, &format!("{prefix}.linear2"))
    }

    /// A post-norm encoder layer; `pos` (T, D) or (B, T, D) broadcast over the batch.
    fn encoder_layer(
        &self,
        prefix: &str,
        x: &Tensor,
        pos: &Tensor,
        mask: Option<&Tensor>,
        drop: &mut Dropout,
    ) -> Result<Tensor> {
        let qk = x.broadcast_add(pos)?;
        let a = self.attn(&format!("{prefix}.self_attn"), &qk, &qk, x, mask, drop)?;
        let x = self.norm(&(x + drop.apply(&a)?)?, &format!("{prefix}.norm1"))?;
        let f = self.ffn(prefix, &x, drop)?;
        self.norm(&(&x + drop.apply(&f)?)?, &format!("{prefix}.norm2"))
    }

    fn decoder_layer(
        &self,
        prefix: &str,
        t: &Tensor,
        memory: &Tensor,
        pos: &Tensor,
        query_pos: &Tensor,
        drop: &mut Dropout,
    ) -> Result<Tensor> {
        let qk = t.broadcast_add(query_pos)?;
        let a = self.attn(&format!("{prefix}.self_attn"), &qk, &qk, t, None, drop)?;
        let t = self.norm(&(t + drop.apply(&a)?)?, &format!("{prefix}.norm1"))?;
        let q = t.broadcast_add(query_pos)?;
        let k = memory.broadcast_add(pos)?;
        let a = self.attn(
            &format!("{prefix}.multihead_attn"),
            &q,
            &k,
            memory,
            None,
            drop,
        )?;
        let t = self.norm(&(&t + drop.apply(&a)?)?, &format!("{prefix}.norm2"))?;
        let f = self.ffn(prefix, &t, drop)?;
        self.norm(&(&t + drop.apply(&f)?)?, &format!("{prefix}.norm3"))
    }

    /// The CVAE encoder: (mu, logvar) of the action chunk.
    fn cvae(&self, qpos: &Tensor, t: &Target<'_>, drop: &mut Dropout) -> Result<(Tensor, Tensor)> {
        let c = &self.config;
        let b = qpos.dim(0)?;
        let actions = self.lin(t.actions, "model.encoder_action_proj")?;
        let joint = self.lin(qpos, "model.encoder_joint_proj")?.unsqueeze(1)?;
        let cls = self
            .p("model.cls_embed.weight")?
            .unsqueeze(0)?
            .broadcast_as((b, 1, c.hidden_dim))?;
        let mut x = Tensor::cat(&[&cls, &joint, &actions], 1)?;
        let pos = self.p(POS_TABLE)?.squeeze(0)?;
        let keep = Tensor::zeros((b, 2), DType::F32, qpos.device())?;
        let pad = Tensor::cat(&[&keep, &t.is_pad.to_dtype(DType::F32)?], 1)?;
        let mask = padding_mask(&pad)?;
        for i in 0..c.cvae_enc_layers {
            x = self.encoder_layer(
                &format!("model.encoder.layers.{i}"),
                &x,
                &pos,
                Some(&mask),
                drop,
            )?;
        }
        let info = self.lin(&x.narrow(1, 0, 1)?.squeeze(1)?, "model.latent_proj")?;
        let l = c.latent_dim;
        Ok((info.narrow(1, 0, l)?, info.narrow(1, l, l)?))
    }

    /// A trainable backbone's maps (B, K, 512, h, w) of (B, K, 3, H, W) pixels.
    fn backbone_maps(&self, pixels: &Tensor) -> Result<Tensor> {
        let c = &self.config;
        let (b, k, ch, h, w) = pixels.dims5()?;
        if ch != 3 || [h, w] != c.image_size {
            return Err(PolicyError::Input(format!(
                "pixels are {:?}, the resnet18 backbone takes (B, {}, 3, {}, {})",
                pixels.dims(),
                c.cameras,
                c.image_size[0],
                c.image_size[1]
            )));
        }
        let get = |name: &str| self.params.get(name);
        let y = crate::backbone::forward(&pixels.reshape((b * k, ch, h, w))?, &get)?;
        let (_, cout, gh, gw) = y.dims4()?;
        Ok(y.reshape((b, k, cout, gh, gw))?)
    }

    /// The image tokens (B, h·K·w, D).
    fn image_tokens(&self, features: &Tensor) -> Result<Tensor> {
        let c = &self.config;
        let maps;
        let features = match c.backbone {
            Backbone::Dinov2 => features,
            Backbone::Resnet18 => {
                maps = self.backbone_maps(features)?;
                &maps
            }
        };
        let (b, k, cin, h, w) = features.dims5()?;
        let [gh, gw] = c.grid;
        if k != c.cameras || cin != c.feature_channels() || h != gh || w != gw {
            return Err(PolicyError::Input(format!(
                "features are {:?}, the model takes (B, {}, {}, {gh}, {gw})",
                features.dims(),
                c.cameras,
                c.feature_channels()
            )));
        }
        let proj = self
            .p("model.input_proj.weight")?
            .reshape((c.hidden_dim, cin))?;
        let bias = self.p("model.input_proj.bias")?;
        // (B, K, C, h, w) -> (B, h, K, w, C): the cameras side by side along the width.
        let x = features.permute((0, 3, 1, 4, 2))?.contiguous()?;
        let y = linear(&x, &proj, Some(bias))?;
        Ok(y.reshape((b, h * k * w, c.hidden_dim))?)
    }

    /// The forward pass; `drop` decides dropout (off for evaluation).
    pub fn forward(&self, inp: &Inputs<'_>, drop: &mut Dropout) -> Result<Outputs> {
        let c = &self.config;
        let (b, s) = inp.qpos.dims2()?;
        if s != c.state_dim {
            return Err(PolicyError::Input(format!(
                "state has {s} dims, the model takes {}",
                c.state_dim
            )));
        }
        let device = inp.qpos.device();
        let (mu, logvar, z) = match &inp.target {
            Some(t) => {
                let (mu, logvar) = self.cvae(inp.qpos, t, drop)?;
                let z = (&mu + ((&logvar / 2.0)?.exp()? * t.eps)?)?;
                (Some(mu), Some(logvar), z)
            }
            None => (
                None,
                None,
                Tensor::zeros((b, c.latent_dim), DType::F32, device)?,
            ),
        };
        let latent = self.lin(&z, "model.latent_out_proj")?.unsqueeze(1)?;
        let proprio = self
            .lin(inp.qpos, "model.input_proj_robot_state")?
            .unsqueeze(1)?;
        let image = self.image_tokens(inp.features)?;
        let mut memory = Tensor::cat(&[&latent, &proprio, &image], 1)?;
        let pos = Tensor::cat(
            &[
                self.p("model.additional_pos_embed.weight")?,
                &self.image_pos,
            ],
            0,
        )?;
        for i in 0..c.enc_layers {
            memory = self.encoder_layer(
                &format!("model.transformer.encoder.layers.{i}"),
                &memory,
                &pos,
                None,
                drop,
            )?;
        }
        let query_pos = self.p("model.query_embed.weight")?;
        let mut t = Tensor::zeros((b, c.chunk, c.hidden_dim), DType::F32, device)?;
        let mut normed = Vec::with_capacity(c.dec_layers);
        for i in 0..c.dec_layers {
            t = self.decoder_layer(
                &format!("model.transformer.decoder.layers.{i}"),
                &t,
                &memory,
                &pos,
                query_pos,
                drop,
            )?;
            normed.push(self.norm(&t, "model.transformer.decoder.norm")?);
        }
        // All layers stay in the graph (as ACT's stack-then-index): under `first`, layers
        // 2… receive zero gradients rather than none.
        let stacked = Tensor::stack(&normed, 0)?;
        let pick = match c.decoder_output {
            DecoderOutput::First => 0,
            DecoderOutput::Last => c.dec_layers - 1,
        };
        let hs = stacked.get(pick)?;
        Ok(Outputs {
            a_hat: self.lin(&hs, "model.action_head")?,
            is_pad_hat: self.lin(&hs, "model.is_pad_head")?,
            mu,
            logvar,
        })
    }
}
