//! The stage protocol: the one boundary between `pipeline` and the stage binaries.
//!
//! A stage binary answers two commands:
//!
//! * `<stage> describe` prints its [`StageDescription`] as JSON on stdout (name, version,
//!   kind, ports with schema ids, parameters with types and defaults). `pipeline` validates
//!   manifests against this, so the stages themselves are the source of truth.
//! * `<stage> run --job <job.json>` executes one [`Job`]: it reads only the job's inputs,
//!   writes only under the job's output directories and its report path, logs to stderr,
//!   and exits with an [`ExitStatus`]: 0 done, 1 bad input, 2 internal error.
//! * `<stage> run --batch <batch.json>` executes many jobs of one map stage in one process
//!   ([`JobBatch`], `hp.job-batch/2`), in parallel on rayon's pool: each job exactly as
//!   `run --job` would, its outcome appended to the batch's results file as it finishes
//!   (so what finished before a crash is still known). A job is a job file or, inline,
//!   the job itself, whose report then comes back in its outcome's line instead of a
//!   file. The process exits 0 once every outcome is written, whatever the outcomes; the
//!   stage code still sees one job.
//!
//! A *map* stage gets one episode per job (port kind [`PortKind::Episode`]) and produces
//! one episode per output port; a *reduce* stage gets whole collections
//! ([`PortKind::Collection`]) or artifacts and produces artifacts.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::labels::Labels;
use crate::schema;

/// Map (one episode in, one out) or reduce (many in, one out).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StageKind {
    Map,
    Reduce,
}

/// What flows through a port.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PortKind {
    /// One episode (map stages' per-episode inputs and outputs).
    Episode,
    /// Every episode of one or more upstream episode ports (reduce inputs).
    Collection,
    /// One directory produced by a reduce stage.
    Artifact,
    /// One or more directories produced by reduce stages, in the manifest's order, each
    /// named by its source (`stage.port`): e.g. the checkpoints `evaluate` compares.
    Artifacts,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PortSpec {
    pub name: String,
    pub kind: PortKind,
    /// Schema id `name/major` of what flows through the port.
    pub schema: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub doc: String,
    /// An input the manifest may leave unconnected (the job then lacks it).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub optional: bool,
}

/// Parameter types. `path` parameters name a local file whose *content* is part of the
/// cache key (model weights, calibration files).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ParamType {
    Bool,
    Int,
    Float,
    String,
    Path,
    IntList,
    FloatList,
    StringList,
}

