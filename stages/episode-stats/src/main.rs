//! `episode-stats`: one canonical episode → its mergeable statistics
//! (`hp.episode-stats/1`: moments and quantile sketches of state and action, frames,
//! duration, labels). Cached per episode, so `stats` only merges when episodes arrive.

use std::process::ExitCode;

use hp_core::stage::stage_main;
use hp_core::{Job, PortKind, StageDescription, StageError, StageKind, StageReport};
use hp_stats::{EPISODE_SCHEMA, EpisodeStats, Summary};

fn description() -> StageDescription {
    StageDescription::new(
        "episode-stats",
        1,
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
        "episode-stats.json",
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
    let frames = hp_episode::read_frames(&dir.join(hp_episode::FRAMES_FILE))
        .map_err(|e| StageError::bad_input(dir, None, e.to_string()))?;
    if let Some((i, _)) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.state.iter().chain(&f.action).any(|v| !v.is_finite()))
    {
        return Err(StageError::bad_input(
            dir,
            Some(i as u64),
            "a non-finite state or action value",
        ));
    }
    let states: Vec<_> = frames.iter().map(|f| f.state).collect();
    let actions: Vec<_> = frames.iter().map(|f| f.action).collect();
    let duration_s = match (frames.first(), frames.last()) {
        (Some(a), Some(b)) => (b.t_ns - a.t_ns) as f64 * 1e-9,
        _ => 0.0,
    };
    let s = EpisodeStats {
        schema: EPISODE_SCHEMA.into(),
        episode: ep.id.clone(),
        embodiment: meta.embodiment.clone(),
        labels: meta.labels.clone(),
        frames: frames.len() as u64,
        duration_s,
        state: Summary::of(&states),
        action: Summary::of(&actions),
    };
    report.count("frames", frames.len() as u64);
    let out = job.output_dir("stats")?.join("episode-stats.json");
    let text = serde_json::to_string(&s).map_err(StageError::from_error)?;
    std::fs::write(&out, text + "\n").map_err(|e| StageError::io(&out, e))
}
