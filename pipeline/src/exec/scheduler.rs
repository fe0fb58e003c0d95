//! The ready queue and the worker pool: tasks whose inputs are resolved are prepared
//! in the main thread (cache lookups are cheap) and, on a miss, handed to one of
//! `--jobs` worker threads, each driving one child process.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet, BinaryHeap};
use std::sync::{Arc, Mutex, mpsc};
use std::time::Instant;

use anyhow::{Context, Result};

use hp_core::digest::{Digest, KeyBuilder};
use hp_core::{EpisodeInput, PortKind};

use crate::hex::Hex;
use crate::lockix::LockIndex;
use crate::plan::{EpSrc, Plan, RawEpisode, Src};
use crate::store::{Store, TaskStatus};

use super::child::{WorkItem, WorkResult, run_batch, run_one};
use super::progress::Progress;
use super::task::{Dependents, EpArt, EpRef, How, Outs, St, StageRan, Task, stage_len};
use super::{Mode, Options, RawDigests};

pub(super) struct Scheduler<'a> {
    pub plan: &'a Plan,
    pub store: &'a Store,
    pub opts: &'a Options,
    pub old_lock: &'a LockIndex,
    /// The old lock's outputs that are not in the store (listed once per shard).
    pub missing: &'a std::collections::BTreeSet<hp_core::digest::Digest>,
    pub raw: &'a RawDigests,
    pub base: &'a [usize],
    pub layout: &'a super::task::Layout,
    pub tasks: Vec<Task>,
    pub dependents: &'a Dependents,
    /// Per stage, what its processes took and counted.
    pub ran: Vec<StageRan>,
    pub dry_jobs: Vec<String>,
    /// Per stage, its key parameters as JSON (as every task's key hashes them).
    pub key_params_json: Vec<String>,
}

/// The ready tasks, the ones furthest from the end of the DAG first (the stage's height:
/// the longest chain of stages from it to a stage nothing reads), in the order they became
/// ready among equals. So the long chains start first and short side branches fill the
/// gaps: in the demo, the 33 `lerobot-videos` tasks (height 2) become ready with the
/// `augment` tasks (height 5, in front of `shard` → `train` → `evaluate`), and first in
/// first out they could take both workers ahead of that chain. The order changes when
/// tasks run, never what they make (ARCHITECTURE.md: on the 2-core demo the difference
/// was within the machine's noise).
pub(super) struct Ready {
    height: Vec<u32>,
    /// (height, order of arrival, task): 12 bytes an entry (a first stage's 100k tasks
    /// are all in it at once). Both counts fit: a graph has fewer than 2^32 tasks, and
    /// each becomes ready once.
    heap: BinaryHeap<(u32, Reverse<u32>, u32)>,
    seq: u32,
}

impl Ready {
    fn new(plan: &Plan) -> Ready {
        // Stages are in topological order: a stage's upstream ones come before it.
        let mut height = vec![1u32; plan.stages.len()];
        for i in (0..plan.stages.len()).rev() {
            for &u in &plan.stages[i].upstream {
                height[u] = height[u].max(height[i] + 1);
            }
        }
        Ready {
            height,
            heap: BinaryHeap::new(),
            seq: 0,
        }
    }

    fn push(&mut self, task: usize, stage: usize) {
        self.heap
            .push((self.height[stage], Reverse(self.seq), task as u32));
        self.seq = self.seq.wrapping_add(1);
    }

    /// The next task and its rank (greater first).
    fn pop(&mut self) -> Option<(Rank, usize)> {
        self.heap.pop().map(|(h, s, t)| ((h, s), t as usize))
    }

    fn peek_rank(&self) -> Option<Rank> {
        self.heap.peek().map(|&(h, s, _)| (h, s))
    }

    fn is_empty(&self) -> bool {
        self.heap.is_empty()
    }
}

/// A task's place in the queue: its stage's height, then first ready first.
type Rank = (u32, Reverse<u32>);

/// Prepared tasks (cache misses) not yet handed to a worker, with their ranks. They wait
/// here, not in the workers' channel: a task that becomes ready later but ranks higher
/// (in the demo, `shard` once `augment` is done) goes to the next idle worker ahead of
/// them, where in the channel it queued behind every side-branch task prepared before it
/// (measured on the 2-core demo: `train` started at 75 s instead of ~25 s, and the run
/// ended with one core idle for 40 s).
struct Pending {
    items: Vec<(Rank, WorkItem)>,
}

impl Pending {
    fn best_rank(&self) -> Option<Rank> {
        self.items.iter().map(|(r, _)| *r).max()
    }
}

