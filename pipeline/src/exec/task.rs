//! Tasks, their states and the dependency graph.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Serialize;

use hp_core::digest::Digest;
use hp_core::{PortKind, PortSpec, QuarantineItem, StageKind};

use crate::hex::Hex;
use crate::lockix::At;
use crate::plan::{EpSrc, Plan, Src};
use crate::ports::Ports;
use crate::store::REDUCE_TASK;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub(super) enum How {
    Ran,
    Cached,
}

/// A task's state. Held for every task, so it is one word and a tag (a test holds it to
/// 16 bytes; it was 56 with a done task's outputs inline): what a state has is boxed,
/// and a map task served by its old lock entry, most tasks of a rebuild, has nothing.
/// (Messages are `Box<String>`, a thin pointer: a `Box<str>` is two words, and made the
/// state 24 bytes.)
#[derive(Debug)]
#[allow(clippy::box_collection)]
pub(super) enum St {
    Pending,
    /// A map task served by its old lock entry, whose outputs are all in the store: the
    /// outputs are that entry's, read again from the lock index ([`Task::old`]) where a
    /// consumer needs them.
    Hit,
    Done(Box<Done>),
    Quarantined(Box<Quarantined>),
    /// Not run because an input was quarantined (`quarantine`) or failed.
    Skipped(Box<Skipped>),
    Failed(Box<String>),
    /// Status and dry-run: would run, for this reason.
    Stale(Box<String>),
}

/// One per task of a first build: 56 bytes (what was set aside behind a thin pointer:
/// a `Vec` inline made it 72, the next size of allocation up).
#[derive(Debug)]
#[allow(clippy::box_collection)]
pub(super) struct Done {
    pub outputs: Outs,
    pub how: How,
    /// Items a reduce task set aside while succeeding (an export quarantines the
    /// episodes it cannot hold and writes the rest): in the run report beside the
    /// quarantined tasks.
    set_aside: Option<Box<Vec<QuarantineItem>>>,
}

impl Done {
    pub fn set_aside(&self) -> &[QuarantineItem] {
        self.set_aside.as_deref().map_or(&[], |v| v.as_slice())
    }
}

#[derive(Debug)]
pub(super) struct Quarantined {
    pub items: Vec<QuarantineItem>,
    pub how: How,
}

#[derive(Debug)]
pub(super) struct Skipped {
    pub reason: String,
    /// `false`: an input was quarantined; `true`: an upstream task failed or produced
    /// nothing.
    pub upstream_failed: bool,
}

impl St {
    pub fn done(outputs: Outs, how: How, set_aside: Vec<QuarantineItem>) -> St {
        St::Done(Box::new(Done {
            outputs,
            how,
            set_aside: (!set_aside.is_empty()).then(|| Box::new(set_aside)),
        }))
    }

    pub fn quarantined(items: Vec<QuarantineItem>, how: How) -> St {
        St::Quarantined(Box::new(Quarantined { items, how }))
    }

    pub fn skipped(reason: String, upstream_failed: bool) -> St {
        St::Skipped(Box::new(Skipped {
            reason,
            upstream_failed,
        }))
    }

    pub fn failed(msg: String) -> St {
        St::Failed(Box::new(msg))
    }

    pub fn stale(reason: String) -> St {
        St::Stale(Box::new(reason))
    }
}

/// One is held for every episode of every stage, so it is kept small (a test holds it
/// to 40 bytes, its place in the old lock included; it was 192, and a map of outputs
/// beside it): its stage and episode are where it is in the list ([`Layout`]), its state
/// is one word ([`St`]), and what only a task that missed the old lock has (its key
/// among them) is boxed apart ([`Extra`]).
pub(super) struct Task {
    /// Unresolved tasks this one reads from (the low 30 bits), and two flags: see
    /// [`Task::released`] and [`Task::lock_hit`].
    deps: u32,
    pub st: St,
    pub extra: Option<Box<Extra>>,
    /// The place of its entry of the same name in the old lock, if it has one.
    pub old: Option<At>,
}

/// A task's key, inputs, members and warnings: for the new lock's entry and the report,
/// held only by tasks that were not served from their old lock entry (whose key is the
/// entry's, and needed no more once it matched).
/// What most have none of (a reduce's members, a process's warnings) is boxed apart
/// again: one is held per task of a first build (72 bytes; 104 with them inline).
#[derive(Default)]
pub(super) struct Extra {
    pub key: Option<Digest>,
    pub inputs: Digests,
    rare: Option<Box<Rare>>,
}

#[derive(Default)]
struct Rare {
    members: Members,
    /// A run's members, as the new lock's record holds them (a map of them was twice
    /// the bytes); `members` is then empty.
    members_rec: Option<crate::lockix::MembersRec>,
    /// The warnings its process gave. Times and counters are summed per stage as
    /// results arrive ([`StageRan`]).
    warnings: Box<[String]>,
}

static NO_MEMBERS: Members = BTreeMap::new();

impl Extra {
    pub fn members(&self) -> &Members {
        self.rare.as_ref().map_or(&NO_MEMBERS, |r| &r.members)
    }

