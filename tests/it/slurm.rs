//! The Slurm executor against a real cluster (`scripts/slurm-up.sh`: slurmctld + slurmd +
//! munged on loopback). Ignored in a plain `cargo test`, since they need that cluster;
//! `scripts/test.sh` brings it up and runs them with `--ignored slurm::`. Without
//! `SLURM_CONF` they fail, not pass.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::support::{CHAIN, Case};

const NEEDS: &str = "needs a Slurm cluster: scripts/slurm-up.sh, then `cargo test -- --ignored slurm::` (scripts/test.sh does both)";

/// CHAIN with Slurm resources: the defaults, and a stage of its own asking for 2 CPUs;
/// one job per task (`[slurm] batch = 1`; [`chain_in_batches`] for batch jobs).
fn chain_on_slurm(extra_double_params: &str) -> String {
    format!("{}batch = 1\n", chain_with_slurm(extra_double_params))
}

fn chain_with_slurm(extra_double_params: &str) -> String {
    let m = CHAIN.replace(
        "params = { factor = 2 }",
        &format!(
            "params = {{ factor = 2{extra_double_params} }}\nslurm = {{ cpus = 2, time = \"10\" }}"
        ),
    );
    format!("{m}\n[slurm]\npartition = \"debug\"\ntime = \"5\"\nmem = \"500M\"\nretries = 1\n")
}

fn cluster() {
    assert!(
        std::env::var_os("SLURM_CONF").is_some(),
        "SLURM_CONF is not set: {NEEDS}"
    );
    let out = Command::new("sinfo")
        .args(["-h", "-o", "%T"])
        .output()
        .expect("sinfo runs (Slurm's client tools installed)");
    assert!(out.status.success(), "sinfo: {out:?} ({NEEDS})");
}

/// The jobs the run's work folders name (`.hp/slurm/<key>/slurm.json`).
fn job_ids(case: &Case) -> Vec<u64> {
    let dir = case.dir.join("build/.hp/slurm");
    let mut ids = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        if let Ok(b) = std::fs::read(e.path().join("slurm.json")) {
            let v: Value = serde_json::from_slice(&b).unwrap();
            ids.push(v["job"].as_u64().unwrap());
        }
    }
    ids.sort_unstable();
    ids
}

/// (state, name) of each job id, from slurmctld (finished jobs stay for `MinJobAge`).
fn job_states(ids: &[u64]) -> Vec<(u64, String, String)> {
    if ids.is_empty() {
        return Vec::new();
    }
    let list: Vec<String> = ids.iter().map(u64::to_string).collect();
    squeue(&["-j", &list.join(",")])
}

/// Every job whose name is in `names` (all states).
fn jobs_named(names: &[String]) -> Vec<(u64, String, String)> {
    squeue(&["-n", &names.join(",")])
}

/// (id, state, name) of the jobs `squeue` lists in every state for `select`.
fn squeue(select: &[&str]) -> Vec<(u64, String, String)> {
    let out = Command::new("squeue")
        .args(["-h", "-t", "all", "-o", "%i %T %j"])
        .args(select)
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            Some((w.next()?.parse().ok()?, w.next()?.into(), w.next()?.into()))
        })
        .collect()
}

fn wait_for(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn slurm_dir_is_empty(case: &Case) -> bool {
    let d: PathBuf = case.dir.join("build/.hp/slurm");
    std::fs::read_dir(&d).map_or(true, |mut r| r.next().is_none())
}

/// Stage processes still alive whose command line names this case's folder.
fn stage_processes_of(dir: &Path) -> Vec<String> {
    let needle = dir.to_string_lossy().to_string();
    let mut left = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline"))
            && String::from_utf8_lossy(&cmd).contains(&needle)
            && String::from_utf8_lossy(&cmd).contains("hp-test-")
        {
            left.push(String::from_utf8_lossy(&cmd).replace('\0', " "));
        }
    }
    left
}

