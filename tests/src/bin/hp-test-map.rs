//! A tiny map stage for the orchestrator tests: scales the numbers of one episode.
//!
//! Input: a text file (or a folder holding `values.txt`) with one number per line.
//! A line `BAD` is rejected as bad input (exit 1, naming the frame = line number); a line
//! `CRASH` is an internal error (exit 2). `sleep_ms` slows each episode down so tests
//! can kill a run in the middle of a stage. A line `FLAKY` fails (exit 2) the first time
//! an episode meets it and passes after, where `HP_TEST_FLAKY_DIR` names a folder to keep
//! that memory in (the retry tests; an environment variable, so the cache keys do not
//! change). Where `HP_TEST_ORDER_FILE` is set, each job appends `<instance>/<episode>` to
//! it as it starts (the scheduling-order tests).

use std::fmt::Write as _;
use std::process::ExitCode;

#[path = "../shared/order_log.rs"]
mod order_log;

use hp_core::stage::stage_main;
use hp_core::{ParamType, PortKind, StageDescription, StageError, StageKind};
use serde_json::json;

fn main() -> ExitCode {
    let desc = StageDescription::new(
        "hp-test-map",
        1,
        StageKind::Map,
        "test stage: value * factor + offset, per episode",
    )
    .input(
        "episodes",
        PortKind::Episode,
        "test.numbers/1",
        "numbers, one per line",
    )
    .output(
        "episodes",
        PortKind::Episode,
        "test.numbers/1",
        "scaled numbers",
    )
    .param("factor", ParamType::Float, Some(json!(2.0)), "multiplier")
    .param(
        "offset",
        ParamType::Float,
        Some(json!(0.0)),
        "added after scaling",
    )
    .param(
        "sleep_ms",
        ParamType::Int,
        Some(json!(0)),
        "sleep per episode (tests)",
    );
    stage_main(desc, |job, report| {
        order_log::log_start(job)?;
        let ep = job.episode_input("episodes")?;
        let factor = job.param_f64("factor")?;
        let offset = job.param_f64("offset")?;
        let sleep = job.param_i64("sleep_ms")?;
        if sleep > 0 {
            std::thread::sleep(std::time::Duration::from_millis(sleep as u64));
        }
        let file = if ep.path.is_dir() {
            ep.path.join("values.txt")
        } else {
            ep.path.clone()
        };
        let text = std::fs::read_to_string(&file)
            .map_err(|e| StageError::bad_input(&file, None, format!("unreadable: {e}")))?;
        let mut out = String::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            if line == "ABORT" {
                // What a native library does on input it cannot handle (libhdf5's failed
                // assertions, an allocation that failed): the process ends on SIGABRT.
                std::process::abort();
            }
            if line == "CRASH" {
                return Err(StageError::internal("asked to crash"));
            }
            if line == "FLAKY" {
                if let Some(d) = std::env::var_os("HP_TEST_FLAKY_DIR") {
                    let mark = std::path::Path::new(&d).join(&ep.id);
                    if !mark.exists() {
                        std::fs::write(&mark, "failed once\n")
                            .map_err(|e| StageError::io(&mark, e))?;
                        return Err(StageError::internal("flaky: failing the first time"));
                    }
                }
                continue;
            }
            let v: f64 = line.parse().map_err(|_| {
                StageError::bad_input(&file, Some(i as u64), format!("`{line}` is not a number"))
            })?;
            let _ = writeln!(out, "{}", v * factor + offset);
            report.count("values", 1);
        }
        // The thread budget `pipeline` hands each stage (reported, never written out).
        if let Some(t) = std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok())
        {
            report.count("rayon_threads", t);
        }
        let dir = job.output_dir("episodes")?;
        std::fs::write(dir.join("values.txt"), out).map_err(|e| StageError::io(dir, e))?;
        let meta = json!({ "id": ep.id, "labels": ep.labels });
        std::fs::write(dir.join("meta.json"), meta.to_string())
            .map_err(|e| StageError::io(dir, e))?;
        Ok(())
    })
}