impl ParamType {
    pub fn name(self) -> &'static str {
        match self {
            ParamType::Bool => "bool",
            ParamType::Int => "int",
            ParamType::Float => "float",
            ParamType::String => "string",
            ParamType::Path => "path",
            ParamType::IntList => "int-list",
            ParamType::FloatList => "float-list",
            ParamType::StringList => "string-list",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamSpec {
    pub name: String,
    #[serde(rename = "type")]
    pub ty: ParamType,
    /// `None`: the manifest must set it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub default: Option<Value>,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub doc: String,
}

/// What `<stage> describe` prints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageDescription {
    pub schema: String,
    pub name: String,
    /// Bumped whenever the stage's output for the same inputs changes; part of every
    /// cache key.
    pub version: u32,
    pub kind: StageKind,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub summary: String,
    pub inputs: Vec<PortSpec>,
    pub outputs: Vec<PortSpec>,
    pub params: Vec<ParamSpec>,
    /// Long-running stages (training) that save progress: their jobs get a `scratch`
    /// folder that survives a killed run and is removed once the outputs are committed.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub resumable: bool,
}

impl StageDescription {
    pub fn new(name: &str, version: u32, kind: StageKind, summary: &str) -> Self {
        StageDescription {
            schema: schema::STAGE_DESCRIPTION.to_string(),
            name: name.to_string(),
            version,
            kind,
            summary: summary.to_string(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            params: Vec::new(),
            resumable: false,
        }
    }

    /// Ask for a `scratch` folder that persists across killed runs of the same task.
    pub fn resumable(mut self) -> Self {
        self.resumable = true;
        self
    }

    pub fn input(mut self, name: &str, kind: PortKind, schema: &str, doc: &str) -> Self {
        self.inputs.push(port(name, kind, schema, doc));
        self
    }

    /// An input that may be left unconnected; see [`Job::has_input`].
    pub fn optional_input(mut self, name: &str, kind: PortKind, schema: &str, doc: &str) -> Self {
        let mut p = port(name, kind, schema, doc);
        p.optional = true;
        self.inputs.push(p);
        self
    }

    pub fn output(mut self, name: &str, kind: PortKind, schema: &str, doc: &str) -> Self {
        self.outputs.push(port(name, kind, schema, doc));
        self
    }

    pub fn param(mut self, name: &str, ty: ParamType, default: Option<Value>, doc: &str) -> Self {
        self.params.push(ParamSpec {
            name: name.to_string(),
            ty,
            default,
            doc: doc.to_string(),
        });
        self
    }

    /// The protocol's own rules on a description: port kinds fit the stage kind, names are
    /// unique, defaults have their declared type.
    pub fn check(&self) -> Result<(), String> {
        schema::check_compatible(schema::STAGE_DESCRIPTION, &self.schema)?;
        let mut seen = std::collections::BTreeSet::new();
        let ports = self
            .inputs
            .iter()
            .map(|p| ("input", p))
            .chain(self.outputs.iter().map(|p| ("output", p)));
        for (side, p) in ports {
            if !seen.insert((side, p.name.as_str())) {
                return Err(format!("{side} port `{}` is declared twice", p.name));
            }
            schema::parse_id(&p.schema)
                .ok_or_else(|| format!("port `{}`: bad schema id `{}`", p.name, p.schema))?;
        }
        for p in &self.params {
            if !seen.insert(("param", p.name.as_str())) {
                return Err(format!("parameter `{}` is declared twice", p.name));
            }
            if let Some(d) = &p.default {
                check_param_type(p.ty, d).map_err(|e| format!("default of `{}`: {e}", p.name))?;
            }
        }
        match self.kind {
            StageKind::Map => {
                let n = self
                    .inputs
                    .iter()
                    .filter(|p| p.kind == PortKind::Episode)
                    .count();
                if n != 1 {
                    return Err(format!(
                        "a map stage has exactly one episode input port, found {n}"
                    ));
                }
                if self.inputs.iter().any(|p| p.kind == PortKind::Collection) {
                    return Err("a map stage cannot take a collection port".into());
                }
                if let Some(p) = self.outputs.iter().find(|p| p.kind != PortKind::Episode) {
                    return Err(format!(
                        "map stage output `{}` must be an episode port",
                        p.name
                    ));
                }
            }
            StageKind::Reduce => {
                if self.inputs.iter().any(|p| p.kind == PortKind::Episode) {
                    return Err("a reduce stage takes collections, not single episodes".into());
                }
                if let Some(p) = self.outputs.iter().find(|p| p.kind != PortKind::Artifact) {
                    return Err(format!(
                        "reduce stage output `{}` must be an artifact port",
                        p.name
                    ));
                }
            }
        }
        if self.outputs.is_empty() {
            return Err("a stage has at least one output port".into());
        }
        Ok(())
    }
}

fn port(name: &str, kind: PortKind, schema: &str, doc: &str) -> PortSpec {
    PortSpec {
        name: name.to_string(),
        kind,
        schema: schema.to_string(),
        doc: doc.to_string(),
        optional: false,
    }
}

/// Check a JSON value against a parameter type. Integers are accepted where floats are
/// expected (TOML users write `alpha = 4`).
pub fn check_param_type(ty: ParamType, v: &Value) -> Result<(), String> {
    let ok = match ty {
        ParamType::Bool => v.is_boolean(),
        ParamType::Int => v.is_i64(),
        ParamType::Float => v.is_number(),
        ParamType::String | ParamType::Path => v.is_string(),
        ParamType::IntList => v.as_array().is_some_and(|a| a.iter().all(Value::is_i64)),
        ParamType::FloatList => v.as_array().is_some_and(|a| a.iter().all(Value::is_number)),
        ParamType::StringList => v.as_array().is_some_and(|a| a.iter().all(Value::is_string)),
    };
    if ok {
        Ok(())
    } else {
        Err(format!("expected {}, found {}", ty.name(), value_kind(v)))
    }
}

pub fn value_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "bool",
        Value::Number(n) if n.is_i64() || n.is_u64() => "int",
        Value::Number(_) => "float",
        Value::String(_) => "string",
        Value::Array(_) => "array",
        Value::Object(_) => "table",
    }
}

