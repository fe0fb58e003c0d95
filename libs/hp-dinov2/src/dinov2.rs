//! DINOv2 ViT in candle, numerically matching Hugging Face `transformers`' `Dinov2Model`.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Mutex;

use candle_core::{D, DType, Device, IndexOp, Module, Tensor};
use candle_nn::{LayerNorm, Linear};

use crate::interp;

/// The architecture (what weights alone cannot say: the head count and LayerNorm eps).
#[derive(Clone, Debug, PartialEq)]
pub struct Dinov2Config {
    pub hidden_size: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub patch_size: usize,
    pub mlp_hidden: usize,
    /// Side of the stored (square) position-embedding grid.
    pub pos_grid: usize,
    pub layer_norm_eps: f64,
}

impl Dinov2Config {
    /// `facebook/dinov2-small` (ViT-S/14).
    pub fn vit_small() -> Dinov2Config {
        Dinov2Config {
            hidden_size: 384,
            num_layers: 12,
            num_heads: 6,
            patch_size: 14,
            mlp_hidden: 1536,
            pos_grid: 37,
            layer_norm_eps: 1e-6,
        }
    }
}

/// A missing or mismatched weights file, naming the tensor.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{path}: cannot read safetensors: {msg}")]
    Unreadable { path: String, msg: String },
    #[error("{path}: tensor `{name}` is missing")]
    Missing { path: String, name: String },
    #[error("{path}: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        path: String,
        name: String,
        found: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("{path}: tensor `{name}` is {found:?}, expected F32")]
    DType {
        path: String,
        name: String,
        found: DType,
    },
    #[error("{path}: unexpected tensor `{name}` (not part of a {layers}-layer DINOv2)")]
    Unexpected {
        path: String,
        name: String,
        layers: usize,
    },
    #[error("{path}: {msg}")]
    Config { path: String, msg: String },
}

/// Bad input to the forward pass.
#[derive(Debug, thiserror::Error)]
pub enum ForwardError {
    #[error("image {h}×{w} is not a multiple of the patch size {patch}")]
    NotPatchAligned { h: usize, w: usize, patch: usize },
    #[error("expected NCHW input with 3 channels, found shape {0:?}")]
    BadShape(Vec<usize>),
    #[error("intermediate layer {layer} does not exist (the model has {layers})")]
    NoSuchLayer { layer: usize, layers: usize },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

struct Block {
    norm1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    ls1: Tensor,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Tensor,
}

/// The model.
pub struct Dinov2 {
    pub config: Dinov2Config,
    patch_w: Tensor,
    patch_b: Tensor,
    cls_token: Tensor,
    pos: Vec<f32>,
    pos_tensor: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    device: Device,
    pos_cache: Mutex<BTreeMap<(usize, usize), Tensor>>,
}

/// What a forward pass returns: final patch tokens and CLS (after the final norm), and
/// the requested intermediate layers as `get_intermediate_layers(norm=True)` gives them.
pub struct Features {
    /// (B, h·w, D)
    pub patch: Tensor,
    /// (B, D)
    pub cls: Tensor,
    /// (layer k, patch (B, h·w, D), cls (B, D)) for each requested k.
    pub intermediate: Vec<(usize, Tensor, Tensor)>,
}

/// The tensor names and shapes of a DINOv2 checkpoint in the Hugging Face layout.
pub fn expected_tensors(c: &Dinov2Config) -> Vec<(String, Vec<usize>)> {
    let d = c.hidden_size;
    let mut v = vec![
        ("embeddings.cls_token".to_string(), vec![1, 1, d]),
        ("embeddings.mask_token".to_string(), vec![1, d]),
        (
            "embeddings.position_embeddings".to_string(),
            vec![1, 1 + c.pos_grid * c.pos_grid, d],
        ),
        (
            "embeddings.patch_embeddings.projection.weight".to_string(),
            vec![d, 3, c.patch_size, c.patch_size],
        ),
        (
            "embeddings.patch_embeddings.projection.bias".to_string(),
            vec![d],
        ),
        ("layernorm.weight".to_string(), vec![d]),
        ("layernorm.bias".to_string(), vec![d]),
    ];
    for i in 0..c.num_layers {
        let p = format!("encoder.layer.{i}");
        for (n, s) in [
            ("norm1.weight", vec![d]),
            ("norm1.bias", vec![d]),
            ("attention.attention.query.weight", vec![d, d]),
            ("attention.attention.query.bias", vec![d]),
            ("attention.attention.key.weight", vec![d, d]),
            ("attention.attention.key.bias", vec![d]),
            ("attention.attention.value.weight", vec![d, d]),
            ("attention.attention.value.bias", vec![d]),
            ("attention.output.dense.weight", vec![d, d]),
            ("attention.output.dense.bias", vec![d]),
            ("layer_scale1.lambda1", vec![d]),
            ("norm2.weight", vec![d]),
            ("norm2.bias", vec![d]),
            ("mlp.fc1.weight", vec![c.mlp_hidden, d]),
            ("mlp.fc1.bias", vec![c.mlp_hidden]),
            ("mlp.fc2.weight", vec![d, c.mlp_hidden]),
            ("mlp.fc2.bias", vec![d]),
            ("layer_scale2.lambda1", vec![d]),
        ] {
            v.push((format!("{p}.{n}"), s));
        }
    }
    v
}

impl Dinov2 {
    /// Load from a local safetensors file. The configuration comes from a Hugging Face
    /// `config.json` beside the weights when there is one (head count, eps), otherwise
    /// from `fallback`; sizes are then checked tensor by tensor.
    pub fn load(
        path: &Path,
        fallback: &Dinov2Config,
        device: &Device,
    ) -> Result<Dinov2, WeightsError> {
        let ps = path.display().to_string();
        let tensors =
            candle_core::safetensors::load(path, device).map_err(|e| WeightsError::Unreadable {
                path: ps.clone(),
                msg: e.to_string(),
            })?;
        let mut config = fallback.clone();
        if let Some(cfg) = path
            .parent()
            .map(|p| p.join("config.json"))
            .filter(|p| p.is_file())
        {
            let v: serde_json::Value = std::fs::read_to_string(&cfg)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
                .ok_or_else(|| WeightsError::Config {
                    path: cfg.display().to_string(),
                    msg: "not a JSON config".into(),
                })?;
            let get = |k: &str| {
                v.get(k)
                    .and_then(serde_json::Value::as_u64)
                    .map(|x| x as usize)
            };
            if let Some(h) = get("num_attention_heads") {
                config.num_heads = h;
            }
            if let Some(eps) = v.get("layer_norm_eps").and_then(serde_json::Value::as_f64) {
                config.layer_norm_eps = eps;
            }
        }
        Dinov2::from_tensor_map(&ps, &tensors, &config, device)
    }

