//! The study's jobs on the network: a whole study in one process (`run.rs`), the loop's
//! latency bench (`bench.rs`) and how the loop scales with stations (`scale.rs`); cross-subject
//! evaluation, counterfactual replay and sweeps need no network and are the core's.

pub mod bench;
pub mod run;
pub mod scale;
