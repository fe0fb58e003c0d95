//! The scheduler and the local executor.
//!
//! Every (map stage, episode) pair and every reduce stage is a *task*. A task becomes
//! ready when the tasks it reads from are resolved; its cache key is then computed from
//! explicit digests, looked up (lock file first, then the run cache), and only on a miss
//! is the stage binary run, by one of `--jobs` worker threads, each driving one child
//! process. Episodes flow through chains of map stages independently, so a new capture
//! touches only its own tasks and the reductions after them.

use std::collections::BTreeMap;
use std::fs;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde::Serialize;

use hp_core::digest::{Digest, KeyBuilder};

use crate::ports::Ports;
use hp_core::{
    EpisodeInput, Job, JobInput, Labels, PortKind, QuarantineItem, StageKind, StageReport,
};

use crate::plan::{EpSrc, Plan, Src};
use crate::store::{
    LockFile, LockStage, LockTask, REDUCE_TASK, RunRecord, StatCache, Store, TaskStatus,
};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Run,
    Status,
    DryRun,
}

pub struct Options {
    pub mode: Mode,
    pub jobs: usize,
    pub force: bool,
    pub targets: Vec<String>,
    pub rehash: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
enum How {
    Ran,
    Cached,
}

#[derive(Clone, Debug)]
enum St {
    Pending,
    Done {
        outputs: Ports<Digest>,
        how: How,
    },
    Quarantined {
        items: Vec<QuarantineItem>,
        how: How,
    },
    /// Not run because an input was quarantined (`quarantine`) or failed.
    Skipped {
        reason: String,
        upstream_failed: bool,
    },
    Failed(String),
    /// Status and dry-run: would run, for this reason.
    Stale(String),
}

struct Task {
    stage: usize,
    ep: Option<usize>,
    deps: usize,
    dependents: Vec<usize>,
    st: St,
    key: Option<Digest>,
    inputs: Ports<String>,
    members: BTreeMap<String, BTreeMap<String, String>>,
    counters: BTreeMap<String, u64>,
    warnings: Vec<String>,
    duration: Duration,
}

struct WorkItem {
    task: usize,
    /// CPU threads a stage may use (its share of the cores at `--jobs`).
    threads: usize,
    key: Digest,
    binary: PathBuf,
    job: Job,
    /// The members of each collection input, written beside the job file.
    members: Vec<(PathBuf, Vec<EpisodeInput>)>,
    tmp: PathBuf,
    log_name: PathBuf,
}

struct Executed {
    status: TaskStatus,
    outputs: Ports<Digest>,
    report: StageReport,
}

struct WorkResult {
    task: usize,
    result: Result<Executed, String>,
    duration: Duration,
}

/// An episode as seen from a consumer.
enum EpArt {
    Ready(Box<EpisodeInput>),
    Quarantined,
    Failed(String),
    Stale(String),
}

/// What `run`, `status` and `--dry-run` return.
pub struct Outcome {
    pub report: RunReport,
    pub stage_status: Vec<StageStatus>,
    pub dry_jobs: Vec<String>,
    pub lock: LockFile,
}

#[derive(Debug, Serialize)]
pub struct StageStatus {
    pub stage: String,
    pub fresh: bool,
    pub stale_tasks: usize,
    pub tasks: usize,
    pub quarantined: usize,
    pub reason: Option<String>,
    /// The stage binary differs from the one recorded in the lock file while its version
    /// did not change: outputs may be stale if its behaviour changed (`--force` reruns).
    pub binary_changed: bool,
}

#[derive(Debug, Default, Serialize)]
pub struct Counts {
    pub tasks: u64,
    pub ran: u64,
    pub cached: u64,
    pub quarantined: u64,
    pub skipped: u64,
    pub failed: u64,
    pub stale: u64,
}

#[derive(Debug, Serialize)]
pub struct StageSummary {
    pub stage: String,
    pub uses: String,
    pub kind: StageKind,
    #[serde(flatten)]
    pub counts: Counts,
    pub duration_s: f64,
    pub counters: BTreeMap<String, u64>,
    pub warnings: Vec<String>,
}

#[derive(Debug, Serialize)]
pub struct QuarantineEntry {
    pub stage: String,
    pub episode: Option<String>,
    #[serde(flatten)]
    pub item: QuarantineItem,
    pub cached: bool,
}

#[derive(Debug, Serialize)]
pub struct FailureEntry {
    pub stage: String,
    pub episode: Option<String>,
    pub message: String,
}

#[derive(Debug, Serialize)]
pub struct RunReport {
    pub schema: String,
    pub manifest: String,
    pub build: String,
    pub mode: String,
    pub status: String,
    pub exit_code: u8,
    pub duration_s: f64,
    pub did_work: bool,
    #[serde(flatten)]
    pub totals: Counts,
    pub stages: Vec<StageSummary>,
    pub quarantined: Vec<QuarantineEntry>,
    pub failures: Vec<FailureEntry>,
}

pub fn execute(plan: &Plan, store: &Store, opts: &Options) -> Result<Outcome> {
    let started = Instant::now();
    let selection = plan.selection(&opts.targets).map_err(anyhow::Error::msg)?;
    let old_lock = store.read_lock()?;

    // Raw inputs: hash every episode (with the stat-cache fast path).
    let mut stat_cache = StatCache::load(store);
    let mut raw: Vec<Vec<Result<Digest, String>>> = Vec::new();
    for set in &plan.inputs {
        let mut v = Vec::with_capacity(set.episodes.len());
        for e in &set.episodes {
            if let Some(p) = &e.problem {
                v.push(Err(p.clone()));
                continue;
            }
            let d = stat_cache
                .digest(&e.path, !opts.rehash)
                .and_then(|main| {
                    let mut k = KeyBuilder::new("hp-raw-episode/1");
                    k.digest(&main);
                    for (role, c) in &e.companions {
                        k.str(role).digest(&stat_cache.digest(c, !opts.rehash)?);
                    }
                    Ok(k.finish())
                })
                .map_err(|err| format!("cannot read {}: {err}", e.path.display()));
            v.push(d);
        }
        raw.push(v);
    }
    if opts.mode == Mode::Run {
        stat_cache.save(store)?;
    }

    // Tasks and their dependencies.
    let mut base = vec![usize::MAX; plan.stages.len()];
    let total: usize = (0..plan.stages.len())
        .filter(|&s| selection[s])
        .map(|s| match plan.stages[s].kind() {
            StageKind::Map => plan.stages[s].episodes.len(),
            _ => 1,
        })
        .sum();
    let mut tasks: Vec<Task> = Vec::with_capacity(total);
    for (s, st) in plan.stages.iter().enumerate() {
        if !selection[s] {
            continue;
        }
        base[s] = tasks.len();
        let n = if st.kind() == StageKind::Map {
            st.episodes.len()
        } else {
            1
        };
        for i in 0..n {
            tasks.push(Task {
                stage: s,
                ep: (st.kind() == StageKind::Map).then_some(i),
                deps: 0,
                dependents: Vec::new(),
                st: St::Pending,
                key: None,
                inputs: Ports::new(),
                members: BTreeMap::new(),
                counters: BTreeMap::new(),
                warnings: Vec::new(),
                duration: Duration::ZERO,
            });
        }
    }
    let stage_len = |s: usize| {
        let st = &plan.stages[s];
        if st.kind() == StageKind::Map {
            st.episodes.len()
        } else {
            1
        }
    };
    for t in 0..tasks.len() {
        let (s, ep) = (tasks[t].stage, tasks[t].ep);
        let st = &plan.stages[s];
        let mut deps = Vec::new();
        if let Some(i) = ep
            && let EpSrc::Stage { stage, index } = st.ep_src[i]
        {
            deps.push(base[stage] + index);
        }
        for port in &st.inputs {
            for src in &port.sources {
                if let Src::Stage { stage, .. } = src {
                    match port.kind {
                        PortKind::Artifact => deps.push(base[*stage]),
                        PortKind::Collection => {
                            deps.extend((0..stage_len(*stage)).map(|j| base[*stage] + j))
                        }
                        PortKind::Episode => {}
                    }
                }
            }
        }
        deps.sort_unstable();
        deps.dedup();
        tasks[t].deps = deps.len();
        for d in deps {
            tasks[d].dependents.push(t);
        }
    }

    let mut sched = Scheduler {
        plan,
        store,
        opts,
        old_lock: &old_lock,
        raw: &raw,
        base: &base,
        tasks,
        dry_jobs: Vec::new(),
    };
    sched.run()?;
    let report = sched.report(started.elapsed(), &selection);
    let stage_status = sched.stage_status(&selection);
    let dry_jobs = std::mem::take(&mut sched.dry_jobs);
    let mut tasks = std::mem::take(&mut sched.tasks);
    drop(sched);

    // The new lock file: this run's stages replaced, the others kept, removed stages
    // gone. Built by moving out of the tasks and the old lock (at 10k episodes copies of
    // these maps were most of the orchestrator's memory).
    let mut lock = LockFile::default();
    if opts.mode == Mode::Run {
        let mut old_stages = old_lock.stages;
        for (s, st) in plan.stages.iter().enumerate() {
            if !selection[s]
                && let Some(entry) = old_stages.remove(&st.name)
            {
                lock.stages.insert(st.name.clone(), entry);
            }
        }
        for (s, st) in plan.stages.iter().enumerate() {
            if !selection[s] {
                continue;
            }
            let mut prev = old_stages.remove(&st.name);
            let same_def = prev.as_ref().is_some_and(|p| {
                p.uses == st.desc.name && p.version == st.desc.version && p.params == st.key_params
            });
            let mut entry = LockStage {
                uses: st.desc.name.clone(),
                version: st.desc.version,
                params: st.key_params.clone(),
                binary: crate::store::binary_digest(&st.binary)?,
                tasks: BTreeMap::new(),
            };
            for task in &mut tasks[base[s]..base[s] + stage_len(s)] {
                let name = task_name(plan, task);
                let key = task.key.map(|k| k.to_hex()).unwrap_or_default();
                let fresh = match std::mem::replace(&mut task.st, St::Pending) {
                    St::Done { outputs, .. } => Some(LockTask {
                        key,
                        status: TaskStatus::Ok,
                        inputs: std::mem::take(&mut task.inputs),
                        members: std::mem::take(&mut task.members),
                        outputs: outputs.into_iter().map(|(p, d)| (p, d.to_hex())).collect(),
                        reason: None,
                    }),
                    St::Quarantined { items, .. } => Some(LockTask {
                        key,
                        status: TaskStatus::Quarantined,
                        inputs: std::mem::take(&mut task.inputs),
                        members: std::mem::take(&mut task.members),
                        outputs: Ports::new(),
                        reason: items.into_iter().next().map(|i| i.reason),
                    }),
                    St::Skipped {
                        upstream_failed: false,
                        ..
                    } => None,
                    // Failed or blocked: keep what was built before, if the definition held.
                    _ => prev
                        .as_mut()
                        .filter(|_| same_def)
                        .and_then(|p| p.tasks.remove(&name)),
                };
                if let Some(f) = fresh {
                    entry.tasks.insert(name, f);
                }
            }
            lock.stages.insert(st.name.clone(), entry);
        }
    }

    Ok(Outcome {
        report,
        stage_status,
        dry_jobs,
        lock,
    })
}

fn task_name(plan: &Plan, task: &Task) -> String {
    match task.ep {
        Some(i) => plan.stages[task.stage].episodes[i].clone(),
        None => REDUCE_TASK.to_string(),
    }
}

/// A collection's members file beside the job: `<port>.members.jsonl`.
const MEMBERS_SUFFIX: &str = ".members.jsonl";

struct Scheduler<'a> {
    plan: &'a Plan,
    store: &'a Store,
    opts: &'a Options,
    old_lock: &'a LockFile,
    raw: &'a [Vec<Result<Digest, String>>],
    base: &'a [usize],
    tasks: Vec<Task>,
    dry_jobs: Vec<String>,
}

