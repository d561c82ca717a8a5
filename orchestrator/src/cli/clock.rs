//! `blendlab clock`: this machine's clock offset to a study's reference clock (the learner
//! serves it), measured as the stations measure it.

use std::process::ExitCode;
use std::time::Duration;

use clap::Args;

use blendlab_orchestrator::clock::measure;
use blendlab_orchestrator::net;

#[derive(Debug, Args)]
pub struct ClockArgs {
    /// The study id (its key-space holds the clock queryable).
    #[arg(long)]
    study_id: String,
    #[arg(long, value_name = "ENDPOINT", default_value = blendlab_orchestrator::defaults::ROUTER_ENDPOINT)]
    connect: Vec<String>,
    /// Request/reply exchanges; the one with the smallest round trip gives the offset.
    #[arg(long, default_value_t = 32)]
    exchanges: u32,
    #[arg(long)]
    json: bool,
}

pub fn run(args: ClockArgs) -> anyhow::Result<ExitCode> {
    let config = net::client_config(&args.connect, Duration::from_secs(10))?;
    let session = zenoh::Wait::wait(zenoh::open(config))
        .map_err(|e| anyhow::anyhow!("no router answered at {}: {e}", args.connect.join(", ")))?;
    // The router may not know the queryable for a moment after we connect.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let estimate = loop {
        if let Some(e) = measure(&session, &args.study_id, args.exchanges, Duration::from_millis(500)) {
            break e;
        }
        if std::time::Instant::now() > deadline {
            anyhow::bail!("no clock answered for study `{}` (is its learner running?)", args.study_id);
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let _ = zenoh::Wait::wait(session.close());
    if args.json {
        println!("{}", serde_json::to_string(&estimate)?);
    } else {
        println!(
            "offset {:+.3} ms (good to +-{:.3} ms: half the best round trip of {} exchanges)",
            estimate.offset_s * 1e3,
            estimate.round_trip_s * 1e3 / 2.0,
            estimate.exchanges
        );
    }
    Ok(ExitCode::SUCCESS)
}
