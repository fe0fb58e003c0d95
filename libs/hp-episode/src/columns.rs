//! Parquet plumbing shared by the episode files: writer properties (deterministic,
//! zstd or uncompressed), 3-level `LIST<DOUBLE>` columns, a checked reader.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use parquet::basic::{Compression, ZstdLevel};
use parquet::column::reader::ColumnReader;
use parquet::column::writer::ColumnWriter;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::schema::types::ColumnPath;

use crate::{EpisodeError, SCHEMA, fmt_err, io_err};

/// Writer properties of the episode files: deterministic, no dictionary pages (every
/// value of a float column is distinct, and so is every JPEG: the dictionary was 14 % of
/// `ingest-human`'s CPU and 14 % more bytes), zstd only for the list columns named in
/// `compressed` (those that hold values), the rest stored plain (JPEG does not compress
/// further). parquet-rs makes a zstd compressor and decompressor for every compressed
/// column it writes or reads, each ~100 KB zeroed: for eight columns that was 8 % of
/// ingesting a 66-frame episode, and the all-null ones have nothing to compress.
pub(crate) fn props(compressed: &[&str]) -> Arc<WriterProperties> {
    let mut b = WriterProperties::builder()
        .set_created_by("hp-episode (parquet-rs)".into())
        .set_key_value_metadata(Some(vec![KeyValue::new(
            "hp.schema".to_string(),
            SCHEMA.to_string(),
        )]))
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_dictionary_enabled(false)
        .set_compression(Compression::UNCOMPRESSED);
    for c in compressed {
        b = b.set_column_compression(
            ColumnPath::new(vec![c.to_string(), "list".into(), "element".into()]),
            Compression::ZSTD(ZstdLevel::try_new(3).expect("valid level")),
        );
    }
    Arc::new(b.build())
}

/// A value type of a written `LIST<…>` column: `f64` (DOUBLE) or `f32` (FLOAT).
pub trait ListValue: Copy {
    const PHYSICAL: &'static str;
    fn write_batch(
        w: &mut ColumnWriter<'_>,
        values: &[Self],
        def: &[i16],
        rep: &[i16],
    ) -> Option<parquet::errors::Result<usize>>;
}

impl ListValue for f64 {
    const PHYSICAL: &'static str = "DOUBLE";
    fn write_batch(
        w: &mut ColumnWriter<'_>,
        values: &[f64],
        def: &[i16],
        rep: &[i16],
    ) -> Option<parquet::errors::Result<usize>> {
        match w {
            ColumnWriter::DoubleColumnWriter(w) => {
                Some(w.write_batch(values, Some(def), Some(rep)))
            }
            _ => None,
        }
    }
}

impl ListValue for f32 {
    const PHYSICAL: &'static str = "FLOAT";
    fn write_batch(
        w: &mut ColumnWriter<'_>,
        values: &[f32],
        def: &[i16],
        rep: &[i16],
    ) -> Option<parquet::errors::Result<usize>> {
        match w {
            ColumnWriter::FloatColumnWriter(w) => Some(w.write_batch(values, Some(def), Some(rep))),
            _ => None,
        }
    }
}

/// Levels of a `LIST<DOUBLE>` (or `LIST<FLOAT>`) column being written: values, definition
/// and repetition levels (3-level LIST, as pyarrow writes it). Shared with other Parquet
/// writers.
pub struct ListCol<T: ListValue = f64> {
    values: Vec<T>,
    def: Vec<i16>,
    rep: Vec<i16>,
}

impl<T: ListValue> Default for ListCol<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: ListValue> ListCol<T> {
    pub fn new() -> Self {
        ListCol {
            values: Vec::new(),
            def: Vec::new(),
            rep: Vec::new(),
        }
    }

    /// `optional`: the list itself may be null (max definition level 2, else 1).
    pub fn push(&mut self, v: Option<&[T]>, optional: bool) {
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
        match T::write_batch(w, &self.values, &self.def, &self.rep) {
            Some(r) => r.map(|_| ()),
            None => Err(parquet::errors::ParquetError::General(format!(
                "list column is not {}",
                T::PHYSICAL
            ))),
        }
    }
}

