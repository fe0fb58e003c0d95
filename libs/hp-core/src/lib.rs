//! `hp-core`: the shared library every stage binary builds on.
//!
//! It holds the **stage protocol** (the one API boundary between the `pipeline`
//! orchestrator and the stage binaries: job files, stage descriptions, stage reports,
//! exit codes), **content digests** (the byte-exact hashing the cache keys are made of)
//! and, as later issues land, the domain types (the 54-D unified state–action space,
//! geometry, kinematics, episode I/O).
//!
//! It spawns no processes and holds no global state; it stays light so that every
//! stage binary builds fast.

pub mod digest;
pub mod filters;
pub mod geometry;
pub mod h5shape;
pub mod hand;
pub mod human;
pub mod ik;
pub mod kinematics;
pub mod labels;
pub mod layout;
pub mod rng;
pub mod schema;
pub mod stage;
pub mod timeline;
pub mod urdf;

pub use labels::Labels;
pub use stage::{
    ArtifactItem, BatchJob, BatchResult, EpisodeInput, ExitStatus, Job, JobBatch, JobInput,
    ParamSpec, ParamType, PortKind, PortSpec, QuarantineItem, StageDescription, StageError,
    StageKind, StageReport,
};
