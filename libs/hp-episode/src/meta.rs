//! The sidecar `episode.json`: embodiment, task, labels, provenance, channel order,
//! repairs, digests.

use std::collections::BTreeMap;
use std::path::Path;

use hp_core::Labels;
use serde::{Deserialize, Serialize};

use crate::{EpisodeError, META_FILE, SCHEMA, fmt_err, io_err};

/// Where an episode came from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Source {
    /// `ph2d-hdf5`, `rosbag2-mcap`, `rosbag2-sqlite3`, `rosbag1`, `mcap`, `hat-recording`, …
    pub format: String,
    /// File names (relative to the episode's input) with their BLAKE3 digests.
    pub files: BTreeMap<String, String>,
    /// Attributes the source carried (PH2D: `sim`, `embodiment`, …), verbatim.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub attrs: BTreeMap<String, serde_json::Value>,
}

/// How the stored JPEG bytes decode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChannelOrder {
    /// A standard decoder gives RGB.
    #[default]
    Rgb,
    /// A standard decoder gives B, G, R: swap R and B after decoding (PH2D's JPEGs, which
    /// were encoded from RGB arrays by OpenCV, which assumes BGR).
    Bgr,
}

/// The sidecar, `episode.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeMeta {
    pub schema: String,
    pub id: String,
    /// `human`, or the robot (`h1_inspire`, `h1_2_inspire`, …).
    pub embodiment: String,
    pub task: Option<String>,
    /// The language description.
    pub description: Option<String>,
    pub labels: Labels,
    pub source: Source,
    /// The unified space the `state`/`action` columns follow.
    pub space: String,
    /// The source clock's time (ns) of `t_ns = 0`: the first frame.
    pub t0_ns: i64,
    pub frames: u64,
    pub images: u64,
    /// `["left"]` or `["left", "right"]`; empty without images.
    pub cameras: Vec<String>,
    pub image_channel_order: ChannelOrder,
    /// Width, height of the stored images, when known.
    pub image_size: Option<[u32; 2]>,
    /// PH2D stores JPEGs zero-padded to one row length per camera; kept for a bit-exact
    /// export (left, right).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub jpeg_row_len: Vec<u64>,
    /// Names of the `joint_pos` entries (robots).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub joint_names: Vec<String>,
    /// How many task executions the episode holds (PH2D files may hold several).
    pub executions: u32,
    /// What ingest repaired or dropped, by kind (`poses_held`, `gaps_interpolated`, …).
    #[serde(default)]
    pub repairs: BTreeMap<String, u64>,
    /// BLAKE3 of `frames.parquet` and `images.parquet`.
    pub digests: BTreeMap<String, String>,
    /// What stages after ingest did, in order (`{"stage": "slow", "alpha": 4, …}`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub transforms: Vec<serde_json::Value>,
}

impl EpisodeMeta {
    pub fn new(id: &str, embodiment: &str, source: Source) -> EpisodeMeta {
        EpisodeMeta {
            schema: SCHEMA.into(),
            id: id.into(),
            embodiment: embodiment.into(),
            task: None,
            description: None,
            labels: Labels::default(),
            source,
            space: hp_core::schema::UNIFIED_SPACE.into(),
            t0_ns: 0,
            frames: 0,
            images: 0,
            cameras: Vec::new(),
            image_channel_order: ChannelOrder::Rgb,
            image_size: None,
            jpeg_row_len: Vec::new(),
            joint_names: Vec::new(),
            executions: 1,
            repairs: BTreeMap::new(),
            digests: BTreeMap::new(),
            transforms: Vec::new(),
        }
    }

    pub fn is_human(&self) -> bool {
        self.embodiment.contains("human")
    }
}

/// An episode's labels: a `labels` companion file (JSON, the label keys of the manifest)
/// as the base, the manifest's own labels on top.
pub fn merged_labels(ep: &hp_core::EpisodeInput) -> Result<Labels, EpisodeError> {
    let Some(p) = ep.companions.get("labels") else {
        return Ok(ep.labels.clone());
    };
    let text = std::fs::read_to_string(p).map_err(io_err(p))?;
    let mut base: Labels = serde_json::from_str(&text).map_err(|e| fmt_err(p, e))?;
    base.overlay(&ep.labels);
    Ok(base)
}

pub fn read_meta(dir: &Path) -> Result<EpisodeMeta, EpisodeError> {
    let path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| fmt_err(&path, e))?;
    let schema = v["schema"].as_str().unwrap_or_default();
    hp_core::schema::check_compatible(SCHEMA, schema).map_err(|e| fmt_err(&path, e))?;
    serde_json::from_value(v).map_err(|e| fmt_err(&path, e))
}
