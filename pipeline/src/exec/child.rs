//! One stage process: its job and members files, the child itself, the check that it
//! wrote only where it may, and the commit of its outputs with a run record.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use hp_core::digest::Digest;
use hp_core::{Job, QuarantineItem, StageReport};

use hp_manifest::SlurmResources;

use super::slurm::{self, SlurmRun};
use crate::ports::Ports;
use crate::store::{RunRecord, Store, TaskStatus};

pub(super) struct WorkItem {
    pub task: usize,
    /// CPU threads a stage may use (its share of the cores at `--jobs`; all of them for a
    /// process that runs alone).
    pub threads: usize,
    pub key: Digest,
    pub binary: PathBuf,
    pub job: Job,
    /// The members file of each collection input: where it goes beside the job file,
    /// and where the planner wrote it (moved in by [`write_work_files`]).
    pub members: Vec<(PathBuf, PathBuf)>,
    pub tmp: PathBuf,
    pub log_name: PathBuf,
    /// Where the job runs: a local child process (`None`), or a Slurm job with the
    /// stage's resources.
    pub slurm: Option<(SlurmResources, Arc<SlurmRun>)>,
    /// Set where the work folder was left holding only an empty `out/` (the stage wrote
    /// nothing beside its output folders, and every one was committed): it is pooled
    /// without being listed again.
    pub clean: AtomicBool,
    /// The work folder is a finished task's, emptied ([`Store::work_dir_for`]).
    pub pooled: bool,
}

/// How a stage process ended.
pub(super) enum Exit {
    Code(i32),
    /// A local child ended by this signal.
    Signal(i32),
    /// Cancelled, timed out, a Slurm job's end, …: said in words.
    Other(String),
}

impl Exit {
    fn how(&self) -> String {
        match self {
            Exit::Code(c) => format!("exited with code {c}"),
            Exit::Signal(s) => match crash_name(*s) {
                Some(name) => format!("crashed ({name})"),
                None => format!("was killed by signal {s}"),
            },
            Exit::Other(how) => how.clone(),
        }
    }
}

/// The signals a process raises on itself when it crashes (a fault in native code such
/// as the HDF5 C library, `abort()`, an allocation that failed), by name. SIGKILL and
/// SIGTERM are not among them: they come from outside (a person, the OOM killer, a
/// cancelled job), say nothing about the input, and leave the task failed.
fn crash_name(sig: i32) -> Option<&'static str> {
    use signal_hook::consts as c;
    Some(match sig {
        c::SIGSEGV => "SIGSEGV",
        c::SIGBUS => "SIGBUS",
        c::SIGABRT => "SIGABRT",
        c::SIGFPE => "SIGFPE",
        c::SIGILL => "SIGILL",
        _ => return None,
    })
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
    done_with_work_dir(store, &item);
    drop_staged(&item);
    r
}

/// A local task's work folder is emptied for the next task's; a Slurm one (kept across
/// runs by its key until committed) is removed.
fn done_with_work_dir(store: &Store, item: &WorkItem) {
    match item.slurm {
        None => store.recycle_work_dir(&item.tmp, item.clean.load(Ordering::Relaxed)),
        Some(_) => {
            let _ = fs::remove_dir_all(&item.tmp);
        }
    }
}

/// Members files the planner wrote that were not moved into a work folder (a Slurm
/// task reattached to its job, or one that failed before).
fn drop_staged(item: &WorkItem) {
    for (_, staged) in &item.members {
        let _ = fs::remove_file(staged);
    }
}