#[test]
#[ignore = "needs a Slurm cluster: scripts/slurm-up.sh, then `cargo test -- --ignored slurm::` (scripts/test.sh does both)"]
fn a_slurm_run_equals_a_local_run_byte_for_byte() {
    cluster();
    let local = Case::new("slurm-eq-local");
    let remote = Case::new("slurm-eq-slurm");
    for c in [&local, &remote] {
        c.episodes(5);
        c.manifest(&chain_on_slurm(""));
    }
    local.pipeline(&["run"]).ok();
    let r = remote.pipeline(&["run", "--executor", "slurm"]).ok();
    assert!(r.stderr.contains("5 ran"), "{}", r.stderr);
    assert_eq!(
        local.outputs(),
        remote.outputs(),
        "outputs and lock file differ between the local and the Slurm run"
    );
    // Each task was one job, asking for what the manifest says: `double` 2 CPUs (its
    // thread budget), the others the default 1.
    let rep = remote.report();
    let threads = |stage: &str| {
        rep.0["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["stage"] == stage)
            .unwrap()["counters"]["rayon_threads"]
            .clone()
    };
    assert_eq!(threads("double"), 5 * 2);
    assert_eq!(threads("plus"), 5);
    assert!(slurm_dir_is_empty(&remote), "work folders left behind");
    // A second run is all cache hits, submitting nothing.
    let again = remote.pipeline(&["run", "--executor", "slurm"]).ok();
    assert!(again.stderr.contains("nothing to do"), "{}", again.stderr);
}

/// Four episodes on Slurm under `manifest`: ep_1 fails its first attempt, ep_2 every
/// attempt. Checks what both retry tests share (ep_1 built on its retry, ep_2 the one
/// failure, the run's exit 2) and gives back the run's stderr and report.
fn run_flaky_and_crashing(case: &Case, manifest: &str) -> (String, crate::support::Report) {
    let flaky = case.dir.join("flaky-memory");
    std::fs::create_dir_all(&flaky).unwrap();
    case.episodes(4);
    case.write("raw/ep_1.txt", "1\nFLAKY\n2\n");
    case.write("raw/ep_2.txt", "CRASH\n");
    case.manifest(manifest);
    let run = case
        .command(&["run", "--executor", "slurm"])
        .env("HP_TEST_FLAKY_DIR", &flaky)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr).to_string();
    assert_eq!(run.status.code(), Some(2), "{stderr}");
    let r = case.report();
    assert!(flaky.join("ep_1").exists());
    assert_eq!(r.count("double", "failed"), 1, "{stderr}");
    assert_eq!(r.ran_cached("plus"), (3, 0));
    assert_eq!(
        case.read("build/out/plus/episodes/ep_1/values.txt"),
        "3\n5\n",
        "the retried episode's output"
    );
    assert_eq!(r.0["failures"][0]["episode"], "ep_2");
    (stderr, r)
}

#[test]
#[ignore = "needs a Slurm cluster: scripts/slurm-up.sh, then `cargo test -- --ignored slurm::` (scripts/test.sh does both)"]
fn a_failing_slurm_task_is_retried_then_reported_with_its_log() {
    cluster();
    let case = Case::new("slurm-retry");
    // ep_1 failed once, then passed on its retry; ep_2 crashed on both attempts.
    let (_, r) = run_flaky_and_crashing(&case, &chain_on_slurm(""));
    let f = &r.0["failures"][0];
    let msg = f["message"].as_str().unwrap();
    assert!(
        msg.contains("attempt 2 of 2") && msg.contains("ended FAILED, exit code 2"),
        "{msg}"
    );
    let log = case.read("build/logs/double/ep_2.log");
    assert!(
        log.contains("slurm attempt 1 of 2") && log.contains("slurm attempt 2 of 2"),
        "{log}"
    );
    assert_eq!(log.matches("asked to crash").count(), 2, "{log}");
    assert!(msg.contains("logs/double/ep_2.log"), "{msg}");
    assert!(slurm_dir_is_empty(&case));
}

