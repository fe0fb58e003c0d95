//! The pipeline manifest: a TOML file loaded with source positions, so every error can
//! point at its line. A library apart from `pipeline` so that the fuzzer and the tests can
//! reach the parser.

use std::collections::BTreeMap;
use std::fmt;
use std::ops::Range;
use std::path::{Component, Path, PathBuf};

use serde::Deserialize;
use serde_spanned::Spanned;

use hp_core::Labels;

/// An error located in a manifest file.
#[derive(Debug)]
pub struct ManifestError {
    pub file: PathBuf,
    pub line: usize,
    pub col: usize,
    pub msg: String,
}

impl fmt::Display for ManifestError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}:{}:{}: error: {}",
            self.file.display(),
            self.line,
            self.col,
            self.msg
        )
    }
}

impl std::error::Error for ManifestError {}

/// The manifest's text and name, to turn byte spans into lines.
#[derive(Clone, Debug)]
pub struct Source {
    pub file: PathBuf,
    text: String,
}

impl Source {
    pub fn error(&self, span: Range<usize>, msg: impl Into<String>) -> ManifestError {
        let start = span.start.min(self.text.len());
        let before = &self.text[..start];
        let line = before.matches('\n').count() + 1;
        let col = before.rfind('\n').map_or(start, |i| start - i - 1) + 1;
        ManifestError {
            file: self.file.clone(),
            line,
            col,
            msg: msg.into(),
        }
    }
}

type Key = Spanned<String>;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawManifest {
    schema: Option<Spanned<String>>,
    #[serde(default)]
    pipeline: RawPipeline,
    #[serde(default)]
    inputs: BTreeMap<Key, Spanned<RawInput>>,
    #[serde(default)]
    stages: BTreeMap<Key, Spanned<RawStage>>,
    #[serde(default)]
    labels: Vec<Spanned<BTreeMap<Key, Spanned<toml::Value>>>>,
    /// What `pipeline run --executor slurm` asks the cluster for.
    slurm: Option<Spanned<RawSlurm>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSlurm {
    partition: Option<String>,
    account: Option<String>,
    time: Option<String>,
    mem: Option<String>,
    cpus: Option<u32>,
    retries: Option<u32>,
    max_jobs: Option<u32>,
    batch: Option<u32>,
}

/// What one stage's Slurm jobs ask for (`[slurm]` defaults, a stage's `slurm = {…}`
/// overriding them field by field). None of it enters a cache key: where a task ran does
/// not change what it wrote.
#[derive(Clone, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlurmResources {
    /// `--partition`.
    pub partition: Option<String>,
    /// `--account`.
    pub account: Option<String>,
    /// `--time` (Slurm's formats: `MM`, `HH:MM:SS`, `D-HH`, …).
    pub time: Option<String>,
    /// `--mem` (`4G`, `500M`).
    pub mem: Option<String>,
    /// `--cpus-per-task`; also the stage's thread budget (`RAYON_NUM_THREADS`). Default 1.
    pub cpus: Option<u32>,
}

impl SlurmResources {
    /// `self`'s fields, those it leaves unset taken from `base`.
    pub fn or(&self, base: &SlurmResources) -> SlurmResources {
        SlurmResources {
            partition: self.partition.clone().or_else(|| base.partition.clone()),
            account: self.account.clone().or_else(|| base.account.clone()),
            time: self.time.clone().or_else(|| base.time.clone()),
            mem: self.mem.clone().or_else(|| base.mem.clone()),
            cpus: self.cpus.or(base.cpus),
        }
    }
}

/// The manifest's `[slurm]` table.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SlurmConfig {
    /// Defaults for every stage.
    pub defaults: SlurmResources,
    /// How often a task whose job failed (not exit 0, not exit 1 = bad input) is
    /// submitted again before it is reported failed. Default 2.
    pub retries: u32,
    /// Jobs submitted at once (the default of `--jobs` with `--executor slurm`). Default 32.
    pub max_jobs: u32,
    /// Episodes per job for map stages (one `run --batch` process per job). Default 16;
    /// 1: one job per task.
    pub batch: u32,
}

