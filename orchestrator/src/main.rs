//! The `blendlab` command line.

mod cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "blendlab",
    version,
    about = "Human-in-the-loop policy-blending studies: stations, a SAC learner and an orchestrator over Zenoh"
)]
struct Cli {
    /// libtorch's kernels: `portable` (the default) pins them so that a lockstep study gives the
    /// same numbers on every x86-64 CPU with AVX2; `fast` leaves them to this CPU (faster GEMM,
    /// this CPU's numbers), and results record which. Default: $BLENDLAB_NUMERICS, else portable.
    #[arg(long, global = true, value_name = "MODE")]
    numerics: Option<blendlab_agents::numerics::NumericsMode>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Check that this machine can run blendlab; run it first on every new station or learner box.
    Doctor(cli::checks::DoctorArgs),
    /// Run every real dependency once (physics, libtorch, OpenCV, Zenoh, Rerun, Prometheus).
    Smoke(cli::checks::SmokeArgs),
    /// The Lunar Lander environment: evaluate fixed policies, measure its speed.
    #[command(subcommand)]
    Lander(cli::lander::LanderCommand),
    /// Faces to emotion vectors: `--source images:DIR|video:FILE|camera:N`, or `perceive bench`.
    Perceive(Box<cli::perceive::PerceiveArgs>),
    /// Synthetic subjects: their profiles, separability and baselines.
    #[command(subcommand)]
    Subjects(cli::subjects::SubjectsCommand),
    /// The learners: throughput benchmarks against Stable-Baselines3.
    #[command(subcommand)]
    Agents(cli::agents::AgentsCommand),
    /// The hover autopilot (A2C): train it, evaluate it from reset and hand-over states.
    #[command(subcommand)]
    Autopilot(cli::autopilot::AutopilotCommand),
    /// The paper's protocol with every shipped synthetic subject, in this process: Table 1
    /// per subject beside its baselines.
    Demo(cli::study::DemoArgs),
    /// Studies declared in a file: run one in this process, or check it.
    #[command(subcommand)]
    Study(cli::study::StudyCommand),
    /// A Zenoh router for a study's processes.
    Router(cli::parts::RouterArgs),
    /// The central SAC learner of a study, as its own process.
    Learner(cli::parts::LearnerArgs),
    /// Simulated stations of a study (some or all of its subjects), as their own process.
    Station(Box<cli::parts::StationArgs>),
    /// This machine's clock offset to a study's reference clock, as its stations measure it.
    Clock(cli::clock::ClockArgs),
    /// Schedule a study's sessions on the station workers of its router; resumable.
    Orchestrator(cli::orchestrate::OrchestratorArgs),
    /// Evaluation jobs on a study directory's recordings.
    #[command(subcommand)]
    Eval(cli::orchestrate::EvalCommand),
    /// Replays of recorded sessions.
    #[command(subcommand)]
    Replay(cli::orchestrate::ReplayCommand),
    /// A practice flight at the keyboard (the human station's window, no learner).
    Play(Box<cli::human::PlayArgs>),
    /// A human station's face records (kept on the station, opt-in).
    #[command(subcommand)]
    Faces(cli::human::FacesCommand),
    /// Record a running study's signals in Rerun (an .rrd, and a live viewer), or write its blueprint.
    Viz(cli::viz::VizArgs),
    /// Every benchmark with its peer (lander, agents, perception, study loop) in one object
    /// with every ratio; `--table FILE` prints the README's performance table from one.
    Bench(cli::bench::BenchArgs),
}

/// The services (learner, stations, orchestrator, router, viewer bridge) are threads blocking on
/// Zenoh's `.wait()`: Zenoh runs its own runtime inside, and the learner's and stations' work is
/// CPU-bound libtorch and physics. tokio serves what is asynchronous by nature: signals, and the
/// self-checks written against Zenoh's async API. So a runtime is built only for the commands
/// that await something.
fn main() -> ExitCode {
    blendlab_agents::torch_runtime::keep_tensor_memory_mapped();
    let quiet = std::env::args().any(|a| a == "--json");
    cli::logging::init(quiet);
    let parsed = Cli::parse();
    // Before anything computes with libtorch: its kernels are chosen at its first operation.
    let numerics = parsed.numerics.map_or_else(blendlab_agents::numerics::NumericsMode::from_env, Ok);
    if let Err(e) = numerics.and_then(blendlab_agents::numerics::pin) {
        eprintln!("blendlab: error: {e}");
        return ExitCode::from(2);
    }
    let result = match parsed.command {
        Command::Doctor(args) => with_runtime(cli::checks::run_doctor(args)),
        Command::Smoke(args) => with_runtime(cli::checks::run_smoke(args)),
        Command::Lander(command) => cli::lander::run(command),
        Command::Autopilot(command) => cli::autopilot::run(command),
        Command::Agents(command) => cli::agents::run(command),
        Command::Perceive(args) => cli::perceive::run_perceive(*args),
        Command::Subjects(command) => cli::subjects::run(command),
        Command::Demo(args) => cli::study::demo(args),
        Command::Study(command) => cli::study::run(command),
        Command::Router(args) => with_runtime(cli::parts::router(args)),
        Command::Play(args) => cli::human::run_play(*args),
        Command::Faces(command) => cli::human::faces(command),
        Command::Learner(args) => with_runtime(cli::parts::learner(args)),
        Command::Station(args) => with_runtime(cli::parts::station(*args)),
        Command::Viz(args) => with_runtime(cli::viz::run(args)),
        Command::Orchestrator(args) => with_runtime(cli::orchestrate::orchestrator(args)),
        Command::Replay(command) => cli::orchestrate::replay(command),
        Command::Eval(command) => cli::orchestrate::eval(command),
        Command::Clock(args) => cli::clock::run(args),
        Command::Bench(args) => cli::bench::run(args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("blendlab: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn with_runtime(command: impl std::future::Future<Output = anyhow::Result<ExitCode>>) -> anyhow::Result<ExitCode> {
    tokio::runtime::Builder::new_multi_thread().enable_all().build()?.block_on(command)
}
