//! `augment`: torchvision's `ColorJitter` (and `gaussian_blur`) on the fixtures of
//! `scripts/augment_fixtures.py` (PyTorch 2.15 / torchvision 0.29.2), draws that are a
//! pure function of (seed, episode, frame, variant), and the stage end to end on a PH2D
//! episode (stored R/B-swapped): both cameras share a draw, reruns are byte-identical.

use std::path::Path;

use hp_augment::{Image, Jitter, Ranges};
use serde_json::Value as J;

use crate::support::{Case, repo_root};

fn f32s(p: &Path) -> Vec<f32> {
    std::fs::read(p)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn jitter_and_blur_match_torchvision_on_the_fixtures() {
    let dir = repo_root().join("tests/data/augment");
    let cases: J =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let cases = cases["cases"].as_array().unwrap();
    assert!(cases.len() >= 10);
    let mut kinds = (0, 0);
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let (h, w) = (
            c["height"].as_u64().unwrap() as usize,
            c["width"].as_u64().unwrap() as usize,
        );
        let mut order: Vec<u8> = c["order"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u8)
            .collect();
        if order.len() == 3 {
            order.push(3); // torchvision drops hue from fn_idx when hue is off
        }
        let j = Jitter {
            brightness: c["brightness"].as_f64().unwrap() as f32,
            contrast: c["contrast"].as_f64().unwrap() as f32,
            saturation: c["saturation"].as_f64().unwrap() as f32,
            hue: c["hue"].as_f64().map(|v| v as f32),
            order: order.try_into().unwrap(),
            blur_sigma: c["blur_sigma"].as_f64().map(|v| v as f32),
        };
        kinds.0 += j.hue.is_some() as u32;
        kinds.1 += j.blur_sigma.is_some() as u32;
        let input = std::fs::read(dir.join(c["input"].as_str().unwrap())).unwrap();
        let expected = f32s(&dir.join(c["expected"].as_str().unwrap()));
        let per = h * w * 3;
        assert_eq!(input.len(), 2 * per, "{name}");
        let (mut sum, mut worst) = (0.0f64, 0.0f32);
        for cam in 0..2 {
            let mut img = Image::from_u8(w, h, &input[cam * per..(cam + 1) * per]);
            hp_augment::apply(&mut img, &j);
            for (a, b) in img.px.iter().zip(&expected[cam * per..(cam + 1) * per]) {
                let d = (a - b).abs();
                sum += d as f64;
                worst = worst.max(d);
            }
        }
        let mad = sum / (2 * per) as f64;
        // The issue's bar is 1/255 mean absolute difference; float32 rounding is far below.
        assert!(mad <= 1.0 / 255.0, "{name}: MAD {mad}");
        assert!(worst <= 1e-4, "{name}: max |diff| {worst}");
    }
    assert!(
        kinds.0 >= 2 && kinds.1 >= 2,
        "fixtures cover hue and blur: {kinds:?}"
    );
}

#[test]
fn the_blur_kernel_is_torchvisions() {
    let dir = repo_root().join("tests/data/augment");
    let cases: J =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let mut seen = 0;
    for c in cases["cases"].as_array().unwrap() {
        let Some(k) = c["blur_kernel1d"].as_array() else {
            continue;
        };
        let ours = hp_augment::gaussian_kernel(9, c["blur_sigma"].as_f64().unwrap() as f32);
        for (a, b) in ours.iter().zip(k) {
            assert!((a - b.as_f64().unwrap() as f32).abs() < 1e-6);
        }
        seen += 1;
    }
    assert!(seen >= 2);
}