impl Scheduler<'_> {
    fn run(&mut self) -> Result<()> {
        let total = self.tasks.len();
        let mut ready: std::collections::VecDeque<usize> =
            (0..total).filter(|&t| self.tasks[t].deps == 0).collect();
        let jobs = self.opts.jobs.max(1);
        let (work_tx, work_rx) = mpsc::channel::<WorkItem>();
        let work_rx = Arc::new(Mutex::new(work_rx));
        let (done_tx, done_rx) = mpsc::channel::<WorkResult>();
        let progress = Progress::new(total, self.opts.mode == Mode::Run);
        let mut resolved = 0usize;
        let mut stage_done = vec![0usize; self.plan.stages.len()];
        std::thread::scope(|scope| -> Result<()> {
            if self.opts.mode == Mode::Run {
                for _ in 0..jobs {
                    let rx = Arc::clone(&work_rx);
                    let tx = done_tx.clone();
                    let store = self.store;
                    scope.spawn(move || {
                        loop {
                            let item = {
                                let Ok(guard) = rx.lock() else { return };
                                match guard.recv() {
                                    Ok(item) => item,
                                    Err(_) => return,
                                }
                            };
                            let start = Instant::now();
                            let task = item.task;
                            let result = run_one(store, item);
                            if tx
                                .send(WorkResult {
                                    task,
                                    result,
                                    duration: start.elapsed(),
                                })
                                .is_err()
                            {
                                return;
                            }
                        }
                    });
                }
            }
            drop(done_tx);
            let mut in_flight = 0usize;
            loop {
                while let Some(t) = ready.pop_front() {
                    if let Some(item) = self.prepare(t)? {
                        in_flight += 1;
                        progress.started(&self.describe_task(t));
                        work_tx.send(item).context("worker pool stopped")?;
                    } else {
                        self.resolved(t, &mut ready, &mut resolved, &mut stage_done, &progress);
                    }
                }
                if in_flight == 0 {
                    break;
                }
                let r = done_rx.recv().context("worker pool stopped")?;
                in_flight -= 1;
                let t = r.task;
                self.tasks[t].duration = r.duration;
                match r.result {
                    Ok(ex) => {
                        self.tasks[t].counters = ex.report.counters.clone();
                        self.tasks[t].warnings = ex.report.warnings.clone();
                        self.tasks[t].st = match ex.status {
                            TaskStatus::Ok => St::Done {
                                outputs: ex.outputs,
                                how: How::Ran,
                            },
                            TaskStatus::Quarantined => St::Quarantined {
                                items: ex.report.quarantined,
                                how: How::Ran,
                            },
                        };
                    }
                    Err(msg) => self.tasks[t].st = St::Failed(msg),
                }
                self.resolved(t, &mut ready, &mut resolved, &mut stage_done, &progress);
            }
            drop(work_tx);
            Ok(())
        })?;
        progress.finish();
        Ok(())
    }

    fn describe_task(&self, t: usize) -> String {
        let task = &self.tasks[t];
        let st = &self.plan.stages[task.stage];
        match task.ep {
            Some(i) => format!("{}/{}", st.name, st.episodes[i]),
            None => st.name.clone(),
        }
    }

    fn resolved(
        &mut self,
        t: usize,
        ready: &mut std::collections::VecDeque<usize>,
        resolved: &mut usize,
        stage_done: &mut [usize],
        progress: &Progress,
    ) {
        *resolved += 1;
        let s = self.tasks[t].stage;
        stage_done[s] += 1;
        let n = if self.plan.stages[s].kind() == StageKind::Map {
            self.plan.stages[s].episodes.len()
        } else {
            1
        };
        progress.tick(*resolved);
        if stage_done[s] == n && self.opts.mode == Mode::Run {
            let c = self.counts(s);
            progress.line(&format!(
                "stage {}: {} tasks: {} ran, {} cached, {} quarantined, {} skipped, {} failed",
                self.plan.stages[s].name,
                c.tasks,
                c.ran,
                c.cached,
                c.quarantined,
                c.skipped,
                c.failed
            ));
        }
        if let St::Failed(msg) = &self.tasks[t].st {
            progress.line(&format!("FAILED {}: {msg}", self.describe_task(t)));
        }
        for d in std::mem::take(&mut self.tasks[t].dependents) {
            self.tasks[d].deps -= 1;
            if self.tasks[d].deps == 0 {
                ready.push_back(d);
            }
        }
    }

    fn labels_of(&self, s: usize, i: usize) -> &Labels {
        match self.plan.stages[s].ep_src[i] {
            EpSrc::Raw { input, index } => &self.plan.inputs[input].episodes[index].labels,
            EpSrc::Stage { stage, index } => self.labels_of(stage, index),
        }
    }

    fn raw_art(&self, input: usize, index: usize) -> EpArt {
        let e = &self.plan.inputs[input].episodes[index];
        match &self.raw[input][index] {
            Ok(d) => EpArt::Ready(Box::new(EpisodeInput {
                id: e.id.clone(),
                path: e.path.clone(),
                companions: e.companions.clone(),
                labels: e.labels.clone(),
                digest: d.to_hex(),
            })),
            Err(_) => EpArt::Quarantined,
        }
    }

    /// The episode `index` of map stage `stage`, through output port `port`.
    fn stage_art(&self, stage: usize, index: usize, port: &str) -> EpArt {
        let t = self.base[stage] + index;
        let st = &self.plan.stages[stage];
        match &self.tasks[t].st {
            St::Done { outputs, .. } => match outputs.get(port) {
                Some(d) => EpArt::Ready(Box::new(EpisodeInput {
                    id: st.episodes[index].clone(),
                    path: self.store.object_path(d),
                    companions: BTreeMap::new(),
                    labels: self.labels_of(stage, index).clone(),
                    digest: d.to_hex(),
                })),
                None => EpArt::Failed(format!("`{}` did not produce port `{port}`", st.name)),
            },
            St::Quarantined { .. } => EpArt::Quarantined,
            St::Skipped {
                upstream_failed: false,
                ..
            } => EpArt::Quarantined,
            St::Skipped { reason, .. } => EpArt::Failed(reason.clone()),
            St::Failed(_) => EpArt::Failed(format!("upstream `{}` failed", st.name)),
            St::Stale(_) => EpArt::Stale(st.name.clone()),
            St::Pending => EpArt::Failed(format!("internal: `{}` not resolved", st.name)),
        }
    }

    fn episode_port_source(&self, s: usize, upstream: usize) -> String {
        let st = &self.plan.stages[s];
        st.inputs
            .iter()
            .filter(|p| p.kind == PortKind::Episode)
            .flat_map(|p| p.sources.iter())
            .find_map(|src| match src {
                Src::Stage { stage, port } if *stage == upstream => Some(port.clone()),
                _ => None,
            })
            .unwrap_or_default()
    }

    /// Decide what to do with a ready task: resolve it now (cache hit, skip, status) or
    /// hand back a work item to execute.
    fn prepare(&mut self, t: usize) -> Result<Option<WorkItem>> {
        let s = self.tasks[t].stage;
        let ep = self.tasks[t].ep;
        let st = &self.plan.stages[s];
        let name = task_name(self.plan, &self.tasks[t]);

        // Gather inputs.
        let mut inputs: BTreeMap<String, JobInput> = BTreeMap::new();
        let mut digests: Ports<String> = Ports::new();
        let mut members: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
        let mut lists: Vec<(PathBuf, Vec<EpisodeInput>)> = Vec::new();
        let mut key = KeyBuilder::new("hp-task-key/1");
        key.str(&st.desc.name)
            .u64(u64::from(st.desc.version))
            .str(if st.kind() == StageKind::Map {
                "map"
            } else {
                "reduce"
            })
            .str(&serde_json::to_string(&st.key_params)?)
            .str(&name);
        let mut stale_upstream: Option<String> = None;
        for port in &st.inputs {
            key.str(&port.name).str(&port.schema);
            match port.kind {
                PortKind::Episode => {
                    let i = ep.expect("map tasks have an episode");
                    let art = match st.ep_src[i] {
                        EpSrc::Raw { input, index } => self.raw_art(input, index),
                        EpSrc::Stage { stage, index } => {
                            let p = self.episode_port_source(s, stage);
                            self.stage_art(stage, index, &p)
                        }
                    };
                    match art {
                        EpArt::Ready(e) => {
                            let d = episode_input_digest(&e);
                            key.digest(&d);
                            digests.insert(port.name.clone(), d.to_hex());
                            inputs.insert(port.name.clone(), JobInput::Episode { episode: *e });
                        }
                        EpArt::Quarantined => {
                            self.tasks[t].st = St::Skipped {
                                reason: "its input episode was quarantined upstream".into(),
                                upstream_failed: false,
                            };
                            return Ok(None);
                        }
                        EpArt::Failed(why) => {
                            self.tasks[t].st = St::Skipped {
                                reason: why,
                                upstream_failed: true,
                            };
                            return Ok(None);
                        }
                        EpArt::Stale(up) => {
                            stale_upstream.get_or_insert(up.clone());
                            inputs.insert(
                                port.name.clone(),
                                JobInput::Episode {
                                    episode: pending_episode(&st.episodes[i], &up),
                                },
                            );
                        }
                    }
                }
                PortKind::Collection => {
                    let mut list: Vec<EpisodeInput> = Vec::new();
                    let mut blocked: Option<String> = None;
                    for src in &port.sources {
                        match src {
                            Src::Input(k) => {
                                for j in 0..self.plan.inputs[*k].episodes.len() {
                                    if let EpArt::Ready(e) = self.raw_art(*k, j) {
                                        list.push(*e);
                                    }
                                }
                            }
                            Src::Stage { stage, port: p } => {
                                for j in 0..self.plan.stages[*stage].episodes.len() {
                                    match self.stage_art(*stage, j, p) {
                                        EpArt::Ready(e) => list.push(*e),
                                        EpArt::Quarantined => {}
                                        EpArt::Failed(why) => {
                                            blocked.get_or_insert(why);
                                        }
                                        EpArt::Stale(up) => {
                                            stale_upstream.get_or_insert(up);
                                        }
                                    }
                                }
                            }
                        }
                    }
                    if let Some(why) = blocked {
                        self.tasks[t].st = St::Skipped {
                            reason: format!("blocked: {why}"),
                            upstream_failed: true,
                        };
                        return Ok(None);
                    }
                    list.sort_by(|a, b| a.id.cmp(&b.id));
                    let mut set = KeyBuilder::new("hp-collection/1");
                    set.u64(list.len() as u64);
                    let mut m = BTreeMap::new();
                    for e in &list {
                        let d = episode_input_digest(e);
                        set.digest(&d);
                        m.insert(e.id.clone(), d.to_hex());
                    }
                    let sd = set.finish();
                    key.digest(&sd);
                    digests.insert(port.name.clone(), sd.to_hex());
                    members.insert(port.name.clone(), m);
                    // Relative here; `job` places it in the task's work folder.
                    let file = PathBuf::from(format!("{}{MEMBERS_SUFFIX}", port.name));
                    inputs.insert(
                        port.name.clone(),
                        JobInput::Collection {
                            count: list.len() as u64,
                            members: file.clone(),
                        },
                    );
                    lists.push((file, list));
                }
                PortKind::Artifact => {
                    let Src::Stage { stage, port: p } = &port.sources[0] else {
                        unreachable!("validated: artifacts come from reduce stages")
                    };
                    let up = &self.tasks[self.base[*stage]];
                    match &up.st {
                        St::Done { outputs, .. } if outputs.contains_key(p) => {
                            let d = outputs[p];
                            key.digest(&d);
                            digests.insert(port.name.clone(), d.to_hex());
                            inputs.insert(
                                port.name.clone(),
                                JobInput::Artifact {
                                    path: self.store.object_path(&d),
                                    digest: d.to_hex(),
                                },
                            );
                        }
                        St::Stale(_) => {
                            let upname = self.plan.stages[*stage].name.clone();
                            stale_upstream.get_or_insert(upname.clone());
                            inputs.insert(
                                port.name.clone(),
                                JobInput::Artifact {
                                    path: PathBuf::from(format!("<pending: {upname}.{p}>")),
                                    digest: "pending".into(),
                                },
                            );
                        }
                        _ => {
                            self.tasks[t].st = St::Skipped {
                                reason: format!(
                                    "blocked: `{}` produced no `{p}`",
                                    self.plan.stages[*stage].name
                                ),
                                upstream_failed: true,
                            };
                            return Ok(None);
                        }
                    }
                }
            }
        }
        let mut outs: Vec<_> = st.desc.outputs.iter().collect();
        outs.sort_by(|a, b| a.name.cmp(&b.name));
        for o in &outs {
            key.str(&o.name).str(&o.schema);
        }
        let key = key.finish();

        if let Some(up) = stale_upstream {
            let reason = self.stale_reason(s, &name, None, None, Some(&up));
            self.dry_job(t, &key, inputs, Some(&reason), false)?;
            self.tasks[t].st = St::Stale(reason);
            return Ok(None);
        }
        self.tasks[t].key = Some(key);
        self.tasks[t].inputs = digests;
        self.tasks[t].members = members;

        if !self.opts.force
            && let Some(st_hit) = self.lookup(s, &name, &key)
        {
            self.tasks[t].st = st_hit;
            return Ok(None);
        }
        if self.opts.mode != Mode::Run {
            let reason = if self.opts.force {
                "forced (--force)".to_string()
            } else {
                let task = &self.tasks[t];
                self.stale_reason(
                    s,
                    &name,
                    Some((&task.inputs, &task.members)),
                    Some(&key),
                    None,
                )
            };
            self.dry_job(t, &key, inputs, Some(&reason), true)?;
            self.tasks[t].st = St::Stale(reason);
            return Ok(None);
        }
        let tmp = self.store.tmp_dir(&key);
        let job = self.job(t, &key, inputs, &tmp);
        let st = &self.plan.stages[s];
        let log_name = match ep {
            Some(i) => PathBuf::from(&st.name).join(format!("{}.log", st.episodes[i])),
            None => PathBuf::from(format!("{}.log", st.name)),
        };
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        Ok(Some(WorkItem {
            threads: (cores / self.opts.jobs.max(1)).max(1),
            task: t,
            key,
            binary: st.binary.clone(),
            job,
            members: lists.into_iter().map(|(f, l)| (tmp.join(f), l)).collect(),
            tmp,
            log_name,
        }))
    }

    fn job(&self, t: usize, key: &Digest, inputs: BTreeMap<String, JobInput>, tmp: &Path) -> Job {
        let task = &self.tasks[t];
        let st = &self.plan.stages[task.stage];
        Job {
            schema: hp_core::schema::JOB.to_string(),
            stage: st.desc.name.clone(),
            version: st.desc.version,
            instance: st.name.clone(),
            kind: st.kind(),
            key: key.to_hex(),
            episode: task.ep.map(|i| st.episodes[i].clone()),
            params: st.params.clone(),
            inputs: inputs
                .into_iter()
                .map(|(port, input)| match input {
                    JobInput::Collection { count, members } => (
                        port,
                        JobInput::Collection {
                            count,
                            members: tmp.join(members),
                        },
                    ),
                    other => (port, other),
                })
                .collect(),
            outputs: st
                .desc
                .outputs
                .iter()
                .map(|o| (o.name.clone(), tmp.join("out").join(&o.name)))
                .collect(),
            report: tmp.join("report.json"),
        }
    }

    fn dry_job(
        &mut self,
        t: usize,
        key: &Digest,
        inputs: BTreeMap<String, JobInput>,
        reason: Option<&str>,
        key_known: bool,
    ) -> Result<()> {
        if self.opts.mode != Mode::DryRun {
            return Ok(());
        }
        let tmp = self
            .store
            .hp()
            .join("tmp")
            .join(format!("{}-dry", &key.to_hex()[..16]));
        let mut job = self.job(t, key, inputs, &tmp);
        if !key_known {
            job.key = "pending (depends on upstream outputs)".into();
        }
        self.dry_jobs.push(format!(
            "# job {} — would run: {}\n{}",
            self.describe_task(t),
            reason.unwrap_or("stale"),
            serde_json::to_string_pretty(&job)?
        ));
        Ok(())
    }

    /// A cache hit: the lock file's entry for this task, then the run cache.
    fn lookup(&self, s: usize, name: &str, key: &Digest) -> Option<St> {
        let st = &self.plan.stages[s];
        let hex = key.to_hex();
        if let Some(prev) = self
            .old_lock
            .stages
            .get(&st.name)
            .and_then(|p| p.tasks.get(name))
            .filter(|p| p.key == hex)
        {
            match prev.status {
                TaskStatus::Ok => {
                    if let Some(outputs) = self.committed(&prev.outputs) {
                        return Some(St::Done {
                            outputs,
                            how: How::Cached,
                        });
                    }
                }
                TaskStatus::Quarantined => {
                    if let Some(r) = self.store.read_run_record(key) {
                        return Some(St::Quarantined {
                            items: r.quarantined,
                            how: How::Cached,
                        });
                    }
                }
            }
        }
        let r = self.store.read_run_record(key)?;
        match r.status {
            TaskStatus::Ok => self.committed(&r.outputs).map(|outputs| St::Done {
                outputs,
                how: How::Cached,
            }),
            TaskStatus::Quarantined => Some(St::Quarantined {
                items: r.quarantined,
                how: How::Cached,
            }),
        }
    }

    /// Recorded outputs (hex digests), if every one of them is in the store.
    fn committed(&self, outputs: &Ports<String>) -> Option<Ports<Digest>> {
        let parsed: Option<Ports<Digest>> = outputs
            .iter()
            .map(|(p, d)| Some((p.clone(), Digest::from_hex(d)?)))
            .collect();
        parsed.filter(|o| o.values().all(|d| self.store.has_object(d)))
    }

    /// Why a task is stale, in DVC's order: definition, parameters, inputs, outputs.
    fn stale_reason(
        &self,
        s: usize,
        name: &str,
        cur: Option<(&Digests, &Members)>,
        key: Option<&Digest>,
        upstream: Option<&str>,
    ) -> String {
        let st = &self.plan.stages[s];
        let Some(prev) = self.old_lock.stages.get(&st.name) else {
            return "never built".into();
        };
        if prev.uses != st.desc.name {
            return format!(
                "definition changed: uses `{}` (was `{}`)",
                st.desc.name, prev.uses
            );
        }
        if prev.version != st.desc.version {
            return format!(
                "definition changed: `{}` version {} -> {}",
                st.desc.name, prev.version, st.desc.version
            );
        }
        let mut names: Vec<&String> = prev.params.keys().chain(st.key_params.keys()).collect();
        names.sort();
        names.dedup();
        for n in names {
            match (prev.params.get(n), st.key_params.get(n)) {
                (Some(a), Some(b)) if a != b => {
                    return format!("parameter `{n}` changed: {a} -> {b}");
                }
                (None, Some(b)) => return format!("parameter `{n}` added: {b}"),
                (Some(_), None) => return format!("parameter `{n}` removed"),
                _ => {}
            }
        }
        if let Some(up) = upstream {
            return format!("upstream `{up}` is stale");
        }
        let episode = if name == REDUCE_TASK {
            String::new()
        } else {
            format!("episode `{name}`: ")
        };
        let Some(prev_t) = prev.tasks.get(name) else {
            return if name == REDUCE_TASK {
                "never built".into()
            } else {
                format!("{episode}new episode")
            };
        };
        if let Some((inputs, members)) = cur {
            for (port, d) in inputs {
                if prev_t.inputs.get(port) == Some(d) {
                    continue;
                }
                if let (Some(now), Some(before)) = (members.get(port), prev_t.members.get(port)) {
                    let added: Vec<&String> =
                        now.keys().filter(|k| !before.contains_key(*k)).collect();
                    let removed = before.keys().filter(|k| !now.contains_key(*k)).count();
                    let changed: Vec<&String> = now
                        .iter()
                        .filter(|(k, v)| before.get(*k).is_some_and(|b| b != *v))
                        .map(|(k, _)| k)
                        .collect();
                    let first = changed
                        .first()
                        .or(added.first())
                        .map(|s| format!(", first: `{s}`"))
                        .unwrap_or_default();
                    return format!(
                        "input `{port}` changed: {} changed, {} added, {removed} removed episodes{first}",
                        changed.len(),
                        added.len()
                    );
                }
                return format!("{episode}input `{port}` changed");
            }
        }
        if key.map(|k| k.to_hex()) == Some(prev_t.key.clone()) {
            return format!("{episode}output missing from the cache");
        }
        format!("{episode}cache key changed (schema or protocol version)")
    }

    fn counts(&self, s: usize) -> Counts {
        let mut c = Counts::default();
        let n = if self.plan.stages[s].kind() == StageKind::Map {
            self.plan.stages[s].episodes.len()
        } else {
            1
        };
        for t in self.base[s]..self.base[s] + n {
            c.tasks += 1;
            match &self.tasks[t].st {
                St::Done { how, .. } => match how {
                    How::Ran => c.ran += 1,
                    How::Cached => c.cached += 1,
                },
                St::Quarantined { how, .. } => {
                    c.quarantined += 1;
                    match how {
                        How::Ran => c.ran += 1,
                        How::Cached => c.cached += 1,
                    }
                }
                St::Skipped { .. } => c.skipped += 1,
                St::Failed(_) => {
                    c.failed += 1;
                    c.ran += 1;
                }
                St::Stale(_) => c.stale += 1,
                St::Pending => {}
            }
        }
        c
    }

    fn report(&self, elapsed: Duration, selection: &[bool]) -> RunReport {
        let mut stages = Vec::new();
        let mut totals = Counts::default();
        let mut quarantined = Vec::new();
        let mut failures = Vec::new();
        // Raw inputs set aside before any stage ran.
        for (k, set) in self.plan.inputs.iter().enumerate() {
            for (j, e) in set.episodes.iter().enumerate() {
                if let Err(reason) = &self.raw[k][j] {
                    quarantined.push(QuarantineEntry {
                        stage: format!("inputs.{}", set.name),
                        episode: Some(e.id.clone()),
                        item: QuarantineItem {
                            item: e.id.clone(),
                            file: Some(e.path.display().to_string()),
                            frame: None,
                            reason: reason.clone(),
                        },
                        cached: false,
                    });
                }
            }
        }
        for (s, st) in self.plan.stages.iter().enumerate() {
            if !selection[s] {
                continue;
            }
            let c = self.counts(s);
            let n = c.tasks as usize;
            let mut counters = BTreeMap::new();
            let mut warnings = Vec::new();
            let mut duration = Duration::ZERO;
            for t in self.base[s]..self.base[s] + n {
                let task = &self.tasks[t];
                duration += task.duration;
                for (k, v) in &task.counters {
                    *counters.entry(k.clone()).or_insert(0) += v;
                }
                warnings.extend(task.warnings.iter().cloned());
                let episode = task.ep.map(|i| st.episodes[i].clone());
                match &task.st {
                    St::Quarantined { items, how } => {
                        for item in items {
                            quarantined.push(QuarantineEntry {
                                stage: st.name.clone(),
                                episode: episode.clone(),
                                item: item.clone(),
                                cached: *how == How::Cached,
                            });
                        }
                    }
                    St::Failed(msg) => failures.push(FailureEntry {
                        stage: st.name.clone(),
                        episode,
                        message: msg.clone(),
                    }),
                    _ => {}
                }
            }
            totals.tasks += c.tasks;
            totals.ran += c.ran;
            totals.cached += c.cached;
            totals.quarantined += c.quarantined;
            totals.skipped += c.skipped;
            totals.failed += c.failed;
            totals.stale += c.stale;
            stages.push(StageSummary {
                stage: st.name.clone(),
                uses: st.desc.name.clone(),
                kind: st.kind(),
                counts: c,
                duration_s: duration.as_secs_f64(),
                counters,
                warnings,
            });
        }
        let fatal = self.plan.manifest.quarantine_fatal && !quarantined.is_empty();
        let (status, exit_code) = if !failures.is_empty() {
            ("failed", 2)
        } else if fatal {
            ("quarantined (fatal by manifest)", 1)
        } else if !quarantined.is_empty() {
            ("ok with quarantined items", 0)
        } else {
            ("ok", 0)
        };
        RunReport {
            schema: hp_core::schema::RUN_REPORT.to_string(),
            manifest: self.plan.manifest.source.file.display().to_string(),
            build: self.store.root.display().to_string(),
            mode: match self.opts.mode {
                Mode::Run => "run",
                Mode::Status => "status",
                Mode::DryRun => "dry-run",
            }
            .into(),
            status: status.into(),
            exit_code,
            duration_s: elapsed.as_secs_f64(),
            did_work: totals.ran > 0,
            totals,
            stages,
            quarantined,
            failures,
        }
    }

    fn stage_status(&self, selection: &[bool]) -> Vec<StageStatus> {
        let mut out = Vec::new();
        for (s, st) in self.plan.stages.iter().enumerate() {
            if !selection[s] {
                continue;
            }
            let c = self.counts(s);
            let n = c.tasks as usize;
            let reason = (self.base[s]..self.base[s] + n).find_map(|t| match &self.tasks[t].st {
                St::Stale(r) => Some(r.clone()),
                _ => None,
            });
            let binary_changed = self.old_lock.stages.get(&st.name).is_some_and(|p| {
                p.version == st.desc.version
                    && crate::store::binary_digest(&st.binary).is_ok_and(|d| d != p.binary)
            });
            out.push(StageStatus {
                binary_changed,
                stage: st.name.clone(),
                fresh: c.stale == 0,
                stale_tasks: c.stale as usize,
                tasks: n,
                quarantined: c.quarantined as usize,
                reason,
            });
        }
        out
    }
}

