//! From a manifest and the stages' own descriptions to a validated, topologically sorted
//! plan. Nothing runs until the whole DAG has passed these checks.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use serde_json::Value;

use hp_core::digest::{self, Digest};
use hp_core::stage::check_param_type;
use hp_core::{Labels, ParamType, PortKind, StageDescription, StageKind};

use crate::manifest::{At, InputSpec, Manifest, ManifestError, SourceRef, toml_to_json};

/// One raw episode of a manifest input. One is held per episode, so it is kept small
/// (32 bytes; it was 152, and an allocation each for its id and its path): its id and
/// path are places in its input set's text ([`InputSet::id`], [`InputSet::path`]), its
/// stamp is held by the set until hashing takes it, and what most episodes have none of
/// is boxed apart.
#[derive(Clone, Debug)]
pub struct RawEpisode {
    id_at: u32,
    id_len: u32,
    path_at: u32,
    path_len: u32,
    /// Shared by the episodes that have the same labels (most of an input's): at 100k
    /// episodes a copy each was ~15 MB of the orchestrator's heap.
    pub labels: Arc<LabelSet>,
    more: Option<Box<More>>,
}

/// Labels, and their JSON as an episode's input digest hashes it (made once, not per
/// task).
#[derive(Debug)]
pub struct LabelSet {
    pub labels: Labels,
    pub json: Box<str>,
}

/// An episode's companion files, and why it cannot be read.
#[derive(Clone, Debug, Default)]
struct More {
    companions: BTreeMap<String, PathBuf>,
    problem: Option<String>,
}

static NO_COMPANIONS: BTreeMap<String, PathBuf> = BTreeMap::new();

impl RawEpisode {
    /// Its companion files, by role.
    pub fn companions(&self) -> &BTreeMap<String, PathBuf> {
        self.more.as_ref().map_or(&NO_COMPANIONS, |m| &m.companions)
    }

    /// Set when a companion file is missing: the episode is quarantined at planning.
    pub fn problem(&self) -> Option<&str> {
        self.more.as_ref().and_then(|m| m.problem.as_deref())
    }
}

#[derive(Debug)]
pub struct InputSet {
    pub name: String,
    pub schema: String,
    /// In id order.
    pub episodes: Vec<RawEpisode>,
    /// The episodes' ids, end to end.
    ids: String,
    /// The episodes' paths below `base`, end to end (the bytes of the OS's paths).
    paths: Vec<u8>,
    /// A glob's fixed folder; empty for listed paths (each held whole).
    base: PathBuf,
    /// Per episode, what planning found at its path (one `stat`, which hashing reuses);
    /// taken by hashing ([`InputSet::take_stamps`]).
    stamps: std::sync::Mutex<Vec<Option<crate::store::Stamp>>>,
}

impl InputSet {
    /// Episode `j`'s id.
    pub fn id(&self, j: usize) -> &str {
        let e = &self.episodes[j];
        &self.ids[e.id_at as usize..(e.id_at + e.id_len) as usize]
    }

    /// Episode `j`'s path.
    pub fn path(&self, j: usize) -> PathBuf {
        let e = &self.episodes[j];
        let rel = &self.paths[e.path_at as usize..(e.path_at + e.path_len) as usize];
        below(&self.base, rel)
    }

    /// The stamps planning took, per episode (once: empty after).
    pub fn take_stamps(&self) -> Vec<Option<crate::store::Stamp>> {
        self.stamps
            .lock()
            .map(|mut s| std::mem::take(&mut *s))
            .unwrap_or_default()
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Src {
    Input(usize),
    Stage { stage: usize, port: String },
}

#[derive(Clone, Debug)]
pub struct PortPlan {
    pub name: String,
    pub kind: PortKind,
    pub schema: String,
    pub sources: Vec<Src>,
}

/// Where a map stage's episode comes from.
#[derive(Clone, Copy, Debug)]
pub enum EpSrc {
    Raw { input: usize, index: usize },
    Stage { stage: usize, index: usize },
}

/// A map stage's episodes (through its one episode port).
#[derive(Clone, Debug)]
pub enum Episodes {
    /// Exactly its one source's, in the same order: episode `i` is the source's `i`, and
    /// nothing is held per episode. Every stage of a chain of map stages is one of these:
    /// a list of ids and sources for each was 40 bytes an episode per stage (8 MB at 100k
    /// episodes through two map stages, and a real DAG has eight).
    Of(Origin),
    /// Several sources merged, in id order: where each comes from (its id is its
    /// source's).
    Merged(Vec<EpSrc>),
}

impl Default for Episodes {
    fn default() -> Self {
        Episodes::Merged(Vec::new())
    }
}

/// The one source of an [`Episodes::Of`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    Input(usize),
    Stage(usize),
}

#[derive(Clone, Debug)]
pub struct StagePlan {
    pub name: String,
    pub binary: PathBuf,
    pub desc: StageDescription,
    /// Parameters as the job sees them (defaults filled in, paths absolute).
    pub params: BTreeMap<String, Value>,
    /// Parameters as the cache key sees them (paths replaced by their content digest).
    pub key_params: BTreeMap<String, Value>,
    pub inputs: Vec<PortPlan>,
    /// Map stages: the episodes, in id order, and where each comes from (through the one
    /// episode port); none for a reduce stage.
    pub episodes: Episodes,
    /// Indices of the stages this one reads from.
    pub upstream: BTreeSet<usize>,
    /// A matrix instance's point (parameter → value); empty otherwise.
    pub matrix: BTreeMap<String, Value>,
    /// Episodes per process (map stages; `batch` in the manifest).
    pub batch: u32,
}

impl StagePlan {
    pub fn kind(&self) -> StageKind {
        self.desc.kind
    }

