//! `episodes.parquet`: one row per (model, episode), flat columns that pyarrow and polars
//! read as they are.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use hp_core::StageError;
use parquet::basic::Compression;
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;

use crate::{AXES, Model, Row, SCHEMA};

/// A nullable column.
enum Col {
    Str(Vec<Option<String>>),
    I64(Vec<Option<i64>>),
    F64(Vec<Option<f64>>),
    Bool(Vec<Option<bool>>),
}

impl Col {
    fn parquet_type(&self) -> &'static str {
        match self {
            Col::Str(_) => "BYTE_ARRAY",
            Col::I64(_) => "INT64",
            Col::F64(_) => "DOUBLE",
            Col::Bool(_) => "BOOLEAN",
        }
    }

    fn write(&self, w: &mut ColumnWriter<'_>) -> parquet::errors::Result<()> {
        fn split<T: Clone>(v: &[Option<T>]) -> (Vec<T>, Vec<i16>) {
            (
                v.iter().flatten().cloned().collect(),
                v.iter().map(|x| x.is_some() as i16).collect(),
            )
        }
        let bad = || parquet::errors::ParquetError::General("column type".into());
        match (self, w) {
            (Col::Str(v), ColumnWriter::ByteArrayColumnWriter(w)) => {
                let (x, d) = split(v);
                let x: Vec<ByteArray> = x.into_iter().map(|s| s.into_bytes().into()).collect();
                w.write_batch(&x, Some(&d), None).map(|_| ())
            }
            (Col::I64(v), ColumnWriter::Int64ColumnWriter(w)) => {
                let (x, d) = split(v);
                w.write_batch(&x, Some(&d), None).map(|_| ())
            }
            (Col::F64(v), ColumnWriter::DoubleColumnWriter(w)) => {
                let (x, d) = split(v);
                w.write_batch(&x, Some(&d), None).map(|_| ())
            }
            (Col::Bool(v), ColumnWriter::BoolColumnWriter(w)) => {
                let (x, d) = split(v);
                w.write_batch(&x, Some(&d), None).map(|_| ())
            }
            _ => Err(bad()),
        }
    }
}

