//! The model's image input from an image-table row's JPEGs. With the frozen DINOv2 (HAT):
//! the camera maps (K, C_in, h, w) by the feature strategy, computed with no gradient.
//! With a trainable backbone (ResNet-18, ACT): the (K, 3, H, W) ImageNet-normalised
//! pixels, which the model's backbone turns into maps inside the step. Results are kept
//! in a cache bounded by `feature_cache_mb` (oldest first out), keyed by (shard, image
//! row): PH2D's patch tokens would be ~2 TB in f16, so encoding online is the path that
//! scales, and the cache holds what a run revisits.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use hp_core::StageError;
use hp_dinov2::dinov2::{Dinov2, Dinov2Config};
use hp_dinov2::features::Selection;
use hp_policy::{FeatureStrategy, PolicyConfig};

use crate::data::{Cache, Store};

pub struct Encoder {
    /// `None`: pixels for a trainable backbone.
    pub model: Option<Dinov2>,
    sel: Selection,
    cache: Cache<(usize, i32), Tensor>,
    device: Device,
}

impl Encoder {
    /// The pixel source of a trainable backbone (no encoder weights).
    pub fn pixels(cache_mb: f64, device: &Device) -> Encoder {
        Encoder {
            model: None,
            sel: Selection {
                patch: false,
                cls: false,
                intermediate: Vec::new(),
            },
            cache: Cache::new((cache_mb.max(0.0) * 1e6) as usize),
            device: device.clone(),
        }
    }

    pub fn load(
        weights: &Path,
        strategy: FeatureStrategy,
        cache_mb: f64,
        device: &Device,
    ) -> Result<Encoder, StageError> {
        let model = Dinov2::load(weights, &Dinov2Config::vit_small(), device)
            .map_err(StageError::from_error)?;
        let items: Vec<String> = match strategy {
            FeatureStrategy::ActLinear => vec!["patch".into()],
            FeatureStrategy::Linear => vec!["patch".into(), "cls".into()],
            FeatureStrategy::Linear4 => ["patch", "cls", "inter2", "inter5", "inter8"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
        };
        let sel = Selection::parse(&items).map_err(StageError::internal)?;
        Ok(Encoder {
            model: Some(model),
            sel,
            cache: Cache::new((cache_mb.max(0.0) * 1e6) as usize),
            device: device.clone(),
        })
    }

    pub fn stats(&self) -> (u64, u64) {
        (self.cache.hits, self.cache.misses)
    }

    /// The maps of image row `row` of an episode's shard.
    pub fn maps(
        &mut self,
        store: &mut Store,
        c: &PolicyConfig,
        shard: usize,
        row: i32,
        bgr: bool,
    ) -> Result<Arc<Tensor>, StageError> {
        if let Some(t) = self.cache.get(&(shard, row)) {
            return Ok(t);
        }
        let (left, right) = store.image(shard, row)?;
        let path = &store.index.files[shard].1.clone();
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        let mut cameras = vec!["left".to_string()];
        let mut pixels = Vec::new();
        for (cam, jpeg) in [("left", Some(&left)), ("right", right.as_ref())] {
            let Some(jpeg) = jpeg else { continue };
            let img = hp_episode::jpeg::decode_rgb(jpeg).map_err(|e| {
                StageError::bad_input(path, None, format!("image row {row} {cam}: {e}"))
            })?;
            let Some(model) = &self.model else {
                let size = (c.image_size[0], c.image_size[1]);
                let x = hp_dinov2::preprocess::frame_to_pixels_at(
                    &img.px,
                    img.h,
                    img.w,
                    bgr,
                    size,
                    &self.device,
                )
                .map_err(StageError::from_error)?;
                pixels.push(x.squeeze(0).map_err(StageError::from_error)?);
                continue;
            };
            let p = model.config.patch_size;
            let size = (c.grid[0] * p, c.grid[1] * p);
            let x = hp_dinov2::preprocess::frame_to_pixels_at(
                &img.px,
                img.h,
                img.w,
                bgr,
                size,
                &self.device,
            )
            .map_err(StageError::from_error)?;
            let f = model
                .forward(&x, &self.sel.intermediate)
                .map_err(StageError::from_error)?;
            for (k, v) in hp_dinov2::features::tensors_for(cam, &f, &self.sel)
                .map_err(StageError::from_error)?
            {
                tensors.insert(k, v);
            }
            if cam == "right" {
                cameras.push("right".into());
            }
        }
        let maps = if self.model.is_some() {
            hp_policy::features::frame_maps(c, &tensors, &cameras, 0)
                .map_err(StageError::from_error)?
        } else {
            // A mono episode's left camera stands in for the right one, as for the maps.
            let views: Vec<&Tensor> = (0..c.cameras)
                .map(|k| pixels.get(k).unwrap_or(&pixels[0]))
                .collect();
            Tensor::stack(&views, 0).map_err(StageError::from_error)?
        };
        let bytes = maps.elem_count() * 4;
        let maps = Arc::new(maps);
        self.cache.insert((shard, row), maps.clone(), bytes);
        Ok(maps)
    }
}
