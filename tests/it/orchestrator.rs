//! `pipeline` end to end: caching, reruns, kills, bad manifests, quarantine, locking.

use std::time::{Duration, Instant};

use serde_json::Value;

use crate::support::{CHAIN, Case};

#[test]
fn a_second_identical_run_does_no_stage_work() {
    let case = Case::new("second-run");
    case.episodes(5);
    case.manifest(CHAIN);
    case.pipeline(&["run", "--jobs", "1"]).ok();
    let first = case.report();
    assert_eq!(first.total("ran"), 11);
    // With one job at a time, each stage process gets every core for its thread pools.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as u64;
    assert_eq!(first.0["stages"][0]["counters"]["rayon_threads"], 5 * cores);
    assert_eq!(
        case.read("build/out/sum/summary/summary.json"),
        r#"{"count":5,"episodes":{"ep_0":9.0,"ep_1":15.0,"ep_2":21.0,"ep_3":27.0,"ep_4":33.0},"per_task":{"pour":5},"total":105.0}"#
    );
    let second = case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!(r.total("ran"), 0);
    assert_eq!(r.total("cached"), 11);
    assert_eq!(r.0["did_work"], false);
    assert!(second.stderr.contains("nothing to do"), "{}", second.stderr);
    let status = case.pipeline(&["status"]).ok();
    assert_eq!(
        status.stdout.matches("fresh").count(),
        3,
        "{}",
        status.stdout
    );
    assert!(!status.stdout.contains("binary changed"));

    // A rebuilt stage binary with an unchanged version is provenance, not a key change:
    // still fresh, with a note.
    let lock_path = case.dir.join("build/pipeline.lock");
    let mut lock: Value = serde_json::from_str(&case.read("build/pipeline.lock")).unwrap();
    lock["stages"]["plus"]["binary"] = Value::String("0".repeat(64));
    std::fs::write(&lock_path, serde_json::to_string_pretty(&lock).unwrap()).unwrap();
    let status = case.pipeline(&["status"]).ok();
    let plus = status
        .stdout
        .lines()
        .find(|l| l.starts_with("plus"))
        .unwrap();
    assert!(
        plus.contains("fresh") && plus.contains("binary changed"),
        "{plus}"
    );
}

/// A run reads the old lock from its index (`.hp/lock.index`), which copies the lock
/// file: removed, damaged, or older than a lock edited by hand, it is made again from
/// the JSON, and the run acts on the JSON.
#[test]
fn the_lock_index_follows_the_lock_file() {
    let case = Case::new("lock-index");
    case.episodes(5);
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    let lock_path = case.dir.join("build/pipeline.lock");
    let lock = case.read("build/pipeline.lock");
    let index = case.dir.join("build/.hp/lock.index");
    assert!(index.is_file());
    // The reduction's members file, written by the planner before its work folder was
    // made, was moved there: nothing is left in `.hp/tmp`.
    let tmp: Vec<_> = std::fs::read_dir(case.dir.join("build/.hp/tmp"))
        .unwrap()
        .collect();
    assert!(tmp.is_empty(), "{tmp:?}");
    for damage in ["removed", "a byte flipped", "cut short"] {
        let bytes = std::fs::read(&index).unwrap();
        match damage {
            "removed" => std::fs::remove_file(&index).unwrap(),
            "a byte flipped" => {
                let mut b = bytes;
                let i = b.len() / 2;
                b[i] ^= 0xff;
                std::fs::write(&index, b).unwrap();
            }
            _ => std::fs::write(&index, &bytes[..bytes.len() / 2]).unwrap(),
        }
        case.pipeline(&["run"]).ok();
        let r = case.report();
        assert_eq!((r.total("ran"), r.total("cached")), (0, 11), "{damage}");
        assert_eq!(case.read("build/pipeline.lock"), lock, "{damage}");
        assert!(index.is_file(), "{damage}: written again");
    }
    // No `.hp/tmp` files of new indexes left behind.
    let left: Vec<String> = std::fs::read_dir(case.dir.join("build/.hp"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.contains("lock.index.tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");

    // An episode's entry removed by hand: the run sees it gone (an index still naming it
    // would keep the lock as edited), takes the task from the run cache, and writes the
    // entry back.
    let mut v: Value = serde_json::from_str(&lock).unwrap();
    let tasks = v["stages"]["double"]["tasks"].as_object_mut().unwrap();
    assert!(tasks.remove("ep_3").is_some());
    std::fs::write(&lock_path, serde_json::to_string_pretty(&v).unwrap() + "\n").unwrap();
    case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!((r.total("ran"), r.total("cached")), (0, 11));
    assert_eq!(case.read("build/pipeline.lock"), lock);
    // Tasks out of name order (an entry renamed by hand, `ep_9` first): not read as a
    // stream but whole, as before; the run drops `ep_9`, serves `ep_0` from the run
    // cache, and puts the lock right.
    let edited = lock.replacen("\"ep_0\": {", "\"ep_9\": {", 1);
    assert_ne!(edited, lock);
    std::fs::write(&lock_path, &edited).unwrap();
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().total("ran"), 0);
    assert_eq!(case.read("build/pipeline.lock"), lock);
    // The index written then serves the next run, which changes nothing: neither file
    // is written again.
    let stamp = |p: &std::path::Path| {
        use std::os::unix::fs::MetadataExt;
        let m = std::fs::metadata(p).unwrap();
        (m.ino(), m.mtime_nsec(), m.mtime())
    };
    let before = (stamp(&lock_path), stamp(&index));
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().total("ran"), 0);
    assert_eq!((stamp(&lock_path), stamp(&index)), before);
}
#[test]
fn a_process_that_runs_alone_gets_every_core() {
    // One episode at `--jobs 4`: each stage's one task starts with nothing else running,
    // prepared or ready, so nothing can run beside it until it ends: every core, not
    // a fourth of them.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as u64;
    assert!(
        cores >= 2,
        "this test needs two cores to tell a share from all"
    );
    let case = Case::new("alone");
    case.episodes(1);
    case.manifest(CHAIN);
    case.pipeline(&["run", "--jobs", "4"]).ok();
    let r = case.report();
    assert_eq!(r.0["stages"][0]["counters"]["rayon_threads"], cores);
    // Five episodes at `--jobs 4` on the same cores: the first ones start beside each
    // other with their share (a fourth of the cores, at least one).
    let case = Case::new("alone-not");
    case.episodes(5);
    case.manifest(CHAIN);
    case.pipeline(&["run", "--jobs", "4"]).ok();
    let r = case.report();
    let share = (cores / 4).max(1);
    let got = r.0["stages"][0]["counters"]["rayon_threads"]
        .as_u64()
        .unwrap();
    assert!(
        got < 5 * cores && got >= 5 * share,
        "{got}: 5 tasks, share {share}"
    );
}

