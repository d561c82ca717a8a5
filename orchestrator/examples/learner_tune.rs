//! The learner's hyperparameters, tuned where they may be: the paper's Algorithm 1 in one process
//! (no network), on the tuning profiles (`core/profiles/tuning.json`, faces unlike every
//! shipped one) and tuning seeds (never used for reporting), at the paper's protocol (3 trials of
//! 120 decisions at 10 steps/s, offline updates between them, 10 evaluation trials after each
//! stage), each learner seed's last-stage normalised score against the references flown on the
//! same evaluation trials. Same station semantics as the study loop: uniform actions before
//! learning starts, the autopilot on any step whose emotion sample is stale.
//!
//! `cargo run -p blendlab-orchestrator --example learner_tune -- [key=value ...]`; with no keys,
//! the platform's learner (`LearnerSection::default`). SAC's keys:
//! `utd`, `gamma`, `reward_scale`, `hidden` (`64x64`), `lr`, `batch`, `start`, `offline`,
//! `action` (`continuous` | `binary`), `alpha0` (initial temperature), `entropy` (its target),
//! `critics`, `tcrit` (REDQ), `tau`, `boot` (1: bootstrapped critics), `pess` (the deviation
//! pessimism), `privileged` (1: the critics also read the lander's state and the fog flag, an
//! asymmetric actor-critic; `state`: the lander's state alone, what the study's
//! `critics_read_lander_state` gives them). The learning signal's: `signal` (`window_reward` | `time_priced` |
//! `potential_shaped` | `disturbance_label`), `price` (`time_priced`'s), `potential_weight`, `potential` (a potential
//! file; default the built-in one). `lcb=k` decides by the critics' lower bound instead of the
//! actor (a diagnostic). The run's: `seeds`, `trials`, `decisions` (per
//! training trial), `profiles` (a profile file), `features` (`probs` | `clr`: the learner reads
//! the centred log-ratio of the softmax). `learner` decomposes the learner's shortfall against
//! `face_ceiling`: `sac` (default), `ridge` (a reward regression per arm on the log-probabilities,
//! epsilon-greedy, on the same windows: is it SAC or the rewards?), `labels` (a logistic reader
//! on the true labels of the windows a coin flies: is it the number of windows or what a reward
//! says about each? `threshold`: the reader's P(lost) below which the human flies, 0.5). `stats=1` prints the window rewards by controller and truth instead.
//! One JSON line per profile (with P(human | clear) and P(human | lost) per stage) and one for
//! the median.

use blendlab_agents::a2c::A2cPolicy;
use blendlab_agents::autopilot::builtin_policy;
use blendlab_agents::replay::Transition;
use blendlab_agents::sac::{Sac, SacConfig};
use blendlab_agents::snapshot::Policy;
use blendlab_core::learning_signal::potential::LanderPotential;
use blendlab_core::learning_signal::{LearningSignal, SignalSettings, WindowOutcome, learning_reward};
use blendlab_core::run::results::median;
use blendlab_core::study::LearnerSection;
use blendlab_core::subjects::baselines::{TrialSettings, estimate, profile_baselines, trial_seed};
use blendlab_core::subjects::policy_eval::{DecisionCounts, evaluate_decider};
use blendlab_core::subjects::trial::BlendingTrial;
use blendlab_core::subjects::{SubjectProfile, load_profiles};
use blendlab_core::wire::protocol::AutopilotWindow;
use blendlab_core::wire::protocol::{ACT_DIM, OBS_DIM};
use blendlab_env::rng::Rng;
use blendlab_perception::separability::Logistic;

/// Seeds of the tuning runs: training trials, evaluation trials and the references' face reader.
const TUNING_TRAINING_SEED: u64 = 0x7E57_0001;
const TUNING_EVALUATION_SEED: u64 = 0x7E57_0002;
const STALE_EMOTION_S: f64 = 2.0;
const STAGES: u32 = 3;
/// Size of the privileged state: the lander's 8 observations and the fog flag.
const PRIVILEGED_DIM: usize = 9;

#[derive(Clone, Copy, PartialEq)]
enum Learner {
    Sac,
    Ridge,
    Labels,
}

