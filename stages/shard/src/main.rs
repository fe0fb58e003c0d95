//! `shard`: canonical episodes → training shards (`hp.shards/1`).
//!
//! - `shard-NNNNN.parquet`: one row per frame of many episodes (an episode never spans
//!   two shards; a shard closes before it would pass `target_mb`, so shards are about
//!   that size unless one episode is larger). Columns: the episode id, embodiment,
//!   task, language description and labels (dictionary-encoded strings), the frame
//!   index, `t_ns`, the 54-D `state` and `action`, and the JPEG bytes of the frame's
//!   image (`left`, `right`) with their `channel_order`. Plain Parquet: pyarrow, polars
//!   and pandas read it without this code.
//! - `index.json`: per shard its file, rows, episodes, bytes and BLAKE3; per episode its
//!   shard, first row, frames, labels and the digests of its source files; counts of
//!   episodes and frames per embodiment, per task and per label value.
//!
//! Streams: one episode's frames and one row group of its images at a time.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

use hp_core::stage::stage_main;
use hp_core::{
    EpisodeInput, Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport,
};
use hp_episode::{EpisodeMeta, ImageReader, ImageRow, ListCol};
use parquet::basic::{Compression, ZstdLevel};
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;
use parquet::schema::types::ColumnPath;
use serde_json::{Value, json};

const SCHEMA: &str = "hp.shards/1";
/// Rows per row group: ~8 MB of 320×240 stereo JPEG.
/// A row group closes at this many rows or [`GROUP_BYTES`], whichever comes first:
/// about 8 MB either way (4096 numeric rows; about 200 stereo JPEG rows), so a 256 MB
/// shard has some 30 row groups and its footer, held until the shard closes, stays small.
const ROWS_PER_GROUP: usize = 4096;
const GROUP_BYTES: u64 = 8 << 20;

