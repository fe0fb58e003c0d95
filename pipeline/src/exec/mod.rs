//! The scheduler and the local executor.
//!
//! Every (map stage, episode) pair and every reduce stage is a *task*. A task becomes
//! ready when the tasks it reads from are resolved; its cache key is then computed from
//! explicit digests, looked up (lock file first, then the run cache), and only on a miss
//! is the stage binary run, by one of `--jobs` worker threads, each driving one child
//! process. Episodes flow through chains of map stages independently, so a new capture
//! touches only its own tasks and the reductions after them.
//!
//! - `task.rs`: tasks, their states and the dependency graph;
//! - `scheduler.rs`: the ready queue and the worker pool;
//! - `prepare.rs`: a ready task's inputs, cache key and cache lookup, or its job;
//! - `stale.rs`: why a task would run (`status`, `--dry-run`);
//! - `child.rs`: one stage process and the commit of its outputs;
//! - `slurm.rs`: the same process as a Slurm job (`run --executor slurm`);
//! - `report.rs`: the run report and per-stage status;
//! - `lock.rs`: the new lock file;
//! - `progress.rs`: the progress bar or plain progress lines.

use std::time::Instant;

use anyhow::{Context, Result};

use hp_core::digest::{Digest, KeyBuilder};

use crate::lockix::{At, LockIndex, Writer};
use crate::plan::Plan;
use crate::store::{LockAhead, NewLock, REDUCE_TASK, StatCache, Store, TaskStatus, ViewDelta};

mod child;
mod lock;
mod prepare;
mod progress;
mod report;
mod scheduler;
pub mod slurm;
mod stale;
mod task;

pub use report::{RunReport, StageStatus};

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
    /// Re-hash cached outputs before serving them (`run --verify`).
    pub verify: bool,
    /// Run tasks as Slurm jobs (`run --executor slurm`) instead of local children.
    pub slurm: Option<std::sync::Arc<slurm::SlurmRun>>,
}

/// What `run`, `status` and `--dry-run` return.
pub struct Outcome {
    pub report: RunReport,
    pub stage_status: Vec<StageStatus>,
    pub dry_jobs: Vec<String>,
    /// The new lock (`run` only), for [`Store::commit_lock`].
    pub lock: Option<NewLock>,
    /// Whether `lock` differs from the lock file the run started from.
    pub lock_changed: bool,
    /// What the run changed, for re-linking `out/` by difference.
    pub view_delta: ViewDelta,
}

/// Per raw input set, per episode: its digest, or why it cannot be read.
pub(crate) type RawDigests = Vec<Vec<Result<Digest, String>>>;

/// Settings every stage process starts with, unless the user's environment sets them.
/// The outputs depend on none of them.
///
/// glibc malloc: allocations up to 8 MiB come from the heap rather than their own
/// mappings, and up to 64 MiB of freed heap is kept rather than returned to the kernel. A
/// stage process handles many episodes in turn, each with buffers of a few hundred KiB
/// to a few MiB (a zstd context per Parquet column, HDF5 and frame buffers): with glibc's
/// defaults they were unmapped or trimmed after every episode and faulted back in,
/// zeroed, for the next (page faults were 15 % of `ingest-human`'s CPU time). Measured on
/// 2,000 PH2D-sized episodes: ingest 6.7–7.4 s → 5.5–5.9 s, peak 18.3 → 19.3 MiB. Other
/// C libraries ignore them.
///
/// candle's element-wise thread pool: one thread (its matrix products still follow
/// `RAYON_NUM_THREADS`). Its workers spin between operations, and the stages that use
/// candle spread their work at a coarser grain (`train` builds batches on a loader thread
/// of its own, `evaluate` runs test episodes side by side); with the pool at two threads
/// beside `train`'s loader, the demo's training took 45 s instead of 22 s.
pub(crate) const STAGE_ENV: [(&str, &str); 3] = [
    ("MALLOC_MMAP_THRESHOLD_", "8388608"),
    ("MALLOC_TRIM_THRESHOLD_", "67108864"),
    ("CANDLE_NUM_THREADS", "1"),
];

/// The cores this process may use, asked once: `available_parallelism` reads the
/// cgroup's quota files on every call (1.6 % of a 10k-episode run's CPU when each task
/// asked).
pub(crate) fn cores() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// Set [`STAGE_ENV`] on a stage's command where the user's environment does not.
pub(crate) fn stage_env(cmd: &mut std::process::Command) {
    for (k, v) in STAGE_ENV {
        if std::env::var_os(k).is_none() {
            cmd.env(k, v);
        }
    }
}