impl Default for SlurmConfig {
    fn default() -> Self {
        SlurmConfig {
            defaults: SlurmResources::default(),
            retries: 2,
            max_jobs: 32,
            batch: 16,
        }
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPipeline {
    root: Option<Spanned<String>>,
    build: Option<Spanned<String>>,
    #[serde(default)]
    quarantine_fatal: bool,
    #[serde(default)]
    stage_path: Vec<Spanned<String>>,
    /// Episodes per map-stage process (a stage's own `batch` overrides it).
    batch: Option<Spanned<u32>>,
}

/// Episodes one map-stage process takes at most when the manifest does not say.
pub const DEFAULT_BATCH: u32 = 64;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawInput {
    glob: Option<Spanned<String>>,
    paths: Option<Vec<Spanned<String>>>,
    schema: Spanned<String>,
    #[serde(default)]
    with: BTreeMap<Key, Spanned<String>>,
    #[serde(default)]
    labels: BTreeMap<Key, Spanned<toml::Value>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStage {
    uses: Spanned<String>,
    #[serde(default)]
    inputs: BTreeMap<Key, Spanned<toml::Value>>,
    #[serde(default)]
    params: BTreeMap<Key, Spanned<toml::Value>>,
    /// Parameter → the values to expand the stage over (DVC's `matrix`).
    #[serde(default)]
    matrix: BTreeMap<Key, Spanned<toml::Value>>,
    /// A matrix stage (or one expanded over one) to follow instance by instance: one
    /// instance of this stage per instance of that one, its sources from the same line.
    over: Option<Spanned<String>>,
    /// This stage's Slurm resources (over `[slurm]`'s).
    slurm: Option<Spanned<SlurmResources>>,
    /// Episodes per process of this (map) stage.
    batch: Option<Spanned<u32>>,
}

/// A located value.
#[derive(Clone, Debug)]
pub struct At<T> {
    pub value: T,
    pub span: Range<usize>,
}

fn at<T: Clone>(s: &Spanned<T>) -> At<T> {
    At {
        value: s.get_ref().clone(),
        span: s.span(),
    }
}

/// Where a manifest input's episodes come from.
#[derive(Clone, Debug)]
pub enum InputSpec {
    Glob(At<String>),
    Paths(Vec<At<String>>),
}

#[derive(Clone, Debug)]
pub struct Input {
    pub name: At<String>,
    pub spec: InputSpec,
    pub schema: At<String>,
    /// Companion files by role: a pattern relative to the matched file's folder, with
    /// `{stem}` standing for the file name without its extension.
    pub with: BTreeMap<String, At<String>>,
    pub labels: Labels,
}

/// One source of a stage's input port: `inputs.<name>` or `<stage>.<port>`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SourceRef {
    Input(String),
    Stage { stage: String, port: String },
}

impl fmt::Display for SourceRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SourceRef::Input(n) => write!(f, "inputs.{n}"),
            SourceRef::Stage { stage, port } => write!(f, "{stage}.{port}"),
        }
    }
}

#[derive(Clone, Debug)]
pub struct StageDecl {
    pub name: At<String>,
    pub uses: At<String>,
    pub inputs: BTreeMap<String, (Range<usize>, Vec<At<SourceRef>>)>,
    pub params: BTreeMap<String, (Range<usize>, At<toml::Value>)>,
    /// An instance of a `matrix` stage: the parameters of its point (in key order), after
    /// those it inherits through `over` (named `<stage>.<param>`); empty otherwise.
    pub matrix: Vec<(String, toml::Value)>,
    /// The instance of each family this instance descends from through `over`, itself
    /// included (family → instance index); empty for a plain stage.
    pub lineage: BTreeMap<String, usize>,
    /// `[slurm]`'s defaults with the stage's own `slurm = {…}` over them.
    pub slurm: SlurmResources,
    /// Episodes per process (map stages; the stage's `batch`, else `[pipeline] batch`,
    /// else [`DEFAULT_BATCH`]); 1 runs each episode in a process of its own.
    pub batch: u32,
}