const PARQUET_SCHEMA: &str = "
message hp_shard {
  REQUIRED BYTE_ARRAY episode (UTF8);
  REQUIRED BYTE_ARRAY embodiment (UTF8);
  OPTIONAL BYTE_ARRAY task (UTF8);
  OPTIONAL BYTE_ARRAY description (UTF8);
  OPTIONAL BYTE_ARRAY background (UTF8);
  OPTIONAL BYTE_ARRAY object (UTF8);
  OPTIONAL INT32 placement;
  OPTIONAL BYTE_ARRAY split (UTF8);
  REQUIRED INT32 frame;
  REQUIRED INT64 t_ns;
  REQUIRED group state (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  REQUIRED group action (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL BYTE_ARRAY left;
  OPTIONAL BYTE_ARRAY right;
  REQUIRED BYTE_ARRAY channel_order (UTF8);
}";

fn description() -> StageDescription {
    StageDescription::new(
        "shard",
        1,
        StageKind::Reduce,
        "training shards: many episodes per Parquet file, an index with counts and hashes",
    )
    .input(
        "episodes",
        PortKind::Collection,
        hp_episode::SCHEMA,
        "canonical episodes",
    )
    .output(
        "shards",
        PortKind::Artifact,
        SCHEMA,
        "shard-NNNNN.parquet and index.json",
    )
    .param(
        "target_mb",
        ParamType::Float,
        Some(json!(256.0)),
        "shard size to close at (MB, 10^6 bytes)",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

/// One frame row, pending in the current row group.
struct Row {
    frame: i32,
    t_ns: i64,
    state: Vec<f64>,
    action: Vec<f64>,
    left: Option<Vec<u8>>,
    right: Option<Vec<u8>>,
}

/// The per-episode strings every row of the episode repeats.
#[derive(Clone)]
struct EpisodeCols {
    episode: String,
    embodiment: String,
    task: Option<String>,
    description: Option<String>,
    background: Option<String>,
    object: Option<String>,
    placement: Option<i32>,
    split: Option<String>,
    channel_order: String,
}

struct ShardWriter {
    path: PathBuf,
    w: SerializedFileWriter<File>,
    pending: Vec<(Row, Arc<EpisodeCols>)>,
    pending_bytes: u64,
    rows: u64,
    bytes_est: u64,
    episodes: u64,
}

fn props() -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_created_by("hp shard (parquet-rs)".into())
        .set_key_value_metadata(Some(vec![KeyValue::new(
            "hp.schema".to_string(),
            SCHEMA.to_string(),
        )]))
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("level")))
        // Statistics per column chunk, not per page: the page-level column index is held
        // until the shard closes and grows with its row groups.
        .set_statistics_enabled(EnabledStatistics::Chunk);
    // JPEG does not compress: store those two columns as they are, without statistics
    // (a JPEG's min and max are whole images, kept in the footer for nothing).
    for c in ["left", "right"] {
        let p = ColumnPath::from(c);
        b = b
            .set_column_compression(p.clone(), Compression::UNCOMPRESSED)
            .set_column_dictionary_enabled(p.clone(), false)
            .set_column_statistics_enabled(p, EnabledStatistics::None);
    }
    b.build()
}

impl ShardWriter {
    fn create(path: &Path) -> Result<ShardWriter, StageError> {
        let schema = Arc::new(parse_message_type(PARQUET_SCHEMA).map_err(StageError::internal)?);
        let f = File::create(path).map_err(|e| StageError::io(path, e))?;
        Ok(ShardWriter {
            path: path.to_path_buf(),
            w: SerializedFileWriter::new(f, schema, Arc::new(props()))
                .map_err(StageError::internal)?,
            pending: Vec::new(),
            pending_bytes: 0,
            rows: 0,
            bytes_est: 0,
            episodes: 0,
        })
    }

    fn push(&mut self, r: Row, cols: &Arc<EpisodeCols>) -> Result<(), StageError> {
        self.rows += 1;
        let bytes = (r.left.as_ref().map_or(0, Vec::len)
            + r.right.as_ref().map_or(0, Vec::len)
            + 8 * (r.state.len() + r.action.len())) as u64;
        self.bytes_est += bytes;
        self.pending_bytes += bytes;
        self.pending.push((r, cols.clone()));
        if self.pending.len() >= ROWS_PER_GROUP || self.pending_bytes >= GROUP_BYTES {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), StageError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let rows = std::mem::take(&mut self.pending);
        self.pending_bytes = 0;
        let strs = |f: &dyn Fn(&EpisodeCols) -> Option<&String>| -> (Vec<ByteArray>, Vec<i16>) {
            let mut v = Vec::new();
            let mut d = Vec::new();
            for (_, c) in &rows {
                match f(c) {
                    Some(s) => {
                        v.push(ByteArray::from(s.as_bytes().to_vec()));
                        d.push(1);
                    }
                    None => d.push(0),
                }
            }
            (v, d)
        };
        let bytes = |f: &dyn Fn(&Row) -> Option<&Vec<u8>>| -> (Vec<ByteArray>, Vec<i16>) {
            let mut v = Vec::new();
            let mut d = Vec::new();
            for (r, _) in &rows {
                match f(r) {
                    Some(b) => {
                        v.push(ByteArray::from(b.clone()));
                        d.push(1);
                    }
                    None => d.push(0),
                }
            }
            (v, d)
        };
        let cols: Vec<(Vec<ByteArray>, Vec<i16>)> = vec![
            strs(&|c| Some(&c.episode)),
            strs(&|c| Some(&c.embodiment)),
            strs(&|c| c.task.as_ref()),
            strs(&|c| c.description.as_ref()),
            strs(&|c| c.background.as_ref()),
            strs(&|c| c.object.as_ref()),
        ];
        let placement: Vec<i32> = rows.iter().filter_map(|(_, c)| c.placement).collect();
        let placement_def: Vec<i16> = rows
            .iter()
            .map(|(_, c)| c.placement.is_some() as i16)
            .collect();
        let split = strs(&|c| c.split.as_ref());
        let frame: Vec<i32> = rows.iter().map(|(r, _)| r.frame).collect();
        let t: Vec<i64> = rows.iter().map(|(r, _)| r.t_ns).collect();
        let mut state = ListCol::new();
        let mut action = ListCol::new();
        for (r, _) in &rows {
            state.push(Some(&r.state), false);
            action.push(Some(&r.action), false);
        }
        let left = bytes(&|r| r.left.as_ref());
        let right = bytes(&|r| r.right.as_ref());
        let order = strs(&|c| Some(&c.channel_order));
        let e = |x: parquet::errors::ParquetError| {
            StageError::internal(format!("{}: {x}", self.path.display()))
        };
        let mut g = self.w.next_row_group().map_err(e)?;
        let mut col = 0usize;
        while let Some(mut cw) = g.next_column().map_err(e)? {
            let opt = |d: &Vec<i16>, required: bool| if required { None } else { Some(d.clone()) };
            let res = match (col, cw.untyped()) {
                (0..=5, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    let (v, d) = &cols[col];
                    w.write_batch(v, opt(d, col < 2).as_deref(), None)
                        .map(|_| ())
                }
                (6, ColumnWriter::Int32ColumnWriter(w)) => w
                    .write_batch(&placement, Some(&placement_def), None)
                    .map(|_| ()),
                (7, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&split.0, Some(&split.1), None).map(|_| ())
                }
                (8, ColumnWriter::Int32ColumnWriter(w)) => {
                    w.write_batch(&frame, None, None).map(|_| ())
                }
                (9, ColumnWriter::Int64ColumnWriter(w)) => {
                    w.write_batch(&t, None, None).map(|_| ())
                }
                (10, w) => state.write(w),
                (11, w) => action.write(w),
                (12, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&left.0, Some(&left.1), None).map(|_| ())
                }
                (13, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&right.0, Some(&right.1), None).map(|_| ())
                }
                (14, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&order.0, None, None).map(|_| ())
                }
                _ => Err(parquet::errors::ParquetError::General(format!(
                    "unexpected column {col}"
                ))),
            };
            res.map_err(e)?;
            cw.close().map_err(e)?;
            col += 1;
        }
        g.close().map_err(e)?;
        Ok(())
    }

    fn finish(mut self) -> Result<(PathBuf, u64, u64), StageError> {
        self.flush()?;
        self.w.close().map_err(StageError::internal)?;
        Ok((self.path, self.rows, self.episodes))
    }
}

