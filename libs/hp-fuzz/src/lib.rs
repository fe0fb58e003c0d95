//! Fuzz targets: every parser that reads bytes someone else wrote, behind one
//! [`run`]`(target, bytes)`.
//!
//! Two users share these functions: the coverage-guided libFuzzer build in `fuzz/` (its own
//! workspace, instrumented with `-C passes=sancov-module` on stable Rust; `scripts/fuzz.sh`)
//! and the regression tests (`tests/it/fuzz.rs`), which replay every committed finding and
//! the built-in seeds in the ordinary test build. A target returns normally whether the
//! parser accepted the input or rejected it with an error: what counts as a finding is a
//! panic (overflow checks are on in both builds), an abort, a hang, or an allocation beyond
//! the bound the fuzzer enforces.
//!
//! Parsers that take a path get the bytes written to a scratch file first (a folder of
//! this process under `/dev/shm` where it exists), so they are fuzzed through the very
//! entry point the stages call.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use hp_logs::{Connection, Decoder, Dialect, Flow, Registry};

/// One parser of untrusted bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    /// An MCAP file: records, chunks (zstd, lz4), the summary; messages decoded by the
    /// schema the file carries.
    Mcap,
    /// A ROS 1 bag (format 2.0): records, chunks (none, bz2, lz4), connection headers;
    /// messages decoded by the definitions the bag carries.
    Bag1,
    /// A rosbag2 `metadata.yaml` and the storage file list it names.
    Bag2Metadata,
    /// A rosbag2 sqlite3 `.db3` (topics and messages tables); messages decoded.
    Db3,
    /// A message definition (first byte: dialect), then, after a NUL, one message decoded
    /// by it.
    Msgdef,
    /// CDR (ROS 2) bytes of one of the bundled types (first byte picks it), decoded and
    /// read as the typed messages the stages use.
    Cdr,
    /// The ROS 1 wire format of the same types, decoded and read as typed messages.
    Ros1Wire,
    /// A URDF, then the kinematic model built from it and forward kinematics at zero.
    Urdf,
    /// A pipeline manifest (TOML).
    Manifest,
    /// A stage job file (JSON).
    Job,
    /// An episode's `episode.json` sidecar.
    EpisodeMeta,
    /// A JPEG: the header (`jpeg_size`) and the full decode with its pixel cap.
    Jpeg,
    /// The sizes an HDF5 header states for a PH2D file's four datasets (`action`,
    /// `observation.state`, the two image datasets; see [`hdf5_shape_input`]) through
    /// `hp_core::h5shape`, the checks `ingest-human` runs before it reads anything. The
    /// bytes the stage would then allocate must be within the stated bounds. (The HDF5
    /// format itself is parsed by the HDF5 C library, not by code of ours.)
    Hdf5Shape,
    /// An `episode-stats.bin` (an episode's binary statistics, which `stats` reads once
    /// per pass): what it accepts must re-encode to a file that decodes to the same.
    EpisodeSketch,
}

impl Target {
    pub const ALL: [Target; 14] = [
        Target::Mcap,
        Target::Bag1,
        Target::Bag2Metadata,
        Target::Db3,
        Target::Msgdef,
        Target::Cdr,
        Target::Ros1Wire,
        Target::Urdf,
        Target::Manifest,
        Target::Job,
        Target::EpisodeMeta,
        Target::Jpeg,
        Target::Hdf5Shape,
        Target::EpisodeSketch,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Target::Mcap => "mcap",
            Target::Bag1 => "bag1",
            Target::Bag2Metadata => "bag2-metadata",
            Target::Db3 => "db3",
            Target::Msgdef => "msgdef",
            Target::Cdr => "cdr",
            Target::Ros1Wire => "ros1-wire",
            Target::Urdf => "urdf",
            Target::Manifest => "manifest",
            Target::Job => "job",
            Target::EpisodeMeta => "episode-meta",
            Target::Jpeg => "jpeg",
            Target::Hdf5Shape => "hdf5-shape",
            Target::EpisodeSketch => "episode-sketch",
        }
    }

    pub fn from_name(name: &str) -> Option<Target> {
        Target::ALL.into_iter().find(|t| t.name() == name)
    }
}

