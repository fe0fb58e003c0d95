//! The model's image input for one frame, from its cameras' JPEGs or RGB pixels: what
//! training, evaluation and rollouts all feed the policy.
//!
//! With the frozen DINOv2 (HAT): the camera maps (K, C_in, h, w) by the feature strategy,
//! the images resized to the patch grid in pixels (`hp_dinov2::preprocess`, the
//! authors' preprocessing). With a trainable backbone (ResNet-18, ACT): the (K, 3, H, W)
//! ImageNet-normalised pixels, which the model's backbone turns into maps. A mono frame's
//! left camera stands in for the right one, as the authors' loader does.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use hp_dinov2::dinov2::{Dinov2, Dinov2Config};
use hp_dinov2::features::Selection;

use crate::{Backbone, FeatureStrategy, PolicyConfig, PolicyError, Result};

/// One camera's decoded image.
pub struct Rgb<'a> {
    pub camera: &'a str,
    pub h: usize,
    pub w: usize,
    /// h·w·3 bytes, row-major.
    pub px: &'a [u8],
}

pub struct ImageEncoder {
    /// `None`: pixels for a trainable backbone.
    pub model: Option<Dinov2>,
    sel: Selection,
    device: Device,
}

impl ImageEncoder {
    /// The pixel source of a trainable backbone (no encoder weights).
    pub fn pixels(device: &Device) -> ImageEncoder {
        ImageEncoder {
            model: None,
            sel: Selection {
                patch: false,
                cls: false,
                intermediate: Vec::new(),
            },
            device: device.clone(),
        }
    }

    /// The frozen DINOv2 ViT-S/14 from a local safetensors file, selecting what
    /// `strategy` reads.
    pub fn dinov2(
        weights: &Path,
        strategy: FeatureStrategy,
        device: &Device,
    ) -> Result<ImageEncoder> {
        let model = Dinov2::load(weights, &Dinov2Config::vit_small(), device)
            .map_err(|e| PolicyError::Input(e.to_string()))?;
        let items: Vec<String> = match strategy {
            FeatureStrategy::ActLinear => vec!["patch".into()],
            FeatureStrategy::Linear => vec!["patch".into(), "cls".into()],
            FeatureStrategy::Linear4 => ["patch", "cls", "inter2", "inter5", "inter8"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
        };
        let sel = Selection::parse(&items).map_err(PolicyError::Input)?;
        Ok(ImageEncoder {
            model: Some(model),
            sel,
            device: device.clone(),
        })
    }

    /// The encoder a checkpoint's model needs: pixels for ResNet-18, DINOv2 from
    /// `weights` otherwise (an error without them).
    pub fn for_model(
        c: &PolicyConfig,
        weights: Option<&Path>,
        device: &Device,
    ) -> Result<ImageEncoder> {
        match (c.backbone, weights) {
            (Backbone::Resnet18, _) => Ok(ImageEncoder::pixels(device)),
            (Backbone::Dinov2, Some(w)) => ImageEncoder::dinov2(w, c.feature_strategy, device),
            (Backbone::Dinov2, None) => Err(PolicyError::Input(
                "a DINOv2 model needs the frozen encoder's weights".into(),
            )),
        }
    }

    /// The frame's input from decoded images (left first; one image = mono).
    pub fn maps_rgb(&self, c: &PolicyConfig, images: &[Rgb<'_>], bgr: bool) -> Result<Tensor> {
        if images.is_empty() {
            return Err(PolicyError::Input("the frame has no image".into()));
        }
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        let mut cameras = Vec::new();
        let mut pixels = Vec::new();
        for img in images {
            // The trainable backbone's input size, or DINOv2's patch grid in pixels.
            let size = match &self.model {
                Some(m) => (
                    c.grid[0] * m.config.patch_size,
                    c.grid[1] * m.config.patch_size,
                ),
                None => (c.image_size[0], c.image_size[1]),
            };
            let x = hp_dinov2::preprocess::frame_to_pixels_at(
                img.px,
                img.h,
                img.w,
                bgr,
                size,
                &self.device,
            )?;
            let Some(model) = &self.model else {
                pixels.push(x.squeeze(0)?);
                continue;
            };
            let f = model
                .forward(&x, &self.sel.intermediate)
                .map_err(|e| PolicyError::Input(e.to_string()))?;
            for (k, v) in hp_dinov2::features::tensors_for(img.camera, &f, &self.sel)
                .map_err(|e| PolicyError::Input(e.to_string()))?
            {
                tensors.insert(k, v);
            }
            cameras.push(img.camera.to_string());
        }
        if self.model.is_some() {
            crate::features::frame_maps(c, &tensors, &cameras, 0)
        } else {
            let views: Vec<&Tensor> = (0..c.cameras)
                .map(|k| pixels.get(k).unwrap_or(&pixels[0]))
                .collect();
            Ok(Tensor::stack(&views, 0)?)
        }
    }

    /// The frame's input from its JPEGs (`bgr`: the bytes decode to B, G, R).
    pub fn maps_jpeg(
        &self,
        c: &PolicyConfig,
        left: &[u8],
        right: Option<&[u8]>,
        bgr: bool,
    ) -> Result<Tensor> {
        let mut decoded = Vec::new();
        for (cam, jpeg) in [("left", Some(left)), ("right", right)] {
            let Some(jpeg) = jpeg else { continue };
            let img = hp_episode::jpeg::decode_rgb(jpeg)
                .map_err(|e| PolicyError::Input(format!("{cam} image: {e}")))?;
            decoded.push((cam, img));
        }
        let views: Vec<Rgb<'_>> = decoded
            .iter()
            .map(|(cam, img)| Rgb {
                camera: cam,
                h: img.h,
                w: img.w,
                px: &img.px,
            })
            .collect();
        self.maps_rgb(c, &views, bgr)
    }
}
