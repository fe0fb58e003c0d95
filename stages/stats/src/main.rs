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
use hp_stats::{BIN, EPISODE_SCHEMA, EpisodeStats, QUANTILES, SCHEMA, Summary};
use rayon::prelude::*;
use serde_json::{Value, json};

mod plot;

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
    .param(
        "dense_mib",
        ParamType::Int,
        Some(serde_json::json!(DENSE_MIB)),
        "memory (MiB) for one counter per quantile bin, which answers every quantile in one pass over the sketches; where the value ranges need more, 2-3 radix passes (the same results, bit for bit)",
    )
}

/// A group's first-pass totals: episodes, frames, and the moments (min, max) of state
/// and action; the sketches are read again by the quantile passes, never held.
#[derive(Default)]
struct Group {
    episodes: u64,
    frames: u64,
    state: Summary,
    action: Summary,
}

/// What the quantile passes need of an episode, kept from the first pass so that they
/// read its sketch and not its JSON again (three JSON parses per episode became one):
/// 8 bytes an episode, 0.8 MB at 100k, the one thing here that grows with the
/// episodes (the durations are counted per distinct value instead).
struct Seen {
    frames: u32,
    /// Index into the embodiments met, in order of first appearance.
    embodiment: u16,
}

/// Episodes read in parallel at a time: every pass goes through the members in chunks
/// of this many, and the chunk's results are merged in id order.
const CHUNK: usize = 256;

/// Memory for the dense quantile counters, every thread's copy together (MiB; the
/// `dense_mib` parameter's default).
const DENSE_MIB: i64 = 48;

/// The next chunk of a collection's episode folders.
fn next_chunk(
    members: &mut hp_core::stage::Members,
) -> Result<Vec<std::path::PathBuf>, StageError> {
    members
        .by_ref()
        .take(CHUNK)
        .map(|m| m.map(|m| m.path))
        .collect()
}

/// One thread's counts in a quantile pass: per group, state and action.
struct Counts {
    sel: Vec<[hp_stats::QuantileSelect; 2]>,
    hist: Option<Vec<[hp_stats::CoarseHistograms; 2]>>,
}

impl Counts {
    fn empty_like(
        sel: &[[hp_stats::QuantileSelect; 2]],
        hist: Option<&[[hp_stats::CoarseHistograms; 2]]>,
    ) -> Counts {
        Counts {
            sel: sel
                .iter()
                .map(|[a, b]| [a.empty_like(), b.empty_like()])
                .collect(),
            hist: hist.map(|h| {
                h.iter()
                    .map(|[a, b]| [a.empty_like(), b.empty_like()])
                    .collect()
            }),
        }
    }
}

/// An episode's sketches (`episode-stats.bin`), checked against its frames.
fn read_sketches(
    dir: &std::path::Path,
    frames: u64,
) -> Result<(hp_stats::sketch::Sketch, hp_stats::sketch::Sketch), StageError> {
    let p = dir.join(hp_stats::sketch::STATS_FILE);
    let bytes = std::fs::read(&p).map_err(|e| StageError::bad_input(&p, None, e.to_string()))?;
    let (_, state, action) = hp_stats::sketch::decode(&bytes)
        .map_err(|e| StageError::bad_input(&p, None, e.to_string()))?;
    let n = state.count;
    if frames != n {
        return Err(StageError::bad_input(
            &p,
            None,
            format!("sketches of {n} frames, {frames} in the first pass (changed since?)"),
        ));
    }
    Ok((state.sketch, action.sketch))
}

