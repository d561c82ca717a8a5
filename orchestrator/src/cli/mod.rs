//! The subcommands of the `blendlab` binary; errors are `anyhow` here and only here.

pub mod agents;
pub mod autopilot;
pub mod bench;
pub mod checks;
pub mod clock;
pub mod human;
pub mod lander;
pub mod logging;
pub mod orchestrate;
pub mod parts;
pub mod perceive;
pub mod pyvenv;
pub mod study;
pub mod subjects;
pub mod viz;

use std::io::IsTerminal as _;
use std::time::Duration;

/// A spinner on stderr when it is a terminal; hidden otherwise (CI logs, `--json`).
pub fn spinner(enabled: bool, message: &str) -> indicatif::ProgressBar {
    if !enabled || !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new_spinner().with_message(message.to_string());
    bar.enable_steady_tick(Duration::from_millis(100));
    bar
}

/// A bar of `len` steps on stderr when it is a terminal and `enabled`; hidden otherwise.
pub fn progress_bar(enabled: bool, len: u64, message: &str) -> indicatif::ProgressBar {
    if !enabled || !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let style = indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({eta})")
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> ");
    indicatif::ProgressBar::new(len).with_style(style).with_message(message.to_string())
}

/// Starts the process's `/metrics` endpoint when `--metrics ADDR` was given; keep the server
/// alive for as long as the process should be scraped.
pub fn serve_metrics(
    addr: Option<std::net::SocketAddr>,
    quiet: bool,
) -> anyhow::Result<(
    Option<std::sync::Arc<blendlab_orchestrator::telemetry::Metrics>>,
    Option<blendlab_orchestrator::telemetry::MetricsServer>,
)> {
    let Some(addr) = addr else { return Ok((None, None)) };
    let metrics = std::sync::Arc::new(blendlab_orchestrator::telemetry::Metrics::new()?);
    let server = blendlab_orchestrator::telemetry::MetricsServer::start(addr, metrics.clone())?;
    if !quiet {
        eprintln!("metrics on http://{}/metrics", server.addr());
    }
    Ok((Some(metrics), Some(server)))
}