/// The bundled message types the `cdr` and `ros1-wire` targets pick from (the first byte,
/// modulo the count): the types the stages read.
pub const TYPED: [&str; 7] = [
    "sensor_msgs/msg/JointState",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/Image",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseArray",
    "tf2_msgs/msg/TFMessage",
    "std_msgs/msg/Float64MultiArray",
];

/// Run one input through one target. Returns normally for accepted and rejected input.
pub fn run(target: Target, data: &[u8]) {
    match target {
        Target::Mcap => {
            let p = scratch_file("in.mcap", data);
            let _ = hp_logs::mcapfile::read_summary(&p);
            read_log(|c, m| hp_logs::mcapfile::read(&p, c, m));
        }
        Target::Bag1 => {
            let p = scratch_file("in.bag", data);
            read_log(|c, m| hp_logs::bag1::read(&p, c, m));
        }
        Target::Bag2Metadata => {
            let p = scratch_file("bag2/metadata.yaml", data);
            let _ = hp_logs::bag2::read_metadata(&p);
            if let Some(dir) = p.parent() {
                let _ = hp_logs::bag2::storage_files(dir);
            }
        }
        Target::Db3 => {
            let p = scratch_file("in.db3", data);
            read_log(|c, m| hp_logs::bag2::read_db3(&p, None, c, m));
        }
        Target::Msgdef => {
            let (&first, rest) = data.split_first().unwrap_or((&0, &[]));
            let dialect = if first & 1 == 0 {
                Dialect::Ros2
            } else {
                Dialect::Ros1
            };
            let split = rest.iter().position(|&b| b == 0).unwrap_or(rest.len());
            let text = String::from_utf8_lossy(&rest[..split]);
            let msg = rest.get(split + 1..).unwrap_or(&[]);
            let fallback = |n: &str| hp_logs::builtin::definition(n, dialect);
            if let Ok(reg) = Registry::parse("fuzz_msgs/msg/Root", &text, dialect, Some(&fallback))
                && let Ok(v) = hp_logs::decode::decode(&reg, msg)
            {
                typed(v);
            }
        }
        Target::Cdr | Target::Ros1Wire => {
            let (&first, rest) = data.split_first().unwrap_or((&0, &[]));
            let name = TYPED[usize::from(first) % TYPED.len()];
            let dialect = if target == Target::Cdr {
                Dialect::Ros2
            } else {
                Dialect::Ros1
            };
            if let Some(reg) = bundled(name, dialect)
                && let Ok(v) = hp_logs::decode::decode(reg, rest)
            {
                typed(v);
            }
        }
        Target::Urdf => {
            let text = String::from_utf8_lossy(data);
            if let Ok(u) = hp_core::urdf::Urdf::parse(&text) {
                let _ = u.traversal_order();
                let _ = u.pinocchio_order();
                if let Ok(m) = hp_core::kinematics::Model::from_urdf(&u) {
                    let q = vec![0.0; m.nq()];
                    let _ = m.link_poses(&q);
                }
            }
        }
        Target::Manifest => {
            let p = scratch_file("project/manifests/fuzz.toml", data);
            let _ = hp_manifest::Manifest::load(&p);
        }
        Target::Job => {
            let p = scratch_file("job.json", data);
            if let Ok(job) = hp_core::stage::Job::read(&p) {
                let _ = job.param_str("robot");
                let _ = job.param_f64("fps");
                let _ = job.param_str_list("cameras");
                let _ = job.episode_input("episodes");
                let _ = job.artifact_inputs("shards");
                let _ = job.collection_len("episodes");
            }
        }
        Target::EpisodeMeta => {
            let p = scratch_file("episode/episode.json", data);
            if let Some(dir) = p.parent() {
                let _ = hp_episode::read_meta(dir);
            }
        }
        Target::Jpeg => {
            let _ = hp_episode::jpeg_size(data);
            let _ = hp_episode::jpeg::decode_rgb(data);
        }
        Target::EpisodeSketch => {
            use hp_stats::sketch::{decode, encode};
            if let Ok((json, state, action)) = decode(data) {
                let again = decode(&encode(&json, &state, &action));
                assert!(
                    again.is_ok_and(|(j, s, a)| (&j, &s, &a) == (&json, &state, &action)),
                    "an accepted sketch does not survive its own round trip"
                );
            }
        }
        Target::Hdf5Shape => {
            use hp_core::h5shape::{self, FLOOR_BYTES, MAX_BYTES, MAX_INFLATION};
            let d = hdf5_shape_input(data);
            for x in &d {
                if let Ok(b) = h5shape::read_bytes("x", x) {
                    let allowed = x
                        .storage_bytes
                        .saturating_mul(MAX_INFLATION)
                        .max(FLOOR_BYTES);
                    assert!(b as u64 <= MAX_BYTES.min(allowed), "{x:?} reads {b} bytes");
                }
            }
            if d.len() >= 2
                && let Ok(s) = h5shape::ph2d_shapes(&d[0], &d[1], 128, [d.get(2), d.get(3)])
            {
                // What ingest-human then reads: both tables and each image dataset whole.
                assert!(s.frames as u64 * 128 * 4 <= MAX_BYTES, "{s:?}");
                for (k, len) in s.image_row_len.iter().enumerate() {
                    if let Some(len) = len {
                        assert!((s.frames as u64).saturating_mul(*len as u64) <= MAX_BYTES);
                        assert_eq!(d[2 + k].shape, [s.frames as u64, *len as u64]);
                    }
                }
            }
        }
    }
}

