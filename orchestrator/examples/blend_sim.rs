//! The paper's Algorithm 1 in one process, without the network: for each built-in subject, SAC
//! (7 -> 1) learns from the synthetic face alone when to hand the lander to the autopilot, over
//! 3 training trials of 120 decisions with offline updates between them; after each stage a
//! deterministic evaluation of 10 x 1000-step trials, next to the oracle, always-human and
//! always-autopilot on the same trials, and the normalised score (0: the better of the two
//! floors, 1: the oracle). A feasibility probe for the study loop, not the study loop:
//! `cargo run -p blendlab-orchestrator --example blend_sim -- [UTD] [OFFLINE_STEPS] [GAMMA] [REWARD_SCALE]`.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::autopilot::builtin_policy;
use blendlab_agents::replay::Transition;
use blendlab_agents::sac::{Sac, SacConfig};
use blendlab_env::rng::Rng;
use blendlab_orchestrator::subjects::trial::BlendingTrial;
use blendlab_orchestrator::subjects::{SubjectProfile, builtin_profiles};
use blendlab_perception::separability::Logistic;

const STEPS_PER_S: f64 = 50.0;

fn log_probs(p: &[f32; 7]) -> Vec<f64> {
    p.iter().map(|v| f64::from(v.max(1e-7)).ln()).collect()
}
const PERIOD: u32 = 50;

/// Mean reward per 1000-step trial over 10 evaluation trials; `autopilot_flies` decides each window.
fn evaluate(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    mut autopilot_flies: impl FnMut(&BlendingTrial) -> bool,
) -> f64 {
    let mut sum = 0.0;
    for i in 0..10 {
        let mut trial = BlendingTrial::new(profile, STEPS_PER_S, 3.0, Rng::derived(99, i).next_u64()).expect("trial");
        for _ in 0..1000 / PERIOD {
            let choice = autopilot_flies(&trial);
            sum += trial.window(PERIOD, choice, autopilot).expect("window");
        }
    }
    sum / 10.0
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let utd: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    let offline: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(500);
    let gamma: f64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(0.5);
    let reward_scale: f64 = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(0.01);
    tch::set_num_threads(1);
    blendlab_agents::torch_runtime::keep_tensor_memory_mapped();
    let autopilot = builtin_policy(tch::Device::Cpu).expect("autopilot");
    for profile in builtin_profiles().expect("profiles") {
        let started = std::time::Instant::now();
        let config = SacConfig {
            hidden: vec![64, 64],
            gradient_steps_per_env_step: utd,
            learning_starts_steps: 60,
            batch_size: 128,
            gamma,
            seed: 1,
            ..Default::default()
        };
        let mut agent = Sac::new(config, tch::Device::Cpu).expect("sac");
        let mut stages = Vec::new();
        for stage in 0..3_u64 {
            let mut trial =
                BlendingTrial::new(&profile, STEPS_PER_S, 3.0, Rng::derived(7, stage).next_u64()).expect("trial");
            for d in 0..120 {
                let obs = trial.newest_probs();
                let action = agent.act(&obs).expect("act");
                let reward = trial.window(PERIOD, action[0] <= 0.0, &autopilot).expect("window") * reward_scale;
                let next = trial.newest_probs();
                let t = Transition {
                    obs: &obs,
                    action: &action,
                    reward: reward as f32,
                    next_obs: &next,
                    terminated: false,
                    truncated: d == 119,
                };
                agent.observe(t).expect("observe");
            }
            agent.update(offline).expect("offline updates");
            stages.push(evaluate(&profile, &autopilot, |t| {
                agent.act_deterministic(&t.newest_probs()).expect("act")[0] <= 0.0
            }));
        }
        // What the face allows at best: a classifier trained with the true fog labels, deciding
        // from the newest sample at each window start.
        let (mut features, mut labels) = (Vec::new(), Vec::new());
        for i in 0..10 {
            let mut trial =
                BlendingTrial::new(&profile, STEPS_PER_S, 3.0, Rng::derived(55, i).next_u64()).expect("trial");
            for _ in 0..1000 / PERIOD {
                features.push(log_probs(&trial.newest_probs()));
                labels.push(trial.fogged());
                let fogged = trial.fogged();
                trial.window(PERIOD, fogged, &autopilot).expect("window");
            }
        }
        let reader = Logistic::fit(&features, &labels);
        let face_ceiling = evaluate(&profile, &autopilot, |t| reader.probability(&log_probs(&t.newest_probs())) > 0.5);
        let oracle = evaluate(&profile, &autopilot, BlendingTrial::fogged);
        let human = evaluate(&profile, &autopilot, |_| false);
        let auto = evaluate(&profile, &autopilot, |_| true);
        let floor = human.max(auto);
        println!(
            "{:<18} stages {:?}  oracle {oracle:.0}  face-reader {face_ceiling:.0} ({:.2})  always human {human:.0}  always autopilot {auto:.0}  normalised {:.2}  ({:.0} s)",
            profile.name,
            stages.iter().map(|s| s.round()).collect::<Vec<_>>(),
            (face_ceiling - floor) / (oracle - floor),
            (stages[2] - floor) / (oracle - floor),
            started.elapsed().as_secs_f64()
        );
    }
}