struct Args {
    sac: SacConfig,
    reward_scale: f64,
    offline: usize,
    seeds: u64,
    settings: TrialSettings,
    profiles: String,
    decisions: u32,
    learner: Learner,
    centred_log_ratio: bool,
    stats: bool,
    /// `truth=1`: each window's true advantage (both arms on copies, the oracle to the end)
    /// beside what each learning signal says of it.
    truth: bool,
    /// Windows summed into one transition's reward, and their discount.
    nstep: usize,
    nstep_gamma: f64,
    /// `labels`: the human flies when the reader's P(lost) is below this.
    threshold: f64,
    signal: LearningSignal,
    price: f64,
    /// The potential's weight in the signal's pay (`potential_weight`).
    potential_weight: f64,
    /// `autopilot_rollout`: the autopilot's flight on after each compared window, in steps.
    rollout_steps: u32,
    /// `lcb=k`: evaluation decides by the critics instead of the actor, the person flying where
    /// the critics' mean advantage of the person less `k` of their spread is above zero.
    lcb: Option<f64>,
    potential: Option<LanderPotential>,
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
            action_space: l.action_space,
            initial_alpha: l.initial_temperature,
            critics: l.critics as usize,
            target_critics: 2,
            bootstrap_critics: l.bootstrap_critics,
            deviation_pessimism: l.deviation_pessimism,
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
        profiles: "core/profiles/tuning.json".into(),
        decisions: 120,
        learner: Learner::Sac,
        centred_log_ratio: false,
        stats: false,
        truth: false,
        threshold: 0.5,
        nstep: 1,
        nstep_gamma: 1.0,
        signal: l.learning_signal,
        price: l.autopilot_step_price,
        potential_weight: l.potential_weight,
        rollout_steps: l.autopilot_rollout_steps,
        lcb: None,
        potential: l
            .learning_signal
            .uses_potential()
            .then(|| LanderPotential::builtin().expect("the built-in potential")),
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
            "action" => a.sac.action_space = serde_json::from_value(serde_json::json!(value)).expect("action"),
            "alpha0" => a.sac.initial_alpha = num(),
            "entropy" => a.sac.target_entropy = Some(num()),
            "critics" => a.sac.critics = num() as usize,
            "tcrit" => a.sac.target_critics = num() as usize,
            "tau" => a.sac.tau = num(),
            "boot" => a.sac.bootstrap_critics = num() > 0.0,
            "pess" => a.sac.deviation_pessimism = num(),
            "privileged" if value == "state" => {
                a.sac.privileged_dim = PRIVILEGED_DIM - 1;
            }
            "privileged" => a.sac.privileged_dim = if num() > 0.0 { PRIVILEGED_DIM } else { 0 },
            "seeds" => a.seeds = num() as u64,
            "trials" => a.settings.trials = num() as u32,
            "decisions" => a.decisions = num() as u32,
            "profiles" => a.profiles = value.into(),
            "features" => a.centred_log_ratio = value == "clr",
            "stats" => a.stats = num() > 0.0,
            "truth" => a.truth = num() > 0.0,
            "threshold" => a.threshold = num(),
            "nstep" => a.nstep = (num() as usize).max(1),
            "ngamma" => a.nstep_gamma = num(),
            "signal" => a.signal = serde_json::from_value(serde_json::json!(value)).expect("signal"),
            "price" => a.price = num(),
            "potential_weight" => a.potential_weight = num(),
            "lcb" => a.lcb = Some(num()),
            "potential" => a.potential = Some(LanderPotential::load(std::path::Path::new(value)).expect("potential")),
            "learner" => {
                a.learner = match value {
                    "sac" => Learner::Sac,
                    "ridge" => Learner::Ridge,
                    "labels" => Learner::Labels,
                    _ => panic!("`{arg}`: sac, ridge or labels"),
                }
            }
            _ => panic!("unknown key `{key}`"),
        }
    }
    a
}

fn new_trial(profile: &SubjectProfile, settings: &TrialSettings, seed: u64) -> BlendingTrial {
    BlendingTrial::new(profile, settings.steps_per_s, settings.face_rate_hz, seed).expect("trial")
}

