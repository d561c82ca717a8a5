//! The learners: SAC (the blending agent) and A2C (the hover autopilot) on tch, plus the
//! synthetic pilots. Synchronous; no tokio, no Zenoh. The device (CPU or CUDA) is chosen at run
//! time, never at build time.

pub mod a2c;
pub mod autopilot;
pub mod bench;
pub mod checkpoint;
pub mod dense;
pub mod determinism;
pub mod flat_params;
pub mod nets;
pub mod numerics;
pub mod optim;
pub mod pilot;
pub mod probes;
pub mod replay;
pub mod sac;
pub mod selfcheck;
pub mod snapshot;
pub mod torch_runtime;

pub use torch_runtime::{TorchRuntime, torch_runtime};
