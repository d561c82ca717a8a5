//! `blendlab bench`: every benchmark with its peer, one after another, as child processes of
//! this binary (each exactly the command a user runs), gathered into one object with every
//! ratio and the machine's load around them; `--table` renders a saved object as the README's
//! performance table.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};

use anyhow::Context as _;
use clap::Args;
use serde_json::{Value, json};

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Seconds per throughput measurement (lander, agents).
    #[arg(long, default_value_t = 5.0)]
    duration_s: f64,
    /// Without the Python peers (Gymnasium, Stable-Baselines3): no virtualenvs, no ratios.
    #[arg(long)]
    no_peers: bool,
    /// Station counts of the study bench (the acceptance figure is at 64).
    #[arg(long, value_delimiter = ',', default_values_t = [64])]
    stations: Vec<usize>,
    /// Also time `demo --threads 1` against `demo --threads 2` (about 8 minutes on 2 cores).
    #[arg(long)]
    demo: bool,
    /// Print the performance table (Markdown) of a saved `bench --json` object and exit.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["no_peers", "demo"])]
    table: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

pub fn run(args: BenchArgs) -> anyhow::Result<ExitCode> {
    if let Some(file) = &args.table {
        let text = std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
        let report: Value = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a `blendlab bench --json` object", file.display()))?;
        print!("{}", table(&report).with_context(|| format!("{}", file.display()))?);
        return Ok(ExitCode::SUCCESS);
    }
    let exe = std::env::current_exe().context("finding this binary")?;
    let duration = args.duration_s.to_string();
    let stations = args.stations.iter().map(ToString::to_string).collect::<Vec<_>>().join(",");
    let peers = |flag: &'static str| if args.no_peers { None } else { Some(flag) };
    let mut runs: Vec<(&str, Vec<&str>)> = vec![
        ("lander", [&["lander", "bench", "--duration-s", &duration][..], peers("--gymnasium").as_slice()].concat()),
        ("agents", [&["agents", "bench", "--duration-s", &duration][..], peers("--sb3").as_slice()].concat()),
        ("perception", vec!["perceive", "bench"]),
        ("study", vec!["study", "bench", "--stations", &stations]),
        // The worst case beside it: every station deciding in the same millisecond.
        ("study_aligned", vec!["study", "bench", "--stations", &stations, "--aligned-starts"]),
    ];
    if args.demo {
        runs.push(("demo_threads_1", vec!["demo", "--threads", "1"]));
        runs.push(("demo_threads_2", vec!["demo", "--threads", "2"]));
    }
    let load_before = load_average();
    let bar = super::progress_bar(!args.json, runs.len() as u64, "benches");
    let mut benches = serde_json::Map::new();
    for (name, command) in &runs {
        bar.set_message(format!("{name}: blendlab {}", command.join(" ")));
        benches.insert((*name).to_string(), child_json(&exe, command)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = json!({
        "build_profile": if cfg!(debug_assertions) { "dev (env, physics, agents, perception and core at opt-level 3)" } else { "release" },
        "cores": std::thread::available_parallelism().map_or(1, usize::from),
        "cpu": cpu_model(),
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "ratios": ratios(&benches),
        "benches": benches,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", table(&report)?);
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs `blendlab <command> --json` and reads its one JSON value; the wall time is added.
fn child_json(exe: &Path, command: &[&str]) -> anyhow::Result<Value> {
    let started = std::time::Instant::now();
    let output = Command::new(exe)
        .args(command)
        .arg("--json")
        .stdin(Stdio::null())
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("running blendlab {}", command.join(" ")))?;
    if !output.status.success() {
        anyhow::bail!("blendlab {} failed ({})", command.join(" "), output.status);
    }
    let mut value: Value = serde_json::from_slice(&output.stdout)
        .with_context(|| format!("blendlab {} --json printed no JSON", command.join(" ")))?;
    if let Value::Object(map) = &mut value {
        map.insert("bench_wall_s".into(), json!(started.elapsed().as_secs_f64()));
    }
    Ok(value)
}

/// Every figure the issue tracks, each where its bench put it (null where a bench did not run).
fn ratios(b: &serde_json::Map<String, Value>) -> Value {
    let sac = |hidden: &[i64], threads: u64| {
        b.get("agents").and_then(|a| a["sac"].as_array()).and_then(|rows| {
            rows.iter()
                .find(|r| r["blendlab"]["hidden"] == json!(hidden) && r["blendlab"]["threads"] == json!(threads))
                .cloned()
        })
    };
    let a2c = |threads: u64| {
        b.get("agents").and_then(|a| a["a2c"].as_array()).and_then(|rows| {
            rows.iter()
                .find(|r| r["blendlab"]["threads"] == json!(threads))
                .map(|r| r["blendlab"]["env_steps_per_s"].clone())
        })
    };
    let over = |a: Option<Value>, b: Option<Value>| match (a.and_then(|v| v.as_f64()), b.and_then(|v| v.as_f64())) {
        (Some(a), Some(b)) if b > 0.0 => json!(a / b),
        _ => Value::Null,
    };
    let last_row =
        |s: &Value| if let Value::Array(rows) = s { rows.last().cloned().unwrap_or(Value::Null) } else { s.clone() };
    let study = b.get("study").map(last_row);
    let aligned = b.get("study_aligned").map(last_row);
    let sac_256 = sac(&[256, 256], 1);
    json!({
        "lander_vs_gymnasium": b.get("lander").map_or(Value::Null, |l| l["ratio_vs_gymnasium"].clone()),
        "sac_256x256_1_thread_vs_sb3": sac_256.as_ref().map_or(Value::Null, |r| r["ratio_vs_sb3"].clone()),
        "sac_256x256_1_thread_fraction_of_matmul_peak": sac_256.as_ref().map_or(Value::Null, |r| r["blendlab"]["fraction_of_matmul_peak"].clone()),
        "a2c_2_threads_vs_1_thread": over(a2c(2), a2c(1)),
        "perception_vs_per_frame_detection": b.get("perception").map_or(Value::Null, |p| p["speedup_vs_baseline"].clone()),
        "study_stations": study.as_ref().map_or(Value::Null, |s| s["stations"].clone()),
        "study_lost": study.as_ref().map_or(Value::Null, |s| s["lost"].clone()),
        "study_ingest_p99_ms": study.as_ref().map_or(Value::Null, |s| s["ingest_p99_ms"].clone()),
        "study_aligned_lost": aligned.as_ref().map_or(Value::Null, |s| s["lost"].clone()),
        "study_aligned_ingest_p99_ms": aligned.as_ref().map_or(Value::Null, |s| s["ingest_p99_ms"].clone()),
        "demo_threads_2_vs_1": over(b.get("demo_threads_1").map(|d| d["wall_s"].clone()), b.get("demo_threads_2").map(|d| d["wall_s"].clone())),
    })
}

/// The README's performance table from a `bench --json` object.
fn table(report: &Value) -> anyhow::Result<String> {
    let r = report.get("ratios").context("no `ratios` object")?;
    let figure =
        |key: &str, digits: usize| r[key].as_f64().map_or("not measured".to_string(), |v| format!("{v:.digits$}"));
    let rows = [
        ("lander env steps/s, one core, vs Gymnasium 1.4 + Box2D", figure("lander_vs_gymnasium", 2) + "x", ">= 10x"),
        (
            "SAC gradient steps/s, [256, 256], batch 256, 1 thread, vs SB3 2.9.2",
            figure("sac_256x256_1_thread_vs_sb3", 2) + "x",
            ">= 2x",
        ),
        (
            "same, fraction of a plain matmul's GFLOP/s on the same shapes",
            figure("sac_256x256_1_thread_fraction_of_matmul_peak", 2),
            "reported",
        ),
        ("A2C env steps/s while training, 2 threads vs 1", figure("a2c_2_threads_vs_1_thread", 2) + "x", ">= 1x"),
        (
            "perception pipeline fps vs per-frame detection (fer's way)",
            figure("perception_vs_per_frame_detection", 2) + "x",
            "keep",
        ),
        ("study loop: transitions lost", figure("study_lost", 0), "0"),
        ("study loop: ingest p99 (ms), stations at phases of their own", figure("study_ingest_p99_ms", 1), "< 20"),
        (
            "same, every station deciding in the same millisecond (worst case)",
            figure("study_aligned_ingest_p99_ms", 1),
            "reported",
        ),
        ("demo wall time, --threads 1 vs --threads 2", figure("demo_threads_2_vs_1", 2) + "x", ">= 1.6x"),
    ];
    let mut out = format!(
        "Measured by `blendlab bench --json` ({} build, {} cores, {}; load average {} before, {} after; study bench at {} stations).\n\n| figure | measured | goal |\n|---|---|---|\n",
        report["build_profile"].as_str().unwrap_or("?"),
        report["cores"],
        report["cpu"].as_str().unwrap_or("?"),
        report["load_average_before"],
        report["load_average_after"],
        r["study_stations"],
    );
    for (what, measured, goal) in rows {
        out.push_str(&format!("| {what} | {measured} | {goal} |\n"));
    }
    Ok(out)
}

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`); null where unreadable.
fn load_average() -> Value {
    std::fs::read_to_string("/proc/loadavg").ok().map_or(Value::Null, |text| {
        json!(text.split_whitespace().take(3).filter_map(|v| v.parse::<f64>().ok()).collect::<Vec<_>>())
    })
}

fn cpu_model() -> Value {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| {
            text.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, m)| m.trim().to_string())
        })
        .map_or(Value::Null, Value::String)
}