    pub fn output_schema(&self, port: &str) -> Option<&str> {
        self.desc
            .outputs
            .iter()
            .find(|p| p.name == port)
            .map(|p| p.schema.as_str())
    }
}

#[derive(Debug)]
pub struct Plan {
    pub manifest: Manifest,
    pub inputs: Vec<InputSet>,
    pub stages: Vec<StagePlan>,
}

/// Validation failures: a located manifest error, or a problem with a stage binary.
#[derive(Debug)]
pub enum PlanError {
    Manifest(ManifestError),
}

impl std::fmt::Display for PlanError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PlanError::Manifest(e) => e.fmt(f),
        }
    }
}

impl From<ManifestError> for PlanError {
    fn from(e: ManifestError) -> Self {
        PlanError::Manifest(e)
    }
}

/// Finds stage binaries and asks them to describe themselves.
pub struct Registry {
    dirs: Vec<PathBuf>,
    cache: BTreeMap<String, Result<(PathBuf, StageDescription), String>>,
}

impl Registry {
    pub fn new(dirs: Vec<PathBuf>) -> Self {
        Registry {
            dirs,
            cache: BTreeMap::new(),
        }
    }

    pub fn describe(&mut self, name: &str) -> Result<(PathBuf, StageDescription), String> {
        if let Some(r) = self.cache.get(name) {
            return r.clone();
        }
        let r = self.describe_uncached(name);
        self.cache.insert(name.to_string(), r.clone());
        r
    }