fn stage_trial(profile: &SubjectProfile, args: &Args, learner_seed: u64, stage: u32) -> BlendingTrial {
    let seed = trial_seed(Rng::derived(TUNING_TRAINING_SEED, learner_seed).next_u64(), stage);
    new_trial(profile, &args.settings, seed)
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

/// [`window`], paid by the run's learning signal (as the learner computes it from a transition).
fn paid_window(
    trial: &mut BlendingTrial,
    autopilot: &A2cPolicy,
    human: bool,
    steps: u32,
    args: &Args,
    trial_end: bool,
) -> f64 {
    let phi = |t: &BlendingTrial| args.potential.as_ref().map_or(0.0, |p| p.value(&t.lander_obs()));
    let start = phi(trial);
    let disturbed = trial.disturbed();
    // The station's rollout is cut at the trial's end; here only the last window's is.
    let rollout = args.signal.needs_rollouts().then_some(if trial_end { 0 } else { args.rollout_steps });
    let autopilot_window = args.signal.needs_autopilot_window().then(|| {
        let (reward, end, continuation) =
            trial.autopilot_flight(steps, rollout.unwrap_or(0), autopilot).expect("the autopilot's window");
        AutopilotWindow {
            reward,
            potential_end: args.potential.as_ref().map_or(0.0, |p| p.value(&end)),
            continuation_reward: rollout.map(|_| continuation),
        }
    });
    let mut reward = 0.0;
    let mut autopilot_steps = 0;
    for _ in 0..steps {
        let stale = trial.emotion_age_s() > STALE_EMOTION_S;
        autopilot_steps += u32::from(!human || stale);
        reward += trial.step(!human || stale, autopilot).expect("step").reward;
    }
    let outcome = WindowOutcome {
        reward,
        autopilot_steps,
        potential_start: start,
        potential_end: phi(trial),
        trial_end,
        human,
        disturbed,
        autopilot_window,
        continuation_reward: rollout
            .map(|n| trial.autopilot_flight(0, n, autopilot).expect("the autopilot flying on").2),
    };
    learning_reward(
        args.signal,
        SignalSettings { autopilot_step_price: args.price, potential_weight: args.potential_weight },
        &outcome,
    )
}

/// What the learner reads of a sample: the softmax, or its centred log-ratio (the logits up to
/// their mean, on a scale where a faint emotion's changes are as visible as a strong one's).
fn features(args: &Args, probs: &[f32; 7]) -> [f32; 7] {
    if !args.centred_log_ratio {
        return *probs;
    }
    let logs = probs.map(|p| p.max(1e-4).ln());
    let mean = logs.iter().sum::<f32>() / 7.0;
    logs.map(|l| (l - mean) / 2.0)
}

fn log_probs(probs: &[f32; 7]) -> Vec<f64> {
    probs.iter().map(|p| f64::from(p.max(1e-4)).ln()).collect()
}

/// One stage's evaluation through the station's evaluation block.
fn evaluate(
    profile: &SubjectProfile,
    autopilot: &A2cPolicy,
    settings: &TrialSettings,
    mut decide: impl FnMut(&[f32; 7]) -> bool,
) -> (Vec<f64>, DecisionCounts) {
    evaluate_decider(profile, autopilot, settings, STALE_EMOTION_S, |p| Ok(decide(p))).expect("evaluation")
}

type Stages = Vec<(Vec<f64>, DecisionCounts)>;

/// The paper's three stages for one learner seed: every stage's evaluation.
fn learn_sac(profile: &SubjectProfile, autopilot: &A2cPolicy, args: &Args, seed: u64) -> Stages {
    let mut agent = Sac::new(SacConfig { seed, ..args.sac.clone() }, tch::Device::Cpu).expect("sac");
    let stored = |trial: &BlendingTrial| {
        let mut v = features(args, &trial.newest_probs()).to_vec();
        if args.sac.privileged_dim > 0 {
            v.extend(trial.lander_obs());
            if args.sac.privileged_dim == PRIVILEGED_DIM {
                v.push(if trial.disturbed() { 1.0 } else { 0.0 });
            }
        }
        v
    };
    (0..STAGES)
        .map(|stage| {
            let mut trial = stage_trial(profile, args, seed, stage);
            // Windows waiting for their n-step return: observation, action, window reward.
            let mut pending: std::collections::VecDeque<(Vec<f32>, Vec<f32>, f64)> = Default::default();
            for d in 0..args.decisions {
                let obs = stored(&trial);
                let action = agent.act(&obs).expect("act");
                let last_window = d + 1 == args.decisions;
                let reward = paid_window(
                    &mut trial,
                    autopilot,
                    action[0] > 0.0,
                    args.settings.decision_period_steps,
                    args,
                    last_window,
                );
                let next = stored(&trial);
                pending.push_back((obs, action, reward));
                let last = d + 1 == args.decisions;
                while pending.len() >= args.nstep || (last && !pending.is_empty()) {
                    let n_step_return: f64 = pending
                        .iter()
                        .take(args.nstep)
                        .enumerate()
                        .map(|(i, w)| args.nstep_gamma.powi(i as i32) * w.2)
                        .sum();
                    let (obs, action, _) = pending.pop_front().expect("pending");
                    agent
                        .observe(Transition {
                            obs: &obs,
                            action: &action,
                            reward: (n_step_return * args.reward_scale) as f32,
                            next_obs: &next,
                            terminated: false,
                            truncated: last,
                        })
                        .expect("observe");
                }
            }
            agent.update(args.offline).expect("offline");
            if let Some(k) = args.lcb {
                return evaluate(profile, autopilot, &args.settings, |p| {
                    let f = features(args, p);
                    let plus = agent.q_values(&f, &[1.0]).expect("q");
                    let minus = agent.q_values(&f, &[-1.0]).expect("q");
                    let d: Vec<f64> = plus.iter().zip(&minus).map(|(a, b)| a - b).collect();
                    let n = d.len() as f64;
                    let mean = d.iter().sum::<f64>() / n;
                    let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
                    mean - k * sd > 0.0
                });
            }
            // The actor's snapshot, as a station would receive it.
            let policy =
                Policy::from_snapshot(&agent.policy_snapshot(), OBS_DIM, ACT_DIM, tch::Device::Cpu).expect("snapshot");
            evaluate(profile, autopilot, &args.settings, |p| policy.act(&features(args, p)).expect("act")[0] > 0.0)
        })
        .collect()
}

/// Ridge regression (penalty 1 on the weights, none on the bias) of `ys` on `xs` plus a bias.
fn ridge(xs: &[Vec<f64>], ys: &[f64]) -> Vec<f64> {
    let d = xs.first().map_or(0, Vec::len) + 1;
    let mut a = vec![vec![0.0; d + 1]; d];
    for (x, y) in xs.iter().zip(ys) {
        let row: Vec<f64> = x.iter().copied().chain([1.0]).collect();
        for i in 0..d {
            for j in 0..d {
                a[i][j] += row[i] * row[j];
            }
            a[i][d] += row[i] * y;
        }
    }
    for (i, r) in a.iter_mut().enumerate() {
        r[i] += if i + 1 < d { 1.0 } else { 1e-6 };
    }
    for c in 0..d {
        let pivot = (c..d).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs())).unwrap_or(c);
        a.swap(c, pivot);
        for r in 0..d {
            if r != c {
                let f = a[r][c] / a[c][c];
                let pivot_row = a[c].clone();
                for (k, v) in a[r].iter_mut().enumerate().skip(c) {
                    *v -= f * pivot_row[k];
                }
            }
        }
    }
    (0..d).map(|i| a[i][d] / a[i][i]).collect()
}

