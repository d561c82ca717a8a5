//! The central SAC learner: `agent.rs` is one agent without the network (lockstep ordering,
//! exactly-once ingest, offline phases, checkpoints); `service.rs` serves a study's agents over
//! Zenoh (transitions in, policy snapshots and status out, the register queryable, commands).

pub mod service;