/// The `hdf5-shape` target's input: up to four datasets, each a rank byte (mod 4), that
/// many little-endian `u64` dimensions, an element-size byte and a little-endian `u64` of
/// bytes in the file; a dataset cut short ends the list.
pub fn hdf5_shape_input(mut data: &[u8]) -> Vec<hp_core::h5shape::DatasetInfo> {
    fn u64_le(data: &mut &[u8]) -> Option<u64> {
        let (b, rest) = data.split_first_chunk::<8>()?;
        *data = rest;
        Some(u64::from_le_bytes(*b))
    }
    let mut out = Vec::new();
    while out.len() < 4 {
        let Some((&rank, rest)) = data.split_first() else {
            break;
        };
        data = rest;
        let Some(shape) = (0..rank % 4)
            .map(|_| u64_le(&mut data))
            .collect::<Option<Vec<_>>>()
        else {
            break;
        };
        let Some((&elem, rest)) = data.split_first() else {
            break;
        };
        data = rest;
        let Some(storage_bytes) = u64_le(&mut data) else {
            break;
        };
        out.push(hp_core::h5shape::DatasetInfo {
            shape,
            elem_bytes: elem as u64,
            storage_bytes,
        });
    }
    out
}

/// The `hdf5-shape` encoding of `datasets` (the inverse of [`hdf5_shape_input`]).
pub fn hdf5_shape_bytes(datasets: &[hp_core::h5shape::DatasetInfo]) -> Vec<u8> {
    let mut b = Vec::new();
    for d in datasets {
        b.push(d.shape.len() as u8);
        for x in &d.shape {
            b.extend_from_slice(&x.to_le_bytes());
        }
        b.push(d.elem_bytes as u8);
        b.extend_from_slice(&d.storage_bytes.to_le_bytes());
    }
    b
}