fn predict(w: &[f64], x: &[f64]) -> f64 {
    w.iter().zip(x.iter().chain([&1.0])).map(|(a, b)| a * b).sum()
}

/// A per-arm reward regression on the same windows, epsilon-greedy (0.2) after 20 coin flips.
fn learn_ridge(profile: &SubjectProfile, autopilot: &A2cPolicy, args: &Args, seed: u64) -> Stages {
    let mut data: [(Vec<Vec<f64>>, Vec<f64>); 2] = Default::default();
    let mut weights = [vec![0.0; 8], vec![0.0; 8]];
    let mut rng = Rng::derived(seed, 0x21D6E);
    (0..STAGES)
        .map(|stage| {
            let mut trial = stage_trial(profile, args, seed, stage);
            for _ in 0..args.decisions {
                let x = log_probs(&trial.newest_probs());
                let seen = data[0].1.len() + data[1].1.len();
                let human = if seen < 20 || rng.bernoulli(0.2) {
                    rng.bernoulli(0.5)
                } else {
                    predict(&weights[1], &x) > predict(&weights[0], &x)
                };
                let reward = window(&mut trial, autopilot, human, args.settings.decision_period_steps);
                let arm = &mut data[usize::from(human)];
                arm.0.push(x);
                arm.1.push(reward);
                weights[usize::from(human)] = ridge(&arm.0, &arm.1);
            }
            let w = weights.clone();
            evaluate(profile, autopilot, &args.settings, |p| {
                let x = log_probs(p);
                predict(&w[1], &x) > predict(&w[0], &x)
            })
        })
        .collect()
}

