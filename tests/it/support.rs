//! Helpers: locate the binaries, write cases, run `pipeline`, read its report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

/// The folder holding `pipeline` and the stage binaries (`target/<profile>/`). `cargo
/// test -p tests` does not rebuild them (they are not its dependencies), so the first
/// call checks each binary against the sources cargo's dep-info file lists for it and
/// fails with the command to run if one is older than a source it was built from.
pub fn bin_dir() -> PathBuf {
    static CHECKED: std::sync::OnceLock<()> = std::sync::OnceLock::new();
    let map = PathBuf::from(env!("CARGO_BIN_EXE_hp-test-map"));
    let dir = map
        .parent()
        .expect("binaries live in a folder")
        .to_path_buf();
    CHECKED.get_or_init(|| {
        let stale = stale_binaries(&dir);
        assert!(
            stale.is_empty(),
            "stage binaries older than their sources (`cargo test -p tests` does not rebuild \
             them): run `cargo build --workspace --bins` first; stale: {stale:?}"
        );
    });
    dir
}

/// The binaries in `dir` older than a source listed in their `<name>.d` dep-info file.
fn stale_binaries(dir: &Path) -> Vec<String> {
    let mtime = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let mut stale = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return stale;
    };
    let mut deps: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "d"))
        .collect();
    deps.sort();
    for d in deps {
        let bin = d.with_extension("");
        let (Some(built), Ok(text)) = (mtime(&bin), std::fs::read_to_string(&d)) else {
            continue;
        };
        // `target: dep dep …` on the first line; spaces inside paths are escaped.
        let Some((_, list)) = text.lines().next().and_then(|l| l.split_once(": ")) else {
            continue;
        };
        let list = list.replace("\\ ", "\u{0}");
        let newer = list
            .split(' ')
            .filter(|s| !s.is_empty())
            .map(|s| PathBuf::from(s.replace('\u{0}', " ")))
            .find(|src| mtime(src).is_some_and(|m| m > built));
        if let Some(src) = newer {
            let name = bin.file_name().map(|n| n.to_string_lossy().into_owned());
            stale.push(format!(
                "{} (older than {})",
                name.unwrap_or_default(),
                src.display()
            ));
        }
    }
    stale
}

pub fn pipeline_bin() -> PathBuf {
    let p = bin_dir().join("pipeline");
    assert!(
        p.is_file(),
        "{} is missing: build the workspace's binaries first (`cargo build --workspace --bins`)",
        p.display()
    );
    p
}

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the repository")
        .to_path_buf()
}

