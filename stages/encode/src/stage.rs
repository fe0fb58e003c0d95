//! The `encode` stage: a canonical episode's images → one `hp.features/1` file.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use encode::dinov2::{Dinov2, Dinov2Config};
use encode::features::{self, Selection};
use encode::preprocess::frame_to_pixels;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_episode::ChannelOrder;
use serde_json::json;

pub fn description() -> StageDescription {
    StageDescription::new("encode", 1, StageKind::Map, "frozen DINOv2 ViT-S/14 features of every frame's images")
        .input("episodes", PortKind::Episode, hp_episode::SCHEMA, "canonical episode")
        .output("features", PortKind::Episode, features::SCHEMA, "features.safetensors (f16)")
        .param(
            "weights",
            ParamType::Path,
            None,
            "local safetensors in the facebook/dinov2-small layout (a config.json beside it is read); never downloaded",
        )
        .param(
            "outputs",
            ParamType::StringList,
            Some(json!(["patch", "cls"])),
            "any of patch, cls, inter2, inter5, inter8, inter11 (get_intermediate_layers with the final norm)",
        )
        .param("batch", ParamType::Int, Some(json!(8)), "frames per forward pass (bounds memory)")
}

pub fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("episodes")?;
    let dir = &ep.path;
    let weights = std::path::PathBuf::from(job.param_str("weights")?);
    let outputs: Vec<String> = job
        .param("outputs")?
        .as_array()
        .and_then(|a| a.iter().map(|v| v.as_str().map(str::to_string)).collect())
        .ok_or_else(|| StageError::internal("parameter `outputs` is not a string list"))?;
    let sel = Selection::parse(&outputs)
        .map_err(|e| StageError::internal(format!("parameter `outputs`: {e}")))?;
    let batch = job.param_i64("batch")?.clamp(1, 256) as usize;
    let device = Device::Cpu;
    // A wrong weights file is the manifest's fault, not the episode's: internal (exit 2).
    let model = Dinov2::load(&weights, &Dinov2Config::vit_small(), &device)
        .map_err(StageError::internal)?;
    let meta =
        hp_episode::read_meta(dir).map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    let bgr = meta.image_channel_order == ChannelOrder::Bgr;
    let mut ir = hp_episode::ImageReader::open(&dir.join(hp_episode::IMAGES_FILE))
        .map_err(StageError::internal)?;
    let total = ir.len();
    let cameras: Vec<String> = meta.cameras.clone();
    let mut pending: Vec<Vec<Tensor>> = vec![Vec::new(); cameras.len()];
    let mut chunks: BTreeMap<String, Vec<Tensor>> = BTreeMap::new();
    let mut done = 0u64;
    let flush = |pending: &mut Vec<Vec<Tensor>>,
                 chunks: &mut BTreeMap<String, Vec<Tensor>>|
     -> Result<(), StageError> {
        for (c, cam) in cameras.iter().enumerate() {
            if pending[c].is_empty() {
                continue;
            }
            let x = Tensor::cat(&pending[c], 0).map_err(StageError::internal)?;
            pending[c].clear();
            let f = model
                .forward(&x, &sel.intermediate)
                .map_err(StageError::internal)?;
            for (name, t) in features::tensors_for(cam, &f, &sel).map_err(StageError::internal)? {
                chunks.entry(name).or_default().push(t);
            }
        }
        Ok(())
    };
    let mut frame = 0u64;
    while let Some(row) = ir.next_row().map_err(StageError::internal)? {
        let imgs: Vec<&[u8]> = match (&row.right, cameras.len()) {
            (Some(r), 2) => vec![&row.left, r],
            (None, 2) => vec![&row.left, &row.left],
            _ => vec![&row.left],
        };
        for (c, jpeg) in imgs.into_iter().enumerate() {
            let img = hp_episode::jpeg::decode_rgb(jpeg).map_err(|e| {
                StageError::bad_input(dir, Some(frame), format!("{} image: {e}", cameras[c]))
            })?;
            let x = frame_to_pixels(&img.px, img.h, img.w, bgr, &device)
                .map_err(StageError::internal)?;
            pending[c].push(x);
        }
        frame += 1;
        if pending[0].len() >= batch {
            flush(&mut pending, &mut chunks)?;
            done += batch as u64;
            tracing::info!("{}: {done}/{total} frames", ep.id);
        }
    }
    flush(&mut pending, &mut chunks)?;
    let mut tensors = BTreeMap::new();
    for (name, parts) in chunks {
        tensors.insert(name, Tensor::cat(&parts, 0).map_err(StageError::internal)?);
    }
    let (_, digest) =
        hp_core::digest::hash_file_bytes(&weights).map_err(|e| StageError::io(&weights, e))?;
    let mut md = BTreeMap::new();
    md.insert("episode".to_string(), ep.id.clone());
    md.insert("frames".to_string(), frame.to_string());
    md.insert("cameras".to_string(), cameras.join(","));
    md.insert("selection".to_string(), sel.describe());
    md.insert("grid".to_string(), "16x22".to_string());
    md.insert("model_digest".to_string(), digest.to_string());
    md.insert(
        "channel_order".to_string(),
        if bgr { "bgr" } else { "rgb" }.to_string(),
    );
    let out = job.output_dir("features")?.join("features.safetensors");
    features::write(&out, &tensors, &md).map_err(StageError::internal)?;
    report.count("frames_encoded", frame);
    report.count("images_encoded", frame * cameras.len() as u64);
    Ok(())
}