/// Images of one episode by row, read forward; a backward reference reopens the file.
struct Images {
    path: PathBuf,
    r: ImageReader,
    next: u32,
    last: Option<(u32, ImageRow)>,
}

impl Images {
    fn open(path: &Path) -> Result<Images, String> {
        Ok(Images {
            path: path.to_path_buf(),
            r: ImageReader::open(path).map_err(|e| e.to_string())?,
            next: 0,
            last: None,
        })
    }

    fn get(&mut self, row: u32) -> Result<&ImageRow, String> {
        if self.last.as_ref().is_none_or(|(i, _)| *i != row) {
            if row < self.next {
                self.r = ImageReader::open(&self.path).map_err(|e| e.to_string())?;
                self.next = 0;
            }
            loop {
                let img = self
                    .r
                    .next_row()
                    .map_err(|e| e.to_string())?
                    .ok_or_else(|| format!("image row {row} is past the end of the file"))?;
                self.next += 1;
                if self.next - 1 == row {
                    self.last = Some((row, img));
                    break;
                }
            }
        }
        Ok(&self.last.as_ref().expect("just set").1)
    }
}

#[derive(Default)]
struct Count {
    episodes: u64,
    frames: u64,
}

fn add(m: &mut BTreeMap<String, Count>, k: &str, frames: u64) {
    let c = m.entry(k.to_string()).or_default();
    c.episodes += 1;
    c.frames += frames;
}