/// One episode as handed to a stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeInput {
    /// Stable id, unique in the manifest (derived from the raw capture's relative path).
    pub id: String,
    /// The episode's artifact: a raw capture file or directory, or a committed stage
    /// output directory (read-only).
    pub path: PathBuf,
    /// Companion files of a raw capture, by role (e.g. `meta`, `video`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub companions: BTreeMap<String, PathBuf>,
    #[serde(default)]
    pub labels: Labels,
    /// Content digest of the artifact (hex BLAKE3).
    pub digest: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum JobInput {
    Episode {
        episode: EpisodeInput,
    },
    /// `count` episodes, one JSON [`EpisodeInput`] per line of the file `members`,
    /// sorted by id: a stage streams them ([`Job::collection`]) instead of holding a
    /// 27k-episode list in memory.
    Collection {
        count: u64,
        members: PathBuf,
    },
    Artifact {
        path: PathBuf,
        digest: String,
    },
    Artifacts {
        items: Vec<ArtifactItem>,
    },
}

/// One artifact of an [`JobInput::Artifacts`] port.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArtifactItem {
    /// The manifest's source, `stage.port`.
    pub source: String,
    pub path: PathBuf,
    pub digest: String,
    /// The source stage's matrix point (parameter → value), where it is a matrix
    /// instance (`<stage>@<i>`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub params: BTreeMap<String, Value>,
}

/// The job file: everything one execution of a stage may use.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Job {
    pub schema: String,
    /// The stage binary's name and version this job was planned for.
    pub stage: String,
    pub version: u32,
    /// The stage instance's name in the manifest.
    pub instance: String,
    pub kind: StageKind,
    /// The cache key of this execution (hex), for logs and provenance.
    pub key: String,
    /// The episode a map job works on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode: Option<String>,
    /// Fully resolved parameters (defaults filled in; `path` parameters absolute).
    pub params: BTreeMap<String, Value>,
    pub inputs: BTreeMap<String, JobInput>,
    /// One empty directory per output port; the stage writes only below these.
    pub outputs: BTreeMap<String, PathBuf>,
    /// Where the stage writes its [`StageReport`].
    pub report: PathBuf,
    /// Resumable stages: a folder keyed by the task's cache key that a killed run leaves
    /// behind for the next one (checkpoints); `pipeline` removes it after the commit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scratch: Option<PathBuf>,
}

