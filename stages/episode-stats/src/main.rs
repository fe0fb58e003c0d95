//! `episode-stats`: one canonical episode → its mergeable statistics
//! (`hp.episode-stats/3`: `episode-stats.bin`, one binary file with the episode's frames,
//! duration and labels as JSON and the moments and quantile sketches of state and
//! action). Cached per episode, so `stats` only merges when episodes arrive.

use std::process::ExitCode;

use hp_core::stage::stage_main;
use hp_core::{Job, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_stats::{EPISODE_SCHEMA, EpisodeStats, Summary};

fn description() -> StageDescription {
    StageDescription::new(
        "episode-stats",
        4,
        StageKind::Map,
        "one episode's mergeable statistics",
    )
    .input(
        "episodes",
        PortKind::Episode,
        hp_episode::SCHEMA,
        "canonical episode",
    )
    .output(
        "stats",
        PortKind::Episode,
        EPISODE_SCHEMA,
        "episode-stats.bin: labels, moments, sketches",
    )
}

fn main() -> ExitCode {
    stage_main(description(), run)
}

fn run(job: &Job, report: &mut StageReport) -> Result<(), StageError> {
    let ep = job.episode_input("episodes")?;
    let dir = &ep.path;
    let meta =
        hp_episode::read_meta(dir).map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    // Only the columns statistics need: the extras, joints and landmarks are not decoded.
    let m = hp_episode::read_motion(&dir.join(hp_episode::FRAMES_FILE))
        .map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    if let Some(i) = m
        .state
        .iter()
        .zip(&m.action)
        .position(|(s, a)| !(hp_stats::all_finite(s) && hp_stats::all_finite(a)))
    {
        return Err(StageError::bad_input(
            dir,
            Some(i as u64),
            "a non-finite state or action value",
        ));
    }
    let duration_s = match (m.t_ns.first(), m.t_ns.last()) {
        (Some(a), Some(b)) => {
            b.checked_sub(*a).ok_or_else(|| {
                StageError::bad_input(dir, None, "the timestamps span more than 2^63 ns")
            })? as f64
                * 1e-9
        }
        _ => 0.0,
    };
    let s = EpisodeStats {
        schema: EPISODE_SCHEMA.into(),
        episode: ep.id.clone(),
        embodiment: meta.embodiment.clone(),
        labels: meta.labels.clone(),
        frames: m.t_ns.len() as u64,
        duration_s,
    };
    report.count("frames", m.t_ns.len() as u64);
    let bytes = hp_stats::episode_file(&s, &Summary::of(&m.state), &Summary::of(&m.action))
        .map_err(|e| StageError::bad_input(dir, None, e))?;
    let out = job.output_dir("stats")?.join(hp_stats::sketch::STATS_FILE);
    std::fs::write(&out, bytes).map_err(|e| StageError::io(&out, e))
}
