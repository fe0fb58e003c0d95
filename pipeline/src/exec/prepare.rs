//! A ready task: gather its inputs, compute its cache key, look it up, and either
//! resolve it (hit, skip, status) or hand back the job to execute.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;

use hp_core::digest::{Digest, KeyBuilder};
use hp_core::{EpisodeInput, Job, JobInput, Labels, PortKind, QuarantineItem, StageKind};

use crate::hex::Hex;
use crate::plan::{EpSrc, PortPlan, Src};
use crate::ports::Ports;
use crate::store::TaskStatus;

use super::Mode;
use super::child::WorkItem;
use super::scheduler::Scheduler;
use super::task::{Digests, EpArt, EpRef, How, Members, Outs, St, task_name_str};

/// A collection's members file beside the job: `<port>.members.jsonl`.
const MEMBERS_SUFFIX: &str = ".members.jsonl";

/// What the input ports of a task resolved to so far. The key needs digests only, so
/// the job's inputs for episodes and collections are made ([`Scheduler::job_inputs`])
/// only when the task runs or is shown: a no-op run at 100k episodes made 300k
/// `EpisodeInput`s (paths, labels) just to drop them.
struct Gathered {
    key: KeyBuilder,
    /// Job inputs of the artifact ports, and of episodes still pending upstream.
    inputs: BTreeMap<String, JobInput>,
    digests: Digests,
    /// Per episode port: the ready episode.
    episodes: Vec<(String, EpRef)>,
    /// Per collection port: its ready episodes in id order. Their input digests are
    /// made again where needed ([`Scheduler::members`]): on a lock hit nothing needs
    /// them, and at 100k members a copy beside the list was 8.8 MB.
    collections: Vec<(String, Coll)>,
    /// Per collection port: its members file (relative) and the episodes in id order
    /// (moved here by [`Scheduler::job_inputs`]; written out by [`Scheduler::stage_members`]).
    lists: Vec<(PathBuf, Coll)>,
    /// The first upstream stage that is stale (status and dry-run).
    stale_upstream: Option<String>,
}

/// A collection's ready episodes, in id order.
enum Coll {
    /// Every ready episode of the port's one source, walked again where needed (all of
    /// them are resolved by then, so each walk gives the same list): a list of them was
    /// 56 bytes a member, 5.6 MB at 100k.
    Of { src: Src, count: u64 },
    /// Several sources' episodes, merged and sorted.
    Listed(Vec<EpRef>),
}

/// Why a task cannot run: an input was quarantined (`upstream_failed = false`) or an
/// upstream task failed or produced nothing.
struct Skip {
    reason: String,
    upstream_failed: bool,
}

