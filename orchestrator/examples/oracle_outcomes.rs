//! Why the oracle has (or lacks) headroom at a study's rate: landings and crashes per 1000 steps
//! of each subject flying with the oracle's blending (the autopilot whenever the fog is on at a
//! window's start), and the clear steps between fogs.
//! `cargo run -p blendlab-orchestrator --example oracle_outcomes -- [STEPS_PER_S] [TRIALS]`.

use blendlab_agents::autopilot::builtin_policy;
use blendlab_env::Outcome;
use blendlab_orchestrator::subjects::baselines::trial_seed;
use blendlab_orchestrator::subjects::builtin_profiles;
use blendlab_orchestrator::subjects::trial::BlendingTrial;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let steps_per_s: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(10.0);
    let trials: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(40);
    let autopilot = builtin_policy(tch::Device::Cpu).expect("autopilot");
    println!("{steps_per_s} steps/s, {trials} trials of 1000 steps, oracle blending every 50 steps");
    for profile in builtin_profiles().expect("profiles") {
        let (mut landed, mut crashed, mut clear_runs, mut clear_steps, mut human_steps) = (0, 0, 0u64, 0u64, 0u64);
        for i in 0..trials {
            let mut trial = BlendingTrial::new(&profile, steps_per_s, 3.0, trial_seed(0, i)).expect("trial");
            let mut was_clear = false;
            for _ in 0..20 {
                let autopilot_flies = trial.disturbed();
                for _ in 0..50 {
                    let clear = !trial.disturbed();
                    if clear && !was_clear {
                        clear_runs += 1;
                    }
                    was_clear = clear;
                    clear_steps += u64::from(clear);
                    human_steps += u64::from(!autopilot_flies);
                    match trial.step(autopilot_flies, &autopilot).expect("step").outcome {
                        Some(Outcome::Landed) => landed += 1,
                        Some(Outcome::Crash | Outcome::OutOfBounds) => crashed += 1,
                        _ => {}
                    }
                }
            }
        }
        let per_k = |n: u64| n as f64 * 1000.0 / (f64::from(trials) * 1000.0);
        println!(
            "{:<18} landed {:>5.2} / 1000 steps, crashed {:>5.2}; human flew {:>4.0}%; clear stretches average {:>5.0} steps",
            profile.name,
            per_k(landed),
            per_k(crashed),
            100.0 * human_steps as f64 / (f64::from(trials) * 1000.0),
            clear_steps as f64 / clear_runs.max(1) as f64
        );
    }
}