#[derive(Clone, Debug)]
pub struct LabelRule {
    pub pattern: glob::Pattern,
    pub input: Option<String>,
    pub labels: Labels,
}

#[derive(Clone, Debug)]
pub struct Manifest {
    pub source: Source,
    /// The project root: relative paths resolve against it and may not leave it.
    pub root: PathBuf,
    pub build: PathBuf,
    pub quarantine_fatal: bool,
    pub stage_path: Vec<PathBuf>,
    pub inputs: Vec<Input>,
    pub stages: Vec<StageDecl>,
    pub label_rules: Vec<LabelRule>,
    pub slurm: SlurmConfig,
}

impl Manifest {
    pub fn load(path: &Path) -> Result<Manifest, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|e| ManifestError {
            file: path.to_path_buf(),
            line: 0,
            col: 0,
            msg: format!("cannot read manifest: {e}"),
        })?;
        let source = Source {
            file: std::path::absolute(path)
                .map(|p| normalize(&p))
                .unwrap_or_else(|_| path.to_path_buf()),
            text,
        };
        let raw: RawManifest = toml::from_str(&source.text).map_err(|e| {
            let span = e.span().unwrap_or(0..0);
            source.error(span, e.message().to_string())
        })?;
        if let Some(s) = &raw.schema {
            hp_core::schema::check_compatible(hp_core::schema::MANIFEST, s.get_ref())
                .map_err(|m| source.error(s.span(), m))?;
        }

        let manifest_dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let manifest_dir = std::path::absolute(&manifest_dir)
            .map(|p| normalize(&p))
            .map_err(|e| ManifestError {
                file: path.to_path_buf(),
                line: 0,
                col: 0,
                msg: format!("cannot resolve manifest folder: {e}"),
            })?;
        let root = match &raw.pipeline.root {
            Some(r) => normalize(&manifest_dir.join(r.get_ref())),
            None => manifest_dir.clone(),
        };
        let build = match &raw.pipeline.build {
            Some(b) => resolve_inside(&root, b.get_ref())
                .map_err(|m| source.error(b.span(), format!("`build`: {m}")))?,
            None => root.join("build"),
        };
        let stage_path = raw
            .pipeline
            .stage_path
            .iter()
            .map(|p| normalize(&root.join(p.get_ref())))
            .collect();

        let mut inputs = Vec::new();
        for (name, inp) in &raw.inputs {
            check_name(&source, name)?;
            let i = inp.get_ref();
            let spec = match (&i.glob, &i.paths) {
                (Some(g), None) => InputSpec::Glob(at(g)),
                (None, Some(p)) => InputSpec::Paths(p.iter().map(at).collect()),
                _ => {
                    return Err(source.error(
                        inp.span(),
                        format!(
                            "input `{}` needs exactly one of `glob` or `paths`",
                            name.get_ref()
                        ),
                    ));
                }
            };
            hp_core::schema::parse_id(i.schema.get_ref()).ok_or_else(|| {
                source.error(
                    i.schema.span(),
                    format!("bad schema id `{}` (want name/major)", i.schema.get_ref()),
                )
            })?;
            let labels = parse_labels(&source, &i.labels, &[])?;
            inputs.push(Input {
                name: at(name),
                spec,
                schema: at(&i.schema),
                with: i
                    .with
                    .iter()
                    .map(|(k, v)| (k.get_ref().clone(), at(v)))
                    .collect(),
                labels,
            });
        }

        let slurm = match &raw.slurm {
            None => SlurmConfig::default(),
            Some(sp) => {
                let r = sp.get_ref();
                let d = SlurmConfig::default();
                let c = SlurmConfig {
                    defaults: SlurmResources {
                        partition: r.partition.clone(),
                        account: r.account.clone(),
                        time: r.time.clone(),
                        mem: r.mem.clone(),
                        cpus: r.cpus,
                    },
                    retries: r.retries.unwrap_or(d.retries),
                    max_jobs: r.max_jobs.unwrap_or(d.max_jobs),
                    batch: r.batch.unwrap_or(d.batch),
                };
                check_slurm(&c.defaults).map_err(|m| source.error(sp.span(), m))?;
                if c.max_jobs == 0 {
                    return Err(source.error(sp.span(), "`slurm.max_jobs` must be at least 1"));
                }
                if c.batch == 0 {
                    return Err(source.error(sp.span(), "`slurm.batch` must be at least 1"));
                }
                c
            }
        };

        let batch = match &raw.pipeline.batch {
            None => DEFAULT_BATCH,
            Some(b) if *b.get_ref() == 0 => {
                return Err(source.error(b.span(), "`batch` must be at least 1"));
            }
            Some(b) => *b.get_ref(),
        };

        // Stages expand in `over` order (a stage after the one it follows), then are
        // listed by name as before.
        let mut done: BTreeMap<String, Vec<StageDecl>> = BTreeMap::new();
        let mut left: Vec<(&Key, &Spanned<RawStage>)> = raw.stages.iter().collect();
        while !left.is_empty() {
            let mut next = Vec::new();
            for (name, st) in left.iter().copied() {
                let up = match &st.get_ref().over {
                    None => None,
                    Some(o) => {
                        let on = o.get_ref();
                        if on == name.get_ref() {
                            return Err(source.error(o.span(), "a stage cannot follow itself"));
                        }
                        if !raw.stages.keys().any(|k| k.get_ref() == on) {
                            return Err(source.error(o.span(), format!("`over`: no stage `{on}`")));
                        }
                        match done.get(on) {
                            None => {
                                next.push((name, st));
                                continue;
                            }
                            Some(v) if v.iter().all(|d| d.lineage.is_empty()) => {
                                return Err(source.error(
                                    o.span(),
                                    format!(
                                        "`over = \"{on}\"`: `{on}` has no `matrix` (nor an `over`) to follow"
                                    ),
                                ));
                            }
                            Some(v) => Some((on.clone(), v.clone())),
                        }
                    }
                };
                let decls = expand_stage(&source, name, st, up.as_ref(), &slurm.defaults, batch)?;
                done.insert(name.get_ref().clone(), decls);
            }
            if next.len() == left.len() {
                let (_, st) = next[0];
                let o = st.get_ref().over.as_ref().expect("only `over` stages wait");
                return Err(source.error(o.span(), "`over` stages follow each other in a cycle"));
            }
            left = next;
        }
        let families: BTreeMap<String, usize> = done
            .iter()
            .filter(|(_, v)| v.iter().any(|d| !d.lineage.is_empty()))
            .map(|(k, v)| (k.clone(), v.len()))
            .collect();
        let mut stages: Vec<StageDecl> = done.into_values().flatten().collect();
        // A source naming a matrix stage means all its instances, in order, or, for an
        // instance that descends from one of them through `over`, that one alone.
        for st in &mut stages {
            let lineage = st.lineage.clone();
            for (_, refs) in st.inputs.values_mut() {
                let mut out = Vec::new();
                for r in refs.drain(..) {
                    match &r.value {
                        SourceRef::Stage { stage, port } if families.contains_key(stage) => {
                            let which: Vec<usize> = match lineage.get(stage) {
                                Some(&i) => vec![i],
                                None => (0..families[stage]).collect(),
                            };
                            for i in which {
                                out.push(At {
                                    value: SourceRef::Stage {
                                        stage: format!("{stage}@{i}"),
                                        port: port.clone(),
                                    },
                                    span: r.span.clone(),
                                });
                            }
                        }
                        _ => out.push(r),
                    }
                }
                *refs = out;
            }
        }

        let mut label_rules = Vec::new();
        for rule in &raw.labels {
            let table = rule.get_ref();
            let find = |k: &str| table.iter().find(|(key, _)| key.get_ref() == k);
            let (_, m) = find("match").ok_or_else(|| {
                source.error(
                    rule.span(),
                    "a [[labels]] rule needs `match = \"<glob on episode id>\"`",
                )
            })?;
            let m_str = m
                .get_ref()
                .as_str()
                .ok_or_else(|| source.error(m.span(), "`match` must be a string"))?;
            let pattern = glob::Pattern::new(m_str)
                .map_err(|e| source.error(m.span(), format!("bad pattern: {e}")))?;
            let input = match find("input") {
                Some((_, v)) => Some(
                    v.get_ref()
                        .as_str()
                        .ok_or_else(|| source.error(v.span(), "`input` must be a string"))?
                        .to_string(),
                ),
                None => None,
            };
            if let Some(inp) = &input
                && !inputs.iter().any(|i| &i.name.value == inp)
            {
                let (_, v) = find("input").expect("checked above");
                return Err(source.error(v.span(), format!("no input named `{inp}`")));
            }
            let labels = parse_labels(&source, table, &["match", "input"])?;
            label_rules.push(LabelRule {
                pattern,
                input,
                labels,
            });
        }

        Ok(Manifest {
            source,
            root,
            build,
            quarantine_fatal: raw.pipeline.quarantine_fatal,
            stage_path,
            inputs,
            stages,
            label_rules,
            slurm,
        })
    }

    pub fn error(&self, span: Range<usize>, msg: impl Into<String>) -> ManifestError {
        self.source.error(span, msg)
    }

    /// Resolve a manifest path against the root. Relative paths may not leave the root;
    /// absolute paths (data outside the project, such as a PH2D download) are allowed
    /// only where `allow_absolute` says so.
    pub fn resolve(&self, p: &At<String>, allow_absolute: bool) -> Result<PathBuf, ManifestError> {
        if Path::new(&p.value).is_absolute() {
            if allow_absolute {
                return Ok(normalize(Path::new(&p.value)));
            }
            return Err(self.error(
                p.span.clone(),
                format!("`{}` must be relative to the project root", p.value),
            ));
        }
        resolve_inside(&self.root, &p.value).map_err(|m| self.error(p.span.clone(), m))
    }
}

