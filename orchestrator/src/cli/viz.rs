//! `blendlab viz`: the Rerun bridge of a running study (its processes elsewhere, through a
//! router), or the study's blueprint alone as a `.rbl`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::Args;

use blendlab_core::study::Study;
use blendlab_orchestrator::telemetry::viz::{VizBridge, save_blueprint};

#[derive(Debug, Args)]
pub struct VizArgs {
    #[arg(long, value_name = "FILE")]
    study: PathBuf,
    /// The study's router.
    #[arg(long, value_name = "ENDPOINT", default_value = blendlab_orchestrator::defaults::ROUTER_ENDPOINT)]
    connect: Vec<String>,
    /// The recording (default: <study id>.rrd); with --blueprint-only, the .rbl.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Stream to this live viewer too (e.g. rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, value_name = "URL")]
    viewer: Option<String>,
    /// Write the study's blueprint (a tab per subject) and exit.
    #[arg(long)]
    blueprint_only: bool,
    /// Stop after this long (default: at Ctrl-C or SIGTERM).
    #[arg(long)]
    seconds: Option<f64>,
    /// `user:password` for a study whose [deployment] requires authentication (a viewer user).
    #[arg(long, value_name = "FILE")]
    credentials: Option<PathBuf>,
}

pub async fn run(args: VizArgs) -> anyhow::Result<ExitCode> {
    // Before connecting to the router: a binary without Rerun would otherwise wait on the
    // network only to refuse.
    if cfg!(not(feature = "viz")) {
        anyhow::bail!(blendlab_orchestrator::telemetry::NOT_BUILT);
    }
    let study = Study::load(&args.study)?;
    if args.blueprint_only {
        let out = args.out.unwrap_or_else(|| PathBuf::from(format!("{}.rbl", study.id())));
        save_blueprint(&study, &out).with_context(|| format!("writing {}", out.display()))?;
        eprintln!("blueprint of {} written to {}", study.id(), out.display());
        return Ok(ExitCode::SUCCESS);
    }
    let out = args.out.unwrap_or_else(|| PathBuf::from(format!("{}.rrd", study.id())));
    let stop = Arc::new(AtomicBool::new(false));
    super::parts::stop_on_signal(stop.clone());
    tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
        let session = super::parts::client(&args.connect, &study, args.credentials.as_deref())?;
        let bridge = VizBridge::start(&session, &study, &out, args.viewer.as_deref())?;
        eprintln!("recording study {} into {}; Ctrl-C or SIGTERM stops", study.id(), out.display());
        let started = Instant::now();
        while !stop.load(Ordering::Relaxed) && args.seconds.is_none_or(|s| started.elapsed().as_secs_f64() < s) {
            std::thread::sleep(Duration::from_millis(100));
        }
        bridge.finish();
        let _ = zenoh::Wait::wait(session.close());
        Ok(())
    })
    .await
    .context("the bridge's thread")??;
    Ok(ExitCode::SUCCESS)
}