fn run_one_inner(store: &Store, item: &WorkItem) -> Result<Executed, String> {
    let log_path = item.tmp.join("stderr.log");
    let with_disk = |e: String| format!("{e}{}", disk_full(&item.tmp, &e).unwrap_or_default());
    let (status, stderr) = match &item.slurm {
        None => spawn(
            item,
            &write_work_files(store, item).map_err(with_disk)?,
            &log_path,
        )
        .map_err(with_disk)?,
        Some((res, cfg)) => {
            let job_path = if slurm::claim(item, cfg)? {
                item.tmp.join("job.json")
            } else {
                write_work_files(store, item)?
            };
            let exit = slurm::run(item, res, cfg, &job_path, &log_path)?;
            (exit, fs::read_to_string(&log_path).unwrap_or_default())
        }
    };
    let tail = tail_lines(&stderr, 8);
    finish(store, item, status, &stderr, tail, None)
}

/// Run a batch of one map stage's jobs in one child process (`run --batch`), then check
/// and commit each job's outputs by its own outcome, as [`run_one`] does for one. A job
/// the process did not finish (it crashed or was killed) fails; the others keep theirs.
pub(super) fn run_batch(
    store: &Store,
    items: Vec<WorkItem>,
) -> Vec<(usize, Result<Executed, String>)> {
    let first = &items[0];
    let dir = store.tmp_dir(&first.key);
    let r = match &first.slurm {
        None => run_batch_inner(&dir, store, &items),
        Some((res, cfg)) => run_batch_slurm(store, &items, res, cfg),
    };
    let _ = fs::remove_dir_all(&dir);
    for item in &items {
        done_with_work_dir(store, item);
        drop_staged(item);
    }
    r
}

fn run_batch_inner(
    dir: &Path,
    store: &Store,
    items: &[WorkItem],
) -> Vec<(usize, Result<Executed, String>)> {
    let mut out: Vec<(usize, Result<Executed, String>)> = Vec::new();
    // The jobs go inline in the batch file: no job file, and no report file back.
    let mut ready: Vec<&WorkItem> = Vec::new();
    for item in items {
        match make_work_dir(store, item) {
            Ok(()) => ready.push(item),
            Err(e) => out.push((
                item.task,
                Err(format!(
                    "{e}{}",
                    disk_full(&item.tmp, &e).unwrap_or_default()
                )),
            )),
        }
    }
    let fail_all = |ready: &[&WorkItem], out: &mut Vec<_>, msg: String| {
        let msg = format!("{msg}{}", disk_full(dir, &msg).unwrap_or_default());
        for item in ready {
            out.push((item.task, Err(msg.clone())));
        }
    };
    if ready.is_empty() {
        return out;
    }
    let results = dir.join("results.jsonl");
    let batch = hp_core::JobBatch {
        schema: hp_core::schema::JOB_BATCH.to_string(),
        jobs: ready
            .iter()
            .map(|item| hp_core::BatchJob::Inline(Box::new(item.job.clone())))
            .collect(),
        results: results.clone(),
    };
    let log_path = dir.join("stderr.log");
    let batch_path = dir.join("batch.json");
    let spawned = fs::create_dir_all(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))
        .and_then(|()| serde_json::to_vec_pretty(&batch).map_err(|e| e.to_string()))
        .and_then(|b| fs::write(&batch_path, b).map_err(|e| format!("{}: {e}", dir.display())))
        .and_then(|()| spawn_cmd(ready[0], &["run", "--batch"], &batch_path, &log_path));
    let (exit, stderr) = match spawned {
        Ok(e) => e,
        Err(e) => {
            fail_all(&ready, &mut out, e);
            return out;
        }
    };
    // Each finished job's outcome, by its index in the batch.
    let mut outcome: Vec<Option<hp_core::BatchResult>> = vec![None; ready.len()];
    for line in fs::read_to_string(&results).unwrap_or_default().lines() {
        if let Ok(r) = serde_json::from_str::<hp_core::BatchResult>(line)
            && r.item < outcome.len()
        {
            let i = r.item;
            outcome[i] = Some(r);
        }
    }
    let how = exit.how();
    // A batch that crashed on its own (not one killed from outside) runs the episodes it
    // did not finish again, each alone in its own process: the one whose input crashes
    // the stage is found and quarantined by itself, and the others are built.
    let crashed = matches!(exit, Exit::Signal(s) if crash_name(s).is_some());
    for (item, r) in ready.iter().zip(outcome) {
        let res = match r {
            Some(r) => {
                let tail = r.message.clone().unwrap_or_else(|| tail_lines(&stderr, 8));
                let exit = Exit::Code(i32::from(r.exit));
                finish(store, item, exit, &stderr, tail, r.report)
            }
            None if crashed => run_alone(store, item),
            None => finish(
                store,
                item,
                Exit::Other(format!(
                    "{how} before this episode of its batch of {} finished",
                    batch.jobs.len()
                )),
                &stderr,
                tail_lines(&stderr, 8),
                None,
            ),
        };
        out.push((item.task, res));
    }
    out
}