/// A stage's Slurm resources: its own over the manifest's defaults, checked.
fn stage_slurm(
    source: &Source,
    s: &RawStage,
    defaults: &SlurmResources,
) -> Result<SlurmResources, ManifestError> {
    match &s.slurm {
        None => Ok(defaults.clone()),
        Some(sp) => {
            check_slurm(sp.get_ref()).map_err(|m| source.error(sp.span(), m))?;
            Ok(sp.get_ref().or(defaults))
        }
    }
}

/// A stage's episodes per process: its own `batch`, else the manifest's.
fn stage_batch(source: &Source, s: &RawStage, default: u32) -> Result<u32, ManifestError> {
    match &s.batch {
        None => Ok(default),
        Some(b) if *b.get_ref() == 0 => Err(source.error(b.span(), "`batch` must be at least 1")),
        Some(b) => Ok(*b.get_ref()),
    }
}

/// Values that would reach `sbatch`'s command line: no empty strings, no whitespace or
/// control characters (each is one argument), at least one CPU.
fn check_slurm(r: &SlurmResources) -> Result<(), String> {
    for (k, v) in [
        ("partition", &r.partition),
        ("account", &r.account),
        ("time", &r.time),
        ("mem", &r.mem),
    ] {
        if let Some(v) = v
            && (v.is_empty() || v.chars().any(|c| c.is_whitespace() || c.is_control()))
        {
            return Err(format!(
                "`slurm.{k}` = {v:?}: one word, without spaces or control characters"
            ));
        }
    }
    if r.cpus == Some(0) {
        return Err("`slurm.cpus` must be at least 1".into());
    }
    Ok(())
}