#[test]
fn changing_one_episode_reruns_only_its_map_work_and_the_reductions() {
    let case = Case::new("one-episode");
    case.episodes(6);
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();

    case.write("raw/ep_3.txt", "100\n");
    let status = case.pipeline(&["status"]).ok();
    assert!(
        status
            .stdout
            .contains("double  stale  1 of 6 tasks: episode `ep_3`: input `episodes` changed"),
        "{}",
        status.stdout
    );
    case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!(r.ran_cached("double"), (1, 5));
    assert_eq!(r.ran_cached("plus"), (1, 5));
    assert_eq!(r.ran_cached("sum"), (1, 0));

    // A new capture: only its own map work, then the reduction.
    case.write("raw/ep_9.txt", "1\n");
    let status = case.pipeline(&["status", "sum"]).ok();
    assert!(
        status.stdout.contains("episode `ep_9`: new episode"),
        "{}",
        status.stdout
    );
    case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!(r.ran_cached("double"), (1, 6));
    assert_eq!(r.ran_cached("plus"), (1, 6));
    assert_eq!(r.ran_cached("sum"), (1, 0));
    assert!(
        case.read("build/out/sum/summary/summary.json")
            .contains(r#""count":7"#)
    );

    // Touching a file without changing it is no change (content hashes, not mtimes).
    let p = case.dir.join("raw/ep_0.txt");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, bytes).unwrap();
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().total("ran"), 0);
}

#[test]
fn changing_one_parameter_reruns_exactly_the_affected_stages() {
    let case = Case::new("one-param");
    case.episodes(4);
    let two_branches = format!(
        "{CHAIN}\n[stages.triple]\nuses = \"hp-test-map\"\ninputs = {{ episodes = \"inputs.raw\" }}\nparams = {{ factor = 3 }}\n\n[stages.sum3]\nuses = \"hp-test-reduce\"\ninputs = {{ episodes = \"triple.episodes\" }}\n"
    );
    case.manifest(&two_branches);
    case.pipeline(&["run"]).ok();

    case.manifest(&two_branches.replace("factor = 1, offset = 1", "factor = 1, offset = 5"));
    let status = case.pipeline(&["status"]).ok();
    let lines: Vec<&str> = status.stdout.lines().collect();
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("double ") && l.ends_with("fresh")),
        "{}",
        status.stdout
    );
    assert!(
        lines.iter().any(|l| l.starts_with("plus ")
            && l.contains("stale  4 of 4 tasks: parameter `offset` changed: 1.0 -> 5.0")),
        "{}",
        status.stdout
    );
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("sum ") && l.contains("upstream `plus` is stale")),
        "{}",
        status.stdout
    );
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("triple ") && l.ends_with("fresh"))
    );
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("sum3 ") && l.ends_with("fresh"))
    );

    case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!(r.ran_cached("double"), (0, 4));
    assert_eq!(r.ran_cached("plus"), (4, 0));
    assert_eq!(r.ran_cached("sum"), (1, 0));
    assert_eq!(r.ran_cached("triple"), (0, 4));
    assert_eq!(r.ran_cached("sum3"), (0, 1));

    // A parameter that does not change the bytes: its stage reruns, and everything
    // downstream is a cache hit on the unchanged content (early cut-off).
    case.manifest(
        &two_branches
            .replace("factor = 1, offset = 1", "factor = 1, offset = 5")
            .replace(
                "params = { factor = 2 }",
                "params = { factor = 2, sleep_ms = 1 }",
            ),
    );
    case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!(r.ran_cached("double"), (4, 0));
    assert_eq!(r.ran_cached("plus"), (0, 4));
    assert_eq!(r.ran_cached("sum"), (0, 1));

    // `run <stage>` runs that stage and what is upstream of it, nothing else.
    case.manifest(
        &two_branches
            .replace("factor = 3", "factor = 4")
            .replace("factor = 2 }", "factor = 7 }"),
    );
    case.pipeline(&["run", "sum3"]).ok();
    let r = case.report();
    assert_eq!(r.ran_cached("triple"), (4, 0));
    assert_eq!(r.ran_cached("sum3"), (1, 0));
    assert!(
        r.0["stages"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| s["stage"] != "double")
    );
    let status = case.pipeline(&["status"]).ok();
    assert!(
        status
            .stdout
            .contains("parameter `factor` changed: 2.0 -> 7.0"),
        "{}",
        status.stdout
    );

    // --force reruns even fresh work.
    case.pipeline(&["run", "--force", "sum3"]).ok();
    assert_eq!(case.report().ran_cached("triple"), (4, 0));
}

fn slow_chain() -> String {
    CHAIN.replace(
        "params = { factor = 2 }",
        "params = { factor = 2, sleep_ms = 150 }",
    )
}

