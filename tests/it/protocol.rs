//! The stage protocol seen from outside: `describe`, running a job file by hand, exit
//! codes, and the schema files that document it.

use std::collections::BTreeMap;
use std::process::Command;

use hp_core::{StageDescription, StageKind};
use serde_json::{Value, json};

use crate::support::{Case, bin_dir, repo_root};

#[test]
fn stages_describe_themselves() {
    let out = Command::new(bin_dir().join("hp-test-map"))
        .arg("describe")
        .output()
        .unwrap();
    assert!(out.status.success());
    let d: StageDescription = serde_json::from_slice(&out.stdout).unwrap();
    d.check().unwrap();
    assert_eq!(d.name, "hp-test-map");
    assert_eq!(d.kind, StageKind::Map);
    assert_eq!(
        d.params
            .iter()
            .find(|p| p.name == "factor")
            .unwrap()
            .default,
        Some(json!(2.0))
    );
    let r = Command::new(bin_dir().join("hp-test-map"))
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(2), "usage errors are not bad input");
}

fn job(case: &Case, file: &str) -> Value {
    json!({
        "schema": "hp.job/2", "stage": "hp-test-map", "version": 1, "instance": "by-hand",
        "kind": "map", "key": "0", "episode": "e",
        "params": { "factor": 10.0, "offset": 0.0, "sleep_ms": 0 },
        "inputs": { "episodes": { "kind": "episode", "episode": {
            "id": "e", "path": case.dir.join(file), "labels": { "task": "pour" }, "digest": "x" } } },
        "outputs": { "episodes": case.dir.join("out/episodes") },
        "report": case.dir.join("report.json"),
    })
}

#[test]
fn a_job_file_runs_by_hand_with_meaningful_exit_codes() {
    let case = Case::new("by-hand");
    case.write("raw/e.txt", "1.5\n2\n");
    case.write("raw/bad.txt", "1\nnope\n");
    std::fs::create_dir_all(case.dir.join("out/episodes")).unwrap();
    let run = |job: &Value| {
        std::fs::write(case.dir.join("job.json"), job.to_string()).unwrap();
        Command::new(bin_dir().join("hp-test-map"))
            .args(["run", "--job"])
            .arg(case.dir.join("job.json"))
            .output()
            .unwrap()
    };
    let ok = run(&job(&case, "raw/e.txt"));
    assert_eq!(
        ok.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert_eq!(case.read("out/episodes/values.txt"), "15\n20\n");
    let report: Value = serde_json::from_str(&case.read("report.json")).unwrap();
    assert_eq!(report["counters"]["values"], 2);

    let bad = run(&job(&case, "raw/bad.txt"));
    assert_eq!(bad.status.code(), Some(1));
    let report: Value = serde_json::from_str(&case.read("report.json")).unwrap();
    assert_eq!(report["quarantined"][0]["frame"], 1);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("frame 1: `nope` is not a number"));

    let mut newer = job(&case, "raw/e.txt");
    newer["schema"] = json!("hp.job/3");
    let r = run(&newer);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("newer than this reader understands"));
}