/// The groups an episode counts in: its embodiment, every robot together (or every
/// human), everything.
fn group_names(embodiment: &str) -> Vec<String> {
    let kind = if embodiment.contains("human") {
        "human"
    } else {
        "robot"
    };
    let mut names = vec![embodiment.to_string(), kind.to_string(), "all".to_string()];
    names.dedup();
    names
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

fn table(s: &Summary, sel: &hp_stats::QuantileSelect) -> Value {
    let std = s.std_n1();
    let mut q = serde_json::Map::new();
    for (j, (name, _)) in QUANTILES.iter().enumerate() {
        q.insert(
            (*name).into(),
            json!((0..DIM).map(|k| sel.quantile(k, j)).collect::<Vec<_>>()),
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
    // Streamed in id order (the members file's order), in passes over the episodes'
    // statistics files: the first merges counts and labels from their JSON and moments
    // from their head; the next ones count the histograms and select the quantiles
    // (`QuantileSelect`) from the sketches.
    // Per episode only a `Seen` (8 bytes) is kept; the counters' memory is bounded by
    // the value range, not by the number of episodes.
    let mut groups: BTreeMap<String, Group> = BTreeMap::new();
    let mut n_eps = 0u64;
    let mut counts: BTreeMap<(String, String), (u64, u64)> = BTreeMap::new();
    let mut labels: BTreeMap<String, BTreeMap<String, BTreeMap<String, u64>>> = BTreeMap::new();
    let mut coverage: BTreeMap<String, [u64; 9]> = BTreeMap::new();
    // Per task, human and robot: episodes and the sum of their durations.
    let mut durations: BTreeMap<String, [(u64, f64); 2]> = BTreeMap::new();
    // Per embodiment: episodes, sum, min and max of the durations.
    let mut lengths: BTreeMap<String, (u64, f64, f64, f64)> = BTreeMap::new();
    let mut longest = 0.0f64;
    let mut embodiments: Vec<String> = Vec::new();
    let mut seen: Vec<Seen> = Vec::new();
    // Episodes per (robot?, duration): the length histogram needs the longest first,
    // and distinct durations are few (frames over the rate).
    let mut durations_seen: BTreeMap<(bool, u64), u64> = BTreeMap::new();
    // First pass: a chunk's JSON and moments read in parallel, merged in id order (the
    // moments are floating point: their sums keep one order).
    let mut members = job.collection("stats")?;
    loop {
        let chunk = next_chunk(&mut members)?;
        if chunk.is_empty() {
            break;
        }
        let parsed: Vec<Result<(EpisodeStats, Summary, Summary), StageError>> = chunk
            .par_iter()
            .map(|dir| hp_stats::read_episode(dir))
            .collect();
        for (s, dir) in parsed.into_iter().zip(&chunk) {
            let (s, state, action) = s?;
            n_eps += 1;
            let embodiment = match embodiments.iter().position(|e| *e == s.embodiment) {
                Some(i) => i,
                None => {
                    embodiments.push(s.embodiment.clone());
                    embodiments.len() - 1
                }
            };
            let too_many = |what: &str| {
                StageError::bad_input(
                    dir.join(hp_stats::sketch::STATS_FILE),
                    None,
                    what.to_string(),
                )
            };
            seen.push(Seen {
                frames: u32::try_from(s.frames)
                    .map_err(|_| too_many("more than 2^32 frames in one episode"))?,
                embodiment: u16::try_from(embodiment)
                    .map_err(|_| too_many("more than 65,536 embodiments in the dataset"))?,
            });
            *durations_seen
                .entry((!s.embodiment.contains("human"), s.duration_s.to_bits()))
                .or_insert(0u64) += 1;
            for g in group_names(&s.embodiment) {
                let entry = groups.entry(g).or_default();
                entry.episodes += 1;
                entry.frames += s.frames;
                entry.state.merge_moments(&state);
                entry.action.merge_moments(&action);
            }
            let task = s.labels.task.clone().unwrap_or_else(|| "-".into());
            let human = s.embodiment.contains("human");
            let c = counts
                .entry((task.clone(), s.embodiment.clone()))
                .or_insert((0, 0));
            c.0 += 1;
            c.1 += s.frames;
            for (k, v) in [
                ("background", &s.labels.background),
                ("object", &s.labels.object),
            ] {
                if let Some(v) = v {
                    *labels
                        .entry(s.embodiment.clone())
                        .or_default()
                        .entry(k.into())
                        .or_default()
                        .entry(v.clone())
                        .or_insert(0) += 1;
                }
            }
            if let Some(p) = s.labels.placement.filter(|&p| p < 9) {
                coverage.entry(s.embodiment.clone()).or_insert([0; 9])[p as usize] += 1;
            }
            let d = &mut durations.entry(task).or_default()[(!human) as usize];
            d.0 += 1;
            d.1 += s.duration_s;
            let l = lengths.entry(s.embodiment.clone()).or_insert((
                0,
                0.0,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ));
            l.0 += 1;
            l.1 += s.duration_s;
            l.2 = l.2.min(s.duration_s);
            l.3 = l.3.max(s.duration_s);
            longest = longest.max(s.duration_s);
        }
    }
    let mut length_hist = [vec![0.0; LENGTH_BINS], vec![0.0; LENGTH_BINS]];
    if longest > 0.0 {
        for (&(robot, bits), &n) in &durations_seen {
            let d = f64::from_bits(bits);
            let b = ((d / longest * LENGTH_BINS as f64) as usize).min(LENGTH_BINS - 1);
            length_hist[robot as usize][b] += n as f64;
        }
    }
    // Groups by index (in name order), and the groups each embodiment counts in.
    let names: Vec<&str> = groups.keys().map(String::as_str).collect();
    let in_groups: Vec<Vec<usize>> = embodiments
        .iter()
        .map(|e| {
            group_names(e)
                .iter()
                .filter_map(|g| names.iter().position(|n| n == g))
                .collect()
        })
        .collect();
    // Quantile passes (at least one: it also counts the histograms), over the sketches
    // only. The counts are integers, so their sum is the same in any order and split.
    // One counter per bin of the range (answered in one pass) where the counters fit
    // `dense_mib`; else radix windows of 256 slots (2–3 passes).
    let threads = rayon::current_num_threads().max(1);
    let dense_mib = job.param_i64("dense_mib")?;
    let dense_bytes = u64::try_from(dense_mib)
        .map_err(|_| {
            StageError::internal(format!(
                "parameter `dense_mib` must be >= 0, got {dense_mib}"
            ))
        })?
        .saturating_mul(1 << 20);
    let dense_of = |g: &Group| {
        [&g.state, &g.action]
            .map(|s| hp_stats::QuantileSelect::dense_counters(&s.min, &s.max))
            .into_iter()
            .fold(0, u64::saturating_add)
    };
    // Dense: every thread counts an episode once, into its embodiment's counters (over
    // the range of the group named after it, which holds all of the embodiment's bins);
    // each group's counters are then the sum of its embodiments', and its histograms are
    // read off them. So the memory is one copy of every embodiment's counters per
    // thread, and one of every group's.
    let own: Vec<usize> = embodiments
        .iter()
        .map(|e| names.iter().position(|n| n == e))
        .collect::<Option<_>>()
        .ok_or_else(|| StageError::internal("an embodiment without its own group".to_string()))?;
    let own_bins = own
        .iter()
        .map(|&g| dense_of(&groups[names[g]]))
        .fold(0, u64::saturating_add);
    let group_bins = groups.values().map(dense_of).fold(0, u64::saturating_add);
    let dense = own_bins
        .saturating_mul(threads as u64)
        .saturating_add(group_bins)
        .saturating_mul(8)
        <= dense_bytes;
    let new_sel = |s: &Summary| {
        if dense {
            hp_stats::QuantileSelect::new_dense(s.count, &s.min, &s.max)
        } else {
            hp_stats::QuantileSelect::new(s.count, &s.min, &s.max)
        }
    };
    let new_hist = |s: &Summary| hp_stats::CoarseHistograms::new(HIST_BINS, &s.min, &s.max);
    let mut sel: Vec<[hp_stats::QuantileSelect; 2]> = groups
        .values()
        .map(|v| [new_sel(&v.state), new_sel(&v.action)])
        .collect();
    let mut hist: Vec<[hp_stats::CoarseHistograms; 2]> = groups
        .values()
        .map(|v| [new_hist(&v.state), new_hist(&v.action)])
        .collect();
    let passes = if dense {
        dense_pass(job, &seen, &own, &in_groups, threads, &mut sel, &mut hist)?;
        1
    } else {
        radix_passes(job, &seen, &in_groups, threads, &mut sel, &mut hist)?
    };
    report.count("quantile_passes", passes);
    let sel: BTreeMap<&str, &[hp_stats::QuantileSelect; 2]> =
        names.iter().copied().zip(sel.iter()).collect();
    let hist: BTreeMap<&str, [hp_stats::CoarseHistograms; 2]> =
        names.iter().copied().zip(hist).collect();
    let mut gjson = serde_json::Map::new();
    for (g, v) in &groups {
        let [ss, sa] = &sel[g.as_str()];
        gjson.insert(
            g.clone(),
            json!({"episodes": v.episodes, "frames": v.frames, "state": table(&v.state, ss), "action": table(&v.action, sa)}),
        );
    }
    let mean = |&(n, sum): &(u64, f64)| (n > 0).then(|| sum / n as f64);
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
        "episodes": n_eps,
        "fields": dim_names(),
        "quantile_method": "inverted_cdf",
        "quantile_abs_error": BIN / 2.0,
        "std_clip": 1e-2,
        "groups": gjson,
        "counts": counts.iter().map(|((t, e), (n, f))| json!({"task": t, "embodiment": e, "episodes": n, "frames": f})).collect::<Vec<_>>(),
        "labels": labels,
        "placement_coverage": coverage,
        "empirical_alpha": alpha,
        "duration_s": lengths.iter().map(|(e, &(n, sum, lo, hi))| (e.clone(), json!({"mean": mean(&(n, sum)), "min": lo, "max": hi}))).collect::<BTreeMap<_, _>>(),
    });
    let dir = job.output_dir("report")?;
    let p = dir.join("stats.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&out).map_err(StageError::from_error)? + "\n",
    )
    .map_err(|e| StageError::io(&p, e))?;
    // The Markdown report.
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Dataset report\n\n{} episodes.\n\n## Episodes and frames per task × embodiment\n",
        n_eps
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
    for (g, [hs, ha]) in &hist {
        hjson.insert(
            g.to_string(),
            json!({"state": histograms(hs), "action": histograms(ha)}),
        );
    }
    let hp = dir.join("histograms.json");
    std::fs::write(
        &hp,
        serde_json::to_string(
            &json!({"schema": SCHEMA, "bins": HIST_BINS, "fields": dim_names(), "groups": hjson}),
        )
        .map_err(StageError::from_error)?
            + "\n",
    )
    .map_err(|e| StageError::io(&hp, e))?;
    let plots = write_plots(
        dir,
        (longest, length_hist),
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
    report.count("episodes", n_eps);
    report.count("plots", plots.len() as u64);
    Ok(())
}

const HIST_BINS: usize = 40;

const LENGTH_BINS: usize = 20;

/// Per dimension: `lo`, `hi` and `counts` of [`HIST_BINS`] equal bins, from the sketches.
/// A chunk of the collection's episode folders, with their `Seen` from the first pass.
type Chunk<'a> = (Vec<std::path::PathBuf>, &'a [Seen]);

/// The first pass's chunk of the collection and its episodes' `Seen`, checked to be the
/// same episodes in the same order.
fn pass_chunk<'a>(
    members: &mut hp_core::stage::Members,
    seen: &'a [Seen],
    at: &mut usize,
) -> Result<Option<Chunk<'a>>, StageError> {
    let chunk = next_chunk(members)?;
    if chunk.is_empty() {
        if *at != seen.len() {
            return Err(StageError::internal(
                "the stats collection lost episodes between passes".to_string(),
            ));
        }
        return Ok(None);
    }
    let Some(meta) = seen.get(*at..*at + chunk.len()) else {
        return Err(StageError::internal(format!(
            "{}: more episodes than in the first pass",
            chunk[0].display()
        )));
    };
    *at += chunk.len();
    Ok(Some((chunk, meta)))
}

