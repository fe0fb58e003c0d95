//! `augment.parquet` (`hp.augment/1`): one row per (image, variant): the image row of
//! the source episode, the variant, `t_ns`, the JPEG bytes of both cameras and the drawn
//! parameters (`order` as torchvision's `fn_idx`, e.g. `"2,0,1,3"`). Plain Parquet that
//! pyarrow and polars read; written a row group at a time.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::basic::Compression;
use parquet::column::reader::ColumnReader;
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;

use crate::Jitter;

pub const SCHEMA: &str = "hp.augment/1";
const ROWS_PER_GROUP: usize = 64;

const PARQUET_SCHEMA: &str = "
message hp_augment {
  REQUIRED INT32 image;
  REQUIRED INT32 variant;
  REQUIRED INT64 t_ns;
  REQUIRED BYTE_ARRAY left;
  OPTIONAL BYTE_ARRAY right;
  REQUIRED DOUBLE brightness;
  REQUIRED DOUBLE contrast;
  REQUIRED DOUBLE saturation;
  OPTIONAL DOUBLE hue;
  REQUIRED BYTE_ARRAY order (UTF8);
  OPTIONAL DOUBLE blur_sigma;
}";

/// One output row.
pub struct Row {
    pub image: i32,
    pub variant: i32,
    pub t_ns: i64,
    pub left: Vec<u8>,
    pub right: Option<Vec<u8>>,
    pub jitter: Jitter,
}

/// `augment.parquet`, streamed a row group at a time.
pub struct Writer {
    path: std::path::PathBuf,
    w: SerializedFileWriter<File>,
    pending: Vec<Row>,
    rows: u64,
    bytes: u64,
}

impl Writer {
    pub fn create(path: &Path) -> Result<Writer, String> {
        let schema = Arc::new(parse_message_type(PARQUET_SCHEMA).map_err(|e| e.to_string())?);
        let props = WriterProperties::builder()
            .set_created_by("hp augment (parquet-rs)".into())
            .set_key_value_metadata(Some(vec![KeyValue::new(
                "hp.schema".to_string(),
                SCHEMA.to_string(),
            )]))
            .set_compression(Compression::UNCOMPRESSED)
            .set_dictionary_enabled(false)
            .build();
        let file = File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(Writer {
            path: path.to_path_buf(),
            w: SerializedFileWriter::new(file, schema, Arc::new(props))
                .map_err(|e| e.to_string())?,
            pending: Vec::new(),
            rows: 0,
            bytes: 0,
        })
    }

