//! The same study file gives the same numbers whatever kernels the CPU (or the environment)
//! would choose: a short study that diverges between libtorch's kernel paths, run under every
//! path this machine can force, bit for bit equal on the portable path, and different on the
//! fast one (which is what makes the first assertion mean something on this machine). The
//! fast paths' differences are looked for in its continuous `learners.paper`. Both learners'
//! gradient steps take their products from `dense`, which no kernel path changes, but their
//! Polyak steps and their acting still go through ATen's and MKL's kernels, and a continuous
//! action's last bits go into the replay as they are.

use std::process::Command;

/// One subject, one learner seed, one training trial (about 500 gradient steps): left to the
/// CPU's kernels it trains other weights on every path forced here (an AMD EPYC, AVX2: MKL's
/// own branch against its COMPATIBLE one), though it flies the same decisions.
const STUDY: &str = r#"[study]
format_version = 1
id = "numerics-divergence"
seed = 2026
timing = "lockstep"

[protocol]
training_trials = 1
decisions_per_trial = 80
offline_gradient_steps = 100
evaluation_trials = 2
evaluation_trial_steps = 500
decision_period_steps = 50
steps_per_s = 10.0
disturbance = "fog"

[learner]
learning_signal = "window_reward"
action_space = "binary"
critics = 10
bootstrap_critics = true
deviation_pessimism = 0.5
hidden = [64, 64]
gradient_steps_per_transition = 5
batch_size = 128
learning_starts_transitions = 10
seeds = [1]
torch_threads = 1

[learners.paper]
learning_signal = "window_reward"
action_space = "continuous"
initial_temperature = 1.0
critics = 2
bootstrap_critics = false
deviation_pessimism = 0.0

[[subjects]]
id = "s03"
profile = "noisy-detections"
"#;

/// Two subjects and the paper's three training trials (about 10,000 gradient steps per agent):
/// left to the CPU's kernels, its smiler scores 57.9 after the last stage on MKL's own branch
/// and 42.2 on the COMPATIBLE one (the same AMD EPYC). Minutes per run: opt-in.
const DIVERGING_STUDY: &str = r#"[study]
format_version = 1
id = "numerics-divergence"
seed = 2026
timing = "lockstep"

[protocol]
training_trials = 3
decisions_per_trial = 120
offline_gradient_steps = 500
evaluation_trials = 2
evaluation_trial_steps = 1000
decision_period_steps = 50
steps_per_s = 10.0
disturbance = "fog"

[learner]
learning_signal = "potential_shaped"
action_space = "binary"
initial_temperature = 0.1
critics = 10
bootstrap_critics = true
deviation_pessimism = 0.5
hidden = [64, 64]
gradient_steps_per_transition = 5
batch_size = 128
learning_rate = 0.0003
gamma = 0.5
reward_scale = 0.01
learning_starts_transitions = 20
seeds = [1]
torch_threads = 1

[learners.paper]
learning_signal = "window_reward"
action_space = "continuous"
initial_temperature = 1.0
critics = 2
bootstrap_critics = false
deviation_pessimism = 0.0

[[subjects]]
id = "s03"
profile = "noisy-detections"

[[subjects]]
id = "s02"
profile = "smiler"
"#;

/// Environment variables that force a kernel path.
type KernelEnv = Vec<(&'static str, &'static str)>;

/// The kernel paths this CPU can be made to take through the environment, by name: its default,
/// the baseline (ATen's DEFAULT kernels, MKL's COMPATIBLE branch) and, on a CPU with AVX-512,
/// AVX2 (on one without, AVX2 is its default: ATen's best, and MKL's AUTO on AMD, where
/// `MKL_CBWR=AVX2` falls back to AUTO) and AVX-512 by name.
fn forced_paths() -> Vec<(&'static str, KernelEnv)> {
    let mut paths = vec![
        ("cpu default", vec![]),
        ("baseline", vec![("ATEN_CPU_CAPABILITY", "default"), ("MKL_CBWR", "COMPATIBLE")]),
    ];
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        paths.push(("avx2", vec![("ATEN_CPU_CAPABILITY", "avx2"), ("MKL_CBWR", "AVX2")]));
        paths.push(("avx512", vec![("ATEN_CPU_CAPABILITY", "avx512"), ("MKL_CBWR", "AVX512")]));
    }
    paths
}

/// What one run of the study left, for the binary learner (`[learner]`) and the continuous
/// one (`learners.paper`) apart: their figures (every subject's per-seed stage means, evaluation
/// rewards and training rewards), every agent's trained weights (`sac.safetensors`, whose last
/// bits show any difference in a product long before a decision flips), and its provenance.
#[derive(Debug)]
struct Run {
    binary: Learned,
    continuous: Learned,
    provenance: serde_json::Value,
}

#[derive(Debug, PartialEq)]
struct Learned {
    figures: serde_json::Value,
    weights: std::collections::BTreeMap<String, Vec<u8>>,
}

fn figures(subjects: &serde_json::Value) -> serde_json::Value {
    let figures: Vec<serde_json::Value> = subjects
        .as_array()
        .expect("subjects")
        .iter()
        .map(|s| {
            for key in ["stage_means_by_seed", "evaluation_rewards_by_seed", "training_rewards"] {
                assert!(s[key].as_array().is_some_and(|v| !v.is_empty()), "{key} missing in {s}");
            }
            serde_json::json!([s["stage_means_by_seed"], s["evaluation_rewards_by_seed"], s["training_rewards"]])
        })
        .collect();
    serde_json::Value::Array(figures)
}