/// A batch on the cluster: each task's work files (or those a killed run left, with the
/// batch job it was in), the batch jobs (`slurm::run_batch`), then each task committed
/// by its own result as locally.
fn run_batch_slurm(
    store: &Store,
    items: &[WorkItem],
    res: &SlurmResources,
    cfg: &SlurmRun,
) -> Vec<(usize, Result<Executed, String>)> {
    let mut out = Vec::new();
    let mut ready: Vec<(&WorkItem, PathBuf)> = Vec::new();
    for item in items {
        let job = match slurm::claim(item, cfg) {
            Ok(true) => Ok(item.tmp.join("job.json")),
            Ok(false) => write_work_files(store, item),
            Err(e) => Err(e),
        };
        match job {
            Ok(p) => ready.push((item, p)),
            Err(e) => out.push((item.task, Err(e))),
        }
    }
    if ready.is_empty() {
        return out;
    }
    let done = match slurm::run_batch(&ready, res, cfg) {
        Ok(d) => d,
        Err(e) => {
            for (item, _) in &ready {
                out.push((item.task, Err(e.clone())));
            }
            return out;
        }
    };
    let n = ready.len();
    for ((item, _), r) in ready.iter().zip(done.results) {
        let res = match r {
            Some(r) => {
                let tail = r
                    .message
                    .clone()
                    .unwrap_or_else(|| tail_lines(&done.log, 8));
                let exit = Exit::Code(i32::from(r.exit));
                finish(store, item, exit, &done.log, tail, r.report)
            }
            None => finish(
                store,
                item,
                Exit::Other(format!(
                    "{} before this episode of its batch of {n} finished",
                    done.how
                )),
                &done.log,
                tail_lines(&done.log, 8),
                None,
            ),
        };
        out.push((item.task, res));
    }
    out
}

/// Run one job of a crashed batch again in a process of its own (its job file written
/// now: the batch had it inline), from empty output folders (the batch may have left
/// some of its files there).
fn run_alone(store: &Store, item: &WorkItem) -> Result<Executed, String> {
    let io = |p: &Path, e: std::io::Error| format!("{}: {e}", p.display());
    for dir in item.job.outputs.values() {
        let _ = fs::remove_dir_all(dir);
        fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    }
    let _ = fs::remove_file(&item.job.report);
    let job_path = write_job_file(item)?;
    let log_path = item.tmp.join("stderr.log");
    let (status, stderr) = spawn(item, &job_path, &log_path)?;
    let tail = tail_lines(&stderr, 8);
    finish(store, item, status, &stderr, tail, None)
}

