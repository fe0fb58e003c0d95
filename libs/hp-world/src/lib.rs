//! The synthetic world: what `synth` records and `evaluate`'s closed loops run a policy
//! in. `world` holds the tasks, objects, table and the keyframed task plans;
//! `kit` the robot, its arm chains, rest poses and hand geometry; `render` the software
//! rasteriser that draws the table, the object and the robot into camera images; `sim`
//! the kinematic simulator closed-loop rollouts step (grasp, carry, hand-over, drop, and
//! the success rule of each task); `control` the controllers from 54-D actions to its
//! joint targets. One copy
//! of each, so a rollout sees exactly the scenes the training data came from.

pub mod control;
pub mod kit;
pub mod render;
pub mod sim;
pub mod world;