/// One pass over the collection in chunks, each chunk split over the threads in order:
/// `count(part, episode folder, seen)` for every episode, into its thread's `part`. The
/// first failure in id order is returned, as a sequential pass would report it.
fn count_pass<C: Send>(
    job: &Job,
    seen: &[Seen],
    parts: &mut [C],
    count: impl Fn(&mut C, &std::path::Path, &Seen) -> Result<(), StageError> + Sync,
) -> Result<(), StageError> {
    let threads = parts.len().max(1);
    let mut members = job.collection("stats")?;
    let mut at = 0usize;
    while let Some((chunk, meta)) = pass_chunk(&mut members, seen, &mut at)? {
        let part = chunk.len().div_ceil(threads);
        let counted: Vec<Result<(), StageError>> = parts
            .par_iter_mut()
            .zip(chunk.par_chunks(part).zip(meta.par_chunks(part)))
            .map(|(c, (dirs, meta))| {
                for (dir, e) in dirs.iter().zip(meta) {
                    count(c, dir, e)?;
                }
                Ok(())
            })
            .collect();
        counted.into_iter().collect::<Result<(), _>>()?;
    }
    Ok(())
}

/// One pass over the sketches into dense counters (`QuantileSelect::new_dense` in
/// `sel`): each episode is decoded without allocating and counted once, into its
/// embodiment's counters (`own[e]`: the group named after it); then every group's
/// counters are the sum of its embodiments', and its histograms are read off them.
/// Equal, count for count, to adding every sketch to every group it counts in.
fn dense_pass(
    job: &Job,
    seen: &[Seen],
    own: &[usize],
    in_groups: &[Vec<usize>],
    threads: usize,
    sel: &mut [[hp_stats::QuantileSelect; 2]],
    hist: &mut [[hp_stats::CoarseHistograms; 2]],
) -> Result<(), StageError> {
    let empty = || -> Vec<[hp_stats::QuantileSelect; 2]> {
        own.iter()
            .map(|&g| [sel[g][0].empty_like(), sel[g][1].empty_like()])
            .collect()
    };
    let mut parts: Vec<Vec<[hp_stats::QuantileSelect; 2]>> =
        (0..threads).map(|_| empty()).collect();
    count_pass(job, seen, &mut parts, |c, dir, e| {
        let p = dir.join(hp_stats::sketch::STATS_FILE);
        let bytes =
            std::fs::read(&p).map_err(|err| StageError::bad_input(&p, None, err.to_string()))?;
        let bad = |what: String| StageError::bad_input(&p, None, what);
        let n = hp_stats::sketch::frames(&bytes).map_err(|x| bad(x.to_string()))?;
        if n != u64::from(e.frames) {
            return Err(bad(format!(
                "sketches of {n} frames, {} in the first pass (changed since?)",
                e.frames
            )));
        }
        let own = &mut c[usize::from(e.embodiment)];
        let mut outside = 0usize;
        hp_stats::sketch::decode_each(&bytes, |s, k, pairs| {
            outside += own[s].add_dim(k, pairs);
        })
        .map_err(|x| bad(x.to_string()))?;
        if outside > 0 {
            return Err(bad(format!(
                "{outside} sketch bins outside the min and max at the file's head"
            )));
        }
        Ok(())
    })?;
    // Every thread's counts into the first's.
    let Some((by_embodiment, rest)) = parts.split_first_mut() else {
        return Err(StageError::internal("no counting threads".to_string()));
    };
    for c in rest.iter() {
        for (s, cs) in by_embodiment.iter_mut().zip(c) {
            s[0].merge_counts(&cs[0]);
            s[1].merge_counts(&cs[1]);
        }
    }
    for (e, groups) in in_groups.iter().enumerate() {
        for &g in groups {
            for i in 0..2 {
                sel[g][i]
                    .add_dense(&by_embodiment[e][i])
                    .map_err(StageError::internal)?;
            }
        }
    }
    for (s, h) in sel.iter_mut().zip(hist) {
        for i in 0..2 {
            h[i].add_dense(&s[i]).map_err(StageError::internal)?;
            s[i].end_pass();
        }
    }
    if sel.iter().flatten().any(|s| s.pending()) {
        return Err(StageError::internal(
            "a dense quantile selection left a window open".to_string(),
        ));
    }
    Ok(())
}

