//! `ingest-human` end to end through `pipeline` on PH2D files that h5py wrote in the
//! authors' exact layout (`scripts/ph2d_fixtures.py`, `tests/data/ph2d/expected.json`):
//! the canonical episode restores every stored float32 of `action` and
//! `observation.state` bit for bit, keeps each JPEG as stored (padding removed, row
//! length and the R/B channel order recorded), and broken files are quarantined.

use std::path::PathBuf;

use serde_json::Value as J;
use sha2::{Digest, Sha256};

use crate::support::{Case, repo_root};

fn ph2d() -> PathBuf {
    repo_root().join("tests/data/ph2d")
}

fn expected() -> J {
    serde_json::from_str(&std::fs::read_to_string(ph2d().join("expected.json")).unwrap()).unwrap()
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn manifest(input: &str) -> String {
    format!(
        r#"schema = "hp.manifest/1"

[inputs.ph2d]
{input}
schema = "raw.human-capture/1"

[[labels]]
match = "302-*"
task = "grasp"

# Read losslessly: the H1_2 file's raw-qpos state stays as stored (its FK state is
# `retarget::ph2d_robot_files_report_what_their_state_allows`).
[stages.ingest]
uses = "ingest-human"
inputs = {{ captures = "inputs.ph2d" }}
params = {{ qpos_state = "keep" }}
"#
    )
}

#[test]
fn ph2d_files_ingest_to_exactly_the_stored_values() {
    let e = expected();
    let case = Case::new("ingest-ph2d");
    let glob = format!(
        "glob = {:?}",
        format!("{}/*/processed_episode_*.hdf5", ph2d().display())
    );
    case.manifest(&manifest(&glob));
    case.pipeline(&["run"]).ok();
    let files = e["files"].as_array().unwrap();
    assert_eq!(files.len(), 5);
    for f in files {
        let rel = f["path"].as_str().unwrap();
        let id = rel.trim_end_matches(".hdf5");
        let dir = case.dir.join("build/out/ingest/episodes").join(id);
        let meta = hp_episode::read_meta(&dir).unwrap_or_else(|e| panic!("{rel}: {e}"));
        let attrs = &f["attributes"];
        let raw_emb = attrs["embodiment"]["value"].as_str().unwrap();
        assert_eq!(meta.source.attrs["embodiment"], raw_emb);
        assert_eq!(meta.source.attrs["sim"], attrs["sim"]["value"]);
        assert_eq!(meta.is_human(), f["kind"] == "human", "{rel}");
        assert_eq!(
            meta.description.as_deref(),
            attrs["description"]["value"].as_str()
        );
        assert_eq!(meta.image_channel_order, hp_episode::ChannelOrder::Bgr);
        assert_eq!(meta.image_size, Some([320, 240]));
        assert_eq!(
            meta.executions as usize,
            f["executions"].as_array().unwrap().len(),
            "{rel}"
        );
        if id.starts_with("302-") {
            assert_eq!(meta.task.as_deref(), Some("grasp"));
        }
        let n = f["frames"].as_u64().unwrap();
        assert_eq!(meta.frames, n);
        // Every stored float32, back from the 54-D fields and the extras.
        let frames = hp_episode::read_frames(&dir.join(hp_episode::FRAMES_FILE)).unwrap();
        for (key, get) in [("action", 0), ("observation.state", 1)] {
            let want = f[key].as_array().unwrap();
            for (i, fr) in frames.iter().enumerate() {
                let (u, x) = if get == 0 {
                    (&fr.action, fr.action_hat_extras.as_ref())
                } else {
                    (&fr.state, fr.state_hat_extras.as_ref())
                };
                let v = hp_episode::hat128(u, x);
                for (k, w) in want[i].as_array().unwrap().iter().enumerate() {
                    let w = w.as_f64().unwrap() as f32;
                    assert_eq!(
                        (v[k] as f32).to_bits(),
                        w.to_bits(),
                        "{rel} {key}[{i}][{k}]"
                    );
                }
            }
        }
        // JPEGs as stored; mono files hold one camera.
        let imgs = &f["images"];
        let left = imgs["observation.image.left"]["frames"].as_array().unwrap();
        let mono = f["camera"].as_str().unwrap().contains("mono");
        assert_eq!(meta.cameras.len(), if mono { 1 } else { 2 }, "{rel}");
        assert_eq!(
            meta.jpeg_row_len,
            vec![
                imgs["observation.image.left"]["row_length"]
                    .as_u64()
                    .unwrap(),
                imgs["observation.image.right"]["row_length"]
                    .as_u64()
                    .unwrap()
            ]
        );
        let mut ir = hp_episode::ImageReader::open(&dir.join(hp_episode::IMAGES_FILE)).unwrap();
        for (i, fr) in frames.iter().enumerate() {
            let row = ir.next_row().unwrap().unwrap();
            assert_eq!(fr.image, Some(i as u32));
            assert_eq!(
                row.left.len() as u64,
                left[i]["jpeg_length"].as_u64().unwrap()
            );
            assert_eq!(
                hex(&Sha256::digest(&row.left)),
                left[i]["sha256"].as_str().unwrap()
            );
            if !mono {
                let r = &imgs["observation.image.right"]["frames"][i];
                let rb = row.right.as_ref().unwrap();
                assert_eq!(hex(&Sha256::digest(rb)), r["sha256"].as_str().unwrap());
            } else {
                assert!(row.right.is_none());
            }
        }
    }
}

#[test]
fn broken_ph2d_files_are_quarantined_with_precise_reasons() {
    let case = Case::new("ingest-ph2d-broken");
    let glob = format!("glob = {:?}", format!("{}/broken/*.hdf5", ph2d().display()));
    case.manifest(&manifest(&glob));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let q = case.report().quarantined();
    let reason = |id: &str| -> (String, Option<u64>) {
        let x = q
            .iter()
            .find(|x| x["episode"] == id)
            .unwrap_or_else(|| panic!("{id} not quarantined: {q:?}"));
        (
            x["reason"].as_str().unwrap().to_string(),
            x["frame"].as_u64(),
        )
    };
    let (r1, _) = reason("action_127_columns");
    assert!(
        r1.contains("`action` has shape [6, 127], expected (N, 128)"),
        "{r1}"
    );
    let (r2, frame) = reason("garbage_jpeg_row");
    assert!(
        r2.contains("`observation.image.left` row 2 is not a JPEG"),
        "{r2}"
    );
    assert_eq!(frame, Some(2));
    let (r3, _) = reason("frame_count_mismatch");
    assert!(
        r3.contains("`action` has 6 frames but `observation.state` has 5"),
        "{r3}"
    );
    // Headers that state more than their files hold (`scripts/hdf5_hostile_fixtures.py`):
    // refused before any read, naming the dataset (without the check, `read_raw` asks the
    // allocator for the whole 4 TiB table).
    let (r4, _) = reason("sparse_4tib_tables");
    assert!(
        r4.contains("`action` has shape [8589934592, 128]") && r4.contains("read whole"),
        "{r4}"
    );
    let (r5, _) = reason("sparse_image_rows");
    assert!(
        r5.contains("`observation.image.left` has shape [6, 8388608]")
            && r5.contains("0 bytes in the file"),
        "{r5}"
    );
    assert_eq!(q.len(), 5, "{q:?}");
    // And a file that is not HDF5 at all, through a second input.
    let case2 = Case::new("ingest-ph2d-garbage");
    case2.write("raw/x.hdf5", "plain text, not HDF5");
    case2.manifest(&manifest("glob = \"raw/*.hdf5\""));
    case2.pipeline(&["run"]);
    let q = case2.report().quarantined();
    assert!(
        q[0]["reason"]
            .as_str()
            .unwrap()
            .contains("not an HDF5 file"),
        "{q:?}"
    );
}

#[test]
fn the_ph2d_manifest_runs_on_the_authors_folder_layout() {
    // manifests/ph2d.toml as shipped, on a project whose data/ links to the fixtures.
    let case = Case::new("ph2d-manifest");
    std::fs::create_dir_all(case.dir.join("manifests")).unwrap();
    std::fs::copy(
        repo_root().join("manifests/ph2d.toml"),
        case.dir.join("manifests/ph2d.toml"),
    )
    .unwrap();
    std::fs::create_dir_all(case.dir.join("data/recordings")).unwrap();
    std::os::unix::fs::symlink(ph2d(), case.dir.join("data/recordings/processed")).unwrap();
    let out = std::process::Command::new(crate::support::pipeline_bin())
        .current_dir(&case.dir)
        .args(["-m", "manifests/ph2d.toml", "run"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ep = |id: &str| {
        hp_episode::read_meta(&case.dir.join("build/out/ingest/episodes").join(id)).unwrap()
    };
    let h = ep("1501-pouring_fixture_human/processed_episode_0");
    assert_eq!(h.labels.embodiment.as_deref(), Some("human"));
    assert_eq!(h.task.as_deref(), Some("pour"));
    let r = ep("302-grasp_fixture_robot/processed_episode_1");
    assert_eq!(r.embodiment, "h1_inspire");
    assert_eq!(r.task.as_deref(), Some("grasp"));
    assert_eq!(r.executions, 2);
    let p = ep("402-pick_fixture_robot/processed_episode_0");
    assert_eq!(p.task.as_deref(), Some("pick"));
}

fn recordings() -> PathBuf {
    repo_root().join("tests/data/hat-recording")
}

fn mean_rgb(jpeg: &[u8]) -> [f64; 3] {
    let mut d = jpeg_decoder::Decoder::new(jpeg);
    let px = d.decode().unwrap();
    let info = d.info().unwrap();
    assert_eq!((info.width, info.height), (320, 240));
    let mut s = [0.0; 3];
    for p in px.chunks(3) {
        for k in 0..3 {
            s[k] += p[k] as f64;
        }
    }
    s.map(|v| v / (320.0 * 240.0))
}

/// The authors' raw recordings (h5py + OpenCV wrote them, `scripts/hat_recording_fixtures.py`):
/// frames, matching, the 3 s tail drop, the 54-D actions and states and the image path
/// (split, 4:3 crop, INTER_AREA 320x240) as `expected.json` computed them with numpy and
/// OpenCV; tracking loss repaired where theirs passes zeros through; bad episodes
/// quarantined as theirs fail.
#[test]
fn raw_recordings_ingest_as_the_authors_process_them() {
    let e: J =
        serde_json::from_str(&std::fs::read_to_string(recordings().join("expected.json")).unwrap())
            .unwrap();
    let case = Case::new("ingest-hatrec");
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.rec]
glob = {:?}
schema = "raw.human-capture/1"
with = {{ meta = "{{stem}}_meta.json", video = "{{stem}}_stereo.mp4", video_timestamps = "{{stem}}_vid_timestamps.json" }}
[stages.ingest]
uses = "ingest-human"
inputs = {{ captures = "inputs.rec" }}
# Near-lossless JPEG here, so the image check measures the geometry (split, crop,
# INTER_AREA) and not quality-50 compression error.
params = {{ jpeg_quality = 98 }}
"#,
        format!("{}/*/episode_*.hdf5", recordings().display())
    ));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let q = case.report().quarantined();
    let reason = |folder: &str| -> Option<(String, Option<u64>)> {
        q.iter()
            .find(|x| x["episode"].as_str().unwrap().starts_with(folder))
            .map(|x| {
                (
                    x["reason"].as_str().unwrap().to_string(),
                    x["frame"].as_u64(),
                )
            })
    };
    for (name, ex) in e["episodes"].as_object().unwrap() {
        let folder = ex["folder"].as_str().unwrap();
        let outcome = ex["authors_outcome"]["result"].as_str().unwrap();
        if outcome != "processed" {
            let (why, frame) =
                reason(folder).unwrap_or_else(|| panic!("{name} should be quarantined: {q:?}"));
            match name.as_str() {
                "drop" => assert!(why.contains("described as \"drop\""), "{why}"),
                "timestamp_gap" => {
                    let first = ex["failing_video_frames"][0]["video_frame"]
                        .as_u64()
                        .or(ex["failing_video_frames"][0].as_u64());
                    assert!(
                        why.contains("from the nearest pose (limit 200 ms)"),
                        "{why}"
                    );
                    assert_eq!(frame, first, "{why}");
                }
                other => panic!("unexpected failing case {other}"),
            }
            continue;
        }
        assert!(reason(folder).is_none(), "{name}: {:?}", reason(folder));
        let dir = case
            .dir
            .join("build/out/ingest/episodes")
            .join(format!("{folder}/episode_0"));
        let meta = hp_episode::read_meta(&dir).unwrap();
        let outs = ex["outputs"].as_array().unwrap();
        assert_eq!(meta.frames as usize, outs.len(), "{name}");
        assert_eq!(meta.embodiment, "human");
        assert_eq!(
            meta.description.as_deref(),
            ex["meta"]["description"].as_str()
        );
        let stereo = ex["video"]["side_by_side"].as_bool().unwrap();
        assert_eq!(meta.cameras.len(), if stereo { 2 } else { 1 }, "{name}");
        let affected: Vec<u64> = ex["tracking_loss"]["output_frames_with_affected_action"]
            .as_array()
            .unwrap()
            .iter()
            .chain(
                ex["tracking_loss"]["output_frames_with_affected_state"]
                    .as_array()
                    .unwrap(),
            )
            .map(|v| v.as_u64().unwrap())
            .collect();
        let frames = hp_episode::read_frames(&dir.join(hp_episode::FRAMES_FILE)).unwrap();
        let mut ir = hp_episode::ImageReader::open(&dir.join(hp_episode::IMAGES_FILE)).unwrap();
        let mut worst = (0.0f64, 0.0f64);
        for (i, (f, o)) in frames.iter().zip(outs).enumerate() {
            let row = ir.next_row().unwrap().unwrap();
            let want_l: Vec<f64> = o["rgb_mean_left"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let got_l = mean_rgb(&row.left);
            for k in 0..3 {
                worst.1 = worst.1.max((got_l[k] - want_l[k]).abs());
            }
            if stereo {
                let want_r: Vec<f64> = o["rgb_mean_right"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                let got_r = mean_rgb(row.right.as_ref().unwrap());
                for k in 0..3 {
                    worst.1 = worst.1.max((got_r[k] - want_r[k]).abs());
                }
            }
            if affected.contains(&(i as u64)) {
                // Theirs passes zeros and NaN through; ours holds valid, finite poses.
                assert!(
                    f.action.iter().chain(&f.state).all(|v| v.is_finite()),
                    "{name} frame {i}"
                );
                continue;
            }
            for (key, got) in [("action54", &f.action), ("state54", &f.state)] {
                for (k, w) in o[key].as_array().unwrap().iter().enumerate() {
                    worst.0 = worst.0.max((got[k] - w.as_f64().unwrap()).abs());
                }
            }
        }
        assert!(worst.0 <= 1e-7, "{name}: 54-D differs by {}", worst.0);
        eprintln!("{name}: 54-D {:.2e}, image means {:.3}", worst.0, worst.1);
        assert!(
            worst.1 <= 1.5,
            "{name}: image means differ by {} levels",
            worst.1
        );
        if name == "tracking_loss" {
            let lost = ex["tracking_loss"]["det_zero_pose_indices"]["rel_right_wrist_mat"]
                .as_array()
                .unwrap()
                .len()
                + ex["tracking_loss"]["nonfinite_pose_indices"]["rel_left_hand_keypoints"]
                    .as_array()
                    .unwrap()
                    .len();
            assert_eq!(meta.repairs["poses_tracking_lost"] as usize, lost);
            assert_eq!(meta.repairs["poses_interpolated"] as usize, lost);
        }
    }
}

/// PH2D → ingest-human → export-ph2d → ingest-human: the exported files hold exactly the
/// source's datasets (float32 bits, JPEG rows with their padding) and attributes, and
/// re-ingesting them gives byte-identical canonical frames and images.
#[test]
fn ph2d_export_round_trips_bit_for_bit() {
    let case = Case::new("ph2d-roundtrip");
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.ph2d]
glob = {:?}
schema = "raw.human-capture/1"
# Bit for bit: the H1_2 file's raw-qpos state is kept as stored, not replaced by its FK.
[stages.ingest]
uses = "ingest-human"
inputs = {{ captures = "inputs.ph2d" }}
params = {{ qpos_state = "keep" }}
[stages.export]
uses = "export-ph2d"
inputs = {{ episodes = "ingest.episodes" }}
[stages.again]
uses = "ingest-human"
inputs = {{ captures = "export.ph2d" }}
params = {{ qpos_state = "keep" }}
"#,
        format!("{}/*/processed_episode_*.hdf5", ph2d().display())
    ));
    case.pipeline(&["run"]).ok();
    let e = expected();
    for f in e["files"].as_array().unwrap() {
        let rel = f["path"].as_str().unwrap();
        let id = rel.trim_end_matches(".hdf5");
        let name = std::path::Path::new(rel).file_name().unwrap();
        let src = hdf5_metno::File::open(ph2d().join(rel)).unwrap();
        let out =
            hdf5_metno::File::open(case.dir.join("build/out/export/ph2d").join(id).join(name))
                .unwrap();
        for key in ["action", "observation.state"] {
            let (a, b) = (src.dataset(key).unwrap(), out.dataset(key).unwrap());
            assert_eq!(a.shape(), b.shape(), "{rel} {key}");
            let (va, vb) = (a.read_raw::<f32>().unwrap(), b.read_raw::<f32>().unwrap());
            assert!(
                va.iter().zip(&vb).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{rel} {key}"
            );
        }
        for key in ["observation.image.left", "observation.image.right"] {
            let (a, b) = (src.dataset(key).unwrap(), out.dataset(key).unwrap());
            assert_eq!(a.shape(), b.shape(), "{rel} {key}");
            assert!(
                a.read_raw::<u8>().unwrap() == b.read_raw::<u8>().unwrap(),
                "{rel} {key}"
            );
        }
        for attr in ["description", "embodiment"] {
            let get = |f: &hdf5_metno::File| {
                f.attr(attr)
                    .unwrap()
                    .read_scalar::<hdf5_metno::types::VarLenUnicode>()
                    .unwrap()
                    .to_string()
            };
            assert_eq!(get(&src), get(&out), "{rel} {attr}");
        }
        let sim = |f: &hdf5_metno::File| f.attr("sim").unwrap().read_scalar::<bool>().unwrap();
        assert_eq!(sim(&src), sim(&out));
        for file in [hp_episode::FRAMES_FILE, hp_episode::IMAGES_FILE] {
            let a = std::fs::read(
                case.dir
                    .join("build/out/ingest/episodes")
                    .join(id)
                    .join(file),
            )
            .unwrap();
            let b = std::fs::read(
                case.dir
                    .join("build/out/again/episodes")
                    .join(id)
                    .join(file),
            )
            .unwrap();
            assert!(a == b, "{rel}: re-ingested {file} differs");
        }
    }
}

