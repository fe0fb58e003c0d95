//! The frame table of a shard (`shard-NNNNN.parquet`): one row per frame of many
//! episodes, with the raw and the normalized vectors and a reference into the shard's
//! image table.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hp_core::StageError;
use hp_episode::ListCol;
use parquet::basic::{Compression, ZstdLevel};
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;
use parquet::schema::types::ColumnPath;

use crate::{GROUP_BYTES, SCHEMA};

/// A row group closes at this many rows or [`GROUP_BYTES`], whichever comes first.
const ROWS_PER_GROUP: usize = 4096;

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
  OPTIONAL group state_norm (LIST) { REPEATED group list { REQUIRED FLOAT element; } }
  OPTIONAL group action_norm (LIST) { REPEATED group list { REQUIRED FLOAT element; } }
  OPTIONAL INT32 image;
  REQUIRED INT32 variants;
  REQUIRED BYTE_ARRAY channel_order (UTF8);
}";

pub const COLUMNS: [&str; 17] = [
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
    "state_norm",
    "action_norm",
    "image",
    "variants",
    "channel_order",
];

/// One frame row, pending in the current row group.
pub struct Row {
    pub frame: i32,
    pub t_ns: i64,
    pub state: Vec<f64>,
    pub action: Vec<f64>,
    pub state_norm: Option<Vec<f32>>,
    pub action_norm: Option<Vec<f32>>,
    /// Row of the shard's image table (variant 0), and how many variants follow it.
    pub image: Option<i32>,
    pub variants: i32,
}

/// The per-episode strings every row of the episode repeats.
#[derive(Clone)]
pub struct EpisodeCols {
    pub episode: String,
    pub embodiment: String,
    pub task: Option<String>,
    pub description: Option<String>,
    pub background: Option<String>,
    pub object: Option<String>,
    pub placement: Option<i32>,
    pub split: Option<String>,
    pub channel_order: String,
}

pub struct ShardWriter {
    path: PathBuf,
    w: SerializedFileWriter<File>,
    pending: Vec<(Row, Arc<EpisodeCols>)>,
    pending_bytes: u64,
    pub rows: u64,
    pub bytes_est: u64,
    pub episodes: u64,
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
    // The normalized lists are floats: dictionaries do not help them.
    for c in ["state_norm", "action_norm"] {
        b = b.set_column_dictionary_enabled(
            ColumnPath::from(vec![c.into(), "list".into(), "element".into()]),
            false,
        );
    }
    b.build()
}

impl ShardWriter {
    pub fn create(path: &Path) -> Result<ShardWriter, StageError> {
        let schema = Arc::new(parse_message_type(PARQUET_SCHEMA).map_err(StageError::from_error)?);
        let f = File::create(path).map_err(|e| StageError::io(path, e))?;
        Ok(ShardWriter {
            path: path.to_path_buf(),
            w: SerializedFileWriter::new(f, schema, Arc::new(props()))
                .map_err(StageError::from_error)?,
            pending: Vec::new(),
            pending_bytes: 0,
            rows: 0,
            bytes_est: 0,
            episodes: 0,
        })
    }

    pub fn push(&mut self, r: Row, cols: &Arc<EpisodeCols>) -> Result<(), StageError> {
        self.rows += 1;
        let bytes = (8 * (r.state.len() + r.action.len())
            + 4 * (r.state_norm.as_ref().map_or(0, Vec::len)
                + r.action_norm.as_ref().map_or(0, Vec::len))
            + 8) as u64;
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
        let mut state_norm = ListCol::<f32>::new();
        let mut action_norm = ListCol::<f32>::new();
        for (r, _) in &rows {
            state_norm.push(r.state_norm.as_deref(), true);
            action_norm.push(r.action_norm.as_deref(), true);
        }
        let image: Vec<i32> = rows.iter().filter_map(|(r, _)| r.image).collect();
        let image_def: Vec<i16> = rows.iter().map(|(r, _)| r.image.is_some() as i16).collect();
        let variants: Vec<i32> = rows.iter().map(|(r, _)| r.variants).collect();
        let order = strs(&|c| Some(&c.channel_order));
        let path = self.path.clone();
        let e = |x: parquet::errors::ParquetError| StageError::context(path.display(), x);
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
                (12, w) => state_norm.write(w),
                (13, w) => action_norm.write(w),
                (14, ColumnWriter::Int32ColumnWriter(w)) => {
                    w.write_batch(&image, Some(&image_def), None).map(|_| ())
                }
                (15, ColumnWriter::Int32ColumnWriter(w)) => {
                    w.write_batch(&variants, None, None).map(|_| ())
                }
                (16, ColumnWriter::ByteArrayColumnWriter(w)) => {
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

    pub fn finish(mut self) -> Result<(PathBuf, u64, u64), StageError> {
        self.flush()?;
        self.w.close().map_err(StageError::from_error)?;
        Ok((self.path, self.rows, self.episodes))
    }
}
