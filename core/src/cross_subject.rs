//! Cross-subject evaluation jobs (`[[cross_subject]]`, `blendlab eval cross-subject`): does an
//! agent trained on some people work for others? Each fold trains a fresh agent offline on the
//! recorded transitions of its training subjects (every transition a study directory holds,
//! tagged partial ones included: they are real experience), freezes it, and flies it live
//! against each test subject on the study's evaluation trials, between that subject's
//! baselines. Leave-one-subject-out, k-fold by subject (seeded folds), and the
//! train-on-one / test-on-every matrix.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use blendlab_agents::replay::Transition;
use blendlab_agents::sac::Sac;
use blendlab_agents::snapshot::Policy;
use blendlab_env::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::agent::AgentSettings;
use crate::protocol::{ACT_DIM, OBS_DIM};
use crate::protocol::{Envelope, TransitionBody};
use crate::recordings::read_lines;
use crate::results::normalised;
use crate::run::evaluation_settings;
use crate::study::{CrossSubjectJob, CrossSubjectKind, Study};
use crate::subjects::baselines::{ProfileBaselines, estimate};
use crate::subjects::policy_eval::evaluate_policy;

const FOLD_STREAM: u64 = 0xF01D;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub train: Vec<String>,
    pub test: String,
    pub mean: f64,
    pub ci95: f64,
    pub trial_rewards: Vec<f64>,
    /// 0 at the test subject's better floor, 1 at its oracle; `null` without headroom.
    pub normalised_score: Option<f64>,
    pub human_window_fraction: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobReport {
    pub kind: CrossSubjectKind,
    pub gradient_steps: u32,
    pub evaluation_trials: u32,
    /// Distinct recorded transitions per subject the folds trained on.
    pub transitions: BTreeMap<String, u64>,
    pub cells: Vec<Cell>,
}

/// The recorded transitions of every subject, each (station, session, seq) once (a resent
/// transition is recorded each time it was sent).
pub fn recorded_transitions(recordings: &Path) -> Result<BTreeMap<String, Vec<TransitionBody>>, String> {
    let sessions = recordings.join("sessions");
    let mut by_subject: BTreeMap<String, Vec<TransitionBody>> = BTreeMap::new();
    let mut seen = BTreeSet::new();
    let mut entries: Vec<_> = match std::fs::read_dir(&sessions) {
        Ok(e) => e.flatten().map(|e| e.path()).collect(),
        Err(e) => return Err(format!("{}: {e} (no recorded sessions)", sessions.display())),
    };
    entries.sort();
    for dir in entries {
        let (rows, _) = read_lines::<Envelope<TransitionBody>>(&dir.join("transition.jsonl"));
        for row in rows {
            if seen.insert((row.station.clone(), row.session.clone(), row.seq)) {
                by_subject.entry(row.subject.clone()).or_default().push(row.body);
            }
        }
    }
    Ok(by_subject)
}

/// (training subjects, test subjects) of each fold.
pub fn folds(job: &CrossSubjectJob, subjects: &[String], seed: u64) -> Vec<(Vec<String>, Vec<String>)> {
    let others = |held: &[String]| subjects.iter().filter(|s| !held.contains(s)).cloned().collect::<Vec<_>>();
    match job.kind {
        CrossSubjectKind::LeaveOneOut => {
            subjects.iter().map(|s| (others(std::slice::from_ref(s)), vec![s.clone()])).collect()
        }
        CrossSubjectKind::Matrix => subjects.iter().map(|s| (vec![s.clone()], subjects.to_vec())).collect(),
        CrossSubjectKind::KFold => {
            let k = job.k.unwrap_or(2).max(1) as usize;
            let mut shuffled = subjects.to_vec();
            Rng::derived(seed, FOLD_STREAM).shuffle(&mut shuffled);
            (0..k)
                .map(|f| {
                    let held: Vec<String> = shuffled.iter().skip(f).step_by(k).cloned().collect();
                    (others(&held), held)
                })
                .collect()
        }
    }
}

