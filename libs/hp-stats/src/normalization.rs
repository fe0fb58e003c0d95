//! `normalization.json` (`hp.normalization/1`): the statistics a dataset was normalized
//! with, and the one implementation of the authors' formula both ways. `shard` writes it
//! beside the shards (and normalizes the columns with it); `train` copies it into the
//! checkpoint; inference maps predictions back with it.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{GroupNorm, StatsFileError};

pub const SCHEMA: &str = "hp.normalization/1";
pub const FORMULA: &str = "(x - mean) / (std_clipped + eps), f32";

/// One group's statistics of one vector kind (f64, as the stats artifact has them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Table {
    pub mean: Vec<f64>,
    pub std_clipped: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroupTables {
    pub state: Table,
    pub action: Table,
}

/// `per_embodiment` (each embodiment by its own group) or `shared` (group `all`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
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

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub schema: String,
    pub mode: Mode,
    pub eps: f32,
    pub formula: String,
    /// The stats artifact's content digest.
    pub stats_digest: String,
    pub groups: BTreeMap<String, GroupTables>,
}

impl Normalization {
    /// From the stats artifact's groups (`read_normalization`).
    pub fn from_stats(
        groups: &BTreeMap<String, GroupNorm>,
        mode: Mode,
        eps: f32,
        stats_digest: &str,
    ) -> Normalization {
        let t = |n: &crate::NormTable| Table {
            mean: n.mean.clone(),
            std_clipped: n.std_clipped.clone(),
        };
        Normalization {
            schema: SCHEMA.into(),
            mode,
            eps,
            formula: FORMULA.into(),
            stats_digest: stats_digest.into(),
            groups: groups
                .iter()
                .map(|(g, n)| {
                    (
                        g.clone(),
                        GroupTables {
                            state: t(&n.state),
                            action: t(&n.action),
                        },
                    )
                })
                .collect(),
        }
    }

    pub fn read(path: &Path) -> Result<Normalization, StatsFileError> {
        crate::read_schema_json(path, SCHEMA, |n: &Normalization| &n.schema)
    }

    /// The group an embodiment is normalized by.
    pub fn group_name<'a>(&self, embodiment: &'a str) -> &'a str {
        match self.mode {
            Mode::PerEmbodiment => embodiment,
            Mode::Shared => "all",
        }
    }

    pub fn group(&self, embodiment: &str) -> Result<&GroupTables, String> {
        let g = self.group_name(embodiment);
        self.groups.get(g).ok_or_else(|| {
            format!(
                "the statistics have no group `{g}` for `{embodiment}` (they have {:?})",
                self.groups.keys().collect::<Vec<_>>()
            )
        })
    }

    /// `(x − mean) / (std_clipped + eps)`, every operand cast to f32 first.
    pub fn normalize(&self, t: &Table, x: &[f64]) -> Vec<f32> {
        x.iter()
            .zip(&t.mean)
            .zip(&t.std_clipped)
            .map(|((&x, &m), &s)| (x as f32 - m as f32) / (s as f32 + self.eps))
            .collect()
    }

    /// Its inverse, `x·(std_clipped + eps) + mean` in f32.
    pub fn denormalize(&self, t: &Table, x: &[f32]) -> Vec<f32> {
        x.iter()
            .zip(&t.mean)
            .zip(&t.std_clipped)
            .map(|((&x, &m), &s)| x * (s as f32 + self.eps) + m as f32)
            .collect()
    }
}