/// The rows of a flat Parquet table as column name → value maps.
pub fn parquet_rows(path: &Path) -> Vec<BTreeMap<String, parquet::record::Field>> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let r = SerializedFileReader::new(std::fs::File::open(path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    r.get_row_iter(None)
        .unwrap()
        .map(|row| {
            row.unwrap()
                .get_column_iter()
                .map(|(n, v)| (n.clone(), v.clone()))
                .collect()
        })
        .collect()
}

/// A fresh project folder for one test.
pub struct Case {
    pub dir: PathBuf,
}

impl Case {
    pub fn new(name: &str) -> Case {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join("it")
            .join(format!("{name}-{}", std::process::id()));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).unwrap();
        }
        std::fs::create_dir_all(dir.join("raw")).unwrap();
        Case { dir }
    }

    pub fn write(&self, rel: &str, text: &str) {
        let p = self.dir.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, text).unwrap();
    }

    /// `n` raw episodes `raw/ep_<i>.txt` holding `i`, `i+1`, `i+2`.
    pub fn episodes(&self, n: usize) {
        for i in 0..n {
            self.write(
                &format!("raw/ep_{i}.txt"),
                &format!("{}\n{}\n{}\n", i, i + 1, i + 2),
            );
        }
    }

    pub fn manifest(&self, text: &str) {
        self.write("m.toml", text);
    }

    pub fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(pipeline_bin());
        c.current_dir(&self.dir).arg("-m").arg("m.toml").args(args);
        c.env_remove("PIPELINE_STAGE_PATH");
        c.env_remove("RAYON_NUM_THREADS");
        c
    }

    pub fn pipeline(&self, args: &[&str]) -> Run {
        let out = self.command(args).output().expect("pipeline runs");
        Run::from(out)
    }

    pub fn report(&self) -> Report {
        let text = std::fs::read_to_string(self.dir.join("build/reports/last-run.json"))
            .expect("a run report");
        Report(serde_json::from_str(&text).unwrap())
    }

    pub fn read_bytes(&self, rel: &str) -> Vec<u8> {
        std::fs::read(self.dir.join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
    }

    pub fn read(&self, rel: &str) -> String {
        std::fs::read_to_string(self.dir.join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
    }

    /// Every file reachable under `build/out` (through the links) and the lock file,
    /// as relative path -> bytes: what "byte-identical outputs" compares.
    pub fn outputs(&self) -> BTreeMap<String, Vec<u8>> {
        let mut m = BTreeMap::new();
        walk(&self.dir.join("build/out"), "", &mut m);
        m.insert(
            "pipeline.lock".into(),
            std::fs::read(self.dir.join("build/pipeline.lock")).unwrap(),
        );
        m
    }
}

fn walk(dir: &Path, rel: &str, m: &mut BTreeMap<String, Vec<u8>>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().flatten().collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let name = format!("{rel}/{}", e.file_name().to_string_lossy());
        let p = e.path();
        if p.is_dir() {
            walk(&p, &name, m);
        } else {
            m.insert(name, std::fs::read(&p).unwrap());
        }
    }
}

pub struct Run {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

impl From<Output> for Run {
    fn from(o: Output) -> Run {
        Run {
            code: o.status.code().unwrap_or(-1),
            stdout: String::from_utf8_lossy(&o.stdout).to_string(),
            stderr: String::from_utf8_lossy(&o.stderr).to_string(),
        }
    }
}

impl Run {
    #[track_caller]
    pub fn ok(self) -> Run {
        assert_eq!(
            self.code, 0,
            "stdout:\n{}\nstderr:\n{}",
            self.stdout, self.stderr
        );
        self
    }
}

pub struct Report(pub Value);

impl Report {
    pub fn stage(&self, name: &str) -> &Value {
        self.0["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["stage"] == name)
            .unwrap_or_else(|| panic!("no stage {name} in report"))
    }

    /// (ran, cached) of a stage.
    pub fn ran_cached(&self, name: &str) -> (u64, u64) {
        let s = self.stage(name);
        (s["ran"].as_u64().unwrap(), s["cached"].as_u64().unwrap())
    }

    pub fn count(&self, stage: &str, what: &str) -> u64 {
        self.stage(stage)[what].as_u64().unwrap()
    }

    /// The run's quarantine entries (stage, episode, file, frame, reason).
    pub fn quarantined(&self) -> Vec<Value> {
        self.0["quarantined"]
            .as_array()
            .cloned()
            .unwrap_or_default()
    }

    pub fn total(&self, what: &str) -> u64 {
        self.0[what].as_u64().unwrap()
    }
}

/// A three-stage chain (map -> map -> reduce) over `raw/*.txt` (`tests/data/chain.toml`, which
/// the orchestrator and Slurm benchmarks use too).
pub const CHAIN: &str = concat!("\n", include_str!("../data/chain.toml"));

/// `text` against the committed snapshot `tests/it/snapshots/<name>.snap`,
/// with the case folder, 64-hex digests and 16-hex key prefixes redacted. A mismatch
/// fails the test; `INSTA_UPDATE=always cargo test` (or `cargo insta review`) updates it.
pub fn assert_snapshot(case: &Case, name: &str, text: &str) {
    let mut settings = insta::Settings::clone_current();
    let dir = case.dir.display().to_string();
    let escaped: String = dir
        .chars()
        .flat_map(|c| {
            let special = "\\.+*?()|[]{}^$#&-~".contains(c);
            special.then_some('\\').into_iter().chain([c])
        })
        .collect();
    settings.add_filter(&escaped, "[CASE]");
    settings.add_filter(r"\b[0-9a-f]{64}\b", "[DIGEST]");
    settings.add_filter(r"\b[0-9a-f]{16}-dry\b", "[KEY]-dry");
    settings.set_omit_expression(true);
    settings.set_prepend_module_to_snapshot(false);
    settings.bind(|| insta::assert_snapshot!(name, text));
}

/// `manifests/demo.toml` without its held-out test set (the `robot_test` input, its ingest
/// and `evaluate`), for cases whose world has no test episodes.
pub fn demo_without_test_set() -> String {
    std::fs::read_to_string(repo_root().join("manifests/demo.toml"))
        .unwrap()
        .split("\n\n")
        .filter(|block| !block.contains("robot_test"))
        .collect::<Vec<_>>()
        .join("\n\n")
}

/// The stages of `manifests/demo.toml` (without its test set) but `skip`, for `pipeline run <stages…>`: tests
/// about ingest leave the (separately tested) training out.
pub fn demo_stages_but(skip: &[&str]) -> Vec<String> {
    let text = demo_without_test_set();
    text.lines()
        .filter_map(|l| l.strip_prefix("[stages.")?.strip_suffix(']'))
        .filter(|s| !skip.contains(s))
        .map(str::to_string)
        .collect()
}

/// A DINOv2 weights folder (`model.safetensors`, `config.json`) from the parity fixtures'
/// tiny random model, as `scripts/tiny-dinov2.sh` makes it for the demo.
pub fn tiny_dinov2(dir: &Path) {
    let data = repo_root().join("tests/data/dinov2");
    std::fs::create_dir_all(dir).unwrap();
    std::fs::copy(
        data.join("tiny.model.safetensors"),
        dir.join("model.safetensors"),
    )
    .unwrap();
    let cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("tiny.json")).unwrap()).unwrap();
    std::fs::write(dir.join("config.json"), cfg["config"].to_string()).unwrap();
}