/// Run the plan's selected tasks. `lock_ahead`: the lock file, if its reading was
/// started early ([`Store::read_lock_ahead`]).
pub fn execute(
    plan: &Plan,
    store: &Store,
    opts: &Options,
    lock_ahead: Option<LockAhead>,
) -> Result<Outcome> {
    let started = Instant::now();
    let selection = plan.selection(&opts.targets).map_err(anyhow::Error::msg)?;
    let raw = hash_raw_inputs(plan, store, opts)?;
    let mut stat_cache = StatCache::load(store);
    // The selected stages' binaries (provenance for the lock and `status`).
    let binaries: Vec<Option<Result<String, String>>> = plan
        .stages
        .iter()
        .zip(&selection)
        .map(|(st, &sel)| {
            sel.then(|| {
                stat_cache
                    .binary_digest(&st.binary, !opts.rehash)
                    .map_err(|e| format!("{e:#}"))
            })
        })
        .collect();
    if opts.mode == Mode::Run {
        stat_cache.save(store)?;
    }
    drop(stat_cache);
    // Taken only now: the work above does not need it, and the lock may still be being
    // read on its own thread.
    let old_lock = match lock_ahead {
        Some(ahead) => ahead.take(store)?,
        None => store.read_old_lock()?,
    };
    // Before the tasks are made: the list of outputs (32 bytes each, 8 MB at 100k
    // episodes through two stages) is gone by then.
    let missing = store.missing_objects(listed_outputs(&old_lock.index)?);
    let mut graph = task::Graph::build(plan, &selection).map_err(anyhow::Error::msg)?;
    join_old(plan, &selection, &mut graph, &old_lock.index)?;

    let mut sched = scheduler::Scheduler {
        plan,
        store,
        opts,
        old_lock: &old_lock.index,
        missing: &missing,
        raw: &raw,
        base: &graph.base,
        layout: &graph.layout,
        tasks: graph.tasks,
        dependents: &graph.dependents,
        ran: (0..plan.stages.len()).map(|_| Default::default()).collect(),
        dry_jobs: Vec::new(),
        key_params_json: plan
            .stages
            .iter()
            .map(|st| serde_json::to_string(&st.key_params))
            .collect::<Result<_, _>>()?,
    };
    if let Some(cfg) = &opts.slurm
        && opts.mode == Mode::Run
    {
        let n = slurm::cancel_orphans(cfg).map_err(anyhow::Error::msg)?;
        if n > 0 {
            tracing::info!("cancelled {n} held Slurm jobs a killed run left unnamed");
        }
    }
    let ran = sched.run();
    // The emptied work folders kept for reuse, on success or failure alike.
    store.drain_work_pool();
    ran?;
    if opts.slurm.is_some() {
        // A killed run's jobs that this run did not reattach to (their tasks were not
        // reached, or are no longer in the plan).
        let n = slurm::sweep(&store.slurm_dir());
        if n > 0 {
            tracing::info!("removed {n} Slurm work folders a killed run left");
        }
    }
    let report = sched.report(started.elapsed(), &selection);
    let stage_status = sched.stage_status(&selection, &binaries);
    let dry_jobs = std::mem::take(&mut sched.dry_jobs);
    let mut tasks = std::mem::take(&mut sched.tasks);
    drop(sched);
    drop(missing);

    let (lock, lock_changed, view_delta) = if opts.mode == Mode::Run {
        let tmp = store.new_index_path();
        let mut w = Writer::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        let made = lock::new_lock(
            plan,
            &selection,
            &binaries,
            &graph.base,
            &mut tasks,
            &old_lock.index,
            &mut w,
        )
        .and_then(|(changed, delta)| {
            let index = w
                .finish(hp_core::schema::LOCK)
                .with_context(|| format!("writing {}", tmp.display()))?;
            Ok((index, changed, delta))
        });
        let (index, changed, delta) = match made {
            Ok(m) => m,
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                return Err(e);
            }
        };
        let new = NewLock {
            index,
            tmp,
            old_on_disk: old_lock.on_disk,
        };
        (Some(new), changed, delta)
    } else {
        (None, false, ViewDelta::default())
    };
    // Freed now, before `out/` is synced: most tasks hold nothing of their own (a lock
    // hit's state is a tag), so this is one pass over them. (When each held its maps,
    // freeing them took ~5 % of a no-op run at 10k episodes, and they were leaked.)
    drop(tasks);
    drop(raw);
    Ok(Outcome {
        report,
        stage_status,
        dry_jobs,
        lock,
        lock_changed,
        view_delta,
    })
}

