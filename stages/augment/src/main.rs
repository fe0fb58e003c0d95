//! `augment`: K colour-jittered variants of every image of an episode (`hp.augment/1`).
//!
//! Per image row and variant one [`hp_augment::Jitter`] is drawn from
//! (seed, episode id, image row, variant) and applied to both cameras, as the authors'
//! stacked tensor shares one draw. The JPEGs are decoded, put in true RGB order (PH2D
//! stores R and B swapped), jittered in float, optionally blurred, put back in the
//! episode's stored order and re-encoded. `augment.parquet` holds one row per (image,
//! variant) with the drawn parameters beside the bytes, so any variant can be audited or
//! recomputed; `augment.json` is the sidecar. The episode itself is not copied.

use std::process::ExitCode;

use hp_augment::table::{Row, SCHEMA, Writer};
use hp_augment::{Image, Jitter, Ranges};
use hp_core::stage::stage_main;
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_episode::{ChannelOrder, ImageReader, jpeg};
use serde_json::json;

fn description() -> StageDescription {
    StageDescription::new(
        "augment",
        1,
        StageKind::Map,
        "K colour-jittered variants per image (torchvision ColorJitter semantics)",
    )
    .input(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "canonical episode",
    )
    .output(
        "variants",
        PortKind::Episode,
        SCHEMA,
        "augment.parquet (JPEG variants + drawn parameters) and augment.json",
    )
    .param(
        "variants",
        ParamType::Int,
        Some(json!(2)),
        "variants per image (K)",
    )
    .param(
        "every",
        ParamType::Int,
        Some(json!(1)),
        "augment every n-th image row (1 = all)",
    )
    .param(
        "brightness",
        ParamType::Float,
        Some(json!(0.4)),
        "ColorJitter brightness",
    )
    .param(
        "contrast",
        ParamType::Float,
        Some(json!(0.4)),
        "ColorJitter contrast",
    )
    .param(
        "saturation",
        ParamType::Float,
        Some(json!(0.4)),
        "ColorJitter saturation",
    )
    .param(
        "hue",
        ParamType::Float,
        Some(json!(0.0)),
        "ColorJitter hue in [0, 0.5] (the authors: off)",
    )
    .param(
        "blur",
        ParamType::Bool,
        Some(json!(false)),
        "Gaussian blur, kernel 9 (the authors: off)",
    )
    .param(
        "blur_sigma",
        ParamType::FloatList,
        Some(json!([0.1, 2.0])),
        "blur sigma range [min, max]",
    )
    .param("seed", ParamType::Int, Some(json!(0)), "seed of every draw")
    .param(
        "quality",
        ParamType::Int,
        Some(json!(90)),
        "JPEG quality of the variants",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

fn ranges(job: &Job) -> Result<Ranges, StageError> {
    let mut r = Ranges {
        brightness: job.param_f64("brightness")?,
        contrast: job.param_f64("contrast")?,
        saturation: job.param_f64("saturation")?,
        hue: job.param_f64("hue")?,
        blur_sigma: None,
    };
    for (name, v) in [
        ("brightness", r.brightness),
        ("contrast", r.contrast),
        ("saturation", r.saturation),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(StageError::internal(format!(
                "parameter `{name}` must be >= 0, got {v}"
            )));
        }
    }
    if !(0.0..=0.5).contains(&r.hue) {
        return Err(StageError::internal(format!(
            "parameter `hue` must be in [0, 0.5], got {}",
            r.hue
        )));
    }
    if job.param_bool("blur")? {
        let s: Vec<f64> = job
            .param("blur_sigma")?
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_f64()).collect())
            .unwrap_or_default();
        match s[..] {
            [a, b] if a > 0.0 && a <= b => r.blur_sigma = Some((a, b)),
            _ => {
                return Err(StageError::internal(format!(
                    "parameter `blur_sigma` must be [min, max] with 0 < min <= max, got {s:?}"
                )));
            }
        }
    }
    Ok(r)
}