#[test]
fn a_run_killed_mid_stage_resumes_to_byte_identical_outputs() {
    let clean_a = Case::new("kill-clean-a");
    let clean_b = Case::new("kill-clean-b");
    let killed = Case::new("kill-killed");
    for c in [&clean_a, &clean_b, &killed] {
        c.episodes(8);
        c.manifest(&slow_chain());
    }
    clean_a.pipeline(&["run", "--jobs", "2"]).ok();
    clean_b.pipeline(&["run", "--jobs", "1"]).ok();
    assert_eq!(
        clean_a.outputs(),
        clean_b.outputs(),
        "two clean runs differ"
    );

    let mut child = killed.command(&["run", "--jobs", "2"]).spawn().unwrap();
    // Wait until some, not all, of the first stage has been committed.
    let runs = killed.dir.join("build/.hp/runs.log");
    let start = Instant::now();
    loop {
        let n = count_records(&runs);
        if n >= 2 || start.elapsed() > Duration::from_secs(20) {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(
        count_records(&runs) < 17,
        "the run finished before it was killed"
    );
    // Nothing half-written is visible: no lock file or view yet, or complete ones.
    assert!(!killed.dir.join("build/out/sum").exists());

    killed.pipeline(&["run", "--jobs", "2"]).ok();
    let r = killed.report();
    assert!(
        r.ran_cached("double").1 >= 1,
        "the rerun reused finished work"
    );
    assert_eq!(
        killed.outputs(),
        clean_a.outputs(),
        "resumed run differs from a clean one"
    );
    assert!(
        std::fs::read_dir(killed.dir.join("build/.hp/tmp"))
            .unwrap()
            .next()
            .is_none(),
        "work folders are cleared"
    );
}

/// The run records in a build root's run cache (`.hp/runs.log`): each is one frame
/// holding its `hp.run-record/1` JSON, whole or (a killed write) cut short.
fn count_records(log: &std::path::Path) -> usize {
    let bytes = std::fs::read(log).unwrap_or_default();
    let needle = br#"{"schema":"hp.run-record/1""#;
    bytes.windows(needle.len()).filter(|w| w == needle).count()
}

#[test]
fn bad_manifests_exit_1_naming_the_file_and_line() {
    let case = Case::new("bad-manifests");
    case.episodes(2);
    let base = CHAIN;
    let cases: Vec<(&str, String, usize, &str)> = vec![
        (
            "unknown stage",
            base.replace("uses = \"hp-test-reduce\"", "uses = \"hp-nope\""),
            20,
            "unknown stage `hp-nope`",
        ),
        (
            "unknown parameter",
            base.replace("factor = 2", "factr = 2"),
            12,
            "unknown parameter `factr`",
        ),
        (
            "mistyped parameter",
            base.replace("factor = 2", "factor = \"two\""),
            12,
            "parameter `factor`: expected float, found string",
        ),
        (
            "mistyped int",
            base.replace("factor = 2", "factor = 2, sleep_ms = 1.5"),
            12,
            "parameter `sleep_ms`: expected int, found float",
        ),
        (
            "missing input path",
            base.replace(
                "glob = \"raw/*.txt\"",
                "paths = [\"raw/ep_0.txt\", \"raw/nope.txt\"]",
            ),
            5,
            "missing input path `raw/nope.txt`",
        ),
        (
            "glob matches nothing",
            base.replace("raw/*.txt", "raw/*.hdf5"),
            5,
            "matches nothing",
        ),
        (
            "cycle",
            base.replace("episodes = \"inputs.raw\"", "episodes = \"plus.episodes\""),
            9,
            "cycle: double -> plus -> double",
        ),
        (
            "schema mismatch",
            base.replace("schema = \"test.numbers/1\"", "schema = \"test.images/1\""),
            11,
            "schema mismatch: port `episodes` of `double` expects `test.numbers/1`, but `inputs.raw` produces `test.images/1`",
        ),
        (
            "path escapes the root",
            base.replace("raw/*.txt", "../../*.txt"),
            5,
            "escapes the project root",
        ),
        (
            "companion climbs out",
            base.replace(
                "glob = \"raw/*.txt\"",
                "glob = \"raw/*.txt\"\nwith = { meta = \"../../{stem}.json\" }",
            ),
            6,
            "companion `meta` of input `raw`: `../../{stem}.json` leaves the episode's folder",
        ),
        (
            "absolute companion",
            base.replace(
                "glob = \"raw/*.txt\"",
                "glob = \"raw/*.txt\"\nwith = { meta = \"/etc/passwd\" }",
            ),
            6,
            "`/etc/passwd` leaves the episode's folder",
        ),
        (
            "build escapes the root",
            format!("{base}\n[pipeline]\nbuild = \"../elsewhere\"\n"),
            24,
            "`build`: path `../elsewhere` escapes the project root",
        ),
        (
            "unknown port",
            base.replace(
                "inputs = { episodes = \"plus.episodes\" }",
                "inputs = { episodes = \"plus.episodes\", extra = \"inputs.raw\" }",
            ),
            21,
            "has no input port `extra`",
        ),
        (
            "unknown source stage",
            base.replace("double.episodes", "dubble.episodes"),
            16,
            "no stage named `dubble`",
        ),
        (
            "unknown label",
            base.replace("task = \"pour\"", "tsk = \"pour\""),
            7,
            "unknown label `tsk`",
        ),
        (
            "bad placement",
            base.replace("task = \"pour\"", "placement = 9"),
            7,
            "integer 0..=8",
        ),
        (
            "an artifact into an episode port",
            format!(
                "{base}\n[stages.after]\nuses = \"hp-test-map\"\ninputs = {{ episodes = \"sum.summary\" }}\n"
            ),
            25,
            "port `episodes` takes episodes (from an input or a map stage), but `sum.summary` gives an artifact",
        ),
        (
            "unknown top-level key",
            format!("{base}\n[extra]\nx = 1\n"),
            23,
            "unknown field `extra`",
        ),
        (
            "a Slurm value sbatch would split",
            format!("{base}\n[slurm]\npartition = \"gpu a100\"\n"),
            23,
            "`slurm.partition` = \"gpu a100\": one word",
        ),
        (
            "Slurm batches of no episode",
            format!("{base}\n[slurm]\nbatch = 0\n"),
            23,
            "`slurm.batch` must be at least 1",
        ),
        (
            "a stage's Slurm table with no CPU",
            base.replace(
                "params = { factor = 2 }",
                "params = { factor = 2 }\nslurm = { cpus = 0 }",
            ),
            13,
            "`slurm.cpus` must be at least 1",
        ),
        (
            "an unknown Slurm resource",
            base.replace(
                "params = { factor = 2 }",
                "params = { factor = 2 }\nslurm = { gpus = 1 }",
            ),
            13,
            "unknown field `gpus`",
        ),
        (
            "TOML syntax",
            format!("{base}\n[stages.broken\n"),
            23,
            "unclosed table",
        ),
    ];
    for (what, text, line, needle) in cases {
        case.manifest(&text);
        let r = case.pipeline(&["run"]);
        assert_eq!(r.code, 1, "{what}: exit code; stderr: {}", r.stderr);
        let want = format!("m.toml:{line}:");
        assert!(
            r.stderr.contains(&want),
            "{what}: expected `{want}` in: {}",
            r.stderr
        );
        assert!(
            r.stderr.contains(needle),
            "{what}: expected `{needle}` in: {}",
            r.stderr
        );
        assert!(
            !case.dir.join("build/out").exists(),
            "{what}: nothing may run"
        );
    }
    // An unknown stage named on the command line is bad input too.
    case.manifest(CHAIN);
    let r = case.pipeline(&["run", "nosuch"]);
    assert_eq!(r.code, 1);
    assert!(r.stderr.contains("no stage `nosuch`"), "{}", r.stderr);
}

#[test]
fn a_bad_episode_is_quarantined_and_the_rest_complete() {
    let case = Case::new("quarantine");
    case.episodes(5);
    case.write("raw/ep_2.txt", "1\n2\nBAD\n");
    case.manifest(CHAIN);
    let run = case.pipeline(&["run"]).ok();
    assert!(
        run.stderr.contains("quarantined: double ep_2"),
        "{}",
        run.stderr
    );
    let r = case.report();
    assert_eq!(r.count("double", "quarantined"), 1);
    assert_eq!(r.count("plus", "skipped"), 1);
    assert_eq!(r.ran_cached("plus"), (4, 0));
    let q = &r.0["quarantined"][0];
    assert_eq!(q["stage"], "double");
    assert_eq!(q["episode"], "ep_2");
    assert_eq!(q["frame"], 2);
    assert!(q["file"].as_str().unwrap().ends_with("raw/ep_2.txt"));
    assert_eq!(q["reason"], "`BAD` is not a number");
    assert!(
        case.read("build/out/sum/summary/summary.json")
            .contains(r#""count":4"#)
    );
    assert!(case.read("build/logs/double/ep_2.log").contains("BAD"));

    // The verdict is cached like any output: a rerun does no work and still reports it.
    case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!(r.total("ran"), 0);
    assert_eq!(r.0["quarantined"][0]["cached"], true);

    // A missing companion file quarantines the episode before any stage runs.
    case.manifest(&CHAIN.replace(
        "schema = \"test.numbers/1\"\n",
        "schema = \"test.numbers/1\"\nwith = { meta = \"{stem}.json\" }\n",
    ));
    case.write("raw/ep_0.json", "{}");
    case.write("raw/ep_1.json", "{}");
    case.pipeline(&["run"]).ok();
    let r = case.report();
    let from_inputs: Vec<&Value> = r.0["quarantined"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|q| q["stage"] == "inputs.raw")
        .collect();
    assert_eq!(from_inputs.len(), 3, "{:?}", r.0["quarantined"]);
    assert!(
        from_inputs[0]["reason"]
            .as_str()
            .unwrap()
            .contains("companion `meta` is missing")
    );

    // The manifest may make quarantine fatal.
    case.manifest(&format!("{CHAIN}\n[pipeline]\nquarantine_fatal = true\n"));
    let run = case.pipeline(&["run"]);
    assert_eq!(run.code, 1, "{}", run.stderr);
    assert!(
        case.read("build/out/sum/summary/summary.json")
            .contains(r#""count":4"#)
    );
}

#[test]
fn an_internal_stage_error_fails_the_run_but_not_the_other_episodes() {
    let case = Case::new("internal-error");
    case.episodes(4);
    case.write("raw/ep_1.txt", "CRASH\n");
    case.manifest(CHAIN);
    let run = case.pipeline(&["run"]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    let r = case.report();
    assert_eq!(r.count("double", "failed"), 1);
    assert_eq!(r.ran_cached("plus"), (3, 0));
    assert_eq!(
        r.count("sum", "skipped"),
        1,
        "a reduction never runs on partial data"
    );
    assert!(
        r.0["failures"][0]["message"]
            .as_str()
            .unwrap()
            .contains("asked to crash")
    );
    // Failures are not cached: fixing the input reruns just that episode.
    case.write("raw/ep_1.txt", "1\n");
    case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!(r.ran_cached("double"), (1, 3));
    assert_eq!(r.ran_cached("sum"), (1, 0));
}

#[test]
fn two_runs_at_once_on_one_build_root() {
    let case = Case::new("concurrent");
    let clean = Case::new("concurrent-clean");
    for c in [&case, &clean] {
        c.episodes(4);
        c.manifest(&slow_chain());
    }
    clean.pipeline(&["run"]).ok();

    let first = case.command(&["run", "--jobs", "1"]).spawn().unwrap();
    let lock = case.dir.join("build/.hp/RUN-LOCK");
    let start = Instant::now();
    while !lock.exists() && start.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(50));
    let busy = case.pipeline(&["run", "--no-wait"]);
    assert_eq!(busy.code, 3, "{}", busy.stderr);
    assert!(
        busy.stderr.contains("is in use by another pipeline run"),
        "{}",
        busy.stderr
    );
    // A second run that waits: it starts after the first and finds everything built.
    let waiting = case.command(&["run"]).output().unwrap();
    let first = first.wait_with_output().unwrap();
    assert!(first.status.success());
    assert!(
        waiting.status.success(),
        "{}",
        String::from_utf8_lossy(&waiting.stderr)
    );
    assert!(String::from_utf8_lossy(&waiting.stderr).contains("waiting for it to finish"));
    assert_eq!(case.report().total("ran"), 0);
    assert_eq!(case.outputs(), clean.outputs());
}

#[test]
fn dag_text_and_dot() {
    let case = Case::new("dag");
    case.episodes(2);
    case.manifest(CHAIN);
    let text = case.pipeline(&["dag"]).ok().stdout;
    crate::support::assert_snapshot(&case, "orchestrator_dag", &text);
    let dot = case.pipeline(&["dag", "--dot"]).ok().stdout;
    crate::support::assert_snapshot(&case, "orchestrator_dag_dot", &dot);
}

/// `over`: a stage expanded instance by instance after a matrix stage (DVC's
/// `foreach` over an upstream matrix), its sources resolved along the line; the point
/// inherited with names qualified by their stage; `pipeline run <family>`, a changed
/// value reruns its line only; errors at their line.
#[test]
fn over_follows_a_matrix_instance_by_instance() {
    let case = Case::new("over");
    case.episodes(2);
    let chain = |factors: &str| {
        CHAIN
            .replace(
                "params = { factor = 2 }",
                &format!("matrix = {{ factor = {factors} }}"),
            )
            .replace(
                "params = { factor = 1, offset = 1 }",
                "over = \"double\"\nparams = { factor = 1 }\nmatrix = { offset = [1, 10] }",
            )
            .replace(
                "inputs = { episodes = \"plus.episodes\" }",
                "inputs = { episodes = \"plus.episodes\" }\nover = \"plus\"",
            )
    };
    case.manifest(&chain("[2, 3]"));
    let dag = case.pipeline(&["dag"]).ok().stdout;
    for line in [
        "double@1 = hp-test-map v1 (Map) at factor=3",
        "plus@2 = hp-test-map v1 (Map) at double.factor=3 offset=1",
        "  <- episodes [Episode test.numbers/1] from double@1.episodes",
        "sum@3 = hp-test-reduce v1 (Reduce) at double.factor=3 plus.offset=10",
        "  <- episodes [Collection test.numbers/1] from plus@3.episodes",
    ] {
        assert!(dag.contains(line), "{line}\n{dag}");
    }
    assert!(!dag.contains("sum@4"), "{dag}");
    case.pipeline(&["run", "sum"]).ok();
    // ep_0 = 0, 1, 2 and ep_1 = 1, 2, 3: sum = 9 × factor + 6 × offset.
    let total = |k: usize| -> f64 {
        let v: serde_json::Value =
            serde_json::from_str(&case.read(&format!("build/out/sum@{k}/summary/summary.json")))
                .unwrap();
        v["total"].as_f64().unwrap()
    };
    assert_eq!(
        [total(0), total(1), total(2), total(3)],
        [24.0, 78.0, 33.0, 87.0]
    );
    // One factor changes: its line reruns (double@1, plus@2, plus@3, sum@2, sum@3).
    case.manifest(&chain("[2, 4]"));
    case.pipeline(&["run"]).ok();
    let r = case.report();
    let ran: Vec<(String, u64)> = r.0["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["stage"].as_str().unwrap().to_string(),
                s["ran"].as_u64().unwrap(),
            )
        })
        .filter(|(_, n)| *n > 0)
        .collect();
    let names: Vec<&str> = ran.iter().map(|(s, _)| s.as_str()).collect();
    assert_eq!(
        names,
        ["double@1", "plus@2", "plus@3", "sum@2", "sum@3"],
        "{ran:?}"
    );
    assert_eq!([total(2), total(3)], [42.0, 96.0]);
    for (text, why) in [
        (
            CHAIN.replace(
                "inputs = { episodes = \"plus.episodes\" }",
                "inputs = { episodes = \"plus.episodes\" }\nover = \"plus\"",
            ),
            "`plus` has no `matrix`",
        ),
        (
            CHAIN.replace(
                "inputs = { episodes = \"plus.episodes\" }",
                "inputs = { episodes = \"plus.episodes\" }\nover = \"nope\"",
            ),
            "no stage `nope`",
        ),
        (
            chain("[2]").replace(
                "inputs = { episodes = \"inputs.raw\" }",
                "inputs = { episodes = \"inputs.raw\" }\nover = \"sum\"",
            ),
            "in a cycle",
        ),
    ] {
        case.manifest(&text);
        let r = case.pipeline(&["dag"]);
        assert_eq!(r.code, 1, "{why}: {}", r.stderr);
        assert!(
            r.stderr.contains("m.toml:") && r.stderr.contains(why),
            "{why}: {}",
            r.stderr
        );
    }
}

/// What `status` says before a build, after one, and after one episode and one
/// parameter changed.
#[test]
fn status_says_what_is_stale_and_why() {
    let case = Case::new("status");
    case.episodes(3);
    case.manifest(CHAIN);
    let mut out = String::new();
    let mut status = |title: &str| {
        out += &format!("## {title}\n{}", case.pipeline(&["status"]).ok().stdout);
    };
    status("never built");
    case.pipeline(&["run"]).ok();
    status("after a run");
    case.write("raw/ep_1.txt", "100\n");
    status("one episode changed");
    case.manifest(&CHAIN.replace("offset = 1", "offset = 2"));
    status("and a parameter");
    crate::support::assert_snapshot(&case, "orchestrator_status", &out);
}

/// `out/` is re-linked stage by stage: a changed parameter replaces the links of the
/// stages that reran and leaves the others' links untouched (same inodes, same targets);
/// the view equals a clean run's; a stage gone from the manifest leaves `out/`; a stage
/// folder removed by hand comes back.
#[test]
fn the_view_relinks_only_the_stages_that_changed() {
    use std::os::unix::fs::MetadataExt;
    let case = Case::new("view");
    case.episodes(3);
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    let out = case.dir.join("build/out");
    let links = |stage: &str| -> Vec<(u64, std::path::PathBuf)> {
        let dir = out.join(stage).join("episodes");
        let mut v: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
        v.sort_by_key(|e| e.file_name());
        v.iter()
            .map(|e| {
                let p = e.path();
                (
                    p.symlink_metadata().unwrap().ino(),
                    std::fs::read_link(&p).unwrap(),
                )
            })
            .collect()
    };
    let (double, plus) = (links("double"), links("plus"));
    assert_eq!((double.len(), plus.len()), (3, 3));
    case.manifest(&CHAIN.replace("offset = 1", "offset = 2"));
    case.pipeline(&["run"]).ok();
    // A link replaced is a new file (made beside the old one, then renamed over it).
    assert_eq!(
        links("double"),
        double,
        "double did not rerun: its links stay"
    );
    let now = links("plus");
    assert!(
        now.iter().zip(&plus).all(|(a, b)| a.1 != b.1),
        "plus reran: its links point at the new objects"
    );
    let clean = Case::new("view-clean");
    clean.episodes(3);
    clean.manifest(&CHAIN.replace("offset = 1", "offset = 2"));
    clean.pipeline(&["run"]).ok();
    assert_eq!(case.outputs(), clean.outputs());

    // The reduction dropped from the manifest: its folder leaves `out/`.
    let without_sum = CHAIN.replace("offset = 1", "offset = 2");
    let without_sum = &without_sum[..without_sum.find("[stages.sum]").unwrap()];
    case.manifest(without_sum);
    case.pipeline(&["run"]).ok();
    assert!(!out.join("sum").exists());
    // A stage gone is a changed lock, written again.
    let lock: Value = serde_json::from_str(&case.read("build/pipeline.lock")).unwrap();
    assert!(lock["stages"].get("sum").is_none(), "{lock}");
    assert!(lock["stages"].get("plus").is_some());
    assert_eq!(links("plus"), now);
    // A stage folder deleted by hand is linked again by the next run.
    std::fs::remove_dir_all(out.join("double")).unwrap();
    case.pipeline(&["run"]).ok();
    assert_eq!(links("double").len(), 3);
    assert_eq!(
        case.read("build/out/double/episodes/ep_1/values.txt"),
        clean.read("build/out/double/episodes/ep_1/values.txt")
    );
}

/// Within a stage that reran, only the links of the episodes that changed are made
/// again (an edited, an added, a removed and a newly quarantined episode); the others
/// keep their inodes, and the view is the one a clean run makes.
#[test]
fn a_stage_that_reran_relinks_only_its_changed_episodes() {
    use std::os::unix::fs::MetadataExt;
    // (relative path, inode, target) of every link under `out/`.
    fn view(build: &std::path::Path) -> Vec<(String, u64, std::path::PathBuf)> {
        fn walk(dir: &std::path::Path, rel: &str, v: &mut Vec<(String, u64, std::path::PathBuf)>) {
            let mut es: Vec<_> = std::fs::read_dir(dir).unwrap().flatten().collect();
            es.sort_by_key(|e| e.file_name());
            for e in es {
                let name = format!("{rel}/{}", e.file_name().to_string_lossy());
                let meta = e.path().symlink_metadata().unwrap();
                if meta.file_type().is_symlink() {
                    v.push((name, meta.ino(), std::fs::read_link(e.path()).unwrap()));
                } else {
                    walk(&e.path(), &name, v);
                }
            }
        }
        let mut v = Vec::new();
        walk(&build.join("out"), "", &mut v);
        v
    }
    let case = Case::new("view-episodes");
    case.episodes(5);
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    let before = view(&case.dir.join("build"));
    assert_eq!(before.len(), 11, "{before:?}");
    case.write("raw/ep_1.txt", "100\n");
    case.write("raw/ep_2.txt", "1\nBAD\n");
    std::fs::remove_file(case.dir.join("raw/ep_3.txt")).unwrap();
    case.write("raw/ep_9.txt", "9\n");
    case.pipeline(&["run"]).ok();
    let after = view(&case.dir.join("build"));
    let find = |v: &[(String, u64, std::path::PathBuf)], p: &str| {
        v.iter()
            .find(|(n, ..)| n == p)
            .map(|(_, i, t)| (*i, t.clone()))
    };
    for stage in ["double", "plus"] {
        for ep in ["ep_0", "ep_4"] {
            let p = format!("/{stage}/episodes/{ep}");
            assert_eq!(find(&after, &p), find(&before, &p), "{p} was made again");
        }
        let p = format!("/{stage}/episodes/ep_1");
        assert_ne!(
            find(&after, &p).unwrap().1,
            find(&before, &p).unwrap().1,
            "{p}"
        );
        assert!(find(&after, &format!("/{stage}/episodes/ep_9")).is_some());
        for gone in ["ep_2", "ep_3"] {
            assert!(
                find(&after, &format!("/{stage}/episodes/{gone}")).is_none(),
                "{gone}"
            );
        }
    }
    let clean = Case::new("view-episodes-clean");
    for (ep, text) in [
        ("ep_0", "0\n1\n2\n"),
        ("ep_1", "100\n"),
        ("ep_2", "1\nBAD\n"),
    ] {
        clean.write(&format!("raw/{ep}.txt"), text);
    }
    clean.write("raw/ep_4.txt", "4\n5\n6\n");
    clean.write("raw/ep_9.txt", "9\n");
    clean.manifest(CHAIN);
    clean.pipeline(&["run"]).ok();
    let strip = |v: Vec<(String, u64, std::path::PathBuf)>| -> Vec<(String, std::path::PathBuf)> {
        v.into_iter().map(|(n, _, t)| (n, t)).collect()
    };
    assert_eq!(strip(after), strip(view(&clean.dir.join("build"))));
    assert_eq!(case.outputs(), clean.outputs());
}

/// An object deleted from the store by hand (not by `gc`) is found missing by the
/// listing of its shard, and its task runs again; the rest stays cached.
#[test]
fn an_object_deleted_by_hand_is_rebuilt() {
    let case = Case::new("missing-object");
    case.episodes(3);
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    let before = case.outputs();
    let lock: Value = serde_json::from_str(&case.read("build/pipeline.lock")).unwrap();
    let d = lock["stages"]["double"]["tasks"]["ep_1"]["outputs"]["episodes"]
        .as_str()
        .unwrap()
        .to_string();
    let obj = case.dir.join("build/.hp/objects").join(&d[..2]).join(&d);
    assert!(obj.is_dir(), "{}", obj.display());
    std::fs::remove_dir_all(&obj).unwrap();
    let status = case.pipeline(&["status"]).ok().stdout;
    assert!(
        status.contains("1 of 3 tasks: episode `ep_1`: output missing from the cache"),
        "{status}"
    );
    case.pipeline(&["run"]).ok();
    let r = case.report();
    assert_eq!(r.ran_cached("double"), (1, 2));
    assert!(obj.is_dir());
    assert_eq!(case.outputs(), before);
}

#[test]
fn dry_run_prints_the_jobs_and_runs_nothing() {
    let case = Case::new("dry-run");
    case.episodes(2);
    case.manifest(CHAIN);
    let out = case.pipeline(&["run", "--dry-run"]).ok().stdout;
    assert_eq!(out.matches("# job ").count(), 5, "{out}");
    crate::support::assert_snapshot(&case, "orchestrator_dry_run", &out);
    assert!(!case.dir.join("build/pipeline.lock").exists());
    case.pipeline(&["run"]).ok();
    let out = case.pipeline(&["run", "--dry-run"]).ok().stdout;
    assert!(out.contains("nothing to run"));
}

#[test]
fn gc_removes_unreferenced_cache_entries_only() {
    let case = Case::new("gc");
    case.episodes(3);
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    case.manifest(&CHAIN.replace("factor = 2", "factor = 5"));
    case.pipeline(&["run"]).ok();
    let gc = case.pipeline(&["gc"]).ok().stdout;
    // The old double and plus outputs (3 each) and the old summary; 7 run records.
    assert!(
        gc.starts_with("removed 7 objects and 7 run records"),
        "{gc}"
    );
    case.pipeline(&["run"]).ok();
    assert_eq!(
        case.report().total("ran"),
        0,
        "gc kept everything the lock uses"
    );
    let gc = case.pipeline(&["gc"]).ok().stdout;
    assert!(
        gc.starts_with("removed 0 objects and 0 run records"),
        "{gc}"
    );
    // Going back to the old parameter after gc recomputes.
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().ran_cached("double"), (3, 0));
}

#[test]
fn the_run_cache_restores_outputs_when_a_change_is_reverted() {
    let case = Case::new("run-cache");
    case.episodes(3);
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    let before = case.outputs();
    case.manifest(&CHAIN.replace("factor = 2", "factor = 5"));
    case.pipeline(&["run"]).ok();
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    assert_eq!(
        case.report().total("ran"),
        0,
        "a branch flip-back is a cache hit"
    );
    assert_eq!(case.outputs(), before);
}

#[test]
fn labels_reach_the_stages_and_unions_need_unique_ids() {
    let case = Case::new("labels");
    case.episodes(3);
    case.write("robot/r_0.txt", "7\n");
    case.manifest(&format!(
        "{}\n[inputs.robot]\nglob = \"robot/*.txt\"\nschema = \"test.numbers/1\"\nlabels = {{ embodiment = \"h1_2\", task = \"pour\" }}\n\n[[labels]]\nmatch = \"ep_1\"\nbackground = \"red\"\nplacement = 4\nsplit = \"val\"\n",
        CHAIN.replace("episodes = \"plus.episodes\"", "episodes = [\"plus.episodes\", \"inputs.robot\"]")
    ));
    case.pipeline(&["run"]).ok();
    let meta = case.read("build/out/plus/episodes/ep_1/meta.json");
    assert_eq!(
        meta,
        r#"{"id":"ep_1","labels":{"background":"red","embodiment":"human","placement":4,"split":"val","task":"pour"}}"#
    );
    assert!(
        case.read("build/out/sum/summary/summary.json")
            .contains(r#""count":4"#)
    );
    // Changing a label is an input change for that episode only.
    case.manifest(
        &case
            .read("m.toml")
            .replace("background = \"red\"", "background = \"green\""),
    );
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().ran_cached("double"), (1, 2));
    // Two sources giving the same id at one port is a manifest error.
    case.write("robot/ep_0.txt", "1\n");
    let r = case.pipeline(&["run"]);
    assert_eq!(r.code, 1);
    assert!(
        r.stderr.contains("episode id `ep_0` arrives twice"),
        "{}",
        r.stderr
    );
}

/// `pipeline verify` re-hashes the store: a damaged object is named with the tasks that
/// use it (exit 1), `--repair` sets it aside, and the next run rebuilds exactly its task
/// to the clean run's bytes; `run --verify` does the same in one step; an intact store
/// verifies clean (exit 0).
#[test]
fn verify_finds_a_damaged_object_and_the_next_run_rebuilds_it() {
    let case = Case::new("verify");
    case.episodes(3);
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    let clean = case.outputs();
    let v = case.pipeline(&["verify"]).ok().stdout;
    assert!(
        v.contains("verified 7 objects") && v.contains("7 intact, 0 damaged, 0 missing"),
        "{v}"
    );
    // Damage the `plus` output of one episode through its view link (a bit flip).
    let damaged_file = |case: &Case| -> std::path::PathBuf {
        let ep = case.dir.join("build/out/plus/episodes");
        let mut eps: Vec<_> = std::fs::read_dir(&ep).unwrap().flatten().collect();
        eps.sort_by_key(|e| e.file_name());
        let obj = std::fs::canonicalize(eps[1].path()).unwrap();
        let mut files: Vec<_> = std::fs::read_dir(&obj)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_file())
            .collect();
        files.sort();
        files.remove(0)
    };
    let flip = |f: &std::path::Path| {
        let mut b = std::fs::read(f).unwrap();
        b[0] ^= 0x20;
        std::fs::write(f, b).unwrap();
    };
    flip(&damaged_file(&case));
    let v = case.pipeline(&["verify"]);
    assert_eq!(v.code, 1, "{}{}", v.stdout, v.stderr);
    assert!(
        v.stdout.contains("damaged: object ") && v.stdout.contains("used by plus/episodes/"),
        "{}",
        v.stdout
    );
    assert!(v.stdout.contains("6 intact, 1 damaged"), "{}", v.stdout);
    // Without --repair nothing moved: a plain run still trusts the store (on demand).
    let r = case.pipeline(&["verify", "--repair"]);
    assert_eq!(r.code, 1, "{}", r.stdout);
    assert!(r.stdout.contains("damaged, set aside"), "{}", r.stdout);
    assert_eq!(
        std::fs::read_dir(case.dir.join("build/.hp/damaged"))
            .unwrap()
            .count(),
        1
    );
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().ran_cached("plus"), (1, 2));
    assert_eq!(
        case.report().ran_cached("sum"),
        (0, 1),
        "same bytes, same key"
    );
    assert_eq!(case.outputs(), clean);
    let v = case.pipeline(&["verify"]).ok().stdout;
    assert!(v.contains("7 intact, 0 damaged"), "{v}");
    // `run --verify`: found and rebuilt in the run itself.
    flip(&damaged_file(&case));
    let r = case.pipeline(&["run", "--verify"]).ok();
    assert!(r.stderr.contains("is damaged"), "{}", r.stderr);
    assert_eq!(case.report().ran_cached("plus"), (1, 2));
    assert_eq!(case.outputs(), clean);
    assert_eq!(case.pipeline(&["verify"]).code, 0);
    // An object gone from the store: missing, named with its user (exit 0: the next
    // run rebuilds what is missing without being asked).
    let obj = std::fs::canonicalize(damaged_file(&case).parent().unwrap()).unwrap();
    std::fs::remove_dir_all(&obj).unwrap();
    let v = case.pipeline(&["verify"]);
    assert_eq!(v.code, 0, "{}{}", v.stdout, v.stderr);
    let name = obj.file_name().unwrap().to_string_lossy().to_string();
    assert!(
        v.stdout.contains(&format!(
            "missing: object {name} (missing from the store), used by plus/episodes/ep_"
        )),
        "{}",
        v.stdout
    );
    assert!(
        v.stdout.contains("6 intact, 0 damaged, 1 missing"),
        "{}",
        v.stdout
    );
}

