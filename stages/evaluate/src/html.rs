//! `report.html`: one self-contained page (inline CSS and SVG, no script, no external
//! resource) with the tables of `report.md` and vector plots with axis labels and
//! legends: success per axis with its Wilson interval, goal error per axis, the
//! placement heat map of each model (and, with `closed_loop`, the closed-loop table and
//! heat maps, `heatmap-closed-loop-<model>`), and with `sweep` success and goal error against
//! one embodiment's training episodes (`plot-sweep-*`). Element ids (`table-*`, `plot-*`, `heatmap-*`) are
//! stable for tests and for linking.

use std::fmt::Write as _;

use serde_json::Value;

use crate::{AXES, AXIS_TITLES};

pub(crate) const PALETTE: [&str; 8] = [
    "#1b6ca8", "#e07b39", "#3a9d5d", "#b23a48", "#7b5ea7", "#8c6d31", "#c2528b", "#4d4d4d",
];

pub(crate) fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A value for a model and axis from `by_axis`.
fn get(m: &Value, model: &str, axis: &str, key: &str) -> Option<f64> {
    m["by_axis"][model][axis][key].as_f64()
}

/// The smallest of 1, 2, 5 × 10^k at or above `x` (the y-axis top).
pub(crate) fn nice_ceiling(x: f64) -> f64 {
    if x <= 0.0 || !x.is_finite() {
        return 1.0;
    }
    let p = 10f64.powf(x.log10().floor());
    for f in [1.0, 2.0, 5.0, 10.0] {
        if f * p >= x {
            return f * p;
        }
    }
    10.0 * p
}

/// Per (model, axis): an interval drawn as a whisker.
type Interval<'a> = &'a dyn Fn(&str, &str) -> Option<(f64, f64)>;

/// A grouped bar chart: one group per axis, one bar per model; `whiskers` gives an
/// interval per bar (Wilson) where known.
#[allow(clippy::too_many_arguments)]
fn bars(
    id: &str,
    title: &str,
    y_label: &str,
    models: &[(String, String)],
    value: &dyn Fn(&str, &str) -> Option<f64>,
    whiskers: Interval<'_>,
    y_max: f64,
    fmt_tick: &dyn Fn(f64) -> String,
) -> String {
    let (w, h) = (720.0, 340.0);
    let (l, r, t, b) = (70.0, 170.0, 40.0, 60.0);
    let (pw, ph) = (w - l - r, h - t - b);
    let y = |v: f64| t + ph * (1.0 - (v / y_max).clamp(0.0, 1.0));
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg id="{id}" class="plot" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img"><title>{}</title>"#,
        esc(title)
    );
    let _ = write!(
        s,
        r#"<text class="plot-title" x="{}" y="22" text-anchor="middle">{}</text>"#,
        l + pw / 2.0,
        esc(title)
    );
    // Y ticks and grid.
    for k in 0..=4 {
        let v = y_max * k as f64 / 4.0;
        let yy = y(v);
        let _ = write!(
            s,
            r##"<line x1="{l}" x2="{}" y1="{yy:.1}" y2="{yy:.1}" stroke="#ddd"/><text class="tick" x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
            l + pw,
            l - 6.0,
            yy + 4.0,
            esc(&fmt_tick(v))
        );
    }
    let _ = write!(
        s,
        r#"<text class="axis-label" transform="translate(18 {:.1}) rotate(-90)" text-anchor="middle">{}</text>"#,
        t + ph / 2.0,
        esc(y_label)
    );
    let group = pw / AXES.len() as f64;
    let bw = (group * 0.8) / models.len().max(1) as f64;
    for (a, axis) in AXES.iter().enumerate() {
        let gx = l + group * a as f64 + group * 0.1;
        for (k, model) in models.iter().enumerate() {
            let x = gx + bw * k as f64;
            let colour = PALETTE[k % PALETTE.len()];
            match value(&model.0, axis) {
                Some(v) => {
                    let _ = write!(
                        s,
                        r#"<rect class="bar" data-model="{}" data-axis="{axis}" x="{x:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{colour}"><title>{}: {}</title></rect>"#,
                        esc(&model.0),
                        y(v),
                        bw * 0.9,
                        (t + ph - y(v)).max(0.0),
                        esc(&model.1),
                        esc(&fmt_tick(v))
                    );
                    if let Some((lo, hi)) = whiskers(&model.0, axis) {
                        let cx = x + bw * 0.45;
                        let _ = write!(
                            s,
                            r##"<path class="whisker" d="M{cx:.1} {:.1} V{:.1} M{:.1} {:.1} H{:.1} M{:.1} {:.1} H{:.1}" stroke="#222" fill="none"/>"##,
                            y(lo),
                            y(hi),
                            cx - 4.0,
                            y(lo),
                            cx + 4.0,
                            cx - 4.0,
                            y(hi),
                            cx + 4.0
                        );
                    }
                }
                None => {
                    let _ = write!(
                        s,
                        r#"<text class="na" x="{:.1}" y="{:.1}" text-anchor="middle">–</text>"#,
                        x + bw * 0.45,
                        t + ph - 4.0
                    );
                }
            }
        }
        let _ = write!(
            s,
            r#"<text class="category" x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            l + group * (a as f64 + 0.5),
            t + ph + 18.0,
            esc(AXIS_TITLES[a])
        );
    }
    let _ = write!(
        s,
        r##"<line x1="{l}" x2="{}" y1="{:.1}" y2="{:.1}" stroke="#444"/><text class="axis-label" x="{:.1}" y="{:.1}" text-anchor="middle">test set (generalization axis)</text>"##,
        l + pw,
        t + ph,
        t + ph,
        l + pw / 2.0,
        h - 12.0
    );
    s += r#"<g class="legend">"#;
    for (k, model) in models.iter().enumerate() {
        let ly = t + 18.0 * k as f64;
        let _ = write!(
            s,
            r#"<rect x="{}" y="{ly:.1}" width="12" height="12" fill="{}"/><text class="legend-entry" x="{}" y="{:.1}">{}</text>"#,
            l + pw + 20.0,
            PALETTE[k % PALETTE.len()],
            l + pw + 38.0,
            ly + 10.5,
            esc(&model.1)
        );
    }
    s += "</g></svg>";
    s
}

