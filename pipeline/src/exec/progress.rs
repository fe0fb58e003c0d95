//! Progress: a bar on a terminal, a line every 10 s otherwise.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

pub(super) struct Progress {
    bar: Option<indicatif::ProgressBar>,
    last_line: Mutex<Instant>,
    total: usize,
    enabled: bool,
}

impl Progress {
    pub(super) fn new(total: usize, enabled: bool) -> Progress {
        let bar = (enabled && std::io::stderr().is_terminal()).then(|| {
            let b = indicatif::ProgressBar::with_draw_target(
                Some(total as u64),
                indicatif::ProgressDrawTarget::stderr(),
            );
            if let Ok(style) = indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} tasks {msg}",
            ) {
                b.set_style(style.progress_chars("=> "));
            }
            b
        });
        Progress {
            bar,
            last_line: Mutex::new(Instant::now()),
            total,
            enabled,
        }
    }

    pub(super) fn started(&self, what: &str) {
        if let Some(b) = &self.bar {
            b.set_message(what.to_string());
        }
    }

    pub(super) fn tick(&self, done: usize) {
        if !self.enabled {
            return;
        }
        if let Some(b) = &self.bar {
            b.set_position(done as u64);
        } else if let Ok(mut last) = self.last_line.lock()
            && last.elapsed() > Duration::from_secs(10)
        {
            *last = Instant::now();
            eprintln!("pipeline: {done}/{} tasks resolved", self.total);
        }
    }

    pub(super) fn line(&self, msg: &str) {
        if !self.enabled {
            return;
        }
        match &self.bar {
            Some(b) => b.println(format!("pipeline: {msg}")),
            None => eprintln!("pipeline: {msg}"),
        }
    }

    pub(super) fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