/// `face_ceiling`'s reader fitted on the true labels of only the windows the learner sees.
fn learn_labels(profile: &SubjectProfile, autopilot: &A2cPolicy, args: &Args, seed: u64) -> Stages {
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    let mut coin = Rng::derived(seed, 0x1ABE1);
    (0..STAGES)
        .map(|stage| {
            let mut trial = stage_trial(profile, args, seed, stage);
            for _ in 0..args.decisions {
                xs.push(log_probs(&trial.newest_probs()));
                ys.push(trial.operator_lost());
                window(&mut trial, autopilot, coin.bernoulli(0.5), args.settings.decision_period_steps);
            }
            let reader = Logistic::fit(&xs, &ys);
            evaluate(profile, autopilot, &args.settings, |p| reader.probability(&log_probs(p)) < args.threshold)
        })
        .collect()
}

/// Window rewards under a coin, by controller and by the truth at the decision instant.
fn reward_stats(profile: &SubjectProfile, autopilot: &A2cPolicy, args: &Args) -> serde_json::Value {
    let mut groups: [Vec<f64>; 4] = Default::default();
    let mut coin = Rng::derived(TUNING_TRAINING_SEED, 0x57A7);
    for t in 0..30 {
        let mut trial = new_trial(profile, &args.settings, trial_seed(TUNING_TRAINING_SEED ^ 9, t));
        for d in 0..args.decisions {
            let lost = trial.operator_lost();
            let human = coin.bernoulli(0.5);
            let reward = paid_window(
                &mut trial,
                autopilot,
                human,
                args.settings.decision_period_steps,
                args,
                d + 1 == args.decisions,
            );
            groups[usize::from(human) * 2 + usize::from(lost)].push(reward);
        }
    }
    let names = ["autopilot_clear", "autopilot_lost", "human_clear", "human_lost"];
    let summary: serde_json::Map<String, serde_json::Value> = names
        .iter()
        .zip(&groups)
        .map(|(name, g)| {
            let mean = g.iter().sum::<f64>() / g.len().max(1) as f64;
            let sd = (g.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / g.len().max(1) as f64).sqrt();
            let below = g.iter().filter(|&&x| x < -60.0).count() as f64 / g.len().max(1) as f64;
            let value = serde_json::json!({ "windows": g.len(), "mean": mean, "sd": sd, "below_minus_60": below });
            ((*name).to_string(), value)
        })
        .collect();
    serde_json::json!({ "profile": profile.name, "window_rewards": summary })
}

/// The oracle from `trial` for `steps` steps, a decision per period; the reward summed.
fn oracle_for(trial: &mut BlendingTrial, autopilot: &A2cPolicy, steps: u32, period: u32) -> f64 {
    let mut total = 0.0;
    let mut done = 0;
    while done < steps {
        let n = period.min(steps - done);
        total += trial.window(n, trial.operator_lost(), autopilot).expect("window");
        done += n;
    }
    total
}

