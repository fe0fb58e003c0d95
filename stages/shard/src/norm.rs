//! `state_norm` / `action_norm`: the authors' per-embodiment normalization from the stats
//! artifact, `(x − mean) / (std_clipped + eps)` in f32 (`hdt/data_utils_hdt.py`:
//! `std = clip(std, 1e-2)`, then `(x − mean) / (std + 1e-6)`), or with the shared
//! statistics of every episode (group `all`; the paper's ablation).

use std::collections::BTreeMap;
use std::path::Path;

use hp_core::StageError;
use hp_core::layout::DIM;
use hp_stats::GroupNorm;

/// `normalization.json` in the shards artifact and in checkpoints.
pub const NORM_SCHEMA: &str = "hp.normalization/1";

/// Which statistics normalize an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    PerEmbodiment,
    Shared,
}

impl Mode {
    pub fn from_name(s: &str) -> Option<Mode> {
        match s {
            "per_embodiment" => Some(Mode::PerEmbodiment),
            "shared" => Some(Mode::Shared),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Mode::PerEmbodiment => "per_embodiment",
            Mode::Shared => "shared",
        }
    }
}

/// f32 mean and divisor of one vector kind.
#[derive(Clone)]
pub struct Affine {
    mean: [f32; DIM],
    div: [f32; DIM],
}

impl Affine {
    fn new(t: &hp_stats::NormTable, eps: f32) -> Affine {
        let mut a = Affine {
            mean: [0.0; DIM],
            div: [0.0; DIM],
        };
        for k in 0..DIM {
            a.mean[k] = t.mean[k] as f32;
            a.div[k] = t.std_clipped[k] as f32 + eps;
        }
        a
    }

    pub fn apply(&self, x: &[f64; DIM]) -> Vec<f32> {
        (0..DIM)
            .map(|k| (x[k] as f32 - self.mean[k]) / self.div[k])
            .collect()
    }
}

pub struct Normalizer {
    pub mode: Mode,
    pub eps: f32,
    groups: BTreeMap<String, GroupNorm>,
    /// The stats artifact's digest (recorded in the index).
    pub digest: String,
}

impl Normalizer {
    pub fn open(path: &Path, digest: &str, mode: Mode, eps: f32) -> Result<Normalizer, StageError> {
        let groups = hp_stats::read_normalization(&path.join("stats.json"))
            .map_err(StageError::from_error)?;
        Ok(Normalizer {
            mode,
            eps,
            groups,
            digest: digest.to_string(),
        })
    }

    /// `normalization.json` beside the shards: what the trainer copies into its checkpoint
    /// to map predictions back (every group's mean and clipped std, the mode and eps).
    pub fn file(&self) -> serde_json::Value {
        let t = |n: &hp_stats::NormTable| serde_json::json!({"mean": n.mean, "std_clipped": n.std_clipped});
        let groups: serde_json::Map<String, serde_json::Value> = self
            .groups
            .iter()
            .map(|(g, n)| {
                (
                    g.clone(),
                    serde_json::json!({"state": t(&n.state), "action": t(&n.action)}),
                )
            })
            .collect();
        serde_json::json!({
            "schema": NORM_SCHEMA, "mode": self.mode.name(), "eps": self.eps,
            "formula": "(x - mean) / (std_clipped + eps), f32", "stats_digest": self.digest,
            "groups": groups,
        })
    }

    /// The group an embodiment is normalized by.
    pub fn group_of<'a>(&self, embodiment: &'a str) -> &'a str {
        match self.mode {
            Mode::PerEmbodiment => embodiment,
            Mode::Shared => "all",
        }
    }

    /// The state and action maps of an embodiment; its group must be in the statistics.
    pub fn for_embodiment(&self, embodiment: &str) -> Result<(Affine, Affine), String> {
        let g = self.group_of(embodiment);
        let n = self.groups.get(g).ok_or_else(|| {
            format!(
                "the statistics have no group `{g}` (they have {:?}): run stats over the episodes being sharded",
                self.groups.keys().collect::<Vec<_>>()
            )
        })?;
        Ok((
            Affine::new(&n.state, self.eps),
            Affine::new(&n.action, self.eps),
        ))
    }
}