    /// Describe these stages at once, one thread each (every `describe` is a process
    /// start: ~5 ms, and ~25 ms for a stage linking HDF5), so that [`Registry::describe`]
    /// finds them cached.
    pub fn prefetch<'a>(&mut self, names: impl IntoIterator<Item = &'a str>) {
        let mut todo: Vec<&str> = names
            .into_iter()
            .filter(|n| !self.cache.contains_key(*n))
            .collect();
        todo.sort_unstable();
        todo.dedup();
        let this = &*self;
        let done: Vec<_> = std::thread::scope(|s| {
            let handles: Vec<_> = todo
                .iter()
                .map(|&n| s.spawn(move || (n, this.describe_uncached(n))))
                .collect();
            handles.into_iter().filter_map(|h| h.join().ok()).collect()
        });
        for (n, r) in done {
            self.cache.insert(n.to_string(), r);
        }
    }

    fn describe_uncached(&self, name: &str) -> Result<(PathBuf, StageDescription), String> {
        if name.is_empty() || name.contains('/') || name.starts_with('.') {
            return Err(format!("`{name}` is not a stage name"));
        }
        let bin = self
            .dirs
            .iter()
            .map(|d| d.join(name))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                let dirs: Vec<String> = self.dirs.iter().map(|d| d.display().to_string()).collect();
                format!(
                    "unknown stage `{name}`: no such binary in {}",
                    dirs.join(", ")
                )
            })?;
        let out = Command::new(&bin)
            .arg("describe")
            .output()
            .map_err(|e| format!("stage `{name}` ({}): cannot run: {e}", bin.display()))?;
        if !out.status.success() {
            return Err(format!(
                "stage `{name}` ({}): `describe` failed ({}): {}",
                bin.display(),
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        let desc: StageDescription = serde_json::from_slice(&out.stdout).map_err(|e| {
            format!(
                "stage `{name}`: its description is not valid {}: {e}",
                hp_core::schema::STAGE_DESCRIPTION
            )
        })?;
        desc.check()
            .map_err(|e| format!("stage `{name}`: invalid description: {e}"))?;
        if desc.name != name {
            return Err(format!(
                "binary `{name}` describes itself as `{}`",
                desc.name
            ));
        }
        Ok((bin, desc))
    }
}

impl Plan {
    pub fn build(manifest: Manifest, registry: &mut Registry) -> Result<Plan, PlanError> {
        let inputs = expand_inputs(&manifest)?;
        let input_index: BTreeMap<&str, usize> = inputs
            .iter()
            .enumerate()
            .map(|(i, s)| (s.name.as_str(), i))
            .collect();
        let decl_index: BTreeMap<&str, usize> = manifest
            .stages
            .iter()
            .enumerate()
            .map(|(i, s)| (s.name.value.as_str(), i))
            .collect();

        // Describe every stage first; an unknown stage is an error at its `uses`.
        registry.prefetch(manifest.stages.iter().map(|d| d.uses.value.as_str()));
        let mut described = Vec::new();
        for decl in &manifest.stages {
            let (bin, desc) = registry
                .describe(&decl.uses.value)
                .map_err(|m| manifest.error(decl.uses.span.clone(), m))?;
            described.push((bin, desc));
        }

        // Edges, for the cycle check and the order.
        let mut deps: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); manifest.stages.len()];
        for (i, decl) in manifest.stages.iter().enumerate() {
            for (_, srcs) in decl.inputs.values() {
                for s in srcs {
                    match &s.value {
                        SourceRef::Input(n) => {
                            if !input_index.contains_key(n.as_str()) {
                                return Err(manifest
                                    .error(s.span.clone(), format!("no input named `{n}`"))
                                    .into());
                            }
                        }
                        SourceRef::Stage { stage, .. } => {
                            let j = *decl_index.get(stage.as_str()).ok_or_else(|| {
                                manifest.error(s.span.clone(), format!("no stage named `{stage}`"))
                            })?;
                            deps[i].insert(j);
                        }
                    }
                }
            }
        }
        let order = topo_order(&manifest, &deps)?;
        let mut position = vec![0usize; order.len()];
        for (pos, &i) in order.iter().enumerate() {
            position[i] = pos;
        }

        let mut stages: Vec<StagePlan> = Vec::new();
        for &i in &order {
            let decl = &manifest.stages[i];
            let (bin, desc) = described[i].clone();
            let (params, key_params) = resolve_params(&manifest, decl, &desc)?;
            let mut ports = Vec::new();
            for (port, (port_span, _)) in &decl.inputs {
                if !desc.inputs.iter().any(|p| &p.name == port) {
                    let known: Vec<&str> = desc.inputs.iter().map(|p| p.name.as_str()).collect();
                    return Err(manifest
                        .error(
                            port_span.clone(),
                            format!(
                                "stage `{}` ({}) has no input port `{port}` (it has: {})",
                                decl.name.value,
                                desc.name,
                                known.join(", ")
                            ),
                        )
                        .into());
                }
            }
            for spec in &desc.inputs {
                let Some((_, srcs)) = decl.inputs.get(&spec.name) else {
                    if spec.optional {
                        continue;
                    }
                    return Err(manifest
                        .error(
                            decl.name.span.clone(),
                            format!(
                                "stage `{}`: input port `{}` ({:?}, schema `{}`) is not connected",
                                decl.name.value, spec.name, spec.kind, spec.schema
                            ),
                        )
                        .into());
                };
                let mut sources = Vec::new();
                for s in srcs {
                    let (src, kind, schema) = match &s.value {
                        SourceRef::Input(n) => {
                            let k = input_index[n.as_str()];
                            (Src::Input(k), StageKind::Map, inputs[k].schema.clone())
                        }
                        SourceRef::Stage { stage, port } => {
                            let j = decl_index[stage.as_str()];
                            let up = &stages[position[j]];
                            let schema = up.output_schema(port).ok_or_else(|| {
                                manifest.error(
                                    s.span.clone(),
                                    format!("stage `{stage}` has no output port `{port}`"),
                                )
                            })?;
                            (
                                Src::Stage {
                                    stage: position[j],
                                    port: port.clone(),
                                },
                                up.kind(),
                                schema.to_string(),
                            )
                        }
                    };
                    // Kinds: episodes flow from inputs and map stages; artifacts from reduce.
                    let fits = match spec.kind {
                        PortKind::Episode | PortKind::Collection => kind == StageKind::Map,
                        PortKind::Artifact | PortKind::Artifacts => kind == StageKind::Reduce,
                    };
                    if !fits {
                        let what = if kind == StageKind::Map {
                            "episodes"
                        } else {
                            "an artifact"
                        };
                        return Err(manifest
                            .error(
                                s.span.clone(),
                                format!(
                                    "port `{}` takes {}, but `{}` gives {what}",
                                    spec.name,
                                    match spec.kind {
                                        PortKind::Artifact | PortKind::Artifacts => {
                                            "an artifact of a reduce stage"
                                        }
                                        _ => "episodes (from an input or a map stage)",
                                    },
                                    s.value
                                ),
                            )
                            .into());
                    }
                    if schema != spec.schema {
                        return Err(manifest
                            .error(
                                s.span.clone(),
                                format!(
                                    "schema mismatch: port `{}` of `{}` expects `{}`, but `{}` produces `{schema}`",
                                    spec.name, decl.name.value, spec.schema, s.value
                                ),
                            )
                            .into());
                    }
                    sources.push(src);
                }
                if spec.kind == PortKind::Artifact && sources.len() != 1 {
                    return Err(manifest
                        .error(
                            decl.name.span.clone(),
                            format!("artifact port `{}` takes exactly one source", spec.name),
                        )
                        .into());
                }
                ports.push(PortPlan {
                    name: spec.name.clone(),
                    kind: spec.kind,
                    schema: spec.schema.clone(),
                    sources,
                });
            }
            ports.sort_by(|a, b| a.name.cmp(&b.name));

            // Episode sets: a union of the sources, ids unique. One source's are its
            // own, already in id order and unique: held once, by the source.
            let mut episodes = Episodes::default();
            for port in &ports {
                if !matches!(port.kind, PortKind::Episode | PortKind::Collection) {
                    continue;
                }
                if let [one] = port.sources.as_slice() {
                    if port.kind == PortKind::Episode {
                        episodes = Episodes::Of(match one {
                            Src::Input(k) => Origin::Input(*k),
                            Src::Stage { stage, .. } => Origin::Stage(*stage),
                        });
                    }
                    continue;
                }
                let mut members: Vec<(&str, EpSrc)> = Vec::new();
                for src in &port.sources {
                    match src {
                        Src::Input(k) => {
                            members.extend((0..inputs[*k].episodes.len()).map(|index| {
                                (inputs[*k].id(index), EpSrc::Raw { input: *k, index })
                            }))
                        }
                        Src::Stage { stage, .. } => {
                            members.extend((0..ep_len_of(&inputs, &stages, *stage)).map(|index| {
                                (
                                    ep_id_of(&inputs, &stages, *stage, index),
                                    EpSrc::Stage {
                                        stage: *stage,
                                        index,
                                    },
                                )
                            }))
                        }
                    }
                }
                members.sort_by(|a, b| a.0.cmp(b.0));
                for w in members.windows(2) {
                    if w[0].0 == w[1].0 {
                        let span = decl.inputs[&port.name].0.clone();
                        return Err(manifest
                            .error(
                                span,
                                format!(
                                    "episode id `{}` arrives twice at port `{}` of `{}` (ids must be unique across the sources of a port)",
                                    w[0].0, port.name, decl.name.value
                                ),
                            )
                            .into());
                    }
                }
                if port.kind == PortKind::Episode {
                    // Exactly (`collect` reserves the length): grown by doubling, the
                    // lists of each map stage left ~2.5 MB unused at 100k episodes.
                    episodes = Episodes::Merged(members.into_iter().map(|(_, s)| s).collect());
                }
            }
            let upstream = ports
                .iter()
                .flat_map(|p| p.sources.iter())
                .filter_map(|s| match s {
                    Src::Stage { stage, .. } => Some(*stage),
                    Src::Input(_) => None,
                })
                .collect();
            stages.push(StagePlan {
                name: decl.name.value.clone(),
                binary: bin,
                desc,
                params,
                key_params,
                inputs: ports,
                episodes,
                upstream,
                matrix: decl
                    .matrix
                    .iter()
                    .map(|(k, v)| Ok((k.clone(), toml_to_json(v)?)))
                    .collect::<Result<_, String>>()
                    .map_err(|m| manifest.error(decl.name.span.clone(), m))?,
                batch: decl.batch,
            });
        }
        Ok(Plan {
            manifest,
            inputs,
            stages,
        })
    }

    /// How many episodes map stage `s` has (none for a reduce stage).
    pub fn ep_len(&self, s: usize) -> usize {
        ep_len_of(&self.inputs, &self.stages, s)
    }

    /// The id of episode `i` of map stage `s`.
    pub fn ep_id(&self, s: usize, i: usize) -> &str {
        ep_id_of(&self.inputs, &self.stages, s, i)
    }

    /// Where episode `i` of map stage `s` comes from.
    pub fn ep_src(&self, s: usize, i: usize) -> EpSrc {
        match &self.stages[s].episodes {
            Episodes::Of(Origin::Input(input)) => EpSrc::Raw {
                input: *input,
                index: i,
            },
            Episodes::Of(Origin::Stage(stage)) => EpSrc::Stage {
                stage: *stage,
                index: i,
            },
            Episodes::Merged(src) => src[i],
        }
    }

    /// The ids of map stage `s`'s episodes, in order.
    pub fn ep_ids(&self, s: usize) -> impl Iterator<Item = &str> + '_ {
        (0..self.ep_len(s)).map(move |i| self.ep_id(s, i))
    }

    pub fn stage_index(&self, name: &str) -> Option<usize> {
        self.stages.iter().position(|s| s.name == name)
    }

    /// The named stages and everything upstream of them (all stages if none named).
    pub fn selection(&self, targets: &[String]) -> Result<Vec<bool>, String> {
        if targets.is_empty() {
            return Ok(vec![true; self.stages.len()]);
        }
        let mut sel = vec![false; self.stages.len()];
        for t in targets {
            // A matrix stage's name selects all its instances (`<name>@<i>`).
            let family: Vec<usize> = (0..self.stages.len())
                .filter(|&i| {
                    self.stages[i]
                        .name
                        .strip_prefix(t.as_str())
                        .and_then(|r| r.strip_prefix('@'))
                        .is_some_and(|n| n.chars().all(|c| c.is_ascii_digit()))
                })
                .collect();
            if self.stage_index(t).is_none() && family.is_empty() {
                let names: Vec<&str> = self.stages.iter().map(|s| s.name.as_str()).collect();
                return Err(format!(
                    "no stage `{t}` in {} (stages: {})",
                    self.manifest.source.file.display(),
                    names.join(", ")
                ));
            }
            for i in self.stage_index(t).into_iter().chain(family) {
                sel[i] = true;
            }
        }
        for i in (0..self.stages.len()).rev() {
            if sel[i] {
                for &u in &self.stages[i].upstream {
                    sel[u] = true;
                }
            }
        }
        Ok(sel)
    }
}