impl Scheduler<'_> {
    /// Decide what to do with a ready task: resolve it now (cache hit, skip, status) or
    /// hand back a work item to execute.
    pub(super) fn prepare(&mut self, t: usize) -> Result<Option<WorkItem>> {
        let s = self.stage_of(t);
        let ep = self.ep_of(t);
        let st = &self.plan.stages[s];
        // Borrowed from the plan (not from `self`): no allocation per task.
        let plan = self.plan;
        let name = task_name_str(plan, s, ep);

        let mut key = KeyBuilder::new("hp-task-key/1");
        key.str(&st.desc.name)
            .u64(u64::from(st.desc.version))
            .str(if st.kind() == StageKind::Map {
                "map"
            } else {
                "reduce"
            })
            .str(&self.key_params_json[s])
            .str(name);
        let mut g = Gathered {
            key,
            inputs: BTreeMap::new(),
            digests: Ports::new(),
            episodes: Vec::new(),
            collections: Vec::new(),
            lists: Vec::new(),
            stale_upstream: None,
        };
        for port in &st.inputs {
            g.key.str(&port.name).str(&port.schema);
            let gathered = match port.kind {
                PortKind::Episode => {
                    let i = ep.expect("map tasks have an episode");
                    self.gather_episode(s, i, port, &mut g)
                }
                PortKind::Collection => self.gather_collection(port, &mut g),
                PortKind::Artifact => self.gather_artifact(port, &mut g),
                PortKind::Artifacts => self.gather_artifacts(port, &mut g),
            };
            if let Err(skip) = gathered {
                self.tasks[t].st = St::skipped(skip.reason, skip.upstream_failed);
                return Ok(None);
            }
        }
        let mut outs: Vec<_> = st.desc.outputs.iter().collect();
        outs.sort_by(|a, b| a.name.cmp(&b.name));
        for o in &outs {
            g.key.str(&o.name).str(&o.schema);
        }
        let key = g.key.finish();

        if let Some(up) = g.stale_upstream.take() {
            let reason = self.stale_reason(t, name, None, None, Some(&up));
            if self.opts.mode == Mode::DryRun {
                let inputs = self.job_inputs(&mut g);
                self.dry_job(t, &key, inputs, Some(&reason), false)?;
            }
            self.tasks[t].st = St::stale(reason);
            return Ok(None);
        }
        if !self.opts.force
            && let Some((st_hit, lock_hit)) = self.lookup(t, &key)?
        {
            self.tasks[t].st = st_hit;
            self.tasks[t].set_lock_hit(lock_hit);
            if !lock_hit {
                self.keep_members(t, &g)?;
                let extra = self.tasks[t].extra();
                extra.key = Some(key);
                g.digests.shrink_to_fit();
                extra.inputs = g.digests;
            }
            return Ok(None);
        }
        self.keep_members(t, &g)?;
        let extra = self.tasks[t].extra();
        extra.key = Some(key);
        g.digests.shrink_to_fit();
        extra.inputs = std::mem::take(&mut g.digests);
        if self.opts.mode != Mode::Run {
            let reason = if self.opts.force {
                "forced (--force)".to_string()
            } else {
                let extra = self.tasks[t].extra.as_deref();
                let none = (Ports::new(), Members::new());
                let (inputs, members) =
                    extra.map_or((&none.0, &none.1), |e| (&e.inputs, e.members()));
                self.stale_reason(t, name, Some((inputs, members)), Some(&key), None)
            };
            if self.opts.mode == Mode::DryRun {
                let inputs = self.job_inputs(&mut g);
                self.dry_job(t, &key, inputs, Some(&reason), true)?;
            }
            self.tasks[t].st = St::stale(reason);
            return Ok(None);
        }
        let inputs = self.job_inputs(&mut g);
        // Slurm work folders are named by the key alone, so a rerun after a killed
        // orchestrator finds its jobs there.
        let (tmp, pooled) = match &self.opts.slurm {
            None => self.store.work_dir_for(&key),
            Some(_) => (self.store.slurm_dir().join(key.to_hex()), false),
        };
        let job = self.job(t, &key, inputs, &tmp);
        let members = match self.stage_members(&key, &tmp, std::mem::take(&mut g.lists)) {
            Ok(m) => m,
            Err(e) => {
                self.tasks[t].st = St::failed(e);
                if pooled {
                    // Untouched: back to the pool, not left in `.hp/tmp`.
                    self.store.recycle_work_dir(&tmp, true);
                }
                return Ok(None);
            }
        };
        let st = &self.plan.stages[s];
        let slurm = self.opts.slurm.as_ref().map(|cfg| {
            let res = self
                .plan
                .manifest
                .stages
                .iter()
                .find(|d| d.name.value == st.name)
                .map_or_else(
                    || self.plan.manifest.slurm.defaults.clone(),
                    |d| d.slurm.clone(),
                );
            (res, std::sync::Arc::clone(cfg))
        });
        let log_name = match ep {
            Some(i) => PathBuf::from(&st.name).join(format!("{}.log", self.plan.ep_id(s, i))),
            None => PathBuf::from(format!("{}.log", st.name)),
        };
        let cores = super::cores();
        let threads = match &slurm {
            Some((res, _)) => res.cpus.unwrap_or(1).max(1) as usize,
            None => (cores / self.opts.jobs.max(1)).max(1),
        };
        Ok(Some(WorkItem {
            threads,
            slurm,
            task: t,
            key,
            binary: st.binary.clone(),
            job,
            members,
            tmp,
            log_name,
            clean: Default::default(),
            pooled,
        }))
    }

    /// The episode of map task (`s`, `i`) on its episode port.
    fn gather_episode(
        &self,
        s: usize,
        i: usize,
        port: &PortPlan,
        g: &mut Gathered,
    ) -> Result<(), Skip> {
        let art = match self.plan.ep_src(s, i) {
            EpSrc::Raw { input, index } => self.raw_art(input, index),
            EpSrc::Stage { stage, index } => {
                let p = self.episode_port_source(s, stage);
                self.stage_art(stage, index, &p)
            }
        };
        match art {
            EpArt::Ready(r) => {
                let d = self.ep_digest(&r);
                g.key.digest(&d);
                g.digests.insert(port.name.clone(), Hex(d));
                g.episodes.push((port.name.clone(), r));
            }
            EpArt::Quarantined => {
                return Err(Skip {
                    reason: "its input episode was quarantined upstream".into(),
                    upstream_failed: false,
                });
            }
            EpArt::Failed(why) => {
                return Err(Skip {
                    reason: why,
                    upstream_failed: true,
                });
            }
            EpArt::Stale(up) => {
                g.stale_upstream.get_or_insert(up.clone());
                g.inputs.insert(
                    port.name.clone(),
                    JobInput::Episode {
                        episode: pending_episode(self.plan.ep_id(s, i), &up),
                    },
                );
            }
        }
        Ok(())
    }

    /// The ready episodes of a collection, in id order.
    fn coll_members<'s>(&'s self, c: &'s Coll) -> Box<dyn Iterator<Item = EpRef> + 's> {
        match c {
            Coll::Listed(list) => Box::new(list.iter().copied()),
            Coll::Of { src, .. } => self.source_members(src),
        }
    }

    /// The ready episodes of one source, in id order.
    fn source_members<'s>(&'s self, src: &'s Src) -> Box<dyn Iterator<Item = EpRef> + 's> {
        let ready = |a: EpArt| match a {
            EpArt::Ready(r) => Some(r),
            _ => None,
        };
        match src {
            Src::Input(k) => Box::new(
                (0..self.plan.inputs[*k].episodes.len())
                    .filter_map(move |j| ready(self.raw_art(*k, j))),
            ),
            Src::Stage { stage, port } => Box::new(
                (0..self.plan.ep_len(*stage))
                    .filter_map(move |j| ready(self.stage_art(*stage, j, port))),
            ),
        }
    }

    /// Every ready episode of a collection port's sources, in id order; quarantined
    /// ones are left out, a failed one blocks the task.
    fn gather_collection(&self, port: &PortPlan, g: &mut Gathered) -> Result<(), Skip> {
        let mut set = KeyBuilder::new("hp-collection/1");
        let coll = match port.sources.as_slice() {
            // One source: its ready episodes are counted (the count goes first in the
            // digest), then walked for their digests (and again where needed). The
            // count does not read a lock hit's outputs; if the walk finds one of them
            // unreadable or without the port, the list is made as for several sources,
            // which blocks the task with the reason.
            [one] => {
                let mut count = 0u64;
                self.classify(one, g, true, |_| count += 1)?;
                set.u64(count);
                let mut walked = 0u64;
                for r in self.source_members(one) {
                    walked += 1;
                    set.digest(&self.ep_digest(&r));
                }
                if walked == count {
                    Some(Coll::Of {
                        src: one.clone(),
                        count,
                    })
                } else {
                    set = KeyBuilder::new("hp-collection/1");
                    None
                }
            }
            _ => None,
        };
        let coll = match coll {
            Some(c) => c,
            None => {
                let mut list: Vec<EpRef> = Vec::new();
                for src in &port.sources {
                    self.classify(src, g, false, |r| list.push(r))?;
                }
                // Stable: each source's episodes are already in id order.
                if !list.is_sorted_by(|a, b| self.ep_id(a) <= self.ep_id(b)) {
                    list.sort_by(|a, b| self.ep_id(a).cmp(self.ep_id(b)));
                }
                set.u64(list.len() as u64);
                for r in &list {
                    set.digest(&self.ep_digest(r));
                }
                Coll::Listed(list)
            }
        };
        let sd = set.finish();
        g.key.digest(&sd);
        g.digests.insert(port.name.clone(), Hex(sd));
        g.collections.push((port.name.clone(), coll));
        Ok(())
    }

    /// Each ready episode of `src` to `ready`, in id order; a failed one blocks the
    /// task, a stale one marks it stale. With `unread`, a lock hit counts as ready
    /// without its outputs being read (its `EpRef` is then not a real one).
    fn classify(
        &self,
        src: &Src,
        g: &mut Gathered,
        unread: bool,
        mut ready: impl FnMut(EpRef),
    ) -> Result<(), Skip> {
        let mut blocked: Option<String> = None;
        let n = match src {
            Src::Input(k) => self.plan.inputs[*k].episodes.len(),
            Src::Stage { stage, .. } => self.plan.ep_len(*stage),
        };
        for j in 0..n {
            let art = match src {
                Src::Input(k) => self.raw_art(*k, j),
                Src::Stage { stage, port } => {
                    let t = self.base[*stage] + j;
                    if unread && matches!(self.tasks[t].st, St::Hit) {
                        EpArt::Ready(EpRef {
                            src: EpSrc::Stage {
                                stage: *stage,
                                index: j,
                            },
                            content: Digest([0; 32]),
                        })
                    } else {
                        self.stage_art(*stage, j, port)
                    }
                }
            };
            match art {
                EpArt::Ready(r) => ready(r),
                EpArt::Quarantined => {}
                EpArt::Failed(why) => {
                    blocked.get_or_insert(why);
                }
                EpArt::Stale(up) => {
                    g.stale_upstream.get_or_insert(up);
                }
            }
        }
        match blocked {
            Some(why) => Err(Skip {
                reason: format!("blocked: {why}"),
                upstream_failed: true,
            }),
            None => Ok(()),
        }
    }

    /// Keep the collections' members for the task's new lock entry: in a run, as that
    /// record's bytes; for `status` and `--dry-run`, whose reasons compare them with the
    /// old entry's, as a map.
    fn keep_members(&mut self, t: usize, g: &Gathered) -> Result<()> {
        if g.collections.is_empty() {
            return Ok(());
        }
        if self.opts.mode != Mode::Run {
            let members = self.members(g);
            self.tasks[t].extra().set_members(members);
            return Ok(());
        }
        let mut ports: Vec<&(String, Coll)> = g.collections.iter().collect();
        ports.sort_by(|a, b| a.0.cmp(&b.0));
        let count = |c: &Coll| match c {
            Coll::Of { count, .. } => *count as usize,
            Coll::Listed(l) => l.len(),
        };
        // The record's size first (its ids walked once more), so that it is made in
        // one allocation of its own size.
        let ids: usize = ports
            .iter()
            .flat_map(|(_, c)| self.coll_members(c))
            .map(|r| self.ep_id(&r).len())
            .sum();
        let size =
            crate::lockix::MembersRec::size(ports.iter().map(|(p, c)| (p.as_str(), count(c))), ids);
        let mut rec = crate::lockix::MembersRec::with_capacity(g.collections.len(), size)?;
        for (port, c) in ports {
            rec.port(port, count(c))?;
            for r in self.coll_members(c) {
                rec.member(self.ep_id(&r), &Hex(self.ep_digest(&r)))?;
            }
        }
        debug_assert_eq!(rec.bytes().len(), size, "a members record of its own size");
        self.tasks[t].extra().set_members_rec(rec);
        Ok(())
    }

    /// Per collection port, each member's input digest by episode id (the lock's
    /// `members`).
    fn members(&self, g: &Gathered) -> Members {
        g.collections
            .iter()
            .map(|(port, c)| {
                let m = self
                    .coll_members(c)
                    .map(|r| (self.ep_id(&r).to_string(), Hex(self.ep_digest(&r))))
                    .collect();
                (port.clone(), m)
            })
            .collect()
    }

    /// Write each collection's members file now, one episode at a time, where the work
    /// folder can take it ([`super::child::WorkItem::members`]): a reduce over 100k
    /// episodes held them all as job inputs (paths, labels, digests), ~50 MB, until its
    /// process started.
    fn stage_members(
        &self,
        key: &Digest,
        tmp: &Path,
        lists: Vec<(PathBuf, Coll)>,
    ) -> Result<Vec<(PathBuf, PathBuf)>, String> {
        let mut out = Vec::new();
        for (file, list) in lists {
            let staged = self.store.staged_path(key);
            let written = hp_core::stage::write_members(
                &staged,
                self.coll_members(&list).map(|r| self.episode_input(&r)),
            );
            if let Err(e) = written {
                let msg = format!("writing {}: {e}", staged.display());
                for s in out.iter().map(|(_, s)| s).chain([&staged]) {
                    let _ = std::fs::remove_file(s);
                }
                return Err(msg);
            }
            out.push((tmp.join(file), staged));
        }
        Ok(out)
    }

    /// The job's inputs: the artifact ports' and pending ones as gathered, the ready
    /// episodes and collections made now (the collections' lists into `g.lists`).
    fn job_inputs(&self, g: &mut Gathered) -> BTreeMap<String, JobInput> {
        let mut inputs = std::mem::take(&mut g.inputs);
        for (port, r) in g.episodes.drain(..) {
            let episode = self.episode_input(&r);
            inputs.insert(port, JobInput::Episode { episode });
        }
        for (port, list) in g.collections.drain(..) {
            // Relative here; `job` places it in the task's work folder.
            let file = PathBuf::from(format!("{port}{MEMBERS_SUFFIX}"));
            inputs.insert(
                port,
                JobInput::Collection {
                    count: match &list {
                        Coll::Of { count, .. } => *count,
                        Coll::Listed(l) => l.len() as u64,
                    },
                    members: file.clone(),
                },
            );
            g.lists.push((file, list));
        }
        inputs
    }

    /// The artifacts of every source of an `artifacts` port, in the manifest's order; the
    /// key (and the recorded input digest) covers their names and digests in that order.
    fn gather_artifacts(&self, port: &PortPlan, g: &mut Gathered) -> Result<(), Skip> {
        let mut items = Vec::new();
        let mut set = KeyBuilder::new("hp-artifacts/1");
        set.u64(port.sources.len() as u64);
        for src in &port.sources {
            let Src::Stage { stage, port: p } = src else {
                unreachable!("validated: artifacts come from reduce stages")
            };
            let upname = self.plan.stages[*stage].name.clone();
            let source = format!("{upname}.{p}");
            let t = self.base[*stage];
            // (An artifact's reduce task holds its outputs: reading them cannot fail.)
            let done = self.output(t, p).ok().flatten();
            let (path, digest) = match (&self.tasks[t].st, done) {
                (St::Done(_), Some(d)) => {
                    set.str(&source).digest(&d);
                    (self.store.object_path(&d), d.to_hex())
                }
                (St::Stale(_), _) => {
                    g.stale_upstream.get_or_insert(upname.clone());
                    set.str(&source).str("pending");
                    (
                        PathBuf::from(format!("<pending: {source}>")),
                        "pending".to_string(),
                    )
                }
                _ => {
                    return Err(Skip {
                        reason: format!("blocked: `{upname}` produced no `{p}`"),
                        upstream_failed: true,
                    });
                }
            };
            items.push(hp_core::ArtifactItem {
                source,
                path,
                digest,
                params: self.plan.stages[*stage].matrix.clone(),
            });
        }
        let d = set.finish();
        g.key.digest(&d);
        g.digests.insert(port.name.clone(), Hex(d));
        g.inputs
            .insert(port.name.clone(), JobInput::Artifacts { items });
        Ok(())
    }

    /// The artifact a reduce stage produced on the port's one source.
    fn gather_artifact(&self, port: &PortPlan, g: &mut Gathered) -> Result<(), Skip> {
        let Src::Stage { stage, port: p } = &port.sources[0] else {
            unreachable!("validated: artifacts come from reduce stages")
        };
        let t = self.base[*stage];
        let done = self.output(t, p).ok().flatten();
        match (&self.tasks[t].st, done) {
            (St::Done(_), Some(d)) => {
                g.key.digest(&d);
                g.digests.insert(port.name.clone(), Hex(d));
                g.inputs.insert(
                    port.name.clone(),
                    JobInput::Artifact {
                        path: self.store.object_path(&d),
                        digest: d.to_hex(),
                    },
                );
                Ok(())
            }
            (St::Stale(_), _) => {
                let upname = self.plan.stages[*stage].name.clone();
                g.stale_upstream.get_or_insert(upname.clone());
                g.inputs.insert(
                    port.name.clone(),
                    JobInput::Artifact {
                        path: PathBuf::from(format!("<pending: {upname}.{p}>")),
                        digest: "pending".into(),
                    },
                );
                Ok(())
            }
            _ => Err(Skip {
                reason: format!(
                    "blocked: `{}` produced no `{p}`",
                    self.plan.stages[*stage].name
                ),
                upstream_failed: true,
            }),
        }
    }

    fn job(&self, t: usize, key: &Digest, inputs: BTreeMap<String, JobInput>, tmp: &Path) -> Job {
        let st = &self.plan.stages[self.stage_of(t)];
        Job {
            schema: hp_core::schema::JOB.to_string(),
            stage: st.desc.name.clone(),
            version: st.desc.version,
            instance: st.name.clone(),
            kind: st.kind(),
            key: key.to_hex(),
            episode: self
                .ep_of(t)
                .map(|i| self.plan.ep_id(self.stage_of(t), i).to_string()),
            params: st.params.clone(),
            inputs: inputs
                .into_iter()
                .map(|(port, input)| match input {
                    JobInput::Collection { count, members } => (
                        port,
                        JobInput::Collection {
                            count,
                            members: tmp.join(members),
                        },
                    ),
                    other => (port, other),
                })
                .collect(),
            outputs: st
                .desc
                .outputs
                .iter()
                .map(|o| (o.name.clone(), tmp.join("out").join(&o.name)))
                .collect(),
            report: tmp.join("report.json"),
            scratch: st.desc.resumable.then(|| self.store.scratch_dir(key)),
        }
    }

    fn dry_job(
        &mut self,
        t: usize,
        key: &Digest,
        inputs: BTreeMap<String, JobInput>,
        reason: Option<&str>,
        key_known: bool,
    ) -> Result<()> {
        if self.opts.mode != Mode::DryRun {
            return Ok(());
        }
        let tmp = self
            .store
            .hp()
            .join("tmp")
            .join(format!("{}-dry", &key.to_hex()[..16]));
        let mut job = self.job(t, key, inputs, &tmp);
        if !key_known {
            job.key = "pending (depends on upstream outputs)".into();
        }
        self.dry_jobs.push(format!(
            "# job {} — would run: {}\n{}",
            self.describe_task(t),
            reason.unwrap_or("stale"),
            serde_json::to_string_pretty(&job)?
        ));
        Ok(())
    }

    /// What a cached reduce task set aside (its run record's items); map tasks set
    /// nothing aside (an item of their own episode makes them quarantined), so their
    /// cache hits read no record.
    fn set_aside(&self, s: usize, key: &Digest) -> Vec<QuarantineItem> {
        if self.plan.stages[s].kind() != StageKind::Reduce {
            return Vec::new();
        }
        self.store
            .read_run_record(key)
            .map(|r| r.quarantined)
            .unwrap_or_default()
    }

    /// A cache hit: the lock file's entry for this task (`true`), then the run cache.
    fn lookup(&self, t: usize, key: &Digest) -> Result<Option<(St, bool)>> {
        let s = self.stage_of(t);
        let prev = match self.tasks[t].old {
            Some(at) => Some(self.old_lock.head(at).map_err(|e| {
                anyhow::anyhow!(
                    "reading the lock index of `{}`: {e}",
                    self.plan.stages[s].name
                )
            })?),
            None => None,
        };
        Ok(self.lookup_in(s, prev.filter(|p| p.key == *key), key))
    }

    /// [`Self::lookup`] with the task's old entry, when its key is this one.
    fn lookup_in(
        &self,
        s: usize,
        prev: Option<crate::lockix::Head>,
        key: &Digest,
    ) -> Option<(St, bool)> {
        if let Some(prev) = prev {
            match prev.status {
                TaskStatus::Ok => {
                    if let Some(outputs) = self.committed_listed(s, &prev.outputs) {
                        // A map task's outputs stay in the old lock (it sets nothing
                        // aside); a reduce task's are held, for the tasks that read them.
                        let done = if self.plan.stages[s].kind() == StageKind::Map {
                            St::Hit
                        } else {
                            St::done(outputs, How::Cached, self.set_aside(s, key))
                        };
                        return Some((done, true));
                    }
                }
                TaskStatus::Quarantined => {
                    if let Some(r) = self.store.read_run_record(key) {
                        let quarantined = St::quarantined(r.quarantined, How::Cached);
                        return Some((quarantined, true));
                    }
                }
            }
        }
        let r = self.store.read_run_record(key)?;
        let st = match r.status {
            TaskStatus::Ok => self.committed(s, &r.outputs).map(|outputs| {
                let set_aside = if self.plan.stages[s].kind() == StageKind::Reduce {
                    r.quarantined
                } else {
                    Vec::new()
                };
                St::done(outputs, How::Cached, set_aside)
            }),
            TaskStatus::Quarantined => Some(St::quarantined(r.quarantined, How::Cached)),
        };
        st.map(|st| (st, false))
    }

    /// The old lock's outputs (hex digests) of a task, if every one of them is in the
    /// store as listed before the run ([`Store::missing_objects`]); `run --verify`
    /// checks each one as [`Self::committed`] does.
    /// (Stage `s`'s; `None` too where one is not a port of the stage.)
    fn committed_listed(&self, s: usize, outputs: &Ports<Hex>) -> Option<Outs> {
        let ports = &self.plan.stages[s].desc.outputs;
        let outs = Outs::from_named(ports, outputs.iter().map(|(p, d)| (p.as_str(), d.0)))?;
        if self.opts.verify && self.opts.mode == Mode::Run {
            return self.checked(&outs).then_some(outs);
        }
        if outs.digests().any(|d| self.missing.contains(&d)) {
            return None;
        }
        Some(outs)
    }

    /// Recorded outputs (hex digests) of stage `s`, if every one of them is in the store.
    fn committed(&self, s: usize, outputs: &Ports<String>) -> Option<Outs> {
        let parsed: Option<Vec<(&str, Digest)>> = outputs
            .iter()
            .map(|(p, d)| Some((p.as_str(), Digest::from_hex(d)?)))
            .collect();
        let outs = Outs::from_named(&self.plan.stages[s].desc.outputs, parsed?)?;
        self.checked(&outs).then_some(outs)
    }

    /// Whether every one of these outputs is in the store (and, with `run --verify`,
    /// still has its digest; a damaged one is set aside).
    fn checked(&self, outs: &Outs) -> bool {
        if !outs.digests().all(|d| self.store.has_object(&d)) {
            return false;
        }
        if self.opts.verify && self.opts.mode == Mode::Run {
            for d in outs.digests() {
                let d = &d;
                let problem = match self.store.check_object(d) {
                    Ok(None) => continue,
                    Ok(Some(now)) => format!("its bytes hash to {now}"),
                    Err(e) => format!("unreadable: {e}"),
                };
                // Not served: set aside, and the task runs again.
                match self.store.set_aside(d) {
                    Ok(to) => tracing::warn!(
                        "object {} is damaged ({problem}): set aside in {}, rebuilding",
                        d.to_hex(),
                        to.display()
                    ),
                    Err(e) => {
                        // The rebuilt output must not find the damaged one in its place.
                        let gone = std::fs::remove_dir_all(self.store.object_path(d));
                        tracing::warn!(
                            "object {} is damaged ({problem}) and could not be set aside ({e:#}; removed: {}); rebuilding",
                            d.to_hex(),
                            gone.is_ok()
                        )
                    }
                }
                return false;
            }
        }
        true
    }
}

fn pending_episode(id: &str, upstream: &str) -> EpisodeInput {
    EpisodeInput {
        id: id.to_string(),
        path: PathBuf::from(format!("<pending: output of `{upstream}`>")),
        companions: BTreeMap::new(),
        labels: Labels::default(),
        digest: "pending".into(),
    }
}