    pub fn set_members(&mut self, members: Members) {
        if !members.is_empty() || self.rare.is_some() {
            self.rare.get_or_insert_default().members = members;
        }
    }

    pub fn set_members_rec(&mut self, rec: crate::lockix::MembersRec) {
        self.rare.get_or_insert_default().members_rec = Some(rec);
    }

    pub fn take_members_rec(&mut self) -> Option<crate::lockix::MembersRec> {
        self.rare.as_mut().and_then(|r| r.members_rec.take())
    }

    pub fn take_members(&mut self) -> Members {
        self.rare
            .as_mut()
            .map(|r| std::mem::take(&mut r.members))
            .unwrap_or_default()
    }

    pub fn set_warnings(&mut self, warnings: Vec<String>) {
        if !warnings.is_empty() {
            self.rare.get_or_insert_default().warnings = warnings.into_boxed_slice();
        }
    }
}

const RELEASED: u32 = 1 << 31;
const LOCK_HIT: u32 = 1 << 30;
/// The most tasks one task can read from.
const MAX_DEPS: u32 = LOCK_HIT - 1;

impl Task {
    /// Unresolved tasks this one reads from.
    pub fn deps(&self) -> u32 {
        self.deps & MAX_DEPS
    }

    /// One of them is resolved; how many are left.
    pub fn dep_resolved(&mut self) -> u32 {
        if self.deps() > 0 {
            self.deps -= 1;
        }
        self.deps()
    }

    /// Whether its dependents ([`Graph::dependents`]) have been told it is resolved;
    /// set by asking.
    pub fn release(&mut self) -> bool {
        let was = self.deps & RELEASED != 0;
        self.deps |= RELEASED;
        was
    }

    /// Resolved from the old lock's entry of the same name and key: the new lock keeps
    /// that entry as it is (its inputs are the ones the key was made from), so it has no
    /// [`Extra`].
    pub fn lock_hit(&self) -> bool {
        self.deps & LOCK_HIT != 0
    }

    pub fn set_lock_hit(&mut self, hit: bool) {
        if hit {
            self.deps |= LOCK_HIT;
        } else {
            self.deps &= !LOCK_HIT;
        }
    }

    pub fn extra(&mut self) -> &mut Extra {
        self.extra.get_or_insert_default()
    }

    pub fn warnings(&self) -> &[String] {
        self.extra
            .as_ref()
            .and_then(|e| e.rare.as_ref())
            .map_or(&[], |r| &r.warnings)
    }
}

/// A resolved task's outputs: per output port, by its place in the stage's description
/// (`desc.outputs`), a digest. Most stages have one output, held inline: a map of names
/// per task was a vector and a string each (~13 MB at 100k episodes).
#[derive(Clone, Debug)]
pub(super) enum Outs {
    One((u16, Digest)),
    Many(Box<[(u16, Digest)]>),
}

impl Outs {
    /// From outputs by name; `None` where a name is not one of `ports`.
    pub fn from_named<'a>(
        ports: &[PortSpec],
        named: impl IntoIterator<Item = (&'a str, Digest)>,
    ) -> Option<Outs> {
        let mut v: Vec<(u16, Digest)> = Vec::new();
        for (name, d) in named {
            let i = ports.iter().position(|p| p.name == name)?;
            v.push((u16::try_from(i).ok()?, d));
        }
        Some(match v.as_slice() {
            [one] => Outs::One(*one),
            _ => Outs::Many(v.into_boxed_slice()),
        })
    }

    fn pairs(&self) -> &[(u16, Digest)] {
        match self {
            Outs::One(p) => std::slice::from_ref(p),
            Outs::Many(v) => v,
        }
    }

    pub fn digests(&self) -> impl Iterator<Item = Digest> + '_ {
        self.pairs().iter().map(|(_, d)| *d)
    }

    /// The digest at the port named `name`.
    pub fn get(&self, ports: &[PortSpec], name: &str) -> Option<Digest> {
        let i = ports.iter().position(|p| p.name == name)?;
        self.pairs()
            .iter()
            .find(|(j, _)| usize::from(*j) == i)
            .map(|(_, d)| *d)
    }

    /// By port name again (the lock's form).
    pub fn to_ports(&self, ports: &[PortSpec]) -> Ports<Digest> {
        self.pairs()
            .iter()
            .filter_map(|(i, d)| Some((ports.get(usize::from(*i))?.name.clone(), *d)))
            .collect()
    }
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
    pub layout: Layout,
    pub dependents: Dependents,
}

/// Per task, the tasks that read from it, all in one list (compressed rows: task `t`'s
/// are `list[start[t]..start[t + 1]]`) rather than a `Vec` per task.
pub(super) struct Dependents {
    start: Vec<u32>,
    list: Vec<u32>,
}

impl Dependents {
    pub fn of(&self, t: usize) -> impl Iterator<Item = usize> + '_ {
        self.list[self.start[t] as usize..self.start[t + 1] as usize]
            .iter()
            .map(|&d| d as usize)
    }
}

/// How many tasks stage `s` has: one per episode for a map stage, else one.
pub(super) fn stage_len(plan: &Plan, s: usize) -> usize {
    if plan.stages[s].kind() == StageKind::Map {
        plan.ep_len(s)
    } else {
        1
    }
}

