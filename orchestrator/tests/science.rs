//! Tests that fail when the science breaks: a learner on one separable subject beats the better
//! fixed policy over its seeds, and one on a face that shows nothing of the fog does not pretend
//! to (its score's interval holds zero, and is narrow).

mod common;

use std::time::Duration;

use common::study_run;

/// The paper's protocol (3 x 120 decisions at 10 steps/s, offline updates, 10 evaluation trials
/// after each stage) for `subjects`, learner seeds 0-2.
fn study(id: &str, subjects: &str) -> String {
    format!(
        "[study]\nid = \"{id}\"\nseed = 31\n\n[protocol]\ntraining_trials = 3\ndecisions_per_trial = 120\n\
         offline_gradient_steps = 500\nevaluation_trials = 10\nevaluation_trial_steps = 1000\n\
         decision_period_steps = 50\nsteps_per_s = 10.0\n\n[learner]\nseeds = [0, 1, 2]\n{subjects}"
    )
}

fn run(dir: &std::path::Path, name: &str, text: &str) -> serde_json::Value {
    study_run(dir, name, text, 2, Duration::from_secs(600))
}

#[test]
fn a_learner_on_a_separable_face_beats_the_better_fixed_policy_over_its_seeds() {
    let dir = tempfile::tempdir().expect("tempdir");
    let results =
        run(dir.path(), "separable", &study("separable", "\n[[subjects]]\nid = \"s01\"\nprofile = \"expressive\"\n"));
    let s = &results["subjects"][0];
    let advantage = &s["advantage_over_floor"];
    let (mean, ci95) = (advantage["mean"].as_f64().expect("mean"), advantage["ci95"].as_f64().expect("ci95"));
    assert_eq!(advantage["over"]["learner_seeds"], 3, "{s}");
    assert_eq!(advantage["over"]["evaluation_trials"], 10, "{s}");
    assert!(mean - ci95 > 0.0, "the learned agent's advantage over the better floor: {mean} ± {ci95}: {s}");
    assert!(s["normalised_score"].as_f64().is_some_and(|v| v > 0.0), "{s}");
}

#[test]
fn a_face_that_shows_nothing_gets_a_score_whose_interval_holds_zero() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(
        dir.path().join("blank.json"),
        r#"{"format_version": 1, "profiles": [{"name": "blank", "face": {"expressiveness": 0.0}}]}"#,
    )
    .expect("profiles");
    let text = format!(
        "profiles_file = \"{}\"\n\n{}",
        dir.path().join("blank.json").display(),
        study("blank", "\n[[subjects]]\nid = \"n01\"\nprofile = \"blank\"\n")
    );
    let results = run(dir.path(), "blank", &text);
    let s = &results["subjects"][0];
    let score = s["normalised_score"].as_f64().expect("a score: the oracle has headroom whatever the face");
    let ci95 = s["normalised_score_ci95"].as_f64().expect("an interval over three seeds");
    assert!((score - ci95..=score + ci95).contains(&0.0), "a blank face scored {score} ± {ci95}: {s}");
    assert!(ci95 <= 0.25, "the interval is {ci95} wide: {s}");
}

/// A study's compared learner is the same run as that learner alone: the paper's learner beside
/// the platform's gives, under `learners.paper`, the figures it gives as a study's only learner,
/// bit for bit (the same trials, seeds and sessions; nothing of one run reaches the other).
#[test]
fn a_compared_learner_gives_the_figures_it_gives_alone() {
    let dir = tempfile::tempdir().expect("tempdir");
    let subject = "\n[[subjects]]\nid = \"s01\"\nprofile = \"smiler\"\n";
    let paper = "learning_signal = \"window_reward\"\naction_space = \"continuous\"\ninitial_temperature = 1.0\n\
                 critics = 2\nbootstrap_critics = false\ndeviation_pessimism = 0.0\n";
    let short = |text: String| {
        text.replace("training_trials = 3", "training_trials = 2")
            .replace("decisions_per_trial = 120", "decisions_per_trial = 40")
            .replace("evaluation_trials = 10", "evaluation_trials = 4")
            .replace("offline_gradient_steps = 500", "offline_gradient_steps = 100")
            .replace("seeds = [0, 1, 2]", "seeds = [0, 1]")
    };
    let both = short(study("both", &format!("\n[learners.paper]\n{paper}{subject}")));
    let alone = short(study("alone", subject).replace("[learner]\n", &format!("[learner]\n{paper}")));
    let both = run(dir.path(), "both", &both);
    let alone = run(dir.path(), "alone", &alone);
    let compared = &both["learners"]["paper"];
    assert_eq!(compared["learning_signal"]["learning_signal"], "window_reward", "{compared}");
    assert_eq!(both["learning_signal"]["learning_signal"], "potential_shaped", "{both}");
    for key in ["stage_means", "normalised_score", "normalised_scores_by_seed", "training_rewards"] {
        assert_eq!(compared["subjects"][0][key], alone["subjects"][0][key], "{key}");
    }
    assert_ne!(both["subjects"][0]["stage_means"], alone["subjects"][0]["stage_means"], "two learners, two runs");
}
