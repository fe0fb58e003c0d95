//! What `export-lerobot` (the reduce that writes the LeRobot dataset) and `lerobot-videos`
//! (the map that encodes one episode's cameras ahead of it) share, so that a video made
//! by either is the same bytes:
//!
//! - `video`: one camera → an mp4 by the `ffmpeg` binary, deterministic;
//! - `camera`: lerobot's image statistics, mergeable across episodes;
//! - [`encode_episode`]: an episode's frames → one mp4 per camera, with the image
//!   statistics of the frames lerobot samples;
//! - [`EpisodeVideos`]: the `hp.lerobot-videos/1` sidecar (`videos.json`) of the map's
//!   output, which says how its videos were encoded so the reduce reuses them only when
//!   it would have encoded the same (`schemas/lerobot.v3.md`).

use std::path::{Path, PathBuf};

use hp_core::{Job, ParamType, StageDescription, StageError};
use hp_episode::{ChannelOrder, EpisodeMeta, Frame, ImageReader, ImageRow};
use serde::{Deserialize, Serialize};
use serde_json::json;

pub mod camera;
pub mod video;

pub use camera::{Camera, sample_indices};
pub use video::{Codec, Filters};

/// The map's output schema: an episode's encoded cameras and how they were made.
pub const VIDEOS_SCHEMA: &str = "hp.lerobot-videos/1";
/// The sidecar in that output.
pub const VIDEOS_FILE: &str = "videos.json";

/// The encoder parameters both stages take, with the same defaults (lerobot's).
pub fn codec_params(d: StageDescription) -> StageDescription {
    d.param(
        "fps",
        ParamType::Int,
        Some(json!(30)),
        "the dataset's frame rate; timestamps are frame_index / fps",
    )
    .param(
        "vcodec",
        ParamType::String,
        Some(json!("h264")),
        "h264 (libx264) or libsvtav1 (lerobot's default)",
    )
    .param(
        "crf",
        ParamType::Int,
        Some(json!(23)),
        "the encoder's constant rate factor (lower: better quality, larger files)",
    )
    .param(
        "x264_preset",
        ParamType::String,
        Some(json!("medium")),
        "h264 only: x264's preset (ultrafast … veryslow; lerobot: x264's default, medium)",
    )
    .param(
        "gop",
        ParamType::Int,
        Some(json!(2)),
        "keyframe interval in frames (lerobot: 2)",
    )
}

/// The `fps` and codec parameters of a job, checked.
pub fn codec_from_job(job: &Job) -> Result<(i64, Codec), StageError> {
    let fps = job.param_i64("fps")?;
    if !(1..=1000).contains(&fps) {
        return Err(StageError::internal(format!("fps {fps}: not in 1..=1000")));
    }
    let codec = Codec {
        name: job.param_str("vcodec")?.to_string(),
        crf: job.param_i64("crf")?,
        x264_preset: job.param_str("x264_preset")?.to_string(),
        gop: job.param_i64("gop")?.max(1),
    };
    codec.check()?;
    Ok((fps, codec))
}

/// The `image_size` parameter both stages take: `[width, height]` (2..=8192 each), or
/// `None` for `[]`.
pub fn image_size_from_job(job: &Job) -> Result<Option<(u32, u32)>, StageError> {
    let asked: Vec<i64> = job
        .param("image_size")?
        .as_array()
        .map(|a| a.iter().filter_map(serde_json::Value::as_i64).collect())
        .unwrap_or_default();
    match asked.as_slice() {
        [] => Ok(None),
        [w, h] if (2..=8192).contains(w) && (2..=8192).contains(h) => {
            Ok(Some((*w as u32, *h as u32)))
        }
        other => Err(StageError::internal(format!(
            "image_size {other:?}: give [width, height] (2..=8192) or []"
        ))),
    }
}

/// The `hp.lerobot-videos/1` sidecar: one episode's cameras as `lerobot-videos` encoded
/// them. `export-lerobot` copies the videos only if every field it checks is what it
/// would have used itself; otherwise it encodes the episode again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeVideos {
    pub schema: String,
    /// The episode's id.
    pub episode: String,
    /// BLAKE3 of the episode's `frames.parquet` and `images.parquet` (its sidecar's
    /// digests): the videos belong to exactly this content.
    pub frames_blake3: String,
    pub images_blake3: String,
    /// Frames encoded (the episode's frame count; a frame without an image shows the
    /// last one before it).
    pub frames: u64,
    pub fps: i64,
    pub codec: Codec,
    /// The size every camera was encoded at.
    pub width: u32,
    pub height: u32,
    /// The files, one per camera the episode has (`left.mp4`, then `right.mp4`).
    pub files: Vec<String>,
    /// lerobot's image statistics of each camera, in the order of `files`.
    pub image_stats: Vec<Camera>,
}

impl EpisodeVideos {
    pub fn read(dir: &Path) -> Result<EpisodeVideos, String> {
        let path = dir.join(VIDEOS_FILE);
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let v: EpisodeVideos =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        hp_core::schema::check_compatible(VIDEOS_SCHEMA, &v.schema)?;
        if v.image_stats.len() != v.files.len() {
            return Err(format!(
                "{}: {} files but {} image statistics",
                path.display(),
                v.files.len(),
                v.image_stats.len()
            ));
        }
        Ok(v)
    }
}

