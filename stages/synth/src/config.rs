//! The distributions a world is drawn from (`Config`, one `Dist` per embodiment, with
//! the paper's protocol as defaults), the TOML file over them, and one episode's scene
//! drawn from a `Dist` (with its labels).

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::json;

use hp_world::world::{self, Rng};

/// The distributions, set per embodiment.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub(crate) struct Dist {
    pub(crate) episodes: usize,
    tasks: Vec<String>,
    backgrounds: Vec<String>,
    objects: Vec<String>,
    cells: Vec<u8>,
    /// Relative weights of `cells` (default: uniform).
    cell_weights: Vec<f64>,
}

impl Default for Dist {
    fn default() -> Self {
        Dist {
            episodes: 0,
            tasks: world::TASKS.iter().map(|s| s.to_string()).collect(),
            backgrounds: world::BACKGROUNDS.iter().map(|s| s.to_string()).collect(),
            objects: world::OBJECTS.iter().map(|s| s.to_string()).collect(),
            cells: (0..9).collect(),
            cell_weights: vec![],
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub(crate) struct Config {
    pub(crate) seed: u64,
    /// Human speed over robot speed, drawn per episode in this range (the paper: ≈ 4).
    pub(crate) human_speedup: (f64, f64),
    /// Probability per pose frame that tracking drops out (1–4 frames of zero matrices).
    pub(crate) dropout_rate: f64,
    /// Largest upper-body (head) sway of a human episode, m; 0 turns it off.
    pub(crate) sway_m: f64,
    /// Robot head camera (width, height); the focal length scales with the width.
    pub(crate) robot_camera: (usize, usize),
    /// Human head camera, one eye (width, height; the mp4 holds both side by side); the
    /// focal length scales with the width. The default is the authors' 1280x720 per eye;
    /// ingest crops and resizes every eye to 320x240 whatever the size.
    pub(crate) human_camera: (usize, usize),
    /// Also write each robot episode in the OpenTeleVision teleop HDF5 layout (+ mp4).
    pub(crate) robot_opentv: bool,
    /// The robot: `h1_2_inspire` (7-DoF arms), `h1_inspire` (5-DoF arms) or HAT's own
    /// `h1_inspire_hat` (7-DoF arms).
    pub(crate) robot_kind: String,
    /// Put before every episode folder name (`b_r0000_pour`), so two worlds can feed one
    /// manifest without their episode ids colliding.
    pub(crate) id_prefix: String,
    /// Human capture formats: `hat` (the authors' recording layout), `mcap` (a native
    /// capture: raw y-up XR poses + 320x240 JPEG stereo), or `both`.
    pub(crate) human_format: String,
    pub(crate) human: Dist,
    pub(crate) robot: Dist,
    /// Held-out robot test sets (`robot_test/`), drawn from their own seed stream.
    pub(crate) test: TestProtocol,
}

/// The evaluation protocol: robot test episodes per generalization axis. `id` draws
/// from the robot's own (narrow) distribution; each `ood_*` axis swaps one factor for
/// the values the robot never saw (every other background, every other object, every
/// other placement cell, uniformly), keeping the rest of the robot's distribution.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub(crate) struct TestProtocol {
    /// Episodes per axis (0: no test set).
    pub(crate) per_axis: usize,
    /// Which axes: `id`, `ood_background`, `ood_object`, `ood_placement`.
    pub(crate) axes: Vec<String>,
}

impl Default for TestProtocol {
    fn default() -> Self {
        TestProtocol {
            per_axis: 0,
            axes: AXES.iter().map(|s| s.to_string()).collect(),
        }
    }
}

pub(crate) const AXES: [&str; 4] = ["id", "ood_background", "ood_object", "ood_placement"];

impl Dist {
    /// The robot's distribution with `axis`' factor replaced by its unseen values.
    pub(crate) fn held_out(&self, axis: &str) -> anyhow::Result<Dist> {
        let mut d = self.clone();
        let unseen = |all: &[&str], seen: &[String]| -> Vec<String> {
            all.iter()
                .filter(|v| !seen.iter().any(|s| s == *v))
                .map(|v| v.to_string())
                .collect()
        };
        match axis {
            "id" => {}
            "ood_background" => d.backgrounds = unseen(&world::BACKGROUNDS, &self.backgrounds),
            "ood_object" => d.objects = unseen(&world::OBJECTS, &self.objects),
            "ood_placement" => {
                d.cells = (0..9u8).filter(|c| !self.cells.contains(c)).collect();
                d.cell_weights = Vec::new();
            }
            other => anyhow::bail!("test axis `{other}`: not one of {AXES:?}"),
        }
        if d.backgrounds.is_empty() || d.objects.is_empty() || d.cells.is_empty() {
            anyhow::bail!("test axis `{axis}`: the robot's distribution leaves no unseen value");
        }
        Ok(d)
    }
}

impl Default for Config {
    fn default() -> Self {
        // The paper's protocol: robot data narrow (one background, few objects, two
        // cells with a 50/10 imbalance), human data broad.
        Config {
            seed: 1,
            human_speedup: (3.0, 5.0),
            dropout_rate: 0.0,
            human_format: "both".into(),
            sway_m: 0.03,
            robot_camera: (640, 480),
            human_camera: (1280, 720),
            robot_opentv: false,
            robot_kind: "h1_2_inspire".into(),
            id_prefix: String::new(),
            test: TestProtocol::default(),
            human: Dist {
                episodes: 200,
                ..Dist::default()
            },
            robot: Dist {
                episodes: 40,
                backgrounds: vec!["wooden".into()],
                objects: vec!["can".into(), "cup".into()],
                cells: vec![3, 5],
                cell_weights: vec![50.0, 10.0],
                ..Dist::default()
            },
        }
    }
}

/// One episode's scene.
#[derive(Clone, Debug, Serialize)]
pub(crate) struct Scene {
    pub(crate) task: String,
    pub(crate) background: String,
    pub(crate) object: String,
    pub(crate) placement: u8,
    pub(crate) description: String,
    /// Test episodes: `test_<axis>`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) split: Option<String>,
}

impl Scene {
    /// The labels file beside an episode (`<stem>.labels.json`, a bag's `labels.json`).
    pub(crate) fn labels(&self, embodiment: &str) -> serde_json::Value {
        let mut v = json!({"task": self.task, "embodiment": embodiment, "background": self.background, "object": self.object,
                "placement": self.placement, "description": self.description});
        if let Some(s) = &self.split {
            v["split"] = json!(s);
        }
        v
    }
}

pub(crate) fn draw_scene(d: &Dist, rng: &mut Rng) -> Scene {
    let task = rng.pick(&d.tasks).clone();
    let background = rng.pick(&d.backgrounds).clone();
    let object = if task == "pour" && d.objects.iter().any(|o| o == "bottle") {
        "bottle".to_string()
    } else {
        rng.pick(&d.objects).clone()
    };
    let w = if d.cell_weights.len() == d.cells.len() {
        d.cell_weights.clone()
    } else {
        vec![1.0; d.cells.len()]
    };
    let placement = d.cells[rng.weighted(&w)];
    let description = world::description(&task, &object);
    Scene {
        task,
        background,
        object,
        placement,
        description,
        split: None,
    }
}

/// A config file over the defaults: tables merge key by key, so `[robot] episodes = 1`
/// keeps the robot's narrow distribution.
pub(crate) fn load_config(p: &Path) -> Result<Config> {
    fn merge(base: &mut toml::Value, over: toml::Value) {
        match (base, over) {
            (toml::Value::Table(b), toml::Value::Table(o)) => {
                for (k, v) in o {
                    match b.get_mut(&k) {
                        Some(slot) => merge(slot, v),
                        None => {
                            b.insert(k, v);
                        }
                    }
                }
            }
            (slot, v) => *slot = v,
        }
    }
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let over: toml::Value = toml::from_str(&text).with_context(|| format!("{}", p.display()))?;
    let mut base = toml::Value::try_from(Config::default())?;
    merge(&mut base, over);
    let cfg: Config = base
        .try_into()
        .with_context(|| format!("{}", p.display()))?;
    check_cameras(&cfg).with_context(|| format!("{}", p.display()))?;
    if !cfg
        .id_prefix
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        anyhow::bail!(
            "{}: id_prefix `{}`: letters, digits, `_` and `-` only (it starts folder names)",
            p.display(),
            cfg.id_prefix
        );
    }
    Ok(cfg)
}

/// A camera size from the command line: `WIDTHxHEIGHT` (`640x480`).
pub(crate) fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("`{s}`: expected WIDTHxHEIGHT, e.g. 640x480"))?;
    let n = |v: &str| {
        v.parse::<usize>()
            .map_err(|e| format!("`{s}`: `{v}` is not a size in pixels ({e})"))
    };
    Ok((n(w)?, n(h)?))
}

/// Camera sizes every renderer and encoder accepts: at least 16x16 (and at most
/// 8192x8192), the human eye even-sized (x264's 4:2:0) and wider than 5:4, so that
/// the side-by-side pair reads as stereo (wider than 2.5:1) and the 4:3 crop fits.
pub(crate) fn check_cameras(cfg: &Config) -> Result<()> {
    for (name, (w, h)) in [
        ("robot_camera", cfg.robot_camera),
        ("human_camera", cfg.human_camera),
    ] {
        if !(16..=8192).contains(&w) || !(16..=8192).contains(&h) {
            anyhow::bail!("{name} {w}x{h}: width and height must be 16 to 8192 pixels");
        }
    }
    let (w, h) = cfg.human_camera;
    if w % 2 != 0 || h % 2 != 0 || 4 * w <= 5 * h {
        anyhow::bail!(
            "human_camera {w}x{h}: one eye must be even-sized and wider than 5:4 (1280x720, 640x360)"
        );
    }
    Ok(())
}
