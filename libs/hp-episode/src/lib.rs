//! The canonical episode (`hp.episode/1`, `schemas/hp.episode.v1.md`): one folder with
//!
//! - `episode.json`: the sidecar (embodiment, task, language, labels, provenance, the
//!   image channel order, repairs, digests of the two Parquet files);
//! - `frames.parquet`: one row per frame: `t_ns`, the 54-D `state` and `action`, the raw
//!   `joint_pos` (robots), `image` (a row of `images.parquet`, or null) and, for lossless
//!   PH2D round trips, the 35 values of the authors' 128-D vector that the 54-D space
//!   does not hold (`state_hat_extras`, `action_hat_extras`; null when all zero);
//! - `images.parquet`: one row per source image: `t_ns`, `left` and `right` (JPEG bytes
//!   exactly as the source had them; `right` null for mono).
//!
//! The files are plain Parquet (3-level LIST, zstd) that pyarrow, polars and pandas read
//! without this crate. Writing is deterministic: fixed `created_by`, no timestamps.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hp_core::Labels;
use hp_core::layout::DIM;
use parquet::basic::{Compression, ZstdLevel};
use parquet::column::reader::ColumnReader;
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;
use serde::{Deserialize, Serialize};

pub mod jpeg;

pub const SCHEMA: &str = "hp.episode/1";
pub const META_FILE: &str = "episode.json";
pub const FRAMES_FILE: &str = "frames.parquet";
pub const IMAGES_FILE: &str = "images.parquet";
/// Values of the 128-D vector outside the 54-D space: head position (3), left and right
/// keypoint 0 (3 + 3), the 26 qpos slots.
pub const HAT_EXTRAS_DIM: usize = 35;

