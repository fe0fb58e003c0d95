//! The Slurm executor (`pipeline run --executor slurm`): each task the local executor
//! would run as a child process is one `sbatch` job instead, and everything around it
//! stays where it is — the orchestrator prepares the job in the build root (which the
//! cluster's nodes must see at the same path: a shared filesystem), waits for the job,
//! checks what it wrote and commits its outputs exactly as locally.
//!
//! The orchestrator waits (it polls `scontrol show job`) rather than chaining jobs with
//! `afterok`: a task's cache key, and so whether it runs at all, is known only once its
//! inputs are built; a waiting orchestrator also never meets `afterok`'s hole (an id that
//! slurmctld has purged counts as satisfied, `../shared/reference/slurm.md`).
//!
//! - **Work folders** are `.hp/slurm/<key>/`, named by the task's key, so a rerun finds
//!   them. Each holds `slurm.json` (the job id and attempt), written while the job is
//!   held (`sbatch --hold`, then `scontrol release`), so no job ever runs that the
//!   folder does not name.
//! - **Reattach**: a killed orchestrator's rerun meets the same key, reads `slurm.json`
//!   and waits for that job (or takes its result) instead of submitting again.
//! - **Retries**: a job that ends other than exit 0 (ok) or 1 (bad input: quarantine) is
//!   submitted again, `[slurm] retries` times; every attempt's log goes to the one
//!   stderr log (`--open-mode=append`, a header line per attempt), kept under `logs/`.
//! - **Ctrl-C** (SIGINT, SIGTERM): every job this run submitted is cancelled
//!   (`scancel`) and waited for, nothing more is submitted, the work folders are removed;
//!   `pipeline` exits 130.

use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use hp_manifest::SlurmResources;
use serde::{Deserialize, Serialize};

use super::child::{Exit, WorkItem};

/// Set by SIGINT / SIGTERM once [`install_interrupt`] ran.
static INTERRUPTED: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// Catch SIGINT and SIGTERM (Slurm runs only: locally the terminal's Ctrl-C reaches the
/// stage children directly, as it always did).
pub fn install_interrupt() -> std::io::Result<()> {
    let flag = INTERRUPTED.get_or_init(|| Arc::new(AtomicBool::new(false)));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(flag))?;
    }
    Ok(())
}

pub fn interrupted() -> bool {
    INTERRUPTED.get().is_some_and(|f| f.load(Ordering::Relaxed))
}

/// How one run talks to the cluster.
#[derive(Clone, Debug)]
pub struct SlurmRun {
    pub retries: u32,
    /// A short digest of the build root: job names are `hp-<root>-<key>`, so two build
    /// roots running the same task never take each other's jobs.
    pub root_tag: String,
}

#[derive(Debug, Serialize, Deserialize)]
struct State {
    job: u64,
    attempt: u32,
    /// A batch job's: its folder (a name in the Slurm work folder) and this task's
    /// index among its jobs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    batch: Option<BatchRef>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct BatchRef {
    dir: String,
    index: usize,
}

pub(super) const STATE_FILE: &str = "slurm.json";