/// Read every message of a log and decode it by its connection's definition, as the
/// ingest stages do.
fn read_log<F>(read: F)
where
    F: FnOnce(
        &mut dyn FnMut(&Connection),
        &mut dyn FnMut(&Connection, hp_logs::RawMessage<'_>) -> Flow,
    ) -> Result<hp_logs::ReadReport, hp_logs::LogError>,
{
    // Connections are few: a list, looked up by id.
    let decoders = std::cell::RefCell::new(Vec::<(u32, Decoder)>::new());
    let mut on_conn = |c: &Connection| {
        let mut ds = decoders.borrow_mut();
        if !ds.iter().any(|(id, _)| *id == c.id) {
            ds.push((c.id, Decoder::new(c)));
        }
    };
    let mut on_msg = |c: &Connection, m: hp_logs::RawMessage<'_>| {
        let mut ds = decoders.borrow_mut();
        let i = match ds.iter().position(|(id, _)| *id == c.id) {
            Some(i) => i,
            None => {
                ds.push((c.id, Decoder::new(c)));
                ds.len() - 1
            }
        };
        if let Ok(v) = ds[i].1.decode(&c.topic, m.data) {
            typed(v);
        }
        Flow::Continue
    };
    let _ = read(&mut on_conn, &mut on_msg);
}

/// Read a decoded message as each typed message the stages use (each rejects what is not
/// its shape).
fn typed(v: hp_logs::Value) {
    let _ = hp_logs::typed::joint_state(&v);
    let _ = hp_logs::typed::pose_stamped(&v);
    let _ = hp_logs::typed::pose_array(&v);
    let _ = hp_logs::typed::compressed_image(v.clone());
    let _ = hp_logs::typed::raw_image(v.clone());
    let _ = hp_logs::typed::any_compressed_image(v);
}

fn bundled(name: &str, dialect: Dialect) -> Option<&'static Registry> {
    static REGS: OnceLock<Vec<(String, Dialect, Registry)>> = OnceLock::new();
    let regs = REGS.get_or_init(|| {
        let mut out = Vec::new();
        for n in TYPED {
            for d in [Dialect::Ros2, Dialect::Ros1] {
                // ROS 1 bags always carry their definitions; the fuzzer uses the ROS 2
                // field lists parsed in the ROS 1 dialect (same fields, ROS 1 wire rules).
                let text = hp_logs::builtin::definition_text(n);
                let reg = text.and_then(|t| {
                    let fb = |x: &str| hp_logs::builtin::definition(x, Dialect::Ros2);
                    Registry::parse(n, &t, d, Some(&fb)).ok()
                });
                if let Some(reg) = reg {
                    out.push((n.to_string(), d, reg));
                }
            }
        }
        out
    });
    regs.iter()
        .find(|(n, d, _)| n == name && *d == dialect)
        .map(|(_, _, r)| r)
}

/// This process's scratch folder: `HP_FUZZ_SCRATCH`, else under `/dev/shm` (memory) where
/// it exists, else the temp folder.
pub fn scratch_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = std::env::var_os("HP_FUZZ_SCRATCH")
            .map(PathBuf::from)
            .or_else(|| Some(PathBuf::from("/dev/shm")).filter(|p| p.is_dir()))
            .unwrap_or_else(std::env::temp_dir);
        base.join(format!("hp-fuzz-{}", std::process::id()))
    })
}

fn scratch_file(rel: &str, data: &[u8]) -> PathBuf {
    let p = scratch_dir().join(rel);
    if let Some(d) = p.parent() {
        let _ = std::fs::create_dir_all(d);
    }
    // A scratch folder that cannot be written is the machine's problem, not a finding:
    // fail loudly so the fuzzer does not run on stale bytes.
    std::fs::write(&p, data)
        .unwrap_or_else(|e| panic!("hp-fuzz: cannot write scratch {}: {e}", p.display()));
    p
}

