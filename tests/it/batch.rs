//! Batches: a map stage's ready episodes go to one process in groups of `batch`
//! (`run --batch`), while caching, quarantine, failures and commits stay per episode.

use std::path::Path;
use std::time::{Duration, Instant};

use crate::support::{CHAIN, Case, bin_dir};

/// A folder of wrappers for the two test stages that log every invocation's arguments
/// (one line per process, to `$HP_INVOCATIONS`) before running the real binary. One
/// folder for every case: the lock records a stage binary's digest.
pub(crate) fn counting_stages() -> std::path::PathBuf {
    let dir = Case::new("batch-wrappers").dir;
    for s in ["hp-test-map", "hp-test-reduce"] {
        let w = dir.join(s);
        std::fs::write(
            &w,
            format!(
                "#!/bin/sh\necho \"$*\" >> \"$HP_INVOCATIONS\"\nexec '{}' \"$@\"\n",
                bin_dir().join(s).display()
            ),
        )
        .unwrap();
        let mut perm = std::fs::metadata(&w).unwrap().permissions();
        std::os::unix::fs::PermissionsExt::set_mode(&mut perm, 0o755);
        std::fs::set_permissions(&w, perm).unwrap();
    }
    dir
}

pub(crate) fn processes(case: &Case, how: &str) -> usize {
    std::fs::read_to_string(case.dir.join("invocations.log"))
        .unwrap_or_default()
        .lines()
        .filter(|l| l.starts_with(how))
        .count()
}

#[test]
fn a_batch_runs_many_episodes_in_one_process_and_keeps_each_apart() {
    let single = Case::new("batch-single");
    let batched = Case::new("batch-many");
    for (c, batch) in [(&single, 1), (&batched, 8)] {
        c.episodes(40);
        // One bad episode (quarantined) and one that crashes (fails), both in a batch.
        c.write("raw/ep_13.txt", "1\nBAD\n");
        c.write("raw/ep_27.txt", "CRASH\n");
        c.manifest(&format!("{CHAIN}\n[pipeline]\nbatch = {batch}\n"));
    }
    let stages = counting_stages();
    for c in [&single, &batched] {
        let run = c
            .command(&["run", "--jobs", "2"])
            .env("PIPELINE_STAGE_PATH", &stages)
            .env("HP_INVOCATIONS", c.dir.join("invocations.log"))
            .output()
            .unwrap();
        assert_eq!(run.status.code(), Some(2), "the crash fails the run");
    }
    // 40 episodes at most 8 per process and at most half of a stage's prepared episodes
    // per process (2 workers: guided self-scheduling), so a stage's last few episodes
    // spread over both workers, down to one per process; `plus` takes `double`'s
    // episodes as their batches finish; the reduction is skipped (a failed upstream
    // task). Unbatched, one process per task (78).
    let batches = processes(&batched, "run --batch");
    let alone = processes(&batched, "run --job");
    assert!((10..=16).contains(&batches), "{batches} batch processes");
    assert!(
        alone <= 4 && batches + alone <= 18,
        "{alone} one-episode processes"
    );
    assert_eq!(processes(&single, "run --batch"), 0);
    assert_eq!(processes(&single, "run --job"), 40 + 38);
    for c in [&single, &batched] {
        let r = c.report();
        assert_eq!(r.ran_cached("double"), (40, 0));
        assert_eq!(r.count("double", "quarantined"), 1);
        assert_eq!(r.count("double", "failed"), 1);
        assert_eq!(r.ran_cached("plus"), (38, 0));
        let q = &r.quarantined()[0];
        assert_eq!(q["episode"], "ep_13");
        let f = &r.0["failures"][0];
        assert_eq!(f["episode"], "ep_27");
        assert!(
            f["message"].as_str().unwrap().contains("asked to crash"),
            "{f}"
        );
    }
    // The same outputs and lock file, batched or not.
    let fix = |c: &Case| c.write("raw/ep_27.txt", "27\n");
    fix(&single);
    fix(&batched);
    for c in [&single, &batched] {
        c.command(&["run"])
            .env("PIPELINE_STAGE_PATH", &stages)
            .env("HP_INVOCATIONS", c.dir.join("invocations.log"))
            .output()
            .unwrap();
        let r = c.report();
        assert_eq!(
            r.ran_cached("double"),
            (1, 39),
            "only the fixed episode reruns"
        );
    }
    assert_eq!(single.outputs(), batched.outputs());
}

/// Stage processes still alive whose command line names this case's folder.
fn batch_processes(dir: &Path) -> Vec<u32> {
    let needle = dir.to_string_lossy().to_string();
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline")) {
            let c = String::from_utf8_lossy(&cmd);
            if c.contains(&needle)
                && c.contains("--batch")
                && let Ok(pid) = e.file_name().to_string_lossy().parse()
            {
                pids.push(pid);
            }
        }
    }
    pids
}

