//! The model's image input from an image-table row's JPEGs. With the frozen DINOv2 (HAT):
//! the camera maps (K, C_in, h, w) by the feature strategy, computed with no gradient.
//! With a trainable backbone (ResNet-18, ACT): the (K, 3, H, W) ImageNet-normalised
//! pixels, which the model's backbone turns into maps inside the step. Results are kept
//! in a cache bounded by `feature_cache_mb` (oldest first out), keyed by (shard, image
//! row): PH2D's patch tokens would be ~2 TB in f16, so encoding online is the path that
//! scales, and the cache holds what a run revisits.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{Device, Tensor};
use hp_core::StageError;
use hp_dinov2::features::FrameFile;
use hp_policy::vision::ImageEncoder;
use hp_policy::{FeatureStrategy, PolicyConfig};

use crate::data::{Cache, Store};

/// The `encode` stage's feature files (`hp.features/1`, one per episode), used for the
/// stored image (variant 0) of an episode they cover when they fit the model: the same
/// grid, the same DINOv2 weights (by digest), the tensors the strategy needs. Anything
/// else is encoded online, with one warning per episode saying why. Only headers are
/// held; each use reads one frame's bytes.
pub struct Precomputed {
    files: BTreeMap<String, PathBuf>,
    opened: BTreeMap<String, Option<FrameFile>>,
    model_digest: String,
    pub used: u64,
    pub warnings: Vec<String>,
}

impl Precomputed {
    pub fn new(files: BTreeMap<String, PathBuf>, model_digest: String) -> Precomputed {
        Precomputed {
            files,
            opened: BTreeMap::new(),
            model_digest,
            used: 0,
            warnings: Vec::new(),
        }
    }

    fn file(&mut self, c: &PolicyConfig, episode: &str) -> Option<&FrameFile> {
        if !self.opened.contains_key(episode) {
            let path = self.files.get(episode)?;
            let checked = FrameFile::open(path).and_then(|f| {
                let grid = format!("{}x{}", c.grid[0], c.grid[1]);
                let got = |k: &str| f.metadata.get(k).cloned().unwrap_or_default();
                if got("grid") != grid {
                    return Err(format!("grid {} ≠ the model's {grid}", got("grid")));
                }
                if got("model_digest") != self.model_digest {
                    return Err("made with other DINOv2 weights (model_digest)".into());
                }
                Ok(f)
            });
            let entry = match checked {
                Ok(f) => Some(f),
                Err(why) => {
                    let w = format!("episode `{episode}`: encode features not used: {why}");
                    tracing::warn!("{w}");
                    self.warnings.push(w);
                    None
                }
            };
            self.opened.insert(episode.to_string(), entry);
        }
        self.opened.get(episode).and_then(Option::as_ref)
    }

    /// The maps of frame `frame` of `episode`, or `None` (not covered or not fitting).
    fn maps(
        &mut self,
        c: &PolicyConfig,
        episode: &str,
        frame: i32,
    ) -> Result<Option<Tensor>, StageError> {
        let Some(f) = self.file(c, episode) else {
            return Ok(None);
        };
        let cameras: Vec<String> = f
            .metadata
            .get("cameras")
            .map(|s| s.split(',').map(str::to_string).collect())
            .unwrap_or_default();
        let read = || -> Result<Tensor, String> {
            let frame = usize::try_from(frame).map_err(|_| format!("frame {frame}"))?;
            let mut tensors = HashMap::new();
            for cam in &cameras {
                for (patch, cls) in hp_policy::features::sources(c.feature_strategy, cam) {
                    for name in std::iter::once(patch).chain(cls) {
                        // Block 11 with the final norm is the last layer: either name.
                        let alias = name
                            .replace(".patch", ".inter11.patch")
                            .replace(".cls", ".inter11.cls");
                        let found = [&name, &alias]
                            .into_iter()
                            .find(|n| f.frames(n).is_some())
                            .ok_or_else(|| format!("no `{name}` (encode `outputs`)"))?;
                        tensors.insert(name.clone(), f.frame(found, frame)?);
                    }
                }
            }
            hp_policy::features::frame_maps(c, &tensors, &cameras, 0).map_err(|e| e.to_string())
        };
        match read() {
            Ok(t) => {
                self.used += 1;
                Ok(Some(t))
            }
            Err(why) => {
                let w = format!("episode `{episode}`: encode features not used: {why}");
                tracing::warn!("{w}");
                self.warnings.push(w);
                self.opened.insert(episode.to_string(), None);
                Ok(None)
            }
        }
    }
}

pub struct Encoder {
    /// JPEGs → the model's input (`hp_policy::vision`).
    pub vision: ImageEncoder,
    /// The `encode` stage's features, where given.
    pub pre: Option<Precomputed>,
    cache: Cache<(usize, i32), Tensor>,
    device: Device,
}

impl Encoder {
    /// The pixel source of a trainable backbone (no encoder weights).
    pub fn pixels(cache_mb: f64, device: &Device) -> Encoder {
        Encoder {
            vision: ImageEncoder::pixels(device),
            pre: None,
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
        Ok(Encoder {
            vision: ImageEncoder::dinov2(weights, strategy, device)
                .map_err(|e| StageError::bad_input(weights, None, e.to_string()))?,
            pre: None,
            cache: Cache::new((cache_mb.max(0.0) * 1e6) as usize),
            device: device.clone(),
        })
    }

    pub fn stats(&self) -> (u64, u64) {
        (self.cache.hits, self.cache.misses)
    }

    /// The maps of image row `row` of episode `episode`'s shard.
    pub fn maps(
        &mut self,
        store: &mut Store,
        c: &PolicyConfig,
        (episode, shard): (&str, usize),
        row: i32,
        bgr: bool,
    ) -> Result<Arc<Tensor>, StageError> {
        if let Some(t) = self.cache.get(&(shard, row)) {
            return Ok(t);
        }
        let image = store.image(shard, row)?;
        if image.variant == 0
            && let Some(pre) = &mut self.pre
            && let Some(maps) = pre.maps(c, episode, image.source_image)?
        {
            let maps = maps
                .to_device(&self.device)
                .map_err(StageError::from_error)?;
            let bytes = maps.elem_count() * 4;
            let maps = Arc::new(maps);
            self.cache.insert((shard, row), maps.clone(), bytes);
            return Ok(maps);
        }
        let path = &store.index.files[shard].1;
        let maps = self
            .vision
            .maps_jpeg(c, &image.left, image.right.as_deref(), bgr)
            .map_err(|e| StageError::bad_input(path, None, format!("image row {row}: {e}")))?;
        let bytes = maps.elem_count() * 4;
        let maps = Arc::new(maps);
        self.cache.insert((shard, row), maps.clone(), bytes);
        Ok(maps)
    }
}
