//! `shard` (`hp.shards/2`): slowed human episodes beside robot episodes, every frame in
//! exactly one frame row, in order; images once per shard with their augmented variants,
//! referenced from the frames; `state_norm` / `action_norm` equal to the stats artifact's
//! formula bit for bit (per embodiment, or shared); shards close at `target_mb`; reruns
//! are byte-identical.

use std::collections::BTreeMap;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{ListAccessor, Row, RowAccessor};
use serde_json::Value as J;

use crate::support::{Case, repo_root};

fn shard_case(name: &str, target_mb: f64, normalization: &str) -> Case {
    let ph2d = repo_root().join("tests/data/ph2d");
    let p = |f: &str| ph2d.join(f).display().to_string();
    let case = Case::new(name);
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.ph2d]
glob = {:?}
schema = "raw.human-capture/1"
[stages.ingest]
uses = "ingest-human"
inputs = {{ captures = "inputs.ph2d" }}
[stages.slow]
uses = "slow"
inputs = {{ episodes = "ingest.episodes" }}
[stages.episode-stats]
uses = "episode-stats"
inputs = {{ episodes = "ingest.episodes" }}
[stages.stats]
uses = "stats"
inputs = {{ stats = "episode-stats.stats" }}
[stages.augment]
uses = "augment"
inputs = {{ episodes = "ingest.episodes" }}
params = {{ variants = 2, every = 3 }}
[stages.shard]
uses = "shard"
inputs = {{ episodes = "slow.episodes", stats = "stats.report", variants = "augment.variants" }}
params = {{ target_mb = {target_mb}, normalization = "{normalization}" }}
"#,
        p("*/processed_episode_*.hdf5"),
    ));
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().0["quarantined"].as_array().unwrap().len(), 0);
    case
}

fn rows(path: &std::path::Path) -> Vec<Row> {
    let r = SerializedFileReader::new(std::fs::File::open(path).unwrap()).unwrap();
    r.get_row_iter(None).unwrap().map(|x| x.unwrap()).collect()
}

fn floats(row: &Row, col: usize) -> Vec<f32> {
    let l = row.get_list(col).unwrap();
    (0..l.len()).map(|k| l.get_float(k).unwrap()).collect()
}

