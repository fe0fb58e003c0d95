//! The `encode` stage: a canonical episode's images → one `hp.features/1` file.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_dinov2::dinov2::{Dinov2, Dinov2Config};
use hp_dinov2::features::{self, Selection};
use hp_dinov2::preprocess::frame_to_pixels_at;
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
        .param(
            "grid",
            ParamType::String,
            Some(json!("16x22")),
            "patch grid HxW: the input is 14·grid pixels (the authors' 224×308; train's small preset: 8x11)",
        )
}

pub fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("episodes")?;
    let dir = &ep.path;
    let weights = std::path::PathBuf::from(job.param_str("weights")?);
    let outputs = job.param_str_list("outputs")?;
    let sel = Selection::parse(&outputs)
        .map_err(|e| StageError::internal(format!("parameter `outputs`: {e}")))?;
    let batch = job.param_i64("batch")?.clamp(1, 256) as usize;
    let grid_text = job.param_str("grid")?;
    let grid = grid_text
        .split_once('x')
        .and_then(|(h, w)| {
            Some((
                h.trim().parse::<usize>().ok()?,
                w.trim().parse::<usize>().ok()?,
            ))
        })
        .filter(|&(h, w)| (1..=256).contains(&h) && (1..=256).contains(&w))
        .ok_or_else(|| {
            StageError::internal(format!(
                "parameter `grid`: `{grid_text}` is not HxW (e.g. 16x22)"
            ))
        })?;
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
            let p = model.config.patch_size;
            let x = frame_to_pixels_at(
                &img.px,
                img.h,
                img.w,
                bgr,
                (grid.0 * p, grid.1 * p),
                &device,
            )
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
    md.insert("grid".to_string(), format!("{}x{}", grid.0, grid.1));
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

#[cfg(test)]
mod tests {
    //! The stage on a canonical episode written here: every frame of both cameras, in
    //! batches that do not divide the frame count, and the recorded channel order
    //! honoured (the features of a frame equal the model's on the R/B-swapped pixels, and
    //! differ from those of the unswapped ones).

    use std::collections::BTreeMap;
    use std::path::{Path, PathBuf};

    use candle_core::{DType, Device};
    use hp_core::layout::DIM;
    use hp_core::{EpisodeInput, Job, JobInput, StageKind, StageReport};
    use hp_dinov2::dinov2::{Dinov2, Dinov2Config, max_abs_diff};
    use hp_dinov2::preprocess::frame_to_pixels;
    use hp_episode::{ChannelOrder, EpisodeMeta, Frame, ImageRow, ImageWriter, Source};
    use serde_json::json;