/// [`Plan::ep_len`], while the plan is being built.
fn ep_len_of(inputs: &[InputSet], stages: &[StagePlan], s: usize) -> usize {
    let mut s = s;
    loop {
        match &stages[s].episodes {
            Episodes::Of(Origin::Input(k)) => return inputs[*k].episodes.len(),
            Episodes::Of(Origin::Stage(u)) => s = *u,
            Episodes::Merged(src) => return src.len(),
        }
    }
}

/// [`Plan::ep_id`], while the plan is being built.
fn ep_id_of<'a>(inputs: &'a [InputSet], stages: &'a [StagePlan], s: usize, i: usize) -> &'a str {
    let (mut s, mut i) = (s, i);
    loop {
        let src = match &stages[s].episodes {
            Episodes::Of(Origin::Input(k)) => return inputs[*k].id(i),
            Episodes::Of(Origin::Stage(u)) => EpSrc::Stage {
                stage: *u,
                index: i,
            },
            Episodes::Merged(src) => src[i],
        };
        match src {
            EpSrc::Raw { input, index } => return inputs[input].id(index),
            EpSrc::Stage { stage, index } => (s, i) = (stage, index),
        }
    }
}

fn topo_order(manifest: &Manifest, deps: &[BTreeSet<usize>]) -> Result<Vec<usize>, ManifestError> {
    // Kahn's algorithm, smallest manifest index first, for a deterministic order.
    let n = deps.len();
    let mut indeg: Vec<usize> = deps.iter().map(BTreeSet::len).collect();
    let mut ready: BTreeSet<usize> = (0..n).filter(|&i| indeg[i] == 0).collect();
    let mut order = Vec::with_capacity(n);
    while let Some(i) = ready.pop_first() {
        order.push(i);
        for (j, d) in deps.iter().enumerate() {
            if d.contains(&i) {
                indeg[j] -= 1;
                if indeg[j] == 0 {
                    ready.insert(j);
                }
            }
        }
    }
    if order.len() == n {
        return Ok(order);
    }
    // Report one cycle: walk dependencies among the stages left over.
    let left: BTreeSet<usize> = (0..n).filter(|i| !order.contains(i)).collect();
    let start = *left.first().expect("some stage is left");
    let mut path = vec![start];
    let mut cur = start;
    loop {
        let next = *deps[cur]
            .iter()
            .find(|d| left.contains(d))
            .expect("a stage on a cycle has a dependency on it");
        if let Some(pos) = path.iter().position(|&p| p == next) {
            let cycle: Vec<&str> = path[pos..]
                .iter()
                .chain(std::iter::once(&next))
                .map(|&i| manifest.stages[i].name.value.as_str())
                .collect();
            let first = path[pos];
            return Err(manifest.error(
                manifest.stages[first].name.span.clone(),
                format!("the stages form a cycle: {}", cycle.join(" -> ")),
            ));
        }
        path.push(next);
        cur = next;
    }
}

