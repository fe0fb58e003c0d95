//! The new lock file: this run's stages replaced, the others kept, removed stages gone.

use anyhow::{Context, Result};

use crate::hex::Hex;
use crate::plan::Plan;
use crate::ports::Ports;
use crate::store::{LockFile, LockStage, LockTask, StageDelta, TaskStatus, ViewDelta, ViewDigest};

use super::task::{St, Task, stage_len, task_name_str};

/// Built by moving out of the tasks and the old lock (at 10k episodes, copies of these
/// maps were most of the orchestrator's memory). Also says whether it differs from the
/// old lock, so that a no-op run need not serialize it to find out.
pub(super) fn new_lock(
    plan: &Plan,
    selection: &[bool],
    binaries: &[Option<Result<String, String>>],
    base: &[usize],
    tasks: &mut [Task],
    old_lock: LockFile,
) -> Result<(LockFile, bool, ViewDelta)> {
    let mut lock = LockFile::default();
    let mut delta = ViewDelta::default();
    let mut changed = old_lock.schema != lock.schema;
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
        let prev = old_stages.remove(&st.name);
        let same_def = prev.as_ref().is_some_and(|p| {
            p.uses == st.desc.name && p.version == st.desc.version && p.params == st.key_params
        });
        let mut entry = LockStage {
            uses: st.desc.name.clone(),
            version: st.desc.version,
            params: st.key_params.clone(),
            binary: match &binaries[s] {
                Some(Ok(d)) => d.clone(),
                Some(Err(e)) => anyhow::bail!("{e}"),
                None => anyhow::bail!("stage `{}`: its binary was not hashed", st.name),
            },
            tasks: Ports::new(),
        };
        changed |= !prev.as_ref().is_some_and(|p| {
            p.uses == entry.uses
                && p.version == entry.version
                && p.params == entry.params
                && p.binary == entry.binary
        });
        // The old entries and the tasks are both in name order (a map stage's episodes
        // are sorted; a reduce stage has one task), so they are walked side by side: no
        // lookup per task, and the new map is built from sorted pairs.
        let mut old = prev
            .map(|p| p.tasks)
            .unwrap_or_default()
            .into_iter()
            .peekable();
        let mut kept: Vec<(String, LockTask)> = Vec::with_capacity(stage_len(plan, s));
        // For `out/`: the old entries' view digest, and the tasks whose links change.
        let mut old_view = ViewDigest::new();
        let mut touched: Vec<(String, Vec<String>)> = Vec::new();
        let mut last: Option<&str> = None;
        for task in &mut tasks[base[s]..base[s] + stage_len(plan, s)] {
            let name = task_name_str(plan, task);
            if last.is_some_and(|l| l >= name) {
                anyhow::bail!("internal: the tasks of `{}` are not in name order", st.name);
            }
            last = Some(name);
            // Old entries before this name belong to episodes gone from the stage.
            while let Some(e) = old.next_if(|(k, _)| k.as_str() < name) {
                changed = true;
                gone(e, &mut touched, &mut old_view);
            }
            let prev_t = old.next_if(|(k, _)| k == name);
            if let Some((k, o)) = &prev_t {
                old_view.add(k, o);
            }
            let resolved = matches!(task.st, St::Done { .. } | St::Quarantined { .. });
            let next = if task.lock_hit && resolved {
                // The old entry itself: same name and key, so the same inputs; its
                // outputs are the ones served.
                if prev_t.is_none() {
                    anyhow::bail!("internal: lock entry of `{}/{name}` gone", st.name);
                }
                Next::Keep
            } else {
                let key = task.key.map(Hex);
                let key =
                    || key.with_context(|| format!("internal: `{}/{name}` has no key", st.name));
                match std::mem::replace(&mut task.st, St::Pending) {
                    St::Done { outputs, .. } => Next::Fresh(LockTask {
                        key: key()?,
                        status: TaskStatus::Ok,
                        inputs: std::mem::take(&mut task.inputs),
                        members: std::mem::take(&mut task.members),
                        outputs: outputs.into_iter().map(|(p, d)| (p, Hex(d))).collect(),
                        reason: None,
                    }),
                    St::Quarantined { items, .. } => Next::Fresh(LockTask {
                        key: key()?,
                        status: TaskStatus::Quarantined,
                        inputs: std::mem::take(&mut task.inputs),
                        members: std::mem::take(&mut task.members),
                        outputs: Ports::new(),
                        reason: items.into_iter().next().map(|i| i.reason),
                    }),
                    // Quarantined upstream: no entry, so an old one leaves.
                    St::Skipped {
                        upstream_failed: false,
                        ..
                    } => Next::Drop,
                    // Failed or blocked: keep what was built before, if the definition
                    // held (the old entry itself, unchanged).
                    _ if same_def => Next::Keep,
                    _ => Next::Drop,
                }
            };
            match (next, prev_t) {
                (Next::Keep, Some(e)) => kept.push(e),
                (Next::Keep | Next::Drop, None) => {}
                (Next::Drop, Some((k, o))) => {
                    changed = true;
                    if let Some(l) = links(&o) {
                        touched.push((k, ports_of(l)));
                    }
                }
                // A fresh entry is compared with the old one of its name.
                (Next::Fresh(f), prev_t) => {
                    let old_t = prev_t.as_ref().map(|(_, o)| o);
                    changed |= old_t.is_none_or(|o| *o != f);
                    let (was, now) = (old_t.and_then(links), links(&f));
                    if was != now {
                        let mut ports: Vec<String> =
                            was.into_iter().chain(now).flat_map(ports_of).collect();
                        ports.sort();
                        ports.dedup();
                        touched.push((name.to_string(), ports));
                    }
                    kept.push((name.to_string(), f));
                }
            }
        }
        // Old entries after the last name: gone too.
        for e in old {
            changed = true;
            gone(e, &mut touched, &mut old_view);
        }
        entry.tasks = Ports::from_pairs(kept);
        delta.stages.insert(
            st.name.clone(),
            StageDelta {
                old: old_view.finish(),
                touched,
            },
        );
        lock.stages.insert(st.name.clone(), entry);
    }
    // A stage gone from the manifest leaves the lock.
    changed |= !old_stages.is_empty();
    Ok((lock, changed, delta))
}

/// What a run chose for a task's lock entry.
enum Next {
    /// The old entry, as it is.
    Keep,
    Fresh(LockTask),
    /// None (an old one leaves).
    Drop,
}

/// An old entry whose task is gone: in the old view, and its links go.
fn gone(
    (k, o): (String, LockTask),
    touched: &mut Vec<(String, Vec<String>)>,
    view: &mut ViewDigest,
) {
    view.add(&k, &o);
    if let Some(l) = links(&o) {
        touched.push((k, ports_of(l)));
    }
}

/// The ports a task's links are at.
fn ports_of(l: &Ports<Hex>) -> Vec<String> {
    l.iter().map(|(p, _)| p.clone()).collect()
}

/// The outputs a task links into `out/` (an `ok` task's).
fn links(t: &LockTask) -> Option<&Ports<Hex>> {
    (t.status == TaskStatus::Ok && !t.outputs.is_empty()).then_some(&t.outputs)
}
