//! The process's log: what the library crates report through `tracing`, on stderr. `RUST_LOG`
//! chooses (tracing-subscriber's filter syntax); by default blendlab's own messages at `info`
//! and every other crate's (Zenoh's) errors only, and under `--json` blendlab's warnings only,
//! so that a script reading stdout sees nothing but its JSON and a person still sees what went
//! wrong.

use tracing_subscriber::EnvFilter;

pub fn init(quiet: bool) {
    let default = if quiet {
        "error,blendlab_core=warn,blendlab_orchestrator=warn"
    } else {
        "error,blendlab_core=info,blendlab_orchestrator=info"
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .without_time()
        .try_init();
}
