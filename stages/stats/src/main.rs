//! `stats`: merge every episode's statistics into the dataset's (`hp.stats/1`,
//! `stats.json`) and write the dataset report (`report.md`): per embodiment, per group
//! (`human`, `robot` = every robot, `all`) and for state and action, per dimension with its
//! field name: count, mean, std (N − 1) and std clipped at 1e-2 as the authors use it, min,
//! max, q01/q10/q50/q90/q99 (within `quantile_abs_error`); episodes and frames per task ×
//! embodiment × label; episode lengths; the 3×3 placement coverage; the empirical α per
//! task (mean robot over mean human completion time, the paper's way of choosing α).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::process::ExitCode;

use hp_core::layout::{DIM, FIELDS};
use hp_core::stage::stage_main;
use hp_core::{Job, PortKind, StageDescription, StageError, StageKind, StageReport};
use serde_json::{Value, json};
use stats::{BIN, EPISODE_SCHEMA, EpisodeStats, QUANTILES, SCHEMA, Summary};

fn description() -> StageDescription {
    StageDescription::new(
        "stats",
        1,
        StageKind::Reduce,
        "dataset statistics and report, merged from per-episode statistics",
    )
    .input(
        "stats",
        PortKind::Collection,
        EPISODE_SCHEMA,
        "episode-stats outputs",
    )
    .output(
        "report",
        PortKind::Artifact,
        SCHEMA,
        "stats.json and report.md",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

fn dim_names() -> Vec<String> {
    let mut v = vec![String::new(); DIM];
    for f in &FIELDS {
        for i in 0..f.len {
            v[f.offset + i] = format!("{}[{i}]", f.name);
        }
    }
    v
}

fn table(s: &Summary) -> Value {
    let std = s.std_n1();
    let mut q = serde_json::Map::new();
    for (name, p) in QUANTILES {
        q.insert(
            name.into(),
            json!((0..DIM).map(|k| s.quantile(k, p)).collect::<Vec<_>>()),
        );
    }
    let mut t = json!({
        "count": s.count,
        "mean": s.mean,
        "std_n1": std,
        "std_clipped": std.iter().map(|v| v.max(1e-2)).collect::<Vec<_>>(),
        "min": s.min,
        "max": s.max,
    });
    t.as_object_mut().expect("object").extend(q);
    t
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let inputs = job.collection("stats")?;
    let mut eps: Vec<EpisodeStats> = Vec::with_capacity(inputs.len());
    for ep in inputs {
        let p = ep.path.join("episode-stats.json");
        let text = std::fs::read_to_string(&p)
            .map_err(|e| StageError::bad_input(&p, None, e.to_string()))?;
        let s: EpisodeStats = serde_json::from_str(&text)
            .map_err(|e| StageError::bad_input(&p, None, e.to_string()))?;
        hp_core::schema::check_compatible(EPISODE_SCHEMA, &s.schema)
            .map_err(|e| StageError::bad_input(&p, None, e))?;
        eps.push(s);
    }
    eps.sort_by(|a, b| a.episode.cmp(&b.episode));
    // Groups: each embodiment, every robot together (or every human), everything.
    let mut groups: BTreeMap<String, (u64, u64, Summary, Summary)> = BTreeMap::new();
    for e in &eps {
        let kind = if e.embodiment.contains("human") {
            "human"
        } else {
            "robot"
        };
        let mut names = vec![e.embodiment.clone(), kind.to_string(), "all".to_string()];
        names.dedup();
        for g in names {
            let entry = groups
                .entry(g)
                .or_insert_with(|| (0, 0, Summary::default(), Summary::default()));
            entry.0 += 1;
            entry.1 += e.frames;
            entry.2.merge(&e.state);
            entry.3.merge(&e.action);
        }
    }
    let mut gjson = serde_json::Map::new();
    for (g, (n, f, st, ac)) in &groups {
        gjson.insert(
            g.clone(),
            json!({"episodes": n, "frames": f, "state": table(st), "action": table(ac)}),
        );
    }
    // Counts per task x embodiment x label, lengths, coverage, empirical alpha.
    let mut counts: BTreeMap<(String, String), (u64, u64)> = BTreeMap::new();
    let mut labels: BTreeMap<String, BTreeMap<String, BTreeMap<String, u64>>> = BTreeMap::new();
    let mut coverage: BTreeMap<String, [u64; 9]> = BTreeMap::new();
    let mut durations: BTreeMap<String, [Vec<f64>; 2]> = BTreeMap::new();
    let mut lengths: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for e in &eps {
        let task = e.labels.task.clone().unwrap_or_else(|| "-".into());
        let human = e.embodiment.contains("human");
        let c = counts
            .entry((task.clone(), e.embodiment.clone()))
            .or_insert((0, 0));
        c.0 += 1;
        c.1 += e.frames;
        for (k, v) in [
            ("background", &e.labels.background),
            ("object", &e.labels.object),
        ] {
            if let Some(v) = v {
                *labels
                    .entry(e.embodiment.clone())
                    .or_default()
                    .entry(k.into())
                    .or_default()
                    .entry(v.clone())
                    .or_insert(0) += 1;
            }
        }
        if let Some(p) = e.labels.placement.filter(|&p| p < 9) {
            coverage.entry(e.embodiment.clone()).or_insert([0; 9])[p as usize] += 1;
        }
        durations.entry(task).or_default()[(!human) as usize].push(e.duration_s);
        lengths
            .entry(e.embodiment.clone())
            .or_default()
            .push(e.duration_s);
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let alpha: BTreeMap<String, Value> = durations
        .iter()
        .map(|(t, [h, r])| {
            let a = match (mean(h), mean(r)) {
                (Some(h), Some(r)) if h > 0.0 => Some(r / h),
                _ => None,
            };
            (
                t.clone(),
                json!({"human_mean_s": mean(h), "robot_mean_s": mean(r), "alpha": a}),
            )
        })
        .collect();
    let out = json!({
        "schema": SCHEMA,
        "episodes": eps.len(),
        "fields": dim_names(),
        "quantile_method": "inverted_cdf",
        "quantile_abs_error": BIN / 2.0,
        "std_clip": 1e-2,
        "groups": gjson,
        "counts": counts.iter().map(|((t, e), (n, f))| json!({"task": t, "embodiment": e, "episodes": n, "frames": f})).collect::<Vec<_>>(),
        "labels": labels,
        "placement_coverage": coverage,
        "empirical_alpha": alpha,
        "duration_s": lengths.iter().map(|(e, v)| (e.clone(), json!({"mean": mean(v), "min": v.iter().copied().fold(f64::INFINITY, f64::min), "max": v.iter().copied().fold(f64::NEG_INFINITY, f64::max)}))).collect::<BTreeMap<_, _>>(),
    });
    let dir = job.output_dir("report")?;
    let p = dir.join("stats.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&out).map_err(|e| StageError::internal(e.to_string()))? + "\n",
    )
    .map_err(|e| StageError::io(&p, e))?;
    // The Markdown report.
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Dataset report\n\n{} episodes.\n\n## Episodes and frames per task × embodiment\n",
        eps.len()
    );
    let _ = writeln!(
        md,
        "| task | embodiment | episodes | frames |\n|---|---|---|---|"
    );
    for ((t, e), (n, f)) in &counts {
        let _ = writeln!(md, "| {t} | {e} | {n} | {f} |");
    }
    let _ = writeln!(
        md,
        "\n## Empirical α per task (mean robot / mean human completion time)\n\n| task | human s | robot s | α |\n|---|---|---|---|"
    );
    for (t, v) in &alpha {
        let f = |x: &Value| x.as_f64().map_or("-".into(), |v| format!("{v:.2}"));
        let _ = writeln!(
            md,
            "| {t} | {} | {} | {} |",
            f(&v["human_mean_s"]),
            f(&v["robot_mean_s"]),
            f(&v["alpha"])
        );
    }
    let _ = writeln!(
        md,
        "\n## Placement coverage (3×3 grid, row-major cells 0–8)\n"
    );
    for (e, c) in &coverage {
        let _ = writeln!(md, "{e}:\n\n| | col 0 | col 1 | col 2 |\n|---|---|---|---|");
        for r in 0..3 {
            let _ = writeln!(
                md,
                "| row {r} | {} | {} | {} |",
                c[3 * r],
                c[3 * r + 1],
                c[3 * r + 2]
            );
        }
        md.push('\n');
    }
    let _ = writeln!(md, "## Labels\n");
    for (e, kinds) in &labels {
        for (k, vals) in kinds {
            let list: Vec<String> = vals.iter().map(|(v, n)| format!("{v} {n}")).collect();
            let _ = writeln!(md, "- {e} {k}: {}", list.join(", "));
        }
    }
    let _ = writeln!(
        md,
        "\n## Statistics\n\nIn `stats.json`: per group ({}), state and action, per dimension.",
        groups.keys().cloned().collect::<Vec<_>>().join(", ")
    );
    let p = dir.join("report.md");
    std::fs::write(&p, md).map_err(|e| StageError::io(&p, e))?;
    report.count("episodes", eps.len() as u64);
    Ok(())
}
