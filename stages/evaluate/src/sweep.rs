//! The `sweep` view (the paper's cross-embodiment figure): success and goal error against
//! the number of one embodiment's training episodes, one line per model family (the
//! stage name before `@`: `alone@2` and `alone@3` are two points of `alone`). Each
//! checkpoint says how many episodes of each embodiment it trained on
//! (`train_episodes_by_embodiment` in its provenance).

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde_json::{Value, json};

use crate::{Kind, Model};

/// `{embodiment, series: [{family, points: [{model, x, successes, scored, rate,
/// wilson95, goal_mm}]}]}` from the pooled (`all`) cells, points by x then model.
pub(crate) fn sweep(embodiment: &str, models: &[Model], by_axis: &Value) -> Result<Value, String> {
    let mut families: BTreeMap<String, Vec<(u64, Value)>> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    for m in models {
        let Kind::Checkpoint(b) = &m.kind else {
            continue;
        };
        let counts = &b.0.config.provenance["train_episodes_by_embodiment"];
        if !counts.is_object() {
            return Err(format!(
                "`sweep`: checkpoint {} does not record its episodes per embodiment (trained before train recorded them: retrain it)",
                m.source
            ));
        }
        let x = counts[embodiment].as_u64().unwrap_or(0);
        let family = m.name.split('@').next().unwrap_or(&m.name).to_string();
        if !order.contains(&family) {
            order.push(family.clone());
        }
        let c = &by_axis[&m.name]["all"];
        families.entry(family).or_default().push((
            x,
            json!({"model": m.name, "x": x, "successes": c["successes"], "scored": c["scored"],
                   "rate": c["rate"], "wilson95": c["wilson95"], "goal_mm": c["goal_mm"]}),
        ));
    }
    if order.is_empty() {
        return Err("`sweep`: no checkpoints to put on it".into());
    }
    let series: Vec<Value> = order
        .iter()
        .map(|f| {
            let mut pts = families.remove(f).unwrap_or_default();
            pts.sort_by(|a, b| (a.0, a.1["model"].as_str()).cmp(&(b.0, b.1["model"].as_str())));
            json!({"family": f, "points": pts.into_iter().map(|p| p.1).collect::<Vec<_>>()})
        })
        .collect();
    Ok(json!({"embodiment": embodiment, "series": series}))
}

/// The distinct x values of every series, ascending.
fn xs(sw: &Value) -> Vec<u64> {
    let mut v: Vec<u64> = sw["series"]
        .as_array()
        .into_iter()
        .flatten()
        .flat_map(|s| s["points"].as_array().into_iter().flatten())
        .filter_map(|p| p["x"].as_u64())
        .collect();
    v.sort();
    v.dedup();
    v
}

/// The markdown section: a table per quantity, rows = families, columns = x.
pub(crate) fn sweep_md(sw: &Value, pct: &dyn Fn(&Value) -> String) -> String {
    let x = xs(sw);
    let emb = sw["embodiment"].as_str().unwrap_or("");
    let mut s = format!(
        "## Success against training episodes of `{emb}` (all test axes pooled)\n\n| model | {} |\n|---|{}\n",
        x.iter()
            .map(|v| format!("{v} episodes"))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(x.len())
    );
    let mut goal = String::from("\nGoal error (mm):\n\n");
    goal += &format!(
        "| model | {} |\n|---|{}\n",
        x.iter()
            .map(|v| format!("{v} episodes"))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(x.len())
    );
    for f in sw["series"].as_array().into_iter().flatten() {
        let pts = f["points"].as_array().cloned().unwrap_or_default();
        let at = |v: u64| pts.iter().find(|p| p["x"].as_u64() == Some(v));
        let cells: Vec<String> = x.iter().map(|&v| at(v).map_or("–".into(), pct)).collect();
        s += &format!(
            "| {} | {} |\n",
            f["family"].as_str().unwrap_or(""),
            cells.join(" | ")
        );
        let cells: Vec<String> = x
            .iter()
            .map(|&v| {
                at(v)
                    .and_then(|p| p["goal_mm"].as_f64())
                    .map_or("–".into(), |g| format!("{g:.1}"))
            })
            .collect();
        goal += &format!(
            "| {} | {} |\n",
            f["family"].as_str().unwrap_or(""),
            cells.join(" | ")
        );
    }
    s + &goal + "\n"
}

