//! The new lock file: this run's stages replaced, the others kept, removed stages gone.

use std::collections::BTreeMap;

use anyhow::Result;

use crate::plan::Plan;
use crate::ports::Ports;
use crate::store::{LockFile, LockStage, LockTask, TaskStatus};

use super::task::{St, Task, stage_len, task_name};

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
) -> Result<(LockFile, bool)> {
    let mut lock = LockFile::default();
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
        let mut prev = old_stages.remove(&st.name);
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
            tasks: BTreeMap::new(),
        };
        let prev_len = prev.as_ref().map_or(0, |p| p.tasks.len());
        changed |= !prev.as_ref().is_some_and(|p| {
            p.uses == entry.uses
                && p.version == entry.version
                && p.params == entry.params
                && p.binary == entry.binary
        });
        for task in &mut tasks[base[s]..base[s] + stage_len(plan, s)] {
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
                // Failed or blocked: keep what was built before, if the definition held
                // (taken out of `prev`: it is the old entry itself, unchanged).
                _ => {
                    let kept = prev
                        .as_mut()
                        .filter(|_| same_def)
                        .and_then(|p| p.tasks.remove(&name));
                    if let Some(k) = kept {
                        entry.tasks.insert(name, k);
                    }
                    continue;
                }
            };
            if let Some(f) = fresh {
                // A fresh entry is compared with the old one of its name.
                changed |= prev
                    .as_ref()
                    .and_then(|p| p.tasks.get(&name))
                    .is_none_or(|old| *old != f);
                entry.tasks.insert(name, f);
            }
        }
        // The same names in the same number: every task is the one it was.
        changed |= entry.tasks.len() != prev_len;
        lock.stages.insert(st.name.clone(), entry);
    }
    // A stage gone from the manifest leaves the lock.
    changed |= !old_stages.is_empty();
    Ok((lock, changed))
}