#[test]
#[ignore = "needs a Slurm cluster: scripts/slurm-up.sh, then `cargo test -- --ignored slurm::` (scripts/test.sh does both)"]
fn ctrl_c_cancels_every_submitted_job_and_leaves_nothing_behind() {
    cluster();
    let case = Case::new("slurm-cancel");
    case.episodes(4);
    case.manifest(&chain_on_slurm(", sleep_ms = 60000"));
    let mut child = case
        .command(&["run", "--executor", "slurm"])
        .spawn()
        .unwrap();
    let mut ids = Vec::new();
    wait_for("a running job", Duration::from_secs(60), || {
        ids = job_ids(&case);
        job_states(&ids).iter().any(|(_, st, _)| st == "RUNNING")
    });
    let submitted = job_ids(&case);
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let start = Instant::now();
    let code = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s.code();
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "pipeline did not stop on SIGINT"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(code, Some(130));
    let states = job_states(&submitted);
    assert_eq!(states.len(), submitted.len(), "{states:?}");
    assert!(
        states.iter().all(|(_, st, _)| st == "CANCELLED"),
        "every submitted job cancelled: {states:?}"
    );
    assert!(slurm_dir_is_empty(&case), "work folders left behind");
    wait_for(
        "the stage processes to end",
        Duration::from_secs(10),
        || stage_processes_of(&case.dir).is_empty(),
    );
    // Nothing of the cancelled tasks was committed; a rerun builds everything.
    let r = case.report();
    assert_eq!(r.count("double", "failed"), 4);
    assert!(!case.dir.join("build/out/double").exists());
}

#[test]
#[ignore = "needs a Slurm cluster: scripts/slurm-up.sh, then `cargo test -- --ignored slurm::` (scripts/test.sh does both)"]
fn a_killed_orchestrator_reattaches_to_its_jobs_instead_of_resubmitting() {
    cluster();
    let clean = Case::new("slurm-reattach-clean");
    let case = Case::new("slurm-reattach");
    for c in [&clean, &case] {
        c.episodes(3);
        c.manifest(&chain_on_slurm(", sleep_ms = 4000"));
    }
    clean.pipeline(&["run"]).ok();
    let mut child = case
        .command(&["run", "--executor", "slurm", "--jobs", "3"])
        .spawn()
        .unwrap();
    let mut first = Vec::new();
    wait_for("three submitted jobs", Duration::from_secs(60), || {
        first = job_ids(&case);
        first.len() == 3
    });
    child.kill().unwrap();
    child.wait().unwrap();
    let names: Vec<String> = job_states(&first)
        .into_iter()
        .map(|(_, _, name)| name)
        .collect();
    assert_eq!(names.len(), 3);
    // The jobs outlive the orchestrator; the rerun waits for them.
    let r = case.pipeline(&["run", "--executor", "slurm"]).ok();
    assert!(r.stderr.contains("reattached to slurm job"), "{}", r.stderr);
    let all = jobs_named(&names);
    assert_eq!(
        all.len(),
        3,
        "one job per `double` task, none submitted again: {all:?}"
    );
    assert!(all.iter().all(|(_, st, _)| st == "COMPLETED"), "{all:?}");
    assert_eq!(clean.outputs(), case.outputs());
    assert!(slurm_dir_is_empty(&case));
}

/// CHAIN on Slurm with `[slurm] batch = 4`: map tasks go four episodes to a job.
fn chain_in_batches(extra_double_params: &str) -> String {
    format!("{}batch = 4\n", chain_with_slurm(extra_double_params))
}

