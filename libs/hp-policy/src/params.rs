//! The parameters by their PyTorch `state_dict` names: the list the configuration
//! implies, initialisation (PyTorch's defaults with our seeded RNG, or the exact integer
//! `pattern` of the parity checks), and safetensors in and out.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use hp_core::rng::Rng;

use crate::config::{Backbone, PolicyConfig};
use crate::{PolicyError, Result};

/// How a parameter is initialised from scratch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    /// `nn.Linear`/`Conv2d`: U(±1/√fan_in) for weight and bias (fan_in of the weight).
    Uniform {
        fan_in: usize,
    },
    /// `nn.Embedding`: N(0, 1).
    Normal,
    /// Xavier-uniform: U(±√(6/(fan_in + fan_out))).
    Xavier,
    /// torchvision's convolutions: `kaiming_normal_(mode = "fan_out")`, N(0, 2/fan_out).
    KaimingFanOut {
        fan_out: usize,
    },
    Ones,
    Zeros,
}

/// One parameter: its name, shape and initialisation.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
    /// A parameter the optimizer updates; `false`: a buffer (saved, loaded, no gradient).
    pub trainable: bool,
}

fn push(out: &mut Vec<ParamSpec>, name: String, shape: &[usize], init: Init) {
    out.push(ParamSpec {
        name,
        shape: shape.to_vec(),
        init,
        trainable: true,
    });
}

/// `nn.Linear(i, o)` named `prefix`; `xavier`: its weight is re-initialised Xavier.
fn linear(out: &mut Vec<ParamSpec>, prefix: &str, i: usize, o: usize, xavier: bool) {
    let w = if xavier {
        Init::Xavier
    } else {
        Init::Uniform { fan_in: i }
    };
    push(out, format!("{prefix}.weight"), &[o, i], w);
    push(
        out,
        format!("{prefix}.bias"),
        &[o],
        Init::Uniform { fan_in: i },
    );
}

fn layer_norm(out: &mut Vec<ParamSpec>, prefix: &str, d: usize) {
    push(out, format!("{prefix}.weight"), &[d], Init::Ones);
    push(out, format!("{prefix}.bias"), &[d], Init::Zeros);
}

/// `nn.MultiheadAttention(d)`: packed in-projection (Xavier, bias 0), out-projection
/// (Linear init, bias 0; Xavier inside the transformer).
fn attention(out: &mut Vec<ParamSpec>, prefix: &str, d: usize, xavier: bool) {
    push(
        out,
        format!("{prefix}.in_proj_weight"),
        &[3 * d, d],
        Init::Xavier,
    );
    push(out, format!("{prefix}.in_proj_bias"), &[3 * d], Init::Zeros);
    let w = if xavier {
        Init::Xavier
    } else {
        Init::Uniform { fan_in: d }
    };
    push(out, format!("{prefix}.out_proj.weight"), &[d, d], w);
    push(out, format!("{prefix}.out_proj.bias"), &[d], Init::Zeros);
}

fn encoder_layer(out: &mut Vec<ParamSpec>, prefix: &str, c: &PolicyConfig, xavier: bool) {
    let (d, f) = (c.hidden_dim, c.dim_feedforward);
    attention(out, &format!("{prefix}.self_attn"), d, xavier);
    linear(out, &format!("{prefix}.linear1"), d, f, xavier);
    linear(out, &format!("{prefix}.linear2"), f, d, xavier);
    layer_norm(out, &format!("{prefix}.norm1"), d);
    layer_norm(out, &format!("{prefix}.norm2"), d);
}

/// Every parameter and loaded buffer of the model in a fixed order (names as PyTorch's
/// `state_dict`): the trunk's, then the trainable backbone's when there is one.
pub fn param_specs(c: &PolicyConfig) -> Vec<ParamSpec> {
    let mut out = trunk_specs(c);
    if c.backbone == Backbone::Resnet18 {
        out.extend(crate::backbone::specs());
    }
    out
}

