//! Tasks, their states and the dependency graph.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Serialize;

use hp_core::digest::Digest;
use hp_core::{EpisodeInput, PortKind, QuarantineItem, StageKind};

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
    pub dependents: Vec<usize>,
    pub st: St,
    pub key: Option<Digest>,
    pub inputs: Digests,
    pub members: Members,
    pub counters: BTreeMap<String, u64>,
    pub warnings: Vec<String>,
    pub duration: Duration,
}

/// Per input port, a digest (hex).
pub(super) type Digests = Ports<String>;
/// Per collection port, each member episode's input digest (hex).
pub(super) type Members = BTreeMap<String, BTreeMap<String, String>>;

/// An episode as seen from a consumer.
pub(super) enum EpArt {
    Ready(Box<EpisodeInput>),
    Quarantined,
    Failed(String),
    Stale(String),
}

/// Tasks in stage order (a map stage's episodes consecutively) with their dependencies.
pub(super) struct Graph {
    pub tasks: Vec<Task>,
    /// Per stage, the index of its first task (`usize::MAX` when not selected).
    pub base: Vec<usize>,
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
pub(super) fn task_name(plan: &Plan, task: &Task) -> String {
    match task.ep {
        Some(i) => plan.stages[task.stage].episodes[i].clone(),
        None => REDUCE_TASK.to_string(),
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
            tasks[t].deps = deps.len();
            for d in deps {
                tasks[d].dependents.push(t);
            }
        }
        Graph { tasks, base }
    }
}
