//! `index.json`, written as the episodes stream through, and the counts it ends with.

use std::collections::BTreeMap;

use hp_core::StageError;
use serde_json::{Value, json};

#[derive(Default)]
pub struct Count {
    pub episodes: u64,
    pub frames: u64,
}

pub fn add(m: &mut BTreeMap<String, Count>, k: &str, frames: u64) {
    let c = m.entry(k.to_string()).or_default();
    c.episodes += 1;
    c.frames += frames;
}

pub fn counts_json(m: &BTreeMap<String, Count>) -> Value {
    m.iter()
        .map(|(k, c)| {
            (
                k.clone(),
                json!({"episodes": c.episodes, "frames": c.frames}),
            )
        })
        .collect::<serde_json::Map<_, _>>()
        .into()
}

/// `index.json`, written as it goes: the fixed fields, then `episodes` one compact entry
/// per line, then the fields known only at the end (`shards`, `counts`).
pub struct IndexWriter {
    path: std::path::PathBuf,
    w: std::io::BufWriter<std::fs::File>,
    episodes: u64,
}

impl IndexWriter {
    pub fn create(path: &std::path::Path, head: &Value) -> Result<IndexWriter, StageError> {
        let f = std::fs::File::create(path).map_err(|e| StageError::io(path, e))?;
        let mut w = IndexWriter {
            path: path.to_path_buf(),
            w: std::io::BufWriter::new(f),
            episodes: 0,
        };
        let head = head.to_string();
        // `{...}` without its closing brace, then the episodes array.
        w.put(&head[..head.len() - 1])?;
        w.put(",\n\"episodes\": [")?;
        Ok(w)
    }

    fn put(&mut self, s: &str) -> Result<(), StageError> {
        use std::io::Write;
        self.w
            .write_all(s.as_bytes())
            .map_err(|e| StageError::io(&self.path, e))
    }

    pub fn episode(&mut self, e: &Value) -> Result<(), StageError> {
        let sep = if self.episodes == 0 { "\n" } else { ",\n" };
        self.put(sep)?;
        self.put(&e.to_string())?;
        self.episodes += 1;
        Ok(())
    }

    /// Close the array, append the fields of `tail` (an object) and the final brace.
    pub fn finish(mut self, tail: &Value) -> Result<u64, StageError> {
        use std::io::Write;
        self.put("\n]")?;
        for (k, v) in tail.as_object().into_iter().flatten() {
            let text = serde_json::to_string_pretty(v).map_err(StageError::from_error)?;
            self.put(&format!(",\n{}: {text}", Value::from(k.as_str())))?;
        }
        self.put("\n}\n")?;
        self.w.flush().map_err(|e| StageError::io(&self.path, e))?;
        Ok(self.episodes)
    }
}