fn pending_episode(id: &str, upstream: &str) -> EpisodeInput {
    EpisodeInput {
        id: id.to_string(),
        path: PathBuf::from(format!("<pending: output of `{upstream}`>")),
        companions: BTreeMap::new(),
        labels: Labels::default(),
        digest: "pending".into(),
    }
}

/// The digest of an episode as a consumer sees it: id, labels and content.
fn episode_input_digest(e: &EpisodeInput) -> Digest {
    let mut k = KeyBuilder::new("hp-episode-input/1");
    k.str(&e.id)
        .str(&serde_json::to_string(&e.labels).unwrap_or_default())
        .str(&e.digest);
    k.finish()
}

/// Per input port, a digest (hex).
type Digests = Ports<String>;
/// Per collection port, each member episode's input digest (hex).
type Members = BTreeMap<String, BTreeMap<String, String>>;

/// Run one job in a child process and commit its outputs (worker thread).
fn run_one(store: &Store, item: WorkItem) -> Result<Executed, String> {
    let r = run_one_inner(store, &item);
    let _ = fs::remove_dir_all(&item.tmp);
    r
}

fn run_one_inner(store: &Store, item: &WorkItem) -> Result<Executed, String> {
    let tmp = &item.tmp;
    let io = |e: std::io::Error| format!("{}: {e}", tmp.display());
    for dir in item.job.outputs.values() {
        fs::create_dir_all(dir).map_err(io)?;
    }
    for (path, list) in &item.members {
        hp_core::stage::write_members(path, list).map_err(io)?;
    }
    let job_path = tmp.join("job.json");
    fs::write(
        &job_path,
        serde_json::to_vec_pretty(&item.job).map_err(|e| e.to_string())?,
    )
    .map_err(io)?;
    let log_path = tmp.join("stderr.log");
    let log = fs::File::create(&log_path).map_err(io)?;
    let mut cmd = Command::new(&item.binary);
    cmd.arg("run")
        .arg("--job")
        .arg(&job_path)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log);
    // Thread pools (rayon, candle) take their size from here unless the user set it.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        cmd.env("RAYON_NUM_THREADS", item.threads.to_string());
    }
    let status = cmd
        .status()
        .map_err(|e| format!("cannot start {}: {e}", item.binary.display()))?;
    let stderr = fs::read_to_string(&log_path).unwrap_or_default();
    let tail = tail_lines(&stderr, 8);
    let keep_log = |dir: PathBuf| {
        let path = dir.join(&item.log_name);
        if let Some(p) = path.parent() {
            let _ = fs::create_dir_all(p);
        }
        let _ = fs::write(&path, &stderr);
        path
    };

    // A stage writes only under its output folders (and its report).
    let allowed = ["job.json", "stderr.log", "report.json", "out"];
    if let Ok(entries) = fs::read_dir(tmp) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            let members = item
                .members
                .iter()
                .any(|(p, _)| p.file_name() == Some(e.file_name().as_os_str()));
            if !allowed.contains(&n.as_str()) && !members {
                return Err(format!(
                    "stage wrote `{n}` outside its output folders (in {})",
                    tmp.display()
                ));
            }
        }
    }
    if let Ok(entries) = fs::read_dir(tmp.join("out")) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            if !item.job.outputs.contains_key(&n) {
                return Err(format!("stage wrote `out/{n}`, which is no output port"));
            }
        }
    }

    match status.code() {
        Some(0) => {
            let report = StageReport::read(&item.job.report)
                .map_err(|e| format!("exited 0 but its report is unusable: {e}"))?;
            let episode = item.job.episode.as_deref();
            let quarantined =
                episode.is_some_and(|id| report.quarantined.iter().any(|q| q.item == id));
            let mut outputs = Ports::new();
            for (port, dir) in &item.job.outputs {
                let d = store.commit_dir(dir).map_err(|e| format!("{e:#}"))?;
                outputs.insert(port.clone(), d);
            }
            let status = if quarantined {
                TaskStatus::Quarantined
            } else {
                TaskStatus::Ok
            };
            if quarantined {
                keep_log(store.root.join("logs"));
                outputs.clear();
            }
            let rec = RunRecord {
                schema: hp_core::schema::RUN_RECORD.to_string(),
                key: item.key.to_hex(),
                stage: item.job.stage.clone(),
                version: item.job.version,
                status,
                outputs: outputs
                    .iter()
                    .map(|(p, d)| (p.clone(), d.to_hex()))
                    .collect(),
                quarantined: report.quarantined.clone(),
                counters: report.counters.clone(),
                warnings: report.warnings.clone(),
            };
            store.write_run_record(&rec).map_err(|e| format!("{e:#}"))?;
            Ok(Executed {
                status,
                outputs,
                report,
            })
        }
        Some(1) => {
            let mut report = StageReport::read(&item.job.report).unwrap_or_default();
            if report.quarantined.is_empty() {
                report.quarantined.push(QuarantineItem {
                    item: item
                        .job
                        .episode
                        .clone()
                        .unwrap_or_else(|| item.job.instance.clone()),
                    file: None,
                    frame: None,
                    reason: if tail.is_empty() {
                        "the stage rejected its input (exit 1) without a reason".into()
                    } else {
                        tail.clone()
                    },
                });
            }
            keep_log(store.root.join("logs"));
            let rec = RunRecord {
                schema: hp_core::schema::RUN_RECORD.to_string(),
                key: item.key.to_hex(),
                stage: item.job.stage.clone(),
                version: item.job.version,
                status: TaskStatus::Quarantined,
                outputs: Ports::new(),
                quarantined: report.quarantined.clone(),
                counters: report.counters.clone(),
                warnings: report.warnings.clone(),
            };
            store.write_run_record(&rec).map_err(|e| format!("{e:#}"))?;
            Ok(Executed {
                status: TaskStatus::Quarantined,
                outputs: Ports::new(),
                report,
            })
        }
        code => {
            let log = keep_log(store.root.join("logs"));
            Err(format!(
                "{} exited with {} (log: {}){}{}",
                item.binary
                    .file_name()
                    .unwrap_or_default()
                    .to_string_lossy(),
                code.map_or("a signal".to_string(), |c| format!("code {c}")),
                log.display(),
                if tail.is_empty() { "" } else { ": " },
                tail
            ))
        }
    }
}

