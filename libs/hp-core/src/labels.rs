//! Per-episode labels: what the manifest says about an episode, handed to every stage.

use serde::{Deserialize, Serialize};

/// The generalization labels and split of one episode (all optional).
///
/// `placement` is the cell of the 3×3 object-placement grid, row-major, `0..=8`.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Labels {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embodiment: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub background: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement: Option<u8>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

impl Labels {
    /// The label names a manifest may set.
    pub const KEYS: &[&str] = &[
        "task",
        "embodiment",
        "background",
        "object",
        "placement",
        "split",
        "description",
    ];

    /// Overlay `other` on `self`: every label `other` sets wins.
    pub fn overlay(&mut self, other: &Labels) {
        macro_rules! take {
            ($($f:ident),*) => { $( if other.$f.is_some() { self.$f = other.$f.clone(); } )* };
        }
        take!(
            task,
            embodiment,
            background,
            object,
            placement,
            split,
            description
        );
    }
}