/// One `[stages.<name>]` table as its instances: itself alone, or `<name>@<i>` for each
/// point of its `matrix` and, with `over`, each instance of the stage it follows (that
/// stage's instance varying slowest). `up` is the followed stage's name and instances.
fn expand_stage(
    source: &Source,
    name: &Key,
    st: &Spanned<RawStage>,
    up: Option<&(String, Vec<StageDecl>)>,
    defaults: &SlurmResources,
    batch: u32,
) -> Result<Vec<StageDecl>, ManifestError> {
    check_name(source, name)?;
    let s = st.get_ref();
    let mut ins = BTreeMap::new();
    for (port, srcs) in &s.inputs {
        let bad = || {
            source.error(
                srcs.span(),
                "a port's source is a string `inputs.<name>` or `<stage>.<port>`, or an array of them",
            )
        };
        let list: Vec<&str> = match srcs.get_ref() {
            toml::Value::String(x) => vec![x.as_str()],
            toml::Value::Array(v) => v
                .iter()
                .map(|x| x.as_str().ok_or_else(bad))
                .collect::<Result<_, _>>()?,
            _ => return Err(bad()),
        };
        let mut refs = Vec::new();
        for x in list {
            refs.push(At {
                value: parse_source(x).map_err(|m| source.error(srcs.span(), m))?,
                span: srcs.span(),
            });
        }
        ins.insert(port.get_ref().clone(), (port.span(), refs));
    }
    let params: BTreeMap<String, (Range<usize>, At<toml::Value>)> = s
        .params
        .iter()
        .map(|(k, v)| (k.get_ref().clone(), (k.span(), at(v))))
        .collect();
    if s.matrix.is_empty() && up.is_none() {
        return Ok(vec![StageDecl {
            name: at(name),
            uses: at(&s.uses),
            inputs: ins,
            params,
            matrix: Vec::new(),
            lineage: BTreeMap::new(),
            slurm: stage_slurm(source, s, defaults)?,
            batch: stage_batch(source, s, batch)?,
        }]);
    }
    // The points of the product of the value lists (keys in order, the last varying
    // fastest), each with its own params.
    let mut axes: Vec<(String, Range<usize>, Vec<At<toml::Value>>)> = Vec::new();
    for (k, v) in &s.matrix {
        let key = k.get_ref().clone();
        if params.contains_key(&key) {
            return Err(source.error(
                k.span(),
                format!("matrix parameter `{key}` is also set in `params`"),
            ));
        }
        let values = match v.get_ref() {
            toml::Value::Array(a) if !a.is_empty() => a
                .iter()
                .map(|x| At {
                    value: x.clone(),
                    span: v.span(),
                })
                .collect(),
            _ => {
                return Err(source.error(
                    v.span(),
                    format!("matrix `{key}`: a non-empty array of values"),
                ));
            }
        };
        axes.push((key, k.span(), values));
    }
    let points: usize = axes.iter().map(|a| a.2.len()).product();
    let ups = up.map_or(1, |(_, v)| v.len());
    let total = points.saturating_mul(ups);
    if total > 4096 {
        return Err(source.error(
            st.span(),
            format!(
                "matrix of `{}`: {total} instances (at most 4096)",
                name.get_ref()
            ),
        ));
    }
    let mut out = Vec::with_capacity(total);
    for k in 0..total {
        let (u, i) = (k / points, k % points);
        let mut rest = i;
        let mut point = vec![0usize; axes.len()];
        for (a, axis) in axes.iter().enumerate().rev() {
            point[a] = rest % axis.2.len();
            rest /= axis.2.len();
        }
        let mut p = params.clone();
        let mut m = Vec::new();
        let mut lineage = BTreeMap::new();
        if let Some((family, decls)) = up {
            // The followed instance's point, its own parameters named by their stage.
            let d = &decls[u];
            for (key, v) in &d.matrix {
                let key = if key.contains('.') {
                    key.clone()
                } else {
                    format!("{family}.{key}")
                };
                m.push((key, v.clone()));
            }
            lineage = d.lineage.clone();
        }
        for (a, (key, kspan, values)) in axes.iter().enumerate() {
            let v = &values[point[a]];
            p.insert(key.clone(), (kspan.clone(), v.clone()));
            m.push((key.clone(), v.value.clone()));
        }
        lineage.insert(name.get_ref().clone(), k);
        out.push(StageDecl {
            name: At {
                value: format!("{}@{k}", name.get_ref()),
                span: name.span(),
            },
            uses: at(&s.uses),
            inputs: ins.clone(),
            params: p,
            matrix: m,
            lineage,
            slurm: stage_slurm(source, s, defaults)?,
            batch: stage_batch(source, s, batch)?,
        });
    }
    Ok(out)
}

