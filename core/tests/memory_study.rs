//! A whole lockstep study, stations and learner, without a network: the session logic and the
//! agent checked at the core's own layer.

use blendlab_core::run::memory::{MemoryLearner, run_seed, run_study_in_memory};
use blendlab_core::run::session::{StationError, run_session};
use blendlab_core::study::Study;

/// Three subjects, two of them pooled into one agent (the lockstep order matters), two seeds.
const STUDY: &str = r#"
[study]
id = "in-memory"
seed = 11
timing = "lockstep"

[protocol]
training_trials = 2
decisions_per_trial = 6
offline_gradient_steps = 10
evaluation_trials = 2
evaluation_trial_steps = 100

[learner]
learning_starts_transitions = 4
gradient_steps_per_transition = 1
batch_size = 8
hidden = [16, 16]
seeds = [3, 4]

[[subjects]]
id = "p00"
profile = "expressive"

[[subjects]]
id = "p01"
profile = "smiler"
agent = "pool"

[[subjects]]
id = "p02"
profile = "noisy-detections"
agent = "pool"
"#;

fn study() -> Study {
    Study::parse(STUDY, "in-memory.toml", None).expect("the study parses")
}

#[test]
fn a_lockstep_study_runs_without_a_network_and_every_transition_is_learnt_once() {
    let study = study().with_learner_seed(3);
    let (sessions, agents) = run_seed(&study).expect("the study runs over memory");
    assert_eq!(sessions.len(), 3);
    for s in &sessions {
        assert_eq!(s.decisions, 12, "{}: two trials of six decisions", s.subject);
        assert_eq!(s.stage_means.len(), 2);
        assert!(s.stage_means.iter().all(|m| m.is_finite()), "{:?}", s.stage_means);
        assert_eq!(s.lockstep_timeouts, 0);
        // Each evaluation block flew the policy after that stage's offline phase.
        assert!(s.evaluation_policy_versions.windows(2).all(|w| w[0] < w[1]), "{:?}", s.evaluation_policy_versions);
    }
    let by_agent: Vec<(&str, u64)> = agents.iter().map(|a| (a.agent.as_str(), a.transitions_ingested)).collect();
    assert_eq!(by_agent, vec![("p00", 12), ("pool", 24)]);
}

#[test]
fn the_same_file_gives_the_same_numbers_whatever_the_seed_threads() {
    let one = run_study_in_memory(&study(), 1).expect("one thread");
    let two = run_study_in_memory(&study(), 2).expect("two threads");
    let subjects = |r: &blendlab_core::run::results::StudyResults| serde_json::to_value(&r.subjects).expect("json");
    assert_eq!(subjects(&one), subjects(&two));
    assert_eq!(one.subjects.len(), 3);
    assert_eq!(one.subjects[0].learner_seeds, vec![3, 4]);
}

#[test]
fn a_station_whose_subject_feeds_another_agent_is_refused_by_name() {
    let study = study();
    let learner = MemoryLearner::new(&study).expect("learner");
    let mut stranger = study.subjects[1].clone();
    stranger.agent = "p00".into();
    let mut link = learner.connect(&stranger, "p01-1").expect("a link even when refused");
    let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).expect("autopilot");
    match run_session(&study, &stranger, &autopilot, &mut link) {
        Err(StationError::NoPolicy { reason, .. }) => assert!(reason.contains("p01"), "{reason}"),
        other => panic!("expected a refused registration, got {other:?}"),
    }
}

/// With too few windows for any evidence the gate stays shut: every evaluation block is the
/// autopilot's own flight of the evaluation trials, and the results say so per seed. Paid by the
/// rollout signal, so the station's rollouts run end to end too.
#[test]
fn a_shut_gate_flies_the_autopilot_in_evaluation_and_the_results_say_so() {
    let text = STUDY
        .replace(
            "seeds = [3, 4]",
            "seeds = [3, 4]\nlearning_signal = \"autopilot_rollout\"\ngate = \"face_predicts_advantage\"",
        )
        .replace("agent = \"pool\"\n", "");
    let study = Study::parse(&text, "gated.toml", None).expect("the study parses");
    let results = run_study_in_memory(&study, 1).expect("the study runs");
    for s in &results.subjects {
        assert_eq!(s.gated_sessions, Some(2), "{}: 12 windows are no evidence", s.subject);
        assert!(s.gates_by_seed.iter().all(|g| g.gated && g.windows < 20), "{:?}", s.gates_by_seed);
        for rewards in &s.evaluation_rewards_by_seed {
            let mean = rewards.iter().sum::<f64>() / rewards.len() as f64;
            assert!((mean - s.always_autopilot.mean).abs() < 1e-9, "{}: {mean} is not the autopilot's", s.subject);
        }
    }
    let json = serde_json::to_value(&results.subjects[0]).expect("json");
    assert_eq!(json["gates_by_seed"][1]["gated"], serde_json::json!(true));
    assert_eq!(json["gates_by_seed"][1]["flies"], serde_json::json!("autopilot"));
}

/// `face_and_trial`: every training trial reaches the agent with the autopilot's flight of the
/// same trial (no transition refused), and every verdict carries the trial's gain over it.
#[test]
fn face_and_trial_measures_each_training_trial_against_the_autopilots_flight_of_it() {
    let text = STUDY.replace(
        "seeds = [3, 4]",
        "seeds = [3, 4]\nlearning_signal = \"autopilot_relative\"\ngate = \"face_and_trial\"",
    );
    let study = Study::parse(&text, "trial-checked.toml", None).expect("the study parses");
    let (sessions, _) = run_seed(&study.with_learner_seed(3)).expect("the study runs");
    for s in &sessions {
        assert_eq!(s.rejected_messages, 0, "{}: no message refused", s.subject);
        assert_eq!(s.evaluation_gates.len(), 2, "{}: a verdict after each training trial", s.subject);
        for gate in &s.evaluation_gates {
            let gate = gate.as_ref().expect("a verdict once the agent learns");
            let gain = gate.trial_gain_per_1000_steps.expect("a trial gain with every verdict");
            assert!(gain.is_finite(), "{}: {gate:?}", s.subject);
            assert!(gain >= 0.0 || gate.gated, "{}: a trial that lost shuts the gate: {gate:?}", s.subject);
        }
    }
    // A personal agent's gain is its own trial's: the trial less the autopilot's flight of it.
    let personal = sessions.iter().find(|s| s.subject == "p00").expect("p00's session");
    let flights: Vec<f64> = personal
        .training_rewards
        .iter()
        .zip(&personal.evaluation_gates)
        .map(|(own, g)| own - g.as_ref().and_then(|g| g.trial_gain_per_1000_steps).unwrap_or(f64::NAN))
        .collect();
    assert!(flights.iter().all(|f| f.is_finite() && *f != 0.0), "{flights:?}");
    assert_ne!(flights[0], flights[1], "each trial has its own noise: {flights:?}");
}