/// The transformer's parameters (every backbone but the frozen DINOv2 feeds it).
fn trunk_specs(c: &PolicyConfig) -> Vec<ParamSpec> {
    let (d, l) = (c.hidden_dim, c.latent_dim);
    let mut out = Vec::new();
    for i in 0..c.enc_layers {
        encoder_layer(
            &mut out,
            &format!("model.transformer.encoder.layers.{i}"),
            c,
            true,
        );
    }
    for i in 0..c.dec_layers {
        let p = format!("model.transformer.decoder.layers.{i}");
        attention(&mut out, &format!("{p}.self_attn"), d, true);
        attention(&mut out, &format!("{p}.multihead_attn"), d, true);
        linear(
            &mut out,
            &format!("{p}.linear1"),
            d,
            c.dim_feedforward,
            true,
        );
        linear(
            &mut out,
            &format!("{p}.linear2"),
            c.dim_feedforward,
            d,
            true,
        );
        for n in ["norm1", "norm2", "norm3"] {
            layer_norm(&mut out, &format!("{p}.{n}"), d);
        }
    }
    layer_norm(&mut out, "model.transformer.decoder.norm", d);
    for i in 0..c.cvae_enc_layers {
        encoder_layer(&mut out, &format!("model.encoder.layers.{i}"), c, false);
    }
    linear(&mut out, "model.action_head", d, c.action_dim, false);
    linear(&mut out, "model.is_pad_head", d, 1, false);
    push(
        &mut out,
        "model.query_embed.weight".into(),
        &[c.chunk, d],
        Init::Normal,
    );
    let cin = c.feature_channels();
    push(
        &mut out,
        "model.input_proj.weight".into(),
        &[d, cin, 1, 1],
        Init::Uniform { fan_in: cin },
    );
    push(
        &mut out,
        "model.input_proj.bias".into(),
        &[d],
        Init::Uniform { fan_in: cin },
    );
    linear(
        &mut out,
        "model.input_proj_robot_state",
        c.state_dim,
        d,
        false,
    );
    push(
        &mut out,
        "model.cls_embed.weight".into(),
        &[1, d],
        Init::Normal,
    );
    linear(
        &mut out,
        "model.encoder_action_proj",
        c.action_dim,
        d,
        false,
    );
    linear(&mut out, "model.encoder_joint_proj", c.state_dim, d, false);
    linear(&mut out, "model.latent_proj", d, 2 * l, false);
    linear(&mut out, "model.latent_out_proj", l, d, false);
    push(
        &mut out,
        "model.additional_pos_embed.weight".into(),
        &[2, d],
        Init::Normal,
    );
    out
}

/// The name of the fixed sinusoid buffer of the CVAE encoder.
pub const POS_TABLE: &str = "model.pos_table";

/// ACT's `get_sinusoid_encoding_table(n, d)`: `p / 10000^(2⌊j/2⌋/d)`, sin on even j, cos
/// on odd j, computed in f64 (numpy) and stored as f32, shape (1, n, d).
pub fn sinusoid_table(n: usize, d: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * d);
    for p in 0..n {
        for j in 0..d {
            let angle = p as f64 / 10000f64.powf((2 * (j / 2)) as f64 / d as f64);
            out.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    out
}

/// The parity `pattern` for element i of the k-th tensor: exact integers, then f64.
pub fn pattern_value(i: u64, k: u64, scale: f64) -> f64 {
    let m = (i
        .wrapping_mul(2654435761)
        .wrapping_add((k + 1).wrapping_mul(40503)))
        % 65536;
    scale * (2.0 * m as f64 / 65536.0 - 1.0)
}

/// A tensor filled by [`pattern_value`].
pub fn pattern_tensor(shape: &[usize], k: u64, scale: f64, device: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n as u64)
        .map(|i| pattern_value(i, k, scale) as f32)
        .collect();
    Ok(Tensor::from_vec(v, shape, device)?)
}

fn is_layer_norm(name: &str) -> bool {
    let Some(pos) = name.find(".norm") else {
        return false;
    };
    let rest = &name[pos + 5..];
    rest.starts_with('.') || rest.starts_with(|c: char| c.is_ascii_digit())
}

/// The trainable parameters (as candle `Var`s) and the fixed buffers, by name.
pub struct Params {
    pub vars: BTreeMap<String, Var>,
    pub buffers: BTreeMap<String, Tensor>,
}

impl Params {
    fn buffers(c: &PolicyConfig, device: &Device) -> Result<BTreeMap<String, Tensor>> {
        let n = c.chunk + 2;
        let t = Tensor::from_vec(
            sinusoid_table(n, c.hidden_dim),
            (1, n, c.hidden_dim),
            device,
        )?;
        Ok(BTreeMap::from([(POS_TABLE.to_string(), t)]))
    }

    fn from_specs(
        c: &PolicyConfig,
        device: &Device,
        tensors: impl IntoIterator<Item = (ParamSpec, Tensor)>,
    ) -> Result<Params> {
        let mut vars = BTreeMap::new();
        let mut buffers = Params::buffers(c, device)?;
        for (spec, t) in tensors {
            if spec.trainable {
                vars.insert(spec.name, Var::from_tensor(&t)?);
            } else {
                buffers.insert(spec.name, t);
            }
        }
        Ok(Params { vars, buffers })
    }

