//! `synth`: the synthetic world that makes the demo's and the tests' raw captures, in the
//! formats real labs have (layout: `schemas/synth.md`).
//!
//! ```text
//! synth generate --out DIR [--config synth.toml] [--human N] [--robot M] [--test K] [--seed S] [--skip-existing]
//! synth generate --out DIR --ph2d-numeric --human 27000 --robot 500   # benchmark data, no images
//! ```
//!
//! - human episodes: the authors' recording layout (`episode_0.hdf5`, `_meta.json`,
//!   side-by-side 2560×720 `_stereo.mp4` through ffmpeg, `_vid_timestamps.json`), at
//!   human speed (about 4× faster than the robot, varying per episode), with a 3 s
//!   stop gesture at the end, optional tracking dropouts;
//! - robot episodes: H1_2 + Inspire joint trajectories from the domain core's IK on the
//!   same task waypoints at robot speed, as ROS 2 bags (MCAP): `/joint_states` 50 Hz,
//!   `/cam/{left,right}/compressed` 30 Hz (a stereo pair, 640×480 JPEG each), teleop
//!   commands 30 Hz;
//! - with `--test K`: K held-out robot test episodes per generalization axis (I.D., O.O.D.
//!   background / object / placement) under `robot_test/`, labelled `split = test_<axis>`,
//!   their truth with the grasp point;
//! - beside each episode, `<stem>.labels.json` (task, embodiment, background, object,
//!   placement, description) and `<stem>.truth.json` (what it was made from); a robot
//!   bag folder holds them as `labels.json` and `truth.json`.
//!
//! Every draw is seeded by (seed, episode); two runs write identical files.

mod config;
mod human;
mod media;
mod numeric;
mod opentv;
mod robot;
mod summary;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Result, bail};
use clap::{Parser, Subcommand};

use config::{Config, load_config};
use hp_world::kit::kit;
use human::human_episode;
use media::write_json;
use numeric::numeric_episode;
use robot::robot_episode;
use summary::summary;

#[derive(Parser)]
#[command(
    name = "synth",
    about = "the synthetic world: raw human captures and robot logs in real formats"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write episodes into OUT/human/… and OUT/robot/….
    Generate {
        #[arg(long)]
        out: PathBuf,
        /// TOML with the distributions (defaults: the paper's protocol, see `Config`).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        human: Option<usize>,
        #[arg(long)]
        robot: Option<usize>,
        /// Held-out robot test episodes per axis (`test.per_axis`), into OUT/robot_test/.
        #[arg(long)]
        test: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
        /// Robot head camera WIDTHxHEIGHT (`robot_camera`; default 640x480).
        #[arg(long, value_parser = config::parse_size)]
        robot_camera: Option<(usize, usize)>,
        /// Human head camera, one eye, WIDTHxHEIGHT (`human_camera`; default 1280x720).
        #[arg(long, value_parser = config::parse_size)]
        human_camera: Option<(usize, usize)>,
        /// Worker threads (default: the cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// Keep episodes whose files exist already (they are deterministic): only new
        /// indices are written, as new captures arrive in a lab. Every setting but the
        /// episode counts must be the one OUT was written with (its `synth.json`).
        #[arg(long)]
        skip_existing: bool,
        /// Benchmark mode: PH2D-sized numeric data, no rendering — every episode as a
        /// PH2D processed HDF5 (128-D action/state from the same trajectories, robot
        /// states from the targets without IK, no images) under OUT/ph2d/<task>/.
        #[arg(long)]
        ph2d_numeric: bool,
    },
}

fn generate(
    out: &Path,
    cfg: &Config,
    jobs: usize,
    skip_existing: bool,
    numeric: bool,
) -> Result<()> {
    let k = kit(&cfg.robot_kind)?;
    let n_test = cfg.test.per_axis * cfg.test.axes.len();
    let total = cfg.human.episodes + cfg.robot.episodes + n_test;
    // Axis names → their index in the protocol's fixed order (checked before any work).
    let axes: Vec<usize> =
        cfg.test
            .axes
            .iter()
            .map(|a| {
                config::AXES.iter().position(|x| x == a).ok_or_else(|| {
                    anyhow::anyhow!("test axis `{a}`: not one of {:?}", config::AXES)
                })
            })
            .collect::<Result<_>>()?;
    let next = std::sync::atomic::AtomicUsize::new(0);
    let errors = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..jobs.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= total {
                        break;
                    }
                    let r = if numeric {
                        numeric_episode(&k, cfg, i, out)
                    } else if i >= cfg.human.episodes + cfg.robot.episodes {
                        let j = i - cfg.human.episodes - cfg.robot.episodes;
                        let (axis, idx) = (axes[j / cfg.test.per_axis], j % cfg.test.per_axis);
                        let prefix = format!("{}t{idx:04}_{}_", cfg.id_prefix, config::AXES[axis]);
                        if skip_existing && exists(&out.join("robot_test"), &prefix, "truth.json") {
                            continue;
                        }
                        robot::test_episode(&k, cfg, axis, idx, out)
                    } else if i < cfg.robot.episodes {
                        if skip_existing
                            && exists(
                                &out.join("robot"),
                                &format!("{}r{i:04}_", cfg.id_prefix),
                                "truth.json",
                            )
                        {
                            continue;
                        }
                        robot_episode(&k, cfg, i, out)
                    } else {
                        let h = i - cfg.robot.episodes;
                        if skip_existing
                            && exists(
                                &out.join("human"),
                                &format!("{}h{h:04}_", cfg.id_prefix),
                                "episode_0.truth.json",
                            )
                        {
                            continue;
                        }
                        human_episode(&k, cfg, h, out)
                    };
                    if let Err(e) = r {
                        errors
                            .lock()
                            .expect("lock")
                            .push(format!("episode {i}: {e:#}"));
                    }
                }
            });
        }
    });
    let errors = errors.into_inner().expect("lock");
    if let Some(e) = errors.first() {
        bail!("{} episodes failed; first: {e}", errors.len());
    }
    write_json(&out.join("synth.json"), &serde_json::to_value(cfg)?)?;
    if !numeric {
        write_json(&out.join("summary.json"), &summary(out)?)?;
    }
    Ok(())
}