/// A tmpfs mounted on a case's build root, unmounted when dropped (even when the test fails).
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(dir: &std::path::Path, size: &str) -> Tmpfs {
        std::fs::create_dir_all(dir).unwrap();
        let o = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output()
            .expect("mount runs");
        assert!(
            o.status.success(),
            "this test mounts a small tmpfs and needs root (CI runs as root): {}",
            String::from_utf8_lossy(&o.stderr)
        );
        Tmpfs(dir.to_path_buf())
    }

    fn resize(&self, size: &str) {
        let o = std::process::Command::new("mount")
            .args(["-o", &format!("remount,size={size}")])
            .arg(&self.0)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

/// The build root on a 3 MB filesystem, for outputs of about 5 MB: the run fails, each
/// failure names its task and says the disk is full, nothing partial is in the store
/// (`pipeline verify`), and once there is space the rerun completes with outputs and a
/// lock byte-identical to a clean run's.
#[test]
fn a_full_disk_fails_clearly_commits_nothing_partial_and_the_rerun_equals_a_clean_run() {
    let write = |case: &Case| {
        for i in 0..8 {
            let text: String = (0..40_000)
                .map(|k| format!("{}\n", i * 100_000 + k))
                .collect();
            case.write(&format!("raw/ep_{i}.txt"), &text);
        }
        case.manifest(CHAIN);
    };
    let clean = Case::new("disk-clean");
    write(&clean);
    clean.pipeline(&["run"]).ok();

    let case = Case::new("disk-full");
    write(&case);
    let fs = Tmpfs::mount(&case.dir.join("build"), "3m");
    let run = case.pipeline(&["run"]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    let failed: Vec<&str> = run
        .stderr
        .lines()
        .filter(|l| l.contains("FAILED"))
        .collect();
    assert!(!failed.is_empty(), "{}", run.stderr);
    for l in &failed {
        assert!(
            l.contains("the build's filesystem is full") && l.contains("free space and rerun"),
            "{l}"
        );
        // The progress line (`FAILED double/ep_3`) or the summary's (`FAILED: double ep_3`).
        assert!(
            ["double/ep_", "plus/ep_", "double ep_", "plus ep_"]
                .iter()
                .any(|t| l.contains(t)),
            "{l}"
        );
    }
    let verify = case.pipeline(&["verify"]);
    assert_eq!(verify.code, 0, "{}{}", verify.stdout, verify.stderr);
    assert!(verify.stdout.contains(" 0 damaged"), "{}", verify.stdout);

    fs.resize("64m");
    case.pipeline(&["run"]).ok();
    let (a, b) = (case.outputs(), clean.outputs());
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(v == &b[k], "{k} differs from a clean run");
    }
}

/// Symbolic links in raw inputs are followed, by decision (issue 22): labs keep data on
/// other disks and link it into the project, and git-annex and DVC check files out as
/// links. What the manifest spells must stay inside the project root (tested above); what
/// a link points to is hashed as content, so the cache follows a change behind the link,
/// and no path outside the project reaches the outputs or the lock. (Artifacts in the
/// store still refuse links.)
#[test]
fn symlinked_inputs_are_hashed_by_what_they_point_to_and_leave_no_outside_path() {
    let plain = Case::new("links-plain");
    plain.episodes(3);
    plain.manifest(CHAIN);
    plain.pipeline(&["run"]).ok();

    let case = Case::new("links");
    let elsewhere = case.dir.with_file_name(format!(
        "{}-elsewhere",
        case.dir.file_name().unwrap().to_string_lossy()
    ));
    let _ = std::fs::remove_dir_all(&elsewhere);
    std::fs::create_dir_all(&elsewhere).unwrap();
    for i in 0..3 {
        std::fs::write(
            elsewhere.join(format!("ep_{i}.txt")),
            format!("{}\n{}\n{}\n", i, i + 1, i + 2),
        )
        .unwrap();
    }
    // raw/ is a link to the folder outside the project, and its ep_2.txt a link again.
    let deeper = elsewhere.join("deeper");
    std::fs::create_dir_all(&deeper).unwrap();
    std::fs::rename(elsewhere.join("ep_2.txt"), deeper.join("two.txt")).unwrap();
    std::os::unix::fs::symlink(deeper.join("two.txt"), elsewhere.join("ep_2.txt")).unwrap();
    std::fs::remove_dir_all(case.dir.join("raw")).unwrap();
    std::os::unix::fs::symlink(&elsewhere, case.dir.join("raw")).unwrap();
    case.manifest(CHAIN);
    case.pipeline(&["run"]).ok();
    let (a, b) = (case.outputs(), plain.outputs());
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(v == &b[k], "{k} differs from the same inputs without links");
        let text = String::from_utf8_lossy(v);
        assert!(
            !text.contains(&*elsewhere.to_string_lossy()),
            "{k} names the folder outside the project"
        );
    }
    // A change behind a link reruns that episode and nothing else.
    std::fs::write(elsewhere.join("ep_1.txt"), "7\n8\n9\n").unwrap();
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().ran_cached("double"), (1, 2));
    std::fs::write(deeper.join("two.txt"), "5\n").unwrap();
    case.pipeline(&["run"]).ok();
    assert_eq!(case.report().ran_cached("double"), (1, 2));
    std::fs::remove_dir_all(&elsewhere).unwrap();
}