impl Job {
    pub fn read(path: &Path) -> Result<Job, StageError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| StageError::internal(format!("reading job {}: {e}", path.display())))?;
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| StageError::internal(format!("job {}: {e}", path.display())))?;
        let found = v.get("schema").and_then(Value::as_str).unwrap_or("");
        schema::check_compatible(schema::JOB, found)
            .map_err(|e| StageError::internal(format!("job {}: {e}", path.display())))?;
        serde_json::from_value(v)
            .map_err(|e| StageError::internal(format!("job {}: {e}", path.display())))
    }

    pub fn param(&self, name: &str) -> Result<&Value, StageError> {
        self.params
            .get(name)
            .ok_or_else(|| StageError::internal(format!("job lacks parameter `{name}`")))
    }

    pub fn param_i64(&self, name: &str) -> Result<i64, StageError> {
        self.param(name)?
            .as_i64()
            .ok_or_else(|| StageError::internal(format!("parameter `{name}` is not an int")))
    }

    pub fn param_f64(&self, name: &str) -> Result<f64, StageError> {
        self.param(name)?
            .as_f64()
            .ok_or_else(|| StageError::internal(format!("parameter `{name}` is not a number")))
    }

    pub fn param_bool(&self, name: &str) -> Result<bool, StageError> {
        self.param(name)?
            .as_bool()
            .ok_or_else(|| StageError::internal(format!("parameter `{name}` is not a bool")))
    }

    pub fn param_str(&self, name: &str) -> Result<&str, StageError> {
        self.param(name)?
            .as_str()
            .ok_or_else(|| StageError::internal(format!("parameter `{name}` is not a string")))
    }

    /// A `string-list` parameter.
    pub fn param_str_list(&self, name: &str) -> Result<Vec<String>, StageError> {
        self.param(name)?
            .as_array()
            .and_then(|a| a.iter().map(|v| v.as_str().map(str::to_string)).collect())
            .ok_or_else(|| StageError::internal(format!("parameter `{name}` is not a string list")))
    }

    /// A `float-list` parameter.
    pub fn param_f64_list(&self, name: &str) -> Result<Vec<f64>, StageError> {
        self.param(name)?
            .as_array()
            .and_then(|a| a.iter().map(Value::as_f64).collect())
            .ok_or_else(|| StageError::internal(format!("parameter `{name}` is not a float list")))
    }

    /// The single episode of a map job's episode port.
    pub fn episode_input(&self, port: &str) -> Result<&EpisodeInput, StageError> {
        match self.inputs.get(port) {
            Some(JobInput::Episode { episode }) => Ok(episode),
            _ => Err(StageError::internal(format!(
                "job has no episode input `{port}`"
            ))),
        }
    }

    /// The episodes of a reduce job's collection port, in id order.
    /// The directory of an artifact input (a reduce stage's output).
    pub fn artifact_input(&self, port: &str) -> Result<&Path, StageError> {
        match self.inputs.get(port) {
            Some(JobInput::Artifact { path, .. }) => Ok(path),
            _ => Err(StageError::internal(format!(
                "job has no artifact input `{port}`"
            ))),
        }
    }

    /// The artifacts of an `artifacts` port, in the manifest's order.
    pub fn artifact_inputs(&self, port: &str) -> Result<&[ArtifactItem], StageError> {
        match self.inputs.get(port) {
            Some(JobInput::Artifacts { items }) => Ok(items),
            _ => Err(StageError::internal(format!(
                "job has no artifacts input `{port}`"
            ))),
        }
    }

    /// Whether the manifest connected this (optional) input.
    pub fn has_input(&self, port: &str) -> bool {
        self.inputs.contains_key(port)
    }

    /// The episodes of a reduce job's collection port, streamed from its members file
    /// in id order (strictly increasing ids; a short, unsorted or unreadable file is an
    /// internal error, since `pipeline` wrote it).
    pub fn collection(&self, port: &str) -> Result<Members, StageError> {
        match self.inputs.get(port) {
            Some(JobInput::Collection { count, members }) => Members::open(members, *count),
            _ => Err(StageError::internal(format!(
                "job has no collection input `{port}`"
            ))),
        }
    }

    /// How many episodes a collection port holds (without reading them).
    pub fn collection_len(&self, port: &str) -> Result<u64, StageError> {
        match self.inputs.get(port) {
            Some(JobInput::Collection { count, .. }) => Ok(*count),
            _ => Err(StageError::internal(format!(
                "job has no collection input `{port}`"
            ))),
        }
    }

    pub fn output_dir(&self, port: &str) -> Result<&Path, StageError> {
        self.outputs
            .get(port)
            .map(PathBuf::as_path)
            .ok_or_else(|| StageError::internal(format!("job has no output `{port}`")))
    }
}

/// Write a collection's members file: one JSON object per line, in the order given
/// (which must be by id). The episodes may be made as they are written (the planner
/// streams a reduce's 100k members).
pub fn write_members<E: std::borrow::Borrow<EpisodeInput>>(
    path: &Path,
    episodes: impl IntoIterator<Item = E>,
) -> std::io::Result<u64> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut n = 0;
    for e in episodes {
        serde_json::to_writer(&mut w, e.borrow())?;
        w.write_all(b"\n")?;
        n += 1;
    }
    w.flush()?;
    Ok(n)
}

/// The episodes of a collection, read one line at a time.
pub struct Members {
    path: PathBuf,
    lines: std::io::Lines<std::io::BufReader<std::fs::File>>,
    expected: u64,
    read: u64,
    last: Option<String>,
    done: bool,
}

impl Members {
    fn open(path: &Path, expected: u64) -> Result<Members, StageError> {
        use std::io::BufRead;
        let f = std::fs::File::open(path).map_err(|e| {
            StageError::internal(format!("collection members {}: {e}", path.display()))
        })?;
        Ok(Members {
            path: path.to_path_buf(),
            lines: std::io::BufReader::new(f).lines(),
            expected,
            read: 0,
            last: None,
            done: false,
        })
    }

    fn fail(&mut self, what: String) -> Option<Result<EpisodeInput, StageError>> {
        self.done = true;
        Some(Err(StageError::internal(format!(
            "collection members {} line {}: {what}",
            self.path.display(),
            self.read + 1
        ))))
    }
}

