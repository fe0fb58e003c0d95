//! One stage process: its job and members files, the child itself, the check that it
//! wrote only where it may, and the commit of its outputs with a run record.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use hp_core::digest::Digest;
use hp_core::{EpisodeInput, Job, QuarantineItem, StageReport};

use hp_manifest::SlurmResources;

use super::slurm::{self, SlurmRun};
use crate::ports::Ports;
use crate::store::{RunRecord, Store, TaskStatus};

pub(super) struct WorkItem {
    pub task: usize,
    /// CPU threads a stage may use (its share of the cores at `--jobs`).
    pub threads: usize,
    pub key: Digest,
    pub binary: PathBuf,
    pub job: Job,
    /// The members of each collection input, written beside the job file.
    pub members: Vec<(PathBuf, Vec<EpisodeInput>)>,
    pub tmp: PathBuf,
    pub log_name: PathBuf,
    /// Where the job runs: a local child process (`None`), or a Slurm job with the
    /// stage's resources.
    pub slurm: Option<(SlurmResources, Arc<SlurmRun>)>,
}

/// How a stage process ended.
pub(super) enum Exit {
    Code(i32),
    /// Killed by a signal, cancelled, timed out, …: said in words.
    Other(String),
}

pub(super) struct Executed {
    pub status: TaskStatus,
    pub outputs: Ports<Digest>,
    pub report: StageReport,
}

pub(super) struct WorkResult {
    pub task: usize,
    pub result: Result<Executed, String>,
    pub duration: Duration,
}

/// Run one job in a child process and commit its outputs (worker thread).
pub(super) fn run_one(store: &Store, item: WorkItem) -> Result<Executed, String> {
    let r = run_one_inner(store, &item);
    let _ = fs::remove_dir_all(&item.tmp);
    r
}

fn run_one_inner(store: &Store, item: &WorkItem) -> Result<Executed, String> {
    let log_path = item.tmp.join("stderr.log");
    let status = match &item.slurm {
        None => spawn(item, &write_work_files(item)?, &log_path)?,
        Some((res, cfg)) => {
            let job_path = if slurm::claim(item, cfg)? {
                item.tmp.join("job.json")
            } else {
                write_work_files(item)?
            };
            slurm::run(item, res, cfg, &job_path, &log_path)?
        }
    };
    let stderr = fs::read_to_string(&log_path).unwrap_or_default();
    let tail = tail_lines(&stderr, 8);
    // Logs of quarantined and failed tasks are kept under `logs/`.
    let keep_log = || {
        let path = store.root.join("logs").join(&item.log_name);
        if let Some(p) = path.parent() {
            let _ = fs::create_dir_all(p);
        }
        let _ = fs::write(&path, &stderr);
        path
    };
    check_writes(item)?;

    match status {
        Exit::Code(0) => {
            let report = StageReport::read(&item.job.report)
                .map_err(|e| format!("exited 0 but its report is unusable: {e}"))?;
            let episode = item.job.episode.as_deref();
            let quarantined =
                episode.is_some_and(|id| report.quarantined.iter().any(|q| q.item == id));
            let mut outputs = Ports::new();
            for (port, dir) in &item.job.outputs {
                let d = store.commit_dir(dir).map_err(|e| format!("{e:#}"))?;
                outputs.insert(port.clone(), d);
            }
            let status = if quarantined {
                keep_log();
                outputs.clear();
                TaskStatus::Quarantined
            } else {
                TaskStatus::Ok
            };
            record(store, item, status, outputs, report)
        }
        Exit::Code(1) => {
            let mut report = StageReport::read(&item.job.report).unwrap_or_default();
            if report.quarantined.is_empty() {
                report.quarantined.push(QuarantineItem {
                    item: item
                        .job
                        .episode
                        .clone()
                        .unwrap_or_else(|| item.job.instance.clone()),
                    file: None,
                    frame: None,
                    reason: if tail.is_empty() {
                        "the stage rejected its input (exit 1) without a reason".into()
                    } else {
                        tail.clone()
                    },
                });
            }
            keep_log();
            record(store, item, TaskStatus::Quarantined, Ports::new(), report)
        }
        exit => {
            let log = keep_log();
            Err(format!(
                "{} {} (log: {}){}{}{}",
                item.binary
                    .file_name()
                    .unwrap_or_default()
                    .to_string_lossy(),
                match exit {
                    Exit::Code(c) => format!("exited with code {c}"),
                    Exit::Other(how) => how,
                },
                log.display(),
                if tail.is_empty() { "" } else { ": " },
                tail,
                disk_full(&item.tmp).unwrap_or_default()
            ))
        }
    }
}