impl Scheduler<'_> {
    pub(super) fn run(&mut self) -> Result<()> {
        let total = self.tasks.len();
        let mut ready = Ready::new(self.plan);
        for t in (0..total).filter(|&t| self.tasks[t].deps() == 0) {
            ready.push(t, self.stage_of(t));
        }
        let jobs = self.opts.jobs.max(1);
        let cores = super::cores();
        let (work_tx, work_rx) = mpsc::channel::<Vec<WorkItem>>();
        let work_rx = Arc::new(Mutex::new(work_rx));
        // One message per process: a batch's results arrive together, so the episodes it
        // makes ready downstream are packed together again.
        let (done_tx, done_rx) = mpsc::channel::<Vec<WorkResult>>();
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
                            let mut items = {
                                let Ok(guard) = rx.lock() else { return };
                                match guard.recv() {
                                    Ok(items) => items,
                                    Err(_) => return,
                                }
                            };
                            let start = Instant::now();
                            let results = if items.len() == 1 {
                                let item = items.remove(0);
                                vec![(item.task, run_one(store, item))]
                            } else {
                                run_batch(store, items)
                            };
                            // A batch's wall time, shared out among its tasks.
                            let duration = start.elapsed() / results.len().max(1) as u32;
                            let msg = results
                                .into_iter()
                                .map(|(task, result)| WorkResult {
                                    task,
                                    result,
                                    duration,
                                })
                                .collect();
                            if tx.send(msg).is_err() {
                                return;
                            }
                        }
                    });
                }
            }
            drop(done_tx);
            let mut in_flight = 0usize;
            // Processes sent and not yet back (batches count once).
            let mut processes = 0usize;
            // Jobs are made only as workers can take them: a first build at 100k
            // episodes made all 100k jobs of its first stage at once and queued them
            // (paths, labels, collections), 600 MB above a no-op run's peak. Two full
            // batches per worker keep every worker fed and every batch full.
            let max_batch = self
                .plan
                .stages
                .iter()
                .map(|st| self.batch_of(st.batch))
                .max()
                .unwrap_or(1)
                .max(1) as usize;
            let limit = jobs.saturating_mul(max_batch).saturating_mul(2);
            let mut pending = Pending { items: Vec::new() };
            loop {
                // Prepare up to the limit, and past it any ready task that ranks above
                // every prepared one (it goes first; the limit bounds the rest).
                loop {
                    let outranks = match (ready.peek_rank(), pending.best_rank()) {
                        (Some(r), Some(best)) => r > best,
                        (Some(_), None) => true,
                        (None, _) => false,
                    };
                    if !(in_flight < limit || outranks) {
                        break;
                    }
                    let Some((rank, t)) = ready.pop() else { break };
                    if let Some(item) = self.prepare(t)? {
                        in_flight += 1;
                        pending.items.push((rank, item));
                    } else {
                        self.resolved(t, &mut ready, &mut resolved, &mut stage_done, &progress);
                    }
                }
                // Idle workers take the best-ranked work.
                while processes < jobs
                    && let Some(mut batch) = self.take_batch(&mut pending, jobs)
                {
                    // A process that starts with none running and nothing else prepared
                    // or ready runs alone until it ends (only its results can make more
                    // work ready): it gets every core, not its `--jobs` share. After one
                    // new capture in the demo that is `train`, then `evaluate`.
                    if self.opts.slurm.is_none()
                        && processes == 0
                        && pending.items.is_empty()
                        && ready.is_empty()
                    {
                        for item in &mut batch {
                            item.threads = item.threads.max(cores);
                        }
                    }
                    for item in &batch {
                        progress.started(&self.describe_task(item.task));
                    }
                    processes += 1;
                    work_tx.send(batch).context("worker pool stopped")?;
                }
                if in_flight == 0 {
                    break;
                }
                let results = done_rx.recv().context("worker pool stopped")?;
                processes -= 1;
                for r in results {
                    in_flight -= 1;
                    let t = r.task;
                    let s = self.stage_of(t);
                    let ran = &mut self.ran[s];
                    ran.duration = ran.duration.saturating_add(r.duration);
                    match r.result {
                        Ok(ex) => {
                            for (k, v) in &ex.report.counters {
                                let c = ran.counters.entry(k.clone()).or_insert(0);
                                *c = c.saturating_add(*v);
                            }
                            if !ex.report.warnings.is_empty() {
                                self.tasks[t].extra().set_warnings(ex.report.warnings);
                            }
                            let ports = &self.plan.stages[self.stage_of(t)].desc.outputs;
                            let outs = Outs::from_named(
                                ports,
                                ex.outputs.iter().map(|(p, d)| (p.as_str(), *d)),
                            );
                            self.tasks[t].st = match (ex.status, outs) {
                                (TaskStatus::Ok, Some(outputs)) => {
                                    St::done(outputs, How::Ran, ex.report.quarantined)
                                }
                                (TaskStatus::Ok, None) => St::failed(
                                    "internal: an output is not a port of the stage".into(),
                                ),
                                (TaskStatus::Quarantined, _) => {
                                    St::quarantined(ex.report.quarantined, How::Ran)
                                }
                            };
                        }
                        Err(msg) => self.tasks[t].st = St::failed(msg),
                    }
                    self.resolved(t, &mut ready, &mut resolved, &mut stage_done, &progress);
                }
            }
            drop(work_tx);
            Ok(())
        })?;
        progress.finish();
        Ok(())
    }

    /// The next process's work: the best-ranked prepared task, and with it (a map
    /// stage's) more of its stage's prepared tasks in rank order, at most the stage's
    /// `batch` episodes per process and at most a `jobs`-th of them (guided
    /// self-scheduling: a few ready episodes still spread over the cores, and the last
    /// ones of a stage do not end up in one process while the other workers idle:
    /// measured on the 2-core demo, `export-ph2d`'s 9 episodes in one process ran alone
    /// for the last 35 s); anything else goes alone. On Slurm the size is `[slurm] batch`
    /// (default 16; 1: one job per task), and the batches are full ones: a job's start
    /// costs far more than a local process's, and the cluster, not this machine's cores,
    /// runs them side by side.
    fn take_batch(&self, pending: &mut Pending, jobs: usize) -> Option<Vec<WorkItem>> {
        let (best, _) = pending
            .items
            .iter()
            .enumerate()
            .max_by_key(|(_, (r, _))| *r)?;
        let task = pending.items[best].1.task;
        let s = self.stage_of(task);
        let batch = self.batch_of(self.plan.stages[s].batch).max(1) as usize;
        if self.ep_of(task).is_none() || batch <= 1 {
            return Some(vec![pending.items.swap_remove(best).1]);
        }
        // This stage's prepared map tasks, best first.
        let mut mine: Vec<(Rank, usize)> = pending
            .items
            .iter()
            .enumerate()
            .filter(|(_, (_, it))| self.stage_of(it.task) == s && self.ep_of(it.task).is_some())
            .map(|(i, (r, _))| (*r, i))
            .collect();
        mine.sort_by_key(|&(r, _)| Reverse(r));
        let n = mine.len();
        let groups = if self.opts.slurm.is_some() {
            n.div_ceil(batch)
        } else {
            n.div_ceil(batch).max(jobs.min(n)).max(1)
        };
        let size = n.div_ceil(groups);
        let chosen: BTreeSet<usize> = mine.iter().take(size).map(|&(_, i)| i).collect();
        let (mut out, rest): (Vec<_>, Vec<_>) = std::mem::take(&mut pending.items)
            .into_iter()
            .enumerate()
            .partition(|(i, _)| chosen.contains(i));
        pending.items = rest.into_iter().map(|(_, x)| x).collect();
        out.sort_by_key(|(_, (r, _))| Reverse(*r));
        Some(out.into_iter().map(|(_, (_, it))| it).collect())
    }

    /// Episodes per process of a map stage whose own size is `stage_batch`: on Slurm,
    /// `[slurm] batch` for every stage.
    fn batch_of(&self, stage_batch: u32) -> u32 {
        match &self.opts.slurm {
            Some(_) => self.plan.manifest.slurm.batch,
            None => stage_batch,
        }
    }

    /// The stage of task `t`.
    pub(super) fn stage_of(&self, t: usize) -> usize {
        self.layout.stage(t)
    }

    /// The episode of task `t` in its stage (map tasks).
    pub(super) fn ep_of(&self, t: usize) -> Option<usize> {
        self.layout.ep(t)
    }

    pub(super) fn describe_task(&self, t: usize) -> String {
        let st = &self.plan.stages[self.stage_of(t)];
        match self.ep_of(t) {
            Some(i) => format!("{}/{}", st.name, self.plan.ep_id(self.stage_of(t), i)),
            None => st.name.clone(),
        }
    }

    pub(super) fn resolved(
        &mut self,
        t: usize,
        ready: &mut Ready,
        resolved: &mut usize,
        stage_done: &mut [usize],
        progress: &Progress,
    ) {
        *resolved += 1;
        let s = self.stage_of(t);
        stage_done[s] += 1;
        let n = stage_len(self.plan, s);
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
        if self.tasks[t].release() {
            return;
        }
        for d in self.dependents.of(t) {
            if self.tasks[d].dep_resolved() == 0 {
                ready.push(d, self.stage_of(d));
            }
        }
    }

    /// The raw episode (input set, index) that map task (`s`, `i`) descends from.
    pub(super) fn raw_origin(&self, s: usize, i: usize) -> (usize, usize) {
        match self.plan.ep_src(s, i) {
            EpSrc::Raw { input, index } => (input, index),
            EpSrc::Stage { stage, index } => self.raw_origin(stage, index),
        }
    }

    fn raw_episode(&self, src: EpSrc) -> &RawEpisode {
        let (input, index) = match src {
            EpSrc::Raw { input, index } => (input, index),
            EpSrc::Stage { stage, index } => self.raw_origin(stage, index),
        };
        &self.plan.inputs[input].episodes[index]
    }

    /// The episode's id.
    pub(super) fn ep_id(&self, r: &EpRef) -> &str {
        match r.src {
            EpSrc::Raw { input, index } => self.plan.inputs[input].id(index),
            EpSrc::Stage { stage, index } => self.plan.ep_id(stage, index),
        }
    }

    /// The digest of an episode as a consumer sees it: id, labels and content (the same
    /// bytes as hashing its `EpisodeInput`, made without it).
    pub(super) fn ep_digest(&self, r: &EpRef) -> Digest {
        let mut k = KeyBuilder::new("hp-episode-input/1");
        k.str(self.ep_id(r))
            .str(&self.raw_episode(r.src).labels.json)
            .str(Hex(r.content).write_to(&mut [0; 64]));
        k.finish()
    }

    /// The episode as the job names it.
    pub(super) fn episode_input(&self, r: &EpRef) -> EpisodeInput {
        let raw = self.raw_episode(r.src);
        let (path, companions) = match r.src {
            EpSrc::Raw { input, index } => (
                self.plan.inputs[input].path(index),
                raw.companions().clone(),
            ),
            EpSrc::Stage { .. } => (self.store.object_path(&r.content), BTreeMap::new()),
        };
        EpisodeInput {
            id: self.ep_id(r).to_string(),
            path,
            companions,
            labels: raw.labels.labels.clone(),
            digest: r.content.to_hex(),
        }
    }

    pub(super) fn raw_art(&self, input: usize, index: usize) -> EpArt {
        match &self.raw[input][index] {
            Ok(d) => EpArt::Ready(EpRef {
                src: EpSrc::Raw { input, index },
                content: *d,
            }),
            Err(_) => EpArt::Quarantined,
        }
    }

    /// The episode `index` of map stage `stage`, through output port `port`.
    pub(super) fn stage_art(&self, stage: usize, index: usize, port: &str) -> EpArt {
        let t = self.base[stage] + index;
        let st = &self.plan.stages[stage];
        match &self.tasks[t].st {
            St::Hit | St::Done(_) => match self.output(t, port) {
                Ok(Some(d)) => EpArt::Ready(EpRef {
                    src: EpSrc::Stage { stage, index },
                    content: d,
                }),
                Ok(None) => EpArt::Failed(format!("`{}` did not produce port `{port}`", st.name)),
                Err(e) => EpArt::Failed(e),
            },
            St::Quarantined(_) => EpArt::Quarantined,
            St::Skipped(k) if !k.upstream_failed => EpArt::Quarantined,
            St::Skipped(k) => EpArt::Failed(k.reason.clone()),
            St::Failed(_) => EpArt::Failed(format!("upstream `{}` failed", st.name)),
            St::Stale(_) => EpArt::Stale(st.name.clone()),
            St::Pending => EpArt::Failed(format!("internal: `{}` not resolved", st.name)),
        }
    }

    /// A done task's output at port `port`: its own, or its old lock entry's (a hit).
    /// `None` for a task that is not done, or has no such output.
    pub(super) fn output(&self, t: usize, port: &str) -> Result<Option<Digest>, String> {
        let task = &self.tasks[t];
        let st = &self.plan.stages[self.stage_of(t)];
        match (&task.st, task.old) {
            (St::Done(d), _) => Ok(d.outputs.get(&st.desc.outputs, port)),
            (St::Hit, Some(at)) => match self.old_lock.head(at) {
                Ok(h) => Ok(h.outputs.get(port).map(|d| d.0)),
                Err(e) => Err(format!("reading the lock index of `{}`: {e}", st.name)),
            },
            _ => Ok(None),
        }
    }

    pub(super) fn episode_port_source(&self, s: usize, upstream: usize) -> String {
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
}
