//! Capture formats shared by human and robot ingest: the authors' recorded commands
//! (`cmd`) and their video path (`video`: ffmpeg decode, side-by-side split, 4:3 crop,
//! `INTER_AREA` 320×240, JPEG).

pub mod cmd;
pub mod video;