/// Every `sac.safetensors` under `dir`, by its path there.
fn checkpoints(dir: &std::path::Path, root: &std::path::Path, out: &mut std::collections::BTreeMap<String, Vec<u8>>) {
    for entry in std::fs::read_dir(dir).expect("a checkpoint directory") {
        let path = entry.expect("checkpoint entry").path();
        if path.is_dir() {
            checkpoints(&path, root, out);
        } else if path.file_name().is_some_and(|n| n == "sac.safetensors") {
            let name = path.strip_prefix(root).expect("under the root").to_string_lossy().into_owned();
            out.insert(name, std::fs::read(&path).expect("an agent's sac.safetensors"));
        }
    }
}

fn run(study: &std::path::Path, mode: &str, env: &[(&str, &str)]) -> Run {
    let out = tempfile::tempdir().expect("tempdir");
    let mut command = Command::new(env!("CARGO_BIN_EXE_blendlab"));
    command.args(["--numerics", mode, "study", "run", "--json", "--threads", "1", "--out"]).arg(out.path()).arg(study);
    for name in ["ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "BLENDLAB_NUMERICS"] {
        command.env_remove(name);
    }
    command.envs(env.iter().copied());
    let output = command.output().expect("blendlab study run");
    assert!(output.status.success(), "study run ({mode}, {env:?}): {}", String::from_utf8_lossy(&output.stderr));
    let results: serde_json::Value = serde_json::from_slice(&output.stdout).expect("one JSON object");
    let root = out.path().join("checkpoints");
    let mut weights = std::collections::BTreeMap::new();
    checkpoints(&root, &root, &mut weights);
    // The extra learner's checkpoints lie under its name.
    let (continuous, binary): (std::collections::BTreeMap<_, _>, _) =
        weights.into_iter().partition(|(name, _)| name.starts_with("paper"));
    assert!(!binary.is_empty() && !continuous.is_empty(), "checkpoints of both learners in {}", root.display());
    Run {
        binary: Learned { figures: figures(&results["subjects"]), weights: binary },
        continuous: Learned { figures: figures(&results["learners"]["paper"]["subjects"]), weights: continuous },
        provenance: results["provenance"].clone(),
    }
}

/// Every (mode, path) run, two at a time (the test has both cores).
fn run_all(study: &std::path::Path, jobs: &[(&str, KernelEnv)]) -> Vec<Run> {
    let mut runs = Vec::new();
    for pair in jobs.chunks(2) {
        let done: Vec<Run> = std::thread::scope(|scope| {
            let handles: Vec<_> = pair.iter().map(|(mode, env)| scope.spawn(move || run(study, mode, env))).collect();
            handles.into_iter().map(|h| h.join().expect("a run panicked")).collect()
        });
        runs.extend(done);
    }
    runs
}

/// Runs `study` under every forced path, portable and fast: the portable runs must be equal bit
/// for bit (figures and trained weights) for both learners, and the continuous learner's fast
/// ones must differ somewhere, in their figures when
/// `figures_diverge`, else in their weights.
fn check_kernel_paths(study: &str, figures_diverge: bool) {
    let dir = tempfile::tempdir().expect("tempdir");
    let study_file = dir.path().join("study.toml");
    std::fs::write(&study_file, study).expect("write the study");
    let paths = forced_paths();
    let jobs: Vec<(&str, KernelEnv)> = ["portable", "fast"]
        .into_iter()
        .flat_map(|mode| paths.iter().map(move |(_, env)| (mode, env.clone())))
        .collect();
    let runs = run_all(&study_file, &jobs);
    let (portable, fast) = runs.split_at(paths.len());
    let names: Vec<&str> = paths.iter().map(|(name, _)| *name).collect();

    let reference = &portable[0];
    let numerics = &reference.provenance["numerics"];
    assert_eq!(numerics["mode"], "portable", "{}", reference.provenance);
    assert_eq!(numerics["mkl_branch"], "COMPATIBLE", "{}", reference.provenance);
    for key in ["cpu_model", "libtorch_version"] {
        assert!(reference.provenance[key].is_string(), "{key}: {}", reference.provenance);
    }
    for (name, run) in names.iter().zip(portable).skip(1) {
        for (learner, got, want) in
            [("binary", &run.binary, &reference.binary), ("continuous", &run.continuous, &reference.continuous)]
        {
            assert_eq!(got.figures, want.figures, "portable {learner} figures under the {name} kernel path differ");
            assert!(got.weights == want.weights, "portable {learner} weights under the {name} kernel path differ");
        }
        let overridden = run.provenance["numerics"]["overridden_env"].as_array().map_or(0, Vec::len);
        assert!(overridden > 0, "the {name} path's environment was not recorded as set aside: {}", run.provenance);
    }

    // Left to the CPU, the continuous learner computes other numbers on at least one of these
    // paths: the environment really forces the kernels, and they change this study.
    assert_eq!(fast[0].provenance["numerics"]["mode"], "fast");
    let differs = |run: &Run| {
        if figures_diverge {
            run.continuous.figures != fast[0].continuous.figures
        } else {
            run.continuous.weights != fast[0].continuous.weights
        }
    };
    let differing: Vec<&str> =
        names.iter().zip(fast).skip(1).filter(|(_, run)| differs(run)).map(|(n, _)| *n).collect();
    assert!(
        !differing.is_empty(),
        "no forced kernel path changed the fast path's numbers ({figures_diverge}): {:?}",
        fast[0].continuous.figures
    );
}

#[test]
fn a_study_gives_the_same_numbers_under_every_kernel_path_it_could_take() {
    check_kernel_paths(STUDY, false);
}

/// The same with a study whose decisions, not only its weights, change with the kernels.
#[test]
#[ignore = "minutes: run with --ignored"]
fn a_study_whose_results_diverge_between_kernels_gives_the_same_results_under_every_path() {
    check_kernel_paths(DIVERGING_STUDY, true);
}