/// The episode's digest of one of its files (`frames.parquet`, `images.parquet`), as its
/// sidecar records it; empty if it records none.
pub fn file_digest(meta: &EpisodeMeta, file: &str) -> String {
    meta.digests.get(file).cloned().unwrap_or_default()
}

/// The size an episode's first image has, from its header.
fn first_image_size(dir: &Path) -> Option<(u32, u32)> {
    let mut r = ImageReader::open(&dir.join(hp_episode::IMAGES_FILE)).ok()?;
    let row = r.next_row().ok()??;
    hp_episode::jpeg_size(&row.left)
}

/// The size an episode's images have: its sidecar's, else its first image's.
pub fn native_size(dir: &Path, meta: &EpisodeMeta) -> Option<(u32, u32)> {
    meta.image_size
        .map(|[w, h]| (w, h))
        .or_else(|| first_image_size(dir))
}

/// Image rows by index, read forward (frames reference non-decreasing rows: one per
/// frame, or the nearest source frame's after `slow`); a step back reopens the file.
struct Rows {
    path: PathBuf,
    reader: ImageReader,
    next: u32,
    current: Option<(u32, ImageRow)>,
}

impl Rows {
    fn open(dir: &Path) -> Result<Rows, StageError> {
        let path = dir.join(hp_episode::IMAGES_FILE);
        let reader = ImageReader::open(&path)
            .map_err(|e| StageError::bad_input(&path, None, e.to_string()))?;
        Ok(Rows {
            path,
            reader,
            next: 0,
            current: None,
        })
    }

    fn get(&mut self, k: u32) -> Result<&ImageRow, StageError> {
        if self.current.as_ref().is_some_and(|(i, _)| *i == k) {
            return Ok(&self.current.as_ref().expect("checked").1);
        }
        if k < self.next {
            self.reader = ImageReader::open(&self.path)
                .map_err(|e| StageError::bad_input(&self.path, None, e.to_string()))?;
            self.next = 0;
        }
        loop {
            let row = self
                .reader
                .next_row()
                .map_err(|e| StageError::bad_input(&self.path, None, e.to_string()))?
                .ok_or_else(|| {
                    StageError::bad_input(&self.path, None, format!("image row {k} is missing"))
                })?;
            self.next += 1;
            if self.next - 1 == k {
                self.current = Some((k, row));
                return Ok(&self.current.as_ref().expect("just set").1);
            }
        }
    }
}

/// The JPEG camera `ci` (0 left, 1 right) shows for an image row: a mono row's left image
/// on both.
fn camera_jpeg(row: &ImageRow, ci: usize) -> &[u8] {
    match (ci, &row.right) {
        (1, Some(r)) => r,
        _ => &row.left,
    }
}

/// What encoding an episode gave besides its videos.
pub struct Encoded {
    /// Frames without an image of their own (they show the last one before them).
    pub images_held: u64,
    /// lerobot's image statistics, one per output.
    pub image_stats: Vec<Camera>,
}

/// Encode an episode's frames, camera `i` (0 left, 1 right; a mono episode's left on
/// both) to `outs[i]`, all cameras' ffmpeg processes fed together, scaled to `scale_to`
/// if given; and collect lerobot's image statistics of the sampled frames.
pub fn encode_episode(
    dir: &Path,
    meta: &EpisodeMeta,
    frames: &[Frame],
    outs: &[PathBuf],
    fps: i64,
    codec: &Codec,
    scale_to: Option<(u32, u32)>,
) -> Result<Encoded, StageError> {
    let bgr = meta.image_channel_order == ChannelOrder::Bgr;
    let mut encoders = Vec::new();
    for out in outs {
        let f = Filters {
            swap_rb: bgr,
            scale_to,
        };
        encoders.push(video::Encoder::spawn(out, fps, codec, &f)?);
    }
    let mut image_stats: Vec<Camera> = outs.iter().map(|_| Camera::new()).collect();
    let mut images_held = 0;
    let sampled = sample_indices(frames.len());
    let mut next_sample = sampled.iter().peekable();
    let mut rows = Rows::open(dir)?;
    // A frame without an image shows the last one before it (or the first after).
    let first = frames.iter().find_map(|f| f.image);
    let mut last = first;
    for (k, f) in frames.iter().enumerate() {
        let idx = match f.image {
            Some(i) => {
                last = Some(i);
                i
            }
            None => {
                images_held += 1;
                last.ok_or_else(|| StageError::bad_input(dir, Some(k as u64), "no image"))?
            }
        };
        let row = rows.get(idx)?;
        for (ci, enc) in encoders.iter_mut().enumerate() {
            enc.push(camera_jpeg(row, ci))?;
        }
        while next_sample.peek().is_some_and(|&&s| s == k) {
            next_sample.next();
            for (ci, st) in image_stats.iter_mut().enumerate() {
                let mut img = hp_episode::jpeg::decode_rgb(camera_jpeg(row, ci))
                    .map_err(|x| StageError::bad_input(dir, Some(k as u64), x.to_string()))?;
                if bgr {
                    hp_episode::jpeg::swap_rb(&mut img.px);
                }
                st.add(&img.px, img.w, img.h);
            }
        }
    }
    for enc in encoders {
        enc.finish()?;
    }
    Ok(Encoded {
        images_held,
        image_stats,
    })
}