#[test]
fn a_batch_process_killed_midway_keeps_what_it_finished() {
    let case = Case::new("batch-killed");
    let clean = Case::new("batch-killed-clean");
    for c in [&case, &clean] {
        c.episodes(12);
        c.manifest(&format!(
            "{}\n[pipeline]\nbatch = 12\n",
            CHAIN.replace(
                "params = { factor = 2 }",
                "params = { factor = 2, sleep_ms = 400 }"
            )
        ));
    }
    clean.pipeline(&["run"]).ok();
    // One worker: one process takes all 12 episodes (as many at once as it has cores).
    let mut run = case.command(&["run", "--jobs", "1"]).spawn().unwrap();
    let start = Instant::now();
    let pid = loop {
        if let Some(&p) = batch_processes(&case.dir).first() {
            break p;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "no batch process"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    // Past the first episodes, well before the last.
    std::thread::sleep(Duration::from_millis(1000));
    std::process::Command::new("kill")
        .args(["-KILL", &pid.to_string()])
        .status()
        .unwrap();
    let status = run.wait().unwrap();
    assert_eq!(status.code(), Some(2));
    let r = case.report();
    let (tried, _) = r.ran_cached("double");
    let failed = r.count("double", "failed");
    assert_eq!(tried, 12);
    let ran = tried - failed;
    assert!(
        (1..12).contains(&ran),
        "the episodes finished before the kill are committed: {ran} ran, {failed} failed"
    );
    let msg = r.0["failures"][0]["message"].as_str().unwrap().to_string();
    assert!(
        msg.contains("was killed by signal 9 before this episode of its batch of 12 finished"),
        "{msg}"
    );
    // The rerun does only what was lost, and ends where a clean run ends.
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().ran_cached("double"), (failed, ran));
    assert_eq!(case.outputs(), clean.outputs());
}

/// A stage process that crashes (SIGABRT, as libhdf5 does on some malformed files) in a
/// batch: the episodes it did not finish run again one per process, the one whose input
/// crashes the stage alone is quarantined naming the signal, the others are built; a
/// stage killed from outside (SIGKILL, above) stays a failure instead.
#[test]
fn an_episode_that_crashes_its_stage_is_quarantined_alone() {
    let case = Case::new("batch-crash");
    let clean = Case::new("batch-crash-clean");
    for c in [&case, &clean] {
        c.episodes(12);
        c.manifest(&format!("{CHAIN}\n[pipeline]\nbatch = 12\n"));
    }
    case.write("raw/ep_5.txt", "1\nABORT\n");
    clean.write("raw/ep_5.txt", "1\nBAD\n");
    let stages = counting_stages();
    for c in [&case, &clean] {
        let run = c
            .command(&["run", "--jobs", "1"])
            .env("PIPELINE_STAGE_PATH", &stages)
            .env("HP_INVOCATIONS", c.dir.join("invocations.log"))
            .output()
            .unwrap();
        assert_eq!(
            run.status.code(),
            Some(0),
            "a quarantine does not fail the run: {}",
            String::from_utf8_lossy(&run.stderr)
        );
    }
    let r = case.report();
    assert_eq!(r.ran_cached("double"), (12, 0));
    assert_eq!(r.count("double", "quarantined"), 1);
    assert_eq!(r.count("double", "failed"), 0);
    assert_eq!(r.ran_cached("plus"), (11, 0));
    let q = &r.quarantined()[0];
    assert_eq!(q["episode"], "ep_5");
    let reason = q["reason"].as_str().unwrap();
    assert!(
        reason.contains("the stage crashed (SIGABRT) on this episode, alone in its own process")
            && reason.contains("logs/"),
        "{reason}"
    );
    // The same batch processes as the clean run (one per map stage), and besides them
    // the episodes the crashed batch had not finished, one process each.
    assert_eq!(
        processes(&case, "run --batch"),
        processes(&clean, "run --batch")
    );
    assert!(
        processes(&case, "run --job") > processes(&clean, "run --job"),
        "the crashed episode ran alone"
    );
    // Everything else equals a run where that episode was quarantined for bad input.
    let lock = std::fs::read_to_string(case.dir.join("build/pipeline.lock")).unwrap();
    assert!(lock.contains("SIGABRT"), "the verdict is in the lock");
    assert!(
        !lock.contains(&*case.dir.to_string_lossy()),
        "no machine path in the lock"
    );
    // (the lock aside: that episode's input and reason differ).
    let built = |c: &Case| {
        let mut o = c.outputs();
        o.remove("pipeline.lock");
        o
    };
    assert!(built(&case) == built(&clean), "the outputs differ");
    // The verdict is cached: a rerun runs nothing.
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().ran_cached("double"), (0, 12));
}