impl Iterator for Members {
    type Item = Result<EpisodeInput, StageError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.lines.next() {
            None if self.read == self.expected => {
                self.done = true;
                None
            }
            None => {
                let e = format!("ends after {} of {} episodes", self.read, self.expected);
                self.fail(e)
            }
            Some(Err(e)) => self.fail(e.to_string()),
            Some(Ok(line)) => {
                let e: EpisodeInput = match serde_json::from_str(&line) {
                    Ok(e) => e,
                    Err(e) => return self.fail(e.to_string()),
                };
                if self.read == self.expected {
                    return self.fail(format!(
                        "more than the {} episodes announced",
                        self.expected
                    ));
                }
                if self.last.as_deref().is_some_and(|l| l >= e.id.as_str()) {
                    return self.fail(format!("episode `{}` is out of id order", e.id));
                }
                self.last = Some(e.id.clone());
                self.read += 1;
                Some(Ok(e))
            }
        }
    }
}

/// One item a stage set aside, with where and why.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuarantineItem {
    /// The episode id (or another item name a reduce stage uses).
    pub item: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<u64>,
    pub reason: String,
}

/// A second collection read alongside the one a reduce walks, matched by id: both are in
/// increasing id order, so [`ById::take`] moves forward only (e.g. `shard`'s augment
/// variants, `export-lerobot`'s pre-encoded videos).
pub struct ById {
    members: Members,
    next: Option<EpisodeInput>,
}

impl ById {
    pub fn new(members: Members) -> ById {
        ById {
            members,
            next: None,
        }
    }

    /// The member with id `id`, if the collection has one. Ids asked for must increase;
    /// members with smaller ids are passed over.
    pub fn take(&mut self, id: &str) -> Result<Option<EpisodeInput>, StageError> {
        loop {
            if self.next.is_none() {
                match self.members.next() {
                    Some(e) => self.next = Some(e?),
                    None => return Ok(None),
                }
            }
            let cur = self.next.as_ref().expect("just set");
            match cur.id.as_str().cmp(id) {
                std::cmp::Ordering::Less => self.next = None,
                std::cmp::Ordering::Equal => return Ok(self.next.take()),
                std::cmp::Ordering::Greater => return Ok(None),
            }
        }
    }
}

/// What a stage reports besides its outputs: quarantined items, repair counters, warnings.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageReport {
    pub schema: String,
    #[serde(default)]
    pub quarantined: Vec<QuarantineItem>,
    /// Named counts (`frames_written`, `poses_held`, …), summed by `pipeline`.
    #[serde(default)]
    pub counters: BTreeMap<String, u64>,
    #[serde(default)]
    pub warnings: Vec<String>,
}

impl Default for StageReport {
    fn default() -> Self {
        StageReport {
            schema: schema::STAGE_REPORT.to_string(),
            quarantined: Vec::new(),
            counters: BTreeMap::new(),
            warnings: Vec::new(),
        }
    }
}

impl StageReport {
    pub fn count(&mut self, name: &str, n: u64) {
        *self.counters.entry(name.to_string()).or_insert(0) += n;
    }

    pub fn quarantine(&mut self, item: QuarantineItem) {
        self.quarantined.push(item);
    }

    pub fn read(path: &Path) -> Result<StageReport, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let r: StageReport =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        schema::check_compatible(schema::STAGE_REPORT, &r.schema)?;
        Ok(r)
    }
}

/// Exit statuses of a stage binary (and of `pipeline`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExitStatus {
    Done = 0,
    BadInput = 1,
    Internal = 2,
}

impl From<ExitStatus> for ExitCode {
    fn from(s: ExitStatus) -> ExitCode {
        ExitCode::from(s as u8)
    }
}

/// How a stage run fails.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The input is wrong (deterministically): the episode is quarantined, not retried.
    #[error("{file}{}: {reason}", frame.map(|f| format!(": frame {f}")).unwrap_or_default())]
    BadInput {
        file: String,
        frame: Option<u64>,
        reason: String,
    },
    /// A bug or an environment problem (disk full, …): the run fails. `source` keeps
    /// the library error it came from (typed, for `downcast_ref`); the message already
    /// includes its text.
    #[error("internal error: {message}")]
    Internal {
        message: String,
        source: Option<Box<dyn std::error::Error + Send + Sync + 'static>>,
    },
}

impl StageError {
    pub fn bad_input(
        file: impl AsRef<Path>,
        frame: Option<u64>,
        reason: impl Into<String>,
    ) -> Self {
        StageError::BadInput {
            file: file.as_ref().display().to_string(),
            frame,
            reason: reason.into(),
        }
    }

