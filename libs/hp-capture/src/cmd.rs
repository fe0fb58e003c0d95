//! The authors' recorded commands (`/action/cmd/*`, `hat-reference.md` §1.1, §1.3): already
//! in the unified frames (z-up world, head translation subtracted from the wrists,
//! keypoints in the Inspire hand-base frame). Loading with tracking-loss detection,
//! repair, and the 54-D vector, shared by human recordings and robot teleop logs.

use hdf5_metno as hdf5;
use hp_core::geometry::{
    quaternion_from_rotation, rot6d_from_rotation, rotation_from_quaternion, slerp,
};
use hp_core::layout::{self, DIM};
use nalgebra::{Matrix3, Rotation3, Vector3};

pub const KEYS: [&str; 5] = [
    "action/cmd/head_mat",
    "action/cmd/rel_left_wrist_mat",
    "action/cmd/rel_right_wrist_mat",
    "action/cmd/rel_left_hand_keypoints",
    "action/cmd/rel_right_hand_keypoints",
];

/// One pose frame: head, left wrist, right wrist as (R, t); 25 keypoints per hand.
#[derive(Clone)]
pub struct Pose {
    pub mats: [(Matrix3<f64>, Vector3<f64>); 3],
    pub kps: [[Vector3<f64>; 25]; 2],
}

/// Why loading failed: the frame (if one is to blame) and the reason.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}{reason}", frame.map(|f| format!("frame {f}: ")).unwrap_or_default())]
pub struct LoadError {
    pub frame: Option<u64>,
    pub reason: String,
}

fn load_err(frame: Option<u64>, reason: impl Into<String>) -> LoadError {
    LoadError {
        frame,
        reason: reason.into(),
    }
}

/// `/obs/timestamp` (s) and one [`Pose`] per frame (`None`: a zero-determinant or
/// non-finite matrix or non-finite keypoints, i.e. lost tracking). `prefix` is the group
/// the keys live under (`""` for the file root). Errors carry the frame, if any.
pub fn load(file: &hdf5::File, prefix: &str) -> Result<(Vec<f64>, Vec<Option<Pose>>), LoadError> {
    let ts_key = format!("{prefix}obs/timestamp");
    let ts = file
        .dataset(&ts_key)
        .map_err(|e| load_err(None, format!("{prefix}/obs/timestamp: {e}")))
        .and_then(|d| crate::read_checked::<f64>(&d, &ts_key).map_err(|e| load_err(None, e)))?;
    let n = ts.len();
    if n < 2 {
        return Err(load_err(None, format!("only {n} pose frames")));
    }
    let mut raw: Vec<Vec<f64>> = Vec::new();
    for (k, key) in KEYS.iter().enumerate() {
        let d = file
            .dataset(key)
            .map_err(|_| load_err(None, format!("no `/{prefix}{key}` dataset")))?;
        let want: Vec<usize> = if k < 3 { vec![n, 4, 4] } else { vec![n, 25, 3] };
        if d.shape() != want {
            return Err(load_err(
                None,
                format!(
                    "`/{prefix}{key}` has shape {:?}, expected {want:?}",
                    d.shape()
                ),
            ));
        }
        raw.push(
            crate::read_checked::<f64>(&d, &format!("/{prefix}{key}"))
                .map_err(|e| load_err(None, e))?,
        );
    }
    if let Some(i) = ts.iter().position(|t| !t.is_finite()) {
        return Err(load_err(Some(i as u64), "/obs/timestamp is not finite"));
    }
    if let Some(i) = (1..n).find(|&i| ts[i] <= ts[i - 1]) {
        return Err(load_err(
            Some(i as u64),
            format!(
                "/obs/timestamp goes backwards or repeats ({} after {})",
                ts[i],
                ts[i - 1]
            ),
        ));
    }
    let poses: Vec<Option<Pose>> = (0..n)
        .map(|i| {
            let mut mats = [(Matrix3::zeros(), Vector3::zeros()); 3];
            for (k, m) in mats.iter_mut().enumerate() {
                let a = &raw[k][i * 16..(i + 1) * 16];
                if !a.iter().all(|v| v.is_finite()) {
                    return None;
                }
                let r = Matrix3::from_fn(|r, c| a[r * 4 + c]);
                if r.determinant().abs() < 1e-6 {
                    return None;
                }
                *m = (r, Vector3::new(a[3], a[7], a[11]));
            }
            let mut kps = [[Vector3::zeros(); 25]; 2];
            for (h, hand) in kps.iter_mut().enumerate() {
                let a = &raw[3 + h][i * 75..(i + 1) * 75];
                if !a.iter().all(|v| v.is_finite()) {
                    return None;
                }
                for (j, p) in hand.iter_mut().enumerate() {
                    *p = Vector3::new(a[j * 3], a[j * 3 + 1], a[j * 3 + 2]);
                }
            }
            Some(Pose { mats, kps })
        })
        .collect();
    Ok((ts, poses))
}

