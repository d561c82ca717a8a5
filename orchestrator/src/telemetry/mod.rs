//! Telemetry: Prometheus metrics (`metrics.rs`, every family blendlab exports) served on
//! `/metrics` (`serve.rs`) by every long-running process; the Rerun bridge (`viz.rs`, or
//! `viz_absent.rs` in a binary built without the `viz` feature).

pub mod metrics;
pub mod serve;
#[cfg(feature = "viz")]
pub mod viz;
#[cfg(not(feature = "viz"))]
#[path = "viz_absent.rs"]
pub mod viz;

pub use metrics::Metrics;
pub use serve::MetricsServer;
