//! `summary.json`: what a written world holds, read back from its truth files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;
use serde_json::json;

/// What the world holds, from every episode's truth file: per task the mean human and
/// robot completion times and their ratio (the paper's way of choosing alpha), and the
/// label counts per embodiment.
pub(crate) fn summary(out: &Path) -> Result<serde_json::Value> {
    let mut truths = Vec::new();
    for (kind, file) in [("human", "episode_0.truth.json"), ("robot", "truth.json")] {
        let Ok(rd) = std::fs::read_dir(out.join(kind)) else {
            continue;
        };
        let mut dirs: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.join(file).is_file())
            .collect();
        dirs.sort();
        for d in dirs {
            let t: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(d.join(file))?)?;
            truths.push((kind, t));
        }
    }
    let mut durations: BTreeMap<String, [Vec<f64>; 2]> = BTreeMap::new();
    let mut labels: BTreeMap<&str, BTreeMap<String, BTreeMap<String, u64>>> = BTreeMap::new();
    for (kind, t) in &truths {
        let sc = &t["scene"];
        let task = sc["task"].as_str().unwrap_or("?").to_string();
        let d = t["duration_s"].as_f64().unwrap_or(0.0);
        durations.entry(task).or_default()[(*kind == "robot") as usize].push(d);
        for key in ["task", "background", "object", "placement"] {
            let v = match &sc[key] {
                serde_json::Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            *labels
                .entry(kind)
                .or_default()
                .entry(key.to_string())
                .or_default()
                .entry(v)
                .or_insert(0) += 1;
        }
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let per_task: BTreeMap<String, serde_json::Value> = durations
        .iter()
        .map(|(task, [h, r])| {
            let (mh, mr) = (mean(h), mean(r));
            let ratio = match (mh, mr) {
                (Some(h), Some(r)) if h > 0.0 => Some(r / h),
                _ => None,
            };
            (
                task.clone(),
                json!({"human_episodes": h.len(), "robot_episodes": r.len(),
                "human_mean_s": mh, "robot_mean_s": mr, "robot_over_human": ratio}),
            )
        })
        .collect();
    Ok(json!({"episodes": truths.len(), "completion_time": per_task, "labels": labels}))
}