/// One model's 3×3 placement grid, coloured by success rate.
/// A 3×3 placement heat map of `grids[model]` (cells `{successes, <count>, rate}`), as
/// `<svg id="<prefix>-<model>">`: the offline success proxy (`heatmap`, count `scored`) or
/// the closed-loop success (`heatmap-closed-loop`, count `rollouts`).
fn heatmap(
    grids: &Value,
    model: &str,
    label: &str,
    (prefix, what, count): (&str, &str, &str),
) -> String {
    let (cell, l, t) = (90.0, 80.0, 40.0);
    let (w, h) = (l + 3.0 * cell + 150.0, t + 3.0 * cell + 50.0);
    let id = format!("{prefix}-{}", esc(model));
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg id="{id}" class="heatmap" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img"><title>{what} per placement cell: {}</title>"#,
        esc(model)
    );
    let _ = write!(
        s,
        r#"<text class="plot-title" x="{}" y="22" text-anchor="middle">{}: {what} per placement cell</text>"#,
        l + 1.5 * cell,
        esc(label)
    );
    let grid = grids[model].as_array();
    for r in 0..3 {
        for c in 0..3 {
            let v = grid.and_then(|g| g.get(r)).and_then(|row| row.get(c));
            let rate = v.and_then(|v| v["rate"].as_f64());
            // White (0) to green (1); grey where no episode was scored.
            let fill = match rate {
                Some(x) => {
                    let g = |a: f64, b: f64| (a + (b - a) * x).round() as u8;
                    format!(
                        "#{:02x}{:02x}{:02x}",
                        g(255.0, 46.0),
                        g(255.0, 139.0),
                        g(255.0, 87.0)
                    )
                }
                None => "#e8e8e8".into(),
            };
            let label = match (rate, v) {
                (Some(x), Some(v)) => {
                    format!("{:.0} % ({}/{})", 100.0 * x, v["successes"], v[count])
                }
                _ => "–".into(),
            };
            let (x, y) = (l + cell * c as f64, t + cell * r as f64);
            let _ = write!(
                s,
                r##"<rect class="cell" data-cell="{}" x="{x}" y="{y}" width="{cell}" height="{cell}" fill="{fill}" stroke="#888"/><text x="{}" y="{}" text-anchor="middle">{}</text>"##,
                3 * r + c,
                x + cell / 2.0,
                y + cell / 2.0 + 5.0,
                esc(&label)
            );
        }
        let _ = write!(
            s,
            r#"<text class="tick" x="{}" y="{}" text-anchor="end">row {r}</text>"#,
            l - 8.0,
            t + cell * (r as f64 + 0.5) + 4.0
        );
    }
    for (c, name) in ["left", "centre", "right"].iter().enumerate() {
        let _ = write!(
            s,
            r#"<text class="tick" x="{}" y="{}" text-anchor="middle">{name}</text>"#,
            l + cell * (c as f64 + 0.5),
            t + 3.0 * cell + 18.0
        );
    }
    let _ = write!(
        s,
        r#"<text class="axis-label" x="{}" y="{}" text-anchor="middle">column (left to right); rows away from the body</text>"#,
        l + 1.5 * cell,
        h - 8.0
    );
    // The colour scale's legend.
    let _ = write!(
        s,
        r##"<g class="legend"><rect x="{}" y="{t}" width="14" height="14" fill="#ffffff" stroke="#888"/><text class="legend-entry" x="{}" y="{}">0 % success</text><rect x="{}" y="{}" width="14" height="14" fill="#2e8b57" stroke="#888"/><text class="legend-entry" x="{}" y="{}">100 % success</text><rect x="{}" y="{}" width="14" height="14" fill="#e8e8e8" stroke="#888"/><text class="legend-entry" x="{}" y="{}">no test episode</text></g>"##,
        l + 3.0 * cell + 16.0,
        l + 3.0 * cell + 36.0,
        t + 12.0,
        l + 3.0 * cell + 16.0,
        t + 22.0,
        l + 3.0 * cell + 36.0,
        t + 34.0,
        l + 3.0 * cell + 16.0,
        t + 44.0,
        l + 3.0 * cell + 36.0,
        t + 56.0
    );
    s += "</svg>";
    s
}

