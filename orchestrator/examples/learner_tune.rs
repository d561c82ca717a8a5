//! The learner's hyperparameters, tuned where they may be: the paper's Algorithm 1 in one process
//! (no network), on the tuning profiles (`orchestrator/profiles/tuning.json`, faces unlike every
//! shipped one) and tuning seeds (never used for reporting), at the paper's protocol (3 trials of
//! 120 decisions at 10 steps/s, offline updates between them, 10 evaluation trials after each
//! stage), each learner seed's last-stage normalised score against the references flown on the
//! same evaluation trials. Same station semantics as the study loop: uniform actions before
//! learning starts, the autopilot on any step whose emotion sample is stale.
//!
//! `cargo run -p blendlab-orchestrator --example learner_tune -- [key=value ...]` with keys
//! `utd`, `gamma`, `reward_scale`, `hidden` (`64x64`), `lr`, `batch`, `start`, `offline`,
//! `seeds`, `trials`, `profiles` (a profile file). Prints one JSON line per profile and one for
//! the median.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::autopilot::builtin_policy;
use blendlab_agents::replay::Transition;
use blendlab_agents::sac::{Sac, SacConfig};
use blendlab_agents::snapshot::Policy;
use blendlab_env::rng::Rng;
use blendlab_orchestrator::learner::agent::{ACT_DIM, OBS_DIM};
use blendlab_orchestrator::study::LearnerSection;
use blendlab_orchestrator::study::results::median;
use blendlab_orchestrator::subjects::baselines::{TrialSettings, estimate, profile_baselines, trial_seed};
use blendlab_orchestrator::subjects::policy_eval::evaluate_policy;
use blendlab_orchestrator::subjects::trial::BlendingTrial;
use blendlab_orchestrator::subjects::{SubjectProfile, load_profiles};

/// Seeds of the tuning runs: training trials, evaluation trials and the references' face reader.
const TUNING_TRAINING_SEED: u64 = 0x7E57_0001;
const TUNING_EVALUATION_SEED: u64 = 0x7E57_0002;
const STALE_EMOTION_S: f64 = 2.0;
const DECISIONS_PER_TRIAL: u32 = 120;

struct Args {
    sac: SacConfig,
    reward_scale: f64,
    offline: usize,
    seeds: u64,
    settings: TrialSettings,
    profiles: String,
}

/// The study defaults (`LearnerSection::default`), overridden by `key=value` arguments.
fn parse() -> Args {
    let l = LearnerSection::default();
    let mut a = Args {
        sac: SacConfig {
            hidden: l.hidden.clone(),
            gradient_steps_per_env_step: l.gradient_steps_per_transition as usize,
            learning_starts_steps: u64::from(l.learning_starts_transitions),
            batch_size: l.batch_size as usize,
            gamma: l.gamma,
            learning_rate: l.learning_rate,
            ..SacConfig::default()
        },
        reward_scale: l.reward_scale,
        offline: 500,
        seeds: 3,
        settings: TrialSettings {
            steps_per_s: 10.0,
            trials: 10,
            seed: TUNING_EVALUATION_SEED,
            tuning_seed: TUNING_EVALUATION_SEED ^ 1,
            ..TrialSettings::default()
        },
        profiles: "orchestrator/profiles/tuning.json".into(),
    };
    for arg in std::env::args().skip(1) {
        let (key, value) = arg.split_once('=').unwrap_or_else(|| panic!("`{arg}`: expected key=value"));
        let num = || value.parse::<f64>().unwrap_or_else(|_| panic!("`{arg}`: not a number"));
        match key {
            "utd" => a.sac.gradient_steps_per_env_step = num() as usize,
            "gamma" => a.sac.gamma = num(),
            "reward_scale" => a.reward_scale = num(),
            "hidden" => a.sac.hidden = value.split('x').map(|v| v.parse().expect("hidden")).collect(),
            "lr" => a.sac.learning_rate = num(),
            "batch" => a.sac.batch_size = num() as usize,
            "start" => a.sac.learning_starts_steps = num() as u64,
            "offline" => a.offline = num() as usize,
            "seeds" => a.seeds = num() as u64,
            "trials" => a.settings.trials = num() as u32,
            "profiles" => a.profiles = value.into(),
            _ => panic!("unknown key `{key}`"),
        }
    }
    a
}

