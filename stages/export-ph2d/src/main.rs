//! `export-ph2d`: a canonical episode → the authors' processed HDF5
//! (`processed_episode_<k>.hdf5`, `hat-reference.md` §2.2), so their trainer reads our
//! output: `action` and `observation.state` float32 (N, 128) from the 54-D fields and
//! the kept extras, `observation.image.left/right` uint8 (N, row) JPEGs zero-padded to
//! one row length, in their channel order (R and B swapped: JPEGs recorded `rgb` are
//! decoded, swapped and re-encoded at quality 50; `bgr` ones are copied byte for byte),
//! and the `description` / `embodiment` / `sim` attributes.
//!
//! An episode ingested from PH2D exports to the same values and bytes it came from.

use std::process::ExitCode;

use hdf5_metno as hdf5;
use hp_core::layout::HAT_DIM;
use hp_core::stage::stage_main;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_episode::ChannelOrder;
use serde_json::json;

fn description() -> StageDescription {
    StageDescription::new(
        "export-ph2d",
        1,
        StageKind::Map,
        "canonical episode -> the authors' PH2D processed HDF5",
    )
    .input(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "canonical episode",
    )
    .output(
        "ph2d",
        PortKind::Episode,
        "raw.human-capture/1",
        "a folder with one processed_episode_<k>.hdf5 (what ingest-human reads)",
    )
    .param(
        "jpeg_quality",
        ParamType::Int,
        Some(json!(50)),
        "quality of re-encoded JPEGs (the authors: 50)",
    )
}

fn main() -> ExitCode {
    hdf5::silence_errors(true);
    stage_main(description(), run)
}

/// Decode, swap R and B, encode: the authors' stored order from a standard-order JPEG.
fn swapped(jpeg: &[u8], quality: u8) -> Result<Vec<u8>, hp_episode::jpeg::JpegError> {
    let mut img = hp_episode::jpeg::decode_rgb(jpeg)?;
    hp_episode::jpeg::swap_rb(&mut img.px);
    hp_episode::jpeg::encode_rgb(&img.px, img.w, img.h, quality)
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("episodes")?;
    let dir = &ep.path;
    let meta =
        hp_episode::read_meta(dir).map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    let frames = hp_episode::read_frames(&dir.join(hp_episode::FRAMES_FILE))
        .map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    let n = frames.len();
    let quality = job.param_i64("jpeg_quality")?.clamp(1, 100) as u8;
    let mut action = Vec::with_capacity(n * HAT_DIM);
    let mut state = Vec::with_capacity(n * HAT_DIM);
    for f in &frames {
        action
            .extend(hp_episode::hat128(&f.action, f.action_hat_extras.as_ref()).map(|v| v as f32));
        state.extend(hp_episode::hat128(&f.state, f.state_hat_extras.as_ref()).map(|v| v as f32));
    }
    // Images, one per frame (PH2D has no frames without one).
    let mut ir = hp_episode::ImageReader::open(&dir.join(hp_episode::IMAGES_FILE))
        .map_err(StageError::internal)?;
    let mut rows: Vec<hp_episode::ImageRow> = Vec::new();
    while let Some(r) = ir.next_row().map_err(StageError::internal)? {
        rows.push(r);
    }
    let mut left: Vec<Vec<u8>> = Vec::with_capacity(n);
    let mut right: Vec<Vec<u8>> = Vec::with_capacity(n);
    let mut recoded = 0u64;
    for (i, f) in frames.iter().enumerate() {
        let Some(k) = f.image else {
            return Err(StageError::bad_input(
                dir,
                Some(i as u64),
                "a frame without an image cannot be exported to PH2D",
            ));
        };
        let row = rows.get(k as usize).ok_or_else(|| {
            StageError::bad_input(dir, Some(i as u64), format!("image row {k} is missing"))
        })?;
        let conv = |b: &[u8]| -> Result<Vec<u8>, StageError> {
            match meta.image_channel_order {
                ChannelOrder::Bgr => Ok(b.to_vec()),
                ChannelOrder::Rgb => swapped(b, quality)
                    .map_err(|e| StageError::bad_input(dir, Some(i as u64), e.to_string())),
            }
        };
        let l = conv(&row.left)?;
        // Mono recordings repeat the left image as the right, as the authors do.
        let r = match &row.right {
            Some(b) => conv(b)?,
            None => l.clone(),
        };
        recoded += (meta.image_channel_order == ChannelOrder::Rgb) as u64;
        left.push(l);
        right.push(r);
    }
    report.count("frames_exported", n as u64);
    report.count("images_reencoded", recoded);
    let pad = |imgs: &[Vec<u8>], cam: usize| -> (usize, Vec<u8>) {
        let longest = imgs.iter().map(Vec::len).max().unwrap_or(0);
        let len = meta
            .jpeg_row_len
            .get(cam)
            .map_or(longest, |&l| (l as usize).max(longest));
        let mut out = vec![0u8; imgs.len() * len];
        for (i, im) in imgs.iter().enumerate() {
            out[i * len..i * len + im.len()].copy_from_slice(im);
        }
        (len, out)
    };
    let (ll, lbuf) = pad(&left, 0);
    let (rl, rbuf) = pad(&right, 1);
    let file_name = meta
        .source
        .files
        .keys()
        .find(|k| k.starts_with("processed_episode_") && k.ends_with(".hdf5"))
        .cloned()
        .unwrap_or_else(|| "processed_episode_0.hdf5".into());
    let out = job.output_dir("ph2d")?.join(file_name);
    let f = hdf5::File::create(&out).map_err(StageError::internal)?;
    f.new_dataset::<f32>()
        .shape([n, HAT_DIM])
        .create("action")
        .map_err(StageError::internal)?
        .write_raw(&action)
        .map_err(StageError::internal)?;
    f.new_dataset::<f32>()
        .shape([n, HAT_DIM])
        .create("observation.state")
        .map_err(StageError::internal)?
        .write_raw(&state)
        .map_err(StageError::internal)?;
    f.new_dataset::<u8>()
        .shape([n, ll])
        .create("observation.image.left")
        .map_err(StageError::internal)?
        .write_raw(&lbuf)
        .map_err(StageError::internal)?;
    f.new_dataset::<u8>()
        .shape([n, rl])
        .create("observation.image.right")
        .map_err(StageError::internal)?
        .write_raw(&rbuf)
        .map_err(StageError::internal)?;
    let attr_str = |name: &str, v: &str| -> Result<(), StageError> {
        let s: hdf5::types::VarLenUnicode = v.parse().map_err(StageError::internal)?;
        f.new_attr::<hdf5::types::VarLenUnicode>()
            .create(name)
            .map_err(StageError::internal)?
            .write_scalar(&s)
            .map_err(StageError::internal)
    };
    attr_str("description", meta.description.as_deref().unwrap_or(""))?;
    let emb = meta
        .source
        .attrs
        .get("embodiment")
        .and_then(|v| v.as_str())
        .map(str::to_string)
        .unwrap_or_else(|| {
            if meta.is_human() {
                "human".into()
            } else {
                meta.embodiment.clone()
            }
        });
    attr_str("embodiment", &emb)?;
    let sim = meta
        .source
        .attrs
        .get("sim")
        .and_then(|v| v.as_bool())
        .unwrap_or(false);
    f.new_attr::<bool>()
        .create("sim")
        .map_err(StageError::internal)?
        .write_scalar(&sim)
        .map_err(StageError::internal)?;
    Ok(())
}