    pub fn push(&mut self, r: Row) -> Result<(), String> {
        self.rows += 1;
        self.bytes += (r.left.len() + r.right.as_ref().map_or(0, Vec::len)) as u64;
        self.pending.push(r);
        if self.pending.len() >= ROWS_PER_GROUP {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), String> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let rows = std::mem::take(&mut self.pending);
        let i32s = |f: fn(&Row) -> i32| rows.iter().map(f).collect::<Vec<_>>();
        let f64s = |f: fn(&Row) -> f64| rows.iter().map(f).collect::<Vec<_>>();
        let (image, variant) = (i32s(|r| r.image), i32s(|r| r.variant));
        let t: Vec<i64> = rows.iter().map(|r| r.t_ns).collect();
        let left: Vec<ByteArray> = rows.iter().map(|r| r.left.clone().into()).collect();
        let right: Vec<ByteArray> = rows
            .iter()
            .filter_map(|r| r.right.clone().map(ByteArray::from))
            .collect();
        let right_def: Vec<i16> = rows.iter().map(|r| r.right.is_some() as i16).collect();
        let b = f64s(|r| r.jitter.brightness as f64);
        let c = f64s(|r| r.jitter.contrast as f64);
        let s = f64s(|r| r.jitter.saturation as f64);
        let hue: Vec<f64> = rows
            .iter()
            .filter_map(|r| r.jitter.hue.map(f64::from))
            .collect();
        let hue_def: Vec<i16> = rows.iter().map(|r| r.jitter.hue.is_some() as i16).collect();
        let order: Vec<ByteArray> = rows
            .iter()
            .map(|r| {
                let o: Vec<String> = r.jitter.order.iter().map(u8::to_string).collect();
                ByteArray::from(o.join(",").into_bytes())
            })
            .collect();
        let blur: Vec<f64> = rows
            .iter()
            .filter_map(|r| r.jitter.blur_sigma.map(f64::from))
            .collect();
        let blur_def: Vec<i16> = rows
            .iter()
            .map(|r| r.jitter.blur_sigma.is_some() as i16)
            .collect();
        let mut g = self.w.next_row_group().map_err(|e| e.to_string())?;
        let mut col = 0;
        while let Some(mut cw) = g.next_column().map_err(|e| e.to_string())? {
            let res = match (col, cw.untyped()) {
                (0, ColumnWriter::Int32ColumnWriter(w)) => w.write_batch(&image, None, None),
                (1, ColumnWriter::Int32ColumnWriter(w)) => w.write_batch(&variant, None, None),
                (2, ColumnWriter::Int64ColumnWriter(w)) => w.write_batch(&t, None, None),
                (3, ColumnWriter::ByteArrayColumnWriter(w)) => w.write_batch(&left, None, None),
                (4, ColumnWriter::ByteArrayColumnWriter(w)) => {
                    w.write_batch(&right, Some(&right_def), None)
                }
                (5, ColumnWriter::DoubleColumnWriter(w)) => w.write_batch(&b, None, None),
                (6, ColumnWriter::DoubleColumnWriter(w)) => w.write_batch(&c, None, None),
                (7, ColumnWriter::DoubleColumnWriter(w)) => w.write_batch(&s, None, None),
                (8, ColumnWriter::DoubleColumnWriter(w)) => {
                    w.write_batch(&hue, Some(&hue_def), None)
                }
                (9, ColumnWriter::ByteArrayColumnWriter(w)) => w.write_batch(&order, None, None),
                (10, ColumnWriter::DoubleColumnWriter(w)) => {
                    w.write_batch(&blur, Some(&blur_def), None)
                }
                _ => Err(parquet::errors::ParquetError::General(format!(
                    "{}: unexpected column {col}",
                    self.path.display()
                ))),
            };
            res.map_err(|e| e.to_string())?;
            cw.close().map_err(|e| e.to_string())?;
            col += 1;
        }
        g.close().map_err(|e| e.to_string())?;
        Ok(())
    }

    /// Close the file; returns (rows, JPEG bytes).
    pub fn finish(mut self) -> Result<(u64, u64), String> {
        self.flush()?;
        self.w.close().map_err(|e| e.to_string())?;
        Ok((self.rows, self.bytes))
    }
}

/// Reads `augment.parquet` a row group at a time.
pub struct Reader {
    path: PathBuf,
    r: SerializedFileReader<File>,
    group: usize,
}

impl Reader {
    pub fn open(path: &Path) -> Result<Reader, String> {
        let e = |x: parquet::errors::ParquetError| format!("{}: {x}", path.display());
        let file = File::open(path).map_err(|x| format!("{}: {x}", path.display()))?;
        let r = SerializedFileReader::new(file).map_err(e)?;
        let schema = r
            .metadata()
            .file_metadata()
            .key_value_metadata()
            .and_then(|kv| kv.iter().find(|k| k.key == "hp.schema"))
            .and_then(|k| k.value.clone())
            .ok_or_else(|| format!("{}: no `hp.schema` key", path.display()))?;
        hp_core::schema::check_compatible(SCHEMA, &schema)
            .map_err(|x| format!("{}: {x}", path.display()))?;
        Ok(Reader {
            path: path.to_path_buf(),
            r,
            group: 0,
        })
    }