#[test]
#[ignore = "needs a Slurm cluster: scripts/slurm-up.sh, then `cargo test -- --ignored slurm::` (scripts/test.sh does both)"]
fn slurm_batches_run_many_episodes_per_job_and_equal_a_local_run() {
    cluster();
    let local = Case::new("slurm-batch-local");
    let remote = Case::new("slurm-batch-slurm");
    for c in [&local, &remote] {
        c.episodes(10);
        c.manifest(&chain_in_batches(""));
    }
    local.pipeline(&["run"]).ok();
    let stages = crate::batch::counting_stages();
    let run = remote
        .command(&["run", "--executor", "slurm"])
        .env("PIPELINE_STAGE_PATH", &stages)
        .env("HP_INVOCATIONS", remote.dir.join("invocations.log"))
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // 10 episodes at 4 per job: 3 batch jobs for `double`, 3 for `plus` (whatever
    // finished together), and the reduction's one job.
    assert_eq!(crate::batch::processes(&remote, "run --batch"), 6);
    assert_eq!(crate::batch::processes(&remote, "run --job"), 1);
    let r = remote.report();
    assert_eq!(r.ran_cached("double"), (10, 0));
    assert_eq!(r.ran_cached("plus"), (10, 0));
    // The wrappers are other binaries than the local run's: the lock's `binary` digests
    // differ, everything else is equal.
    let built = |c: &Case| {
        let mut o = c.outputs();
        o.remove("pipeline.lock");
        o
    };
    assert!(built(&local) == built(&remote), "outputs differ");
    assert!(slurm_dir_is_empty(&remote), "work folders left behind");
}

#[test]
#[ignore = "needs a Slurm cluster: scripts/slurm-up.sh, then `cargo test -- --ignored slurm::` (scripts/test.sh does both)"]
fn a_slurm_batch_retries_only_its_failed_episodes() {
    cluster();
    let case = Case::new("slurm-batch-retry");
    // One batch job of 4; then ep_1 and ep_2 again in a batch of 2.
    let (stderr, _) = run_flaky_and_crashing(&case, &chain_in_batches(""));
    assert!(
        stderr.contains("2 of its 4 tasks not done: submitting them again"),
        "{stderr}"
    );
    let log = case.read("build/logs/double/ep_2.log");
    assert!(
        log.contains("slurm attempt 1 of 2 (a batch of 4)")
            && log.contains("slurm attempt 2 of 2 (a batch of 2)"),
        "{log}"
    );
    assert_eq!(log.matches("asked to crash").count(), 2, "{log}");
    assert!(slurm_dir_is_empty(&case));
}

#[test]
#[ignore = "needs a Slurm cluster: scripts/slurm-up.sh, then `cargo test -- --ignored slurm::` (scripts/test.sh does both)"]
fn a_killed_orchestrator_reattaches_to_its_batch_jobs() {
    cluster();
    let clean = Case::new("slurm-batch-reattach-clean");
    let case = Case::new("slurm-batch-reattach");
    for c in [&clean, &case] {
        c.episodes(3);
        c.manifest(&chain_in_batches(", sleep_ms = 3000"));
    }
    clean.pipeline(&["run"]).ok();
    let mut child = case
        .command(&["run", "--executor", "slurm"])
        .spawn()
        .unwrap();
    // Three tasks' state files, all naming the one batch job.
    let mut first = Vec::new();
    wait_for(
        "the batch job named by 3 tasks",
        Duration::from_secs(60),
        || {
            first = job_ids(&case);
            first.len() == 3
        },
    );
    child.kill().unwrap();
    child.wait().unwrap();
    first.dedup();
    assert_eq!(
        first.len(),
        1,
        "one batch job for the 3 episodes: {first:?}"
    );
    let names: Vec<String> = job_states(&first)
        .into_iter()
        .map(|(_, _, name)| name)
        .collect();
    let r = case.pipeline(&["run", "--executor", "slurm"]).ok();
    assert!(
        r.stderr.contains("reattached to slurm batch job"),
        "{}",
        r.stderr
    );
    let all = jobs_named(&names);
    assert_eq!(
        all.len(),
        1,
        "the batch job was not submitted again: {all:?}"
    );
    assert!(all.iter().all(|(_, st, _)| st == "COMPLETED"), "{all:?}");
    assert_eq!(clean.outputs(), case.outputs());
    assert!(slurm_dir_is_empty(&case));
}
