//! The new lock file: this run's stages replaced, the others kept, removed stages gone.
//! Written as an index ([`crate::lockix`]) while walking the old one: neither lock is
//! held in memory.

use anyhow::{Context, Result};

use crate::hex::Hex;
use crate::lockix::{At, Entries, LockIndex, MembersRec, Writer, encode_head_inputs, encode_task};
use crate::plan::Plan;
use crate::ports::Ports;
use crate::store::{LockTask, StageDelta, TaskStatus, Touched, Touches, ViewDelta, ViewDigest};

use super::task::{St, Task, stage_len, task_name_str};

/// Written to `w` by moving out of the tasks, and copying the old index's bytes where an
/// entry or a stage is kept. Also says whether it differs from the old lock, so that a
/// no-op run need not write the JSON to find out.
pub(super) fn new_lock(
    plan: &Plan,
    selection: &[bool],
    binaries: &[Option<Result<String, String>>],
    base: &[usize],
    tasks: &mut [Task],
    old: &LockIndex,
    w: &mut Writer,
) -> Result<(bool, ViewDelta)> {
    let mut delta = ViewDelta::default();
    let mut changed = old.schema != hp_core::schema::LOCK;
    let w_path = w.path().display().to_string();
    let io = |e: std::io::Error| anyhow::anyhow!("writing {w_path}: {e}");
    // A fresh entry's record.
    let mut rec = Vec::new();
    // Stages of the old lock this one has (kept or replaced); the rest leave.
    let mut seen = 0usize;
    for (s, st) in plan.stages.iter().enumerate() {
        if !selection[s] && old.stages.contains_key(&st.name) {
            w.copy_stage(old, &st.name)
                .with_context(|| format!("keeping stage `{}` of the lock", st.name))?;
            seen += 1;
        }
    }
    for (s, st) in plan.stages.iter().enumerate() {
        if !selection[s] {
            continue;
        }
        let prev = old.stages.get(&st.name);
        seen += usize::from(prev.is_some());
        let same_def = prev.is_some_and(|p| {
            p.uses == st.desc.name && p.version == st.desc.version && p.params == st.key_params
        });
        let binary = match &binaries[s] {
            Some(Ok(d)) => d.clone(),
            Some(Err(e)) => anyhow::bail!("{e}"),
            None => anyhow::bail!("stage `{}`: its binary was not hashed", st.name),
        };
        changed |= !prev.is_some_and(|p| {
            p.uses == st.desc.name
                && p.version == st.desc.version
                && p.params == st.key_params
                && p.binary == binary
        });
        w.stage(
            &st.name,
            &st.desc.name,
            st.desc.version,
            &st.key_params,
            &binary,
        )
        .map_err(io)?;
        // The old entries and the tasks are both in name order (a map stage's episodes
        // are sorted; a reduce stage has one task), so they are walked side by side: no
        // lookup per task.
        let mut old_e = old.entries(&st.name);
        let rd =
            |e: std::io::Error| anyhow::anyhow!("reading the lock index of `{}`: {e}", st.name);
        // For `out/`: the old entries' view digest, and the tasks whose links change.
        let mut old_view = ViewDigest::new();
        let mut touched = Touches::default();
        let mut last: Option<&str> = None;
        let map = st.kind() == hp_core::StageKind::Map;
        for (i, task) in tasks[base[s]..base[s] + stage_len(plan, s)]
            .iter_mut()
            .enumerate()
        {
            let name = task_name_str(plan, s, map.then_some(i));
            if last.is_some_and(|l| l >= name) {
                anyhow::bail!("internal: the tasks of `{}` are not in name order", st.name);
            }
            last = Some(name);
            // Old entries before this name belong to episodes gone from the stage.
            while old_e.peek_name().map_err(rd)?.is_some_and(|k| k < name) {
                changed = true;
                gone(&mut old_e, &mut touched, &mut old_view).map_err(rd)?;
            }
            let prev_t: Option<(String, At)> = if old_e.peek_name().map_err(rd)? == Some(name) {
                old_e.next_entry().map_err(rd)?
            } else {
                None
            };
            let prev_head = match &prev_t {
                Some((k, at)) => {
                    let h = old.head(*at).map_err(rd)?;
                    old_view.add(k, h.status, &h.outputs);
                    Some(h)
                }
                None => None,
            };
            let resolved = matches!(task.st, St::Hit | St::Done(_) | St::Quarantined(_));
            // A fresh entry's members, as its run made them.
            let mut members_rec: Option<MembersRec> = None;
            let next = if task.lock_hit() && resolved {
                // The old entry itself: same name and key, so the same inputs; its
                // outputs are the ones served.
                if prev_t.is_none() {
                    anyhow::bail!("internal: lock entry of `{}/{name}` gone", st.name);
                }
                Next::Keep
            } else {
                let key = task.extra.as_ref().and_then(|e| e.key).map(Hex);
                members_rec = task.extra.as_mut().and_then(|e| e.take_members_rec());
                let key =
                    || key.with_context(|| format!("internal: `{}/{name}` has no key", st.name));
                match std::mem::replace(&mut task.st, St::Pending) {
                    St::Done(d) => Next::Fresh(LockTask {
                        key: key()?,
                        status: TaskStatus::Ok,
                        inputs: std::mem::take(&mut task.extra().inputs),
                        members: task.extra().take_members(),
                        outputs: d
                            .outputs
                            .to_ports(&st.desc.outputs)
                            .into_iter()
                            .map(|(p, d)| (p, Hex(d)))
                            .collect(),
                        reason: None,
                    }),
                    St::Quarantined(q) => Next::Fresh(LockTask {
                        key: key()?,
                        status: TaskStatus::Quarantined,
                        inputs: std::mem::take(&mut task.extra().inputs),
                        members: task.extra().take_members(),
                        outputs: Ports::new(),
                        reason: q.items.into_iter().next().map(|i| i.reason),
                    }),
                    // Quarantined upstream: no entry, so an old one leaves.
                    St::Skipped(k) if !k.upstream_failed => Next::Drop,
                    // Failed or blocked: keep what was built before, if the definition
                    // held (the old entry itself, unchanged).
                    _ if same_def => Next::Keep,
                    _ => Next::Drop,
                }
            };
            match (next, prev_t, prev_head) {
                (Next::Keep, Some((k, at)), _) => {
                    w.keep(&k, &mut old_e, at).map_err(io)?;
                }
                (Next::Keep | Next::Drop, None, _) => {}
                (Next::Drop, Some((k, _)), h) => {
                    changed = true;
                    if let Some(l) = h.as_ref().and_then(links) {
                        touched.push(Touched {
                            task: k,
                            ports: ports_of(l),
                            now: None,
                        });
                    }
                }
                // A fresh entry is compared with the old one of its name, as bytes: the
                // encoding is one-to-one (a reduce's old entry, 100k members at 100k
                // episodes, is not decoded for it).
                (Next::Fresh(f), prev_t, h) => {
                    rec.clear();
                    // The members as the run made them, after the rest of the record.
                    let tail = members_rec.take();
                    match &tail {
                        Some(_) => encode_head_inputs(&f, &mut rec).map_err(io)?,
                        None => encode_task(&f, &mut rec).map_err(io)?,
                    }
                    let parts: [&[u8]; 2] = [&rec, tail.as_ref().map_or(&[], |m| m.bytes())];
                    changed |= match &prev_t {
                        Some((_, at)) => !old.same_record(*at, &parts).map_err(rd)?,
                        None => true,
                    };
                    let was = h.as_ref().and_then(links);
                    let now =
                        (f.status == TaskStatus::Ok && !f.outputs.is_empty()).then_some(&f.outputs);
                    if was != now {
                        let mut ports: Vec<String> =
                            was.into_iter().chain(now).flat_map(ports_of).collect();
                        ports.sort();
                        ports.dedup();
                        touched.push(Touched {
                            task: name.to_string(),
                            ports,
                            now: now.cloned(),
                        });
                    }
                    w.raw_parts(name, &parts).map_err(io)?;
                }
            }
        }
        // Old entries after the last name: gone too.
        while old_e.peek_name().map_err(rd)?.is_some() {
            changed = true;
            gone(&mut old_e, &mut touched, &mut old_view).map_err(rd)?;
        }
        delta.stages.insert(
            st.name.clone(),
            StageDelta {
                old: old_view.finish(),
                touched,
            },
        );
    }
    // A stage gone from the manifest leaves the lock.
    changed |= seen != old.stages.len();
    Ok((changed, delta))
}

/// What a run chose for a task's lock entry.
enum Next {
    /// The old entry, as it is.
    Keep,
    Fresh(LockTask),
    /// None (an old one leaves).
    Drop,
}

/// The next old entry, whose task is gone: in the old view, and its links go.
fn gone(
    old: &mut Entries<'_>,
    touched: &mut Touches,
    view: &mut ViewDigest,
) -> std::io::Result<()> {
    let Some((k, at)) = old.next_entry()? else {
        return Ok(());
    };
    let h = old.head(at)?;
    view.add(&k, h.status, &h.outputs);
    if let Some(l) = links(&h) {
        touched.push(Touched {
            task: k,
            ports: ports_of(l),
            now: None,
        });
    }
    Ok(())
}

/// The ports a task's links are at.
fn ports_of(l: &Ports<Hex>) -> Vec<String> {
    l.iter().map(|(p, _)| p.clone()).collect()
}

/// The outputs an old entry links into `out/` (an `ok` task's).
fn links(t: &crate::lockix::Head) -> Option<&Ports<Hex>> {
    (t.status == TaskStatus::Ok && !t.outputs.is_empty()).then_some(&t.outputs)
}
