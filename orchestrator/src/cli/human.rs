//! `blendlab station --human`, `blendlab play` and `blendlab faces grid`: a person at the
//! keyboard with a camera, in a study or for practice, and the face record of a session.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context as _, bail};
use clap::{Args, Subcommand};

use blendlab_orchestrator::station::human::camera::PerceiverFactory;
use blendlab_orchestrator::station::human::window::ScreenshotPlan;
use blendlab_orchestrator::station::human::{HumanOptions, HumanReport, PlayOptions, play};
use blendlab_perception::source::{CameraSettings, SourceSpec};
use blendlab_perception::tracker::TrackerSettings;

/// What a person-facing station takes besides the study (shared by `station --human` and `play`).
#[derive(Debug, Clone, Args)]
pub struct HumanArgs {
    /// The camera: camera:N, camera:/dev/videoN, video:FILE or images:DIR (a file or a
    /// directory stands in for a camera, read at --camera-fps and looped).
    #[arg(long)]
    pub source: Option<SourceSpec>,
    #[command(flatten)]
    pub model: super::perceive::ModelArgs,
    #[arg(long, default_value_t = 640)]
    pub camera_width_px: i32,
    #[arg(long, default_value_t = 480)]
    pub camera_height_px: i32,
    #[arg(long, default_value_t = 30.0)]
    pub camera_fps: f64,
    /// Show the camera, the face box and the probabilities in a corner (for the experimenter).
    #[arg(long)]
    pub show_camera: bool,
    /// Opt-in: keep each decision's face crop here, on this machine only (Fig. 4 of the paper;
    /// `blendlab faces grid` lays a session out; `study forget` deletes a subject's).
    #[arg(long, value_name = "DIR")]
    pub record_faces: Option<PathBuf>,
    /// Save the window's first fog frame and first clear frame here (PNG).
    #[arg(long, value_name = "DIR")]
    pub screenshot_dir: Option<PathBuf>,
    /// Start at once instead of waiting for Space on the start screen.
    #[arg(long)]
    pub auto_start: bool,
    /// Seconds of countdown before each trial.
    #[arg(long, default_value_t = 3)]
    pub countdown_s: u32,
}

impl HumanArgs {
    pub fn options(&self) -> HumanOptions {
        HumanOptions {
            source: self.source.clone(),
            camera: CameraSettings {
                width_px: self.camera_width_px,
                height_px: self.camera_height_px,
                frames_per_s: self.camera_fps,
            },
            show_camera: self.show_camera,
            face_record_dir: self.record_faces.clone(),
            screenshots: self.screenshot_dir.clone().map(|dir| ScreenshotPlan { dir, after_frames: 25 }),
            auto_start: self.auto_start,
            countdown_s: self.countdown_s,
        }
    }

    /// The perception pipeline, built on the camera's thread.
    pub fn perceiver(&self) -> PerceiverFactory {
        let model = self.model.clone();
        Box::new(move || super::perceive::perceiver(&model, TrackerSettings::default()).map_err(|e| format!("{e:#}")))
    }
}

