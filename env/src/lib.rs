//! The game every study runs on: Lunar Lander on rapier2d, with the study's disturbances and
//! rewards. Synchronous and deterministic by seed; knows nothing of the network or of people.
//!
//! Today this crate holds the physics self-check used by `blendlab doctor`/`smoke` and the tests;
//! the lander itself follows `shared/reference/lunar-lander.md`.

pub mod selfcheck;