/// `--skip-existing` keeps the episodes written before, so they must be of the same world:
/// every setting but the episode counts equal to those of the `synth.json` the last run
/// left in `out` (none yet: nothing to keep, nothing to check). Without this, a changed
/// camera size or seed would quietly keep the old episodes beside new ones drawn another way.
fn check_same_world(out: &Path, cfg: &Config) -> Result<()> {
    let path = out.join("synth.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => bail!("{}: {e}", path.display()),
    };
    let before: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not the JSON synth writes: {e}", path.display()))?;
    let now = serde_json::to_value(cfg)?;
    let mut changed = Vec::new();
    differences("", &before, &now, &mut changed);
    if !changed.is_empty() {
        bail!(
            "--skip-existing: {} holds episodes of another world ({}); remove it first, or \
             write this world to another folder",
            out.display(),
            changed.join(", ")
        );
    }
    Ok(())
}

/// The settings that differ between two `synth.json` values, as `path: before -> now`,
/// the episode counts aside (a world grows by new indices).
fn differences(
    at: &str,
    before: &serde_json::Value,
    now: &serde_json::Value,
    out: &mut Vec<String>,
) {
    const COUNTS: [&str; 3] = ["human.episodes", "robot.episodes", "test.per_axis"];
    match (before, now) {
        (serde_json::Value::Object(b), serde_json::Value::Object(n)) => {
            let keys: std::collections::BTreeSet<&String> = b.keys().chain(n.keys()).collect();
            for k in keys {
                let path = if at.is_empty() {
                    k.clone()
                } else {
                    format!("{at}.{k}")
                };
                let null = serde_json::Value::Null;
                differences(
                    &path,
                    b.get(k).unwrap_or(&null),
                    n.get(k).unwrap_or(&null),
                    out,
                );
            }
        }
        (b, n) if b != n && !COUNTS.contains(&at) => out.push(format!("{at}: {b} -> {n}")),
        _ => {}
    }
}

/// Whether a folder `dir/<prefix>*/<file>` exists (an episode written before).
fn exists(dir: &Path, prefix: &str, file: &str) -> bool {
    std::fs::read_dir(dir).is_ok_and(|rd| {
        rd.flatten().any(|e| {
            e.file_name().to_string_lossy().starts_with(prefix) && e.path().join(file).is_file()
        })
    })
}

fn main() -> ExitCode {
    hp_core::stage::init_logging();
    hdf5_metno::silence_errors(true);
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Generate {
            ph2d_numeric,
            out,
            config,
            human,
            robot,
            test,
            seed,
            robot_camera,
            human_camera,
            jobs,
            skip_existing,
        } => (|| -> Result<()> {
            let mut cfg: Config = match &config {
                Some(p) => load_config(p)?,
                None => Config::default(),
            };
            if let Some(n) = human {
                cfg.human.episodes = n;
            }
            if let Some(n) = robot {
                cfg.robot.episodes = n;
            }
            if let Some(n) = test {
                cfg.test.per_axis = n;
            }
            if let Some(s) = seed {
                cfg.seed = s;
            }
            if let Some(c) = robot_camera {
                cfg.robot_camera = c;
            }
            if let Some(c) = human_camera {
                cfg.human_camera = c;
            }
            config::check_cameras(&cfg)?;
            let jobs =
                jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let start = std::time::Instant::now();
            if skip_existing {
                check_same_world(&out, &cfg)?;
            }
            generate(&out, &cfg, jobs, skip_existing, ph2d_numeric)?;
            tracing::info!(
                "synth: {} human and {} robot episodes in {:.1} s -> {}",
                cfg.human.episodes,
                cfg.robot.episodes,
                start.elapsed().as_secs_f64(),
                out.display()
            );
            Ok(())
        })(),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::from(1)
        }
    }
}