    /// Fresh parameters: PyTorch's initialisation rules with a seeded stream per name.
    pub fn init(c: &PolicyConfig, seed: u64, device: &Device) -> Result<Params> {
        c.validate()?;
        let mut out = Vec::new();
        for spec in param_specs(c) {
            let n: usize = spec.shape.iter().product();
            let mut rng = Rng::keyed(seed, spec.name.as_bytes(), 0, 0);
            let v: Vec<f32> = match spec.init {
                Init::Ones => vec![1.0; n],
                Init::Zeros => vec![0.0; n],
                Init::Uniform { fan_in } => {
                    let b = 1.0 / (fan_in as f64).sqrt();
                    (0..n).map(|_| rng.range(-b, b) as f32).collect()
                }
                Init::Xavier => {
                    let fan_out = spec.shape[0];
                    let fan_in: usize = spec.shape[1..].iter().product();
                    let b = (6.0 / (fan_in + fan_out) as f64).sqrt();
                    (0..n).map(|_| rng.range(-b, b) as f32).collect()
                }
                Init::Normal => (0..n).map(|_| normal(&mut rng) as f32).collect(),
                Init::KaimingFanOut { fan_out } => {
                    let std = (2.0 / fan_out as f64).sqrt();
                    (0..n).map(|_| (std * normal(&mut rng)) as f32).collect()
                }
            };
            let t = Tensor::from_vec(v, spec.shape.as_slice(), device)?;
            out.push((spec, t));
        }
        Params::from_specs(c, device, out)
    }

    /// The parity `pattern` initialisation (`schemas/hp.policy.v1.md`).
    pub fn pattern(c: &PolicyConfig, device: &Device) -> Result<Params> {
        c.validate()?;
        let mut trunk = trunk_specs(c);
        trunk.sort_by(|a, b| a.name.cmp(&b.name));
        let mut backbone = if c.backbone == Backbone::Resnet18 {
            crate::backbone::specs()
        } else {
            Vec::new()
        };
        backbone.sort_by(|a, b| a.name.cmp(&b.name));
        let mut out = Vec::new();
        for (k, spec) in trunk.into_iter().enumerate() {
            let n: usize = spec.shape.iter().product();
            let t = if is_layer_norm(&spec.name) {
                let v: f32 = if spec.name.ends_with(".weight") {
                    1.0
                } else {
                    0.0
                };
                Tensor::full(v, spec.shape.as_slice(), device)?
            } else {
                let fan_in: usize = if spec.shape.len() > 1 {
                    spec.shape[1..].iter().product()
                } else {
                    n
                };
                pattern_tensor(&spec.shape, k as u64, 1.0 / (fan_in as f64).sqrt(), device)?
            };
            out.push((spec, t));
        }
        // The backbone: k = 2000 + its index among the sorted backbone names; convolutions
        // as the trunk's (1/√fan_in: Kaiming's 2/fan_in makes every residual block double
        // the activations, and the f32 gradients then lose 1e-3 to rounding in PyTorch
        // itself); batch norms near the identity (positive variance).
        for (j, spec) in backbone.into_iter().enumerate() {
            let k = 2000 + j as u64;
            let shape = spec.shape.as_slice();
            let p = |scale: f64| pattern_tensor(shape, k, scale, device);
            let t = if crate::backbone::is_batch_norm(&spec.name) {
                if spec.name.ends_with(".running_var") {
                    (p(0.5)? + 1.0)?
                } else if spec.name.ends_with(".weight") {
                    (p(0.25)? + 1.0)?
                } else {
                    p(0.1)?
                }
            } else {
                let fan_in: usize = spec.shape[1..].iter().product();
                p(1.0 / (fan_in as f64).sqrt())?
            };
            out.push((spec, t));
        }
        Params::from_specs(c, device, out)
    }

    /// Load a `state_dict` file: every expected tensor present with its shape and f32, no
    /// unexpected one (the buffer may be absent: it is recomputed and compared when there).
    pub fn load(c: &PolicyConfig, path: &Path, device: &Device) -> Result<Params> {
        c.validate()?;
        let mut map = candle_core::safetensors::load(path, device).map_err(|e| {
            PolicyError::Checkpoint(format!("{}: cannot read safetensors: {e}", path.display()))
        })?;
        let mut out = Vec::new();
        for spec in param_specs(c) {
            let t = take(&mut map, &spec, &spec.name, path)?;
            out.push((spec, t));
        }
        let params = Params::from_specs(c, device, out)?;
        if let Some(t) = map.remove(POS_TABLE) {
            let want = &params.buffers[POS_TABLE];
            let ok = t.dims() == want.dims()
                && crate::nn::max_abs_diff(&t.to_dtype(DType::F32)?, want)? <= 1e-6;
            if !ok {
                return Err(PolicyError::Checkpoint(format!(
                    "{}: `{POS_TABLE}` is not the sinusoid table of this configuration",
                    path.display()
                )));
            }
        }
        if let Some(extra) = map.keys().min() {
            return Err(PolicyError::Checkpoint(format!(
                "{}: unexpected tensor `{extra}` (a different model or configuration)",
                path.display()
            )));
        }
        Ok(params)
    }