fn check_name(source: &Source, name: &Spanned<String>) -> Result<(), ManifestError> {
    let n = name.get_ref();
    if n.is_empty()
        || !n
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(source.error(
            name.span(),
            format!("name `{n}` may use only ASCII letters, digits, `-` and `_`"),
        ));
    }
    Ok(())
}

fn parse_source(s: &str) -> Result<SourceRef, String> {
    match s.split_once('.') {
        Some(("inputs", name)) if !name.is_empty() => Ok(SourceRef::Input(name.to_string())),
        Some((stage, port)) if !stage.is_empty() && !port.is_empty() && !port.contains('.') => {
            Ok(SourceRef::Stage {
                stage: stage.to_string(),
                port: port.to_string(),
            })
        }
        _ => Err(format!(
            "bad source `{s}`: write `inputs.<name>` or `<stage>.<port>`"
        )),
    }
}

fn parse_labels(
    source: &Source,
    table: &BTreeMap<Key, Spanned<toml::Value>>,
    skip: &[&str],
) -> Result<Labels, ManifestError> {
    let mut labels = Labels::default();
    for (k, v) in table {
        let key = k.get_ref().as_str();
        if skip.contains(&key) {
            continue;
        }
        let string = || {
            v.get_ref()
                .as_str()
                .map(str::to_string)
                .ok_or_else(|| source.error(v.span(), format!("label `{key}` must be a string")))
        };
        match key {
            "task" => labels.task = Some(string()?),
            "embodiment" => labels.embodiment = Some(string()?),
            "background" => labels.background = Some(string()?),
            "object" => labels.object = Some(string()?),
            "split" => labels.split = Some(string()?),
            "description" => labels.description = Some(string()?),
            "placement" => {
                let cell = v.get_ref().as_integer().filter(|c| (0..=8).contains(c));
                labels.placement = Some(cell.ok_or_else(|| {
                    source.error(
                        v.span(),
                        "label `placement` is a cell of the 3×3 grid: an integer 0..=8 (row-major)",
                    )
                })? as u8);
            }
            _ => {
                return Err(source.error(
                    k.span(),
                    format!("unknown label `{key}` (known: {})", Labels::KEYS.join(", ")),
                ));
            }
        }
    }
    Ok(labels)
}

