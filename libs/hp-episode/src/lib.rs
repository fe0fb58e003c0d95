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

use std::path::{Path, PathBuf};

mod columns;
mod frames;
mod images;
pub mod jpeg;
mod meta;

pub use columns::{ListCol, ListValue};
pub use frames::{
    Frame, HAND_KEYPOINTS_DIM, Motion, hat128, read_frames, read_motion, write_frames,
};
pub use images::{ImageReader, ImageRow, ImageWriter};
pub use meta::{ChannelOrder, EpisodeMeta, Source, merged_labels, read_meta};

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

/// Width and height from a JPEG's headers (`jpeg-decoder`'s `read_info`: markers up to
/// the first scan, no pixel decoding). `None` for anything it cannot read.
pub fn jpeg_size(b: &[u8]) -> Option<(u32, u32)> {
    let mut d = jpeg_decoder::Decoder::new(b);
    d.read_info().ok()?;
    let info = d.info()?;
    (info.width > 0 && info.height > 0).then_some((u32::from(info.width), u32::from(info.height)))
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
    use std::fs::File;
    use std::sync::Arc;

    use hp_core::layout::DIM;
    use parquet::basic::{Compression, Encoding};
    use parquet::column::writer::ColumnWriter;
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::file::writer::SerializedFileWriter;
    use parquet::schema::parser::parse_message_type;

    /// A scratch folder, removed when the test ends (pass or fail).
    struct Tmp(PathBuf);

    impl std::ops::Deref for Tmp {
        type Target = Path;
        fn deref(&self) -> &Path {
            &self.0
        }
    }

    impl Drop for Tmp {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn tmp(name: &str) -> Tmp {
        let d = std::env::temp_dir().join(format!("hp-episode-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Tmp(d)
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
        // zstd for the list columns that hold values, plain for the rest; no dictionary.
        let r = SerializedFileReader::new(File::open(d.join(FRAMES_FILE)).unwrap()).unwrap();
        let rg = r.metadata().row_group(0);
        let zstd: Vec<String> = rg
            .columns()
            .iter()
            .filter(|c| matches!(c.compression(), Compression::ZSTD(_)))
            .map(|c| c.column_path().string())
            .collect();
        assert_eq!(
            zstd,
            [
                "state.list.element",
                "action.list.element",
                "joint_pos.list.element",
                "state_hat_extras.list.element"
            ]
        );
        assert!(rg.columns().iter().all(|c| {
            c.encodings()
                .all(|e| !matches!(e, Encoding::PLAIN_DICTIONARY | Encoding::RLE_DICTIONARY))
        }));
        let m = read_motion(&d.join(FRAMES_FILE)).unwrap();
        assert_eq!(m.t_ns, fs.iter().map(|f| f.t_ns).collect::<Vec<_>>());
        assert_eq!(m.state, fs.iter().map(|f| f.state).collect::<Vec<_>>());
        assert_eq!(m.action, fs.iter().map(|f| f.action).collect::<Vec<_>>());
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
    fn a_state_of_the_wrong_length_is_named_by_its_frame() {
        let d = tmp("short-state");
        let p = d.join(FRAMES_FILE);
        let schema = Arc::new(parse_message_type(frames::FRAMES_SCHEMA).unwrap());
        let mut w = SerializedFileWriter::new(
            File::create(&p).unwrap(),
            schema,
            columns::props(&["state", "action"]),
        )
        .unwrap();
        let mut g = w.next_row_group().unwrap();
        let (mut state, mut action) = (ListCol::new(), ListCol::new());
        let mut none = ListCol::<f64>::new();
        for i in 0..4 {
            let n = if i == 2 { DIM - 1 } else { DIM };
            state.push(Some(&vec![0.5; n]), false);
            action.push(Some(&[0.25; DIM]), false);
            none.push(None, true);
        }
        let mut col = 0;
        while let Some(mut c) = g.next_column().unwrap() {
            match (col, c.untyped()) {
                (0, ColumnWriter::Int64ColumnWriter(w)) => {
                    w.write_batch(&[0, 1, 2, 3], None, None).unwrap();
                }
                (1, w) => state.write(w).unwrap(),
                (2, w) => action.write(w).unwrap(),
                (4, ColumnWriter::Int32ColumnWriter(w)) => {
                    w.write_batch(&[], Some(&[0, 0, 0, 0]), None).unwrap();
                }
                (_, w) => none.write(w).unwrap(),
            }
            c.close().unwrap();
            col += 1;
        }
        g.close().unwrap();
        w.close().unwrap();
        for e in [
            read_frames(&p).unwrap_err().to_string(),
            read_motion(&p).unwrap_err().to_string(),
        ] {
            assert!(
                e.contains("frame 2: `state` has 53 values, expected 54"),
                "{e}"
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
