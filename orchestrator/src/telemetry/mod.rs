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

/// What a binary built without the `viz` feature says when asked to record.
pub const NOT_BUILT: &str = "this blendlab was built without Rerun (the `viz` feature, on by default; \
     scripts/demo.sh leaves it out unless given --viz): rebuild with `cargo build --bin blendlab`";

pub use metrics::Metrics;
pub use serve::MetricsServer;