    /// An internal error from a message (a broken invariant, a bad parameter).
    pub fn internal(msg: impl std::fmt::Display) -> Self {
        StageError::Internal {
            message: msg.to_string(),
            source: None,
        }
    }

    /// An internal error from a library error, kept as the source:
    /// `.map_err(StageError::from_error)` works for every error type.
    pub fn from_error(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        StageError::Internal {
            message: e.to_string(),
            source: Some(Box::new(e)),
        }
    }

    /// A library error with what was being done: `context: error`.
    pub fn context(
        context: impl std::fmt::Display,
        e: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        StageError::Internal {
            message: format!("{context}: {e}"),
            source: Some(Box::new(e)),
        }
    }

    /// Wrap an I/O error on `path` as internal (use `bad_input` when the file is input).
    pub fn io(path: &Path, e: std::io::Error) -> Self {
        StageError::context(path.display(), e)
    }
}

/// The `main` of every stage binary: parses `describe` / `run --job FILE`, sets up
/// logging to stderr, runs `run`, writes the report and maps the outcome to an exit code.
/// Panics inside `run` become exit code 2 with the panic message logged.
pub fn stage_main<F>(description: StageDescription, run: F) -> ExitCode
where
    F: Fn(&Job, &mut StageReport) -> Result<(), StageError> + Sync,
{
    init_logging();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = description.name.clone();
    match args
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>()
        .as_slice()
    {
        ["describe"] => {
            let text = match serde_json::to_string_pretty(&description) {
                Ok(t) => t,
                Err(e) => {
                    tracing::error!("{name}: {e}");
                    return ExitStatus::Internal.into();
                }
            };
            let mut out = std::io::stdout().lock();
            if writeln!(out, "{text}").is_err() {
                return ExitStatus::Internal.into();
            }
            ExitStatus::Done.into()
        }
        ["run", "--job", path] => run_job(&description, Path::new(path), &run).0.into(),
        ["run", "--batch", path] => run_batch(&description, Path::new(path), &run).into(),
        _ => {
            let _ = writeln!(
                std::io::stderr(),
                "{name} {}: {}\n\nusage:\n  {name} describe       print the stage description (JSON)\n  {name} run --job FILE  run one job file written by `pipeline`\n  {name} run --batch FILE  run a batch of them (hp.job-batch/2)",
                description.version,
                description.summary
            );
            ExitStatus::Internal.into()
        }
    }
}

/// Many jobs of one map stage for one process (`run --batch`).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobBatch {
    pub schema: String,
    pub jobs: Vec<BatchJob>,
    /// Where each job's [`BatchResult`] is appended (JSON lines) as it finishes.
    pub results: PathBuf,
}

/// One job of a [`JobBatch`]: a job file, as `run --job` takes it, or the job itself.
/// An inline job's report is its [`BatchResult::report`] (no file is written): a local
/// batch of 50 episodes made, read and removed 100 small files for the two, each a new
/// inode, on a filesystem where the episode's own outputs are only two or three.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum BatchJob {
    File(PathBuf),
    Inline(Box<Job>),
}

/// One job's outcome in a batch: what its exit status would have been alone.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchResult {
    /// The job's index in [`JobBatch::jobs`].
    pub item: usize,
    /// 0 done, 1 bad input, 2 internal error.
    pub exit: u8,
    /// An internal error's message (the log has it too, among the other jobs' lines).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// An inline job's report (where `run --job` writes the job's `report` file), when
    /// it got as far as one: not after a panic or a wrong stage version.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub report: Option<StageReport>,
}

impl JobBatch {
    pub fn read(path: &Path) -> Result<JobBatch, StageError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| StageError::internal(format!("reading batch {}: {e}", path.display())))?;
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| StageError::internal(format!("batch {}: {e}", path.display())))?;
        let found = v.get("schema").and_then(Value::as_str).unwrap_or("");
        schema::check_compatible(schema::JOB_BATCH, found)
            .map_err(|e| StageError::internal(format!("batch {}: {e}", path.display())))?;
        serde_json::from_value(v)
            .map_err(|e| StageError::internal(format!("batch {}: {e}", path.display())))
    }
}