fn counts_json(m: &BTreeMap<String, Count>) -> Value {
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

fn digest(path: &Path) -> Result<String, StageError> {
    let mut h = blake3::Hasher::new();
    let mut f = File::open(path).map_err(|e| StageError::io(path, e))?;
    std::io::copy(&mut f, &mut h).map_err(|e| StageError::io(path, e))?;
    Ok(h.finalize().to_hex().to_string())
}

/// `index.json`, written as it goes: the fixed fields, then `episodes` one compact entry
/// per line, then the fields known only at the end (`shards`, `counts`).
struct IndexWriter {
    path: std::path::PathBuf,
    w: std::io::BufWriter<std::fs::File>,
    episodes: u64,
}

impl IndexWriter {
    fn create(path: &std::path::Path, target_mb: f64) -> Result<IndexWriter, StageError> {
        let f = std::fs::File::create(path).map_err(|e| StageError::io(path, e))?;
        let mut w = IndexWriter {
            path: path.to_path_buf(),
            w: std::io::BufWriter::new(f),
            episodes: 0,
        };
        let head = json!({"schema": SCHEMA, "target_mb": target_mb, "columns": COLUMNS});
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

    fn episode(&mut self, e: &Value) -> Result<(), StageError> {
        let sep = if self.episodes == 0 { "\n" } else { ",\n" };
        self.put(sep)?;
        self.put(&e.to_string())?;
        self.episodes += 1;
        Ok(())
    }

    /// Close the array, append the fields of `tail` (an object) and the final brace.
    fn finish(mut self, tail: &Value) -> Result<u64, StageError> {
        use std::io::Write;
        self.put("\n]")?;
        for (k, v) in tail.as_object().into_iter().flatten() {
            let text = serde_json::to_string_pretty(v).map_err(StageError::internal)?;
            self.put(&format!(",\n{}: {text}", Value::from(k.as_str())))?;
        }
        self.put("\n}\n")?;
        self.w.flush().map_err(|e| StageError::io(&self.path, e))?;
        Ok(self.episodes)
    }
}

const COLUMNS: [&str; 15] = [
    "episode",
    "embodiment",
    "task",
    "description",
    "background",
    "object",
    "placement",
    "split",
    "frame",
    "t_ns",
    "state",
    "action",
    "left",
    "right",
    "channel_order",
];

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let target_mb = job.param_f64("target_mb")?;
    if !(target_mb.is_finite() && target_mb > 0.0) {
        return Err(StageError::internal(format!(
            "parameter `target_mb` must be > 0, got {target_mb}"
        )));
    }
    let target = (target_mb * 1e6) as u64;
    let dir = job.output_dir("shards")?;
    // Streamed: members arrive in id order; each episode's index entry is written to
    // `index.json` as soon as it is known, so memory holds one episode, one row group
    // and the per-shard lines, whatever the number of episodes.
    let inputs = job.collection("episodes")?;
    let mut shards: Vec<Value> = Vec::new();
    let p = dir.join("index.json");
    let mut index = IndexWriter::create(&p, target_mb)?;
    let (mut by_emb, mut by_task) = (BTreeMap::new(), BTreeMap::new());
    let mut by_label: BTreeMap<String, BTreeMap<String, Count>> = BTreeMap::new();
    let mut cur: Option<ShardWriter> = None;
    let close = |w: ShardWriter, shards: &mut Vec<Value>| -> Result<(), StageError> {
        let (path, rows, eps) = w.finish()?;
        let bytes = std::fs::metadata(&path)
            .map_err(|e| StageError::io(&path, e))?
            .len();
        shards.push(json!({
            "file": path.file_name().and_then(|n| n.to_str()),
            "rows": rows, "episodes": eps, "bytes": bytes, "blake3": digest(&path)?,
        }));
        Ok(())
    };
    for ep in inputs {
        let ep: EpisodeInput = ep?;
        let d = &ep.path;
        let meta: EpisodeMeta =
            hp_episode::read_meta(d).map_err(|e| StageError::bad_input(d, None, e.to_string()))?;
        let frames_path = d.join(hp_episode::FRAMES_FILE);
        let frames = hp_episode::read_frames(&frames_path)
            .map_err(|e| StageError::bad_input(&frames_path, None, e.to_string()))?;
        let images_path = d.join(hp_episode::IMAGES_FILE);
        let est = [&frames_path, &images_path]
            .iter()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum::<u64>();
        if cur
            .as_ref()
            .is_some_and(|w| w.rows > 0 && w.bytes_est + est > target)
        {
            close(cur.take().expect("open"), &mut shards)?;
        }
        let w = match &mut cur {
            Some(w) => w,
            None => {
                let p = dir.join(format!("shard-{:05}.parquet", shards.len()));
                cur.insert(ShardWriter::create(&p)?)
            }
        };
        let l = &meta.labels;
        let cols = Arc::new(EpisodeCols {
            episode: meta.id.clone(),
            embodiment: meta.embodiment.clone(),
            task: meta.task.clone().or_else(|| l.task.clone()),
            description: meta.description.clone().or_else(|| l.description.clone()),
            background: l.background.clone(),
            object: l.object.clone(),
            placement: l.placement.map(i32::from),
            split: l.split.clone(),
            channel_order: serde_json::to_value(meta.image_channel_order)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default(),
        });
        let mut images = if frames.iter().any(|f| f.image.is_some()) {
            Some(
                Images::open(&images_path)
                    .map_err(|e| StageError::bad_input(&images_path, None, e))?,
            )
        } else {
            None
        };
        let first_row = w.rows;
        for (i, f) in frames.iter().enumerate() {
            let (left, right) = match (f.image, images.as_mut()) {
                (Some(r), Some(im)) => {
                    let img = im
                        .get(r)
                        .map_err(|e| StageError::bad_input(&images_path, Some(i as u64), e))?;
                    (Some(img.left.clone()), img.right.clone())
                }
                _ => (None, None),
            };
            w.push(
                Row {
                    frame: i as i32,
                    t_ns: f.t_ns,
                    state: f.state.to_vec(),
                    action: f.action.to_vec(),
                    left,
                    right,
                },
                &cols,
            )?;
        }
        w.episodes += 1;
        let n = frames.len() as u64;
        add(&mut by_emb, &meta.embodiment, n);
        add(&mut by_task, cols.task.as_deref().unwrap_or("-"), n);
        for (k, v) in [
            ("background", l.background.clone()),
            ("object", l.object.clone()),
            ("placement", l.placement.map(|p| p.to_string())),
            ("split", l.split.clone()),
        ] {
            if let Some(v) = v {
                add(by_label.entry(k.into()).or_default(), &v, n);
            }
        }
        index.episode(&json!({
            "episode": meta.id, "shard": shards.len(), "first_row": first_row, "frames": n,
            "embodiment": meta.embodiment, "task": cols.task, "description": cols.description,
            "labels": meta.labels, "channel_order": cols.channel_order,
            "source_digests": meta.digests, "transforms": meta.transforms,
        }))?;
        report.count("frames", n);
    }
    if let Some(w) = cur.take() {
        close(w, &mut shards)?;
    }
    let episodes = index.finish(&json!({
        "shards": shards,
        "counts": {
            "embodiment": counts_json(&by_emb),
            "task": counts_json(&by_task),
            "label": by_label.iter().map(|(k, m)| (k.clone(), counts_json(m))).collect::<serde_json::Map<_, _>>(),
        },
    }))?;
    report.count("shards", shards.len() as u64);
    report.count("episodes", episodes);
    Ok(())
}