#[derive(Debug, Args)]
pub struct PlayArgs {
    #[command(flatten)]
    human: HumanArgs,
    /// Length of the practice flight.
    #[arg(long, default_value_t = 120.0)]
    duration_s: f64,
    #[arg(long, default_value_t = 50.0)]
    steps_per_s: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Fog during these seconds, e.g. `10-20,40-55` (default: the study's random schedule).
    #[arg(long, value_name = "A-B,...")]
    fog_s: Option<String>,
    /// The report (frame times, keys, camera) as one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Frame pacing: two flights of --duration-s (default 20 here), without and with the
    /// camera's perception running (a generated video of the fixture face unless --source),
    /// their frame-time distributions, and whether p99 stays within 25 ms at 50 steps/s.
    #[arg(long)]
    bench: bool,
}

/// The frame-time budget at 50 steps/s: a frame late by a quarter of its period at most.
const BENCH_TARGET_P99_MS: f64 = 25.0;

fn intervals(text: &str) -> anyhow::Result<Vec<(f64, f64)>> {
    text.split(',')
        .map(|part| {
            let (a, b) = part.split_once('-').with_context(|| format!("--fog-s `{part}`: expected START-END"))?;
            let (a, b): (f64, f64) = (a.trim().parse()?, b.trim().parse()?);
            if !(a >= 0.0 && b > a) {
                bail!("--fog-s `{part}`: needs 0 <= START < END");
            }
            Ok((a, b))
        })
        .collect()
}

pub fn run_play(args: PlayArgs) -> anyhow::Result<ExitCode> {
    if args.bench {
        return run_bench(args);
    }
    let options = PlayOptions {
        duration_s: args.duration_s,
        steps_per_s: args.steps_per_s,
        seed: args.seed,
        fog_intervals_s: args.fog_s.as_deref().map(intervals).transpose()?,
    };
    let perceiver = args.human.source.is_some().then(|| args.human.perceiver());
    let report = play(&options, args.human.options(), perceiver)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(ExitCode::SUCCESS)
}

fn run_bench(mut args: PlayArgs) -> anyhow::Result<ExitCode> {
    if std::env::var_os("DISPLAY").is_none() {
        bail!("play --bench opens the game window: run it on an X display, or under `xvfb-run -a`");
    }
    let tmp = tempfile::tempdir()?;
    if args.human.source.is_none() {
        let spin = super::spinner(!args.json, "generating the moving-face video");
        let photo = blendlab_perception::haar::read_image(std::path::Path::new(
            blendlab_orchestrator::defaults::BENCH_FACE_IMAGE,
        ))?;
        let mut haar = blendlab_perception::haar::HaarDetector::open(&args.human.model.cascade)?;
        let frames = blendlab_perception::bench::moving_face_video(&photo, &mut haar, 150)?;
        let path = tmp.path().join("face.avi");
        blendlab_perception::bench::write_video(&frames, &path, args.human.camera_fps)?;
        args.human.source = Some(SourceSpec::Video(path));
        spin.finish_and_clear();
    }
    let duration_s = if args.duration_s == 120.0 { 20.0 } else { args.duration_s };
    let fog =
        args.fog_s.as_deref().map(intervals).transpose()?.unwrap_or_else(|| vec![(duration_s / 4.0, duration_s / 2.0)]);
    let options =
        PlayOptions { duration_s, steps_per_s: args.steps_per_s, seed: args.seed, fog_intervals_s: Some(fog) };
    let mut human = args.human.options();
    human.auto_start = true;
    human.countdown_s = 0;
    let bar = super::spinner(!args.json, "flying without perception (the baseline)");
    let baseline = play(&options, HumanOptions { source: None, ..human.clone() }, None)?;
    bar.set_message("flying with the camera's perception running");
    let with_camera = play(&options, human, Some(args.human.perceiver()))?;
    bar.finish_and_clear();
    let (b, c) = (&baseline.frame_times, &with_camera.frame_times);
    let period_ms = 1e3 / args.steps_per_s;
    let report = serde_json::json!({
        "build_profile": if cfg!(debug_assertions) { "dev" } else { "release" },
        "steps_per_s": args.steps_per_s,
        "period_ms": period_ms,
        "duration_s": duration_s,
        "target_p99_ms": BENCH_TARGET_P99_MS,
        "meets_target": c.p99_ms <= BENCH_TARGET_P99_MS,
        "without_perception": b,
        "with_perception": c,
        "game_steps_without_perception": baseline.step_times,
        "game_steps_with_perception": with_camera.step_times,
        "p99_ratio_with_to_without": if b.p99_ms > 0.0 { c.p99_ms / b.p99_ms } else { 0.0 },
        "camera_frames": with_camera.camera_frames,
        "camera_faces": with_camera.camera_faces,
        "frames_skipped": with_camera.window.frames_skipped,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "blendlab play --bench: {duration_s} s at {} steps/s (period {period_ms:.1} ms) per run",
            args.steps_per_s
        );
        let steps = (&baseline.step_times, &with_camera.step_times);
        for (name, f) in [
            ("without perception", b),
            ("with perception", c),
            ("game steps, without", steps.0),
            ("game steps, with", steps.1),
        ] {
            println!(
                "  {name:<19} frames {:>5}  mean {:>5.2}  p50 {:>5.2}  p90 {:>5.2}  p99 {:>5.2}  p99.9 {:>5.2}  max {:>6.2} ms",
                f.n, f.mean_ms, f.p50_ms, f.p90_ms, f.p99_ms, f.p999_ms, f.max_ms
            );
        }
        println!(
            "  histogram with perception (ms: frames): {}",
            c.histogram.iter().map(|(hi, n)| format!("<={hi}: {n}")).collect::<Vec<_>>().join(", ")
        );
        println!(
            "  p99 {:.2} ms against the {BENCH_TARGET_P99_MS} ms target: {}; camera {} frames, {} with a face",
            c.p99_ms,
            if c.p99_ms <= BENCH_TARGET_P99_MS { "ok" } else { "MISSED" },
            with_camera.camera_frames,
            with_camera.camera_faces
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn print_report(r: &HumanReport) {
    let f = &r.frame_times;
    eprintln!(
        "{} frames shown ({} in fog); frame time p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; {} landings, {} crashes",
        r.window.frames_presented, r.window.fog_frames_presented, f.p50_ms, f.p99_ms, f.max_ms, r.landings, r.crashes
    );
    if r.camera_frames > 0 || r.camera_error.is_some() {
        eprintln!(
            "camera: {} frames, {} with a face{}",
            r.camera_frames,
            r.camera_faces,
            r.camera_error.as_ref().map_or(String::new(), |e| format!("; stopped: {e}"))
        );
    }
    if let Some(dir) = &r.face_record_dir {
        eprintln!("{} face records in {dir}", r.face_records);
    }
}

#[derive(Debug, Subcommand)]
pub enum FacesCommand {
    /// Lay a session's face record out as one image (each decision's face, who got control, fog).
    Grid(GridArgs),
}

#[derive(Debug, Args)]
pub struct GridArgs {
    /// A session's record: `<record-faces DIR>/<subject>/<session>`.
    #[arg(long, value_name = "DIR")]
    dir: PathBuf,
    #[arg(long, value_name = "FILE.png")]
    out: Option<PathBuf>,
    #[arg(long, default_value_t = 10)]
    columns: usize,
}

pub fn faces(command: FacesCommand) -> anyhow::Result<ExitCode> {
    let FacesCommand::Grid(args) = command;
    let out = args.out.unwrap_or_else(|| args.dir.join("grid.png"));
    let n = blendlab_orchestrator::station::human::face_record::grid(&args.dir, args.columns, &out)?;
    println!("{n} decisions laid out in {}", out.display());
    Ok(ExitCode::SUCCESS)
}
