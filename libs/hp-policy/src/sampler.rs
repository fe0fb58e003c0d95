//! The authors' episode sampler (`SAMPLER_TYPE = 'norm_by_embodiment_and_task'`,
//! `hdt/data_utils_hdt.py`): a side (human or robot) with probability `human_ratio` and
//! 1 − `human_ratio`, then a task uniformly among that side's tasks, then an episode
//! uniformly within the task, then a start frame uniformly within the episode. A side with
//! no episodes gets probability 0 and the other 1 (the authors renormalize with a
//! warning; [`Sampler::new`] returns the warning). Every draw is a function of (seed, step,
//! batch index).

use std::collections::BTreeMap;

use hp_core::rng::Rng;

/// One episode the sampler can draw.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub id: String,
    pub human: bool,
    pub task: String,
    /// Frames (start frames are drawn in `0..frames`).
    pub frames: u64,
}

/// A draw: the episode (index into the list given to [`Sampler::new`]) and its start.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Draw {
    pub episode: usize,
    pub start: u64,
}

pub struct Sampler {
    /// Per side (human, robot): tasks in name order, each its episodes' indices.
    sides: [Vec<Vec<usize>>; 2],
    human_ratio: f64,
    frames: Vec<u64>,
    seed: u64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SamplerError {
    #[error("no episodes to sample from")]
    Empty,
    #[error("human_ratio {0} is not in [0, 1]")]
    Ratio(f64),
    #[error("episode `{0}` has no frames")]
    NoFrames(String),
    #[error("human_ratio {ratio} asks for {side} episodes, and there are none")]
    SideEmpty { ratio: f64, side: &'static str },
}

impl Sampler {
    /// The sampler and, when a side is empty and renormalized away, the warning.
    pub fn new(
        episodes: &[Episode],
        human_ratio: f64,
        seed: u64,
    ) -> Result<(Sampler, Option<String>), SamplerError> {
        if !(0.0..=1.0).contains(&human_ratio) {
            return Err(SamplerError::Ratio(human_ratio));
        }
        if episodes.is_empty() {
            return Err(SamplerError::Empty);
        }
        let mut by: [BTreeMap<&str, Vec<usize>>; 2] = [BTreeMap::new(), BTreeMap::new()];
        for (i, e) in episodes.iter().enumerate() {
            if e.frames == 0 {
                return Err(SamplerError::NoFrames(e.id.clone()));
            }
            by[usize::from(!e.human)]
                .entry(e.task.as_str())
                .or_default()
                .push(i);
        }
        let sides = by.map(|m| m.into_values().collect::<Vec<_>>());
        let (has_human, has_robot) = (!sides[0].is_empty(), !sides[1].is_empty());
        // Only one side asked for (an ablation), and it is not there: an error.
        if human_ratio == 1.0 && !has_human {
            return Err(SamplerError::SideEmpty {
                ratio: human_ratio,
                side: "human",
            });
        }
        if human_ratio == 0.0 && !has_robot {
            return Err(SamplerError::SideEmpty {
                ratio: human_ratio,
                side: "robot",
            });
        }
        // Both asked for and one missing: renormalized, with a warning (as the authors).
        let (ratio, warning) = match (has_human, has_robot) {
            (false, _) if human_ratio > 0.0 => (
                0.0,
                Some(format!(
                    "no human episodes: human_ratio {human_ratio} renormalized to 0"
                )),
            ),
            (_, false) if human_ratio < 1.0 => (
                1.0,
                Some(format!(
                    "no robot episodes: human_ratio {human_ratio} renormalized to 1"
                )),
            ),
            _ => (human_ratio, None),
        };
        Ok((
            Sampler {
                sides,
                human_ratio: ratio,
                frames: episodes.iter().map(|e| e.frames).collect(),
                seed,
            },
            warning,
        ))
    }

    /// The probability of drawing episode `i` (the law the draws follow).
    pub fn probability(&self, i: usize) -> f64 {
        for (side, p) in [(0, self.human_ratio), (1, 1.0 - self.human_ratio)] {
            let tasks = &self.sides[side];
            for eps in tasks {
                if eps.contains(&i) {
                    return p / tasks.len() as f64 / eps.len() as f64;
                }
            }
        }
        0.0
    }

    /// Draw `b` of batch `step`.
    pub fn draw(&self, step: u64, b: u64) -> Draw {
        let mut rng = Rng::keyed(self.seed, b"sampler", step, b);
        let side = if rng.f64() < self.human_ratio { 0 } else { 1 };
        let tasks = &self.sides[side];
        let eps = &tasks[index(&mut rng, tasks.len())];
        let episode = eps[index(&mut rng, eps.len())];
        let start = index(&mut rng, self.frames[episode] as usize) as u64;
        Draw { episode, start }
    }
}

/// Uniform in `0..n` (n > 0).
fn index(rng: &mut Rng, n: usize) -> usize {
    ((rng.f64() * n as f64) as usize).min(n - 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(id: &str, human: bool, task: &str, frames: u64) -> Episode {
        Episode {
            id: id.into(),
            human,
            task: task.into(),
            frames,
        }
    }

    fn world() -> Vec<Episode> {
        vec![
            ep("h0", true, "pour", 40),
            ep("h1", true, "pour", 60),
            ep("h2", true, "pour", 50),
            ep("h3", true, "grasp", 30),
            ep("r0", false, "pour", 80),
            ep("r1", false, "grasp", 90),
            ep("r2", false, "grasp", 70),
            ep("r3", false, "grasp", 10),
            ep("r4", false, "pass", 20),
        ]
    }

    /// 10⁵ draws follow 50/50 · per task · per episode within one percentage point, and
    /// start frames are uniform.
    #[test]
    fn draws_follow_the_authors_law() {
        let eps = world();
        let (s, warn) = Sampler::new(&eps, 0.5, 11).unwrap();
        assert!(warn.is_none());
        let n = 100_000u64;
        let mut count = vec![0u64; eps.len()];
        let mut late = 0u64;
        for i in 0..n {
            let d = s.draw(i / 64, i % 64);
            count[d.episode] += 1;
            assert!(d.start < eps[d.episode].frames);
            late += u64::from(2 * d.start >= eps[d.episode].frames);
        }
        // The law: human 1/2 · (pour 1/2 · 1/3 each, grasp 1/2), robot 1/2 · 1/3 per task.
        let law = [
            1.0 / 12.0,
            1.0 / 12.0,
            1.0 / 12.0,
            0.25,
            1.0 / 6.0,
            1.0 / 18.0,
            1.0 / 18.0,
            1.0 / 18.0,
            1.0 / 6.0,
        ];
        for (i, p) in law.iter().enumerate() {
            assert!((s.probability(i) - p).abs() < 1e-12, "{}", eps[i].id);
            let f = count[i] as f64 / n as f64;
            assert!((f - p).abs() < 0.01, "{}: {f} vs {p}", eps[i].id);
        }
        let human: u64 = count[..4].iter().sum();
        assert!((human as f64 / n as f64 - 0.5).abs() < 0.01);
        assert!(
            (late as f64 / n as f64 - 0.5).abs() < 0.02,
            "starts are uniform"
        );
        // Deterministic: the same (seed, step, b) is the same draw; the seed matters.
        assert_eq!(s.draw(3, 5), s.draw(3, 5));
        let (other, _) = Sampler::new(&eps, 0.5, 12).unwrap();
        assert!((0..64).any(|b| other.draw(3, b) != s.draw(3, b)));
    }

    #[test]
    fn ratios_and_empty_sides() {
        let eps = world();
        let (robot_only, _) = Sampler::new(&eps, 0.0, 1).unwrap();
        assert!((0..1000).all(|b| !eps[robot_only.draw(0, b).episode].human));
        let (human_only, _) = Sampler::new(&eps, 1.0, 1).unwrap();
        assert!((0..1000).all(|b| eps[human_only.draw(0, b).episode].human));
        // No human episodes at 50/50: renormalized to robots, with a warning.
        let robots: Vec<Episode> = eps.iter().filter(|e| !e.human).cloned().collect();
        let (s, warn) = Sampler::new(&robots, 0.5, 1).unwrap();
        assert!(warn.unwrap().contains("no human episodes"));
        assert!((s.probability(0) - 1.0 / 3.0).abs() < 1e-12);
        // Asked for humans only, and there are none: an error, not a silent switch.
        assert_eq!(
            Sampler::new(&robots, 1.0, 1).err(),
            Some(SamplerError::SideEmpty {
                ratio: 1.0,
                side: "human"
            })
        );
        assert!(Sampler::new(&[], 0.5, 1).is_err());
        assert!(Sampler::new(&eps, 1.5, 1).is_err());
        assert!(Sampler::new(&[ep("e", true, "t", 0)], 0.5, 1).is_err());
    }
}
