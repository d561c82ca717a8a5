//! The async shell around the synchronous core: the Zenoh wire protocol and sessions, the
//! station and learner services, the orchestrator, telemetry, and the `blendlab` binary's
//! commands. The only crate that depends on tokio, Zenoh, Rerun and Prometheus.

pub mod bench;
pub mod clock;
pub mod defaults;
pub mod doctor;
pub mod jobs;
pub mod learner;
pub mod net;
pub mod net_security;
pub mod scheduler;
pub mod selfcheck;
pub mod station;
pub mod telemetry;