/// The stats artifact's (mean, std_clipped) of a group, as f32.
fn norm_of(stats: &J, group: &str, kind: &str) -> (Vec<f32>, Vec<f32>) {
    let t = &stats["groups"][group][kind];
    let v = |k: &str| {
        t[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect::<Vec<f32>>()
    };
    (v("mean"), v("std_clipped"))
}

fn check(case: &Case, shared: bool) -> J {
    let out = case.dir.join("build/out/shard/shards");
    let index: J =
        serde_json::from_str(&std::fs::read_to_string(out.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["schema"], "hp.shards/2");
    let stats_dir = case.dir.join("build/out/stats/report");
    let stats: J =
        serde_json::from_str(&std::fs::read_to_string(stats_dir.join("stats.json")).unwrap())
            .unwrap();
    let n = &index["normalization"];
    assert_eq!(n["mode"], if shared { "shared" } else { "per_embodiment" });
    assert_eq!(n["eps"].as_f64().unwrap() as f32, 1e-6f32);
    assert_eq!(
        n["stats_digest"].as_str().unwrap().len(),
        64,
        "the stats artifact's digest"
    );
    let shards = index["shards"].as_array().unwrap();
    let mut frame_rows = Vec::new();
    let mut image_rows = Vec::new();
    for s in shards {
        for (kind, dest) in [("frames", &mut frame_rows), ("images", &mut image_rows)] {
            let p = out.join(s[kind]["file"].as_str().unwrap());
            let bytes = std::fs::read(&p).unwrap();
            assert_eq!(s[kind]["bytes"], bytes.len() as u64);
            assert_eq!(s[kind]["blake3"], blake3::hash(&bytes).to_hex().to_string());
            dest.push(rows(&p));
        }
        assert_eq!(s["rows"], frame_rows.last().unwrap().len() as u64);
        assert_eq!(s["image_rows"], image_rows.last().unwrap().len() as u64);
    }
    let eps = index["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 5);
    let (mut human_frames, mut human_images) = (0u64, 0u64);
    let (mut stored_images, mut variant_rows) = (0u64, 0u64);
    for e in eps {
        let id = e["episode"].as_str().unwrap();
        let slowed = case.dir.join("build/out/slow/episodes").join(id);
        let frames = hp_episode::read_frames(&slowed.join(hp_episode::FRAMES_FILE)).unwrap();
        let meta = hp_episode::read_meta(&slowed).unwrap();
        let mut reader =
            hp_episode::ImageReader::open(&slowed.join(hp_episode::IMAGES_FILE)).unwrap();
        let mut imgs = Vec::new();
        while let Some(r) = reader.next_row().unwrap() {
            imgs.push(r);
        }
        let aug = case
            .dir
            .join("build/out/augment/variants")
            .join(id)
            .join("augment.parquet");
        let variants: BTreeMap<(i32, i32), Vec<u8>> = hp_augment::table::read_rows(&aug)
            .unwrap()
            .into_iter()
            .map(|r| ((r.image, r.variant), r.left))
            .collect();
        let group = if shared {
            "all"
        } else {
            meta.embodiment.as_str()
        };
        assert_eq!(e["norm_group"], group);
        let (sm, ss) = norm_of(&stats, group, "state");
        let (am, as_) = norm_of(&stats, group, "action");
        let shard = e["shard"].as_u64().unwrap() as usize;
        let first = e["first_row"].as_u64().unwrap() as usize;
        let fr = &frame_rows[shard][first..first + frames.len()];
        let table = &image_rows[shard];
        let mut referenced = std::collections::BTreeSet::new();
        for (i, (row, f)) in fr.iter().zip(&frames).enumerate() {
            assert_eq!(row.get_string(0).unwrap(), id);
            assert_eq!(row.get_int(8).unwrap(), i as i32);
            assert_eq!(row.get_long(9).unwrap(), f.t_ns);
            let state: Vec<f64> = (0..54)
                .map(|k| row.get_list(10).unwrap().get_double(k).unwrap())
                .collect();
            assert_eq!(
                state,
                f.state.to_vec(),
                "{id} frame {i}: raw state bit for bit"
            );
            // The stats artifact's formula, in f32, bit for bit.
            let want_s: Vec<f32> = (0..54)
                .map(|k| (f.state[k] as f32 - sm[k]) / (ss[k] + 1e-6f32))
                .collect();
            let want_a: Vec<f32> = (0..54)
                .map(|k| (f.action[k] as f32 - am[k]) / (as_[k] + 1e-6f32))
                .collect();
            assert_eq!(floats(row, 12), want_s, "{id} frame {i}: state_norm");
            assert_eq!(floats(row, 13), want_a, "{id} frame {i}: action_norm");
            // The image by reference: variant 0 is the stored image, then its variants.
            let src = f.image.unwrap();
            referenced.insert(src);
            let at = row.get_int(14).unwrap() as usize;
            let n_var = row.get_int(15).unwrap();
            assert_eq!(table[at].get_string(0).unwrap(), id);
            assert_eq!(table[at].get_int(1).unwrap(), src as i32);
            assert_eq!(table[at].get_int(2).unwrap(), 0);
            assert_eq!(
                table[at].get_bytes(3).unwrap().data(),
                &imgs[src as usize].left[..]
            );
            let want_var = (0..)
                .take_while(|v| variants.contains_key(&(src as i32, *v)))
                .count();
            assert_eq!(n_var as usize, want_var, "{id} frame {i}: variants");
            for v in 0..n_var as usize {
                let r = &table[at + 1 + v];
                assert_eq!(r.get_int(1).unwrap(), src as i32);
                assert_eq!(r.get_int(2).unwrap(), v as i32 + 1);
                assert_eq!(
                    r.get_bytes(3).unwrap().data(),
                    &variants[&(src as i32, v as i32)][..]
                );
            }
            assert_eq!(row.get_string(16).unwrap(), "bgr");
        }
        assert_eq!(e["images"], referenced.len() as u64);
        if meta.is_human() {
            human_frames += frames.len() as u64;
            human_images += referenced.len() as u64;
        }
        stored_images += referenced.len() as u64;
        variant_rows += e["variant_images"].as_u64().unwrap();
    }
    // Slowed frames repeat their source images: each is stored once, with its variants.
    let total_image_rows: u64 = image_rows.iter().map(|t| t.len() as u64).sum();
    assert_eq!(total_image_rows, stored_images + variant_rows);
    assert!(
        human_images > 0 && human_frames >= 3 * human_images,
        "α = 4 slowing: {human_frames} human frames over {human_images} images"
    );
    assert!(variant_rows > 0);
    index
}

#[test]
fn shards_are_normalized_slowed_and_augmented_by_reference() {
    let case = shard_case("shard-a", 0.05, "per_embodiment");
    let index = check(&case, false);
    assert!(
        index["shards"].as_array().unwrap().len() >= 2,
        "a 50 kB target splits five episodes"
    );
    // Deterministic: a rerun writes the same bytes.
    let again = shard_case("shard-b", 0.05, "per_embodiment");
    for s in index["shards"].as_array().unwrap() {
        for kind in ["frames", "images"] {
            let f = s[kind]["file"].as_str().unwrap();
            assert_eq!(
                case.read_bytes(&format!("build/out/shard/shards/{f}")),
                again.read_bytes(&format!("build/out/shard/shards/{f}")),
                "{f}"
            );
        }
    }
}

#[test]
fn shared_statistics_and_one_large_shard() {
    let case = shard_case("shard-one", 256.0, "shared");
    let index = check(&case, true);
    assert_eq!(index["shards"].as_array().unwrap().len(), 1);
    assert_eq!(index["shards"][0]["episodes"], 5);
}