/// Check what a finished job wrote and commit it by its exit (`stderr`: its log, kept
/// under `logs/` for quarantined and failed tasks; `tail`: what a failure says;
/// `inline`: the report of an inline job of a batch, in place of its report file).
fn finish(
    store: &Store,
    item: &WorkItem,
    status: Exit,
    stderr: &str,
    tail: String,
    inline: Option<StageReport>,
) -> Result<Executed, String> {
    let read_report = |inline: Option<StageReport>| match inline {
        Some(r) => Ok(r),
        None => StageReport::read(&item.job.report),
    };
    // A commit that fails for want of space says so, as a stage's failure does.
    let with_disk = |e: String| format!("{e}{}", disk_full(&item.tmp, &e).unwrap_or_default());
    // Logs of quarantined and failed tasks are kept under `logs/`.
    let keep_log = || {
        let path = store.root.join("logs").join(&item.log_name);
        if let Some(p) = path.parent() {
            let _ = fs::create_dir_all(p);
        }
        let _ = fs::write(&path, stderr);
        path
    };
    let only_outputs = check_writes(item)?;

    match status {
        Exit::Code(0) => {
            let report = read_report(inline)
                .map_err(|e| format!("exited 0 but its report is unusable: {e}"))?;
            let episode = item.job.episode.as_deref();
            let quarantined =
                episode.is_some_and(|id| report.quarantined.iter().any(|q| q.item == id));
            let mut outputs = Ports::new();
            for (port, dir) in &item.job.outputs {
                let d = store
                    .commit_dir(dir)
                    .map_err(|e| with_disk(format!("{e:#}")))?;
                outputs.insert(port.clone(), d);
            }
            item.clean.store(only_outputs, Ordering::Relaxed);
            let status = if quarantined {
                keep_log();
                outputs.clear();
                TaskStatus::Quarantined
            } else {
                TaskStatus::Ok
            };
            record(store, item, status, outputs, report).map_err(with_disk)
        }
        Exit::Code(1) => {
            let mut report = read_report(inline).unwrap_or_default();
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
            record(store, item, TaskStatus::Quarantined, Ports::new(), report).map_err(with_disk)
        }
        // A stage that crashes on one episode, alone in its process, crashes on that
        // episode's input: quarantined (named by the signal), the rebuild goes on. What it
        // wrote is dropped; its log is kept.
        Exit::Signal(sig)
            if let (Some(name), Some(episode)) = (crash_name(sig), &item.job.episode) =>
        {
            keep_log();
            let report = StageReport {
                quarantined: vec![QuarantineItem {
                    item: episode.clone(),
                    file: None,
                    frame: None,
                    reason: format!(
                        "the stage crashed ({name}) on this episode, alone in its own process: \
                         a native library (the HDF5 C library, a codec) failed on its input, \
                         or the stage has a bug; its log is logs/{}{}",
                        item.log_name.display(),
                        if tail.is_empty() {
                            String::new()
                        } else {
                            format!(": {tail}")
                        }
                    ),
                }],
                ..StageReport::default()
            };
            record(store, item, TaskStatus::Quarantined, Ports::new(), report).map_err(with_disk)
        }
        exit => {
            let log = keep_log();
            Err(format!(
                "{} {} (log: {}){}{}{}",
                item.binary
                    .file_name()
                    .unwrap_or_default()
                    .to_string_lossy(),
                exit.how(),
                log.display(),
                if tail.is_empty() { "" } else { ": " },
                tail,
                // The failure's own words too: in a batch they are the job's result line,
                // not in the shared log (which a full disk may have cut short).
                disk_full(&item.tmp, &format!("{stderr}\n{tail}")).unwrap_or_default()
            ))
        }
    }
}