/// Radix passes over the sketches (`QuantileSelect::new` in `sel`), where dense
/// counters would not fit: each episode counted into every group it counts in, the
/// histograms in the first pass, until every quantile's window is one bin. Returns the
/// passes taken.
fn radix_passes(
    job: &Job,
    seen: &[Seen],
    in_groups: &[Vec<usize>],
    threads: usize,
    sel: &mut [[hp_stats::QuantileSelect; 2]],
    hist: &mut [[hp_stats::CoarseHistograms; 2]],
) -> Result<u64, StageError> {
    let mut passes = 0;
    let mut first = true;
    while first || sel.iter().flatten().any(|s| s.pending()) {
        // Each thread counts its share of every chunk into its own zeroed copy of the
        // windows, kept for the whole pass and merged at its end.
        let mut parts: Vec<Counts> = (0..threads)
            .map(|_| Counts::empty_like(sel, first.then_some(&hist[..])))
            .collect();
        count_pass(job, seen, &mut parts, |c, dir, e| {
            let (state, action) = read_sketches(dir, u64::from(e.frames))?;
            for &g in &in_groups[usize::from(e.embodiment)] {
                c.sel[g][0].add(&state);
                c.sel[g][1].add(&action);
                if let Some(h) = &mut c.hist {
                    h[g][0].add(&state);
                    h[g][1].add(&action);
                }
            }
            Ok(())
        })?;
        for c in &parts {
            for (s, cs) in sel.iter_mut().zip(&c.sel) {
                s[0].merge_counts(&cs[0]);
                s[1].merge_counts(&cs[1]);
            }
            if let Some(ch) = &c.hist {
                for (h, chh) in hist.iter_mut().zip(ch) {
                    h[0].merge_counts(&chh[0]);
                    h[1].merge_counts(&chh[1]);
                }
            }
        }
        for s in sel.iter_mut().flatten() {
            s.end_pass();
        }
        first = false;
        passes += 1;
    }
    Ok(passes)
}