    /// [`Dinov2::load`] on tensors already in memory, with the same checks; `origin` names
    /// them in errors, and `fallback` gives what the weights cannot (head count, eps).
    pub(crate) fn from_tensor_map(
        origin: &str,
        tensors: &HashMap<String, Tensor>,
        fallback: &Dinov2Config,
        device: &Device,
    ) -> Result<Dinov2, WeightsError> {
        let ps = origin.to_string();
        let mut config = fallback.clone();
        // Sizes the weights themselves state.
        let shape = |n: &str| tensors.get(n).map(|t| t.dims().to_vec());
        let missing = |n: &str| WeightsError::Missing {
            path: ps.clone(),
            name: n.to_string(),
        };
        let cls = shape("embeddings.cls_token").ok_or_else(|| missing("embeddings.cls_token"))?;
        config.hidden_size = *cls.last().unwrap_or(&0);
        let proj = shape("embeddings.patch_embeddings.projection.weight")
            .ok_or_else(|| missing("embeddings.patch_embeddings.projection.weight"))?;
        config.patch_size = *proj.last().unwrap_or(&0);
        let pos = shape("embeddings.position_embeddings")
            .ok_or_else(|| missing("embeddings.position_embeddings"))?;
        let n_pos = pos.get(1).copied().unwrap_or(1).saturating_sub(1);
        config.pos_grid = (n_pos as f64).sqrt().round() as usize;
        if config.pos_grid * config.pos_grid != n_pos {
            return Err(WeightsError::Config {
                path: ps,
                msg: format!("{n_pos} position embeddings do not form a square grid"),
            });
        }
        config.num_layers = (0..)
            .take_while(|i| tensors.contains_key(&format!("encoder.layer.{i}.norm1.weight")))
            .count();
        if let Some(fc1) = shape("encoder.layer.0.mlp.fc1.weight") {
            config.mlp_hidden = fc1[0];
        }
        if config.num_heads == 0 || !config.hidden_size.is_multiple_of(config.num_heads) {
            return Err(WeightsError::Config {
                path: ps,
                msg: format!(
                    "hidden size {} is not divisible by {} heads",
                    config.hidden_size, config.num_heads
                ),
            });
        }
        let expected = expected_tensors(&config);
        for (name, want) in &expected {
            let t = tensors.get(name).ok_or_else(|| missing(name))?;
            if t.dims() != want.as_slice() {
                return Err(WeightsError::Shape {
                    path: ps,
                    name: name.clone(),
                    found: t.dims().to_vec(),
                    expected: want.clone(),
                });
            }
            if t.dtype() != DType::F32 {
                return Err(WeightsError::DType {
                    path: ps,
                    name: name.clone(),
                    found: t.dtype(),
                });
            }
        }
        let mut names: Vec<&String> = tensors.keys().collect();
        names.sort();
        if let Some(extra) = names
            .into_iter()
            .find(|n| !expected.iter().any(|(e, _)| e == *n))
        {
            return Err(WeightsError::Unexpected {
                path: ps,
                name: extra.clone(),
                layers: config.num_layers,
            });
        }
        Ok(Dinov2::from_tensors(config, tensors, device))
    }