/// synth's camera flags for worlds whose tests do not look at the pictures: 64x48 robot
/// frames and 640x360 human eyes (ingest makes 320x240 of any eye) instead of 640x480
/// and 1280x720. Rendering and encoding those frames was most of synth's time (a world
/// of 2 human, 2 robot and 8 test episodes: 19.8 s at the defaults, 6.2 s with small
/// robot frames alone), and every stage that reads pictures is faster too. The full
/// sizes go through the whole pipeline in scripts/test.sh's demo run.
pub const SMALL_CAMERAS: [&str; 4] = ["--robot-camera", "64x48", "--human-camera", "640x360"];

/// `synth generate --out OUT ARGS…`, which must succeed.
pub fn synth(out: &Path, args: &[&str]) {
    let o = Command::new(bin_dir().join("synth"))
        .args(["generate", "--out"])
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "synth: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A synthetic world of `human` + `robot` episodes (seeded) in `case.dir/world`, and the
/// demo manifest's inputs and ingest stages pointed at it (everything before
/// `[stages.slow]`, without `[pipeline] root`; `schema` kept when `keep_schema`).
/// `cameras`: synth's camera flags ([`SMALL_CAMERAS`] where the pictures do not matter).
pub fn synth_world_head(
    case: &Case,
    (human, robot, seed): (u32, u32, u32),
    cameras: &[&str],
    keep_schema: bool,
) -> String {
    let world = case.dir.join("world");
    let (human, robot, seed) = (human.to_string(), robot.to_string(), seed.to_string());
    let mut args = vec!["--human", &human, "--robot", &robot, "--seed", &seed];
    args.extend_from_slice(cameras);
    synth(&world, &args);
    let demo = demo_without_test_set();
    let head = demo
        .split("[stages.slow]")
        .next()
        .unwrap()
        .replace("data/synth/", "world/")
        .replace("[pipeline]\nroot = \"..\"\n", "");
    if keep_schema {
        head
    } else {
        head.replace("schema = \"hp.manifest/1\"\n", "")
    }
}