/// Lexically normalise a path (`.` and `..` removed) without touching the file system.
pub fn normalize(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other),
        }
    }
    out
}

fn resolve_inside(root: &Path, rel: &str) -> Result<PathBuf, String> {
    let joined = normalize(&root.join(rel));
    if !joined.starts_with(root) {
        return Err(format!(
            "path `{rel}` escapes the project root {}",
            root.display()
        ));
    }
    Ok(joined)
}

/// TOML to JSON, rejecting what JSON cannot carry (NaN, dates).
pub fn toml_to_json(v: &toml::Value) -> Result<serde_json::Value, String> {
    use serde_json::Value as J;
    Ok(match v {
        toml::Value::String(s) => J::String(s.clone()),
        toml::Value::Integer(i) => J::from(*i),
        toml::Value::Float(f) => J::from(
            serde_json::Number::from_f64(*f).ok_or("NaN and infinite numbers are not allowed")?,
        ),
        toml::Value::Boolean(b) => J::Bool(*b),
        toml::Value::Datetime(_) => return Err("dates are not allowed as parameters".into()),
        toml::Value::Array(a) => J::Array(a.iter().map(toml_to_json).collect::<Result<_, _>>()?),
        toml::Value::Table(t) => J::Object(
            t.iter()
                .map(|(k, v)| Ok((k.clone(), toml_to_json(v)?)))
                .collect::<Result<_, String>>()?,
        ),
    })
}
