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

/// One tensor of a feature file: dtype, shape and its byte range in the data section.
#[derive(Clone, Debug)]
struct Entry {
    f16: bool,
    shape: Vec<usize>,
    start: u64,
    end: u64,
}

/// A feature file opened for reading single frames: only the header is read up front,
/// each [`FrameFile::frame`] reads that frame's bytes (an episode's patch tokens are
/// ~0.5 GB at PH2D lengths; a training step needs one frame of it).
#[derive(Clone, Debug)]
pub struct FrameFile {
    path: std::path::PathBuf,
    data_start: u64,
    entries: HashMap<String, Entry>,
    pub metadata: HashMap<String, String>,
}

impl FrameFile {
    /// Open `path`: the safetensors header, its `hp` metadata (schema checked), and every
    /// tensor's range checked against the file's length.
    pub fn open(path: &Path) -> Result<FrameFile, String> {
        use std::io::Read;
        let err = |m: String| format!("{}: {m}", path.display());
        let mut f = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
        let len = f.metadata().map_err(|e| err(e.to_string()))?.len();
        let mut n = [0u8; 8];
        f.read_exact(&mut n)
            .map_err(|e| err(format!("header: {e}")))?;
        let n = u64::from_le_bytes(n);
        if n > 100_000_000 || n.saturating_add(8) > len {
            return Err(err(format!(
                "header length {n} does not fit the file ({len} bytes)"
            )));
        }
        let mut text = vec![0u8; n as usize];
        f.read_exact(&mut text)
            .map_err(|e| err(format!("header: {e}")))?;
        let header: serde_json::Map<String, serde_json::Value> =
            serde_json::from_slice(&text).map_err(|e| err(format!("header: {e}")))?;
        let data_start = 8 + n;
        let data_len = len - data_start;
        let mut entries = HashMap::new();
        let mut metadata: HashMap<String, String> = HashMap::new();
        for (name, v) in &header {
            if name == "__metadata__" {
                if let Some(t) = v.get("hp").and_then(|t| t.as_str()) {
                    metadata = serde_json::from_str(t).map_err(|e| err(format!("`hp`: {e}")))?;
                }
                continue;
            }
            let dtype = v.get("dtype").and_then(|d| d.as_str()).unwrap_or("");
            let f16 = match dtype {
                "F16" => true,
                "F32" => false,
                other => return Err(err(format!("`{name}`: dtype {other}, not F16 or F32"))),
            };
            let shape: Vec<usize> = v
                .get("shape")
                .and_then(|s| s.as_array())
                .map(|a| {
                    a.iter()
                        .filter_map(|d| d.as_u64().map(|d| d as usize))
                        .collect()
                })
                .unwrap_or_default();
            let off: Vec<u64> = v
                .get("data_offsets")
                .and_then(|s| s.as_array())
                .map(|a| a.iter().filter_map(|d| d.as_u64()).collect())
                .unwrap_or_default();
            let elems = shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d as u64));
            let bytes = elems.and_then(|e| e.checked_mul(if f16 { 2 } else { 4 }));
            let ok = off.len() == 2
                && off[0] <= off[1]
                && off[1] <= data_len
                && bytes == Some(off[1] - off[0]);
            if !ok {
                return Err(err(format!(
                    "`{name}`: shape {shape:?} and offsets {off:?} do not fit the data ({data_len} bytes)"
                )));
            }
            entries.insert(
                name.clone(),
                Entry {
                    f16,
                    shape,
                    start: off[0],
                    end: off[1],
                },
            );
        }
        let found = metadata.get("schema").cloned().unwrap_or_default();
        hp_core::schema::check_compatible(SCHEMA, &found).map_err(|e| err(e.to_string()))?;
        Ok(FrameFile {
            path: path.to_path_buf(),
            data_start,
            entries,
            metadata,
        })
    }

    /// The tensor names.
    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.entries.keys()
    }

    /// Frames (the first dimension) of tensor `name`.
    pub fn frames(&self, name: &str) -> Option<usize> {
        self.entries
            .get(name)
            .and_then(|e| e.shape.first().copied())
    }

    /// Frame `i` of tensor `name` (its first dimension), as f32 with a leading 1: a
    /// `(T, N, C)` patch tensor gives `(1, N, C)`, a `(T, C)` CLS tensor `(1, C)`.
    pub fn frame(&self, name: &str, i: usize) -> Result<Tensor, String> {
        use std::io::{Read, Seek, SeekFrom};
        let err = |m: String| format!("{}: `{name}`: {m}", self.path.display());
        let e = self
            .entries
            .get(name)
            .ok_or_else(|| err("no such tensor".into()))?;
        let t = *e.shape.first().ok_or_else(|| err("a scalar".into()))?;
        if i >= t {
            return Err(err(format!("frame {i} of {t}")));
        }
        let per = (e.end - e.start) / t as u64;
        let mut buf = vec![0u8; per as usize];
        let mut f = std::fs::File::open(&self.path).map_err(|x| err(x.to_string()))?;
        f.seek(SeekFrom::Start(self.data_start + e.start + per * i as u64))
            .map_err(|x| err(x.to_string()))?;
        f.read_exact(&mut buf).map_err(|x| err(x.to_string()))?;
        let mut shape = e.shape.clone();
        shape[0] = 1;
        let dtype = if e.f16 { DType::F16 } else { DType::F32 };
        let t = Tensor::from_raw_buffer(&buf, dtype, shape.as_slice(), &candle_core::Device::Cpu);
        t.and_then(|t| t.to_dtype(DType::F32))
            .map_err(|x| err(x.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// A frame read alone equals that frame of the whole file; a truncated file and an
    /// out-of-range frame are precise errors.
    #[test]
    fn frames_read_alone_equal_the_whole_file() {
        let dir = std::env::temp_dir().join(format!("hp-frames-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("features.safetensors");
        let v: Vec<f32> = (0..3 * 4 * 5).map(|i| i as f32 * 0.25 - 3.0).collect();
        let patch = Tensor::from_vec(v, (3, 4, 5), &Device::Cpu).unwrap();
        let mut t = BTreeMap::new();
        t.insert(
            "left.patch".to_string(),
            patch.to_dtype(DType::F16).unwrap(),
        );
        t.insert("left.cls".to_string(), patch.get(0).unwrap());
        let md = BTreeMap::from([("grid".to_string(), "2x2".to_string())]);
        write(&path, &t, &md).unwrap();
        let (whole, _) = read(&path).unwrap();
        let ff = FrameFile::open(&path).unwrap();
        assert_eq!(ff.metadata["grid"], "2x2");
        assert_eq!(ff.frames("left.patch"), Some(3));
        for i in 0..3 {
            let a: Vec<Vec<f32>> = ff
                .frame("left.patch", i)
                .unwrap()
                .squeeze(0)
                .unwrap()
                .to_vec2()
                .unwrap();
            let b: Vec<Vec<f32>> = whole["left.patch"]
                .get(i)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
                .to_vec2()
                .unwrap();
            assert_eq!(a, b);
        }
        let c = ff.frame("left.cls", 3).unwrap();
        assert_eq!(c.dims(), &[1, 5]);
        let c: Vec<f32> = c.squeeze(0).unwrap().to_vec1().unwrap();
        assert_eq!(
            c,
            whole["left.cls"].get(3).unwrap().to_vec1::<f32>().unwrap()
        );
        assert!(
            ff.frame("left.patch", 3)
                .unwrap_err()
                .contains("frame 3 of 3")
        );
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
        let e = FrameFile::open(&path).unwrap_err();
        assert!(e.contains("do not fit the data"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