type Params = BTreeMap<String, Value>;

/// The parameters as the job sees them, and as the cache key sees them.
fn resolve_params(
    manifest: &Manifest,
    decl: &crate::manifest::StageDecl,
    desc: &StageDescription,
) -> Result<(Params, Params), ManifestError> {
    let mut params = BTreeMap::new();
    let mut key_params = BTreeMap::new();
    for (name, (kspan, v)) in &decl.params {
        let Some(spec) = desc.params.iter().find(|p| &p.name == name) else {
            let known: Vec<String> = desc
                .params
                .iter()
                .map(|p| format!("{} ({})", p.name, p.ty.name()))
                .collect();
            return Err(manifest.error(
                kspan.clone(),
                format!(
                    "unknown parameter `{name}` for stage `{}` (it takes: {})",
                    desc.name,
                    if known.is_empty() {
                        "none".to_string()
                    } else {
                        known.join(", ")
                    }
                ),
            ));
        };
        let json = toml_to_json(&v.value).map_err(|m| manifest.error(v.span.clone(), m))?;
        check_param_type(spec.ty, &json)
            .map_err(|m| manifest.error(v.span.clone(), format!("parameter `{name}`: {m}")))?;
        params.insert(name.clone(), (json, Some(v)));
    }
    let mut out = BTreeMap::new();
    for spec in &desc.params {
        let (value, at) = match params.remove(&spec.name) {
            Some((v, at)) => (v, at),
            None => match &spec.default {
                Some(d) => (d.clone(), None),
                None => {
                    return Err(manifest.error(
                        decl.name.span.clone(),
                        format!(
                            "stage `{}`: parameter `{}` ({}) has no default and must be set",
                            decl.name.value,
                            spec.name,
                            spec.ty.name()
                        ),
                    ));
                }
            },
        };
        let value = canonical(spec.ty, value);
        // An empty path is "not given" (a stage's optional file): nothing to resolve or hash.
        let empty = value.as_str().is_some_and(str::is_empty);
        if spec.ty == ParamType::Path && !empty {
            let s = value.as_str().unwrap_or_default().to_string();
            let span = at.map(|a| a.span.clone()).unwrap_or(decl.name.span.clone());
            let path = manifest.resolve(
                &At {
                    value: s.clone(),
                    span: span.clone(),
                },
                true,
            )?;
            let d = hash_path(&path).map_err(|e| {
                manifest.error(
                    span,
                    format!(
                        "parameter `{}`: missing input path `{s}` ({}): {e}",
                        spec.name,
                        path.display()
                    ),
                )
            })?;
            out.insert(spec.name.clone(), Value::String(path.display().to_string()));
            key_params.insert(
                spec.name.clone(),
                serde_json::json!({ "content": d.to_hex() }),
            );
        } else {
            out.insert(spec.name.clone(), value.clone());
            key_params.insert(spec.name.clone(), value);
        }
    }
    Ok((out, key_params))
}

/// Floats written as integers (`alpha = 4`) become floats, so `4` and `4.0` key alike.
fn canonical(ty: ParamType, v: Value) -> Value {
    let as_float = |v: &Value| {
        v.as_f64()
            .and_then(serde_json::Number::from_f64)
            .map(Value::Number)
            .unwrap_or(Value::Null)
    };
    match ty {
        ParamType::Float => as_float(&v),
        ParamType::FloatList => Value::Array(
            v.as_array()
                .map(|a| a.iter().map(as_float).collect())
                .unwrap_or_default(),
        ),
        _ => v,
    }
}

