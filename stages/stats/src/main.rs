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
use hp_core::{Job, ParamType, PortKind, StageDescription, StageError, StageKind, StageReport};
use serde_json::{Value, json};
use stats::{BIN, EPISODE_SCHEMA, EpisodeStats, Merger, QUANTILES, SCHEMA, Summary, plot};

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
        "stats.json, report.md and plots/*.png",
    )
    .param(
        "alpha",
        ParamType::Float,
        Some(serde_json::json!(4.0)),
        "the slow-down factor in use, drawn beside the empirical alpha",
    )
}

/// What stays of an episode once its summary is merged.
struct Brief {
    embodiment: String,
    labels: hp_core::Labels,
    frames: u64,
    duration_s: f64,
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
    // Streamed: each episode's summary is merged and dropped; only a few numbers per
    // episode stay (for counts and the duration plots), so memory does not grow with
    // the histograms of the episodes. Merged in id order: the output does not depend on
    // the order the orchestrator lists them in.
    let mut inputs: Vec<&hp_core::EpisodeInput> = job.collection("stats")?.iter().collect();
    inputs.sort_by(|a, b| a.id.cmp(&b.id));
    let mut eps: Vec<Brief> = Vec::with_capacity(inputs.len());
    let mut merging: BTreeMap<String, (u64, u64, Merger, Merger)> = BTreeMap::new();
    for ep in inputs {
        let p = ep.path.join("episode-stats.json");
        let text = std::fs::read_to_string(&p)
            .map_err(|e| StageError::bad_input(&p, None, e.to_string()))?;
        let s: EpisodeStats = serde_json::from_str(&text)
            .map_err(|e| StageError::bad_input(&p, None, e.to_string()))?;
        hp_core::schema::check_compatible(EPISODE_SCHEMA, &s.schema)
            .map_err(|e| StageError::bad_input(&p, None, e))?;
        // Groups: each embodiment, every robot together (or every human), everything.
        let kind = if s.embodiment.contains("human") {
            "human"
        } else {
            "robot"
        };
        let mut names = vec![s.embodiment.clone(), kind.to_string(), "all".to_string()];
        names.dedup();
        for g in names {
            let entry = merging
                .entry(g)
                .or_insert_with(|| (0, 0, Merger::default(), Merger::default()));
            entry.0 += 1;
            entry.1 += s.frames;
            entry.2.add(&s.state);
            entry.3.add(&s.action);
        }
        eps.push(Brief {
            embodiment: s.embodiment,
            labels: s.labels,
            frames: s.frames,
            duration_s: s.duration_s,
        });
    }
    let groups: BTreeMap<String, (u64, u64, Summary, Summary)> = merging
        .into_iter()
        .map(|(g, (n, f, st, ac))| (g, (n, f, st.finish(), ac.finish())))
        .collect();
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
    // Coarse histograms (40 bins over [min, max] per dimension) from the merged sketches,
    // for the dataset recording and anyone plotting distributions.
    let mut hjson = serde_json::Map::new();
    for (g, (_, _, st, ac)) in &groups {
        hjson.insert(
            g.clone(),
            json!({"state": histograms(st), "action": histograms(ac)}),
        );
    }
    let hp = dir.join("histograms.json");
    std::fs::write(
        &hp,
        serde_json::to_string(
            &json!({"schema": SCHEMA, "bins": HIST_BINS, "fields": dim_names(), "groups": hjson}),
        )
        .map_err(|e| StageError::internal(e.to_string()))?
            + "\n",
    )
    .map_err(|e| StageError::io(&hp, e))?;
    let plots = write_plots(
        dir,
        &eps,
        &durations,
        &alpha,
        &coverage,
        &groups,
        job.param_f64("alpha")?,
    )?;
    let _ = writeln!(md, "\n## Plots\n");
    for f in &plots {
        let _ = writeln!(md, "![{f}](plots/{f})");
    }
    let p = dir.join("report.md");
    std::fs::write(&p, md).map_err(|e| StageError::io(&p, e))?;
    report.count("episodes", eps.len() as u64);
    report.count("plots", plots.len() as u64);
    Ok(())
}

const HIST_BINS: usize = 40;