    fn from_tensors(config: Dinov2Config, t: &HashMap<String, Tensor>, device: &Device) -> Dinov2 {
        let g = |n: &str| t[n].clone();
        let eps = config.layer_norm_eps;
        let ln = |p: &str| LayerNorm::new(g(&format!("{p}.weight")), g(&format!("{p}.bias")), eps);
        let lin = |p: &str| Linear::new(g(&format!("{p}.weight")), Some(g(&format!("{p}.bias"))));
        let blocks = (0..config.num_layers)
            .map(|i| {
                let p = format!("encoder.layer.{i}");
                Block {
                    norm1: ln(&format!("{p}.norm1")),
                    q: lin(&format!("{p}.attention.attention.query")),
                    k: lin(&format!("{p}.attention.attention.key")),
                    v: lin(&format!("{p}.attention.attention.value")),
                    o: lin(&format!("{p}.attention.output.dense")),
                    ls1: g(&format!("{p}.layer_scale1.lambda1")),
                    norm2: ln(&format!("{p}.norm2")),
                    fc1: lin(&format!("{p}.mlp.fc1")),
                    fc2: lin(&format!("{p}.mlp.fc2")),
                    ls2: g(&format!("{p}.layer_scale2.lambda1")),
                }
            })
            .collect();
        let pos_tensor = g("embeddings.position_embeddings");
        let pos = pos_tensor
            .flatten_all()
            .and_then(|x| x.to_vec1::<f32>())
            .unwrap_or_default();
        Dinov2 {
            patch_w: g("embeddings.patch_embeddings.projection.weight"),
            patch_b: g("embeddings.patch_embeddings.projection.bias"),
            cls_token: g("embeddings.cls_token"),
            pos,
            pos_tensor,
            blocks,
            norm: ln("layernorm"),
            device: device.clone(),
            pos_cache: Mutex::new(BTreeMap::new()),
            config,
        }
    }

    /// The position embedding for an `h × w` patch grid: (1, 1 + h·w, D). The CLS row is
    /// unchanged; the patch rows are resampled bicubically unless the grid is the stored one
    /// and square (as `transformers` does).
    pub fn position_embedding(&self, h: usize, w: usize) -> Result<Tensor, candle_core::Error> {
        let g = self.config.pos_grid;
        if h * w == g * g && h == w {
            return Ok(self.pos_tensor.clone());
        }
        if let Ok(cache) = self.pos_cache.lock()
            && let Some(t) = cache.get(&(h, w))
        {
            return Ok(t.clone());
        }
        let d = self.config.hidden_size;
        // (g·g, D) row-major -> (D, g, g)
        let mut chw = vec![0.0f32; d * g * g];
        for p in 0..g * g {
            for c in 0..d {
                chw[c * g * g + p] = self.pos[(1 + p) * d + c];
            }
        }
        let resized = interp::bicubic(&chw, d, g, g, h, w);
        let mut out = Vec::with_capacity((1 + h * w) * d);
        out.extend_from_slice(&self.pos[0..d]);
        for p in 0..h * w {
            for c in 0..d {
                out.push(resized[c * h * w + p]);
            }
        }
        let t = Tensor::from_vec(out, (1, 1 + h * w, d), &self.device)?;
        if let Ok(mut cache) = self.pos_cache.lock() {
            cache.insert((h, w), t.clone());
        }
        Ok(t)
    }

