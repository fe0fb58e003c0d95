//! `lerobot-videos`: one canonical episode → its cameras as mp4s, encoded exactly as
//! `export-lerobot` encodes them (`hp_lerobot::encode_episode`), with lerobot's image
//! statistics of the sampled frames, and a sidecar (`videos.json`, `hp.lerobot-videos/1`)
//! that says how. Wired to `export-lerobot`'s `videos` input, it makes the export
//! incremental: the export is a reduce and runs again whenever an episode arrives, but it
//! then copies the videos of every episode encoded before instead of encoding them again
//! (its slow part: x264 over every frame of every camera).
//!
//! An episode without cameras or images gets a sidecar with no files (the export
//! quarantines it or writes it without videos, as it decides). The encoding parameters
//! are the export's, with the same defaults; the export checks them (and the episode's
//! digests and size) before it copies, and encodes the episode itself if any differs.

use std::path::PathBuf;
use std::process::ExitCode;

use hp_core::stage::stage_main;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_lerobot::{EpisodeVideos, VIDEOS_FILE, VIDEOS_SCHEMA};
use serde_json::json;

fn description() -> StageDescription {
    let d = StageDescription::new(
        "lerobot-videos",
        1,
        StageKind::Map,
        "one episode's cameras encoded for export-lerobot (which then copies them)",
    )
    .input(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "canonical episode",
    )
    .output(
        "videos",
        PortKind::Episode,
        VIDEOS_SCHEMA,
        "left.mp4 (+ right.mp4 for stereo) and videos.json",
    );
    hp_lerobot::codec_params(d).param(
        "image_size",
        ParamType::IntList,
        Some(json!([])),
        "[width, height] to encode at (export-lerobot's size: its image_size, or the largest its episodes have); []: the episode's own",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let (fps, codec) = hp_lerobot::codec_from_job(job)?;
    let asked = hp_lerobot::image_size_from_job(job)?;
    let ep = job.episode_input("episodes")?;
    let dir = &ep.path;
    let meta =
        hp_episode::read_meta(dir).map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    let frames_path = dir.join(hp_episode::FRAMES_FILE);
    let frames = hp_episode::read_frames(&frames_path)
        .map_err(|e| StageError::bad_input(&frames_path, None, e.to_string()))?;
    let out = job.output_dir("videos")?;
    let native = hp_lerobot::native_size(dir, &meta);
    let has_images = !meta.cameras.is_empty() && frames.iter().any(|f| f.image.is_some());
    // yuv420p needs even sizes (as export-lerobot rounds its cameras').
    let (w, h) = asked.or(native).unwrap_or((0, 0));
    let size = (w & !1, h & !1);
    let mut sidecar = EpisodeVideos {
        schema: VIDEOS_SCHEMA.into(),
        episode: ep.id.clone(),
        frames_blake3: hp_lerobot::file_digest(&meta, hp_episode::FRAMES_FILE),
        images_blake3: hp_lerobot::file_digest(&meta, hp_episode::IMAGES_FILE),
        frames: frames.len() as u64,
        fps,
        codec,
        width: size.0,
        height: size.1,
        files: Vec::new(),
        image_stats: Vec::new(),
    };
    if has_images && native.is_some() {
        let stereo = meta.cameras.iter().any(|c| c == "right");
        let names: &[&str] = if stereo {
            &["left.mp4", "right.mp4"]
        } else {
            &["left.mp4"]
        };
        let outs: Vec<PathBuf> = names.iter().map(|n| out.join(n)).collect();
        let scale = native.filter(|&s| s != size).map(|_| size);
        let enc =
            hp_lerobot::encode_episode(dir, &meta, &frames, &outs, fps, &sidecar.codec, scale)?;
        sidecar.files = names.iter().map(|n| n.to_string()).collect();
        sidecar.image_stats = enc.image_stats;
        report.count("videos_written", outs.len() as u64);
        report.count("frames_encoded", frames.len() as u64 * outs.len() as u64);
        report.count("images_held", enc.images_held);
        report.count("episodes_rescaled", u64::from(scale.is_some()));
    } else {
        report.count("episodes_without_images", 1);
    }
    let path = out.join(VIDEOS_FILE);
    let text = serde_json::to_string(&sidecar).map_err(StageError::from_error)? + "\n";
    std::fs::write(&path, text).map_err(|e| StageError::io(&path, e))
}
