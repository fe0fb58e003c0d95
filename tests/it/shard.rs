//! `shard`: many episodes per Parquet file with an index of counts and content hashes.
//! Every frame of every episode lands in exactly one shard row, in order, with its
//! image bytes and labels; shards close at `target_mb`; reruns are byte-identical.

use std::collections::BTreeMap;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{ListAccessor, RowAccessor};
use serde_json::Value as J;

use crate::support::{Case, repo_root};

fn shard_case(name: &str, target_mb: f64) -> Case {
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
[stages.shard]
uses = "shard"
inputs = {{ episodes = "ingest.episodes" }}
params = {{ target_mb = {target_mb} }}
"#,
        p("*/processed_episode_*.hdf5"),
    ));
    case.pipeline(&["run"]).ok();
    case
}

#[test]
fn shards_hold_every_frame_once_with_images_labels_and_hashes() {
    let case = shard_case("shard-a", 0.02);
    let out = case.dir.join("build/out/shard/shards");
    let index: J =
        serde_json::from_str(&std::fs::read_to_string(out.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["schema"], "hp.shards/1");
    let shards = index["shards"].as_array().unwrap();
    assert!(shards.len() >= 2, "a 20 kB target splits five episodes");
    // Content hashes and row counts are the files'.
    let mut rows_by_shard = Vec::new();
    for s in shards {
        let p = out.join(s["file"].as_str().unwrap());
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(s["bytes"], bytes.len() as u64);
        assert_eq!(s["blake3"], blake3_hex(&bytes));
        let r = SerializedFileReader::new(std::fs::File::open(&p).unwrap()).unwrap();
        assert_eq!(s["rows"], r.metadata().file_metadata().num_rows() as u64);
        rows_by_shard.push(r);
    }
    // Every frame of every episode, in order, with its image and labels.
    let eps = index["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 5);
    let mut emb_counts: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    for e in eps {
        let id = e["episode"].as_str().unwrap();
        let dir = case.dir.join("build/out/ingest/episodes").join(id);
        let frames = hp_episode::read_frames(&dir.join(hp_episode::FRAMES_FILE)).unwrap();
        let meta = hp_episode::read_meta(&dir).unwrap();
        let mut images = hp_episode::ImageReader::open(&dir.join(hp_episode::IMAGES_FILE)).unwrap();
        let mut imgs = Vec::new();
        while let Some(r) = images.next_row().unwrap() {
            imgs.push(r);
        }
        assert_eq!(e["frames"], frames.len() as u64);
        let c = emb_counts.entry(meta.embodiment.clone()).or_default();
        c.0 += 1;
        c.1 += frames.len() as u64;
        let r = &rows_by_shard[e["shard"].as_u64().unwrap() as usize];
        let first = e["first_row"].as_u64().unwrap() as usize;
        let rows: Vec<_> = r
            .get_row_iter(None)
            .unwrap()
            .skip(first)
            .take(frames.len())
            .map(|x| x.unwrap())
            .collect();
        assert_eq!(rows.len(), frames.len(), "{id}: rows in the shard");
        for (i, (row, f)) in rows.iter().zip(&frames).enumerate() {
            assert_eq!(row.get_string(0).unwrap(), id);
            assert_eq!(row.get_string(1).unwrap(), &meta.embodiment);
            assert_eq!(row.get_int(8).unwrap(), i as i32);
            assert_eq!(row.get_long(9).unwrap(), f.t_ns);
            let state: Vec<f64> = (0..54)
                .map(|k| row.get_list(10).unwrap().get_double(k).unwrap())
                .collect();
            assert_eq!(state, f.state.to_vec(), "{id} frame {i}: state bit for bit");
            let img = &imgs[f.image.unwrap() as usize];
            assert_eq!(row.get_bytes(12).unwrap().data(), &img.left[..]);
            assert_eq!(row.get_string(14).unwrap(), "bgr");
        }
        assert_eq!(e["description"].as_str(), meta.description.as_deref());
    }
    for (emb, (n, f)) in &emb_counts {
        assert_eq!(index["counts"]["embodiment"][emb]["episodes"], *n);
        assert_eq!(index["counts"]["embodiment"][emb]["frames"], *f);
    }
    // Deterministic: a rerun writes the same bytes.
    let again = shard_case("shard-b", 0.02);
    let out_b = again.dir.join("build/out/shard/shards");
    for s in shards {
        let f = s["file"].as_str().unwrap();
        assert_eq!(
            std::fs::read(out.join(f)).unwrap(),
            std::fs::read(out_b.join(f)).unwrap()
        );
    }
}

#[test]
fn a_large_target_puts_everything_in_one_shard() {
    let case = shard_case("shard-one", 256.0);
    let out = case.dir.join("build/out/shard/shards");
    let index: J =
        serde_json::from_str(&std::fs::read_to_string(out.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["shards"].as_array().unwrap().len(), 1);
    assert_eq!(index["shards"][0]["episodes"], 5);
}

fn blake3_hex(b: &[u8]) -> String {
    blake3::hash(b).to_hex().to_string()
}
