//! Frames: one per (left) image, or one per joint state without cameras, each with the
//! nearest joint state (and right image) within the sync tolerance.

use hp_core::StageError;
use hp_core::timeline::nearest;

use crate::params::Params;
use crate::read::Streams;

/// A frame before its state is computed: indices into the streams.
pub struct PendingFrame {
    pub t_ns: i64,
    pub joint: usize,
    pub left: Option<usize>,
    pub right: Option<usize>,
}

pub struct Synced {
    pub frames: Vec<PendingFrame>,
    /// Images with no joint state (or right image) within the tolerance.
    pub unsynced: u64,
    pub bad_jpeg: u64,
    /// Width, height of the left camera's images.
    pub image_size: Option<(u32, u32)>,
}

/// Largest accepted image side (a header claiming more is damage, not a camera).
const MAX_SIDE: u32 = 8192;

pub fn frames(s: &Streams, prm: &Params, file_label: &str) -> Result<Synced, StageError> {
    let tol_ns = prm.tol_ns;
    let images = &prm.topics.images;
    let mut out = Synced {
        frames: Vec::new(),
        unsynced: 0,
        bad_jpeg: 0,
        image_size: None,
    };
    if images.is_empty() {
        for (i, j) in s.joints.iter().enumerate() {
            out.frames.push(PendingFrame {
                t_ns: j.t_ns,
                joint: i,
                left: None,
                right: None,
            });
        }
        return Ok(out);
    }
    for (li, img) in s.cams[0].iter().enumerate() {
        let Some(size) = hp_episode::jpeg_size(&img.data) else {
            out.bad_jpeg += 1;
            continue;
        };
        if size.0 > MAX_SIDE || size.1 > MAX_SIDE {
            out.bad_jpeg += 1;
            continue;
        }
        if let Some(prev) = out.image_size
            && prev != size
        {
            return Err(StageError::bad_input(
                file_label,
                Some(li as u64),
                format!(
                    "{}: image size changes from {}x{} to {}x{}",
                    images[0], prev.0, prev.1, size.0, size.1
                ),
            ));
        }
        out.image_size = Some(size);
        let Some((ji, d)) = nearest(&s.joints, img.t_ns, |j| j.t_ns) else {
            continue;
        };
        if d > tol_ns {
            out.unsynced += 1;
            continue;
        }
        let right = if images.len() == 2 {
            match nearest(&s.cams[1], img.t_ns, |i| i.t_ns) {
                // The right eye's header says the left eye's size (a stereo pair), else
                // it is undecodable for this episode (never an unchecked size).
                Some((ri, d))
                    if d <= tol_ns && hp_episode::jpeg_size(&s.cams[1][ri].data) == Some(size) =>
                {
                    Some(ri)
                }
                Some((_, d)) if d <= tol_ns => {
                    out.bad_jpeg += 1;
                    continue;
                }
                _ => {
                    out.unsynced += 1;
                    continue;
                }
            }
        } else {
            None
        };
        out.frames.push(PendingFrame {
            t_ns: img.t_ns,
            joint: ji,
            left: Some(li),
            right,
        });
    }
    Ok(out)
}