#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Format { path: PathBuf, reason: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> EpisodeError + '_ {
    move |source| EpisodeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn fmt_err(path: &Path, reason: impl std::fmt::Display) -> EpisodeError {
    EpisodeError::Format {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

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

#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub t_ns: i64,
    pub state: [f64; DIM],
    pub action: [f64; DIM],
    pub joint_pos: Option<Vec<f64>>,
    /// Row of `images.parquet`.
    pub image: Option<u32>,
    pub state_hat_extras: Option<[f64; HAT_EXTRAS_DIM]>,
    pub action_hat_extras: Option<[f64; HAT_EXTRAS_DIM]>,
    /// Human captures: the 25 WebXR landmarks of each hand (left then right, 25 × xyz
    /// each, [`HAND_KEYPOINTS_DIM`] values) in that hand's base frame, metres; the
    /// action's frame. `None` where the source has no landmarks (PH2D, robots).
    pub hand_keypoints: Option<Vec<f64>>,
}

/// Values of `hand_keypoints`: 2 hands × 25 landmarks × 3.
pub const HAND_KEYPOINTS_DIM: usize = 150;

#[derive(Clone, Debug, PartialEq)]
pub struct ImageRow {
    pub t_ns: i64,
    pub left: Vec<u8>,
    pub right: Option<Vec<u8>>,
}

const FRAMES_SCHEMA: &str = "
message hp_episode_frames {
  REQUIRED INT64 t_ns;
  REQUIRED group state (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  REQUIRED group action (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL group joint_pos (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL INT32 image;
  OPTIONAL group state_hat_extras (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL group action_hat_extras (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  OPTIONAL group hand_keypoints (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
}";

const IMAGES_SCHEMA: &str = "
message hp_episode_images {
  REQUIRED INT64 t_ns;
  REQUIRED BYTE_ARRAY left;
  OPTIONAL BYTE_ARRAY right;
}";

/// Images per row group: bounds the memory of writing and reading.
const IMAGES_PER_GROUP: usize = 64;

fn props(images: bool) -> Arc<WriterProperties> {
    let b = WriterProperties::builder()
        .set_created_by("hp-episode (parquet-rs)".into())
        .set_key_value_metadata(Some(vec![KeyValue::new(
            "hp.schema".to_string(),
            SCHEMA.to_string(),
        )]))
        .set_statistics_enabled(EnabledStatistics::Chunk);
    let b = if images {
        // JPEG does not compress further; keep the bytes as they are.
        b.set_compression(Compression::UNCOMPRESSED)
            .set_dictionary_enabled(false)
    } else {
        b.set_compression(Compression::ZSTD(
            ZstdLevel::try_new(3).expect("valid level"),
        ))
    };
    Arc::new(b.build())
}

/// Levels of a `LIST<DOUBLE>` column being written: values, definition and repetition
/// levels (3-level LIST, as pyarrow writes it). Shared with other Parquet writers.
pub struct ListCol {
    values: Vec<f64>,
    def: Vec<i16>,
    rep: Vec<i16>,
}

impl Default for ListCol {
    fn default() -> Self {
        Self::new()
    }
}

impl ListCol {
    pub fn new() -> Self {
        ListCol {
            values: Vec::new(),
            def: Vec::new(),
            rep: Vec::new(),
        }
    }

    /// `optional`: the list itself may be null (max definition level 2, else 1).
    pub fn push(&mut self, v: Option<&[f64]>, optional: bool) {
        let present = if optional { 2 } else { 1 };
        match v {
            None => {
                self.def.push(0);
                self.rep.push(0);
            }
            Some([]) => {
                self.def.push(present - 1);
                self.rep.push(0);
            }
            Some(xs) => {
                for (i, x) in xs.iter().enumerate() {
                    self.values.push(*x);
                    self.def.push(present);
                    self.rep.push(if i == 0 { 0 } else { 1 });
                }
            }
        }
    }

    pub fn write(&self, w: &mut ColumnWriter<'_>) -> parquet::errors::Result<()> {
        match w {
            ColumnWriter::DoubleColumnWriter(w) => {
                w.write_batch(&self.values, Some(&self.def), Some(&self.rep))?;
                Ok(())
            }
            _ => Err(parquet::errors::ParquetError::General(
                "list column is not DOUBLE".into(),
            )),
        }
    }
}

/// Write `frames.parquet`.
pub fn write_frames(path: &Path, frames: &[Frame]) -> Result<(), EpisodeError> {
    let e = |x: parquet::errors::ParquetError| fmt_err(path, x);
    let schema = Arc::new(parse_message_type(FRAMES_SCHEMA).map_err(e)?);
    let file = File::create(path).map_err(io_err(path))?;
    let mut w = SerializedFileWriter::new(file, schema, props(false)).map_err(e)?;
    let mut g = w.next_row_group().map_err(e)?;
    let t: Vec<i64> = frames.iter().map(|f| f.t_ns).collect();
    let mut state = ListCol::new();
    let mut action = ListCol::new();
    let mut joints = ListCol::new();
    let mut sx = ListCol::new();
    let mut ax = ListCol::new();
    let mut kp = ListCol::new();
    let mut img = Vec::new();
    let mut img_def = Vec::new();
    for f in frames {
        state.push(Some(&f.state), false);
        action.push(Some(&f.action), false);
        joints.push(f.joint_pos.as_deref(), true);
        sx.push(f.state_hat_extras.as_ref().map(|a| &a[..]), true);
        ax.push(f.action_hat_extras.as_ref().map(|a| &a[..]), true);
        kp.push(f.hand_keypoints.as_deref(), true);
        match f.image {
            Some(i) => {
                img.push(i as i32);
                img_def.push(1);
            }
            None => img_def.push(0),
        }
    }
    let mut col = 0;
    while let Some(mut c) = g.next_column().map_err(e)? {
        let r = match (col, c.untyped()) {
            (0, ColumnWriter::Int64ColumnWriter(w)) => w.write_batch(&t, None, None).map(|_| ()),
            (1, w) => state.write(w),
            (2, w) => action.write(w),
            (3, w) => joints.write(w),
            (4, ColumnWriter::Int32ColumnWriter(w)) => {
                w.write_batch(&img, Some(&img_def), None).map(|_| ())
            }
            (5, w) => sx.write(w),
            (6, w) => ax.write(w),
            (7, w) => kp.write(w),
            _ => Err(parquet::errors::ParquetError::General(format!(
                "unexpected column {col}"
            ))),
        };
        r.map_err(e)?;
        c.close().map_err(e)?;
        col += 1;
    }
    g.close().map_err(e)?;
    w.close().map_err(e)?;
    Ok(())
}

/// Streams `images.parquet`, a row group at a time.
pub struct ImageWriter {
    path: PathBuf,
    w: SerializedFileWriter<File>,
    pending: Vec<ImageRow>,
    pub count: u64,
}

impl ImageWriter {
    pub fn create(path: &Path) -> Result<ImageWriter, EpisodeError> {
        let e = |x: parquet::errors::ParquetError| fmt_err(path, x);
        let schema = Arc::new(parse_message_type(IMAGES_SCHEMA).map_err(e)?);
        let file = File::create(path).map_err(io_err(path))?;
        Ok(ImageWriter {
            path: path.to_path_buf(),
            w: SerializedFileWriter::new(file, schema, props(true)).map_err(e)?,
            pending: Vec::new(),
            count: 0,
        })
    }

    /// Append one image row; returns its row number.
    pub fn push(&mut self, row: ImageRow) -> Result<u32, EpisodeError> {
        let n = self.count as u32;
        self.pending.push(row);
        self.count += 1;
        if self.pending.len() >= IMAGES_PER_GROUP {
            self.flush()?;
        }
        Ok(n)
    }

    fn flush(&mut self) -> Result<(), EpisodeError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let path = self.path.clone();
        let e = |x: parquet::errors::ParquetError| fmt_err(&path, x);
        let rows = std::mem::take(&mut self.pending);
        let t: Vec<i64> = rows.iter().map(|r| r.t_ns).collect();
        let left: Vec<ByteArray> = rows
            .iter()
            .map(|r| ByteArray::from(r.left.clone()))
            .collect();
        let right: Vec<ByteArray> = rows
            .iter()
            .filter_map(|r| r.right.clone().map(ByteArray::from))
            .collect();
        let right_def: Vec<i16> = rows.iter().map(|r| r.right.is_some() as i16).collect();
        let mut g = self.w.next_row_group().map_err(e)?;
        let mut col = 0;
        while let Some(mut c) = g.next_column().map_err(e)? {
            let r = match (col, c.untyped()) {
                (0, ColumnWriter::Int64ColumnWriter(w)) => w.write_batch(&t, None, None),
                (1, ColumnWriter::ByteArrayColumnWriter(w)) => w.write_batch(&left, None, None),
                (2, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&right, Some(&right_def), None)
                }
                _ => Err(parquet::errors::ParquetError::General(format!(
                    "unexpected column {col}"
                ))),
            };
            r.map_err(e)?;
            c.close().map_err(e)?;
            col += 1;
        }
        g.close().map_err(e)?;
        Ok(())
    }

    pub fn finish(mut self) -> Result<u64, EpisodeError> {
        self.flush()?;
        let path = self.path.clone();
        self.w.close().map_err(|x| fmt_err(&path, x))?;
        Ok(self.count)
    }
}

fn open_reader(path: &Path) -> Result<SerializedFileReader<File>, EpisodeError> {
    let file = File::open(path).map_err(io_err(path))?;
    let r = SerializedFileReader::new(file).map_err(|e| fmt_err(path, e))?;
    let kv = r.metadata().file_metadata().key_value_metadata();
    let schema = kv
        .and_then(|kv| kv.iter().find(|k| k.key == "hp.schema"))
        .and_then(|k| k.value.clone());
    match schema {
        Some(s) => {
            hp_core::schema::check_compatible(SCHEMA, &s).map_err(|e| fmt_err(path, e))?;
        }
        None => {
            return Err(fmt_err(
                path,
                "no `hp.schema` key: not a canonical episode file",
            ));
        }
    }
    Ok(r)
}

/// Read a whole list<double> column of one row group into per-row vectors.
fn read_list(
    path: &Path,
    col: ColumnReader,
    rows: usize,
    optional: bool,
) -> Result<Vec<Option<Vec<f64>>>, EpisodeError> {
    let ColumnReader::DoubleColumnReader(mut r) = col else {
        return Err(fmt_err(path, "a list column is not DOUBLE"));
    };
    let mut values = Vec::new();
    let mut def = Vec::new();
    let mut rep = Vec::new();
    let (recs, _, _) = r
        .read_records(rows, Some(&mut def), Some(&mut rep), &mut values)
        .map_err(|e| fmt_err(path, e))?;
    if recs != rows {
        return Err(fmt_err(
            path,
            format!("list column has {recs} rows, expected {rows}"),
        ));
    }
    let present = if optional { 2 } else { 1 };
    let mut out: Vec<Option<Vec<f64>>> = Vec::with_capacity(rows);
    let mut vi = 0;
    for (d, r) in def.iter().zip(&rep) {
        if *r == 0 {
            out.push(if *d == 0 && optional {
                None
            } else {
                Some(Vec::new())
            });
        }
        if *d == present {
            let last = out
                .last_mut()
                .and_then(|o| o.as_mut())
                .ok_or_else(|| fmt_err(path, "bad levels"))?;
            last.push(
                *values
                    .get(vi)
                    .ok_or_else(|| fmt_err(path, "levels past values"))?,
            );
            vi += 1;
        }
    }
    Ok(out)
}

fn fixed<const N: usize>(
    path: &Path,
    what: &str,
    row: usize,
    v: Vec<f64>,
) -> Result<[f64; N], EpisodeError> {
    let n = v.len();
    v.try_into().map_err(|_| {
        fmt_err(
            path,
            format!("frame {row}: `{what}` has {n} values, expected {N}"),
        )
    })
}

/// Read `frames.parquet`.
pub fn read_frames(path: &Path) -> Result<Vec<Frame>, EpisodeError> {
    let r = open_reader(path)?;
    let mut out = Vec::new();
    for g in 0..r.num_row_groups() {
        let rg = r.get_row_group(g).map_err(|e| fmt_err(path, e))?;
        let rows = rg.metadata().num_rows() as usize;
        let e = |x: parquet::errors::ParquetError| fmt_err(path, x);
        let ColumnReader::Int64ColumnReader(mut tr) = rg.get_column_reader(0).map_err(e)? else {
            return Err(fmt_err(path, "t_ns is not INT64"));
        };
        let mut t = Vec::new();
        tr.read_records(rows, None, None, &mut t).map_err(e)?;
        let state = read_list(path, rg.get_column_reader(1).map_err(e)?, rows, false)?;
        let action = read_list(path, rg.get_column_reader(2).map_err(e)?, rows, false)?;
        let joints = read_list(path, rg.get_column_reader(3).map_err(e)?, rows, true)?;
        let ColumnReader::Int32ColumnReader(mut ir) = rg.get_column_reader(4).map_err(e)? else {
            return Err(fmt_err(path, "image is not INT32"));
        };
        let (mut img, mut img_def) = (Vec::new(), Vec::new());
        ir.read_records(rows, Some(&mut img_def), None, &mut img)
            .map_err(e)?;
        let sx = read_list(path, rg.get_column_reader(5).map_err(e)?, rows, true)?;
        let ax = read_list(path, rg.get_column_reader(6).map_err(e)?, rows, true)?;
        // Files written before `hand_keypoints` existed have seven columns.
        let kp = if rg.num_columns() > 7 {
            read_list(path, rg.get_column_reader(7).map_err(e)?, rows, true)?
        } else {
            vec![None; rows]
        };
        if t.len() != rows || img_def.len() != rows {
            return Err(fmt_err(path, "columns of different lengths"));
        }
        let mut ii = 0;
        let base = out.len();
        for i in 0..rows {
            let image = if img_def[i] == 1 {
                ii += 1;
                let v = *img
                    .get(ii - 1)
                    .ok_or_else(|| fmt_err(path, "image column has fewer values than levels"))?;
                Some(
                    u32::try_from(v)
                        .map_err(|_| fmt_err(path, format!("frame {i}: negative image row {v}")))?,
                )
            } else {
                None
            };
            let row = base + i;
            out.push(Frame {
                t_ns: t[i],
                state: fixed(path, "state", row, state[i].clone().unwrap_or_default())?,
                action: fixed(path, "action", row, action[i].clone().unwrap_or_default())?,
                joint_pos: joints[i].clone(),
                image,
                state_hat_extras: sx[i]
                    .clone()
                    .map(|v| fixed(path, "state_hat_extras", row, v))
                    .transpose()?,
                action_hat_extras: ax[i]
                    .clone()
                    .map(|v| fixed(path, "action_hat_extras", row, v))
                    .transpose()?,
                hand_keypoints: match kp[i].clone() {
                    Some(v) if v.len() != HAND_KEYPOINTS_DIM => {
                        return Err(fmt_err(
                            path,
                            format!(
                                "frame {row}: `hand_keypoints` has {} values, expected {HAND_KEYPOINTS_DIM}",
                                v.len()
                            ),
                        ));
                    }
                    v => v,
                },
            });
        }
    }
    Ok(out)
}

/// Reads `images.parquet` a row group at a time.
pub struct ImageReader {
    path: PathBuf,
    r: SerializedFileReader<File>,
    group: usize,
    buf: std::collections::VecDeque<ImageRow>,
}

impl ImageReader {
    pub fn open(path: &Path) -> Result<ImageReader, EpisodeError> {
        Ok(ImageReader {
            path: path.to_path_buf(),
            r: open_reader(path)?,
            group: 0,
            buf: Default::default(),
        })
    }

    pub fn len(&self) -> u64 {
        self.r.metadata().file_metadata().num_rows() as u64
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn load(&mut self) -> Result<bool, EpisodeError> {
        if self.group >= self.r.num_row_groups() {
            return Ok(false);
        }
        let path = self.path.clone();
        let e = |x: parquet::errors::ParquetError| fmt_err(&path, x);
        let rg = self.r.get_row_group(self.group).map_err(e)?;
        self.group += 1;
        let rows = rg.metadata().num_rows() as usize;
        let ColumnReader::Int64ColumnReader(mut tr) = rg.get_column_reader(0).map_err(e)? else {
            return Err(fmt_err(&path, "t_ns is not INT64"));
        };
        let mut t = Vec::new();
        tr.read_records(rows, None, None, &mut t).map_err(e)?;
        let ColumnReader::ByteArrayColumnReader(mut lr) = rg.get_column_reader(1).map_err(e)?
        else {
            return Err(fmt_err(&path, "left is not BYTE_ARRAY"));
        };
        let mut left = Vec::new();
        lr.read_records(rows, None, None, &mut left).map_err(e)?;
        let ColumnReader::ByteArrayColumnReader(mut rr) = rg.get_column_reader(2).map_err(e)?
        else {
            return Err(fmt_err(&path, "right is not BYTE_ARRAY"));
        };
        let (mut right, mut rdef) = (Vec::new(), Vec::new());
        rr.read_records(rows, Some(&mut rdef), None, &mut right)
            .map_err(e)?;
        if t.len() != rows || left.len() != rows || rdef.len() != rows {
            return Err(fmt_err(&path, "columns of different lengths"));
        }
        let mut ri = right.into_iter();
        for i in 0..rows {
            let r = if rdef[i] == 1 {
                ri.next().map(|b| b.data().to_vec())
            } else {
                None
            };
            self.buf.push_back(ImageRow {
                t_ns: t[i],
                left: left[i].data().to_vec(),
                right: r,
            });
        }
        Ok(true)
    }

    pub fn next_row(&mut self) -> Result<Option<ImageRow>, EpisodeError> {
        while self.buf.is_empty() {
            if !self.load()? {
                return Ok(None);
            }
        }
        Ok(self.buf.pop_front())
    }
}

/// The authors' 128-D vector from a 54-D one and its 35 extras (`None` = all zero).
pub fn hat128(
    u: &[f64; DIM],
    extras: Option<&[f64; HAT_EXTRAS_DIM]>,
) -> [f64; hp_core::layout::HAT_DIM] {
    let mut e = hp_core::layout::HatExtras::<f64>::default();
    if let Some(x) = extras {
        e.head_pos.copy_from_slice(&x[0..3]);
        e.left_keypoint0.copy_from_slice(&x[3..6]);
        e.right_keypoint0.copy_from_slice(&x[6..9]);
        e.qpos.copy_from_slice(&x[9..35]);
    }
    hp_core::layout::to_hat128(u, &e).expect("54 values")
}

/// Width and height from a JPEG's headers (`jpeg-decoder`'s `read_info`: markers up to
/// the first scan, no pixel decoding). `None` for anything it cannot read.
pub fn jpeg_size(b: &[u8]) -> Option<(u32, u32)> {
    let mut d = jpeg_decoder::Decoder::new(b);
    d.read_info().ok()?;
    let info = d.info()?;
    (info.width > 0 && info.height > 0).then_some((u32::from(info.width), u32::from(info.height)))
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

/// Write a whole episode into `dir`: frames, (already written) images, and the sidecar
/// with the digests of both files. Call after the image writer has finished.
pub fn finish_episode(
    dir: &Path,
    mut meta: EpisodeMeta,
    frames: &[Frame],
) -> Result<EpisodeMeta, EpisodeError> {
    let fp = dir.join(FRAMES_FILE);
    write_frames(&fp, frames)?;
    let ip = dir.join(IMAGES_FILE);
    if !ip.exists() {
        ImageWriter::create(&ip)?.finish()?;
    }
    meta.frames = frames.len() as u64;
    for (name, p) in [(FRAMES_FILE, &fp), (IMAGES_FILE, &ip)] {
        let d = hp_core::digest::hash_file_bytes(p).map_err(io_err(p))?;
        meta.digests.insert(name.to_string(), d.1.to_string());
    }
    let path = dir.join(META_FILE);
    let text = serde_json::to_string_pretty(&meta).map_err(|e| fmt_err(&path, e))?;
    std::fs::write(&path, text + "\n").map_err(io_err(&path))?;
    Ok(meta)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("hp-episode-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn frames(n: usize) -> Vec<Frame> {
        (0..n)
            .map(|i| {
                let mut state = [0.0; DIM];
                let mut action = [0.0; DIM];
                for k in 0..DIM {
                    state[k] = (i * DIM + k) as f64 * 0.001 - 0.3;
                    action[k] = f64::from_bits(0x3ff0_0000_0000_0001 + (i * k) as u64);
                }
                let mut extras = [0.0; HAT_EXTRAS_DIM];
                extras[4] = 1e-7 * i as f64;
                Frame {
                    t_ns: i as i64 * 33_333_333,
                    state,
                    action,
                    joint_pos: (i % 3 != 0).then(|| vec![i as f64; 26]),
                    image: (i % 2 == 0).then_some((i / 2) as u32),
                    state_hat_extras: (i % 4 == 1).then_some(extras),
                    action_hat_extras: None,
                    hand_keypoints: None,
                }
            })
            .collect()
    }

    #[test]
    fn frames_and_images_round_trip_bit_for_bit() {
        let d = tmp("rt");
        let fs = frames(150);
        let mut w = ImageWriter::create(&d.join(IMAGES_FILE)).unwrap();
        let rows: Vec<ImageRow> = (0..150)
            .map(|i| ImageRow {
                t_ns: i * 10,
                left: vec![0xff, 0xd8, i as u8, 0xff, 0xd9],
                right: (i % 5 != 0).then(|| vec![i as u8; (i % 7) as usize]),
            })
            .collect();
        for r in &rows {
            w.push(r.clone()).unwrap();
        }
        assert_eq!(w.finish().unwrap(), 150);
        let meta = EpisodeMeta::new("ep", "human", Source::default());
        let meta = finish_episode(&d, meta, &fs).unwrap();
        assert_eq!(meta.frames, 150);
        assert_eq!(read_frames(&d.join(FRAMES_FILE)).unwrap(), fs);
        let mut r = ImageReader::open(&d.join(IMAGES_FILE)).unwrap();
        assert_eq!(r.len(), 150);
        let mut back = Vec::new();
        while let Some(row) = r.next_row().unwrap() {
            back.push(row);
        }
        assert_eq!(back, rows);
        assert_eq!(read_meta(&d).unwrap(), meta);
    }

    #[test]
    fn writing_twice_gives_identical_bytes() {
        let (a, b) = (tmp("det-a"), tmp("det-b"));
        for d in [&a, &b] {
            finish_episode(
                d,
                EpisodeMeta::new("ep", "h1_2_inspire", Source::default()),
                &frames(20),
            )
            .unwrap();
        }
        for f in [FRAMES_FILE, IMAGES_FILE, META_FILE] {
            assert_eq!(
                std::fs::read(a.join(f)).unwrap(),
                std::fs::read(b.join(f)).unwrap(),
                "{f}"
            );
        }
    }

    #[test]
    fn foreign_parquet_and_newer_schemas_are_rejected() {
        let d = tmp("foreign");
        let p = d.join("x.parquet");
        let schema = Arc::new(parse_message_type("message m { REQUIRED INT64 a; }").unwrap());
        let w = SerializedFileWriter::new(File::create(&p).unwrap(), schema, Default::default())
            .unwrap();
        w.close().unwrap();
        let e = read_frames(&p).unwrap_err().to_string();
        assert!(e.contains("not a canonical episode"), "{e}");
        let mut m = EpisodeMeta::new("ep", "human", Source::default());
        m.schema = "hp.episode/2".into();
        std::fs::write(d.join(META_FILE), serde_json::to_string(&m).unwrap()).unwrap();
        let e = read_meta(&d).unwrap_err().to_string();
        assert!(e.contains("hp.episode/2"), "{e}");
    }
}
