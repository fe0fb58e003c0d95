//! Why a task would run, in DVC's order: definition, parameters, inputs, outputs.

use hp_core::digest::Digest;

use crate::store::REDUCE_TASK;

use super::scheduler::Scheduler;
use super::task::{Digests, Members};

impl Scheduler<'_> {
    /// Why a task is stale, in DVC's order: definition, parameters, inputs, outputs.
    pub(super) fn stale_reason(
        &self,
        t: usize,
        name: &str,
        cur: Option<(&Digests, &Members)>,
        key: Option<&Digest>,
        upstream: Option<&str>,
    ) -> String {
        let st = &self.plan.stages[self.stage_of(t)];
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
        let Some(at) = self.tasks[t].old else {
            return if name == REDUCE_TASK {
                "never built".into()
            } else {
                format!("{episode}new episode")
            };
        };
        let prev_t = match self.old_lock.task(at) {
            Ok(p) => p,
            Err(e) => return format!("{episode}its entry in the lock index cannot be read: {e}"),
        };
        if let Some((inputs, members)) = cur {
            for (port, d) in inputs {
                if prev_t.inputs.get(port) == Some(d) {
                    continue;
                }
                if let (Some(now), Some(before)) = (members.get(port), prev_t.members.get(port)) {
                    let added: Vec<&String> =
                        now.keys().filter(|k| !before.contains_key(k)).collect();
                    let removed = before.keys().filter(|k| !now.contains_key(k)).count();
                    let changed: Vec<&String> = now
                        .iter()
                        .filter(|(k, v)| before.get(k).is_some_and(|b| b != *v))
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
        if key == Some(&prev_t.key.0) {
            return format!("{episode}output missing from the cache");
        }
        format!("{episode}cache key changed (schema or protocol version)")
    }
}