    /// Forward pass on normalised pixels (B, 3, H, W), returning the requested
    /// intermediate layers (0-based block indices) besides the final tokens.
    pub fn forward(
        &self,
        pixels: &Tensor,
        intermediate: &[usize],
    ) -> Result<Features, ForwardError> {
        let dims = pixels.dims().to_vec();
        if dims.len() != 4 || dims[1] != 3 {
            return Err(ForwardError::BadShape(dims));
        }
        let (b, hh, ww) = (dims[0], dims[2], dims[3]);
        let p = self.config.patch_size;
        if !hh.is_multiple_of(p) || !ww.is_multiple_of(p) {
            return Err(ForwardError::NotPatchAligned {
                h: hh,
                w: ww,
                patch: p,
            });
        }
        if let Some(&layer) = intermediate.iter().find(|&&k| k >= self.blocks.len()) {
            return Err(ForwardError::NoSuchLayer {
                layer,
                layers: self.blocks.len(),
            });
        }
        let (gh, gw) = (hh / p, ww / p);
        let d = self.config.hidden_size;
        let x = pixels.conv2d(&self.patch_w, 0, p, 1, 1)?;
        let x = x.broadcast_add(&self.patch_b.reshape((1, d, 1, 1))?)?;
        let x = x.flatten_from(2)?.transpose(1, 2)?; // (B, N, D)
        let cls = self.cls_token.expand((b, 1, d))?;
        let x = Tensor::cat(&[&cls, &x], 1)?;
        let mut x = x.broadcast_add(&self.position_embedding(gh, gw)?)?;
        let mut inter = Vec::new();
        for (k, blk) in self.blocks.iter().enumerate() {
            x = self.block(blk, &x)?;
            if intermediate.contains(&k) {
                let n = self.norm.forward(&x)?;
                inter.push((
                    k,
                    n.i((.., 1.., ..))?.contiguous()?,
                    n.i((.., 0, ..))?.contiguous()?,
                ));
            }
        }
        let last = self.norm.forward(&x)?;
        Ok(Features {
            patch: last.i((.., 1.., ..))?.contiguous()?,
            cls: last.i((.., 0, ..))?.contiguous()?,
            intermediate: inter,
        })
    }

    fn block(&self, blk: &Block, x: &Tensor) -> Result<Tensor, candle_core::Error> {
        let (b, n, d) = x.dims3()?;
        let heads = self.config.num_heads;
        let dh = d / heads;
        let h = blk.norm1.forward(x)?;
        let split = |t: Tensor| -> Result<Tensor, candle_core::Error> {
            t.reshape((b, n, heads, dh))?.transpose(1, 2)?.contiguous()
        };
        let q = split(blk.q.forward(&h)?)?;
        let k = split(blk.k.forward(&h)?)?;
        let v = split(blk.v.forward(&h)?)?;
        let scores = (q.matmul(&k.t()?.contiguous()?)? / (dh as f64).sqrt())?;
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let ctx = probs
            .matmul(&v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, n, d))?;
        let attn = blk.o.forward(&ctx)?.broadcast_mul(&blk.ls1)?;
        let x = (x + attn)?;
        let h = blk.norm2.forward(&x)?;
        let mlp = blk
            .fc2
            .forward(&blk.fc1.forward(&h)?.gelu_erf()?)?
            .broadcast_mul(&blk.ls2)?;
        x + mlp
    }
}

/// ImageNet normalisation of uint8 HWC images to (B, 3, H, W) f32, computed as PyTorch
/// does it: `(x / 255 − mean) / std` in f32.
pub fn normalize_u8_hwc(
    images: &[u8],
    b: usize,
    h: usize,
    w: usize,
    device: &Device,
) -> Result<Tensor, candle_core::Error> {
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];
    let mut out = vec![0.0f32; b * 3 * h * w];
    for i in 0..b {
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let v = f32::from(images[((i * h + y) * w + x) * 3 + c]) / 255.0;
                    out[((i * 3 + c) * h + y) * w + x] = (v - MEAN[c]) / STD[c];
                }
            }
        }
    }
    Tensor::from_vec(out, (b, 3, h, w), device)
}

/// The last dimension's max absolute difference between two tensors (tests, checks).
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32, candle_core::Error> {
    (a - b)?
        .abs()?
        .flatten_all()?
        .max(D::Minus1)?
        .to_scalar::<f32>()
}
