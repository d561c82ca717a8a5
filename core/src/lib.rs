//! The study's deterministic core, without the network. Its folders are its table of contents,
//! from the bottom up: a group's modules use the groups listed before it, never one after
//! (`tests/architecture.rs` checks).
//!
//! - `wire`: the protocol's messages, key space, records, latencies and clock.
//! - `stats`: estimates, intervals and the bootstrap behind every figure.
//! - `cpu_split`: where a run's CPU time goes, by thread kind and by computation.
//! - `subjects`: the synthetic operators, their trials and the baselines they are scored against.
//! - `learning_signal`: what a learner is paid for a decision (the potential and its fit).
//! - `study`: the study file, its schema and defaults, its deployment and the access rules.
//! - `study_dir`: a study directory's files, its lock, the orchestrator's state, the recordings.
//! - `run`: running a study: sessions, agents, the in-memory study, results, workers and jobs.
//! - `findings`: what is asked of a run study: cross-subject jobs, replay, plots, the report.
//! - `design`: designing a study: sweeps and power.
//!
//! It never depends on zenoh, tokio, rerun, prometheus or minifb (a test over `cargo metadata`
//! checks); `blendlab-orchestrator` wraps it in the network.

pub mod wire;

pub mod stats;

pub mod cpu_split;

pub mod subjects;

pub mod learning_signal;

pub mod study;

pub mod study_dir;

pub mod run;

pub mod findings;

pub mod design;