    fn scratch() -> PathBuf {
        let d = std::env::temp_dir().join(format!("hp-encode-stage-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// A 240×320 frame with a strong red/blue asymmetry, different per frame.
    fn frame_px(f: usize, cam: usize) -> Vec<u8> {
        let mut px = Vec::with_capacity(240 * 320 * 3);
        for y in 0..240 {
            for x in 0..320 {
                let r = ((x * 255) / 320) as u8;
                let b = (((y + 17 * f + 40 * cam) * 255) / 400 % 256) as u8;
                px.extend_from_slice(&[r, (x ^ y) as u8 / 4, b / 3]);
            }
        }
        px
    }

    fn write_episode(dir: &Path, frames: usize) {
        std::fs::create_dir_all(dir).unwrap();
        let mut iw = ImageWriter::create(&dir.join(hp_episode::IMAGES_FILE)).unwrap();
        let mut rows = Vec::new();
        for f in 0..frames {
            let jpeg = |cam| hp_episode::jpeg::encode_rgb(&frame_px(f, cam), 320, 240, 90).unwrap();
            let row = iw
                .push(ImageRow {
                    t_ns: f as i64 * 33_000_000,
                    left: jpeg(0),
                    right: Some(jpeg(1)),
                })
                .unwrap();
            rows.push(Frame {
                t_ns: f as i64 * 33_000_000,
                state: [0.0; DIM],
                action: [0.0; DIM],
                joint_pos: None,
                image: Some(row),
                state_hat_extras: None,
                action_hat_extras: None,
                hand_keypoints: None,
            });
        }
        let images = iw.finish().unwrap();
        let mut meta = EpisodeMeta::new("ep", "human", Source::default());
        meta.images = images;
        meta.cameras = vec!["left".into(), "right".into()];
        meta.image_channel_order = ChannelOrder::Bgr;
        meta.image_size = Some([320, 240]);
        hp_episode::finish_episode(dir, meta, &rows).unwrap();
    }

    #[test]
    fn every_frame_is_encoded_in_the_recorded_channel_order() {
        let root = scratch();
        let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/dinov2");
        let weights = root.join("weights");
        std::fs::create_dir_all(&weights).unwrap();
        std::fs::copy(
            data.join("tiny.model.safetensors"),
            weights.join("model.safetensors"),
        )
        .unwrap();
        let cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(data.join("tiny.json")).unwrap())
                .unwrap();
        std::fs::write(weights.join("config.json"), cfg["config"].to_string()).unwrap();
        let episode = root.join("episode");
        write_episode(&episode, 7);
        let out = root.join("out");
        std::fs::create_dir_all(&out).unwrap();
        let job = Job {
            schema: hp_core::schema::JOB.into(),
            stage: "encode".into(),
            version: 1,
            instance: "encode".into(),
            kind: StageKind::Map,
            key: "test".into(),
            episode: Some("ep".into()),
            params: BTreeMap::from([
                (
                    "weights".to_string(),
                    json!(weights.join("model.safetensors")),
                ),
                ("outputs".to_string(), json!(["patch", "cls"])),
                ("batch".to_string(), json!(3)),
                ("grid".to_string(), json!("16x22")),
            ]),
            inputs: BTreeMap::from([(
                "episodes".to_string(),
                JobInput::Episode {
                    episode: EpisodeInput {
                        id: "ep".into(),
                        path: episode.clone(),
                        companions: BTreeMap::new(),
                        labels: Default::default(),
                        digest: "test".into(),
                    },
                },
            )]),
            outputs: BTreeMap::from([("features".to_string(), out.clone())]),
            report: root.join("report.json"),
            scratch: None,
        };
        let mut report = StageReport::default();
        super::run(&job, &mut report).unwrap();
        assert_eq!(report.counters["frames_encoded"], 7);
        assert_eq!(report.counters["images_encoded"], 14);
        let (t, md) = hp_dinov2::features::read(&out.join("features.safetensors")).unwrap();
        assert_eq!(md["channel_order"], "bgr");
        assert_eq!(md["frames"], "7");
        let model = Dinov2::load(
            &weights.join("model.safetensors"),
            &Dinov2Config::vit_small(),
            &Device::Cpu,
        )
        .unwrap();
        let mut ir = hp_episode::ImageReader::open(&episode.join(hp_episode::IMAGES_FILE)).unwrap();
        for f in 0..7 {
            let row = ir.next_row().unwrap().unwrap();
            for (cam, jpeg) in [("left", &row.left), ("right", row.right.as_ref().unwrap())] {
                let img = hp_episode::jpeg::decode_rgb(jpeg).unwrap();
                let err = |bgr: bool| {
                    let x = frame_to_pixels(&img.px, img.h, img.w, bgr, &Device::Cpu).unwrap();
                    let want = model.forward(&x, &[]).unwrap();
                    let got = t[&format!("{cam}.cls")]
                        .narrow(0, f, 1)
                        .unwrap()
                        .to_dtype(DType::F32)
                        .unwrap();
                    max_abs_diff(&got, &want.cls).unwrap()
                };
                let (right_order, wrong_order) = (err(true), err(false));
                assert!(right_order < 5e-3, "frame {f} {cam}: {right_order}");
                assert!(
                    wrong_order > 20.0 * right_order,
                    "frame {f} {cam}: the channel order matters ({wrong_order} vs {right_order})"
                );
            }
        }
        let _ = std::fs::remove_dir_all(&root);
    }
}