/// A table: rows models, columns the axes, `f` formats a cell.
fn table(
    id: &str,
    caption: &str,
    m: &Value,
    models: &[(String, String)],
    f: &dyn Fn(&Value) -> String,
) -> String {
    let mut s = format!(
        r#"<table id="{id}"><caption>{}</caption><thead><tr><th>model</th>"#,
        esc(caption)
    );
    for t in AXIS_TITLES {
        let _ = write!(s, "<th>{}</th>", esc(t));
    }
    s += "</tr></thead><tbody>";
    for (model, label) in models {
        let _ = write!(s, "<tr><th>{}</th>", esc(label));
        for a in AXES {
            let _ = write!(s, "<td>{}</td>", esc(&f(&m["by_axis"][model][a])));
        }
        s += "</tr>";
    }
    s += "</tbody></table>";
    s
}

pub(crate) fn report_html(
    m: &Value,
    models: &[(String, String)],
    pct: &dyn Fn(&Value) -> String,
    num: &dyn Fn(&Value, &str, usize) -> String,
) -> String {
    let mut s = String::from(
        r#"<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Evaluation on held-out test episodes</title>
<style>
body { font-family: sans-serif; margin: 2em; color: #222; max-width: 70em; }
table { border-collapse: collapse; margin: 1em 0 2em; }
caption { text-align: left; font-weight: bold; padding: 0.3em 0; }
th, td { border: 1px solid #bbb; padding: 0.3em 0.7em; text-align: right; }
thead th { background: #f0f0f0; }
tbody th { text-align: left; }
svg { display: block; margin: 1em 0 2em; font-size: 12px; }
.plot-title { font-size: 14px; font-weight: bold; }
.axis-label { font-size: 13px; }
</style></head><body>
<h1>Evaluation on held-out test episodes</h1>
"#,
    );
    let _ = write!(
        s,
        "<p>{} test episodes; success proxy: the predicted grasp-hand wrist within {} mm of the true grasp point at the grasp frame, the hand closed. Rates with 95 % Wilson intervals (<code>metrics.json</code>, <code>episodes.parquet</code>).</p>",
        m["episodes"], m["thresholds"]["success_mm"]
    );
    s += "<h2>Success rate (Table 1)</h2>";
    s += &table(
        "table-success",
        "success rate per test axis",
        m,
        models,
        pct,
    );
    s += &bars(
        "plot-success",
        "Success rate per test axis (95 % Wilson interval)",
        "success rate (%)",
        models,
        &|md, a| get(m, md, a, "rate"),
        &|md, a| {
            let w = m["by_axis"][md][a]["wilson95"].as_array()?;
            Some((w.first()?.as_f64()?, w.get(1)?.as_f64()?))
        },
        1.0,
        &|v| format!("{:.0}", 100.0 * v),
    );
    if m["sweep"].is_object() {
        let sw = &m["sweep"];
        let emb = sw["embodiment"].as_str().unwrap_or("");
        let _ = write!(s, "<h2>Against training episodes of {}</h2>", esc(emb));
        s += &crate::sweep::sweep_svg(
            sw,
            "plot-sweep-success",
            &format!("Success against training episodes of {emb} (all test axes)"),
            "rate",
            "success rate (%)",
            &PALETTE,
            &esc,
        );
        s += &crate::sweep::sweep_svg(
            sw,
            "plot-sweep-goal",
            &format!("Goal error against training episodes of {emb}"),
            "goal_mm",
            "goal error (mm)",
            &PALETTE,
            &esc,
        );
    }
    if m["closed_loop"].is_object() {
        s += "<h2>Closed-loop success (simulator)</h2>";
        // `closed_loop` has `by_axis` in the offline tables' shape: the same table.
        s += &table(
            "table-closed-loop",
            "closed-loop success per test axis (rollouts in the kinematic simulator)",
            &m["closed_loop"],
            models,
            &|c| match (c["successes"].as_u64(), c["rollouts"].as_u64()) {
                (Some(k), Some(n)) => {
                    let w = c["wilson95"].as_array();
                    let lo = w
                        .and_then(|w| w.first())
                        .and_then(Value::as_f64)
                        .unwrap_or(0.0);
                    let hi = w
                        .and_then(|w| w.get(1))
                        .and_then(Value::as_f64)
                        .unwrap_or(0.0);
                    format!("{k}/{n} [{:.0}, {:.0}]", 100.0 * lo, 100.0 * hi)
                }
                _ => "–".into(),
            },
        );
        // Per task: rows (model, task), columns the axes and all, `k/n`.
        s += r#"<table id="table-closed-loop-task"><caption>closed-loop success per task (successes/rollouts)</caption><thead><tr><th>model</th><th>task</th>"#;
        for t in AXIS_TITLES.iter().chain(&["all"]) {
            let _ = write!(s, "<th>{}</th>", esc(t));
        }
        s += "</tr></thead><tbody>";
        for (model, label) in models {
            let Some(tasks) = m["closed_loop"]["by_task"][model].as_object() else {
                continue;
            };
            for (task, row) in tasks {
                let _ = write!(s, "<tr><th>{}</th><td>{}</td>", esc(label), esc(task));
                for a in AXES.iter().chain(&["all"]) {
                    let c = &row[*a];
                    let cell = match (c["successes"].as_u64(), c["rollouts"].as_u64()) {
                        (Some(k), Some(n)) => format!("{k}/{n}"),
                        _ => "–".into(),
                    };
                    let _ = write!(s, "<td>{}</td>", esc(&cell));
                }
                s += "</tr>";
            }
        }
        s += "</tbody></table>";
    }
    s += "<h2>Goal error</h2>";
    s += &table(
        "table-goal",
        "goal error (mm): predicted grasp-hand wrist vs the true grasp point",
        m,
        models,
        &|v| num(v, "goal_mm", 1),
    );
    let top = models
        .iter()
        .flat_map(|md| AXES.iter().filter_map(|a| get(m, &md.0, a, "goal_mm")))
        .fold(0.0, f64::max);
    s += &bars(
        "plot-goal",
        "Mean goal error per test axis",
        "goal error (mm)",
        models,
        &|md, a| get(m, md, a, "goal_mm"),
        &|_, _| None,
        nice_ceiling(top),
        &|v| format!("{v:.0}"),
    );
    s += "<h2>Offline errors</h2>";
    for (id, caption, key, digits) in [
        ("table-l1", "normalized L1 of the chunk", "l1_norm", 3),
        (
            "table-wrist-pos",
            "wrist position error (mm)",
            "wrist_pos_mm",
            1,
        ),
        (
            "table-wrist-rot",
            "wrist orientation error (deg)",
            "wrist_rot_deg",
            1,
        ),
        ("table-tip", "fingertip error (mm)", "tip_mm", 1),
        (
            "table-hand",
            "hand open/close agreement",
            "hand_agreement",
            3,
        ),
    ] {
        s += &table(id, caption, m, models, &|v| num(v, key, digits));
    }
    s += "<h2>Success per placement cell</h2>";
    for (model, label) in models {
        s += &heatmap(
            &m["placement_heatmap"],
            model,
            label,
            ("heatmap", "success", "scored"),
        );
    }
    if m["closed_loop"].is_object() {
        s += "<h2>Closed-loop success per placement cell (simulator)</h2>";
        for (model, label) in models {
            s += &heatmap(
                &m["closed_loop"]["placement_heatmap"],
                model,
                label,
                ("heatmap-closed-loop", "closed-loop success", "rollouts"),
            );
        }
    }
    s += "</body></html>\n";
    s
}
