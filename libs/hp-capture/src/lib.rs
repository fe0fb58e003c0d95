//! Capture formats shared by human and robot ingest: the authors' recorded commands
//! (`cmd`) and their video path (`video`: ffmpeg decode, side-by-side split, 4:3 crop,
//! `INTER_AREA` 320×240, JPEG).

pub mod cmd;
pub mod video;

use std::path::{Path, PathBuf};

use hdf5_metno as hdf5;
use hp_core::h5shape::{self, DatasetInfo};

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

/// A dataset's size as its file states it (shape, element size, bytes on disk).
pub fn h5_info(d: &hdf5::Dataset) -> Result<DatasetInfo, String> {
    let dt = d.dtype().map_err(|e| e.to_string())?;
    Ok(DatasetInfo {
        shape: d.shape().iter().map(|&x| x as u64).collect(),
        elem_bytes: dt.size() as u64,
        storage_bytes: d.storage_size(),
    })
}

/// Read a dataset whole once its stated size passes [`h5shape::read_bytes`] (no
/// allocation from a header's word alone).
pub fn read_checked<T: hdf5::H5Type>(d: &hdf5::Dataset, key: &str) -> Result<Vec<T>, String> {
    let i = h5_info(d).map_err(|e| format!("`{key}`: {e}"))?;
    if i.elem_bytes != std::mem::size_of::<T>() as u64 {
        return Err(format!(
            "`{key}` has {}-byte values, expected {}",
            i.elem_bytes,
            std::mem::size_of::<T>()
        ));
    }
    h5shape::read_bytes(key, &i)?;
    d.read_raw::<T>().map_err(|e| format!("`{key}`: {e}"))
}
