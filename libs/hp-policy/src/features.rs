//! Camera feature maps for the model from frozen DINOv2 outputs (`hp.features/1` tensors
//! as the `encode` stage writes them), per `feature_strategy`:
//! `ACT_linear` = the last layer's patch tokens; `linear` = `[patch, cls]` with the CLS
//! token broadcast to every patch; `linear4` = `[patch_k, cls_k]` for blocks 2, 5, 8, 11
//! in that order (block 11 with the final norm is the last layer: `inter11` or, when it
//! was not written separately, `patch`/`cls`).

use std::collections::HashMap;

use candle_core::{DType, Tensor};

use crate::config::{FeatureStrategy, PolicyConfig};
use crate::{PolicyError, Result};

/// The (patch, cls) tensor names of each block a strategy reads, for one camera.
pub fn sources(strategy: FeatureStrategy, camera: &str) -> Vec<(String, Option<String>)> {
    let last = (format!("{camera}.patch"), Some(format!("{camera}.cls")));
    match strategy {
        FeatureStrategy::ActLinear => vec![(last.0, None)],
        FeatureStrategy::Linear => vec![last],
        FeatureStrategy::Linear4 => [2, 5, 8]
            .iter()
            .map(|k| {
                (
                    format!("{camera}.inter{k}.patch"),
                    Some(format!("{camera}.inter{k}.cls")),
                )
            })
            .chain([last])
            .collect(),
    }
}

fn tensor<'a>(t: &'a HashMap<String, Tensor>, name: &str) -> Result<&'a Tensor> {
    let alias = name
        .replace(".patch", ".inter11.patch")
        .replace(".cls", ".inter11.cls");
    t.get(name)
        .or_else(|| t.get(&alias))
        .ok_or_else(|| PolicyError::Input(format!("the features lack `{name}`")))
}

/// One camera's map for frame `frame`: (C_in, h, w) f32.
pub fn camera_map(
    c: &PolicyConfig,
    tensors: &HashMap<String, Tensor>,
    camera: &str,
    frame: usize,
) -> Result<Tensor> {
    let [h, w] = c.grid;
    let mut parts = Vec::new();
    for (patch, cls) in sources(c.feature_strategy, camera) {
        let p = tensor(tensors, &patch)?;
        let (t, n, d) = p.dims3()?;
        if frame >= t || n != h * w || d != c.feature_dim {
            return Err(PolicyError::Input(format!(
                "`{patch}` is {:?}; frame {frame} of a ({h}·{w}, {}) grid wanted",
                p.dims(),
                c.feature_dim
            )));
        }
        // (h·w, C) -> (C, h, w)
        let p = p
            .get(frame)?
            .to_dtype(DType::F32)?
            .t()?
            .reshape((d, h, w))?;
        parts.push(p);
        if let Some(cls) = cls {
            let v = tensor(tensors, &cls)?.get(frame)?.to_dtype(DType::F32)?;
            parts.push(
                v.reshape((d, 1, 1))?
                    .broadcast_as((d, h, w))?
                    .contiguous()?,
            );
        }
    }
    Ok(Tensor::cat(&parts, 0)?)
}

/// All cameras of one frame: (K, C_in, h, w). A mono episode's left camera stands in for
/// the right one, as the authors' loader does (`sbs = False`: left = right).
pub fn frame_maps(
    c: &PolicyConfig,
    tensors: &HashMap<String, Tensor>,
    cameras: &[String],
    frame: usize,
) -> Result<Tensor> {
    let names = ["left", "right"];
    let mut maps = Vec::with_capacity(c.cameras);
    for k in 0..c.cameras {
        let cam = cameras
            .iter()
            .find(|n| n.as_str() == names.get(k).copied().unwrap_or(""))
            .or(cameras.first())
            .ok_or_else(|| PolicyError::Input("the episode has no camera".into()))?;
        maps.push(camera_map(c, tensors, cam, frame)?);
    }
    Ok(Tensor::stack(&maps, 0)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn strategies_assemble_their_channels() {
        let dev = Device::Cpu;
        let mut c = PolicyConfig::small();
        c.grid = [2, 3];
        c.feature_dim = 4;
        let mut t = HashMap::new();
        // Frame f, patch p, channel d: 100f + 10p + d; cls: -(100f + d).
        let patch: Vec<f32> = (0..2 * 6 * 4)
            .map(|i| (100 * (i / 24) + 10 * ((i / 4) % 6) + i % 4) as f32)
            .collect();
        let cls: Vec<f32> = (0..2 * 4)
            .map(|i| -((100 * (i / 4) + i % 4) as f32))
            .collect();
        t.insert(
            "left.patch".to_string(),
            Tensor::from_vec(patch, (2, 6, 4), &dev)
                .unwrap()
                .to_dtype(DType::F16)
                .unwrap(),
        );
        t.insert(
            "left.cls".to_string(),
            Tensor::from_vec(cls, (2, 4), &dev).unwrap(),
        );
        c.feature_strategy = FeatureStrategy::ActLinear;
        let m = camera_map(&c, &t, "left", 1).unwrap();
        assert_eq!(m.dims(), &[4, 2, 3]);
        // Channel 2 at row 1, column 0 = patch 3 of frame 1.
        let v: Vec<Vec<Vec<f32>>> = m.to_vec3().unwrap();
        assert_eq!(v[2][1][0], 132.0);
        c.feature_strategy = FeatureStrategy::Linear;
        let m: Vec<Vec<Vec<f32>>> = camera_map(&c, &t, "left", 1).unwrap().to_vec3().unwrap();
        assert_eq!(m.len(), 8);
        assert_eq!(m[5][1][2], -101.0, "cls channel 1 everywhere");
        assert_eq!(m[5][0][0], -101.0);
        // A mono episode: the left camera twice.
        let both = frame_maps(&c, &t, &["left".into()], 0).unwrap();
        assert_eq!(both.dims(), &[2, 8, 2, 3]);
        c.feature_strategy = FeatureStrategy::Linear4;
        let e = camera_map(&c, &t, "left", 0).err().unwrap().to_string();
        assert!(e.contains("left.inter2.patch"), "{e}");
        assert!(camera_map(&c, &t, "left", 2).is_err(), "frame out of range");
    }
}