/// A native MCAP capture (synth's) with one more head pose that has no header stamp and a
/// log time past the i64 clock (≥ 2^63 ns): it is counted (`messages_without_time`) and
/// not used; the episode equals the one ingested from the untouched capture. Before the
/// fix the log time wrapped to i64::MIN and the zero stamp became a time, a head frame
/// 56 years before the others.
#[test]
fn native_messages_without_a_time_are_counted_not_used() {
    let case = Case::new("ingest-human-native-time");
    let world = case.dir.join("world");
    let o = std::process::Command::new(crate::support::bin_dir().join("synth"))
        .args(["generate", "--out"])
        .arg(&world)
        .args(["--human", "1", "--robot", "1", "--seed", "3"])
        .args(crate::support::SMALL_CAMERAS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let session = std::fs::read_dir(world.join("human"))
        .unwrap()
        .flatten()
        .next()
        .unwrap()
        .path();
    let src = session.join("episode_0.mcap");
    let dst_dir = case.dir.join("bad").join(session.file_name().unwrap());
    std::fs::create_dir_all(&dst_dir).unwrap();
    std::fs::copy(
        session.join("episode_0.labels.json"),
        dst_dir.join("episode_0.labels.json"),
    )
    .unwrap();
    let mut w = hp_logs::write::Ros2BagWriter::create_file(&dst_dir, "episode_0.mcap").unwrap();
    let mut topics = std::collections::BTreeMap::new();
    let mut msgs: Vec<(String, u64, Vec<u8>)> = Vec::new();
    hp_logs::read(
        &src,
        &mut |c| {
            topics.insert(c.id, (c.topic.clone(), c.msgtype.clone()));
        },
        &mut |c, m| {
            msgs.push((c.topic.clone(), m.log_time_ns, m.data.to_vec()));
            hp_logs::Flow::Continue
        },
    )
    .unwrap();
    for (topic, ty) in topics.values() {
        w.topic(topic, ty).unwrap();
    }
    for (topic, t, data) in &msgs {
        w.write(topic, *t, data).unwrap();
    }
    w.write(
        "/xr/head",
        1u64 << 63,
        &hp_logs::write::pose_stamped(0, "xr_world", [0.0, 1.6, 0.0], [0.0, 0.0, 0.0, 1.0]),
    )
    .unwrap();
    w.finish_mcap_only().unwrap();
    case.manifest(&format!(
        r#"schema = "hp.manifest/1"
[inputs.good]
glob = {:?}
schema = "raw.human-capture/1"
with = {{ labels = "{{stem}}.labels.json" }}
[inputs.bad]
glob = {:?}
schema = "raw.human-capture/1"
with = {{ labels = "{{stem}}.labels.json" }}
[stages.good]
uses = "ingest-human"
inputs = {{ captures = "inputs.good" }}
[stages.bad]
uses = "ingest-human"
inputs = {{ captures = "inputs.bad" }}
"#,
        format!("{}/*/episode_0.mcap", world.join("human").display()),
        format!("{}/*/episode_0.mcap", case.dir.join("bad").display()),
    ));
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let rep = case.report();
    assert!(rep.quarantined().is_empty(), "{:?}", rep.quarantined());
    assert_eq!(rep.stage("bad")["counters"]["messages_without_time"], 1);
    assert_eq!(rep.stage("good")["counters"]["messages_without_time"], 0);
    let id = format!(
        "{}/episode_0",
        session.file_name().unwrap().to_string_lossy()
    );
    let frames = |stage: &str| {
        hp_episode::read_frames(
            &case
                .dir
                .join("build/out")
                .join(stage)
                .join("episodes")
                .join(&id)
                .join("frames.parquet"),
        )
        .unwrap()
    };
    let (good, bad) = (frames("good"), frames("bad"));
    assert_eq!(good.len(), bad.len());
    for (a, b) in good.iter().zip(&bad) {
        assert_eq!((a.t_ns, a.state, a.action), (b.t_ns, b.state, b.action));
    }
}
