//! The synthetic world: what `synth` records and `rollout` (closed-loop evaluation) runs
//! a policy in. `world` holds the tasks, objects, table and the keyframed task plans;
//! `kit` the robot, its arm chains, rest poses and hand geometry; `render` the software
//! rasteriser that draws the table, the object and the robot into camera images. One copy
//! of each, so a rollout sees exactly the scenes the training data came from.

pub mod kit;
pub mod render;
pub mod world;