    pub fn len(&self) -> u64 {
        self.r.metadata().file_metadata().num_rows() as u64
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The next row group, or `None` at the end.
    pub fn next_group(&mut self) -> Result<Option<Vec<Row>>, String> {
        if self.group >= self.r.num_row_groups() {
            return Ok(None);
        }
        let path = self.path.display().to_string();
        let e = |x: parquet::errors::ParquetError| format!("{path}: {x}");
        let rg = self.r.get_row_group(self.group).map_err(e)?;
        self.group += 1;
        let n = rg.metadata().num_rows() as usize;
        let col = |i: usize| rg.get_column_reader(i).map_err(e);
        let bad = |what: &str| format!("{path}: column `{what}` has the wrong type or length");
        macro_rules! read {
            ($i:expr, $variant:ident, $what:expr, $opt:expr) => {{
                let ColumnReader::$variant(mut r) = col($i)? else {
                    return Err(bad($what));
                };
                let (mut v, mut d) = (Vec::new(), Vec::new());
                r.read_records(n, $opt.then_some(&mut d), None, &mut v)
                    .map_err(e)?;
                if !$opt {
                    d = vec![1; v.len()];
                }
                if d.len() != n {
                    return Err(bad($what));
                }
                let mut it = v.into_iter();
                let mut out = Vec::with_capacity(n);
                for x in d {
                    out.push(if x == 1 { it.next() } else { None });
                }
                out
            }};
        }
        let image = read!(0, Int32ColumnReader, "image", false);
        let variant = read!(1, Int32ColumnReader, "variant", false);
        let t = read!(2, Int64ColumnReader, "t_ns", false);
        let left = read!(3, ByteArrayColumnReader, "left", false);
        let right = read!(4, ByteArrayColumnReader, "right", true);
        let b = read!(5, DoubleColumnReader, "brightness", false);
        let c = read!(6, DoubleColumnReader, "contrast", false);
        let s = read!(7, DoubleColumnReader, "saturation", false);
        let hue = read!(8, DoubleColumnReader, "hue", true);
        let order = read!(9, ByteArrayColumnReader, "order", false);
        let blur = read!(10, DoubleColumnReader, "blur_sigma", true);
        fn need<T: Clone>(v: &Option<T>, what: &str, path: &str) -> Result<T, String> {
            v.clone()
                .ok_or_else(|| format!("{path}: column `{what}` has a null"))
        }
        let mut rows = Vec::with_capacity(n);
        for i in 0..n {
            let o: Vec<u8> = std::str::from_utf8(need(&order[i], "order", &path)?.data())
                .ok()
                .and_then(|s| s.split(',').map(|x| x.parse().ok()).collect())
                .ok_or_else(|| bad("order"))?;
            rows.push(Row {
                image: need(&image[i], "image", &path)?,
                variant: need(&variant[i], "variant", &path)?,
                t_ns: need(&t[i], "t_ns", &path)?,
                left: need(&left[i], "left", &path)?.data().to_vec(),
                right: right[i].as_ref().map(|b| b.data().to_vec()),
                jitter: Jitter {
                    brightness: need(&b[i], "brightness", &path)? as f32,
                    contrast: need(&c[i], "contrast", &path)? as f32,
                    saturation: need(&s[i], "saturation", &path)? as f32,
                    hue: hue[i].map(|v| v as f32),
                    order: o.try_into().map_err(|_| bad("order"))?,
                    blur_sigma: blur[i].map(|v| v as f32),
                },
            });
        }
        Ok(Some(rows))
    }
}

/// Every row of a (small) `augment.parquet`.
pub fn read_rows(path: &Path) -> Result<Vec<Row>, String> {
    let mut r = Reader::open(path)?;
    let mut out = Vec::new();
    while let Some(g) = r.next_group()? {
        out.extend(g);
    }
    Ok(out)
}