fn new_trial(profile: &SubjectProfile, settings: &TrialSettings, seed: u64) -> BlendingTrial {
    BlendingTrial::new(profile, settings.steps_per_s, settings.face_rate_hz, seed).expect("trial")
}

/// `steps` steps with the human flying when `human` and the sample is fresh; the reward summed.
fn window(trial: &mut BlendingTrial, autopilot: &A2cPolicy, human: bool, steps: u32) -> f64 {
    (0..steps)
        .map(|_| {
            let stale = trial.emotion_age_s() > STALE_EMOTION_S;
            trial.step(!human || stale, autopilot).expect("step").reward
        })
        .sum()
}

/// One stage's evaluation: the station's evaluation block (`policy_eval`), on the actor's
/// snapshot as a station would receive it.
fn evaluate(profile: &SubjectProfile, autopilot: &A2cPolicy, agent: &Sac, settings: &TrialSettings) -> Vec<f64> {
    let policy = Policy::from_snapshot(&agent.policy_snapshot(), OBS_DIM, ACT_DIM, tch::Device::Cpu).expect("snapshot");
    evaluate_policy(profile, autopilot, &policy, settings, STALE_EMOTION_S).expect("evaluation").0
}

/// The paper's three stages for one learner seed; every stage's evaluation rewards.
fn learn(profile: &SubjectProfile, autopilot: &A2cPolicy, args: &Args, seed: u64) -> Vec<Vec<f64>> {
    let mut agent = Sac::new(SacConfig { seed, ..args.sac.clone() }, tch::Device::Cpu).expect("sac");
    let period = args.settings.decision_period_steps;
    (0..3)
        .map(|stage| {
            let seed = trial_seed(Rng::derived(TUNING_TRAINING_SEED, seed).next_u64(), stage);
            let mut trial = new_trial(profile, &args.settings, seed);
            for d in 0..DECISIONS_PER_TRIAL {
                let obs = trial.newest_probs();
                let action = agent.act(&obs).expect("act");
                let reward = window(&mut trial, autopilot, action[0] > 0.0, period);
                let next = trial.newest_probs();
                agent
                    .observe(Transition {
                        obs: &obs,
                        action: &action,
                        reward: (reward * args.reward_scale) as f32,
                        next_obs: &next,
                        terminated: false,
                        truncated: d + 1 == DECISIONS_PER_TRIAL,
                    })
                    .expect("observe");
            }
            agent.update(args.offline).expect("offline");
            evaluate(profile, autopilot, &agent, &args.settings)
        })
        .collect()
}

fn main() {
    let args = parse();
    tch::set_num_threads(1);
    blendlab_agents::torch_runtime::keep_tensor_memory_mapped();
    let autopilot = builtin_policy(tch::Device::Cpu).expect("autopilot");
    let profiles = load_profiles(std::path::Path::new(&args.profiles)).expect("profiles");
    let mut medians = Vec::new();
    for profile in &profiles {
        let b = profile_baselines(profile, &autopilot, &args.settings, f64::NAN).expect("baselines");
        let floor = b.always_human.mean.max(b.always_autopilot.mean);
        let span = b.oracle.mean - floor;
        let score = |v: f64| (v - floor) / span;
        let runs: Vec<Vec<f64>> = (0..args.seeds)
            .map(|s| learn(profile, &autopilot, &args, s).iter().map(|r| estimate(r).mean).collect())
            .collect();
        let last: Vec<f64> = runs.iter().map(|r| score(r[2])).collect();
        let stage_means: Vec<f64> =
            (0..3).map(|i| runs.iter().map(|r| r[i]).sum::<f64>() / runs.len() as f64).collect();
        medians.push(estimate(&last).mean);
        println!(
            "{}",
            serde_json::json!({
                "profile": profile.name,
                "normalised": estimate(&last),
                "face_ceiling": score(b.face_ceiling.mean),
                "stage_means": stage_means,
                "oracle": b.oracle.mean, "floor": floor,
            })
        );
    }
    println!("{}", serde_json::json!({ "median_normalised": median(&medians) }));
}