/// CHAIN (double → plus → sum) and `side`, which reads the raw episodes and nothing reads.
fn chain_with_side_branch() -> String {
    CHAIN.replace(
        "[stages.double]",
        "[stages.side]\nuses = \"hp-test-map\"\ninputs = { episodes = \"inputs.raw\" }\nparams = { factor = 3 }\n\n[stages.double]",
    )
}

#[test]
fn a_task_ready_later_runs_before_the_side_branch_prepared_earlier() {
    // Run mode, one worker, batches of 16: `double`'s and `side`'s episodes are ready and
    // prepared together at the start; `plus` (height 2) becomes ready only when `double`
    // is done, and must still go ahead of `side` (height 1). Until stop 39 prepared tasks
    // went into the workers' channel at once, so `side` ran first; `--dry-run` (the test
    // below) never showed it, as it runs nothing.
    let case = Case::new("ready-later-runs-first");
    case.episodes(4);
    case.manifest(&chain_with_side_branch());
    let order_file = case.dir.join("order.txt");
    crate::support::Run::from(
        case.command(&["run", "--jobs", "1"])
            .env("HP_TEST_ORDER_FILE", &order_file)
            .output()
            .unwrap(),
    )
    .ok();
    let text = std::fs::read_to_string(&order_file).unwrap();
    // Episodes of one batch run side by side on the batch's pool: compare the stages.
    let mut stages: Vec<&str> = text.lines().map(|l| l.split('/').next().unwrap()).collect();
    assert_eq!(stages.len(), 13, "{text}");
    stages.dedup();
    assert_eq!(stages, ["double", "plus", "side", "sum"], "{text}");
}

#[test]
fn the_longest_chain_of_stages_starts_first() {
    // `side` reads the raw episodes and nothing reads it: first in first out, its tasks
    // (ready with double's) started before the rest of the longer chain double → plus → sum.
    let case = Case::new("longest-chain-first");
    case.episodes(2);
    case.manifest(&chain_with_side_branch());
    let out = case
        .pipeline(&["run", "--dry-run", "--jobs", "1"])
        .ok()
        .stdout;
    let order: Vec<&str> = out
        .lines()
        .filter_map(|l| l.strip_prefix("# job ")?.split(' ').next())
        .collect();
    assert_eq!(
        order,
        [
            "double/ep_0",
            "double/ep_1",
            "plus/ep_0",
            "plus/ep_1",
            "side/ep_0",
            "side/ep_1",
            "sum"
        ],
        "{out}"
    );
}