fn run_batch<F>(desc: &StageDescription, path: &Path, run: &F) -> ExitStatus
where
    F: Fn(&Job, &mut StageReport) -> Result<(), StageError> + Sync,
{
    use rayon::prelude::*;
    let batch = match JobBatch::read(path) {
        Ok(b) => b,
        Err(e) => {
            tracing::error!("{e}");
            return ExitStatus::Internal;
        }
    };
    let file = match std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&batch.results)
    {
        Ok(f) => std::sync::Mutex::new(f),
        Err(e) => {
            tracing::error!("opening {}: {e}", batch.results.display());
            return ExitStatus::Internal;
        }
    };
    let unwritten = batch
        .jobs
        .par_iter()
        .enumerate()
        .map(|(item, job)| {
            let (status, message, report) = match job {
                BatchJob::File(path) => {
                    let (status, message) = run_job(desc, path, run);
                    (status, message, None)
                }
                BatchJob::Inline(job) => run_inline(desc, job, run),
            };
            let line = BatchResult {
                item,
                exit: status as u8,
                message,
                report,
            };
            let mut f = file.lock().unwrap_or_else(|p| p.into_inner());
            serde_json::to_string(&line)
                .map_err(|e| e.to_string())
                .and_then(|l| writeln!(f, "{l}").map_err(|e| e.to_string()))
                .map_err(|e| tracing::error!("writing {}: {e}", batch.results.display()))
                .is_ok()
        })
        .filter(|ok| !ok)
        .count();
    if unwritten == 0 {
        ExitStatus::Done
    } else {
        ExitStatus::Internal
    }
}

/// One job, as `run --job` runs it: its exit status and, for an internal error, the
/// message.
fn run_job<F>(desc: &StageDescription, path: &Path, run: &F) -> (ExitStatus, Option<String>)
where
    F: Fn(&Job, &mut StageReport) -> Result<(), StageError> + Sync,
{
    let internal = |m: String| (ExitStatus::Internal, Some(m));
    let job = match Job::read(path) {
        Ok(j) => j,
        Err(e) => {
            tracing::error!("{e}");
            return internal(e.to_string());
        }
    };
    let (status, report, message) = match job_outcome(desc, &job, &path.display(), run) {
        Ok(o) => o,
        Err(m) => return internal(m),
    };
    match serde_json::to_vec_pretty(&report) {
        Ok(bytes) => {
            if let Err(e) = std::fs::write(&job.report, bytes) {
                let m = format!("writing report {}: {e}", job.report.display());
                tracing::error!("{m}");
                return internal(m);
            }
        }
        Err(e) => {
            tracing::error!("serialising report: {e}");
            return internal(format!("serialising report: {e}"));
        }
    }
    (status, message)
}

/// An inline job of a batch: as [`run_job`], with the report returned, not written.
fn run_inline<F>(
    desc: &StageDescription,
    job: &Job,
    run: &F,
) -> (ExitStatus, Option<String>, Option<StageReport>)
where
    F: Fn(&Job, &mut StageReport) -> Result<(), StageError> + Sync,
{
    let what = format!(
        "of batch ({})",
        job.episode.as_deref().unwrap_or(&job.instance)
    );
    if let Err(e) = schema::check_compatible(schema::JOB, &job.schema) {
        let m = format!("job {what}: {e}");
        tracing::error!("{m}");
        return (ExitStatus::Internal, Some(m), None);
    }
    match job_outcome(desc, job, &what, run) {
        Ok((status, report, message)) => (status, message, Some(report)),
        Err(m) => (ExitStatus::Internal, Some(m), None),
    }
}

