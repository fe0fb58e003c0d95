//! The new lock file: this run's stages replaced, the others kept, removed stages gone.

use std::collections::BTreeMap;

use anyhow::Result;

use crate::plan::Plan;
use crate::ports::Ports;
use crate::store::{LockFile, LockStage, LockTask, TaskStatus};

use super::task::{St, Task, stage_len, task_name};

/// Built by moving out of the tasks and the old lock (at 10k episodes, copies of these
/// maps were most of the orchestrator's memory).
pub(super) fn new_lock(
    plan: &Plan,
    selection: &[bool],
    binaries: &[Option<Result<String, String>>],
    base: &[usize],
    tasks: &mut [Task],
    old_lock: LockFile,
) -> Result<LockFile> {
    let mut lock = LockFile::default();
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
    Ok(lock)
}