/// Seeds made here, beside the real files the fuzz script collects: the bundled
/// definitions (for `msgdef`) and one well-formed message of every typed message in both
/// wire formats (for `cdr` and `ros1-wire`).
pub fn builtin_seeds(target: Target) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    match target {
        Target::Msgdef => {
            for (i, n) in TYPED.iter().enumerate() {
                if let Some(t) = hp_logs::builtin::definition_text(n) {
                    for dialect in [0u8, 1] {
                        let mut b = vec![dialect];
                        b.extend_from_slice(t.as_bytes());
                        b.push(0);
                        b.extend_from_slice(&cdr_seed(i));
                        out.push((format!("builtin-{i}-{dialect}"), b));
                    }
                }
            }
        }
        Target::Cdr | Target::Ros1Wire => {
            for i in 0..TYPED.len() {
                let mut b = vec![i as u8];
                if target == Target::Cdr {
                    b.extend_from_slice(&cdr_seed(i));
                } else {
                    b.extend_from_slice(&ros1_seed(i));
                }
                out.push((format!("builtin-{i}"), b));
            }
        }
        Target::Jpeg => {
            // Colour and grey, sizes that are and are not multiples of the 8×8 block.
            for (w, h) in [(8usize, 8usize), (17, 9), (64, 48)] {
                let px: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
                if let Ok(j) = hp_episode::jpeg::encode_rgb(&px, w, h, 90) {
                    out.push((format!("rgb-{w}x{h}"), j));
                }
            }
        }
        Target::Urdf => {
            // The three robots' URDFs as embedded in hp-core (what the stages parse).
            for r in hp_core::kinematics::RobotKind::ALL {
                out.push((r.name().to_string(), r.urdf_text().as_bytes().to_vec()));
            }
        }
        Target::EpisodeMeta => {
            let mut m = hp_episode::EpisodeMeta::new(
                "ep_0",
                "h1_2_inspire",
                hp_episode::Source {
                    format: "rosbag2-mcap".into(),
                    files: [("a.mcap".to_string(), "0a".repeat(32))].into(),
                    attrs: Default::default(),
                },
            );
            m.cameras = vec!["left".into(), "right".into()];
            m.image_size = Some([640, 480]);
            m.joint_names = vec!["left_shoulder_pitch_joint".into()];
            m.repairs.insert("poses_held".into(), 2);
            m.transforms
                .push(serde_json::json!({"stage": "slow", "alpha": 4}));
            if let Ok(j) = serde_json::to_vec_pretty(&m) {
                out.push(("robot".into(), j));
            }
        }
        Target::Job => {
            out.push(("map".into(), JOB_MAP.as_bytes().to_vec()));
            out.push(("reduce".into(), JOB_REDUCE.as_bytes().to_vec()));
        }
        Target::EpisodeSketch => {
            // What episode-stats writes: a smooth series, one with extremes, and none.
            let rows = |n: usize, far: bool| -> Vec<[f64; hp_core::layout::DIM]> {
                (0..n)
                    .map(|i| {
                        std::array::from_fn(|k| match (far, i, k) {
                            (true, 0, 0) => -1e300,
                            (true, 1, 1) => 1e300,
                            _ => ((i * 31 + k * 7) % 97) as f64 * 3e-3 - 0.1,
                        })
                    })
                    .collect()
            };
            for (name, n, far) in [
                ("smooth", 40, false),
                ("extremes", 12, true),
                ("empty", 0, false),
            ] {
                let s = hp_stats::Summary::of(&rows(n, far));
                out.push((
                    name.into(),
                    hp_stats::sketch::encode(br#"{"episode":"seed"}"#, &s, &s),
                ));
            }
        }
        Target::Hdf5Shape => {
            // The PH2D fixtures' layouts (tests/data/ph2d): stereo, mono, compressed rows.
            use hp_core::h5shape::DatasetInfo;
            let d = |shape: &[u64], elem: u64, storage: u64| DatasetInfo {
                shape: shape.to_vec(),
                elem_bytes: elem,
                storage_bytes: storage,
            };
            let t = d(&[16, 128], 4, 8192);
            let img = d(&[16, 30_000], 1, 480_000);
            let packed = d(&[16, 30_000], 1, 4_000);
            for (name, set) in [
                (
                    "stereo",
                    vec![t.clone(), t.clone(), img.clone(), img.clone()],
                ),
                ("mono", vec![t.clone(), t.clone(), img]),
                (
                    "gzip-rows",
                    vec![t.clone(), t.clone(), packed.clone(), packed],
                ),
                ("no-images", vec![t.clone(), t]),
            ] {
                out.push((name.into(), hdf5_shape_bytes(&set)));
            }
        }
        _ => {}
    }
    out
}