/// The name in the lock file of stage `s`'s task `ep`: its episode, or the reduce
/// marker.
pub(super) fn task_name_str(plan: &Plan, s: usize, ep: Option<usize>) -> &str {
    match ep {
        Some(i) => plan.ep_id(s, i),
        None => REDUCE_TASK,
    }
}

/// Where each selected stage's tasks begin in the list, so that a task needs to hold
/// neither its stage nor its episode.
pub(super) struct Layout {
    /// (first task, stage, whether a map stage), in task order.
    starts: Vec<(usize, usize, bool)>,
}

impl Layout {
    /// The stage of task `t`.
    pub fn stage(&self, t: usize) -> usize {
        let i = self.starts.partition_point(|&(first, _, _)| first <= t);
        self.starts[i.saturating_sub(1)].1
    }

    /// The episode of task `t` in its stage (map tasks).
    pub fn ep(&self, t: usize) -> Option<usize> {
        let i = self.starts.partition_point(|&(first, _, _)| first <= t);
        let (first, _, map) = self.starts[i.saturating_sub(1)];
        map.then_some(t - first)
    }
}

/// The tasks stage `s`'s task `ep` reads from, sorted, each once.
fn deps_of(plan: &Plan, base: &[usize], s: usize, ep: Option<usize>, deps: &mut Vec<usize>) {
    deps.clear();
    let st = &plan.stages[s];
    if let Some(i) = ep
        && let EpSrc::Stage { stage, index } = plan.ep_src(s, i)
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
}

impl Graph {
    pub fn build(plan: &Plan, selection: &[bool]) -> Result<Graph, String> {
        let mut base = vec![usize::MAX; plan.stages.len()];
        let total: usize = (0..plan.stages.len())
            .filter(|&s| selection[s])
            .map(|s| stage_len(plan, s))
            .sum();
        if u32::try_from(total).is_err() {
            return Err(format!("{total} tasks: more than 2^32 - 1"));
        }
        let mut tasks: Vec<Task> = Vec::with_capacity(total);
        let mut starts = Vec::new();
        for (s, st) in plan.stages.iter().enumerate() {
            if !selection[s] {
                continue;
            }
            base[s] = tasks.len();
            starts.push((tasks.len(), s, st.kind() == StageKind::Map));
            let n = stage_len(plan, s);
            for _ in 0..n {
                tasks.push(Task {
                    deps: 0,
                    st: St::Pending,
                    extra: None,
                    old: None,
                });
            }
        }
        // Dependents as compressed rows, in two passes over the tasks (count, then
        // fill) rather than through a list of (upstream, downstream) pairs sorted by
        // upstream: that list was 16 bytes an edge, 3.2 MB at 100k episodes, at the
        // orchestrator's peak.
        let mut count = vec![0u32; tasks.len() + 1];
        let mut deps = Vec::new();
        let mut edges = 0usize;
        let layout = Layout { starts };
        for (t, task) in tasks.iter_mut().enumerate() {
            let s = layout.stage(t);
            deps_of(plan, &base, s, layout.ep(t), &mut deps);
            task.deps = u32::try_from(deps.len())
                .ok()
                .filter(|&n| n <= MAX_DEPS)
                .ok_or_else(|| {
                    format!(
                        "a task of `{}` reads from more than 2^30 - 1 tasks",
                        plan.stages[s].name
                    )
                })?;
            edges += deps.len();
            for &d in &deps {
                count[d] += 1;
            }
        }
        if u32::try_from(edges).is_err() {
            return Err(format!("{edges} dependencies: more than 2^32 - 1"));
        }
        // `start[t]`: where task `t`'s dependents begin (both fit in `u32`: checked).
        let mut start = Vec::with_capacity(tasks.len() + 1);
        let mut at = 0u32;
        for c in &count {
            start.push(at);
            at += c;
        }
        drop(count);
        let mut fill: Vec<u32> = start.clone();
        let mut list = vec![0u32; edges];
        for t in 0..tasks.len() {
            deps_of(plan, &base, layout.stage(t), layout.ep(t), &mut deps);
            for &d in &deps {
                list[fill[d] as usize] = t as u32;
                fill[d] += 1;
            }
        }
        drop(fill);
        Ok(Graph {
            tasks,
            base,
            layout,
            dependents: Dependents { start, list },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A task is held per episode per stage: 200k of them at 100k episodes.
    #[test]
    fn a_task_stays_small() {
        assert_eq!(std::mem::size_of::<Option<crate::lockix::At>>(), 12);
        // And a raw episode per episode.
        assert!(std::mem::size_of::<crate::plan::RawEpisode>() <= 32);
        // And one of these per task that ran.
        assert!(std::mem::size_of::<Extra>() <= 72);
        assert!(std::mem::size_of::<Done>() <= 56);
        assert!(
            std::mem::size_of::<Task>() <= 40,
            "{}",
            std::mem::size_of::<Task>()
        );
        assert!(
            std::mem::size_of::<St>() <= 16,
            "{}",
            std::mem::size_of::<St>()
        );
    }
}
