//! The test stages' start log: where `HP_TEST_ORDER_FILE` is set, each job appends
//! `<instance>/<episode>` (a reduction: `<instance>`) to it as it starts, for the
//! scheduling-order tests. An environment variable, so no cache key changes.

use std::io::Write as _;

use hp_core::{Job, StageError};

pub fn log_start(job: &Job) -> Result<(), StageError> {
    let Some(path) = std::env::var_os("HP_TEST_ORDER_FILE") else {
        return Ok(());
    };
    let line = match &job.episode {
        Some(e) => format!("{}/{e}\n", job.instance),
        None => format!("{}\n", job.instance),
    };
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .and_then(|mut f| f.write_all(line.as_bytes()))
        .map_err(|e| StageError::io(std::path::Path::new(&path), e))
}