/// Write one row group of `message`'s columns, `column(k, writer)` filling column `k`.
fn write_parquet(
    path: &Path,
    message: &str,
    compression: Compression,
    mut column: impl FnMut(usize, &mut ColumnWriter<'_>) -> parquet::errors::Result<()>,
) -> Result<(), StageError> {
    let e =
        |x: parquet::errors::ParquetError| StageError::internal(format!("{}: {x}", path.display()));
    let schema = Arc::new(parse_message_type(message).map_err(e)?);
    let props = WriterProperties::builder()
        .set_created_by("hp evaluate (parquet-rs)".into())
        .set_key_value_metadata(Some(vec![KeyValue::new(
            "hp.schema".to_string(),
            SCHEMA.to_string(),
        )]))
        .set_compression(compression)
        .build();
    let file = File::create(path).map_err(|x| StageError::io(path, x))?;
    let mut w = SerializedFileWriter::new(file, schema, Arc::new(props)).map_err(e)?;
    let mut g = w.next_row_group().map_err(e)?;
    let mut k = 0;
    while let Some(mut cw) = g.next_column().map_err(e)? {
        column(k, cw.untyped()).map_err(e)?;
        cw.close().map_err(e)?;
        k += 1;
    }
    g.close().map_err(e)?;
    w.close().map_err(e)?;
    Ok(())
}

pub(crate) fn write_episodes(
    path: &Path,
    rows: &[Row],
    models: &[Model],
) -> Result<(), StageError> {
    let fin = |x: f64| x.is_finite().then_some(x);
    let cols: Vec<(&str, Col)> = vec![
        (
            "model",
            Col::Str(
                rows.iter()
                    .map(|r| Some(models[r.model].name.clone()))
                    .collect(),
            ),
        ),
        (
            "episode",
            Col::Str(rows.iter().map(|r| Some(r.episode.clone())).collect()),
        ),
        (
            "axis",
            Col::Str(
                rows.iter()
                    .map(|r| Some(AXES[r.axis].to_string()))
                    .collect(),
            ),
        ),
        (
            "task",
            Col::Str(rows.iter().map(|r| r.task.clone()).collect()),
        ),
        (
            "background",
            Col::Str(rows.iter().map(|r| r.background.clone()).collect()),
        ),
        (
            "object",
            Col::Str(rows.iter().map(|r| r.object.clone()).collect()),
        ),
        (
            "placement",
            Col::I64(rows.iter().map(|r| r.placement.map(i64::from)).collect()),
        ),
        (
            "points",
            Col::I64(rows.iter().map(|r| Some(r.m.points as i64)).collect()),
        ),
        (
            "steps",
            Col::I64(rows.iter().map(|r| Some(r.m.steps as i64)).collect()),
        ),
        ("l1", Col::F64(rows.iter().map(|r| fin(r.m.l1)).collect())),
        (
            "l1_norm",
            Col::F64(rows.iter().map(|r| r.m.l1_norm.and_then(fin)).collect()),
        ),
        (
            "wrist_pos_mm",
            Col::F64(rows.iter().map(|r| fin(r.m.wrist_pos_mm)).collect()),
        ),
        (
            "wrist_rot_deg",
            Col::F64(rows.iter().map(|r| fin(r.m.wrist_rot_deg)).collect()),
        ),
        (
            "tip_mm",
            Col::F64(rows.iter().map(|r| fin(r.m.tip_mm)).collect()),
        ),
        (
            "hand_agreement",
            Col::F64(rows.iter().map(|r| r.m.hand_agreement).collect()),
        ),
        (
            "goal_mm",
            Col::F64(rows.iter().map(|r| r.m.goal_mm.and_then(fin)).collect()),
        ),
        (
            "grasp_closed",
            Col::Bool(rows.iter().map(|r| r.m.grasp_closed).collect()),
        ),
        (
            "success",
            Col::Bool(rows.iter().map(|r| r.m.success).collect()),
        ),
    ];
    let fields: Vec<String> = cols
        .iter()
        .map(|(n, c)| {
            let utf8 = if matches!(c, Col::Str(_)) {
                " (UTF8)"
            } else {
                ""
            };
            format!("  OPTIONAL {} {n}{utf8};", c.parquet_type())
        })
        .collect();
    let message = format!("message hp_evaluate {{\n{}\n}}", fields.join("\n"));
    write_parquet(path, &message, Compression::UNCOMPRESSED, |k, w| {
        cols[k].1.write(w)
    })
}

/// Kept predicted chunks: (sample key, episode) → [(model, frame, chunk)].
pub(crate) type KeptChunks = std::collections::BTreeMap<
    (u64, String),
    Vec<(String, usize, Vec<[f64; hp_core::layout::DIM]>)>,
>;

/// `chunks.parquet`: `model`, `episode`, `frame` (the replanning point), `chunk` (Q × 54
/// values, row-major: the predicted unified actions for frames `frame .. frame + Q`),
/// rows by episode id, then model order, then frame.
pub(crate) fn write_chunks(path: &Path, kept: KeptChunks) -> Result<(), StageError> {
    let mut by_id: Vec<_> = kept.into_iter().map(|((_, id), v)| (id, v)).collect();
    by_id.sort_by(|a, b| a.0.cmp(&b.0));
    let (mut model, mut episode, mut frame) = (Vec::new(), Vec::new(), Vec::new());
    let mut chunk = hp_episode::ListCol::<f64>::new();
    for (id, v) in &by_id {
        for (m, t, c) in v {
            model.push(ByteArray::from(m.as_bytes().to_vec()));
            episode.push(ByteArray::from(id.as_bytes().to_vec()));
            frame.push(*t as i64);
            let flat: Vec<f64> = c.iter().flatten().copied().collect();
            chunk.push(Some(&flat), false);
        }
    }
    let message = "message hp_evaluate_chunks {
  REQUIRED BYTE_ARRAY model (UTF8);
  REQUIRED BYTE_ARRAY episode (UTF8);
  REQUIRED INT64 frame;
  REQUIRED group chunk (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
}";
    write_parquet(
        path,
        message,
        Compression::ZSTD(Default::default()),
        |k, w| match (k, w) {
            (0, ColumnWriter::ByteArrayColumnWriter(w)) => {
                w.write_batch(&model, None, None).map(|_| ())
            }
            (1, ColumnWriter::ByteArrayColumnWriter(w)) => {
                w.write_batch(&episode, None, None).map(|_| ())
            }
            (2, ColumnWriter::Int64ColumnWriter(w)) => {
                w.write_batch(&frame, None, None).map(|_| ())
            }
            (3, w) => chunk.write(w),
            _ => Err(parquet::errors::ParquetError::General(format!(
                "column {k}"
            ))),
        },
    )
}

/// One recorded closed-loop rollout.
pub(crate) struct RolloutTrace {
    pub model: String,
    pub episode: String,
    pub outcome: &'static str,
    pub trace: crate::closed::Trace,
}

/// `rollouts.parquet`: the recorded rollouts, one row per (episode, model, step) in that
/// order: `step`, `t_ns` (step × the simulator's period), the full configuration `q`, the
/// object (`object_m`, pelvis frame), the hand holding it (`held`: 0 left, 1 right, −1
/// none), the chunk predicted at the step (`plan`, Q × 54, empty where none), the head
/// camera (`image`, JPEG, empty where none) and the rollout's `outcome` on every row.
pub(crate) fn write_rollouts(path: &Path, traces: &[RolloutTrace]) -> Result<(), StageError> {
    let dt_ns = (1e9 * hp_world::sim::SimConfig::default().dt_s).round() as i64;
    let (mut model, mut episode, mut outcome) = (Vec::new(), Vec::new(), Vec::new());
    let (mut step, mut t_ns, mut held, mut image) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut q = hp_episode::ListCol::<f64>::new();
    let mut object = hp_episode::ListCol::<f64>::new();
    let mut plan = hp_episode::ListCol::<f64>::new();
    for r in traces {
        for (k, s) in r.trace.steps.iter().enumerate() {
            model.push(ByteArray::from(r.model.as_bytes().to_vec()));
            episode.push(ByteArray::from(r.episode.as_bytes().to_vec()));
            outcome.push(ByteArray::from(r.outcome.as_bytes().to_vec()));
            step.push(k as i64);
            t_ns.push((k as i64).saturating_mul(dt_ns));
            held.push(s.held.map_or(-1, |h| h as i32));
            image.push(ByteArray::from(s.jpeg.clone().unwrap_or_default()));
            q.push(Some(&s.q), false);
            object.push(Some(&s.object_m), false);
            let flat: Vec<f64> = s.plan.iter().flatten().flatten().copied().collect();
            plan.push(Some(&flat), false);
        }
    }
    let message = "message hp_evaluate_rollouts {
  REQUIRED BYTE_ARRAY model (UTF8);
  REQUIRED BYTE_ARRAY episode (UTF8);
  REQUIRED INT64 step;
  REQUIRED INT64 t_ns;
  REQUIRED group q (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  REQUIRED group object_m (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  REQUIRED INT32 held;
  REQUIRED group plan (LIST) { REPEATED group list { REQUIRED DOUBLE element; } }
  REQUIRED BYTE_ARRAY image;
  REQUIRED BYTE_ARRAY outcome (UTF8);
}";
    write_parquet(
        path,
        message,
        Compression::ZSTD(Default::default()),
        |k, w| match (k, w) {
            (0, ColumnWriter::ByteArrayColumnWriter(w)) => {
                w.write_batch(&model, None, None).map(|_| ())
            }
            (1, ColumnWriter::ByteArrayColumnWriter(w)) => {
                w.write_batch(&episode, None, None).map(|_| ())
            }
            (2, ColumnWriter::Int64ColumnWriter(w)) => w.write_batch(&step, None, None).map(|_| ()),
            (3, ColumnWriter::Int64ColumnWriter(w)) => w.write_batch(&t_ns, None, None).map(|_| ()),
            (4, w) => q.write(w),
            (5, w) => object.write(w),
            (6, ColumnWriter::Int32ColumnWriter(w)) => w.write_batch(&held, None, None).map(|_| ()),
            (7, w) => plan.write(w),
            (8, ColumnWriter::ByteArrayColumnWriter(w)) => {
                w.write_batch(&image, None, None).map(|_| ())
            }
            (9, ColumnWriter::ByteArrayColumnWriter(w)) => {
                w.write_batch(&outcome, None, None).map(|_| ())
            }
            _ => Err(parquet::errors::ParquetError::General(format!(
                "column {k}"
            ))),
        },
    )
}
