//! The run report (`hp.run-report/1`) and the per-stage status `status` prints.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Serialize;

use hp_core::{QuarantineItem, StageKind};

use super::Mode;
use super::scheduler::Scheduler;
use super::task::{How, St, stage_len};

#[derive(Debug, Serialize)]
pub struct StageStatus {
    pub stage: String,
    pub fresh: bool,
    pub stale_tasks: usize,
    pub tasks: usize,
    pub quarantined: usize,
    pub reason: Option<String>,
    /// The stage binary differs from the one recorded in the lock file while its version
    /// did not change: outputs may be stale if its behaviour changed (`--force` reruns).
    pub binary_changed: bool,
}

#[derive(Debug, Default, Serialize)]
pub struct Counts {
    pub tasks: u64,
    pub ran: u64,
    pub cached: u64,
    pub quarantined: u64,
    pub skipped: u64,
    pub failed: u64,
    pub stale: u64,
}

#[derive(Debug, Serialize)]
pub struct StageSummary {
    pub stage: String,
    pub uses: String,
    pub kind: StageKind,
    #[serde(flatten)]
    pub counts: Counts,
    pub duration_s: f64,
    pub counters: BTreeMap<String, u64>,
    pub warnings: Vec<String>,
}

#[derive(Debug, Serialize)]
pub struct QuarantineEntry {
    pub stage: String,
    pub episode: Option<String>,
    #[serde(flatten)]
    pub item: QuarantineItem,
    pub cached: bool,
}

#[derive(Debug, Serialize)]
pub struct FailureEntry {
    pub stage: String,
    pub episode: Option<String>,
    pub message: String,
}

#[derive(Debug, Serialize)]
pub struct RunReport {
    pub schema: String,
    pub manifest: String,
    pub build: String,
    pub mode: String,
    pub status: String,
    pub exit_code: u8,
    pub duration_s: f64,
    pub did_work: bool,
    #[serde(flatten)]
    pub totals: Counts,
    pub stages: Vec<StageSummary>,
    pub quarantined: Vec<QuarantineEntry>,
    pub failures: Vec<FailureEntry>,
}

