//! `shard`: canonical episodes → training shards (`hp.shards/2`, `schemas/hp.shards.v2.md`),
//! the files `train` reads directly.
//!
//! - `shard-NNNNN.parquet`: one row per frame of many episodes (slowed human episodes
//!   beside robot ones; an episode never spans two shards; a shard closes before it would
//!   pass `target_mb`). Columns: the episode's strings (dictionary-encoded), the frame
//!   index, `t_ns`, the raw 54-D `state` and `action`, `state_norm` and `action_norm`
//!   (f32, per embodiment or shared, from the stats artifact when it is connected), and
//!   `image` / `variants`: the frame's row in the shard's image table and how many
//!   augmented variants follow it.
//! - `images-NNNNN.parquet`: each referenced source image once, then its variants from
//!   the `augment` stage (when connected), JPEG bytes as stored.
//! - `index.json`: shards (both files, rows, bytes, BLAKE3), episodes (shard, first row,
//!   frames, labels, digests, transforms, the normalization group), counts, and the
//!   normalization (mode, eps, the stats artifact's digest).
//!
//! Streams: one episode's frames, one row group per table, and the per-shard lines.

use std::path::Path;
use std::process::ExitCode;
use std::sync::Arc;

use hp_core::stage::stage_main;
use hp_core::{
    EpisodeInput, Job, JobInput, ParamType, PortKind, StageDescription, StageError, StageKind,
    StageReport,
};
use hp_episode::EpisodeMeta;
use serde_json::{Value, json};

mod frames;
mod images;
mod index;

use frames::{EpisodeCols, Row, ShardWriter};
use hp_stats::normalization::{Mode, Normalization};
use images::{ImageRowOut, ImageTable};
use index::{IndexWriter, add, counts_json};

const SCHEMA: &str = "hp.shards/2";
/// A row group closes at about 8 MB (numeric rows or JPEG bytes).
const GROUP_BYTES: u64 = 8 << 20;