/// Per dimension: `lo`, `hi` and `counts` of [`HIST_BINS`] equal bins, from the sketch.
fn histograms(s: &Summary) -> Value {
    (0..DIM)
        .map(|k| {
            let (lo, hi) = (s.min[k], s.max[k]);
            let mut counts = vec![0u64; HIST_BINS];
            if lo.is_finite() && hi.is_finite() {
                let w = (hi - lo).max(f64::MIN_POSITIVE);
                for &(b, n) in &s.sketch[k] {
                    let v = ((b as f64 + 0.5) * BIN).clamp(lo, hi);
                    let i = (((v - lo) / w) * HIST_BINS as f64) as usize;
                    counts[i.min(HIST_BINS - 1)] += n;
                }
            }
            json!({"lo": lo, "hi": hi, "counts": counts})
        })
        .collect()
}

/// The report's PNG plots under `plots/`; returns their file names.
fn write_plots(
    dir: &std::path::Path,
    eps: &[Brief],
    durations: &BTreeMap<String, [Vec<f64>; 2]>,
    alpha: &BTreeMap<String, Value>,
    coverage: &BTreeMap<String, [u64; 9]>,
    groups: &BTreeMap<String, (u64, u64, Summary, Summary)>,
    alpha_used: f64,
) -> Result<Vec<String>, StageError> {
    let pdir = dir.join("plots");
    std::fs::create_dir_all(&pdir).map_err(|e| StageError::io(&pdir, e))?;
    let mut out = Vec::new();
    let mut save = |name: &str, c: plot::Canvas| -> Result<(), StageError> {
        c.save_png(&pdir.join(name)).map_err(StageError::internal)?;
        out.push(name.to_string());
        Ok(())
    };
    let tasks: Vec<String> = durations.keys().cloned().collect();
    let sides = ["human".to_string(), "robot".to_string()];
    let per_side = |f: &dyn Fn(&[f64]) -> f64| -> Vec<(String, Vec<f64>)> {
        (0..2)
            .map(|k| {
                (
                    sides[k].clone(),
                    tasks.iter().map(|t| f(&durations[t][k])).collect(),
                )
            })
            .collect()
    };
    save(
        "episodes_per_task.png",
        plot::bar_chart(
            "Episodes per task",
            &tasks,
            &per_side(&|v| v.len() as f64),
            None,
        ),
    )?;
    save(
        "completion_time_per_task.png",
        plot::bar_chart(
            "Mean completion time per task (s)",
            &tasks,
            &per_side(&|v| {
                if v.is_empty() {
                    0.0
                } else {
                    v.iter().sum::<f64>() / v.len() as f64
                }
            }),
            None,
        ),
    )?;
    let a: Vec<f64> = tasks
        .iter()
        .map(|t| alpha[t]["alpha"].as_f64().unwrap_or(0.0))
        .collect();
    let used = format!("alpha used = {alpha_used}");
    save(
        "empirical_alpha.png",
        plot::bar_chart(
            "Empirical alpha per task (robot / human time)",
            &tasks,
            &[("empirical alpha".into(), a)],
            Some((alpha_used, &used)),
        ),
    )?;
    // Episode length histogram, human vs robot, 20 bins over [0, longest].
    let longest = eps.iter().map(|e| e.duration_s).fold(0.0f64, f64::max);
    if longest > 0.0 {
        let bins = 20;
        let mut h = [vec![0.0; bins], vec![0.0; bins]];
        for e in eps {
            let k = (!e.embodiment.contains("human")) as usize;
            let b = ((e.duration_s / longest * bins as f64) as usize).min(bins - 1);
            h[k][b] += 1.0;
        }
        let cats: Vec<String> = (0..bins)
            .map(|b| format!("{:.1}", longest * b as f64 / bins as f64))
            .collect();
        let [hh, hr] = h;
        save(
            "episode_length_s.png",
            plot::bar_chart(
                "Episode length (s, bin start), episodes per bin",
                &cats,
                &[(sides[0].clone(), hh), (sides[1].clone(), hr)],
                None,
            ),
        )?;
    }
    for (e, cells) in coverage {
        let safe: String = e
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
            .collect();
        save(
            &format!("placement_{safe}.png"),
            plot::grid3(&format!("Placement: {e}"), cells),
        )?;
    }
    // Action std per dimension (N - 1), human vs robot: what normalisation divides by.
    let std_of = |g: &str| groups.get(g).map(|x| x.3.std_n1());
    if let (Some(h), Some(r)) = (std_of("human"), std_of("robot")) {
        let cats: Vec<String> = (0..DIM).map(|k| k.to_string()).collect();
        save(
            "action_std.png",
            plot::bar_chart(
                "Action std per dimension (N-1)",
                &cats,
                &[(sides[0].clone(), h), (sides[1].clone(), r)],
                None,
            ),
        )?;
    }
    Ok(out)
}