const JOB_MAP: &str = r#"{"schema":"hp.job/2","stage":"retarget","version":3,"instance":"retarget","kind":"map","key":"ab12","episode":"ep_0","params":{"robot":"h1_2_inspire","fps":30.0,"cameras":["left","right"]},"inputs":{"episodes":{"kind":"episode","episode":{"id":"ep_0","path":"/x/ep_0","labels":{"task":"pour","embodiment":"human"},"digest":"cd34"}}},"outputs":{"episodes":"/x/out"},"report":"/x/report.json"}"#;
const JOB_REDUCE: &str = r#"{"schema":"hp.job/2","stage":"train","version":1,"instance":"hat","kind":"reduce","key":"ef56","params":{"steps":3},"inputs":{"shards":{"kind":"artifacts","items":[{"source":"shard.shards","path":"/x/shard","digest":"0a"}]},"episodes":{"kind":"collection","members":"/x/members.jsonl","count":2}},"outputs":{"checkpoint":"/x/ck"},"report":"/x/r.json","scratch":"/x/s"}"#;

fn cdr_seed(i: usize) -> Vec<u8> {
    use hp_logs::write as w;
    let names: Vec<String> = ["a", "b"].iter().map(|s| s.to_string()).collect();
    match TYPED[i] {
        "sensor_msgs/msg/JointState" => w::joint_state(1_000, &names, &[0.5, -0.5]),
        "sensor_msgs/msg/CompressedImage" => {
            w::compressed_image(2_000, "cam", "jpeg", &[0xff, 0xd8, 0xff, 0xd9])
        }
        "geometry_msgs/msg/PoseStamped" => {
            w::pose_stamped(3_000, "world", [1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0])
        }
        "geometry_msgs/msg/PoseArray" => w::pose_array(
            4_000,
            "world",
            &[([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0]); 2],
        ),
        _ => {
            // Image, TFMessage, Float64MultiArray: a header-shaped prefix and some bytes.
            let mut c = w::Cdr::new();
            c.header(5_000, "x")
                .u32(2)
                .u32(2)
                .string("rgb8")
                .u8(0)
                .u32(6);
            c.bytes(&[1, 2, 3, 4, 5, 6]);
            c.finish()
        }
    }
}

/// ROS 1 wire bytes: little-endian, no encapsulation header, no alignment, u32 lengths.
fn ros1_seed(i: usize) -> Vec<u8> {
    let mut b = Vec::new();
    let u32_ = |b: &mut Vec<u8>, v: u32| b.extend_from_slice(&v.to_le_bytes());
    let string = |b: &mut Vec<u8>, s: &str| {
        b.extend_from_slice(&(s.len() as u32).to_le_bytes());
        b.extend_from_slice(s.as_bytes());
    };
    // ROS 2 field lists in the ROS 1 dialect: Header is stamp (sec, nanosec) + frame_id.
    u32_(&mut b, 7);
    u32_(&mut b, 8);
    string(&mut b, "frame");
    match TYPED[i] {
        "sensor_msgs/msg/JointState" => {
            u32_(&mut b, 1);
            string(&mut b, "j");
            for _ in 0..3 {
                u32_(&mut b, 1);
                b.extend_from_slice(&0.25f64.to_le_bytes());
            }
        }
        "sensor_msgs/msg/CompressedImage" => {
            string(&mut b, "jpeg");
            u32_(&mut b, 4);
            b.extend_from_slice(&[0xff, 0xd8, 0xff, 0xd9]);
        }
        _ => {
            for k in 0..7 {
                b.extend_from_slice(&(k as f64).to_le_bytes());
            }
        }
    }
    b
}