/// Run `item`'s job on the cluster (submitting it, or reattaching to the job a killed
/// run left), with retries; the exit as the local executor reports it.
pub(super) fn run(
    item: &WorkItem,
    res: &SlurmResources,
    cfg: &SlurmRun,
    job_path: &Path,
    log_path: &Path,
) -> Result<Exit, String> {
    let state_path = item.tmp.join(STATE_FILE);
    let name = job_name(cfg, item);
    let (mut attempt, mut job) = match read_state(&state_path) {
        Some(s) => match query(s.job)? {
            Some(_) => {
                tracing::info!("{}: reattached to slurm job {}", item.job.stage, s.job);
                (s.attempt, Some(s.job))
            }
            // slurmctld no longer knows it: what it left cannot be trusted.
            None => (s.attempt + 1, None),
        },
        None => (1, None),
    };
    let total = cfg.retries + 1;
    loop {
        if interrupted() {
            if let Some(id) = job {
                cancel_and_wait(id);
            }
            return Err("interrupted (Ctrl-C): not run".into());
        }
        let id = match job.take() {
            Some(id) => id,
            None => {
                reset_outputs(item)?;
                let mut log = fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(log_path)
                    .map_err(|e| format!("{}: {e}", log_path.display()))?;
                let _ = writeln!(log, "pipeline: slurm attempt {attempt} of {total}");
                drop(log);
                let id = submit(
                    item,
                    res,
                    &name,
                    &item.tmp,
                    &["run", "--job"],
                    job_path,
                    log_path,
                )?;
                let st = serde_json::to_vec(&State {
                    job: id,
                    attempt,
                    batch: None,
                })
                .map_err(|e| e.to_string())?;
                fs::write(&state_path, st).map_err(|e| format!("{}: {e}", state_path.display()))?;
                release(id)?;
                id
            }
        };
        let end = wait(id)?;
        let exit = match end.state.as_str() {
            "COMPLETED" => Exit::Code(0),
            "FAILED" if end.signal == 0 && end.code == 1 => Exit::Code(1),
            _ => Exit::Other(format!(
                "slurm job {id} (attempt {attempt} of {total}) ended {}",
                end.describe()
            )),
        };
        match exit {
            Exit::Other(_) if attempt < total && !interrupted() => {
                tracing::warn!(
                    "{}: slurm job {id} ended {} (attempt {attempt} of {total}); submitting it again",
                    item.job.stage,
                    end.state
                );
                attempt += 1;
            }
            e => return Ok(e),
        }
    }
}

/// Before the work files are written: whether a killed run left this task's folder with
/// a job in it to reattach to. A folder without one is cleared, and a job submitted but
/// not yet named by it (the run was killed in between: the job is still held) cancelled.
pub(super) fn claim(item: &WorkItem, cfg: &SlurmRun) -> Result<bool, String> {
    if !item.tmp.exists() {
        return Ok(false);
    }
    if item.tmp.join(STATE_FILE).exists() {
        return Ok(true);
    }
    for id in held_jobs(&job_name(cfg, item))? {
        cancel_and_wait(id);
    }
    fs::remove_dir_all(&item.tmp).map_err(|e| format!("{}: {e}", item.tmp.display()))?;
    Ok(false)
}

fn job_name(cfg: &SlurmRun, item: &WorkItem) -> String {
    format!("hp-{}-{}", cfg.root_tag, &item.key.to_hex()[..16])
}

fn read_state(p: &Path) -> Option<State> {
    serde_json::from_slice(&fs::read(p).ok()?).ok()
}