/// A reduce job's collection is a members file streamed line by line: the stage reads
/// every member, and a file that is short, unsorted or unreadable is an internal error
/// (exit 2) that names the file and line, never a silently smaller dataset.
#[test]
fn collection_members_stream_and_are_checked() {
    let case = Case::new("members");
    for (id, v) in [("a", "1\n2\n"), ("b", "3\n"), ("c", "4\n")] {
        case.write(&format!("raw/{id}.txt"), v);
    }
    std::fs::create_dir_all(case.dir.join("out/summary")).unwrap();
    let member = |id: &str| {
        json!({"id": id, "path": case.dir.join(format!("raw/{id}.txt")), "labels": {"task": "pour"}, "digest": "x"})
            .to_string()
    };
    let run = |ids: &[&str], count: u64| {
        let lines: Vec<String> = ids.iter().map(|i| member(i)).collect();
        case.write("episodes.members.jsonl", &(lines.join("\n") + "\n"));
        let job = json!({
            "schema": "hp.job/2", "stage": "hp-test-reduce", "version": 1, "instance": "by-hand",
            "kind": "reduce", "key": "0", "params": { "sleep_ms": 0 },
            "inputs": { "episodes": { "kind": "collection", "count": count,
                "members": case.dir.join("episodes.members.jsonl") } },
            "outputs": { "summary": case.dir.join("out/summary") },
            "report": case.dir.join("report.json"),
        });
        case.write("job.json", &job.to_string());
        Command::new(bin_dir().join("hp-test-reduce"))
            .args(["run", "--job"])
            .arg(case.dir.join("job.json"))
            .output()
            .unwrap()
    };
    let ok = run(&["a", "b", "c"], 3);
    assert_eq!(
        ok.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let s: Value = serde_json::from_str(&case.read("out/summary/summary.json")).unwrap();
    assert_eq!(s["count"], 3);
    assert_eq!(s["total"], 10.0);
    for (ids, count, why) in [
        (&["a", "b"][..], 3, "line 3: ends after 2 of 3 episodes"),
        (
            &["a", "c", "b"][..],
            3,
            "line 3: episode `b` is out of id order",
        ),
        (&["a", "a"][..], 2, "line 2: episode `a` is out of id order"),
        (
            &["a", "b", "c"][..],
            2,
            "line 3: more than the 2 episodes announced",
        ),
    ] {
        let r = run(ids, count);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{ids:?}: {err}");
        assert!(
            err.contains("episodes.members.jsonl") && err.contains(why),
            "{ids:?}: {err}"
        );
    }
}

/// The protocol schemas compiled by an independent JSON Schema validator (`boon`, draft
/// 2020-12: `items`, `$ref`, `additionalProperties`, `const`, `enum`, … all apply).
struct Validator {
    schemas: boon::Schemas,
    compiler: boon::Compiler,
}

impl Validator {
    fn new() -> Validator {
        Validator {
            schemas: boon::Schemas::new(),
            compiler: boon::Compiler::new(),
        }
    }

    /// Load `schemas/<name>.v<major>.schema.json` for a schema id and check its `$id`.
    fn load(&mut self, id: &str) -> String {
        let (name, major) = hp_core::schema::parse_id(id).unwrap();
        let file = format!("{name}.v{major}.schema.json");
        let path = repo_root().join("schemas").join(&file);
        let text =
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let v: Value =
            serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!(v["$id"], id, "{}", path.display());
        let url = format!("file:///schemas/{file}");
        self.compiler.add_resource(&url, v).unwrap();
        url
    }

    /// Whether `v` conforms to the schema at `loc` (a URL, optionally `#/$defs/…`), with
    /// the validator's own message otherwise.
    fn check(&mut self, loc: &str, v: &Value) -> Result<(), String> {
        let idx = self
            .compiler
            .compile(loc, &mut self.schemas)
            .unwrap_or_else(|e| panic!("{loc} does not compile: {e:#}"));
        self.schemas.validate(v, idx).map_err(|e| format!("{e:#}"))
    }

    fn conforms(&mut self, loc: &str, v: &Value, what: &str) {
        if let Err(e) = self.check(loc, v) {
            panic!("{what} does not conform to {loc}: {e}\n{v:#}");
        }
    }
}

/// Every protocol schema id has its file in `schemas/`, and what the binaries write
/// conforms to it, checked by an independent validator.
#[test]
fn schema_files_match_what_is_written() {
    let mut val = Validator::new();
    let mut url = BTreeMap::new();
    for id in hp_core::schema::ALL {
        if *id != hp_core::schema::MANIFEST {
            url.insert(*id, val.load(id));
        }
    }
    assert!(repo_root().join("schemas/hp.manifest.v1.md").is_file());
    let job_url = url[hp_core::schema::JOB].clone();

    let case = Case::new("schemas");
    case.episodes(2);
    case.manifest(crate::support::CHAIN);
    let dry = case.pipeline(&["run", "--dry-run"]).ok().stdout;
    let first_job = dry.split("# job ").nth(1).unwrap();
    let json_text = &first_job[first_job.find('{').unwrap()..];
    let job: Value = serde_json::from_str(json_text).unwrap();
    val.conforms(&job_url, &job, "job");
    // The validator bites: an unknown field, a wrong kind, a missing field.
    let mut bad = job.clone();
    bad["surprise"] = json!(1);
    assert!(val.check(&job_url, &bad).is_err(), "additionalProperties");
    let mut bad = job.clone();
    bad["kind"] = json!("sideways");
    assert!(val.check(&job_url, &bad).is_err(), "enum");
    let mut bad = job.clone();
    bad.as_object_mut().unwrap().remove("outputs");
    assert!(val.check(&job_url, &bad).is_err(), "required");
    // A reduce job: its collection is a members file, each line a `$defs/member`.
    let reduce_job = dry
        .split("# job ")
        .find(|j| j.contains("\"kind\": \"reduce\""))
        .unwrap();
    let reduce_job: Value =
        serde_json::from_str(&reduce_job[reduce_job.find('{').unwrap()..]).unwrap();
    val.conforms(&job_url, &reduce_job, "reduce job");
    assert!(
        reduce_job["inputs"]["episodes"]["count"].is_u64(),
        "{reduce_job}"
    );
    case.pipeline(&["run"]).ok();
    let lock: Value = serde_json::from_str(&case.read("build/pipeline.lock")).unwrap();
    val.conforms(&url[hp_core::schema::LOCK], &lock, "lock");
    // The run cache: each frame of `.hp/runs.log` (after its 20-byte header: u32 length,
    // key, check, JSON) one `hp.run-record/1`, one per task of the lock.
    let log = std::fs::read(case.dir.join("build/.hp/runs.log")).unwrap();
    assert_eq!(&log[..8], b"HPRUNLOG");
    let (mut at, mut records) = (20, 0);
    while at < log.len() {
        let n = u32::from_le_bytes(log[at..at + 4].try_into().unwrap()) as usize;
        let rec: Value = serde_json::from_slice(&log[at + 44..at + 44 + n]).unwrap();
        val.conforms(&url[hp_core::schema::RUN_RECORD], &rec, "run record");
        assert_eq!(hex(&log[at + 4..at + 36]), rec["key"].as_str().unwrap());
        at += 44 + n;
        records += 1;
    }
    let tasks: usize = lock["stages"]
        .as_object()
        .unwrap()
        .values()
        .map(|s| s["tasks"].as_object().unwrap().len())
        .sum();
    assert_eq!(records, tasks, "one record per task");
    // Members lines as the planner writes them (`write_members`), each a `$defs/member`.
    let member_loc = format!("{job_url}#/$defs/member");
    let members = case.dir.join("m.members.jsonl");
    let episode = |id: &str| hp_core::EpisodeInput {
        id: id.into(),
        path: case.dir.join("raw").join(id),
        companions: BTreeMap::from([("labels".to_string(), case.dir.join("l.json"))]),
        labels: serde_json::from_value(json!({"task": "pour", "split": "train"})).unwrap(),
        digest: "ab".repeat(32),
    };
    hp_core::stage::write_members(&members, &[episode("a"), episode("b")]).unwrap();
    let text = std::fs::read_to_string(&members).unwrap();
    assert_eq!(text.lines().count(), 2);
    for line in text.lines() {
        val.conforms(
            &member_loc,
            &serde_json::from_str(line).unwrap(),
            "members line",
        );
    }
    assert!(val.check(&member_loc, &json!({"id": 3})).is_err());
    val.conforms(
        &url[hp_core::schema::RUN_REPORT],
        &case.report().0,
        "run report",
    );
    let d: Value = serde_json::from_slice(
        &Command::new(bin_dir().join("hp-test-reduce"))
            .arg("describe")
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    val.conforms(&url[hp_core::schema::STAGE_DESCRIPTION], &d, "description");

    // A batch by hand (`run --batch`): three job files, one good, one bad input, one
    // whose stage version is wrong, and two inline jobs, one good, one bad input; each
    // outcome a results line, the process exit 0.
    let batch_url = url[hp_core::schema::JOB_BATCH].clone();
    let by_hand = Case::new("schemas-batch");
    by_hand.write("raw/e.txt", "1.5\n2\n");
    by_hand.write("raw/bad.txt", "nope\n");
    let mut jobs = Vec::new();
    let files = [
        "raw/e.txt",
        "raw/bad.txt",
        "raw/e.txt",
        "raw/e.txt",
        "raw/bad.txt",
    ];
    for (i, file) in files.iter().enumerate() {
        let mut j = self::job(&by_hand, file);
        let d = by_hand.dir.join(format!("t{i}"));
        std::fs::create_dir_all(d.join("out")).unwrap();
        j["outputs"]["episodes"] = json!(d.join("out"));
        j["report"] = json!(d.join("report.json"));
        if i == 2 {
            j["version"] = json!(99);
        }
        if i >= 3 {
            val.conforms(&job_url, &j, "inline job");
            jobs.push(j);
        } else {
            let p = d.join("job.json");
            std::fs::write(&p, j.to_string()).unwrap();
            jobs.push(json!(p));
        }
    }
    let batch = json!({"schema": hp_core::schema::JOB_BATCH, "jobs": jobs,
        "results": by_hand.dir.join("results.jsonl")});
    val.conforms(&batch_url, &batch, "batch");
    by_hand.write("batch.json", &batch.to_string());
    let out = Command::new(bin_dir().join("hp-test-map"))
        .args(["run", "--batch"])
        .arg(by_hand.dir.join("batch.json"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    let mut lines: Vec<Value> = by_hand
        .read("results.jsonl")
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    lines.sort_by_key(|l| l["item"].as_u64());
    for l in &lines {
        val.conforms(&format!("{batch_url}#/$defs/result"), l, "results line");
    }
    let exits: Vec<u64> = lines.iter().map(|l| l["exit"].as_u64().unwrap()).collect();
    assert_eq!(exits, [0, 1, 2, 0, 1]);
    assert!(
        lines[2]["message"]
            .as_str()
            .unwrap()
            .contains("this is hp-test-map v1")
    );
    assert_eq!(by_hand.read("t0/out/values.txt"), "15\n20\n");
    let q: Value = serde_json::from_str(&by_hand.read("t1/report.json")).unwrap();
    assert_eq!(q["quarantined"][0]["frame"], 0);
    // Job files' reports are files; inline jobs' are in their lines, and no file.
    assert!(lines[..3].iter().all(|l| l.get("report").is_none()));
    assert_eq!(by_hand.read("t3/out/values.txt"), "15\n20\n");
    let url_report = url[hp_core::schema::STAGE_REPORT].clone();
    for i in [3, 4] {
        assert!(!by_hand.dir.join(format!("t{i}/report.json")).exists());
        val.conforms(&url_report, &lines[i]["report"], "inline report");
    }
    assert_eq!(lines[3]["report"]["quarantined"], json!([]));
    assert_eq!(lines[4]["report"]["quarantined"][0]["frame"], 0);
    assert_eq!(lines[4]["report"], q, "the same report as the job file's");
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}