/// Whether the build's filesystem is full: the failure (`said`: an error, or the stage's
/// stderr) names ENOSPC, or a probe of 64 KiB into the task's work folder fails. A stage
/// that ran out of space usually cannot say so (its stderr is a file on the same disk),
/// so the probe names the cause; the probe alone is not enough, because by the time it
/// runs another task may have freed what this one lacked (CI at stop 33 saw exactly that:
/// a stage's own `No space left on device` with a probe that then succeeded).
fn disk_full(tmp: &Path, said: &str) -> Option<String> {
    const ENOSPC: [&str; 2] = ["(os error 28)", "No space left on device"];
    if let Some(line) = said
        .lines()
        .rev()
        .find(|l| ENOSPC.iter().any(|m| l.contains(m)))
    {
        return Some(format!(
            "; the build's filesystem is full ({}): free space and rerun — nothing of this task was committed",
            line.trim()
        ));
    }
    // A work folder that could not even be made: probe where it would have been.
    let tmp = match tmp.parent() {
        Some(p) if !tmp.exists() => p,
        _ => tmp,
    };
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
fn write_work_files(store: &Store, item: &WorkItem) -> Result<PathBuf, String> {
    make_work_dir(store, item)?;
    write_job_file(item)
}

/// The task's work folder with its output folders and members files, and its scratch
/// folder (no job file).
fn make_work_dir(store: &Store, item: &WorkItem) -> Result<(), String> {
    let tmp = &item.tmp;
    let io = |e: std::io::Error| format!("{}: {e}", tmp.display());
    store.make_work_dir(tmp, item.pooled).map_err(io)?;
    for dir in item.job.outputs.values() {
        fs::create_dir_all(dir).map_err(io)?;
    }
    for (path, staged) in &item.members {
        fs::rename(staged, path).map_err(|e| format!("{}: {e}", staged.display()))?;
    }
    if let Some(s) = &item.job.scratch {
        fs::create_dir_all(s).map_err(|e| format!("{}: {e}", s.display()))?;
    }
    Ok(())
}

/// `job.json` in the task's work folder.
fn write_job_file(item: &WorkItem) -> Result<PathBuf, String> {
    let tmp = &item.tmp;
    let io = |e: std::io::Error| format!("{}: {e}", tmp.display());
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
) -> Result<(Exit, String), String> {
    spawn_cmd(item, &["run", "--job"], job_path, log_path)
}

/// Run `<stage> <args…> <file>` (a job or a batch) with stderr to `log_path`, the
/// thread budget of `item`, and wait for it: how it ended and what it said.
///
/// The stage's stderr comes through a pipe and this process writes the log, so what the
/// stage said survives a log that cannot be written: on a full disk a stage that wrote
/// its log itself lost its own `No space left on device`, and the probe after it could
/// find space another task had freed meanwhile (the full-disk test failed about one
/// run in twenty so). Where the log write fails, what was said is the last of it kept
/// here, with the write's error.
fn spawn_cmd(
    item: &WorkItem,
    args: &[&str],
    file: &std::path::Path,
    log_path: &std::path::Path,
) -> Result<(Exit, String), String> {
    let mut log = fs::File::create(log_path).map_err(|e| format!("{}: {e}", log_path.display()))?;
    let mut cmd = Command::new(&item.binary);
    cmd.args(args)
        .arg(file)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    // Thread pools (rayon, candle) take their size from here unless the user set it.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        cmd.env("RAYON_NUM_THREADS", item.threads.to_string());
    }
    super::stage_env(&mut cmd);
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("cannot start {}: {e}", item.binary.display()))?;
    let lost = child
        .stderr
        .take()
        .and_then(|pipe| copy_log(pipe, &mut log, log_path));
    let status = child
        .wait()
        .map_err(|e| format!("waiting for {}: {e}", item.binary.display()))?;
    drop(log);
    let said = match lost {
        Some(kept) => kept,
        None => fs::read_to_string(log_path).unwrap_or_default(),
    };
    use std::os::unix::process::ExitStatusExt;
    let exit = match (status.code(), status.signal()) {
        (Some(c), _) => Exit::Code(c),
        (None, Some(s)) => Exit::Signal(s),
        (None, None) => Exit::Other("ended without an exit code or a signal".into()),
    };
    Ok((exit, said))
}