pub fn hash_path(path: &Path) -> std::io::Result<Digest> {
    let meta = std::fs::metadata(path)?;
    if meta.is_dir() {
        digest::hash_input_tree(path)
    } else {
        let (size, d) = digest::hash_file_bytes(path)?;
        Ok(digest::file_digest(size, &d))
    }
}

/// `rel` (the bytes of a path) below `base`; `base` itself for none (a glob without a
/// wildcard gives its fixed part, and `join("")` would add a separator).
fn below(base: &Path, rel: &[u8]) -> PathBuf {
    use std::os::unix::ffi::OsStrExt;
    if rel.is_empty() {
        base.to_path_buf()
    } else {
        base.join(std::ffi::OsStr::from_bytes(rel))
    }
}

/// A glob's components after its fixed folder, if [`walk`] can follow them as the `glob`
/// crate would: each one literal or a pattern of one path component, none `**`, none
/// starting with a dot (`glob` matches `.` and `..` there) or `.`/`..` itself, and no
/// trailing separator. `None`: the `glob` crate walks it.
fn walkable(rest: &Path) -> Option<Vec<(String, Option<glob::Pattern>)>> {
    let s = rest.to_str()?;
    if s.is_empty() || s.ends_with('/') {
        return None;
    }
    let mut comps = Vec::new();
    for c in rest.components() {
        let std::path::Component::Normal(c) = c else {
            return None;
        };
        let c = c.to_str()?;
        if c.contains("**") || c.starts_with('.') {
            return None;
        }
        let wild = c.contains(['*', '?', '[']);
        let pat = if wild {
            Some(glob::Pattern::new(c).ok()?)
        } else {
            None
        };
        comps.push((c.to_string(), pat));
    }
    Some(comps)
}

/// The paths below `dir` that `comps` match, in the `glob` crate's order (each folder's
/// names sorted), each handed to `found` relative to where the walk began (`rel`). A
/// folder's listing is held as its matching names end to end: the `glob` crate holds a
/// path, a name and a flag per entry of every folder it lists (~100 bytes each, the
/// planner's peak at 100k episodes in one folder).
/// A folder that cannot be read is an error made by `read_err` from its message; an error
/// of `found` is passed on as it is.
fn walk<E>(
    dir: &Path,
    comps: &[(String, Option<glob::Pattern>)],
    rel: &mut PathBuf,
    found: &mut dyn FnMut(&Path) -> Result<(), E>,
    read_err: &dyn Fn(String) -> E,
) -> Result<(), E> {
    let Some(((c, pat), more)) = comps.split_first() else {
        return Ok(());
    };
    let last = more.is_empty();
    let Some(pat) = pat else {
        // A literal component: there, or not.
        let next = dir.join(c);
        if std::fs::symlink_metadata(&next).is_ok() {
            rel.push(c);
            if last {
                found(rel)?;
            } else {
                walk(&next, more, rel, found, read_err)?;
            }
            rel.pop();
        }
        return Ok(());
    };
    if !std::fs::metadata(dir).is_ok_and(|m| m.is_dir()) {
        return Ok(());
    }
    let err = |e: std::io::Error| {
        read_err(format!(
            "reading attempting to read `{}` resulted in an error: {e}",
            dir.display()
        ))
    };
    // (start, length, is a folder) of each matching name in `names`.
    let mut names = String::new();
    let mut at: Vec<(u32, u32, bool)> = Vec::new();
    let opts = glob::MatchOptions::new();
    for e in std::fs::read_dir(dir).map_err(err)? {
        let e = e.map_err(err)?;
        let name = e.file_name();
        // Names that are not UTF-8 match nothing (as in the `glob` crate).
        let Some(name) = name.to_str() else { continue };
        if !pat.matches_with(name, opts) {
            continue;
        }
        let is_dir = !last
            && e.file_type().is_ok_and(|t| {
                t.is_dir()
                    || (t.is_symlink() && std::fs::metadata(e.path()).is_ok_and(|m| m.is_dir()))
            });
        let too_big = || {
            read_err(format!(
                "{}: its names are over 4 GiB together",
                dir.display()
            ))
        };
        let start = u32::try_from(names.len()).map_err(|_| too_big())?;
        names.push_str(name);
        let len = u32::try_from(name.len()).map_err(|_| too_big())?;
        at.push((start, len, is_dir));
    }
    let name_of = |&(s, l, _): &(u32, u32, bool)| &names[s as usize..(s + l) as usize];
    at.sort_unstable_by(|a, b| name_of(a).cmp(name_of(b)));
    for x in &at {
        let name = name_of(x);
        rel.push(name);
        if last {
            found(rel)?;
        } else if x.2 {
            walk(&dir.join(name), more, rel, found, read_err)?;
        }
        rel.pop();
    }
    Ok(())
}