/// Decode one camera to true-RGB floats.
fn load(bytes: &[u8], bgr: bool) -> Result<Image, jpeg::JpegError> {
    let mut img = jpeg::decode_rgb(bytes)?;
    if bgr {
        jpeg::swap_rb(&mut img.px);
    }
    Ok(Image::from_u8(img.w, img.h, &img.px))
}

/// Jitter a decoded image and encode it back in the episode's channel order.
fn variant(src: &Image, j: &Jitter, bgr: bool, quality: u8) -> Result<Vec<u8>, jpeg::JpegError> {
    let mut img = src.clone();
    hp_augment::apply(&mut img, j);
    let mut px = img.to_u8();
    if bgr {
        jpeg::swap_rb(&mut px);
    }
    jpeg::encode_rgb(&px, img.w, img.h, quality)
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("episodes")?;
    let dir = &ep.path;
    let out_dir = job.output_dir("variants")?;
    let meta =
        hp_episode::read_meta(dir).map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    let r = ranges(job)?;
    let k = job.param_i64("variants")?;
    let every = job.param_i64("every")?;
    let quality = job.param_i64("quality")?;
    if !(1..=64).contains(&k) || every < 1 || !(1..=100).contains(&quality) {
        return Err(StageError::internal(format!(
            "parameters: variants must be in 1..=64 (got {k}), every >= 1 (got {every}), quality in 1..=100 (got {quality})"
        )));
    }
    let seed = job.param_i64("seed")? as u64;
    let bgr = meta.image_channel_order == ChannelOrder::Bgr;
    let images = dir.join(hp_episode::IMAGES_FILE);
    let mut reader = ImageReader::open(&images)
        .map_err(|e| StageError::bad_input(&images, None, e.to_string()))?;
    let out_path = out_dir.join("augment.parquet");
    let mut w = Writer::create(&out_path).map_err(StageError::internal)?;
    let mut row = 0u64;
    while let Some(img) = reader
        .next_row()
        .map_err(|e| StageError::bad_input(&images, Some(row), e.to_string()))?
    {
        let i = row;
        row += 1;
        if !i.is_multiple_of(every as u64) {
            continue;
        }
        let bad = |cam: &str, e: jpeg::JpegError| {
            StageError::bad_input(&images, Some(i), format!("{cam} image: {e}"))
        };
        let left = load(&img.left, bgr).map_err(|e| bad("left", e))?;
        let right = img
            .right
            .as_deref()
            .map(|b| load(b, bgr))
            .transpose()
            .map_err(|e| bad("right", e))?;
        for v in 0..k as u64 {
            let j = hp_augment::draw(&r, seed, &ep.id, i, v);
            let l = variant(&left, &j, bgr, quality as u8).map_err(StageError::from_error)?;
            let rt = right
                .as_ref()
                .map(|x| variant(x, &j, bgr, quality as u8))
                .transpose()
                .map_err(StageError::from_error)?;
            w.push(Row {
                image: i as i32,
                variant: v as i32,
                t_ns: img.t_ns,
                left: l,
                right: rt,
                jitter: j,
            })
            .map_err(StageError::internal)?;
        }
    }
    let (rows, bytes) = w.finish().map_err(StageError::internal)?;
    report.count("images_in", row);
    report.count("variants_out", rows);
    let side = json!({
        "schema": SCHEMA,
        "episode": ep.id,
        "embodiment": meta.embodiment,
        "image_channel_order": meta.image_channel_order,
        "images": row,
        "rows": rows,
        "jpeg_bytes": bytes,
        "variants": k,
        "every": every,
        "seed": seed,
        "quality": quality,
        "ranges": {"brightness": r.brightness, "contrast": r.contrast, "saturation": r.saturation,
                   "hue": r.hue, "blur_kernel": hp_augment::BLUR_KERNEL, "blur_sigma": r.blur_sigma},
        "semantics": "torchvision.transforms.v2.ColorJitter on float [0,1], one draw per (image, variant) shared by both cameras; Gaussian blur after the jitter",
    });
    let p = out_dir.join("augment.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&side).map_err(StageError::internal)? + "\n",
    )
    .map_err(|e| StageError::io(&p, e))
}
