//! `blendlab doctor` and `blendlab smoke`.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;

use blendlab_orchestrator::defaults;
use blendlab_orchestrator::doctor::{self, DoctorOptions, DoctorReport};
use blendlab_orchestrator::selfcheck::{self, CheckOutcome, SmokeCheck, SmokeOptions};

use super::spinner;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct DoctorArgs {
    /// This machine is a station: a camera is required and must deliver a frame.
    #[arg(long)]
    station: bool,
    /// Camera device to probe (default: the first /dev/video*).
    #[arg(long, value_name = "DEVICE")]
    camera: Option<String>,
    /// This machine is a GPU learner: CUDA through libtorch is required.
    #[arg(long)]
    learner_gpu: bool,
    /// A Zenoh router must answer at this endpoint (default: only report tcp/127.0.0.1:7447).
    #[arg(long, value_name = "ENDPOINT")]
    router: Option<String>,
    /// The Rerun viewer must be on PATH.
    #[arg(long)]
    viz: bool,
    /// Haar cascade to load.
    #[arg(long, value_name = "FILE", default_value = blendlab_perception::DEFAULT_HAAR_CASCADE)]
    cascade: PathBuf,
    /// The built-in emotion model a station runs (fetched by scripts/setup.sh).
    #[arg(long, value_name = "FILE", default_value = defaults::EMOTION_MODEL)]
    emotion_model: PathBuf,
    /// Where studies will write; its free space is checked.
    #[arg(long, value_name = "DIR", default_value = ".")]
    data_dir: PathBuf,
    #[arg(long, value_name = "GIB", default_value_t = defaults::MIN_FREE_DISK_GIB)]
    min_free_disk_gib: f64,
    /// Print the report as JSON on stdout, nothing else.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct SmokeArgs {
    /// A photograph with exactly one frontal face.
    #[arg(long, value_name = "FILE", default_value = defaults::FACE_IMAGE)]
    face_image: PathBuf,
    /// Where the recording and the checkpoint go.
    #[arg(long, value_name = "DIR", default_value = defaults::SMOKE_OUT_DIR)]
    out: PathBuf,
    #[arg(long, default_value_t = defaults::SMOKE_SEED)]
    seed: i64,
    /// Print the outcomes as JSON on stdout, nothing else.
    #[arg(long)]
    json: bool,
}

pub async fn run_doctor(args: DoctorArgs) -> anyhow::Result<ExitCode> {
    let options = DoctorOptions {
        station: args.station,
        camera: args.camera,
        learner_gpu: args.learner_gpu,
        router: args.router,
        viz: args.viz,
        cascade: args.cascade,
        emotion_model: args.emotion_model,
        data_dir: args.data_dir,
        min_free_disk_gib: args.min_free_disk_gib,
    };
    let spinner = spinner(!args.json, "examining this machine");
    let report = doctor::examine(&options).await;
    spinner.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_doctor(&report);
    }
    Ok(if report.passed { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

fn print_doctor(report: &DoctorReport) {
    println!("blendlab doctor");
    for f in &report.findings {
        let mark = match (f.ok, f.required) {
            (true, _) => "ok  ",
            (false, true) => "FAIL",
            (false, false) => "--  ",
        };
        println!("  {mark}  {:<14} {}", f.part, f.summary);
    }
    let missing: Vec<_> = report.missing_required().collect();
    if missing.is_empty() {
        println!("doctor: ready (every required part is present; `--` lines are optional here)");
    } else {
        println!("doctor: {} required part(s) missing:", missing.len());
        for f in missing {
            println!("  - {}: {}", f.part, f.summary);
        }
    }
}

pub async fn run_smoke(args: SmokeArgs) -> anyhow::Result<ExitCode> {
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let options = SmokeOptions { face_image: args.face_image, out_dir: args.out, seed: args.seed };
    let mut outcomes: Vec<CheckOutcome> = Vec::new();
    let show = !args.json;
    for check in SmokeCheck::ALL {
        let spinner = spinner(show, check.title());
        let outcome = selfcheck::run_check(check, &options).await;
        spinner.finish_and_clear();
        if show {
            println!(
                "  {}  {:<55} {:>6.2}s  {}",
                if outcome.ok { "ok  " } else { "FAIL" },
                check.title(),
                outcome.duration_s,
                outcome.summary
            );
        }
        outcomes.push(outcome);
    }
    let failed = outcomes.iter().filter(|o| !o.ok).count();
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({ "passed": failed == 0, "checks": outcomes }))?
        );
    } else if failed == 0 {
        println!("smoke: all {} dependencies ran for real", outcomes.len());
    } else {
        println!("smoke: {failed} of {} checks failed", outcomes.len());
    }
    Ok(if failed == 0 { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}