impl Scheduler<'_> {
    pub(super) fn counts(&self, s: usize) -> Counts {
        let mut c = Counts::default();
        let n = stage_len(self.plan, s);
        for t in self.base[s]..self.base[s] + n {
            c.tasks += 1;
            match &self.tasks[t].st {
                St::Hit => c.cached += 1,
                St::Done(d) => {
                    c.quarantined += d.set_aside().len() as u64;
                    match d.how {
                        How::Ran => c.ran += 1,
                        How::Cached => c.cached += 1,
                    }
                }
                St::Quarantined(q) => {
                    c.quarantined += 1;
                    match q.how {
                        How::Ran => c.ran += 1,
                        How::Cached => c.cached += 1,
                    }
                }
                St::Skipped(_) => c.skipped += 1,
                St::Failed(_) => {
                    c.failed += 1;
                    c.ran += 1;
                }
                St::Stale(_) => c.stale += 1,
                St::Pending => {}
            }
        }
        c
    }

    pub(super) fn report(&self, elapsed: Duration, selection: &[bool]) -> RunReport {
        let mut stages = Vec::new();
        let mut totals = Counts::default();
        let mut quarantined = Vec::new();
        let mut failures = Vec::new();
        // Raw inputs set aside before any stage ran.
        for (k, set) in self.plan.inputs.iter().enumerate() {
            for j in 0..set.episodes.len() {
                if let Err(reason) = &self.raw[k][j] {
                    quarantined.push(QuarantineEntry {
                        stage: format!("inputs.{}", set.name),
                        episode: Some(set.id(j).to_string()),
                        item: QuarantineItem {
                            item: set.id(j).to_string(),
                            file: Some(set.path(j).display().to_string()),
                            frame: None,
                            reason: reason.clone(),
                        },
                        cached: false,
                    });
                }
            }
        }
        for (s, st) in self.plan.stages.iter().enumerate() {
            if !selection[s] {
                continue;
            }
            let c = self.counts(s);
            let n = c.tasks as usize;
            let mut warnings = Vec::new();
            for t in self.base[s]..self.base[s] + n {
                let task = &self.tasks[t];
                warnings.extend(task.warnings().iter().cloned());
                let episode = self
                    .ep_of(t)
                    .map(|i| self.plan.ep_id(self.stage_of(t), i).to_string());
                match &task.st {
                    St::Done(d) => {
                        for item in d.set_aside() {
                            quarantined.push(QuarantineEntry {
                                stage: st.name.clone(),
                                episode: Some(item.item.clone()),
                                item: item.clone(),
                                cached: d.how == How::Cached,
                            });
                        }
                    }
                    St::Quarantined(q) => {
                        for item in &q.items {
                            quarantined.push(QuarantineEntry {
                                stage: st.name.clone(),
                                episode: episode.clone(),
                                item: item.clone(),
                                cached: q.how == How::Cached,
                            });
                        }
                    }
                    St::Failed(msg) => failures.push(FailureEntry {
                        stage: st.name.clone(),
                        episode,
                        message: msg.to_string(),
                    }),
                    _ => {}
                }
            }
            totals.tasks += c.tasks;
            totals.ran += c.ran;
            totals.cached += c.cached;
            totals.quarantined += c.quarantined;
            totals.skipped += c.skipped;
            totals.failed += c.failed;
            totals.stale += c.stale;
            stages.push(StageSummary {
                stage: st.name.clone(),
                uses: st.desc.name.clone(),
                kind: st.kind(),
                counts: c,
                duration_s: self.ran[s].duration.as_secs_f64(),
                counters: self.ran[s].counters.clone(),
                warnings,
            });
        }
        let fatal = self.plan.manifest.quarantine_fatal && !quarantined.is_empty();
        let (status, exit_code) = if !failures.is_empty() {
            ("failed", 2)
        } else if fatal {
            ("quarantined (fatal by manifest)", 1)
        } else if !quarantined.is_empty() {
            ("ok with quarantined items", 0)
        } else {
            ("ok", 0)
        };
        RunReport {
            schema: hp_core::schema::RUN_REPORT.to_string(),
            manifest: self.plan.manifest.source.file.display().to_string(),
            build: self.store.root.display().to_string(),
            mode: match self.opts.mode {
                Mode::Run => "run",
                Mode::Status => "status",
                Mode::DryRun => "dry-run",
            }
            .into(),
            status: status.into(),
            exit_code,
            duration_s: elapsed.as_secs_f64(),
            did_work: totals.ran > 0,
            totals,
            stages,
            quarantined,
            failures,
        }
    }

    pub(super) fn stage_status(
        &self,
        selection: &[bool],
        binaries: &[Option<Result<String, String>>],
    ) -> Vec<StageStatus> {
        let mut out = Vec::new();
        for (s, st) in self.plan.stages.iter().enumerate() {
            if !selection[s] {
                continue;
            }
            let c = self.counts(s);
            let n = c.tasks as usize;
            let reason = (self.base[s]..self.base[s] + n).find_map(|t| match &self.tasks[t].st {
                St::Stale(r) => Some(r.to_string()),
                _ => None,
            });
            let binary_changed = self.old_lock.stages.get(&st.name).is_some_and(|p| {
                p.version == st.desc.version
                    && matches!(&binaries[s], Some(Ok(d)) if *d != p.binary)
            });
            out.push(StageStatus {
                binary_changed,
                stage: st.name.clone(),
                fresh: c.stale == 0,
                stale_tasks: c.stale as usize,
                tasks: n,
                quarantined: c.quarantined as usize,
                reason,
            });
        }
        out
    }
}
