//! Telemetry: Prometheus metrics (`metrics.rs`, every family blendlab exports) served on
//! `/metrics` (`serve.rs`) by every long-running process.

pub mod metrics;
pub mod serve;
pub mod viz;

pub use metrics::Metrics;
pub use serve::MetricsServer;