fn histograms(h: &hp_stats::CoarseHistograms) -> Value {
    (0..DIM)
        .map(|k| {
            let (lo, hi) = h.range(k);
            json!({"lo": lo, "hi": hi, "counts": h.counts[k]})
        })
        .collect()
}

/// The report's PNG plots under `plots/`; returns their file names.
fn write_plots(
    dir: &std::path::Path,
    (longest, length_hist): (f64, [Vec<f64>; 2]),
    durations: &BTreeMap<String, [(u64, f64); 2]>,
    alpha: &BTreeMap<String, Value>,
    coverage: &BTreeMap<String, [u64; 9]>,
    groups: &BTreeMap<String, Group>,
    alpha_used: f64,
) -> Result<Vec<String>, StageError> {
    let pdir = dir.join("plots");
    std::fs::create_dir_all(&pdir).map_err(|e| StageError::io(&pdir, e))?;
    // Drawn here, encoded at the end on the stage's threads.
    let mut drawn: Vec<(String, plot::Canvas)> = Vec::new();
    let mut save = |name: &str, c: plot::Canvas| -> Result<(), StageError> {
        drawn.push((name.to_string(), c));
        Ok(())
    };
    let tasks: Vec<String> = durations.keys().cloned().collect();
    let sides = ["human".to_string(), "robot".to_string()];
    let per_side = |f: &dyn Fn(&(u64, f64)) -> f64| -> Vec<(String, Vec<f64>)> {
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
            &per_side(&|v| v.0 as f64),
            None,
        ),
    )?;
    save(
        "completion_time_per_task.png",
        plot::bar_chart(
            "Mean completion time per task (s)",
            &tasks,
            &per_side(&|&(n, sum)| if n == 0 { 0.0 } else { sum / n as f64 }),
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
    if longest > 0.0 {
        let bins = LENGTH_BINS;
        let h = length_hist;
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
    let std_of = |g: &str| groups.get(g).map(|x| x.action.std_n1());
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
    drawn
        .par_iter()
        .map(|(name, c)| c.save_png(&pdir.join(name)).map_err(StageError::internal))
        .collect::<Result<(), _>>()?;
    Ok(drawn.into_iter().map(|(name, _)| name).collect())
}
