//! A tiny reduce stage for the orchestrator tests: sums every episode's numbers.

use std::collections::BTreeMap;
use std::process::ExitCode;

#[path = "../shared/order_log.rs"]
mod order_log;

use hp_core::stage::stage_main;
use hp_core::{ParamType, PortKind, StageDescription, StageError, StageKind};
use serde_json::json;

fn main() -> ExitCode {
    let desc = StageDescription::new(
        "hp-test-reduce",
        1,
        StageKind::Reduce,
        "test stage: per-episode and total sums",
    )
    .input(
        "episodes",
        PortKind::Collection,
        "test.numbers/1",
        "episodes to sum",
    )
    .output(
        "summary",
        PortKind::Artifact,
        "test.summary/1",
        "summary.json",
    )
    .param("sleep_ms", ParamType::Int, Some(json!(0)), "sleep (tests)");
    stage_main(desc, |job, report| {
        order_log::log_start(job)?;
        let sleep = job.param_i64("sleep_ms")?;
        if sleep > 0 {
            std::thread::sleep(std::time::Duration::from_millis(sleep as u64));
        }
        let mut per_episode = BTreeMap::new();
        let mut per_task: BTreeMap<String, u64> = BTreeMap::new();
        let mut total = 0.0;
        for ep in job.collection("episodes")? {
            let ep = ep?;
            let file = if ep.path.is_dir() {
                ep.path.join("values.txt")
            } else {
                ep.path.clone()
            };
            let text = std::fs::read_to_string(&file).map_err(|e| StageError::io(&file, e))?;
            let mut sum = 0.0;
            for (i, line) in text.lines().enumerate() {
                if line.trim().is_empty() {
                    continue;
                }
                sum += line
                    .trim()
                    .parse::<f64>()
                    .map_err(|_| StageError::bad_input(&file, Some(i as u64), "not a number"))?;
            }
            total += sum;
            per_episode.insert(ep.id.clone(), sum);
            let task = ep.labels.task.clone().unwrap_or_else(|| "-".into());
            *per_task.entry(task).or_insert(0) += 1;
            report.count("episodes", 1);
        }
        let dir = job.output_dir("summary")?;
        let summary = json!({ "count": per_episode.len(), "total": total, "episodes": per_episode, "per_task": per_task });
        std::fs::write(dir.join("summary.json"), summary.to_string())
            .map_err(|e| StageError::io(dir, e))?;
        Ok(())
    })
}