/// Empty output folders and no report: what a fresh attempt starts from.
fn reset_outputs(item: &WorkItem) -> Result<(), String> {
    let out = item.tmp.join("out");
    let _ = fs::remove_dir_all(&out);
    let _ = fs::remove_file(&item.job.report);
    for dir in item.job.outputs.values() {
        fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    Ok(())
}

/// One argument of a `/bin/sh` script, quoted.
fn sh_quote(p: &Path) -> String {
    format!("'{}'", p.to_string_lossy().replace('\'', r"'\''"))
}

/// `sbatch --hold` (released once the folder names the job): the stage's own command
/// (`<binary> <args…> <file>`, run in `dir`), stderr appended to the task's log.
fn submit(
    item: &WorkItem,
    res: &SlurmResources,
    name: &str,
    dir: &Path,
    args: &[&str],
    job_path: &Path,
    log_path: &Path,
) -> Result<u64, String> {
    let cpus = res.cpus.unwrap_or(1).max(1);
    let mut cmd = Command::new("sbatch");
    cmd.arg("--parsable")
        .arg("--hold")
        .arg(format!("--job-name={name}"))
        .arg("--chdir")
        .arg(dir)
        .arg("--output=/dev/null")
        .arg("--error")
        .arg(log_path)
        .arg("--open-mode=append")
        .arg(format!("--cpus-per-task={cpus}"));
    for (flag, v) in [
        ("--partition", &res.partition),
        ("--account", &res.account),
        ("--time", &res.time),
        ("--mem", &res.mem),
    ] {
        if let Some(v) = v {
            cmd.arg(format!("{flag}={v}"));
        }
    }
    // The submitter's environment goes along (sbatch's default); the thread budget is
    // the job's CPUs unless the user set one.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        cmd.env("RAYON_NUM_THREADS", cpus.to_string());
    }
    super::stage_env(&mut cmd);
    let script = format!(
        "#!/bin/sh\nexec {} {} {}\n",
        sh_quote(&item.binary),
        args.join(" "),
        sh_quote(job_path)
    );
    cmd.stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("cannot run sbatch (is Slurm installed and SLURM_CONF set?): {e}"))?;
    if let Some(mut stdin) = child.stdin.take() {
        stdin
            .write_all(script.as_bytes())
            .map_err(|e| format!("sbatch: {e}"))?;
    }
    let out = child
        .wait_with_output()
        .map_err(|e| format!("sbatch: {e}"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        return Err(format!(
            "sbatch refused the job: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    // `--parsable`: the id, or `id;cluster`.
    text.trim()
        .split(';')
        .next()
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| format!("sbatch printed no job id: {text:?}"))
}

fn release(id: u64) -> Result<(), String> {
    let out = Command::new("scontrol")
        .arg("release")
        .arg(id.to_string())
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("scontrol: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        cancel(id);
        Err(format!(
            "scontrol release {id}: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// What `scontrol show job -o` says of a job.
#[derive(Clone, Debug)]
pub(super) struct JobState {
    pub state: String,
    pub code: i32,
    pub signal: i32,
}

impl JobState {
    /// `FAILED, exit code 2`, `CANCELLED, signal 15`.
    fn describe(&self) -> String {
        if self.signal != 0 {
            format!("{}, signal {}", self.state, self.signal)
        } else {
            format!("{}, exit code {}", self.state, self.code)
        }
    }

    fn terminal(&self) -> bool {
        matches!(
            self.state.as_str(),
            "COMPLETED"
                | "FAILED"
                | "CANCELLED"
                | "TIMEOUT"
                | "OUT_OF_MEMORY"
                | "NODE_FAIL"
                | "BOOT_FAIL"
                | "DEADLINE"
                | "PREEMPTED"
        )
    }
}

/// Parse one `scontrol show job -o` line (`Key=Value` words).
pub(super) fn parse_job_line(line: &str) -> Option<JobState> {
    let field = |k: &str| {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(k).and_then(|r| r.strip_prefix('=')))
    };
    let state = field("JobState")?.to_string();
    let (code, signal) = field("ExitCode")
        .and_then(|e| e.split_once(':'))
        .map(|(c, s)| (c.parse().unwrap_or(-1), s.parse().unwrap_or(0)))
        .unwrap_or((-1, 0));
    Some(JobState {
        state,
        code,
        signal,
    })
}

/// The job's state, or `None` when slurmctld does not know the id (never existed, or
/// purged after `MinJobAge`).
fn query(id: u64) -> Result<Option<JobState>, String> {
    let out = Command::new("scontrol")
        .args(["show", "job", "-o"])
        .arg(id.to_string())
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run scontrol: {e}"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("Invalid job id") {
            return Ok(None);
        }
        return Err(format!("scontrol show job {id}: {}", err.trim()));
    }
    Ok(text.lines().find_map(parse_job_line))
}

/// Held jobs named `name` (a killed run's job that no folder names).
fn held_jobs(name: &str) -> Result<Vec<u64>, String> {
    let out = Command::new("squeue")
        .args(["-h", "-t", "PENDING", "-o", "%i %r", "-n", name])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run squeue: {e}"))?;
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let (id, reason) = l.split_once(' ')?;
            reason
                .starts_with("JobHeld")
                .then(|| id.parse().ok())
                .flatten()
        })
        .collect())
}

