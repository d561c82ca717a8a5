//! The study's jobs on the network: a whole study in one process (`run.rs`), the loop's
//! latency bench (`bench.rs`), cross-subject evaluation (`cross_subject.rs`) and counterfactual
//! replay of recorded sessions (`counterfactual.rs`).

pub mod bench;
pub mod counterfactual;
pub mod cross_subject;
pub mod run;
