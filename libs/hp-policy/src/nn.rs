//! Differentiable building blocks. candle-nn 0.11's fused `LayerNorm` and
//! `softmax_last_dim` record no backward pass (candle issues #2977, #3011, #3752), so the
//! gradients upstream of them would silently vanish: these are written from elementary
//! ops that all have a backward. Dropout masks come from our keyed RNG (candle's CPU RNG
//! cannot be seeded), so a run is a pure function of its seed.

use candle_core::{D, DType, Tensor};
use hp_core::rng::Rng;

use crate::Result;

/// `x·Wᵀ + b` over the last dimension (W is (out, in), PyTorch's layout).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let (inp, out) = (dims[dims.len() - 1], w.dim(0)?);
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let y = x.reshape((rows, inp))?.matmul(&w.t()?)?;
    let y = match b {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    let mut shape = dims;
    *shape.last_mut().expect("at least one dimension") = out;
    Ok(y.reshape(shape)?)
}

/// LayerNorm over the last dimension (biased variance, as PyTorch).
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let xn = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    Ok(xn.broadcast_mul(w)?.broadcast_add(b)?)
}

/// Softmax over the last dimension (the max is subtracted without a gradient: softmax is
/// invariant to it).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    Ok(e.broadcast_div(&s)?)
}

/// Where dropout masks come from: off (evaluation, parity), or a keyed stream per call.
pub struct Dropout {
    pub p: f64,
    pub seed: u64,
    /// The optimizer step (part of every mask's key).
    pub step: u64,
    calls: u64,
}

impl Dropout {
    pub fn off() -> Dropout {
        Dropout {
            p: 0.0,
            seed: 0,
            step: 0,
            calls: 0,
        }
    }

    pub fn train(p: f64, seed: u64, step: u64) -> Dropout {
        Dropout {
            p,
            seed,
            step,
            calls: 0,
        }
    }

    /// Inverted dropout: zero with probability p, scale the rest by 1/(1 − p).
    pub fn apply(&mut self, x: &Tensor) -> Result<Tensor> {
        if self.p <= 0.0 {
            return Ok(x.clone());
        }
        let n = x.elem_count();
        let mut rng = Rng::keyed(self.seed, b"dropout", self.step, self.calls);
        self.calls += 1;
        let keep = 1.0 / (1.0 - self.p);
        let mask: Vec<f32> = (0..n)
            .map(|_| if rng.f64() < self.p { 0.0 } else { keep as f32 })
            .collect();
        let mask = Tensor::from_vec(mask, x.shape(), x.device())?;
        Ok(x.mul(&mask)?)
    }
}

/// The weights of one `nn.MultiheadAttention`.
pub struct AttentionWeights<'a> {
    pub in_proj_weight: &'a Tensor,
    pub in_proj_bias: &'a Tensor,
    pub out_proj_weight: &'a Tensor,
    pub out_proj_bias: &'a Tensor,
}

/// Multi-head attention, batch first: q (B, Tq, D), k and v (B, Tk, D); `mask` is an
/// additive (B, 1, 1, Tk) tensor (0 or −∞ for padded keys).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    w: &AttentionWeights<'_>,
    heads: usize,
    mask: Option<&Tensor>,
    dropout: &mut Dropout,
) -> Result<Tensor> {
    let (b, tq, d) = q.dims3()?;
    let tk = k.dim(1)?;
    let hd = d / heads;
    let part = |t: &Tensor, i: usize| t.narrow(0, i * d, d);
    let q = linear(
        q,
        &part(w.in_proj_weight, 0)?,
        Some(&part(w.in_proj_bias, 0)?),
    )?;
    let k = linear(
        k,
        &part(w.in_proj_weight, 1)?,
        Some(&part(w.in_proj_bias, 1)?),
    )?;
    let v = linear(
        v,
        &part(w.in_proj_weight, 2)?,
        Some(&part(w.in_proj_bias, 2)?),
    )?;
    let split = |t: Tensor, n: usize| -> Result<Tensor> {
        Ok(t.reshape((b, n, heads, hd))?
            .transpose(1, 2)?
            .contiguous()?)
    };
    // PyTorch scales q before the product.
    let q = (split(q, tq)? * (1.0 / (hd as f64).sqrt()))?;
    let (k, v) = (split(k, tk)?, split(v, tk)?);
    let mut scores = q.matmul(&k.transpose(2, 3)?.contiguous()?)?;
    if let Some(m) = mask {
        scores = scores.broadcast_add(m)?;
    }
    let p = dropout.apply(&softmax_last(&scores)?)?;
    let o = p.matmul(&v)?.transpose(1, 2)?.reshape((b, tq, d))?;
    linear(&o, w.out_proj_weight, Some(w.out_proj_bias))
}

/// The additive key-padding mask (B, 1, 1, T) of a (B, T) padding flag tensor (1 = pad).
pub fn padding_mask(is_pad: &Tensor) -> Result<Tensor> {
    let (b, t) = is_pad.dims2()?;
    let flags = is_pad
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let m: Vec<f32> = flags
        .iter()
        .map(|&f| if f > 0.5 { f32::NEG_INFINITY } else { 0.0 })
        .collect();
    Ok(Tensor::from_vec(m, (b, 1, 1, t), is_pad.device())?)
}

/// Largest absolute difference (f32).
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    Ok((a - b)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_dtype(DType::F32)?
        .to_scalar::<f32>()?)
}