pub(crate) fn open_reader(path: &Path) -> Result<SerializedFileReader<File>, EpisodeError> {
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

/// A row group's `t_ns` and its row count, checked against each other: the footer's
/// count is the file's word until the column backs it.
pub(crate) fn read_t_ns(
    path: &Path,
    rg: &dyn parquet::file::reader::RowGroupReader,
) -> Result<(Vec<i64>, usize), EpisodeError> {
    let rows = usize::try_from(rg.metadata().num_rows())
        .map_err(|_| fmt_err(path, "a negative row count"))?;
    let col = rg.get_column_reader(0).map_err(|x| fmt_err(path, x))?;
    let ColumnReader::Int64ColumnReader(mut tr) = col else {
        return Err(fmt_err(path, "t_ns is not INT64"));
    };
    let mut t = Vec::new();
    tr.read_records(rows, None, None, &mut t)
        .map_err(|x| fmt_err(path, x))?;
    if t.len() != rows {
        return Err(fmt_err(path, "columns of different lengths"));
    }
    Ok((t, rows))
}

/// A list column as Parquet holds it: values, definition levels, repetition levels.
type Levels = (Vec<f64>, Vec<i16>, Vec<i16>);

/// A DOUBLE list column's values with their definition and repetition levels, `cap`
/// reserved for each; `rows` rows or an error that names the column as `what`.
fn read_levels(
    path: &Path,
    r: &mut parquet::column::reader::ColumnReaderImpl<parquet::data_type::DoubleType>,
    rows: usize,
    cap: usize,
    what: &str,
) -> Result<Levels, EpisodeError> {
    let mut values = Vec::with_capacity(cap);
    let mut def = Vec::with_capacity(cap);
    let mut rep = Vec::with_capacity(cap);
    let (recs, _, _) = r
        .read_records(rows, Some(&mut def), Some(&mut rep), &mut values)
        .map_err(|e| fmt_err(path, e))?;
    if recs != rows {
        return Err(fmt_err(
            path,
            format!("{what} has {recs} rows, expected {rows}"),
        ));
    }
    Ok((values, def, rep))
}

/// Read a whole list<double> column of one row group into per-row vectors.
pub(crate) fn read_list(
    path: &Path,
    col: ColumnReader,
    rows: usize,
    optional: bool,
) -> Result<Vec<Option<Vec<f64>>>, EpisodeError> {
    let ColumnReader::DoubleColumnReader(mut r) = col else {
        return Err(fmt_err(path, "a list column is not DOUBLE"));
    };
    let (values, def, rep) = read_levels(path, &mut r, rows, 0, "a list column")?;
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

/// A required `LIST<DOUBLE>` column of exactly `N` values per row, as fixed-size rows
/// (no vector per row: `state` and `action` are most of an episode's values).
pub(crate) fn read_fixed<const N: usize>(
    path: &Path,
    col: ColumnReader,
    rows: usize,
    what: &str,
) -> Result<Vec<[f64; N]>, EpisodeError> {
    let ColumnReader::DoubleColumnReader(mut r) = col else {
        return Err(fmt_err(path, format!("`{what}` is not a DOUBLE list")));
    };
    if rows == 0 {
        return Ok(Vec::new());
    }
    // `rows` comes from the file: reserve for at most 64k rows up front, not for what a
    // damaged footer claims.
    let cap = rows.min(1 << 16).saturating_mul(N);
    let (values, def, rep) = read_levels(path, &mut r, rows, cap, &format!("`{what}`"))?;
    // Values per row: a row starts at repetition level 0; a value has definition level 1
    // (0 is an empty list).
    let mut row = 0usize;
    let mut n = 0usize;
    for (i, (d, r)) in def.iter().zip(&rep).enumerate() {
        if *r == 0 && i > 0 {
            if n != N {
                break;
            }
            row += 1;
            n = 0;
        }
        n += usize::from(*d == 1);
    }
    if n != N || Some(values.len()) != rows.checked_mul(N) {
        return Err(fmt_err(
            path,
            format!("frame {row}: `{what}` has {n} values, expected {N}"),
        ));
    }
    Ok(values
        .chunks_exact(N)
        .map(|c| {
            let mut a = [0.0; N];
            a.copy_from_slice(c);
            a
        })
        .collect())
}

pub(crate) fn fixed<const N: usize>(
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