/// A line chart of `key` (`rate` with Wilson whiskers, or `goal_mm`) against x, one
/// line and marker set per family, with axis labels and a legend.
pub(crate) fn sweep_svg(
    sw: &Value,
    id: &str,
    title: &str,
    key: &str,
    y_label: &str,
    palette: &[&str],
    esc: &dyn Fn(&str) -> String,
) -> String {
    let x = xs(sw);
    let (w, h) = (720.0, 340.0);
    let (l, r, t, b) = (70.0, 170.0, 40.0, 60.0);
    let (pw, ph) = (w - l - r, h - t - b);
    let series: Vec<&Value> = sw["series"].as_array().into_iter().flatten().collect();
    let top = if key == "rate" {
        1.0
    } else {
        let m = series
            .iter()
            .flat_map(|f| f["points"].as_array().into_iter().flatten())
            .filter_map(|p| p[key].as_f64())
            .fold(0.0, f64::max);
        crate::html::nice_ceiling(m)
    };
    // x by rank (the counts are usually doubling: 5, 10, 20, 40), labelled by value.
    let xpos = |v: u64| -> f64 {
        let i = x.iter().position(|&a| a == v).unwrap_or(0);
        if x.len() <= 1 {
            l + pw / 2.0
        } else {
            l + pw * (0.05 + 0.9 * i as f64 / (x.len() - 1) as f64)
        }
    };
    let y = |v: f64| t + ph * (1.0 - (v / top).clamp(0.0, 1.0));
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg id="{id}" class="plot" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img"><title>{}</title><text class="plot-title" x="{}" y="22" text-anchor="middle">{}</text>"#,
        esc(title),
        l + pw / 2.0,
        esc(title)
    );
    for k in 0..=4 {
        let v = top * k as f64 / 4.0;
        let tick = if key == "rate" {
            format!("{:.0}", 100.0 * v)
        } else {
            format!("{v:.0}")
        };
        let _ = write!(
            s,
            r##"<line x1="{l}" x2="{}" y1="{:.1}" y2="{:.1}" stroke="#ddd"/><text class="tick" x="{}" y="{:.1}" text-anchor="end">{tick}</text>"##,
            l + pw,
            y(v),
            y(v),
            l - 6.0,
            y(v) + 4.0
        );
    }
    for &v in &x {
        let _ = write!(
            s,
            r#"<text class="category" x="{:.1}" y="{:.1}" text-anchor="middle">{v}</text>"#,
            xpos(v),
            t + ph + 18.0
        );
    }
    let _ = write!(
        s,
        r##"<line x1="{l}" x2="{}" y1="{:.1}" y2="{:.1}" stroke="#444"/><text class="axis-label" x="{:.1}" y="{:.1}" text-anchor="middle">training episodes of {}</text><text class="axis-label" transform="translate(18 {:.1}) rotate(-90)" text-anchor="middle">{}</text>"##,
        l + pw,
        t + ph,
        t + ph,
        l + pw / 2.0,
        h - 12.0,
        esc(sw["embodiment"].as_str().unwrap_or("")),
        t + ph / 2.0,
        esc(y_label)
    );
    for (k, f) in series.iter().enumerate() {
        let colour = palette[k % palette.len()];
        let family = f["family"].as_str().unwrap_or("");
        let pts: Vec<(f64, f64, &Value)> = f["points"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|p| Some((xpos(p["x"].as_u64()?), y(p[key].as_f64()?), p)))
            .collect();
        if pts.len() > 1 {
            let d: Vec<String> = pts
                .iter()
                .enumerate()
                .map(|(i, (px, py, _))| {
                    format!("{}{px:.1} {py:.1}", if i == 0 { "M" } else { "L" })
                })
                .collect();
            let _ = write!(
                s,
                r#"<path class="line" data-family="{}" d="{}" stroke="{colour}" stroke-width="2" fill="none"/>"#,
                esc(family),
                d.join(" ")
            );
        }
        for (px, py, p) in &pts {
            if key == "rate"
                && let Some(wl) = p["wilson95"].as_array()
                && let (Some(lo), Some(hi)) = (
                    wl.first().and_then(Value::as_f64),
                    wl.get(1).and_then(Value::as_f64),
                )
            {
                let _ = write!(
                    s,
                    r#"<path class="whisker" d="M{px:.1} {:.1} V{:.1}" stroke="{colour}" fill="none"/>"#,
                    y(lo),
                    y(hi)
                );
            }
            let _ = write!(
                s,
                r#"<circle class="point" data-family="{}" data-model="{}" cx="{px:.1}" cy="{py:.1}" r="4" fill="{colour}"><title>{}: {}</title></circle>"#,
                esc(family),
                esc(p["model"].as_str().unwrap_or("")),
                esc(p["model"].as_str().unwrap_or("")),
                p[key]
            );
        }
    }
    s += r#"<g class="legend">"#;
    for (k, f) in series.iter().enumerate() {
        let ly = t + 18.0 * k as f64;
        let _ = write!(
            s,
            r#"<rect x="{}" y="{ly:.1}" width="12" height="12" fill="{}"/><text class="legend-entry" x="{}" y="{:.1}">{}</text>"#,
            l + pw + 20.0,
            palette[k % palette.len()],
            l + pw + 38.0,
            ly + 10.5,
            esc(f["family"].as_str().unwrap_or(""))
        );
    }
    s += "</g></svg>";
    s
}
