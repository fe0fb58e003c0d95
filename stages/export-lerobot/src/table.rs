//! The few Parquet shapes a LeRobot dataset needs, written with parquet-rs's low-level
//! column API (no arrow-rs): INT64, FLOAT, DOUBLE and UTF-8 columns (required or
//! nullable), `LIST<FLOAT>` and `LIST<UTF8>`. One call writes one file of one row group.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use hp_core::StageError;
use hp_episode::ListCol;
use parquet::basic::{Compression, ConvertedType, LogicalType, Repetition, Type as Physical};
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::{Type, TypePtr};

/// One column's values for every row of the file.
pub enum Col {
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
    /// Required UTF-8.
    Str(Vec<String>),
    /// Nullable UTF-8.
    OptStr(Vec<Option<String>>),
    /// `LIST<FLOAT>`, every row present.
    F32List(ListCol<f32>),
    /// `LIST<UTF8>`, every row present.
    StrList(Vec<Vec<String>>),
}

impl Col {
    fn schema(&self, name: &str) -> Result<TypePtr, StageError> {
        let prim = |t: Physical, rep: Repetition, utf8: bool| {
            let b = Type::primitive_type_builder(name, t).with_repetition(rep);
            let b = if utf8 {
                b.with_logical_type(Some(LogicalType::String))
                    .with_converted_type(ConvertedType::UTF8)
            } else {
                b
            };
            b.build().map(Arc::new)
        };
        let list = |element: Type| -> parquet::errors::Result<TypePtr> {
            let inner = Type::group_type_builder("list")
                .with_repetition(Repetition::REPEATED)
                .with_fields(vec![Arc::new(element)])
                .build()?;
            Type::group_type_builder(name)
                .with_repetition(Repetition::REQUIRED)
                .with_logical_type(Some(LogicalType::List))
                .with_converted_type(ConvertedType::LIST)
                .with_fields(vec![Arc::new(inner)])
                .build()
                .map(Arc::new)
        };
        let t = match self {
            Col::I64(_) => prim(Physical::INT64, Repetition::REQUIRED, false),
            Col::F32(_) => prim(Physical::FLOAT, Repetition::REQUIRED, false),
            Col::F64(_) => prim(Physical::DOUBLE, Repetition::REQUIRED, false),
            Col::Str(_) => prim(Physical::BYTE_ARRAY, Repetition::REQUIRED, true),
            Col::OptStr(_) => prim(Physical::BYTE_ARRAY, Repetition::OPTIONAL, true),
            Col::F32List(_) => list(
                Type::primitive_type_builder("element", Physical::FLOAT)
                    .with_repetition(Repetition::REQUIRED)
                    .build()
                    .map_err(StageError::from_error)?,
            ),
            Col::StrList(_) => list(
                Type::primitive_type_builder("element", Physical::BYTE_ARRAY)
                    .with_repetition(Repetition::REQUIRED)
                    .with_logical_type(Some(LogicalType::String))
                    .with_converted_type(ConvertedType::UTF8)
                    .build()
                    .map_err(StageError::from_error)?,
            ),
        };
        t.map_err(StageError::from_error)
    }

    fn write(&self, w: &mut ColumnWriter<'_>) -> parquet::errors::Result<()> {
        let bytes = |s: &str| ByteArray::from(s.as_bytes().to_vec());
        let wrong = || parquet::errors::ParquetError::General("column type mismatch".into());
        match (self, w) {
            (Col::I64(v), ColumnWriter::Int64ColumnWriter(w)) => w.write_batch(v, None, None)?,
            (Col::F32(v), ColumnWriter::FloatColumnWriter(w)) => w.write_batch(v, None, None)?,
            (Col::F64(v), ColumnWriter::DoubleColumnWriter(w)) => w.write_batch(v, None, None)?,
            (Col::Str(v), ColumnWriter::ByteArrayColumnWriter(w)) => {
                let b: Vec<ByteArray> = v.iter().map(|s| bytes(s)).collect();
                w.write_batch(&b, None, None)?
            }
            (Col::OptStr(v), ColumnWriter::ByteArrayColumnWriter(w)) => {
                let b: Vec<ByteArray> = v.iter().flatten().map(|s| bytes(s)).collect();
                let def: Vec<i16> = v.iter().map(|s| i16::from(s.is_some())).collect();
                w.write_batch(&b, Some(&def), None)?
            }
            (Col::F32List(l), w) => return l.write(w),
            (Col::StrList(rows), ColumnWriter::ByteArrayColumnWriter(w)) => {
                let (mut b, mut def, mut rep) = (Vec::new(), Vec::new(), Vec::new());
                for r in rows {
                    if r.is_empty() {
                        def.push(0);
                        rep.push(0);
                    }
                    for (i, s) in r.iter().enumerate() {
                        b.push(bytes(s));
                        def.push(1);
                        rep.push(i16::from(i > 0));
                    }
                }
                w.write_batch(&b, Some(&def), Some(&rep))?
            }
            _ => return Err(wrong()),
        };
        Ok(())
    }
}

/// Write `columns` (name, values) as one row group to `path`, with `metadata` as the
/// file's key-value metadata. Snappy is what lerobot writes; zstd is smaller and every
/// reader of the format (pyarrow, HF datasets, polars) reads it.
pub fn write<S: AsRef<str>>(
    path: &Path,
    columns: &[(S, Col)],
    metadata: Vec<KeyValue>,
) -> Result<(), StageError> {
    let e = |x: parquet::errors::ParquetError| StageError::context(path.display(), x);
    let fields = columns
        .iter()
        .map(|(n, c)| c.schema(n.as_ref()))
        .collect::<Result<Vec<_>, _>>()?;
    let schema = Type::group_type_builder("schema")
        .with_fields(fields)
        .build()
        .map_err(e)?;
    let props = WriterProperties::builder()
        .set_created_by("hp export-lerobot (parquet-rs)".into())
        .set_key_value_metadata(Some(metadata))
        .set_compression(Compression::ZSTD(
            parquet::basic::ZstdLevel::try_new(3).map_err(e)?,
        ))
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .build();
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|x| StageError::io(parent, x))?;
    }
    let f = File::create(path).map_err(|x| StageError::io(path, x))?;
    let mut w = SerializedFileWriter::new(f, Arc::new(schema), Arc::new(props)).map_err(e)?;
    let mut g = w.next_row_group().map_err(e)?;
    let mut i = 0usize;
    while let Some(mut cw) = g.next_column().map_err(e)? {
        let (_, col) = columns
            .get(i)
            .ok_or_else(|| StageError::internal(format!("{}: extra column", path.display())))?;
        col.write(cw.untyped()).map_err(e)?;
        cw.close().map_err(e)?;
        i += 1;
    }
    g.close().map_err(e)?;
    w.close().map_err(e)?;
    Ok(())
}