/// Run one read job (`what` names it in errors): its status, report and an internal
/// error's message; `Err` where there is no report (a wrong stage version, a panic).
fn job_outcome<F>(
    desc: &StageDescription,
    job: &Job,
    what: &dyn std::fmt::Display,
    run: &F,
) -> Result<(ExitStatus, StageReport, Option<String>), String>
where
    F: Fn(&Job, &mut StageReport) -> Result<(), StageError> + Sync,
{
    if job.stage != desc.name || job.version != desc.version {
        let m = format!(
            "job {what} was planned for {} v{}, this is {} v{}",
            job.stage, job.version, desc.name, desc.version
        );
        tracing::error!("{m}");
        return Err(m);
    }
    let span = tracing::info_span!("stage", name = %job.instance, episode = job.episode.as_deref().unwrap_or("-"));
    let _enter = span.enter();
    // A panic is caught and reported like an internal error; nothing of this job's is
    // used after it (its report is not written).
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let mut report = StageReport::default();
        let r = run(job, &mut report);
        (r, report)
    }));
    Ok(match result {
        Ok((Ok(()), report)) => (ExitStatus::Done, report, None),
        Ok((
            Err(StageError::BadInput {
                file,
                frame,
                reason,
            }),
            mut report,
        )) => {
            tracing::error!(
                "bad input: {file}{}: {reason}",
                frame.map(|f| format!(": frame {f}")).unwrap_or_default()
            );
            report.quarantine(QuarantineItem {
                item: job.episode.clone().unwrap_or_else(|| job.instance.clone()),
                file: Some(file),
                frame,
                reason,
            });
            (ExitStatus::BadInput, report, None)
        }
        Ok((Err(e @ StageError::Internal { .. }), report)) => {
            tracing::error!("{e}");
            (ExitStatus::Internal, report, Some(e.to_string()))
        }
        Err(panic) => {
            let msg = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            tracing::error!("internal error: panic: {msg}");
            return Err(format!("internal error: panic: {msg}"));
        }
    })
}

/// Logging to stderr via `tracing`, at the level `RUST_LOG` names (`error`, `warn`,
/// `info` — the default —, `debug`, `trace`). Per-module filters are not supported: they
/// would pull a regex engine into every stage binary.
pub fn init_logging() {
    use tracing_subscriber::filter::LevelFilter;
    let level = match std::env::var("RUST_LOG").ok().as_deref().map(str::trim) {
        Some("error") => LevelFilter::ERROR,
        Some("warn") => LevelFilter::WARN,
        Some("debug") => LevelFilter::DEBUG,
        Some("trace") => LevelFilter::TRACE,
        Some("off") => LevelFilter::OFF,
        _ => LevelFilter::INFO,
    };
    let _ = tracing_subscriber::fmt()
        .with_max_level(level)
        .with_writer(std::io::stderr)
        .with_target(false)
        .without_time()
        // A stage's stderr is a log file in the build root: when that disk is full, a
        // failed write must not become a panic (tracing-subscriber reports its own write
        // errors with `eprintln!`, which panics, exit 101) but leave the stage's own exit
        // status, which `pipeline` explains.
        .log_internal_errors(false)
        .try_init();
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn map_desc() -> StageDescription {
        StageDescription::new("m", 1, StageKind::Map, "test")
            .input("episodes", PortKind::Episode, "x/1", "")
            .output("episodes", PortKind::Episode, "y/1", "")
            .param("alpha", ParamType::Float, Some(json!(4)), "")
    }

    #[test]
    fn description_rules() {
        assert!(map_desc().check().is_ok());
        let bad = map_desc().param("alpha", ParamType::Int, None, "");
        assert!(bad.check().unwrap_err().contains("twice"));
        let bad = StageDescription::new("r", 1, StageKind::Reduce, "")
            .input("e", PortKind::Collection, "x/1", "")
            .output("o", PortKind::Episode, "y/1", "");
        assert!(bad.check().unwrap_err().contains("artifact"));
        let bad = StageDescription::new("m", 1, StageKind::Map, "").output(
            "o",
            PortKind::Episode,
            "y/1",
            "",
        );
        assert!(bad.check().unwrap_err().contains("exactly one"));
        let bad = map_desc().param("b", ParamType::Bool, Some(json!("yes")), "");
        assert!(bad.check().unwrap_err().contains("expected bool"));
    }

    #[test]
    fn param_types() {
        assert!(check_param_type(ParamType::Float, &json!(4)).is_ok());
        assert!(check_param_type(ParamType::Int, &json!(4.5)).is_err());
        assert!(check_param_type(ParamType::IntList, &json!([1, 2])).is_ok());
        assert!(check_param_type(ParamType::StringList, &json!(["a", 1])).is_err());
    }

    #[test]
    fn description_json_round_trip() {
        let d = map_desc();
        let text = serde_json::to_string(&d).unwrap();
        let back: StageDescription = serde_json::from_str(&text).unwrap();
        assert_eq!(d, back);
    }

    #[test]
    fn bad_input_message_names_file_and_frame() {
        let e = StageError::bad_input("a/b.hdf5", Some(12), "zero-determinant wrist pose");
        assert_eq!(
            e.to_string(),
            "a/b.hdf5: frame 12: zero-determinant wrist pose"
        );
    }
}