/// Copy a stage's stderr into its log until the stage closes it. `None` when every byte
/// was written; else the last 16–32 KiB of what was said and why the log lacks it (the
/// pipe is read to its end either way, so the stage never blocks on it).
fn copy_log(mut pipe: impl std::io::Read, log: &mut fs::File, path: &Path) -> Option<String> {
    use std::io::Write;
    const KEEP: usize = 16 << 10;
    let mut tail: Vec<u8> = Vec::new();
    let mut failed: Option<std::io::Error> = None;
    let mut buf = [0u8; 8 << 10];
    loop {
        let n = match pipe.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => {
                failed.get_or_insert(e);
                break;
            }
        };
        let bytes = &buf[..n];
        tail.extend_from_slice(bytes);
        if tail.len() > 2 * KEEP {
            tail.drain(..tail.len() - KEEP);
        }
        if failed.is_none()
            && let Err(e) = log.write_all(bytes)
        {
            failed = Some(e);
        }
    }
    let e = failed?;
    let mut said = String::from_utf8_lossy(&tail).into_owned();
    if !said.is_empty() && !said.ends_with('\n') {
        said.push('\n');
    }
    said.push_str(&format!(
        "pipeline: this stage's log {} could not be written: {e}\n",
        path.display()
    ));
    Some(said)
}

/// A stage writes only under its output folders (and its report). `true` where the
/// work folder holds nothing but `out/` and `out/` nothing but the output folders.
fn check_writes(item: &WorkItem) -> Result<bool, String> {
    let mut only_outputs = true;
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
            only_outputs &= n == "out";
        }
    } else {
        only_outputs = false;
    }
    if let Ok(entries) = fs::read_dir(tmp.join("out")) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().to_string();
            if !item.job.outputs.contains_key(&n) {
                return Err(format!("stage wrote `out/{n}`, which is no output port"));
            }
        }
    } else {
        only_outputs = false;
    }
    Ok(only_outputs)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// What a stage says reaches its log; where the log cannot be written (`/dev/full`
    /// answers every write with ENOSPC), the last of it is kept with the write's error,
    /// which names the full disk.
    #[test]
    fn a_log_that_cannot_be_written_keeps_what_the_stage_said() {
        let dir = std::env::temp_dir().join(format!("hp-copy-log-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let p = dir.join("stderr.log");
        let said = b"started\nerror: writing out/values.txt: No space left\n";
        let mut log = fs::File::create(&p).unwrap();
        assert_eq!(copy_log(&said[..], &mut log, &p), None);
        assert_eq!(fs::read(&p).unwrap(), said);

        let full = Path::new("/dev/full");
        let mut log = fs::OpenOptions::new().write(true).open(full).unwrap();
        let long: Vec<u8> = (0..20_000)
            .flat_map(|i| format!("line {i}\n").into_bytes())
            .collect();
        let kept = copy_log(&long[..], &mut log, full).expect("the write failed");
        assert!(kept.len() < 40 << 10, "{}", kept.len());
        assert!(kept.contains("line 19999\n"), "{kept}");
        assert!(!kept.contains("line 0\n"), "only the last of it");
        assert!(
            kept.ends_with("could not be written: No space left on device (os error 28)\n"),
            "{kept}"
        );
        let m = disk_full(&dir, &kept).expect("a full disk");
        assert!(m.contains("the build's filesystem is full"), "{m}");
        let _ = fs::remove_dir_all(&dir);
    }

    /// A stage's own ENOSPC names the cause even when the probe then finds space (another
    /// task freed some in between); other failures on a disk with space name nothing.
    #[test]
    fn a_stage_that_says_enospc_is_a_full_disk_even_if_the_probe_finds_space() {
        let dir = std::env::temp_dir().join(format!("hp-disk-full-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let said =
            "hp-test-map: writing report /x/report.json: No space left on device (os error 28)\n";
        let m = disk_full(&dir, said).expect("ENOSPC in the stage's words");
        assert!(m.contains("the build's filesystem is full"), "{m}");
        assert!(m.contains("report.json"), "{m}");
        assert!(m.contains("free space and rerun"), "{m}");
        assert_eq!(disk_full(&dir, "hp-test-map: bad input on line 3\n"), None);
        let _ = fs::remove_dir_all(&dir);
    }
}
