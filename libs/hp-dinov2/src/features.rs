//! The feature file an `encode` job writes per episode (`hp.features/1`): a safetensors
//! file of f16 tensors plus string metadata, readable by any safetensors reader.
//!
//! Tensors, per camera `C` (`left`, `right`) and frame axis `T`:
//! `C.patch` (T, h·w, D), `C.cls` (T, D), `C.inter{k}.patch`, `C.inter{k}.cls`, each only
//! when selected. Metadata: a single key, `hp`, holding a JSON object with sorted keys
//! (`schema` plus what the writer adds: `model_digest`, `grid`, `selection`, …). One key,
//! because the safetensors writer orders several metadata keys by hash, which would make
//! the bytes differ from run to run.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Tensor};

use crate::dinov2::Features;

pub const SCHEMA: &str = "hp.features/1";

/// Which outputs a manifest asks for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Selection {
    pub patch: bool,
    pub cls: bool,
    /// Block indices, e.g. `[2, 5, 8, 11]`.
    pub intermediate: Vec<usize>,
}

impl Selection {
    /// Parse the manifest's list: `patch`, `cls`, `inter2`, `inter5`, … .
    pub fn parse(items: &[String]) -> Result<Selection, String> {
        let mut s = Selection {
            patch: false,
            cls: false,
            intermediate: Vec::new(),
        };
        for it in items {
            match it.as_str() {
                "patch" => s.patch = true,
                "cls" => s.cls = true,
                other => match other
                    .strip_prefix("inter")
                    .and_then(|k| k.parse::<usize>().ok())
                {
                    Some(k) => s.intermediate.push(k),
                    None => return Err(format!("unknown output `{other}` (patch, cls, inter<k>)")),
                },
            }
        }
        s.intermediate.sort_unstable();
        s.intermediate.dedup();
        Ok(s)
    }

    pub fn describe(&self) -> String {
        let mut v: Vec<String> = Vec::new();
        if self.patch {
            v.push("patch".into());
        }
        if self.cls {
            v.push("cls".into());
        }
        v.extend(self.intermediate.iter().map(|k| format!("inter{k}")));
        v.join(",")
    }
}

/// The selected outputs of one forward pass as f16 tensors named for `camera`.
pub fn tensors_for(
    camera: &str,
    f: &Features,
    sel: &Selection,
) -> Result<BTreeMap<String, Tensor>, candle_core::Error> {
    let mut out = BTreeMap::new();
    if sel.patch {
        out.insert(format!("{camera}.patch"), f.patch.to_dtype(DType::F16)?);
    }
    if sel.cls {
        out.insert(format!("{camera}.cls"), f.cls.to_dtype(DType::F16)?);
    }
    for (k, p, c) in &f.intermediate {
        if sel.intermediate.contains(k) {
            out.insert(format!("{camera}.inter{k}.patch"), p.to_dtype(DType::F16)?);
            out.insert(format!("{camera}.inter{k}.cls"), c.to_dtype(DType::F16)?);
        }
    }
    Ok(out)
}

/// Write a feature file (tensor names sorted; the bytes depend only on the contents).
pub fn write(
    path: &Path,
    tensors: &BTreeMap<String, Tensor>,
    metadata: &BTreeMap<String, String>,
) -> Result<(), String> {
    let mut info = metadata.clone();
    info.insert("schema".into(), SCHEMA.into());
    let text = serde_json::to_string(&info).map_err(|e| e.to_string())?;
    let meta = HashMap::from([("hp".to_string(), text)]);
    safetensors::tensor::serialize_to_file(tensors.iter(), Some(meta), path)
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// A feature file read back: tensors by name, and its metadata.
pub type FeatureFile = (HashMap<String, Tensor>, HashMap<String, String>);

/// Read a feature file back, checking its schema id.
pub fn read(path: &Path) -> Result<FeatureFile, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let raw = header.metadata().clone().unwrap_or_default();
    let meta: HashMap<String, String> = raw
        .get("hp")
        .and_then(|t| serde_json::from_str(t).ok())
        .ok_or_else(|| {
            format!(
                "{}: not an {SCHEMA} file (no `hp` metadata)",
                path.display()
            )
        })?;
    let found = meta.get("schema").cloned().unwrap_or_default();
    hp_core::schema::check_compatible(SCHEMA, &found)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok((tensors, meta))
}