/// Runs one job on the transitions recorded under `recordings`.
pub fn run_job(
    study: &Study,
    job: &CrossSubjectJob,
    index: usize,
    recordings: &Path,
    baselines: &[ProfileBaselines],
) -> Result<JobReport, String> {
    let data = recorded_transitions(recordings)?;
    let subjects: Vec<String> =
        job.subjects.clone().unwrap_or_else(|| study.subjects.iter().map(|s| s.id.clone()).collect());
    let l = &study.file.learner;
    let p = &study.file.protocol;
    let personal_budget = study.total_decisions() * u64::from(l.gradient_steps_per_transition)
        + u64::from(p.training_trials) * u64::from(p.offline_gradient_steps);
    let gradient_steps = job.gradient_steps.unwrap_or(personal_budget.min(u64::from(u32::MAX)) as u32);
    let mut settings = evaluation_settings(study);
    settings.trials = job.evaluation_trials.unwrap_or(p.evaluation_trials);
    let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).map_err(|e| e.to_string())?;
    let transitions = subjects.iter().map(|s| (s.clone(), data.get(s).map_or(0, |t| t.len() as u64))).collect();
    let mut cells = Vec::new();
    for (f, (train, test)) in folds(job, &subjects, study.file.study.seed).into_iter().enumerate() {
        // The study's learner settings, with a seed of the fold's own.
        let first = study.subject(&subjects[0]).map(|s| s.agent.clone()).unwrap_or_default();
        let mut config = AgentSettings::from_study(study, &first).sac;
        config.seed = Rng::derived(l.seed, (index as u64) << 32 | f as u64).next_u64();
        let mut sac = Sac::new(config, tch::Device::Cpu).map_err(|e| e.to_string())?;
        let mut pushed = 0;
        for subject in &train {
            for t in data.get(subject).into_iter().flatten() {
                let transition = Transition {
                    obs: &t.obs,
                    action: &t.action,
                    reward: (f64::from(t.reward) * l.reward_scale) as f32,
                    next_obs: &t.next_obs,
                    terminated: t.terminated,
                    truncated: t.truncated,
                };
                sac.replay_push(transition).map_err(|e| e.to_string())?;
                pushed += 1;
            }
        }
        if pushed == 0 {
            return Err(format!("fold {}: no recorded transitions of {}", f + 1, train.join(", ")));
        }
        sac.update(gradient_steps as usize).map_err(|e| format!("fold {}: {e}", f + 1))?;
        let policy = Policy::from_snapshot(&sac.policy_snapshot(), OBS_DIM, ACT_DIM, tch::Device::Cpu)
            .map_err(|e| e.to_string())?;
        for subject in &test {
            let s = study.subject(subject).ok_or_else(|| format!("no subject `{subject}`"))?;
            let (rewards, human) =
                evaluate_policy(&s.profile, &autopilot, &policy, &settings, study.file.station.stale_emotion_s)
                    .map_err(|e| format!("{subject}: {e}"))?;
            let e = estimate(&rewards);
            let base = study.subjects.iter().position(|x| &x.id == subject).and_then(|i| baselines.get(i));
            cells.push(Cell {
                train: train.clone(),
                test: subject.clone(),
                mean: e.mean,
                ci95: e.ci95,
                // Baselines are per the study's evaluation trials; a job flying fewer is
                // compared on its own trials' count only when they agree.
                normalised_score: base
                    .filter(|_| settings.trials == p.evaluation_trials)
                    .and_then(|b| normalised(e.mean, b)),
                trial_rewards: rewards,
                human_window_fraction: human,
            });
        }
    }
    Ok(JobReport { kind: job.kind, gradient_steps, evaluation_trials: settings.trials, transitions, cells })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(kind: CrossSubjectKind, k: Option<u32>) -> CrossSubjectJob {
        CrossSubjectJob { kind, subjects: None, k, gradient_steps: None, evaluation_trials: None }
    }

    #[test]
    fn every_subject_is_held_out_exactly_once() {
        let subjects: Vec<String> = (1..=7).map(|i| format!("s{i}")).collect();
        for j in [job(CrossSubjectKind::LeaveOneOut, None), job(CrossSubjectKind::KFold, Some(3))] {
            let folds = folds(&j, &subjects, 9);
            let mut held: Vec<String> = folds.iter().flat_map(|(_, t)| t.clone()).collect();
            held.sort();
            assert_eq!(held, subjects, "{:?}", j.kind);
            for (train, test) in &folds {
                assert!(train.iter().all(|s| !test.contains(s)), "no subject both trains and tests");
                assert_eq!(train.len() + test.len(), subjects.len());
            }
        }
        assert_eq!(
            folds(&job(CrossSubjectKind::KFold, Some(3)), &subjects, 9),
            folds(&job(CrossSubjectKind::KFold, Some(3)), &subjects, 9)
        );
        let matrix = folds(&job(CrossSubjectKind::Matrix, None), &subjects, 0);
        assert_eq!(matrix.len(), 7);
        assert!(matrix.iter().all(|(train, test)| train.len() == 1 && test.len() == 7));
    }
}