fn tail_lines(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].join(" | ")
}

/// A progress bar on a terminal, plain lines otherwise.
struct Progress {
    bar: Option<indicatif::ProgressBar>,
    last_line: Mutex<Instant>,
    total: usize,
    enabled: bool,
}

impl Progress {
    fn new(total: usize, enabled: bool) -> Progress {
        let bar = (enabled && std::io::stderr().is_terminal()).then(|| {
            let b = indicatif::ProgressBar::with_draw_target(
                Some(total as u64),
                indicatif::ProgressDrawTarget::stderr(),
            );
            if let Ok(style) = indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} tasks {msg}",
            ) {
                b.set_style(style.progress_chars("=> "));
            }
            b
        });
        Progress {
            bar,
            last_line: Mutex::new(Instant::now()),
            total,
            enabled,
        }
    }

    fn started(&self, what: &str) {
        if let Some(b) = &self.bar {
            b.set_message(what.to_string());
        }
    }

    fn tick(&self, done: usize) {
        if !self.enabled {
            return;
        }
        if let Some(b) = &self.bar {
            b.set_position(done as u64);
        } else if let Ok(mut last) = self.last_line.lock()
            && last.elapsed() > Duration::from_secs(10)
        {
            *last = Instant::now();
            eprintln!("pipeline: {done}/{} tasks resolved", self.total);
        }
    }

    fn line(&self, msg: &str) {
        if !self.enabled {
            return;
        }
        match &self.bar {
            Some(b) => b.println(format!("pipeline: {msg}")),
            None => eprintln!("pipeline: {msg}"),
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
