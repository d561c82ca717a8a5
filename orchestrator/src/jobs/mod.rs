//! The study's jobs on the network: a whole study in one process (`run.rs`), the loop's
//! latency bench (`bench.rs`), how the loop scales with stations (`scale.rs`), and counterfactual replay of recorded
//! sessions (`counterfactual.rs`); cross-subject evaluation needs no network and is the core's.

pub mod bench;
pub mod counterfactual;
pub mod run;
pub mod scale;
