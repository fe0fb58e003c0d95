//! `pipeline`: the orchestrator of the human–humanoid data pipeline.
//!
//! It reads a TOML manifest, asks each stage binary to describe itself, validates the
//! whole DAG, and runs what is stale through a content-addressed cache. It never reads
//! episode contents: to it, artifacts are directories known by their digests.

mod exec;
mod hex;
mod hints;
mod lockix;
mod par;
mod plan;
mod ports;
mod runcache;
mod store;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
// The manifest parser is a library (the fuzzer and the tests reach it); `crate::manifest`
// keeps its old path inside this binary.
use clap::{Parser, Subcommand};
use hp_manifest as manifest;

use crate::exec::{Mode, Options};
use crate::manifest::Manifest;
use crate::plan::{Plan, PlanError, Registry, Src};
use crate::store::{LockAhead, LockOutcome, RunLock, Store};

/// Exit codes: 0 ok, 1 bad input (manifest, or quarantine the manifest makes fatal),
/// 2 internal error (a stage failed), 3 the build root is busy (`--no-wait`), 130
/// interrupted (Slurm runs; a local run dies with its children on Ctrl-C).
const EXIT_BAD_INPUT: u8 = 1;
const EXIT_INTERNAL: u8 = 2;
const EXIT_BUSY: u8 = 3;
/// Ctrl-C (SIGINT / SIGTERM) with `--executor slurm` (the shell's 128 + SIGINT).
const EXIT_INTERRUPTED: u8 = 130;