fn expand_inputs(manifest: &Manifest) -> Result<Vec<InputSet>, ManifestError> {
    use std::os::unix::ffi::OsStrExt;
    let mut sets = Vec::new();
    for input in &manifest.inputs {
        // The paths, end to end, below the set's base: a glob's fixed folder, or nothing
        // (a listed path is held whole). Each path is moved there as the glob gives it:
        // a list of them (a `PathBuf` each) was the planner's peak at 100k episodes.
        let mut rel_paths: Vec<u8> = Vec::new();
        let mut ends: Vec<u32> = Vec::new();
        let too_long = || {
            manifest.error(
                input.name.span.clone(),
                format!(
                    "input `{}`: its episodes' ids or paths are over 4 GiB together",
                    input.name.value
                ),
            )
        };
        let mut put = |below: &Path| -> Result<(), ManifestError> {
            rel_paths.extend_from_slice(below.as_os_str().as_bytes());
            ends.push(u32::try_from(rel_paths.len()).map_err(|_| too_long())?);
            Ok(())
        };
        let mut glob_base: Option<PathBuf> = None;
        match &input.spec {
            InputSpec::Glob(g) => {
                let pattern = manifest.resolve(g, true)?;
                let pattern_str = pattern
                    .to_str()
                    .ok_or_else(|| manifest.error(g.span.clone(), "the glob is not valid UTF-8"))?;
                let base: PathBuf = pattern
                    .components()
                    .take_while(|c| {
                        !c.as_os_str()
                            .to_string_lossy()
                            .contains(['*', '?', '[', '{'])
                    })
                    .collect();
                glob::Pattern::new(pattern_str)
                    .map_err(|e| manifest.error(g.span.clone(), format!("bad glob: {e}")))?;
                // (Separators that `Path` folds away, which the `glob` crate keeps.)
                let plain = !pattern_str.ends_with('/')
                    && !pattern_str.contains("//")
                    && !pattern_str.contains("/./")
                    && !pattern_str.ends_with("/.");
                let rest = plain
                    .then(|| pattern.strip_prefix(&base).ok().and_then(walkable))
                    .flatten();
                if let Some(comps) = &rest {
                    let mut rel = PathBuf::new();
                    walk(&base, comps, &mut rel, &mut |below| put(below), &|m| {
                        manifest.error(g.span.clone(), m)
                    })?;
                }
                let paths =
                    match rest {
                        Some(_) => None,
                        None => Some(glob::glob(pattern_str).map_err(|e| {
                            manifest.error(g.span.clone(), format!("bad glob: {e}"))
                        })?),
                    };
                for p in paths.into_iter().flatten() {
                    let p =
                        p.map_err(|e| manifest.error(g.span.clone(), format!("reading {e}")))?;
                    let below = p.strip_prefix(&base).map_err(|_| {
                        manifest.error(
                            g.span.clone(),
                            format!(
                                "internal: the glob gave {}, outside {}",
                                p.display(),
                                base.display()
                            ),
                        )
                    })?;
                    put(below)?;
                }
                glob_base = Some(base);
                if ends.is_empty() {
                    return Err(manifest.error(
                        g.span.clone(),
                        format!(
                            "missing input: glob `{}` of input `{}` matches nothing",
                            g.value, input.name.value
                        ),
                    ));
                }
            }
            InputSpec::Paths(ps) => {
                for p in ps {
                    let path = manifest.resolve(p, true)?;
                    if !path.exists() {
                        return Err(manifest.error(
                            p.span.clone(),
                            format!("missing input path `{}` ({})", p.value, path.display()),
                        ));
                    }
                    put(&path)?;
                }
            }
        }
        let set_base = glob_base.clone().unwrap_or_default();
        let n = ends.len();
        let span_of = |i: usize| {
            let start = if i == 0 { 0 } else { ends[i - 1] as usize };
            (start, ends[i] as usize)
        };
        let path_of = |i: usize| {
            let (a, b) = span_of(i);
            below(&set_base, &rel_paths[a..b])
        };
        // A companion is a file beside its episode: no pattern may climb out of the
        // episode's folder (`../..`) or name an absolute path.
        for (role, pat) in &input.with {
            let pp = Path::new(&pat.value);
            if pp.is_absolute()
                || pp
                    .components()
                    .any(|c| c == std::path::Component::ParentDir)
            {
                return Err(manifest.error(
                    pat.span.clone(),
                    format!(
                        "companion `{role}` of input `{}`: `{}` leaves the episode's folder (a companion is a file beside the episode, or below it)",
                        input.name.value, pat.value
                    ),
                ));
            }
        }
        // One `stat` per file (hashing reuses it), on every core.
        let idx: Vec<u32> = (0..u32::try_from(n).map_err(|_| too_long())?).collect();
        let mut stamps = crate::par::map(&idx, 512, |&i| {
            std::fs::metadata(path_of(i as usize))
                .ok()
                .map(|m| crate::store::Stamp::of(&m))
        });
        drop(idx);
        let mut ids = String::new();
        let mut episodes: Vec<RawEpisode> = Vec::with_capacity(n);
        // Each distinct label set once, with its JSON.
        let mut shared: BTreeMap<String, Arc<LabelSet>> = BTreeMap::new();
        for (i, stamp) in stamps.iter().enumerate() {
            let path = path_of(i);
            let base = match &glob_base {
                Some(b) => b.as_path(),
                None => path.parent().unwrap_or(Path::new("")),
            };
            let rel = path.strip_prefix(base).unwrap_or(&path);
            let mut id = rel.to_string_lossy().replace('\\', "/");
            if stamp.is_some_and(|s| s.is_file)
                && let Some(ext) = rel.extension()
            {
                id.truncate(id.len() - ext.len() - 1);
            }
            let stem = path
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default();
            let dir = path.parent().unwrap_or(Path::new(""));
            let mut companions = BTreeMap::new();
            let mut problem = None;
            for (role, pat) in &input.with {
                let c = dir.join(pat.value.replace("{stem}", &stem));
                if !c.exists() && problem.is_none() {
                    problem = Some(format!("companion `{role}` is missing: {}", c.display()));
                }
                companions.insert(role.clone(), c);
            }
            let mut labels = input.labels.clone();
            for rule in &manifest.label_rules {
                if rule.input.as_ref().is_none_or(|i| i == &input.name.value)
                    && rule.pattern.matches(&id)
                {
                    labels.overlay(&rule.labels);
                }
            }
            let json = serde_json::to_string(&labels).unwrap_or_default();
            let labels = match shared.get(&json) {
                Some(l) => Arc::clone(l),
                None => {
                    let set = Arc::new(LabelSet {
                        labels,
                        json: json.as_str().into(),
                    });
                    shared.insert(json, Arc::clone(&set));
                    set
                }
            };
            let more = (!companions.is_empty() || problem.is_some()).then(|| {
                Box::new(More {
                    companions,
                    problem,
                })
            });
            let at = |n: usize| u32::try_from(n).map_err(|_| too_long());
            let (pa, pb) = span_of(i);
            episodes.push(RawEpisode {
                id_at: at(ids.len())?,
                id_len: at(id.len())?,
                path_at: at(pa)?,
                path_len: at(pb - pa)?,
                labels,
                more,
            });
            ids.push_str(&id);
            at(ids.len())?;
        }
        drop(ends);
        ids.shrink_to_fit();
        rel_paths.shrink_to_fit();
        let id_of = |e: &RawEpisode| &ids[e.id_at as usize..(e.id_at + e.id_len) as usize];
        // The glob's order is mostly id order already (then nothing moves); two equal ids
        // are an error below.
        if !episodes.is_sorted_by(|a, b| id_of(a) <= id_of(b)) {
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_unstable_by(|&a, &b| id_of(&episodes[a]).cmp(id_of(&episodes[b])));
            episodes = order.iter().map(|&i| episodes[i].clone()).collect();
            stamps = order.iter().map(|&i| stamps[i]).collect();
        }
        let set = InputSet {
            name: input.name.value.clone(),
            schema: input.schema.value.clone(),
            episodes,
            ids,
            paths: rel_paths,
            base: set_base,
            stamps: std::sync::Mutex::new(stamps),
        };
        for j in 1..set.episodes.len() {
            if set.id(j - 1) == set.id(j) {
                return Err(manifest.error(
                    input.name.span.clone(),
                    format!(
                        "input `{}`: two files give the episode id `{}` ({} and {})",
                        input.name.value,
                        set.id(j),
                        set.path(j - 1).display(),
                        set.path(j).display()
                    ),
                ));
            }
        }
        sets.push(set);
    }
    Ok(sets)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The walk finds what the `glob` crate finds, in the same order: nested patterns,
    /// classes, `?`, names sorted by bytes, hidden names, links to folders, dangling
    /// links, files where a folder is looked for, and literal components.
    #[test]
    fn the_walk_finds_what_glob_finds() {
        let root = std::env::temp_dir().join(format!("hp-walk-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let mk = |p: &str| {
            let p = root.join(p);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, b"x").unwrap();
        };
        for p in [
            "a/ep_1.hdf5",
            "a/ep_10.hdf5",
            "a/ep_2.hdf5",
            "a/.hidden.hdf5",
            "a/x.txt",
            "a/sub/ep_5.hdf5",
            "b/ep_1.hdf5",
            "b/x.txt",
            "Z/ep_3.hdf5",
            "c",
        ] {
            mk(p);
        }
        std::fs::create_dir_all(root.join("e")).unwrap();
        std::os::unix::fs::symlink(root.join("a"), root.join("d")).unwrap();
        std::fs::create_dir_all(root.join("f")).unwrap();
        std::os::unix::fs::symlink(root.join("nowhere"), root.join("f/ep_9.hdf5")).unwrap();
        let r = root.to_str().unwrap();
        for pat in [
            "*/ep_*.hdf5",
            "*",
            "a/*.hdf5",
            "?/ep_1.hdf5",
            "[ab]/ep_1.hdf5",
            "*/x.txt",
            "*/*",
            "a/*/ep_*.hdf5",
            "nope/*",
            "c/*",
        ] {
            let full = format!("{r}/{pat}");
            let want: Vec<PathBuf> = glob::glob(&full).unwrap().map(|p| p.unwrap()).collect();
            let comps = walkable(Path::new(pat)).expect(pat);
            let mut got = Vec::new();
            walk(
                &root,
                &comps,
                &mut PathBuf::new(),
                &mut |p| {
                    got.push(root.join(p));
                    Ok::<(), String>(())
                },
                &|m| m,
            )
            .unwrap();
            assert_eq!(got, want, "{pat}");
        }
        for pat in ["**/ep_1.hdf5", ".*", "a/", "../a/*"] {
            assert!(walkable(Path::new(pat)).is_none(), "{pat}");
        }
        // A glob without a wildcard gives its fixed part itself, with no separator added.
        assert_eq!(below(&root.join("a/x.txt"), b""), root.join("a/x.txt"));
        assert_eq!(below(&root, b"a/x.txt"), root.join("a/x.txt"));
        let _ = std::fs::remove_dir_all(&root);
    }
}
