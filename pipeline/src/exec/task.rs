//! Tasks, their states and the dependency graph.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Serialize;

use hp_core::digest::Digest;
use hp_core::{PortKind, QuarantineItem, StageKind};

use crate::hex::Hex;
use crate::plan::{EpSrc, Plan, Src};
use crate::ports::Ports;
use crate::store::REDUCE_TASK;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub(super) enum How {
    Ran,
    Cached,
}

#[derive(Clone, Debug)]
pub(super) enum St {
    Pending,
    Done {
        outputs: Ports<Digest>,
        how: How,
        /// Items a reduce task set aside while succeeding (an export quarantines the
        /// episodes it cannot hold and writes the rest): in the run report beside the
        /// quarantined tasks.
        set_aside: Vec<QuarantineItem>,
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

pub(super) struct Task {
    pub stage: usize,
    pub ep: Option<usize>,
    /// Unresolved tasks this one reads from.
    pub deps: usize,
    /// Set once its dependents ([`Graph::dependents`]) have been told it is resolved.
    pub released: bool,
    pub st: St,
    pub key: Option<Digest>,
    /// Resolved from the old lock's entry of the same name and key: the new lock keeps
    /// that entry as it is (its inputs are the ones the key was made from), so neither
    /// `inputs` nor `members` is filled in.
    pub lock_hit: bool,
    pub inputs: Digests,
    pub members: Members,
    /// The warnings its process gave (a boxed slice: most tasks have none, and a task is
    /// held for every episode of every stage). Times and counters are summed per stage
    /// as results arrive ([`StageRan`]).
    pub warnings: Box<[String]>,
}

/// A stage's processes' time and counters, summed over its tasks that ran (sums of
/// integers: the same in any order of arrival). Per task, a map of counters was ~0.5 KB,
/// most of a 100k-episode build's memory after its lock.
#[derive(Default)]
pub(super) struct StageRan {
    pub duration: Duration,
    pub counters: BTreeMap<String, u64>,
}

/// Per input port, a digest.
pub(super) type Digests = Ports<Hex>;
/// Per collection port, each member episode's input digest.
/// (The inner map a [`Ports`] too: at 100k members a `BTreeMap` of them was 10.8 MB of
/// half-full nodes.)
pub(super) type Members = BTreeMap<String, Ports<Hex>>;

/// A ready episode as a consumer sees it: where it comes from and its content digest
/// (a raw file's, or the upstream output's). Enough for the cache key; the job's
/// `EpisodeInput` (paths, labels) is made from it only when the task runs.
#[derive(Clone, Copy)]
pub(super) struct EpRef {
    pub src: EpSrc,
    pub content: Digest,
}

/// An episode as seen from a consumer.
pub(super) enum EpArt {
    Ready(EpRef),
    Quarantined,
    Failed(String),
    Stale(String),
}

/// Tasks in stage order (a map stage's episodes consecutively) with their dependencies.
pub(super) struct Graph {
    pub tasks: Vec<Task>,
    /// Per stage, the index of its first task (`usize::MAX` when not selected).
    pub base: Vec<usize>,
    pub dependents: Dependents,
}

/// Per task, the tasks that read from it, all in one list (compressed rows: task `t`'s
/// are `list[start[t]..start[t + 1]]`) rather than a `Vec` per task.
pub(super) struct Dependents {
    start: Vec<usize>,
    list: Vec<usize>,
}

impl Dependents {
    pub fn of(&self, t: usize) -> &[usize] {
        &self.list[self.start[t]..self.start[t + 1]]
    }
}

/// How many tasks stage `s` has: one per episode for a map stage, else one.
pub(super) fn stage_len(plan: &Plan, s: usize) -> usize {
    let st = &plan.stages[s];
    if st.kind() == StageKind::Map {
        st.episodes.len()
    } else {
        1
    }
}

/// The task's name in the lock file: its episode, or the reduce marker.
pub(super) fn task_name_str<'a>(plan: &'a Plan, task: &Task) -> &'a str {
    match task.ep {
        Some(i) => &plan.stages[task.stage].episodes[i],
        None => REDUCE_TASK,
    }
}

impl Graph {
    pub fn build(plan: &Plan, selection: &[bool]) -> Graph {
        let mut base = vec![usize::MAX; plan.stages.len()];
        let total: usize = (0..plan.stages.len())
            .filter(|&s| selection[s])
            .map(|s| stage_len(plan, s))
            .sum();
        let mut tasks: Vec<Task> = Vec::with_capacity(total);
        for (s, st) in plan.stages.iter().enumerate() {
            if !selection[s] {
                continue;
            }
            base[s] = tasks.len();
            for i in 0..stage_len(plan, s) {
                tasks.push(Task {
                    stage: s,
                    ep: (st.kind() == StageKind::Map).then_some(i),
                    deps: 0,
                    released: false,
                    st: St::Pending,
                    key: None,
                    lock_hit: false,
                    inputs: Ports::new(),
                    members: BTreeMap::new(),
                    warnings: Box::default(),
                });
            }
        }
        // (upstream, downstream) pairs, then grouped by upstream.
        let mut edges: Vec<(usize, usize)> = Vec::with_capacity(tasks.len());
        for (t, task) in tasks.iter_mut().enumerate() {
            let (s, ep) = (task.stage, task.ep);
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
                            PortKind::Artifact | PortKind::Artifacts => deps.push(base[*stage]),
                            PortKind::Collection => {
                                deps.extend((0..stage_len(plan, *stage)).map(|j| base[*stage] + j))
                            }
                            PortKind::Episode => {}
                        }
                    }
                }
            }
            deps.sort_unstable();
            deps.dedup();
            task.deps = deps.len();
            edges.extend(deps.into_iter().map(|d| (d, t)));
        }
        // Stable by upstream: each task's dependents stay in the order they were found.
        edges.sort_by_key(|&(d, _)| d);
        let mut start = Vec::with_capacity(tasks.len() + 1);
        let mut e = 0;
        for t in 0..=tasks.len() {
            while e < edges.len() && edges[e].0 < t {
                e += 1;
            }
            start.push(e);
        }
        let list = edges.into_iter().map(|(_, t)| t).collect();
        Graph {
            tasks,
            base,
            dependents: Dependents { start, list },
        }
    }
}