    /// Replace the backbone's tensors by a pretrained ResNet-18 file: torchvision's names
    /// (`conv1.weight`, `layer1.0.bn1.running_mean`, …; `fc.*` and `num_batches_tracked`
    /// are ignored) or ACT's (`model.backbones.0.0.body.` + those). Returns how many
    /// tensors were replaced.
    pub fn load_backbone(&mut self, c: &PolicyConfig, path: &Path) -> Result<usize> {
        if c.backbone != Backbone::Resnet18 {
            return Err(PolicyError::Checkpoint(format!(
                "{}: backbone weights given, but the backbone is {:?}",
                path.display(),
                c.backbone
            )));
        }
        let device = self.get(POS_TABLE)?.device().clone();
        let raw = candle_core::safetensors::load(path, &device).map_err(|e| {
            PolicyError::Checkpoint(format!("{}: cannot read safetensors: {e}", path.display()))
        })?;
        let prefix = crate::backbone::PREFIX;
        let mut map: HashMap<String, Tensor> = raw
            .into_iter()
            .map(|(k, v)| match k.strip_prefix(prefix) {
                Some(rest) => (rest.to_string(), v),
                None => (k, v),
            })
            .collect();
        let specs = crate::backbone::specs();
        for spec in &specs {
            let short = &spec.name[prefix.len()..];
            let t = take(&mut map, spec, short, path)?;
            match self.vars.get(&spec.name) {
                Some(v) => v.set(&t)?,
                None => {
                    self.buffers.insert(spec.name.clone(), t);
                }
            }
        }
        let mut extra: Vec<&String> = map
            .keys()
            .filter(|k| !k.starts_with("fc.") && !k.ends_with(".num_batches_tracked"))
            .collect();
        extra.sort();
        if let Some(k) = extra.first() {
            return Err(PolicyError::Checkpoint(format!(
                "{}: unexpected tensor `{k}` (not a ResNet-18)",
                path.display()
            )));
        }
        Ok(specs.len())
    }

    /// Every parameter and buffer, as a `state_dict` file (deterministic bytes).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map: HashMap<String, Tensor> = self
            .vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        for (k, t) in &self.buffers {
            map.insert(k.clone(), t.clone());
        }
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.vars
            .get(name)
            .map(Var::as_tensor)
            .or_else(|| self.buffers.get(name))
            .ok_or_else(|| PolicyError::Checkpoint(format!("no parameter `{name}`")))
    }

    /// Parameter count.
    pub fn numel(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }
}

/// Remove tensor `key` from a loaded file as `spec` wants it: its shape, f32 (f16 and
/// bf16 are widened).
fn take(
    map: &mut HashMap<String, Tensor>,
    spec: &ParamSpec,
    key: &str,
    path: &Path,
) -> Result<Tensor> {
    let t = map
        .remove(key)
        .ok_or_else(|| PolicyError::Checkpoint(format!("{}: missing `{key}`", path.display())))?;
    let float = matches!(t.dtype(), DType::F32 | DType::F16 | DType::BF16);
    if t.dims() != spec.shape.as_slice() || !float {
        return Err(PolicyError::Checkpoint(format!(
            "{}: `{key}` is {:?} {:?}, expected {:?} F32",
            path.display(),
            t.dtype(),
            t.dims(),
            spec.shape
        )));
    }
    Ok(t.to_dtype(DType::F32)?)
}

/// A standard normal draw (Box–Muller on the seeded stream).
pub fn normal(rng: &mut Rng) -> f64 {
    let u1 = (1.0 - rng.f64()).max(f64::MIN_POSITIVE);
    let u2 = rng.f64();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_norm_names_are_recognised() {
        assert!(is_layer_norm("model.transformer.decoder.norm.weight"));
        assert!(is_layer_norm("model.encoder.layers.0.norm2.bias"));
        assert!(!is_layer_norm(
            "model.transformer.encoder.layers.0.linear1.weight"
        ));
        assert!(!is_layer_norm("model.normal.weight"));
    }

    #[test]
    fn the_pattern_is_exact_integers() {
        assert_eq!(pattern_value(0, 0, 1.0), 2.0 * 40503.0 / 65536.0 - 1.0);
        let v = pattern_value(10_000_000, 7, 0.5);
        assert!((-0.5..0.5).contains(&v));
    }
}
