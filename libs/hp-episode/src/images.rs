//! `images.parquet`: one row per source image, JPEG bytes exactly as the source had
//! them, written and read a row group at a time.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::column::reader::ColumnReader;
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;

use crate::columns::{open_reader, props};
use crate::{EpisodeError, fmt_err, io_err};

#[derive(Clone, Debug, PartialEq)]
pub struct ImageRow {
    pub t_ns: i64,
    pub left: Vec<u8>,
    pub right: Option<Vec<u8>>,
}

const IMAGES_SCHEMA: &str = "
message hp_episode_images {
  REQUIRED INT64 t_ns;
  REQUIRED BYTE_ARRAY left;
  OPTIONAL BYTE_ARRAY right;
}";

/// Images per row group: bounds the memory of writing and reading.
const IMAGES_PER_GROUP: usize = 64;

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
            w: SerializedFileWriter::new(file, schema, props(&[])).map_err(e)?,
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
        let (t, rows) = crate::columns::read_t_ns(&path, rg.as_ref())?;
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
        if left.len() != rows || rdef.len() != rows {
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
