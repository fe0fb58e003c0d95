//! `frames.parquet`: one row per frame (`t_ns`, 54-D state and action, raw joints, the
//! image row, the PH2D extras, the human hand landmarks).

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use hp_core::layout::DIM;
use parquet::column::reader::ColumnReader;
use parquet::column::writer::ColumnWriter;
use parquet::file::reader::FileReader;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::parser::parse_message_type;

use crate::columns::{ListCol, fixed, open_reader, props, read_fixed, read_list, read_t_ns};
use crate::{EpisodeError, HAT_EXTRAS_DIM, fmt_err, io_err};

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

pub(crate) const FRAMES_SCHEMA: &str = "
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

/// Write `frames.parquet`.
pub fn write_frames(path: &Path, frames: &[Frame]) -> Result<(), EpisodeError> {
    let e = |x: parquet::errors::ParquetError| fmt_err(path, x);
    let schema = Arc::new(parse_message_type(FRAMES_SCHEMA).map_err(e)?);
    let file = File::create(path).map_err(io_err(path))?;
    // Compressed: the list columns that hold values (state and action always).
    let mut compressed = vec!["state", "action"];
    for (name, any) in [
        ("joint_pos", frames.iter().any(|f| f.joint_pos.is_some())),
        (
            "state_hat_extras",
            frames.iter().any(|f| f.state_hat_extras.is_some()),
        ),
        (
            "action_hat_extras",
            frames.iter().any(|f| f.action_hat_extras.is_some()),
        ),
        (
            "hand_keypoints",
            frames.iter().any(|f| f.hand_keypoints.is_some()),
        ),
    ] {
        if any {
            compressed.push(name);
        }
    }
    let mut w = SerializedFileWriter::new(file, schema, props(&compressed)).map_err(e)?;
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

/// Read `frames.parquet`.
pub fn read_frames(path: &Path) -> Result<Vec<Frame>, EpisodeError> {
    let r = open_reader(path)?;
    let mut out = Vec::new();
    for g in 0..r.num_row_groups() {
        let rg = r.get_row_group(g).map_err(|e| fmt_err(path, e))?;
        let e = |x: parquet::errors::ParquetError| fmt_err(path, x);
        // `rows` is what the file holds, not only what its footer says (a seven-column
        // file's `vec![None; rows]` below trusts it).
        let (t, rows) = read_t_ns(path, rg.as_ref())?;
        let state = read_fixed(path, rg.get_column_reader(1).map_err(e)?, rows, "state")?;
        let action = read_fixed(path, rg.get_column_reader(2).map_err(e)?, rows, "action")?;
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
        if img_def.len() != rows {
            return Err(fmt_err(path, "columns of different lengths"));
        }
        let mut ii = 0;
        let base = out.len();
        let mut joints = joints.into_iter();
        let mut sx = sx.into_iter();
        let mut ax = ax.into_iter();
        let mut kp = kp.into_iter();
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
                state: state[i],
                action: action[i],
                joint_pos: joints.next().flatten(),
                image,
                state_hat_extras: sx
                    .next()
                    .flatten()
                    .map(|v| fixed(path, "state_hat_extras", row, v))
                    .transpose()?,
                action_hat_extras: ax
                    .next()
                    .flatten()
                    .map(|v| fixed(path, "action_hat_extras", row, v))
                    .transpose()?,
                hand_keypoints: match kp.next().flatten() {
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

/// The timestamps, states and actions of an episode: what its statistics need.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Motion {
    pub t_ns: Vec<i64>,
    pub state: Vec<[f64; DIM]>,
    pub action: Vec<[f64; DIM]>,
}

/// Read only `t_ns`, `state` and `action` of `frames.parquet` (the other columns are
/// neither decompressed nor decoded): the same values as [`read_frames`]' fields.
pub fn read_motion(path: &Path) -> Result<Motion, EpisodeError> {
    let r = open_reader(path)?;
    let mut out = Motion::default();
    for g in 0..r.num_row_groups() {
        let rg = r.get_row_group(g).map_err(|e| fmt_err(path, e))?;
        let e = |x: parquet::errors::ParquetError| fmt_err(path, x);
        let (t, rows) = read_t_ns(path, rg.as_ref())?;
        out.t_ns.extend(t);
        out.state.extend(read_fixed::<DIM>(
            path,
            rg.get_column_reader(1).map_err(e)?,
            rows,
            "state",
        )?);
        out.action.extend(read_fixed::<DIM>(
            path,
            rg.get_column_reader(2).map_err(e)?,
            rows,
            "action",
        )?);
    }
    Ok(out)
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
