//! The training loss: masked L1 + KL + the wrists' L1 (`schemas/hp.policy.v1.md` § Loss).

use candle_core::{DType, Tensor};

use crate::Result;
use crate::config::PolicyConfig;
use crate::model::Outputs;

/// The loss terms, each a 0-d tensor in the graph.
pub struct Loss {
    pub l1: Tensor,
    pub kl: Tensor,
    pub eef: Tensor,
    pub total: Tensor,
}

impl Loss {
    pub fn compute(
        c: &PolicyConfig,
        out: &Outputs,
        actions: &Tensor,
        is_pad: &Tensor,
    ) -> Result<Loss> {
        let not_pad = (1.0 - is_pad.to_dtype(DType::F32)?)?.unsqueeze(2)?;
        let l1_elem = (actions - &out.a_hat)?.abs()?.broadcast_mul(&not_pad)?;
        let l1 = l1_elem.mean_all()?;
        let kl = match (&out.mu, &out.logvar) {
            (Some(mu), Some(logvar)) => {
                let k = ((1.0 + logvar)? - mu.sqr()? - logvar.exp()?)?;
                ((k * -0.5)?.sum(1)?.mean(0))?
            }
            _ => Tensor::zeros((), DType::F32, actions.device())?,
        };
        let [left, right] = c.eef_ranges()?;
        let eef = (l1_elem.narrow(2, left.0, left.1)?.mean_all()?
            + l1_elem.narrow(2, right.0, right.1)?.mean_all()?)?;
        let total = ((&l1 + (&kl * c.kl_weight)?)? + (&eef * c.eef_weight)?)?;
        Ok(Loss { l1, kl, eef, total })
    }
}