#[derive(Parser)]
#[command(
    name = "pipeline",
    version,
    about = "Run the human–humanoid data pipeline DAG"
)]
struct Cli {
    /// The manifest (TOML).
    #[arg(short, long, global = true, default_value = "manifests/demo.toml")]
    manifest: PathBuf,
    /// Extra folders to look for stage binaries in (before the folder of `pipeline`).
    #[arg(long = "stage-dir", global = true)]
    stage_dirs: Vec<PathBuf>,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the named stages and whatever upstream is stale (no names: everything).
    Run {
        stages: Vec<String>,
        /// Parallel stage processes (with `--executor slurm`: jobs submitted at once;
        /// default `[slurm] max_jobs`, else the machine's cores).
        #[arg(short, long)]
        jobs: Option<usize>,
        /// Where stage processes run: `local` children, or `slurm` jobs (`sbatch`; the
        /// build root on a filesystem the nodes share; resources from `[slurm]`).
        #[arg(long, value_enum, default_value_t = Executor::Local)]
        executor: Executor,
        /// Rerun the selected stages even when the cache has their outputs.
        #[arg(long)]
        force: bool,
        /// Print the job files that would run; run nothing.
        #[arg(long)]
        dry_run: bool,
        /// Exit at once (code 3) if another run holds the build root, instead of waiting.
        #[arg(long)]
        no_wait: bool,
        /// Rehash every raw input instead of trusting the size/inode/mtime hints.
        #[arg(long)]
        rehash: bool,
        /// Also write the run report here (it always goes to <build>/reports/last-run.json).
        #[arg(long)]
        report: Option<PathBuf>,
        /// Re-hash every cached output before serving it; a damaged one is set aside
        /// (`.hp/damaged/`) and its task rebuilt.
        #[arg(long)]
        verify: bool,
    },
    /// Show each stage as fresh or stale, with the first reason.
    Status {
        stages: Vec<String>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Print the stage graph (text, or Graphviz dot with --dot).
    Dag {
        #[arg(long)]
        dot: bool,
    },
    /// Remove cache entries the lock file no longer references.
    Gc,
    /// Re-hash every object the lock file references and report those whose bytes no
    /// longer match their digest (exit 1 if any); --repair sets them aside so that the
    /// next run rebuilds them.
    Verify {
        #[arg(long)]
        repair: bool,
    },
    /// Validate the manifest against the stages, run nothing.
    Check,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Executor {
    Local,
    Slurm,
}

fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

fn main() -> ExitCode {
    hp_core::stage::init_logging();
    let cli = Cli::parse();
    match real_main(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("pipeline: internal error: {e:#}");
            ExitCode::from(EXIT_INTERNAL)
        }
    }
}

/// The plan, and for the commands that read the lock file, its reading begun beside
/// the planning.
type Loaded = (std::result::Result<Plan, PlanError>, Option<LockAhead>);

fn load_plan(cli: &Cli) -> Result<Loaded> {
    let manifest = match Manifest::load(&cli.manifest) {
        Ok(m) => m,
        Err(e) => return Ok((Err(PlanError::Manifest(e)), None)),
    };
    let ahead = matches!(cli.command, Cmd::Status { .. } | Cmd::Run { .. })
        .then(|| Store::new(&manifest.build).read_lock_ahead());
    let mut dirs: Vec<PathBuf> = cli
        .stage_dirs
        .iter()
        .map(|d| std::path::absolute(d).unwrap_or(d.clone()))
        .collect();
    dirs.extend(manifest.stage_path.iter().cloned());
    if let Ok(extra) = std::env::var("PIPELINE_STAGE_PATH") {
        dirs.extend(std::env::split_paths(&extra));
    }
    let exe = std::env::current_exe().context("locating the pipeline binary")?;
    if let Some(d) = exe.parent() {
        dirs.push(d.to_path_buf());
    }
    let mut registry = Registry::new(dirs);
    Ok((Plan::build(manifest, &mut registry), ahead))
}

fn real_main(cli: Cli) -> Result<u8> {
    let (plan, mut ahead) = load_plan(&cli)?;
    let plan = match plan {
        Ok(p) => p,
        Err(e) => {
            eprintln!("{e}");
            return Ok(EXIT_BAD_INPUT);
        }
    };
    let store = Store::new(&plan.manifest.build);
    let mut out = std::io::stdout().lock();
    match cli.command {
        Cmd::Check => {
            writeln!(
                out,
                "{}: ok ({} stages, {} inputs, {} raw episodes)",
                plan.manifest.source.file.display(),
                plan.stages.len(),
                plan.inputs.len(),
                plan.inputs.iter().map(|i| i.episodes.len()).sum::<usize>()
            )?;
            Ok(0)
        }
        Cmd::Dag { dot } => {
            write_dag(&plan, dot, &mut out)?;
            Ok(0)
        }
        Cmd::Status { stages, json } => {
            if let Err(e) = plan.selection(&stages) {
                eprintln!("pipeline: error: {e}");
                return Ok(EXIT_BAD_INPUT);
            }
            let opts = Options {
                mode: Mode::Status,
                jobs: 1,
                force: false,
                targets: stages,
                rehash: false,
                verify: false,
                slurm: None,
            };
            let outcome = exec::execute(&plan, &store, &opts, ahead.take())?;
            if json {
                writeln!(
                    out,
                    "{}",
                    serde_json::to_string_pretty(&outcome.stage_status)?
                )?;
            } else {
                let width = outcome
                    .stage_status
                    .iter()
                    .map(|s| s.stage.len())
                    .max()
                    .unwrap_or(5);
                for s in &outcome.stage_status {
                    let mut q = if s.quarantined > 0 {
                        format!(" ({} quarantined)", s.quarantined)
                    } else {
                        String::new()
                    };
                    if s.binary_changed {
                        q.push_str(" [note: the stage binary changed since it was built but its version did not; `run --force` if its outputs should change]");
                    }
                    if s.fresh {
                        writeln!(out, "{:width$}  fresh{q}", s.stage)?;
                    } else {
                        writeln!(
                            out,
                            "{:width$}  stale  {} of {} tasks: {}{q}",
                            s.stage,
                            s.stale_tasks,
                            s.tasks,
                            s.reason.as_deref().unwrap_or("?")
                        )?;
                    }
                }
            }
            Ok(0)
        }
        Cmd::Gc => {
            let Some(_run_lock) = exclusive(&store)? else {
                return Ok(EXIT_BUSY);
            };
            let lock = store.read_old_lock()?;
            let r = store.gc(&lock.index)?;
            writeln!(
                out,
                "removed {} objects and {} run records ({} bytes)",
                r.objects, r.runs, r.bytes
            )?;
            Ok(0)
        }
        Cmd::Verify { repair } => {
            let Some(_run_lock) = exclusive(&store)? else {
                return Ok(EXIT_BUSY);
            };
            let lock = store.read_old_lock()?;
            let r = store.verify(&lock.index, repair)?;
            for p in r.damaged.iter().chain(&r.missing) {
                let what = if p.set_aside {
                    "damaged, set aside"
                } else if r.missing.iter().any(|m| m.digest == p.digest) {
                    "missing"
                } else {
                    "damaged"
                };
                writeln!(
                    out,
                    "{what}: object {} ({}), used by {}",
                    p.digest,
                    p.problem,
                    p.used_by.join(", ")
                )?;
            }
            writeln!(
                out,
                "verified {} objects ({} bytes): {} intact, {} damaged, {} missing",
                r.intact + r.damaged.len() as u64 + r.missing.len() as u64,
                r.bytes,
                r.intact,
                r.damaged.len(),
                r.missing.len()
            )?;
            if !r.damaged.is_empty() {
                if repair {
                    writeln!(out, "the next `pipeline run` rebuilds what was set aside")?;
                } else {
                    writeln!(
                        out,
                        "`pipeline verify --repair` sets them aside for the next run to rebuild"
                    )?;
                }
                return Ok(EXIT_BAD_INPUT);
            }
            Ok(0)
        }
        Cmd::Run {
            stages,
            jobs,
            executor,
            force,
            dry_run,
            no_wait,
            rehash,
            report,
            verify,
        } => {
            if let Err(e) = plan.selection(&stages) {
                eprintln!("pipeline: error: {e}");
                return Ok(EXIT_BAD_INPUT);
            }
            let slurm = (executor == Executor::Slurm).then(|| {
                let abs = std::path::absolute(&store.root).unwrap_or(store.root.clone());
                let mut k = hp_core::digest::KeyBuilder::new("hp-slurm-root/1");
                k.str(&abs.to_string_lossy());
                std::sync::Arc::new(exec::slurm::SlurmRun {
                    retries: plan.manifest.slurm.retries,
                    root_tag: k.finish().to_hex()[..8].to_string(),
                })
            });
            let jobs = jobs.unwrap_or(if slurm.is_some() {
                plan.manifest.slurm.max_jobs as usize
            } else {
                default_jobs()
            });
            let opts = Options {
                mode: if dry_run { Mode::DryRun } else { Mode::Run },
                jobs,
                force,
                targets: stages,
                rehash,
                verify,
                slurm,
            };
            if dry_run {
                let outcome = exec::execute(&plan, &store, &opts, ahead.take())?;
                if outcome.dry_jobs.is_empty() {
                    writeln!(out, "# nothing to run: every selected task is fresh")?;
                }
                for j in &outcome.dry_jobs {
                    writeln!(out, "{j}")?;
                }
                return Ok(0);
            }
            let _lock = match RunLock::acquire(&store.root, !no_wait)? {
                LockOutcome::Acquired(l) => l,
                LockOutcome::Busy(m) => {
                    eprintln!("pipeline: {m}; exiting (--no-wait)");
                    return Ok(EXIT_BUSY);
                }
            };
            store.prepare()?;
            if opts.slurm.is_some() {
                exec::slurm::install_interrupt().context("catching Ctrl-C")?;
            }
            let mut outcome = exec::execute(&plan, &store, &opts, ahead.take())?;
            store.merge_runs()?;
            let new = outcome
                .lock
                .take()
                .context("internal: a run made no new lock")?;
            // Unchanged (a no-op run): not written, unless the file is gone.
            let lock = store.commit_lock(new, outcome.lock_changed)?;
            store.sync_view(&lock, &outcome.view_delta)?;
            let report_path = store.root.join("reports").join("last-run.json");
            std::fs::create_dir_all(report_path.parent().expect("has parent"))?;
            let bytes = serde_json::to_vec_pretty(&outcome.report)?;
            store::write_atomic(&report_path, &bytes)?;
            if let Some(p) = &report {
                store::write_atomic(p, &bytes)?;
            }
            summary(&outcome.report, &report_path);
            // Not freed piece by piece: the process exits next (see `exec::execute`).
            std::mem::forget(plan);
            if exec::slurm::interrupted() {
                eprintln!(
                    "pipeline: interrupted: every Slurm job of this run was cancelled; what finished before is committed"
                );
                return Ok(EXIT_INTERRUPTED);
            }
            Ok(outcome.report.exit_code)
        }
    }
}

/// The build root to ourselves (waiting for a run at work), for `gc` and `verify`; `None`
/// (said on stderr) when it stays busy.
fn exclusive(store: &Store) -> Result<Option<RunLock>> {
    match RunLock::acquire(&store.root, true)? {
        LockOutcome::Acquired(l) => Ok(Some(l)),
        LockOutcome::Busy(m) => {
            eprintln!("pipeline: {m}");
            Ok(None)
        }
    }
}

fn summary(r: &exec::RunReport, path: &Path) {
    let mut e = std::io::stderr().lock();
    if r.totals.ran == 0 && r.totals.failed == 0 {
        let _ = writeln!(
            e,
            "pipeline: nothing to do: all {} tasks are fresh ({} cached)",
            r.totals.tasks, r.totals.cached
        );
    }
    let _ = writeln!(
        e,
        "{:<20} {:>7} {:>6} {:>7} {:>11} {:>8} {:>7} {:>9}",
        "stage", "tasks", "ran", "cached", "quarantined", "skipped", "failed", "time(s)"
    );
    for s in &r.stages {
        let _ = writeln!(
            e,
            "{:<20} {:>7} {:>6} {:>7} {:>11} {:>8} {:>7} {:>9.2}",
            s.stage,
            s.counts.tasks,
            s.counts.ran,
            s.counts.cached,
            s.counts.quarantined,
            s.counts.skipped,
            s.counts.failed,
            s.duration_s
        );
    }
    for q in r.quarantined.iter().take(10) {
        let _ = writeln!(
            e,
            "quarantined: {} {}: {}{}{}",
            q.stage,
            q.episode.as_deref().unwrap_or("-"),
            q.item
                .file
                .as_deref()
                .map(|f| format!("{f}: "))
                .unwrap_or_default(),
            q.item
                .frame
                .map(|f| format!("frame {f}: "))
                .unwrap_or_default(),
            q.item.reason
        );
    }
    if r.quarantined.len() > 10 {
        let _ = writeln!(
            e,
            "… and {} more quarantined items (see the run report)",
            r.quarantined.len() - 10
        );
    }
    for f in &r.failures {
        let _ = writeln!(
            e,
            "FAILED: {} {}: {}",
            f.stage,
            f.episode.as_deref().unwrap_or("-"),
            f.message
        );
    }
    let _ = writeln!(
        e,
        "pipeline: {} in {:.2}s; run report: {}",
        r.status,
        r.duration_s,
        path.display()
    );
}

fn write_dag(plan: &Plan, dot: bool, out: &mut impl Write) -> Result<()> {
    let src_name = |s: &Src| match s {
        Src::Input(k) => format!("inputs.{}", plan.inputs[*k].name),
        Src::Stage { stage, port } => format!("{}.{}", plan.stages[*stage].name, port),
    };
    if dot {
        writeln!(out, "digraph pipeline {{")?;
        writeln!(out, "  rankdir=LR;")?;
        for i in &plan.inputs {
            writeln!(
                out,
                "  \"inputs.{}\" [shape=folder, label=\"{}\\n{} episodes\"];",
                i.name,
                i.name,
                i.episodes.len()
            )?;
        }
        for s in &plan.stages {
            let shape = if s.kind() == hp_core::StageKind::Map {
                "box"
            } else {
                "box3d"
            };
            writeln!(
                out,
                "  \"{}\" [shape={shape}, label=\"{}\\n({} v{}, {:?})\"];",
                s.name,
                s.name,
                s.desc.name,
                s.desc.version,
                s.kind()
            )?;
        }
        for s in &plan.stages {
            for p in &s.inputs {
                for src in &p.sources {
                    let from = match src {
                        Src::Input(k) => format!("inputs.{}", plan.inputs[*k].name),
                        Src::Stage { stage, .. } => plan.stages[*stage].name.clone(),
                    };
                    let label = match src {
                        Src::Input(_) => p.name.clone(),
                        Src::Stage { port, .. } => format!("{port} -> {}", p.name),
                    };
                    writeln!(out, "  \"{from}\" -> \"{}\" [label=\"{label}\"];", s.name)?;
                }
            }
        }
        writeln!(out, "}}")?;
        return Ok(());
    }
    for i in &plan.inputs {
        writeln!(
            out,
            "inputs.{} ({} episodes, {})",
            i.name,
            i.episodes.len(),
            i.schema
        )?;
    }
    for s in &plan.stages {
        // A matrix instance's point, inherited parameters named by their stage.
        let point: String = s.matrix.iter().map(|(k, v)| format!(" {k}={v}")).collect();
        writeln!(
            out,
            "{} = {} v{} ({:?}){}",
            s.name,
            s.desc.name,
            s.desc.version,
            s.kind(),
            if point.is_empty() {
                String::new()
            } else {
                format!(" at{point}")
            }
        )?;
        for p in &s.inputs {
            let srcs: Vec<String> = p.sources.iter().map(src_name).collect();
            writeln!(
                out,
                "  <- {} [{:?} {}] from {}",
                p.name,
                p.kind,
                p.schema,
                srcs.join(" + ")
            )?;
        }
        for o in &s.desc.outputs {
            writeln!(out, "  -> {} [{:?} {}]", o.name, o.kind, o.schema)?;
        }
    }
    Ok(())
}