fn description() -> StageDescription {
    StageDescription::new(
        "shard",
        // 2: hp.shards/2 (images by reference, variants, normalized columns);
        // 3: normalization.json beside them.
        3,
        StageKind::Reduce,
        "training shards: frames with raw and normalized vectors, images by reference with their augmented variants, an index",
    )
    .input(
        "episodes",
        PortKind::Collection,
        hp_episode::SCHEMA,
        "canonical episodes (slowed human episodes and robot episodes)",
    )
    .optional_input(
        "stats",
        PortKind::Artifact,
        hp_stats::SCHEMA,
        "the stats report: state_norm / action_norm columns",
    )
    .optional_input(
        "variants",
        PortKind::Collection,
        hp_augment::table::SCHEMA,
        "augment outputs, matched to the episodes by id (a slowed episode shares its source's images)",
    )
    .output(
        "shards",
        PortKind::Artifact,
        SCHEMA,
        "shard-NNNNN.parquet, images-NNNNN.parquet and index.json",
    )
    .param(
        "target_mb",
        ParamType::Float,
        Some(json!(256.0)),
        "shard size to close at (MB, 10^6 bytes; frames and images together)",
    )
    .param(
        "normalization",
        ParamType::String,
        Some(json!("per_embodiment")),
        "per_embodiment (D.Norm: each embodiment by its own statistics) or shared (group `all`)",
    )
    .param(
        "norm_eps",
        ParamType::Float,
        Some(json!(1e-6)),
        "(x - mean) / (std_clipped + norm_eps): the authors add 1e-6",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

/// One shard being written: its frame and image tables.
struct Open {
    frames: ShardWriter,
    images: ImageTable,
}

fn close(w: Open, n: usize, shards: &mut Vec<Value>) -> Result<(), StageError> {
    let (frames_path, rows, eps) = w.frames.finish()?;
    let (images_path, image_rows) = w.images.finish()?;
    let file = |p: &Path| -> Result<Value, StageError> {
        let (bytes, d) = hp_core::digest::hash_file_bytes(p).map_err(|e| StageError::io(p, e))?;
        Ok(
            json!({"file": p.file_name().and_then(|n| n.to_str()), "bytes": bytes, "blake3": d.to_string()}),
        )
    };
    shards.push(json!({
        "shard": n, "rows": rows, "episodes": eps, "image_rows": image_rows,
        "frames": file(&frames_path)?, "images": file(&images_path)?,
    }));
    Ok(())
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let target_mb = job.param_f64("target_mb")?;
    if !(target_mb.is_finite() && target_mb > 0.0) {
        return Err(StageError::internal(format!(
            "parameter `target_mb` must be > 0, got {target_mb}"
        )));
    }
    let mode_name = job.param_str("normalization")?;
    let mode = Mode::from_name(mode_name).ok_or_else(|| {
        StageError::internal(format!(
            "parameter `normalization`: `{mode_name}` is not per_embodiment or shared"
        ))
    })?;
    let eps = job.param_f64("norm_eps")? as f32;
    let normalizer = match job.inputs.get("stats") {
        Some(JobInput::Artifact { path, digest }) => {
            let groups = hp_stats::read_normalization(&path.join("stats.json"))
                .map_err(StageError::from_error)?;
            Some(Normalization::from_stats(&groups, mode, eps, digest))
        }
        _ => None,
    };
    let mut variants = if job.has_input("variants") {
        Some(hp_core::stage::ById::new(job.collection("variants")?))
    } else {
        None
    };
    let target = (target_mb * 1e6) as u64;
    let dir = job.output_dir("shards")?;
    let head = json!({
        "schema": SCHEMA, "target_mb": target_mb, "columns": frames::COLUMNS,
        "image_columns": images::COLUMNS,
        "normalization": normalizer.as_ref().map(|n| json!({
            "mode": n.mode, "eps": n.eps, "formula": n.formula, "stats_digest": n.stats_digest,
        })),
        "variants": variants.is_some(),
    });
    if let Some(n) = &normalizer {
        let p = dir.join("normalization.json");
        let text = serde_json::to_string_pretty(n).map_err(StageError::from_error)? + "\n";
        std::fs::write(&p, text).map_err(|e| StageError::io(&p, e))?;
    }
    let mut index = IndexWriter::create(&dir.join("index.json"), &head)?;
    let mut shards: Vec<Value> = Vec::new();
    let (mut by_emb, mut by_task) = (Default::default(), Default::default());
    let mut by_label: std::collections::BTreeMap<String, _> = Default::default();
    let mut cur: Option<Open> = None;
    for ep in job.collection("episodes")? {
        let ep: EpisodeInput = ep?;
        let d = &ep.path;
        let meta: EpisodeMeta =
            hp_episode::read_meta(d).map_err(|e| StageError::bad_input(d, None, e.to_string()))?;
        let frames_path = d.join(hp_episode::FRAMES_FILE);
        let frames = hp_episode::read_frames(&frames_path)
            .map_err(|e| StageError::bad_input(&frames_path, None, e.to_string()))?;
        let images_path = d.join(hp_episode::IMAGES_FILE);
        let aug = match variants.as_mut() {
            Some(v) => v.take(&ep.id)?.map(|p| p.path.join("augment.parquet")),
            None => None,
        };
        let est = [Some(&frames_path), Some(&images_path), aug.as_ref()]
            .into_iter()
            .flatten()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum::<u64>();
        if cur.as_ref().is_some_and(|w| {
            w.frames.rows > 0 && w.frames.bytes_est + w.images.bytes + est > target
        }) {
            close(cur.take().expect("open"), shards.len(), &mut shards)?;
        }
        let w = match &mut cur {
            Some(w) => w,
            None => {
                let n = shards.len();
                cur.insert(Open {
                    frames: ShardWriter::create(&dir.join(format!("shard-{n:05}.parquet")))?,
                    images: ImageTable::create(&dir.join(format!("images-{n:05}.parquet")))?,
                })
            }
        };
        let l = &meta.labels;
        let cols = Arc::new(EpisodeCols {
            episode: meta.id.clone(),
            embodiment: meta.embodiment.clone(),
            task: meta.task.clone().or_else(|| l.task.clone()),
            description: meta.description.clone().or_else(|| l.description.clone()),
            background: l.background.clone(),
            object: l.object.clone(),
            placement: l.placement.map(i32::from),
            split: l.split.clone(),
            channel_order: serde_json::to_value(meta.image_channel_order)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default(),
        });
        let tables = match &normalizer {
            Some(n) => Some((
                n,
                n.group(&meta.embodiment).map_err(|why| {
                    StageError::bad_input(d.join(hp_episode::META_FILE), None, why)
                })?,
            )),
            None => None,
        };
        // The source images the frames reference, ascending, each once with its variants.
        let mut refs: Vec<u32> = frames.iter().filter_map(|f| f.image).collect();
        refs.sort_unstable();
        refs.dedup();
        let mut table_row: std::collections::BTreeMap<u32, (i32, i32)> = Default::default();
        if !refs.is_empty() {
            let mut src = images::Source::open(&images_path)
                .map_err(|e| StageError::bad_input(&images_path, None, e))?;
            let mut var = match &aug {
                Some(p) => {
                    Some(images::Variants::open(p).map_err(|e| StageError::bad_input(p, None, e))?)
                }
                None => None,
            };
            let epi: Arc<str> = Arc::from(meta.id.as_str());
            for &r in &refs {
                let img = src
                    .get(r)
                    .map_err(|e| StageError::bad_input(&images_path, None, e))?;
                // `src.get` read row r, so it is a real row; the tables count in i32.
                let (ri, ti) = (i32::try_from(r), i32::try_from(w.images.rows));
                let (Ok(ri), Ok(ti)) = (ri, ti) else {
                    return Err(StageError::bad_input(
                        &images_path,
                        None,
                        format!("image row {r}: more rows than a shard's INT32 columns hold"),
                    ));
                };
                let row = w.images.push(
                    &epi,
                    ImageRowOut {
                        source_image: ri,
                        variant: 0,
                        left: img.left,
                        right: img.right,
                    },
                )?;
                let mut n_var = 0i32;
                if let (Some(v), Some(p)) = (var.as_mut(), aug.as_ref()) {
                    for a in v.of(ri).map_err(|e| StageError::bad_input(p, None, e))? {
                        w.images.push(
                            &epi,
                            ImageRowOut {
                                source_image: ri,
                                variant: a.variant + 1,
                                left: a.left,
                                right: a.right,
                            },
                        )?;
                        n_var += 1;
                    }
                }
                debug_assert_eq!(row, ti as u64);
                table_row.insert(r, (ti, n_var));
            }
        }
        let first_row = w.frames.rows;
        for (i, f) in frames.iter().enumerate() {
            let (image, variants) = match f.image {
                Some(r) => {
                    let (row, n) = table_row[&r];
                    (Some(row), n)
                }
                None => (None, 0),
            };
            w.frames.push(
                Row {
                    frame: i as i32,
                    t_ns: f.t_ns,
                    state: f.state.to_vec(),
                    action: f.action.to_vec(),
                    state_norm: tables.map(|(n, g)| n.normalize(&g.state, &f.state)),
                    action_norm: tables.map(|(n, g)| n.normalize(&g.action, &f.action)),
                    image,
                    variants,
                },
                &cols,
            )?;
        }
        w.frames.episodes += 1;
        let n = frames.len() as u64;
        add(&mut by_emb, &meta.embodiment, n);
        add(&mut by_task, cols.task.as_deref().unwrap_or("-"), n);
        for (k, v) in [
            ("background", l.background.clone()),
            ("object", l.object.clone()),
            ("placement", l.placement.map(|p| p.to_string())),
            ("split", l.split.clone()),
        ] {
            if let Some(v) = v {
                add(by_label.entry(k.to_string()).or_default(), &v, n);
            }
        }
        let variants_of: u64 = table_row.values().map(|(_, n)| *n as u64).sum();
        index.episode(&json!({
            "episode": meta.id, "shard": shards.len(), "first_row": first_row, "frames": n,
            "images": table_row.len(), "variant_images": variants_of,
            "embodiment": meta.embodiment, "task": cols.task, "description": cols.description,
            "labels": meta.labels, "channel_order": cols.channel_order,
            "norm_group": normalizer.as_ref().map(|z| z.group_name(&meta.embodiment)),
            "source_digests": meta.digests, "transforms": meta.transforms,
        }))?;
        report.count("frames", n);
        report.count("images", table_row.len() as u64);
        report.count("variant_images", variants_of);
    }
    if let Some(w) = cur.take() {
        close(w, shards.len(), &mut shards)?;
    }
    let episodes = index.finish(&json!({
        "shards": shards,
        "counts": {
            "embodiment": counts_json(&by_emb),
            "task": counts_json(&by_task),
            "label": by_label.iter().map(|(k, m)| (k.clone(), counts_json(m))).collect::<serde_json::Map<_, _>>(),
        },
    }))?;
    report.count("shards", shards.len() as u64);
    report.count("episodes", episodes);
    Ok(())
}