/// Per window of coin-flown 1000-step trials: the true advantage of the person over the
/// autopilot (both arms flown on copies, then the oracle to the trial's end) and what the
/// window reward and the shaped reward say of it, by the truth at the decision instant.
fn true_advantages(profile: &SubjectProfile, autopilot: &A2cPolicy, args: &Args) -> serde_json::Value {
    let period = args.settings.decision_period_steps;
    let trial_steps = args.settings.trial_steps;
    let mut rows: [Vec<[f64; 3]>; 2] = Default::default();
    let phi = |t: &BlendingTrial| args.potential.as_ref().map_or(0.0, |p| p.value(&t.lander_obs()));
    for t in 0..args.settings.trials {
        let mut trial = new_trial(profile, &args.settings, trial_seed(TUNING_TRAINING_SEED ^ 0x7207, t));
        let mut coin = Rng::derived(TUNING_TRAINING_SEED ^ 0x7208, u64::from(t));
        let mut done = 0;
        while done < trial_steps {
            let lost = trial.operator_lost();
            let arm = |human: bool| {
                let mut copy = trial.fork().expect("fork");
                let start = phi(&copy);
                let w = copy.window(period, !human, autopilot).expect("window");
                let end = if done + period >= trial_steps { 0.0 } else { phi(&copy) };
                let rest = oracle_for(&mut copy, autopilot, trial_steps - done - period, period);
                (w + rest, w, w + end - start)
            };
            let (h, a) = (arm(true), arm(false));
            rows[usize::from(lost)].push([h.0 - a.0, h.1 - a.1, h.2 - a.2]);
            trial.window(period, coin.bernoulli(0.5), autopilot).expect("window");
            done += period;
        }
    }
    let summary = |r: &Vec<[f64; 3]>, i: usize| {
        let v: Vec<f64> = r.iter().map(|x| x[i]).collect();
        estimate(&v)
    };
    let corr = |r: &Vec<[f64; 3]>, i: usize| {
        let n = r.len() as f64;
        let (mx, my) = (r.iter().map(|x| x[0]).sum::<f64>() / n, r.iter().map(|x| x[i]).sum::<f64>() / n);
        let cov: f64 = r.iter().map(|x| (x[0] - mx) * (x[i] - my)).sum();
        let vx: f64 = r.iter().map(|x| (x[0] - mx).powi(2)).sum();
        let vy: f64 = r.iter().map(|x| (x[i] - my).powi(2)).sum();
        cov / (vx * vy).sqrt()
    };
    let by = |r: &Vec<[f64; 3]>| {
        serde_json::json!({
            "windows": r.len(),
            "true_advantage": summary(r, 0),
            "window_reward_difference": summary(r, 1),
            "shaped_difference": summary(r, 2),
            "corr_window": corr(r, 1),
            "corr_shaped": corr(r, 2),
        })
    };
    serde_json::json!({ "profile": profile.name, "clear": by(&rows[0]), "lost": by(&rows[1]) })
}

fn main() {
    let args = parse();
    tch::set_num_threads(1);
    blendlab_agents::torch_runtime::keep_tensor_memory_mapped();
    let autopilot = builtin_policy(tch::Device::Cpu).expect("autopilot");
    let profiles = load_profiles(std::path::Path::new(&args.profiles)).expect("profiles");
    let mut medians = Vec::new();
    for profile in &profiles {
        if args.truth {
            println!("{}", true_advantages(profile, &autopilot, &args));
            continue;
        }
        if args.stats {
            println!("{}", reward_stats(profile, &autopilot, &args));
            continue;
        }
        let b = profile_baselines(profile, &autopilot, &args.settings, f64::NAN).expect("baselines");
        let floor = b.always_human.mean.max(b.always_autopilot.mean);
        let span = b.oracle.mean - floor;
        let score = |v: f64| (v - floor) / span;
        let learn = match args.learner {
            Learner::Sac => learn_sac,
            Learner::Ridge => learn_ridge,
            Learner::Labels => learn_labels,
        };
        let runs: Vec<Stages> = (0..args.seeds).map(|s| learn(profile, &autopilot, &args, s)).collect();
        let mean_of = |stage: usize| -> Vec<f64> { runs.iter().map(|r| estimate(&r[stage].0).mean).collect() };
        let last: Vec<f64> = mean_of(STAGES as usize - 1).into_iter().map(score).collect();
        let stage_means: Vec<f64> = (0..STAGES as usize).map(|i| estimate(&mean_of(i)).mean).collect();
        let by_truth: Vec<serde_json::Value> = (0..STAGES as usize)
            .map(|i| {
                let c = runs.iter().fold(DecisionCounts::default(), |mut acc, r| {
                    let s = r[i].1;
                    acc.human_clear += s.human_clear;
                    acc.autopilot_clear += s.autopilot_clear;
                    acc.human_lost += s.human_lost;
                    acc.autopilot_lost += s.autopilot_lost;
                    acc
                });
                serde_json::json!({ "human_given_clear": c.human_given_clear(), "human_given_lost": c.human_given_lost() })
            })
            .collect();
        medians.push(estimate(&last).mean);
        println!(
            "{}",
            serde_json::json!({
                "profile": profile.name,
                "normalised": estimate(&last),
                "face_ceiling": score(b.face_ceiling.mean),
                "stage_means": stage_means,
                "decisions_by_truth": by_truth,
                "oracle": b.oracle.mean, "floor": floor,
            })
        );
    }
    if !args.stats && !args.truth {
        println!("{}", serde_json::json!({ "median_normalised": median(&medians) }));
    }
}
