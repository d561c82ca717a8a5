//! Counterfactual replay (`blendlab replay counterfactual`): a new policy against a recorded
//! session. On the recorded emotion states of every training decision: what would it have
//! decided, and where does it disagree with what was decided. For a synthetic subject, the
//! session's trials re-flown with the same seeds under the new (frozen, deterministic)
//! policy, beside what the session itself scored.

use std::path::Path;

use blendlab_agents::sac::Sac;
use blendlab_agents::snapshot::Policy;
use serde::Serialize;

use crate::run::evaluation_settings;
use crate::run::session::training_seed_block;
use crate::study::Study;
use crate::study_dir::StudyDir;
use crate::study_dir::recordings::read_lines;
use crate::subjects::baselines::TrialSettings;
use crate::subjects::policy_eval::evaluate_policy;
use crate::wire::protocol::{ACT_DIM, OBS_DIM};
use crate::wire::protocol::{Envelope, TransitionBody};

/// Disagreements listed in a report; the counts cover all of them.
const MAX_LISTED: usize = 1000;

#[derive(Debug, Clone, Serialize)]
pub struct Disagreement {
    pub decision_index: u64,
    /// The recorded action (> 0: the human flies) and the new policy's.
    pub recorded_action: f32,
    pub new_action: f32,
    pub obs: Vec<f32>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Rerun {
    /// The session's training trials, same seeds, the new policy deciding deterministically.
    pub training_trial_rewards: Vec<f64>,
    /// The study's evaluation trials under the new policy, and under the session's last policy
    /// (as recorded in the study's state).
    pub evaluation_rewards: Vec<f64>,
    pub recorded_last_stage_rewards: Option<Vec<f64>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct CounterfactualReport {
    pub session: String,
    pub subject: String,
    pub decisions: usize,
    pub agreements: usize,
    pub agreement_rate: f64,
    pub recorded_human_fraction: f64,
    pub new_human_fraction: f64,
    pub disagreements: Vec<Disagreement>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rerun: Option<Rerun>,
}

/// A policy from a learner checkpoint directory (`sac.safetensors` ...) or a snapshot file.
pub fn load_policy(path: &Path) -> Result<Policy, String> {
    let snapshot = if path.is_dir() {
        Sac::load_checkpoint(path, OBS_DIM, ACT_DIM, tch::Device::Cpu)
            .map_err(|e| format!("{}: {e}", path.display()))?
            .policy_snapshot()
    } else {
        std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?
    };
    Policy::from_snapshot(&snapshot, OBS_DIM, ACT_DIM, tch::Device::Cpu).map_err(|e| format!("{}: {e}", path.display()))
}

pub fn replay(dir: &StudyDir, session: &str, policy: &Policy, rerun: bool) -> Result<CounterfactualReport, String> {
    let study = Study::load(&dir.study_file()).map_err(|e| e.to_string())?;
    let path = dir.session_stream(session, "transition");
    let (rows, bad) = read_lines::<Envelope<TransitionBody>>(&path);
    if rows.is_empty() {
        return Err(format!("{}: no recorded transitions ({bad} unreadable lines)", path.display()));
    }
    let mut seen = std::collections::BTreeSet::new();
    let rows: Vec<_> = rows.into_iter().filter(|r| seen.insert(r.seq)).collect();
    let subject = rows[0].subject.clone();
    let (mut agreements, mut recorded_human, mut new_human, mut disagreements) = (0, 0, 0, Vec::new());
    for r in &rows {
        let new = policy.act(&r.body.obs).map_err(|e| e.to_string())?;
        let (old_a, new_a) = (r.body.action.first().copied().unwrap_or(0.0), new.first().copied().unwrap_or(0.0));
        recorded_human += usize::from(old_a > 0.0);
        new_human += usize::from(new_a > 0.0);
        if (old_a > 0.0) == (new_a > 0.0) {
            agreements += 1;
        } else if disagreements.len() < MAX_LISTED {
            disagreements.push(Disagreement {
                decision_index: r.body.decision_index,
                recorded_action: old_a,
                new_action: new_a,
                obs: r.body.obs.clone(),
            });
        }
    }
    let n = rows.len();
    let rerun = if rerun { Some(rerun_session(&study, dir, (&subject, session), policy)?) } else { None };
    Ok(CounterfactualReport {
        session: session.into(),
        subject,
        decisions: n,
        agreements,
        agreement_rate: agreements as f64 / n as f64,
        recorded_human_fraction: recorded_human as f64 / n as f64,
        new_human_fraction: new_human as f64 / n as f64,
        disagreements,
        rerun,
    })
}

fn rerun_session(
    study: &Study,
    dir: &StudyDir,
    (subject, session): (&str, &str),
    policy: &Policy,
) -> Result<Rerun, String> {
    let s = study.subject(subject).ok_or_else(|| format!("no subject `{subject}` in {}", study.source))?;
    // The recorded session's own: with several learner seeds, its seed's session streams.
    let recorded = crate::study_dir::state::StudyState::load(&dir.state())
        .ok()
        .flatten()
        .and_then(|state| state.sessions.into_iter().find(|x| x.attempts.iter().any(|a| a.session == session)));
    let study = &recorded
        .as_ref()
        .and_then(|r| r.learner_seed)
        .map_or_else(|| study.clone(), |seed| study.with_learner_seed(seed));
    let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).map_err(|e| e.to_string())?;
    let p = &study.file.protocol;
    let training = TrialSettings {
        trial_steps: p.decisions_per_trial * p.decision_period_steps,
        trials: p.training_trials,
        seed: training_seed_block(study, s),
        disturbance: p.disturbance.kind(),
        ..evaluation_settings(study)
    };
    let stale = study.file.station.stale_emotion_s;
    let (training_trial_rewards, _) =
        evaluate_policy(&s.profile, &autopilot, policy, &training, stale).map_err(|e| e.to_string())?;
    let (evaluation_rewards, _) = evaluate_policy(&s.profile, &autopilot, policy, &evaluation_settings(study), stale)
        .map_err(|e| e.to_string())?;
    let recorded_last_stage_rewards =
        recorded.and_then(|x| x.stages.into_values().last()).map(|r| r.evaluation_rewards);
    Ok(Rerun { training_trial_rewards, evaluation_rewards, recorded_last_stage_rewards })
}
