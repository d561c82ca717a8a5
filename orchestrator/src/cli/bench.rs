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
        print!(
            "{}",
            blendlab_orchestrator::bench::table::table(&report).with_context(|| format!("{}", file.display()))?
        );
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
        "build_profile": if cfg!(debug_assertions) { "dev (env, physics, agents, perception and core at opt-level 3; agents and dependencies without overflow checks or debug assertions)" } else { "release" },
        "cores": std::thread::available_parallelism().map_or(1, usize::from),
        "cpu": blendlab_agents::numerics::cpu_model(),
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "ratios": blendlab_orchestrator::bench::table::ratios(&benches),
        "benches": benches,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", blendlab_orchestrator::bench::table::table(&report)?);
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

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`); null where unreadable.
fn load_average() -> Value {
    std::fs::read_to_string("/proc/loadavg").ok().map_or(Value::Null, |text| {
        json!(text.split_whitespace().take(3).filter_map(|v| v.parse::<f64>().ok()).collect::<Vec<_>>())
    })
}
