//! The image table of a shard (`images-NNNNN.parquet`): each source image an episode's
//! frames reference, once, followed by its augmented variants. Frames point at the row of
//! variant 0 and count their variants (rows `image + 1 ..= image + variants`), so slowed
//! frames that repeat a source image and the variants cost no extra bytes in the frame
//! table.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hp_core::StageError;
use hp_episode::{ImageReader, ImageRow};
use parquet::basic::Compression;
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;

use crate::{GROUP_BYTES, SCHEMA};

const PARQUET_SCHEMA: &str = "
message hp_shard_images {
  REQUIRED BYTE_ARRAY episode (UTF8);
  REQUIRED INT32 source_image;
  REQUIRED INT32 variant;
  REQUIRED BYTE_ARRAY left;
  OPTIONAL BYTE_ARRAY right;
}";

pub const COLUMNS: [&str; 5] = ["episode", "source_image", "variant", "left", "right"];

/// Images per row group (about 2 MB of 320×240 stereo JPEG), or [`GROUP_BYTES`].
const ROWS_PER_GROUP: usize = 256;

pub struct ImageRowOut {
    pub source_image: i32,
    pub variant: i32,
    pub left: Vec<u8>,
    pub right: Option<Vec<u8>>,
}

pub struct ImageTable {
    path: PathBuf,
    w: SerializedFileWriter<File>,
    pending: Vec<(Arc<str>, ImageRowOut)>,
    pending_bytes: u64,
    pub rows: u64,
    pub bytes: u64,
}

impl ImageTable {
    pub fn create(path: &Path) -> Result<ImageTable, StageError> {
        let schema = Arc::new(parse_message_type(PARQUET_SCHEMA).map_err(StageError::from_error)?);
        let props = WriterProperties::builder()
            .set_created_by("hp shard (parquet-rs)".into())
            .set_key_value_metadata(Some(vec![KeyValue::new(
                "hp.schema".to_string(),
                SCHEMA.to_string(),
            )]))
            // JPEG does not compress; a JPEG's min and max are whole images.
            .set_compression(Compression::UNCOMPRESSED)
            .set_dictionary_enabled(false)
            .set_statistics_enabled(EnabledStatistics::None)
            .build();
        let f = File::create(path).map_err(|e| StageError::io(path, e))?;
        Ok(ImageTable {
            path: path.to_path_buf(),
            w: SerializedFileWriter::new(f, schema, Arc::new(props))
                .map_err(StageError::from_error)?,
            pending: Vec::new(),
            pending_bytes: 0,
            rows: 0,
            bytes: 0,
        })
    }

    /// Append a row; returns its row number in the table.
    pub fn push(&mut self, episode: &Arc<str>, r: ImageRowOut) -> Result<u64, StageError> {
        let n = (r.left.len() + r.right.as_ref().map_or(0, Vec::len)) as u64;
        self.bytes += n;
        self.pending_bytes += n;
        self.pending.push((episode.clone(), r));
        self.rows += 1;
        if self.pending.len() >= ROWS_PER_GROUP || self.pending_bytes >= GROUP_BYTES {
            self.flush()?;
        }
        Ok(self.rows - 1)
    }

    fn flush(&mut self) -> Result<(), StageError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let rows = std::mem::take(&mut self.pending);
        self.pending_bytes = 0;
        let episode: Vec<ByteArray> = rows
            .iter()
            .map(|(e, _)| ByteArray::from(e.as_bytes().to_vec()))
            .collect();
        let source: Vec<i32> = rows.iter().map(|(_, r)| r.source_image).collect();
        let variant: Vec<i32> = rows.iter().map(|(_, r)| r.variant).collect();
        let (rows_vec, right_def): (Vec<&ImageRowOut>, Vec<i16>) = rows
            .iter()
            .map(|(_, r)| (r, i16::from(r.right.is_some())))
            .unzip();
        let left: Vec<ByteArray> = rows_vec
            .iter()
            .map(|r| ByteArray::from(r.left.clone()))
            .collect();
        let right: Vec<ByteArray> = rows_vec
            .iter()
            .filter_map(|r| r.right.clone().map(ByteArray::from))
            .collect();
        let path = self.path.clone();
        let e = |x: parquet::errors::ParquetError| StageError::context(path.display(), x);
        let mut g = self.w.next_row_group().map_err(e)?;
        let mut col = 0usize;
        while let Some(mut cw) = g.next_column().map_err(e)? {
            let res = match (col, cw.untyped()) {
                (0, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&episode, None, None).map(|_| ())
                }
                (1, ColumnWriter::Int32ColumnWriter(w)) => {
                    w.write_batch(&source, None, None).map(|_| ())
                }
                (2, ColumnWriter::Int32ColumnWriter(w)) => {
                    w.write_batch(&variant, None, None).map(|_| ())
                }
                (3, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&left, None, None).map(|_| ())
                }
                (4, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&right, Some(&right_def), None).map(|_| ())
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

    pub fn finish(mut self) -> Result<(PathBuf, u64), StageError> {
        self.flush()?;
        self.w.close().map_err(StageError::from_error)?;
        Ok((self.path, self.rows))
    }
}

/// An episode's `images.parquet`, read forward by row (the rows asked for ascend).
pub struct Source {
    r: ImageReader,
    next: u32,
}

impl Source {
    pub fn open(path: &Path) -> Result<Source, String> {
        Ok(Source {
            r: ImageReader::open(path).map_err(|e| e.to_string())?,
            next: 0,
        })
    }

    pub fn get(&mut self, row: u32) -> Result<ImageRow, String> {
        if row < self.next {
            return Err(format!("image row {row} asked for after row {}", self.next));
        }
        loop {
            let img = self
                .r
                .next_row()
                .map_err(|e| e.to_string())?
                .ok_or_else(|| format!("image row {row} is past the end of the file"))?;
            self.next += 1;
            if self.next - 1 == row {
                return Ok(img);
            }
        }
    }
}

/// An episode's augmentation variants (`augment.parquet`), read forward; rows come in
/// (image, variant) order.
pub struct Variants {
    r: hp_augment::table::Reader,
    buf: std::collections::VecDeque<hp_augment::table::Row>,
    done: bool,
}

impl Variants {
    pub fn open(path: &Path) -> Result<Variants, String> {
        Ok(Variants {
            r: hp_augment::table::Reader::open(path)?,
            buf: Default::default(),
            done: false,
        })
    }

    fn peek(&mut self) -> Result<Option<&hp_augment::table::Row>, String> {
        while self.buf.is_empty() && !self.done {
            match self.r.next_group()? {
                Some(rows) => self.buf.extend(rows),
                None => self.done = true,
            }
        }
        Ok(self.buf.front())
    }

    /// Every variant of source image `image` (skipping those of earlier images).
    pub fn of(&mut self, image: i32) -> Result<Vec<hp_augment::table::Row>, String> {
        let mut out = Vec::new();
        while let Some(r) = self.peek()? {
            if r.image < image {
                self.buf.pop_front();
            } else if r.image == image {
                out.push(self.buf.pop_front().expect("peeked"));
            } else {
                break;
            }
        }
        Ok(out)
    }
}