/// Whether the build's filesystem is full, probed by writing 64 KiB into the task's work
/// folder: a stage that ran out of space usually cannot say so (its stderr is a file on
/// the same disk), so the failure names the cause here.
fn disk_full(tmp: &Path) -> Option<String> {
    let probe = tmp.join(".space-probe");
    let r = fs::write(&probe, vec![0u8; 64 << 10]);
    let _ = fs::remove_file(&probe);
    match r {
        Err(e) if e.kind() == std::io::ErrorKind::StorageFull => Some(format!(
            "; the build's filesystem is full (writing {}: {e}): free space and rerun — nothing of this task was committed",
            probe.display()
        )),
        _ => None,
    }
}

/// The output folders, the members files and `job.json` in the task's work folder.
fn write_work_files(item: &WorkItem) -> Result<PathBuf, String> {
    let tmp = &item.tmp;
    let io = |e: std::io::Error| format!("{}: {e}", tmp.display());
    for dir in item.job.outputs.values() {
        fs::create_dir_all(dir).map_err(io)?;
    }
    for (path, list) in &item.members {
        hp_core::stage::write_members(path, list).map_err(io)?;
    }
    if let Some(s) = &item.job.scratch {
        fs::create_dir_all(s).map_err(|e| format!("{}: {e}", s.display()))?;
    }
    let job_path = tmp.join("job.json");
    fs::write(
        &job_path,
        serde_json::to_vec_pretty(&item.job).map_err(|e| e.to_string())?,
    )
    .map_err(io)?;
    Ok(job_path)
}

/// Run `<stage> run --job job.json` with stderr to `log_path` and wait for it.
fn spawn(
    item: &WorkItem,
    job_path: &std::path::Path,
    log_path: &std::path::Path,
) -> Result<Exit, String> {
    let log = fs::File::create(log_path).map_err(|e| format!("{}: {e}", log_path.display()))?;
    let mut cmd = Command::new(&item.binary);
    cmd.arg("run")
        .arg("--job")
        .arg(job_path)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log);
    // Thread pools (rayon, candle) take their size from here unless the user set it.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        cmd.env("RAYON_NUM_THREADS", item.threads.to_string());
    }
    let status = cmd
        .status()
        .map_err(|e| format!("cannot start {}: {e}", item.binary.display()))?;
    Ok(match status.code() {
        Some(c) => Exit::Code(c),
        None => Exit::Other("was killed by a signal".into()),
    })
}

/// A stage writes only under its output folders (and its report).
fn check_writes(item: &WorkItem) -> Result<(), String> {
    let tmp = &item.tmp;
    let allowed = [
        "job.json",
        "stderr.log",
        "report.json",
        "out",
        slurm::STATE_FILE,
    ];
    if let Ok(entries) = fs::read_dir(tmp) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            let members = item
                .members
                .iter()
                .any(|(p, _)| p.file_name() == Some(e.file_name().as_os_str()));
            if !allowed.contains(&n.as_str()) && !members {
                return Err(format!(
                    "stage wrote `{n}` outside its output folders (in {})",
                    tmp.display()
                ));
            }
        }
    }
    if let Ok(entries) = fs::read_dir(tmp.join("out")) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            if !item.job.outputs.contains_key(&n) {
                return Err(format!("stage wrote `out/{n}`, which is no output port"));
            }
        }
    }
    Ok(())
}

/// The run record of a finished task (`ok` or quarantined), then its result.
fn record(
    store: &Store,
    item: &WorkItem,
    status: TaskStatus,
    outputs: Ports<Digest>,
    report: StageReport,
) -> Result<Executed, String> {
    let rec = RunRecord {
        schema: hp_core::schema::RUN_RECORD.to_string(),
        key: item.key.to_hex(),
        stage: item.job.stage.clone(),
        version: item.job.version,
        status,
        outputs: outputs
            .iter()
            .map(|(p, d)| (p.clone(), d.to_hex()))
            .collect(),
        quarantined: report.quarantined.clone(),
        counters: report.counters.clone(),
        warnings: report.warnings.clone(),
    };
    store.write_run_record(&rec).map_err(|e| format!("{e:#}"))?;
    // Committed: what a resumable stage saved on the way is no longer needed.
    if let Some(s) = &item.job.scratch {
        let _ = fs::remove_dir_all(s);
    }
    Ok(Executed {
        status,
        outputs,
        report,
    })
}

fn tail_lines(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].join(" | ")
}