/// Fill bad pose frames: interior runs up to `max_gap` by interpolation, runs touching
/// either end by holding the nearest good frame. Err((first, last)) of a run too long.
pub fn repair(
    poses: &mut [Option<Pose>],
    ts: &[f64],
    max_gap: usize,
) -> Result<(u64, u64), (usize, usize)> {
    let n = poses.len();
    let good: Vec<usize> = (0..n).filter(|&i| poses[i].is_some()).collect();
    if good.is_empty() {
        return Err((0, n - 1));
    }
    let (mut interp, mut held) = (0u64, 0u64);
    let mut i = 0;
    while i < n {
        if poses[i].is_some() {
            i += 1;
            continue;
        }
        let a = i;
        while i < n && poses[i].is_none() {
            i += 1;
        }
        let b = i - 1;
        if b - a + 1 > max_gap {
            return Err((a, b));
        }
        match (a.checked_sub(1), (i < n).then_some(i)) {
            (Some(p), Some(q)) => {
                let (pa, pb) = (
                    poses[p].clone().expect("good"),
                    poses[q].clone().expect("good"),
                );
                for k in a..=b {
                    let s = (ts[k] - ts[p]) / (ts[q] - ts[p]);
                    poses[k] = Some(lerp_pose(&pa, &pb, s));
                    interp += 1;
                }
            }
            (Some(p), None) => {
                let v = poses[p].clone();
                for slot in poses.iter_mut().take(b + 1).skip(a) {
                    *slot = v.clone();
                    held += 1;
                }
            }
            (None, Some(q)) => {
                let v = poses[q].clone();
                for slot in poses.iter_mut().take(b + 1).skip(a) {
                    *slot = v.clone();
                    held += 1;
                }
            }
            (None, None) => unreachable!("there is a good frame"),
        }
    }
    Ok((interp, held))
}

pub fn lerp_pose(a: &Pose, b: &Pose, s: f64) -> Pose {
    let mut out = a.clone();
    for k in 0..3 {
        let ra = quaternion_from_rotation(&Rotation3::from_matrix_unchecked(a.mats[k].0));
        let rb = quaternion_from_rotation(&Rotation3::from_matrix_unchecked(b.mats[k].0));
        let r = rotation_from_quaternion(&slerp(&ra, &rb, s));
        out.mats[k] = (*r.matrix(), a.mats[k].1 * (1.0 - s) + b.mats[k].1 * s);
    }
    for h in 0..2 {
        for j in 0..25 {
            out.kps[h][j] = a.kps[h][j] * (1.0 - s) + b.kps[h][j] * s;
        }
    }
    out
}

/// The stored command (already in the unified frames) as a 54-D vector.
pub fn unified(p: &Pose) -> [f64; DIM] {
    let mut u = [0.0; DIM];
    let put = |u: &mut [f64; DIM], name: &str, v: &[f64]| {
        let f = layout::field(name).expect("field");
        u[f.offset..f.offset + f.len].copy_from_slice(v);
    };
    let r6 = |m: &Matrix3<f64>| rot6d_from_rotation(&Rotation3::from_matrix_unchecked(*m));
    put(&mut u, "head_rot6d", &r6(&p.mats[0].0));
    for (k, side) in [(1, "left"), (2, "right")] {
        put(&mut u, &format!("{side}_wrist_rot6d"), &r6(&p.mats[k].0));
        put(
            &mut u,
            &format!("{side}_wrist_pos_m"),
            p.mats[k].1.as_slice(),
        );
        for (fi, finger) in ["thumb", "index", "middle", "ring", "pinky"]
            .iter()
            .enumerate()
        {
            let tip = p.kps[k - 1][hp_core::human::WEBXR_TIPS[fi]];
            put(
                &mut u,
                &format!("{side}_{finger}_tip_pos_m"),
                tip.as_slice(),
            );
        }
    }
    u
}
