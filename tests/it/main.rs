//! The one integration-test binary. It drives the real binaries (`pipeline` and the
//! tiny test stages) on small cases written into temporary folders.
//!
//! `pipeline` must be built first: `cargo build --workspace --bins` (the README's test
//! command does this).

mod augment;
mod batch;
mod deploy;
mod encode;
mod evaluate;
mod export_lerobot;
mod fuzz;
mod ingest_human;
mod ingest_robot;
mod kinematics;
mod logs;
mod orchestrator;
mod protocol;
mod retarget;
mod rollout;
mod shard;
mod slow;
mod slurm;
mod stats;
mod support;
mod synth;
mod tidy;
mod train;
mod visualize;