#[test]
fn draws_are_a_function_of_their_key_and_stay_in_range() {
    let r = Ranges {
        hue: 0.1,
        blur_sigma: Some((0.1, 2.0)),
        ..Ranges::default()
    };
    let a = hp_augment::draw(&r, 7, "ep_a", 3, 1);
    assert_eq!(a, hp_augment::draw(&r, 7, "ep_a", 3, 1));
    for other in [
        hp_augment::draw(&r, 8, "ep_a", 3, 1),
        hp_augment::draw(&r, 7, "ep_b", 3, 1),
        hp_augment::draw(&r, 7, "ep_a", 4, 1),
        hp_augment::draw(&r, 7, "ep_a", 3, 0),
    ] {
        assert_ne!(a, other);
    }
    let mut orders = std::collections::BTreeSet::new();
    for f in 0..500 {
        let j = hp_augment::draw(&r, 0, "ep", f, 0);
        for v in [j.brightness, j.contrast, j.saturation] {
            assert!((0.6..=1.4).contains(&v), "{v}");
        }
        assert!(j.hue.unwrap().abs() <= 0.1);
        assert!((0.1..=2.0).contains(&j.blur_sigma.unwrap()));
        let mut o = j.order;
        o.sort();
        assert_eq!(o, [0, 1, 2, 3]);
        orders.insert(j.order);
    }
    assert_eq!(orders.len(), 24, "every permutation of fn_idx is drawn");
    // The authors' setting: hue and blur off.
    let j = hp_augment::draw(&Ranges::default(), 0, "ep", 0, 0);
    assert!(j.hue.is_none() && j.blur_sigma.is_none());
}

fn augment_case(name: &str) -> Case {
    let ph2d = repo_root().join("tests/data/ph2d");
    let case = Case::new(name);
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.ph2d]
paths = [{:?}]
schema = "raw.human-capture/1"
[stages.ingest]
uses = "ingest-human"
inputs = {{ captures = "inputs.ph2d" }}
[stages.augment]
uses = "augment"
inputs = {{ episodes = "ingest.episodes" }}
params = {{ variants = 3, seed = 11 }}
"#,
        ph2d.join("302-grasp_fixture_robot/processed_episode_0.hdf5")
            .display()
            .to_string(),
    ));
    case.pipeline(&["run"]).ok();
    case
}

#[test]
fn the_stage_writes_k_variants_per_image_sharing_one_draw_and_reruns_identically() {
    let a = augment_case("augment-a");
    let b = augment_case("augment-b");
    let out = |c: &Case| c.dir.join("build/out/augment/variants/processed_episode_0");
    let pa = out(&a).join("augment.parquet");
    assert_eq!(
        std::fs::read(&pa).unwrap(),
        std::fs::read(out(&b).join("augment.parquet")).unwrap(),
        "two runs give byte-identical variants"
    );
    let side: J =
        serde_json::from_str(&std::fs::read_to_string(out(&a).join("augment.json")).unwrap())
            .unwrap();
    let ep = a.dir.join("build/out/ingest/episodes/processed_episode_0");
    let src = hp_episode::ImageReader::open(&ep.join(hp_episode::IMAGES_FILE)).unwrap();
    let n = src.len();
    assert_eq!(side["images"], n);
    assert_eq!(side["rows"], 3 * n);
    assert_eq!(side["image_channel_order"], "bgr");
    let rows = hp_augment::table::read_rows(&pa).unwrap();
    assert_eq!(rows.len() as u64, 3 * n);
    // Recompute a few variants from the source bytes and the recorded draw: the stored
    // bytes are the jitter of the true-RGB image, written back in the stored R/B order.
    let mut src = src;
    let first = src.next_row().unwrap().unwrap();
    let r = Ranges::default();
    for row in rows.iter().filter(|x| x.image == 0) {
        let j = hp_augment::draw(&r, 11, "processed_episode_0", 0, row.variant as u64);
        assert_eq!(j, row.jitter, "the recorded draw is the keyed draw");
        for (stored, got) in [
            (&first.left, &row.left),
            (first.right.as_ref().unwrap(), row.right.as_ref().unwrap()),
        ] {
            let mut d = hp_episode::jpeg::decode_rgb(stored).unwrap();
            hp_episode::jpeg::swap_rb(&mut d.px);
            let mut img = Image::from_u8(d.w, d.h, &d.px);
            hp_augment::apply(&mut img, &j);
            let mut want = img.to_u8();
            hp_episode::jpeg::swap_rb(&mut want);
            let got = hp_episode::jpeg::decode_rgb(got).unwrap();
            let mad = want
                .iter()
                .zip(&got.px)
                .map(|(a, b)| (*a as f64 - *b as f64).abs())
                .sum::<f64>()
                / want.len() as f64;
            assert!(
                mad < 3.0,
                "JPEG q90 round trip of the variant: MAD {mad} levels"
            );
        }
    }
    // Variants differ from each other (three draws, three images).
    let v: Vec<_> = rows
        .iter()
        .filter(|x| x.image == 0)
        .map(|x| &x.left)
        .collect();
    assert!(v[0] != v[1] && v[1] != v[2]);
}
