//! Capture formats shared by human and robot ingest: the authors' recorded commands
//! (`cmd`) and their video path (`video`: ffmpeg decode, side-by-side split, 4:3 crop,
//! `INTER_AREA` 320×240, JPEG).

pub mod cmd;
pub mod video;

use std::path::{Path, PathBuf};

/// A companion file of an episode: the manifest's `with` entry for `role`, else the
/// authors' naming beside the main file (`<stem><suffix>`, e.g. `_stereo.mp4`).
pub fn companion(ep: &hp_core::EpisodeInput, role: &str, suffix: &str) -> PathBuf {
    if let Some(p) = ep.companions.get(role) {
        return p.clone();
    }
    let stem = ep
        .path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    ep.path.with_file_name(format!("{stem}{suffix}"))
}

/// A path's file name, for messages that must not depend on where the input lives.
pub fn name_of(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}
