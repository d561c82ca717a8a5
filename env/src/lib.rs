//! The game every study runs on: Gymnasium's LunarLander-v3 on rapier2d, with the study's
//! disturbances, a `hover` reward channel, continuous play, vectorised stepping and rendering.
//! Synchronous and deterministic by seed; knows nothing of the network or of people.

pub mod bench;
pub mod continuous;
pub mod disturbance;
pub mod eval;
pub mod frame;
pub mod heuristic;
pub mod lander;
pub mod parallel;
pub mod render;
pub mod selfcheck;

/// The generator lives in its own crate so that perception and the synthetic subjects share it
/// without depending on the game.
pub use blendlab_rng as rng;
pub mod vector;

pub use disturbance::{DisturbanceConfig, DisturbanceKind, DisturbanceSchedule, DisturbanceState, ScheduleConfig};
pub use frame::Frame;
pub use lander::{Action, EnvError, LanderConfig, LunarLander, Outcome, Step, StepInfo};
