//! The study's deterministic core, without the network: the wire protocol (`protocol`), the
//! study file (`study`, `deployment`), the synthetic subjects and their baselines (`subjects`),
//! a station's session behind its link and front-end traits (`session`), a learner's agent
//! (`agent`), what sessions produce and how a study scores them (`record`, `results`), latency
//! statistics and time. It never depends on zenoh, tokio, rerun, prometheus or minifb (a test
//! over `cargo metadata` checks); `blendlab-orchestrator` wraps it in the network.

pub mod access;
pub mod agent;
pub mod bench_table;
pub mod counterfactual;
pub mod cpu;
pub mod cross_subject;
pub mod deployment;
pub mod durable;
pub mod end_watch;
pub mod job_pool;
pub mod keyspace;
pub mod latency;
pub mod learning_signal;
pub mod memory;
pub mod plots;
pub mod power;
pub mod protocol;
pub mod record;
pub mod recordings;
pub mod report;
pub mod results;
pub mod run;
pub mod session;
pub mod stats;
pub mod study;
pub mod study_dir;
pub mod study_state;
pub mod subjects;
pub mod sweep;
pub mod time;
pub mod worker;