/// Poll until the job ends: every 0.2 s at first, then every second.
fn wait(id: u64) -> Result<JobState, String> {
    let start = Instant::now();
    let mut cancelled = false;
    loop {
        if interrupted() && !cancelled {
            cancel(id);
            cancelled = true;
        }
        // A terminal's Ctrl-C reaches the `scontrol` we run too: a failed query while
        // interrupted still cancels.
        let q = match query(id) {
            Err(_) if interrupted() => {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            q => q?,
        };
        match q {
            Some(s) if s.terminal() => {
                if cancelled {
                    return Err(format!("interrupted (Ctrl-C): slurm job {id} cancelled"));
                }
                return Ok(s);
            }
            Some(_) => {}
            None => {
                return Err(format!(
                    "slurm job {id} vanished from slurmctld before it ended (MinJobAge too short?)"
                ));
            }
        }
        let pause = if start.elapsed() < Duration::from_secs(5) {
            200
        } else {
            1000
        };
        std::thread::sleep(Duration::from_millis(pause));
    }
}

fn cancel(id: u64) {
    let _ = Command::new("scancel")
        .arg(id.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
}

/// Cancel a job and wait (≤ 30 s) until slurmctld says it ended.
fn cancel_and_wait(id: u64) {
    cancel(id);
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(30) {
        match query(id) {
            Ok(Some(s)) if !s.terminal() => std::thread::sleep(Duration::from_millis(100)),
            _ => return,
        }
    }
}

/// What became of a batch's tasks on the cluster: each one's result line (its exit), or
/// none when no attempt finished it; the batch jobs' logs, every attempt's; and how the
/// last job ended, for the tasks it did not finish.
pub(super) struct BatchDone {
    pub results: Vec<Option<hp_core::BatchResult>>,
    pub log: String,
    pub how: String,
}

/// Run a batch of one map stage's tasks (their work files written, or left by a killed
/// run) as `run --batch` jobs: first wait for, and take the results of, the batch jobs a
/// killed run left them in; then submit the tasks not finished (none, one with exit 2)
/// as one batch job, again up to `[slurm] retries` times. Each task's state file names
/// its batch job and its index in it, so a rerun reattaches task by task.
pub(super) fn run_batch(
    items: &[(&WorkItem, PathBuf)],
    res: &SlurmResources,
    cfg: &SlurmRun,
) -> Result<BatchDone, String> {
    let n = items.len();
    let slurm_dir = items[0]
        .0
        .tmp
        .parent()
        .ok_or("a Slurm work folder has no parent")?
        .to_path_buf();
    let total = cfg.retries + 1;
    let mut results: Vec<Option<hp_core::BatchResult>> = vec![None; n];
    let mut next_attempt = vec![1u32; n];
    let mut log = String::new();
    let mut how = String::from("no batch job ran");
    // Batch jobs a killed run left these tasks in.
    let mut left: std::collections::BTreeMap<u64, (String, Vec<(usize, usize)>)> =
        Default::default();
    for (i, (item, _)) in items.iter().enumerate() {
        if let Some(s) = read_state(&item.tmp.join(STATE_FILE)) {
            next_attempt[i] = s.attempt + 1;
            match s.batch {
                Some(b) => left
                    .entry(s.job)
                    .or_insert((b.dir, Vec::new()))
                    .1
                    .push((i, b.index)),
                // A job of its own (the manifest's `batch` was 1 then): it starts over.
                None => cancel_and_wait(s.job),
            }
        }
    }
    for (job, (dir, members)) in left {
        let dir = slurm_dir.join(dir);
        if query(job)?.is_some_and(|s| !s.terminal()) {
            tracing::info!(
                "{}: reattached to slurm batch job {job}",
                items[0].0.job.stage
            );
            let end = wait(job)?;
            how = format!("slurm batch job {job} ended {}", end.state);
        }
        let jobs = members
            .iter()
            .map(|&(_, index)| index + 1)
            .max()
            .unwrap_or(0);
        let lines = read_results(&dir.join("results.jsonl"), jobs);
        for (i, index) in members {
            results[i] = lines.get(index).cloned().flatten();
        }
        log.push_str(&fs::read_to_string(dir.join("stderr.log")).unwrap_or_default());
        // The folder stays until the run's end (`sweep`): the killed run's batch may hold
        // tasks that this run packed into other batches.
    }
    loop {
        let todo: Vec<usize> = (0..n)
            .filter(|&i| {
                results[i].as_ref().is_none_or(|r| r.exit >= 2) && next_attempt[i] <= total
            })
            .collect();
        if todo.is_empty() {
            break;
        }
        if interrupted() {
            return Err("interrupted (Ctrl-C): not run".into());
        }
        let attempt = todo.iter().map(|&i| next_attempt[i]).max().unwrap_or(1);
        let first = items[todo[0]].0;
        let key16 = &first.key.to_hex()[..16];
        // Never the folder of a batch a killed run left: its first task would have a
        // state file, so this attempt's number is past the one that folder is named by.
        let dir_name = format!("batch-{key16}-{attempt}");
        let dir = slurm_dir.join(&dir_name);
        let r = batch_attempt(items, &todo, res, cfg, &dir, &dir_name, attempt);
        let _ = fs::remove_dir_all(&dir);
        let (id, end, lines, text) = r?;
        how = format!(
            "slurm batch job {id} (attempt {attempt} of {total}) ended {}",
            end.describe()
        );
        for (index, &i) in todo.iter().enumerate() {
            results[i] = lines.get(index).cloned().flatten();
            next_attempt[i] += 1;
        }
        log.push_str(&text);
        let unfinished = todo
            .iter()
            .filter(|&&i| results[i].as_ref().is_none_or(|r| r.exit >= 2))
            .count();
        if unfinished > 0 && todo.iter().any(|&i| next_attempt[i] <= total) {
            tracing::warn!(
                "{}: {how}; {unfinished} of its {} tasks not done: submitting them again",
                first.job.stage,
                todo.len()
            );
        }
    }
    Ok(BatchDone { results, log, how })
}

type AttemptEnd = (u64, JobState, Vec<Option<hp_core::BatchResult>>, String);

/// One batch job in `dir` for the tasks `todo` of `items`: submitted held, named in each
/// task's state file, released, waited for; its result lines and log.
fn batch_attempt(
    items: &[(&WorkItem, PathBuf)],
    todo: &[usize],
    res: &SlurmResources,
    cfg: &SlurmRun,
    dir: &Path,
    dir_name: &str,
    attempt: u32,
) -> Result<AttemptEnd, String> {
    let total = cfg.retries + 1;
    let first = items[todo[0]].0;
    let key16 = &first.key.to_hex()[..16];
    {
        let io = |p: &Path, e: std::io::Error| format!("{}: {e}", p.display());
        let _ = fs::remove_dir_all(dir);
        fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let results_path = dir.join("results.jsonl");
        let batch = hp_core::JobBatch {
            schema: hp_core::schema::JOB_BATCH.to_string(),
            // Job files: a rerun after a killed orchestrator finds each task's there.
            jobs: todo
                .iter()
                .map(|&i| hp_core::BatchJob::File(items[i].1.clone()))
                .collect(),
            results: results_path.clone(),
        };
        let batch_path = dir.join("batch.json");
        fs::write(
            &batch_path,
            serde_json::to_vec_pretty(&batch).map_err(|e| e.to_string())?,
        )
        .map_err(|e| io(&batch_path, e))?;
        for &i in todo {
            reset_outputs(items[i].0)?;
        }
        let log_path = dir.join("stderr.log");
        fs::write(
            &log_path,
            format!(
                "pipeline: slurm attempt {attempt} of {total} (a batch of {})\n",
                todo.len()
            ),
        )
        .map_err(|e| io(&log_path, e))?;
        let name = format!("hp-{}-b{key16}", cfg.root_tag);
        let id = submit(
            first,
            res,
            &name,
            dir,
            &["run", "--batch"],
            &batch_path,
            &log_path,
        )?;
        for (index, &i) in todo.iter().enumerate() {
            let st = serde_json::to_vec(&State {
                job: id,
                attempt,
                batch: Some(BatchRef {
                    dir: dir_name.to_string(),
                    index,
                }),
            })
            .map_err(|e| e.to_string())?;
            let p = items[i].0.tmp.join(STATE_FILE);
            if let Err(e) = fs::write(&p, st) {
                cancel(id);
                return Err(io(&p, e));
            }
        }
        release(id)?;
        let end = wait(id)?;
        let lines = read_results(&results_path, todo.len());
        let text = fs::read_to_string(&log_path).unwrap_or_default();
        Ok((id, end, lines, text))
    }
}

/// A batch job's result lines by index, for its `n` jobs (a line that does not parse or
/// names no job is dropped: that task then counts as not finished).
fn read_results(p: &Path, n: usize) -> Vec<Option<hp_core::BatchResult>> {
    let mut out: Vec<Option<hp_core::BatchResult>> = vec![None; n];
    for line in fs::read_to_string(p).unwrap_or_default().lines() {
        if let Ok(r) = serde_json::from_str::<hp_core::BatchResult>(line)
            && r.item < n
        {
            let i = r.item;
            out[i] = Some(r);
        }
    }
    out
}

/// Held jobs of this build root that no work folder names: a run killed between `sbatch
/// --hold` and writing the state files left them (the build root's run lock says no
/// other run of it is at work). Cancelled before a run submits anything.
pub fn cancel_orphans(cfg: &SlurmRun) -> Result<usize, String> {
    let out = Command::new("squeue")
        .args(["-h", "-t", "PENDING", "-o", "%i %j %r"])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run squeue: {e}"))?;
    let prefix = format!("hp-{}-", cfg.root_tag);
    let mut n = 0;
    for l in String::from_utf8_lossy(&out.stdout).lines() {
        let mut w = l.split_whitespace();
        if let (Some(id), Some(name), Some(reason)) = (w.next(), w.next(), w.next())
            && name.starts_with(&prefix)
            && reason.starts_with("JobHeld")
            && let Ok(id) = id.parse()
        {
            cancel_and_wait(id);
            n += 1;
        }
    }
    Ok(n)
}

/// The Slurm work folders a run did not use (a killed run's tasks that this run did not
/// reach): their jobs cancelled, the folders removed. Returns how many.
pub fn sweep(dir: &Path) -> usize {
    let Ok(entries) = fs::read_dir(dir) else {
        return 0;
    };
    let mut n = 0;
    for e in entries.flatten() {
        let p: PathBuf = e.path();
        if let Some(s) = read_state(&p.join(STATE_FILE)) {
            cancel_and_wait(s.job);
        }
        if fs::remove_dir_all(&p).is_ok() {
            n += 1;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scontrol_lines_parse() {
        let l = "JobId=20 ArrayJobId=15 ArrayTaskId=2 JobName=wrap UserId=root(0) Priority=1 \
                 JobState=FAILED Reason=NonZeroExitCode Dependency=(null) Requeue=1 \
                 ExitCode=3:0 RunTime=00:00:01";
        let s = parse_job_line(l).unwrap();
        assert_eq!((s.state.as_str(), s.code, s.signal), ("FAILED", 3, 0));
        assert!(s.terminal());
        let l = "JobId=7 JobName=hp-x Priority=0 JobState=PENDING Reason=JobHeldUser ExitCode=0:0";
        assert!(!parse_job_line(l).unwrap().terminal());
        let s = parse_job_line("JobId=8 JobState=CANCELLED Reason=None ExitCode=0:15").unwrap();
        assert_eq!((s.code, s.signal), (0, 15));
        assert!(parse_job_line("no fields here").is_none());
    }

    #[test]
    fn paths_are_quoted_for_sh() {
        assert_eq!(sh_quote(Path::new("/a b/it's")), r"'/a b/it'\''s'");
    }
}