/// Each task's place of its entry in the old lock ([`task::Task::old`]), merged in name
/// order: a map stage's tasks are its sorted episodes.
fn join_old(
    plan: &Plan,
    selection: &[bool],
    graph: &mut task::Graph,
    old: &LockIndex,
) -> Result<()> {
    for (s, st) in plan.stages.iter().enumerate() {
        if !selection[s] {
            continue;
        }
        let tasks = &mut graph.tasks[graph.base[s]..];
        let mut i = 0;
        let mut put = |at: Option<At>| {
            if let Some(t) = tasks.get_mut(i) {
                t.old = at;
            }
            i += 1;
        };
        let joined = if st.kind() == hp_core::StageKind::Map {
            old.join_with(&st.name, plan.ep_ids(s), &mut put)
        } else {
            old.join_with(&st.name, [REDUCE_TASK], &mut put)
        };
        joined.with_context(|| format!("reading the lock index of `{}`", st.name))?;
    }
    Ok(())
}

/// Every object the old lock lists as an `ok` task's output.
fn listed_outputs(old: &LockIndex) -> Result<Vec<Digest>> {
    fn stage(e: &mut crate::lockix::Entries<'_>, out: &mut Vec<Digest>) -> std::io::Result<()> {
        while let Some((_, at)) = e.next_entry()? {
            let h = e.head(at)?;
            if h.status == TaskStatus::Ok {
                out.extend(h.outputs.values().map(|d| d.0));
            }
        }
        Ok(())
    }
    // About one output per entry: room for that, not grown by doubling (and no more than
    // 64M made ahead, whatever the index says).
    let n = old
        .stages
        .values()
        .fold(0u64, |n, s| n.saturating_add(s.tasks));
    let mut out = Vec::with_capacity(usize::try_from(n.min(1 << 26)).unwrap_or(0));
    for name in old.stages.keys() {
        stage(&mut old.entries(name), &mut out)
            .with_context(|| format!("reading the lock index of `{name}`"))?;
    }
    Ok(out)
}

/// Hash every raw episode and its companions (with the hints' fast path): per input
/// set, per episode, its digest, or why it cannot be read.
fn hash_raw_inputs(plan: &Plan, store: &Store, opts: &Options) -> Result<RawDigests> {
    // The files to hash, as (input set, episode, slot): slot 0 is the episode's file,
    // `c` its `c`-th companion. Episodes with a problem have none.
    let mut files: Vec<(u32, u32, u32)> = Vec::new();
    for (k, set) in plan.inputs.iter().enumerate() {
        for (j, e) in set.episodes.iter().enumerate() {
            if e.problem().is_some() {
                continue;
            }
            let (k, j) = (u32::try_from(k)?, u32::try_from(j)?);
            let n = u32::try_from(e.companions().len())?;
            files.extend((0..=n).map(|slot| (k, j, slot)));
        }
    }
    // Taken: held only until hashed (40 bytes an episode).
    let stamps: Vec<Vec<Option<crate::store::Stamp>>> =
        plan.inputs.iter().map(|set| set.take_stamps()).collect();
    let hints = crate::hints::Hints::new(&store.hp());
    // (A run has made `.hp` by now: `Store::prepare`.)
    let save = opts.mode == Mode::Run;
    let digests = hints
        .digests(
            files.len(),
            |i| {
                let (k, j, slot) = files[i];
                let (set, j) = (&plan.inputs[k as usize], j as usize);
                match slot {
                    0 => crate::hints::Query {
                        path: set.path(j).into(),
                        stamp: stamps[k as usize].get(j).copied().flatten(),
                    },
                    c => crate::hints::Query {
                        path: match set.episodes[j].companions().values().nth(c as usize - 1) {
                            Some(p) => p.as_path().into(),
                            None => set.path(j).into(),
                        },
                        stamp: None,
                    },
                }
            },
            !opts.rehash,
            save,
        )
        .with_context(|| format!("the raw files' hints in {}", store.hp().display()))?;
    drop(stamps);
    let mut raw: RawDigests = Vec::with_capacity(plan.inputs.len());
    let mut next = digests.iter();
    for set in &plan.inputs {
        let mut v = Vec::with_capacity(set.episodes.len());
        for (j, e) in set.episodes.iter().enumerate() {
            if let Some(p) = e.problem() {
                v.push(Err(p.to_string()));
                continue;
            }
            // Its files, in slot order: the episode's, then its companions by role.
            let mut k = KeyBuilder::new("hp-raw-episode/1");
            let mut failed: Option<&String> = None;
            let roles = std::iter::once(None).chain(e.companions().keys().map(Some));
            for role in roles {
                let Some(d) = next.next() else {
                    anyhow::bail!("internal: a raw file was not hashed");
                };
                match d {
                    Ok(d) if failed.is_none() => {
                        if let Some(role) = role {
                            k.str(role);
                        }
                        k.digest(d);
                    }
                    Ok(_) => {}
                    Err(err) => {
                        failed.get_or_insert(err);
                    }
                }
            }
            v.push(match failed {
                None => Ok(k.finish()),
                Some(err) => Err(format!("cannot read {}: {err}", set.path(j).display())),
            });
        }
        raw.push(v);
    }
    Ok(raw)
}
