//! Study files: what a study runs, declared in TOML. Its `[deployment]` section (`deployment`)
//! and the access rules a deployment's roles get, derived from the key space (`access`), are
//! its children.
//!
//! Every field has a default, documented here and only here (the `Default` impls below);
//! `studies/paper.toml` spells all of them out for the paper's protocol, and `blendlab demo` runs
//! it. Unknown fields are errors, so a misspelt setting cannot silently take its default. A
//! study is resolved (defaults filled, subjects checked against the profiles) before anything
//! starts, and the resolved file is saved with the results.
//!
//! ```toml
//! [study]      # format_version = 1, id, seed, timing = "lockstep" | "async"
//! [protocol]   # training_trials, decisions_per_trial, offline_gradient_steps,
//!              # evaluation_trials, evaluation_trial_steps, decision_period_steps, steps_per_s,
//!              # disturbance = "fog" | "blur" | "wind", evaluation_disturbance (default: the same)
//! [station]    # pace = "simulated" | "real_time", face_rate_hz, stale_emotion_s,
//!              # lockstep_timeout_s, register_timeout_s, game_state_period_steps,
//!              # emotion_source = "synthetic" | "external", clock_sync_period_s,
//!              # resend_after_s, resend_max_interval_s, final_ack_timeout_s
//! [learner]    # hidden, gradient_steps_per_transition, batch_size, learning_rate, gamma,
//!              # reward_scale, learning_starts_transitions, seed, seeds, torch_threads, device,
//!              # checkpoint_period_s, action_space = "continuous" | "binary", learning_signal =
//!              # "potential_shaped" | "autopilot_relative" | "autopilot_rollout" | "window_reward" |
//!              # "time_priced" | "disturbance_label",
//!              # autopilot_step_price, potential_weight, autopilot_rollout_steps, potential_file, initial_temperature, critics,
//!              # bootstrap_critics, deviation_pessimism, gate = "none" |
//!              # "face_predicts_advantage" | "face_and_trial", gate_alpha,
//!              # critics_read_lander_state
//! [learners.NAME] # a learner run beside [learner] on the same trials: any [learner] field,
//!              # the rest inherited (`[learners.paper]` in studies/paper.toml is the paper's)
//! [orchestrator] # on_station_loss = "reschedule" | "mark_interrupted", max_attempts,
//!              # poll_period_s, station_lost_after_s, session_order = "file" | "counterbalanced",
//!              # shutdown_learner_at_end
//! [[cross_subject]] # kind = "leave_one_out" | "k_fold" | "matrix", subjects (default: all), k,
//!              # gradient_steps (default: what a personal agent takes), evaluation_trials
//! [deployment] # tls_root_ca_file, tls_router_certificate_file, tls_router_private_key_file,
//!              # credentials_file, station_users, learner_users, viewer_users, orchestrator_users
//!              # (see net_security)
//! [[subjects]] # id, profile, agent (default: the subject's own), station (default: st-<id>), seed,
//!              # worker (orchestrated: pin the sessions to this station worker; default: any)
//! ```

pub mod access;
pub mod deployment;

use std::path::{Path, PathBuf};

use blendlab_agents::sac::ActionSpace;

use blendlab_env::DisturbanceKind;
use blendlab_env::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::learning_signal::LearningSignal;
use crate::learning_signal::SignalSettings;
use crate::learning_signal::potential::LanderPotential;
use crate::subjects::{SubjectProfile, builtin_profiles, load_profiles};
use crate::wire::protocol::valid_id;

pub const STUDY_FORMAT_VERSION: u32 = 1;
/// The paper's protocol with the six built-in subjects: what `blendlab demo` runs.
pub const PAPER_STUDY: &str = include_str!("../../../studies/paper.toml");

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Timing {
    /// Stations wait for the policy that includes their previous transition; the learner ingests
    /// in a fixed order. Results depend on the seeds only.
    Lockstep,
    /// Stations use the newest policy they have; the learner ingests as transitions arrive.
    Async,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pace {
    /// As fast as the machine goes (simulated operators).
    Simulated,
    /// `steps_per_s` of wall-clock time (a person at the keyboard).
    RealTime,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StudySection {
    pub format_version: u32,
    pub id: String,
    pub seed: u64,
    pub timing: Timing,
}

impl Default for StudySection {
    fn default() -> Self {
        Self { format_version: STUDY_FORMAT_VERSION, id: String::new(), seed: 0, timing: Timing::Lockstep }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProtocolSection {
    pub training_trials: u32,
    pub decisions_per_trial: u32,
    /// Gradient steps of the offline phase after each training trial (the paper's 2 minutes).
    pub offline_gradient_steps: u32,
    pub evaluation_trials: u32,
    pub evaluation_trial_steps: u32,
    pub decision_period_steps: u32,
    pub steps_per_s: f64,
    pub disturbance: DisturbanceName,
    /// The disturbance of the evaluation blocks and baselines (train on fog, test on another
    /// kind); absent: the training's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub evaluation_disturbance: Option<DisturbanceName>,
    /// Whose training trials a learner seed flies: `shared` (default: every learner seed flies
    /// the subject's one session, so intervals count the seeds and the evaluation trials) or
    /// `per_learner_seed` (each learner seed flies a session of its own, drawn from the subject
    /// and the seed, so that the intervals also count one session of a subject against another).
    pub training_sessions: TrainingSessions,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainingSessions {
    #[default]
    Shared,
    PerLearnerSeed,
}

impl ProtocolSection {
    pub fn evaluation_disturbance(&self) -> DisturbanceName {
        self.evaluation_disturbance.unwrap_or(self.disturbance)
    }
}

impl Default for ProtocolSection {
    fn default() -> Self {
        Self {
            training_trials: 3,
            decisions_per_trial: 120,
            offline_gradient_steps: 500,
            evaluation_trials: 10,
            evaluation_trial_steps: 1000,
            decision_period_steps: 50,
            steps_per_s: 10.0,
            disturbance: DisturbanceName::Fog,
            evaluation_disturbance: None,
            training_sessions: TrainingSessions::Shared,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DisturbanceName {
    Fog,
    Blur,
    Wind,
}

impl DisturbanceName {
    pub fn kind(self) -> DisturbanceKind {
        match self {
            Self::Fog => DisturbanceKind::Fog,
            Self::Blur => DisturbanceKind::Blur,
            Self::Wind => DisturbanceKind::Wind,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StationSection {
    pub pace: Pace,
    pub face_rate_hz: f64,
    /// An emotion sample older than this hands the lander to the autopilot at once.
    pub stale_emotion_s: f64,
    /// A lockstep station waits this long for its policy, then goes on with the last one.
    pub lockstep_timeout_s: f64,
    /// How long a station keeps asking for its agent's first policy.
    pub register_timeout_s: f64,
    /// Game state is published every this many steps.
    pub game_state_period_steps: u32,
    /// `synthetic`: the subject's synthetic face inside the station; `external`: the newest
    /// sample on the station's emotion key (a `blendlab perceive --publish` process).
    pub emotion_source: EmotionSource,
    /// How often a station re-measures its clock offset to the study's reference clock.
    pub clock_sync_period_s: f64,
    /// A transition not acknowledged by the learner this long after its publication is sent
    /// again (the learner drops repeats); longer than the learner's `checkpoint_period_s`.
    pub resend_after_s: f64,
    /// Each further resend of the same transition waits twice as long as the one before, up
    /// to this; an acknowledgement or the learner's reappearance resends at once.
    pub resend_max_interval_s: f64,
    /// At the end of a session, how long a station waits for its last acknowledgements.
    pub final_ack_timeout_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EmotionSource {
    Synthetic,
    External,
}

impl Default for StationSection {
    fn default() -> Self {
        Self {
            pace: Pace::Simulated,
            face_rate_hz: 3.0,
            stale_emotion_s: 2.0,
            lockstep_timeout_s: 60.0,
            register_timeout_s: 20.0,
            game_state_period_steps: 5,
            emotion_source: EmotionSource::Synthetic,
            clock_sync_period_s: 5.0,
            resend_after_s: 5.0,
            resend_max_interval_s: 30.0,
            final_ack_timeout_s: 60.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerSection {
    pub hidden: Vec<i64>,
    /// The update-to-data ratio: gradient steps per ingested transition.
    pub gradient_steps_per_transition: u32,
    pub batch_size: u32,
    pub learning_rate: f64,
    pub gamma: f64,
    /// Window rewards (summed standard reward over 50 steps, hundreds) are scaled by this
    /// before the learner sees them.
    pub reward_scale: f64,
    /// Transitions per agent before it trains; until then stations act uniformly at random.
    pub learning_starts_transitions: u32,
    pub seed: u64,
    /// Learner seeds a study is repeated over, to give every score an interval over seeds;
    /// empty: `seed` alone. In one process (`study run`, `demo`) each is a whole run with its
    /// own agents; orchestrated, each is a session per subject training that seed's copy of the
    /// agent (`<agent>-seed<seed>`). The subjects and the evaluation trials are the same for
    /// every seed.
    pub seeds: Vec<u64>,
    /// libtorch intra-op threads; pinned so that results do not depend on the machine.
    pub torch_threads: i32,
    /// `cpu` or `cuda` / `cuda:N`.
    pub device: String,
    /// With a checkpoint directory, agents are checkpointed this often (when changed) and only
    /// checkpointed transitions are acknowledged, so a killed learner loses nothing a station
    /// still holds.
    pub checkpoint_period_s: f64,
    /// `continuous`: the paper's one-dimensional squashed-Gaussian action, the human flying when
    /// it is above zero; `binary`: SAC for discrete actions over the same two choices.
    pub action_space: ActionSpace,
    /// SAC's temperature before it tunes itself (SB3's 1.0): how much the agent's first
    /// decisions weigh keeping both choices open against what the critics say.
    pub initial_temperature: f64,
    /// Critics in SAC's ensemble (2: SB3's twin critics; more: REDQ, the target's minimum over a
    /// random two of them).
    pub critics: u32,
    /// Each critic fits its own bootstrap resample of the replay, so that their spread says how
    /// well the data pins a value down.
    pub bootstrap_critics: bool,
    /// Binary: the agent gives the person a window only where the critics' advantage of doing so,
    /// less this many of its standard deviations over the critics, is above zero: it leaves the
    /// autopilot, the safe controller, only where the data shows the person is better (safe
    /// policy improvement; 0: SAC's own rule).
    pub deviation_pessimism: f64,
    /// What a decision is paid (`core/src/learning_signal`): `potential_shaped` (the default:
    /// the window's reward plus the change in the lander potential over it), `window_reward`
    /// (the paper's: the window's summed standard reward), `autopilot_relative` (the potential-
    /// shaped reward less the autopilot's on the same noise, from a window the station flies on a
    /// copy of its game), `autopilot_rollout` (the person's window against the autopilot's with
    /// the autopilot flying on after both, no potential), `time_priced` (the window's reward less
    /// `autopilot_step_price` per step
    /// the autopilot flew) or `disturbance_label` (the calibrated reference).
    pub learning_signal: LearningSignal,
    /// `time_priced`: standard reward charged for every step the autopilot flies.
    pub autopilot_step_price: f64,
    /// `potential_shaped` and `autopilot_relative`: the potential's weight in a window's pay
    /// (1: the fitted potential as it is; 0: none, the window's own reward). The potential values a
    /// state as the oracle would fly on from it, so it credits progress that a learner flying on
    /// may never cash; a weight below 1 credits less of it. Any weight is a potential of its own,
    /// so `potential_shaped` still ranks policies as the trial does.
    pub potential_weight: f64,
    /// `autopilot_rollout`: how far the station flies the autopilot on after each of the two
    /// windows it compares (fewer steps where the trial ends sooner).
    pub autopilot_rollout_steps: u32,
    /// `potential_shaped`: the potential (`blendlab subjects fit-potential`), relative to the
    /// study file; absent, the built-in one (10 steps/s, the default fog, 50-step decisions).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub potential_file: Option<PathBuf>,
    /// `face_predicts_advantage`: before each evaluation block the agent tests, on its own
    /// training windows held out fold by fold, whether the face predicts the person's advantage
    /// over the autopilot (`core/src/run/gate.rs`); without that evidence the stations fly the
    /// autopilot and the results say `gated: true`. Needs `learning_signal =
    /// "autopilot_rollout"` or `"autopilot_relative"`, whose payment is that advantage.
    /// `face_and_trial`: that test, and the latest training trial must not have lost to the
    /// autopilot's flight of the same trial on the same noise (the station flies it on a copy of
    /// its game): a check on the whole trial that no window's credit can bias. `none`: the learnt
    /// policy always.
    pub gate: Gate,
    /// The gate's one-sided test level: how often a face without signal is read anyway.
    pub gate_alpha: f64,
    /// The critics also read the lander's state at the decision instant and at the window's end,
    /// which the station knows from the game it runs (an asymmetric actor-critic, Pinto et al.
    /// 2018): a window's pay varies with where the lander was as much as with the person, and a
    /// critic that sees it leaves less of that to the face. The policy still reads the face
    /// alone; no label of the disturbance is read. false: the critics read what the policy reads.
    pub critics_read_lander_state: bool,
}

/// Whether the agent's evaluation policy is gated by evidence that the face carries signal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Gate {
    #[default]
    None,
    FacePredictsAdvantage,
    FaceAndTrial,
}

impl Gate {
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::FacePredictsAdvantage => "face_predicts_advantage",
            Self::FaceAndTrial => "face_and_trial",
        }
    }

    /// The station flies each training trial's autopilot counterpart and sends `TrialCheck`.
    pub fn checks_trials(self) -> bool {
        self == Self::FaceAndTrial
    }
}

impl LearnerSection {
    /// The numbers its learning signal pays by.
    pub fn signal_settings(&self) -> SignalSettings {
        SignalSettings { autopilot_step_price: self.autopilot_step_price, potential_weight: self.potential_weight }
    }
}

impl Default for LearnerSection {
    fn default() -> Self {
        // The platform's learner before issue 39 (studies/paper.toml's `[learner]` now pays
        // `autopilot_relative` at gamma 0.2, gated, two gradient steps per transition, and
        // studies/six-subjects.toml copies it; these defaults stay so that the test
        // studies and the figures below keep their meaning). Chosen with
        // `orchestrator/examples/learner_tune.rs` on the tuning profiles and seeds only
        // (`core/profiles/tuning.json`: four faces unlike every shipped one, tune-blank among
        // them, a face that shows almost nothing), 10 learner seeds and 20 evaluation trials
        // per option; the table and its commands are in the
        // README's "Choosing the learner". The paper's window reward scores a median 0.28 over
        // the three tuning faces with a signal; the potential-shaped reward 0.72-0.80 with the
        // paper's continuous SAC or the binary one, but every learner that reads a face at even
        // odds harms tune-blank (-0.32 to -0.48, the true labels' reader -0.32): a face that
        // says nothing must leave the autopilot flying. Bootstrapped critics with a deviation
        // pessimism of 0.5 do (tune-blank -0.06 +- 0.11) at a median of 0.66 (1.0: 0.35, too
        // timid; 0.25-0.4 harm tune-blank more). A 10-critic ensemble (REDQ's target, the
        // minimum over a random two) to measure the spread on; gamma, the network, the update
        // ratio, the batch and the learning start are issue 19's (measured then under the window
        // reward: learning starts after 60 transitions 0.21, after 20 0.70, after 10 0.58; gamma
        // 0 0.12, 0.9 0.20; a [32, 32] network 0.38; 2000 offline steps 0.24); under the shaped
        // reward gamma 0.9 (0.63) and 0 (0.69, pessimism 0.5, temperature 0.2), [32, 32], 100
        // offline steps and 2 gradient steps per transition stayed within noise.
        //
        // Reproduced through the study loop itself with `blendlab study sweep studies/tuning.toml
        // --set learner.deviation_pessimism=0,0.5,0.75` (the same tuning faces in a study file of
        // their own, 10 learner seeds x 10 evaluation trials; 15 min on 2 cores): separable median
        // 0.53 [0.29, 0.83] / 0.40 [0.22, 0.66] / 0.41 [0.23, 0.67], tune-blank -0.17 +- 0.24 /
        // -0.06 +- 0.09 / -0.04 +- 0.10: the pessimism trades some of the median for no harm to a
        // face that says nothing, as above. Any other default is re-measured the same way:
        // `--set learner.KEY=V1,V2` with the key's name and the values in the figures above
        // (`learning_signal`, `action_space`, `initial_temperature`, `critics`, `gamma`,
        // `hidden`, `gradient_steps_per_transition`, `learning_starts_transitions`,
        // `protocol.offline_gradient_steps`).
        Self {
            hidden: vec![64, 64],
            gradient_steps_per_transition: 5,
            batch_size: 128,
            learning_rate: 3e-4,
            gamma: 0.5,
            reward_scale: 0.01,
            learning_starts_transitions: 20,
            seed: 1,
            seeds: Vec::new(),
            torch_threads: 1,
            device: "cpu".into(),
            checkpoint_period_s: 2.0,
            action_space: ActionSpace::Binary,
            initial_temperature: 0.1,
            critics: 10,
            bootstrap_critics: true,
            deviation_pessimism: 0.5,
            learning_signal: LearningSignal::PotentialShaped,
            autopilot_step_price: 0.3,
            potential_weight: 1.0,
            autopilot_rollout_steps: 100,
            potential_file: None,
            gate: Gate::None,
            gate_alpha: 0.1,
            critics_read_lander_state: false,
        }
    }
}

/// What the orchestrator does when a station disappears in the middle of a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StationLossPolicy {
    /// Run the session on (another) free station from its interrupted trial.
    Reschedule,
    /// Record the session as interrupted and go on without it.
    MarkInterrupted,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionOrder {
    /// The subjects' order in the file.
    File,
    /// A seeded shuffle per study (recorded in the study directory's `assignment.json`), so
    /// that no subject is systematically first on a fresh learner machine or last at night.
    Counterbalanced,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OrchestratorSection {
    pub on_station_loss: StationLossPolicy,
    /// Attempts per session (the first included) before it is marked failed.
    pub max_attempts: u32,
    /// How often the orchestrator looks at its stations.
    pub poll_period_s: f64,
    /// A station whose liveliness token is gone this long has lost its session.
    pub station_lost_after_s: f64,
    pub session_order: SessionOrder,
    /// Send the learner `shutdown` once every session has ended.
    pub shutdown_learner_at_end: bool,
}

impl Default for OrchestratorSection {
    fn default() -> Self {
        Self {
            on_station_loss: StationLossPolicy::Reschedule,
            max_attempts: 3,
            poll_period_s: 0.5,
            station_lost_after_s: 2.0,
            session_order: SessionOrder::Counterbalanced,
            shutdown_learner_at_end: true,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CrossSubjectKind {
    /// One fold per subject: a pooled agent trained on all the others, tested on it.
    LeaveOneOut,
    /// `k` folds of subjects (seeded), each held out in turn.
    KFold,
    /// Train on one subject, test on every subject (the diagonal is the personal agent's).
    Matrix,
}

/// A cross-subject evaluation job: agents trained offline on the recorded transitions of some
/// subjects, frozen, and evaluated live on others (synthetic or replayed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrossSubjectJob {
    pub kind: CrossSubjectKind,
    /// Subjects taking part; absent: all of the study's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subjects: Option<Vec<String>>,
    /// Folds of `k_fold`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k: Option<u32>,
    /// Offline gradient steps per trained agent; absent: what one personal agent takes
    /// (every transition's updates plus the offline phases).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gradient_steps: Option<u32>,
    /// Evaluation trials per test; absent: the protocol's `evaluation_trials`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evaluation_trials: Option<u32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubjectEntry {
    /// Pseudonymous id, used on the wire and in files.
    pub id: String,
    /// A built-in profile, or one of `profiles_file`.
    pub profile: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agent: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub station: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Orchestrated studies: only the station worker with this id runs the subject's sessions
    /// (a person booked at a station); unset, any free worker does.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyFile {
    pub study: StudySection,
    #[serde(default)]
    pub protocol: ProtocolSection,
    #[serde(default)]
    pub station: StationSection,
    #[serde(default)]
    pub learner: LearnerSection,
    /// Learners run beside the primary one on the same subjects and evaluation trials, by name:
    /// each table changes only the `[learner]` fields it names (`[learners.paper]` with
    /// `learning_signal = "window_reward"` is the paper's learner). Their results are under
    /// `learners.<name>`; a study with none runs `[learner]` alone.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub learners: std::collections::BTreeMap<String, toml::Table>,
    /// Extra profiles (the JSON format of `orchestrator/src/subjects/mod.rs`), relative to the
    /// study file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profiles_file: Option<PathBuf>,
    /// TLS, authentication and access control of the study's network (paths relative to the
    /// study file); absent: plain TCP, no authentication (one machine, or a trusted network).
    #[serde(default, skip_serializing_if = "is_default_deployment")]
    pub deployment: crate::study::deployment::DeploymentSection,
    #[serde(default)]
    pub orchestrator: OrchestratorSection,
    pub subjects: Vec<SubjectEntry>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cross_subject: Vec<CrossSubjectJob>,
}

fn is_default_deployment(d: &crate::study::deployment::DeploymentSection) -> bool {
    *d == crate::study::deployment::DeploymentSection::default()
}

#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    #[error("{file}:{line}: {reason}")]
    Invalid { file: String, line: usize, reason: String },
    #[error("{file}: {reason}")]
    File { file: String, reason: String },
}

/// One subject as the study runs it: everything resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedSubject {
    pub id: String,
    pub profile: SubjectProfile,
    pub agent: String,
    pub station: String,
    pub seed: u64,
    /// The station worker the subject's sessions are pinned to.
    pub worker: Option<String>,
}

/// A checked study: the file with its defaults, and its subjects resolved.
#[derive(Debug, Clone)]
pub struct Study {
    pub file: StudyFile,
    pub subjects: Vec<ResolvedSubject>,
    /// Where it was read from (for messages).
    pub source: String,
    /// The learners of `[learners.*]`, each `[learner]` with its table's fields, by name.
    pub compared: Vec<(String, LearnerSection)>,
    /// The lander potential the stations compute and `potential_shaped` learners are paid by;
    /// loaded when any of the study's learners uses it.
    pub potential: Option<std::sync::Arc<LanderPotential>>,
}

/// Trial seeds of the evaluation blocks: the same ten trials for every subject and stage, and
/// for the baselines, so that every comparison is paired.
const EVALUATION_STREAM: u64 = 0xE7A1;
const TUNING_STREAM: u64 = 0x7E57;

impl Study {
    pub fn id(&self) -> &str {
        &self.file.study.id
    }

    pub fn evaluation_seed(&self) -> u64 {
        Rng::derived(self.file.study.seed, EVALUATION_STREAM).next_u64()
    }

    /// The learner seeds a study in one process runs over (`[learner] seeds`, else `seed`).
    pub fn learner_seeds(&self) -> Vec<u64> {
        let l = &self.file.learner;
        if l.seeds.is_empty() { vec![l.seed] } else { l.seeds.clone() }
    }

    /// This study with its learner seeded `seed` and no other seeds: one run of
    /// [`learner_seeds`](Self::learner_seeds).
    pub fn with_learner_seed(&self, seed: u64) -> Self {
        let mut study = self.clone();
        study.file.learner.seed = seed;
        study.file.learner.seeds.clear();
        study
    }

    /// Whole runs a study in one process makes: every learner's seeds, compared ones included.
    pub fn learner_runs(&self) -> usize {
        self.learner_seeds().len()
            + self
                .compared
                .iter()
                .filter_map(|(name, _)| self.with_learner(name))
                .map(|s| s.learner_seeds().len())
                .sum::<usize>()
    }

    /// The settings a run uses, in one paragraph for the terminal before it starts.
    pub fn describe(&self) -> String {
        let p = &self.file.protocol;
        let l = &self.file.learner;
        let mut text = format!(
            "study {} from {}: {} subjects, {:?} timing; {} training trials x {} decisions of {} steps at {} steps/s, \
             {} offline gradient steps after each, evaluation {} x {} steps; SAC {:?} ({:?} actions, {} critics), {} \
             gradient steps per transition, batch {}, gamma {}, reward scale {}, learning starts after {}, lr {}, {} \
             torch thread(s) on {}; paid by {}, seeds {:?}",
            self.id(),
            self.source,
            self.subjects.len(),
            self.file.study.timing,
            p.training_trials,
            p.decisions_per_trial,
            p.decision_period_steps,
            p.steps_per_s,
            p.offline_gradient_steps,
            p.evaluation_trials,
            p.evaluation_trial_steps,
            l.hidden,
            l.action_space,
            l.critics,
            l.gradient_steps_per_transition,
            l.batch_size,
            l.gamma,
            l.reward_scale,
            l.learning_starts_transitions,
            l.learning_rate,
            l.torch_threads,
            l.device,
            l.learning_signal.name(),
            self.learner_seeds(),
        );
        if l.gate != Gate::None {
            text.push_str(&format!("; evaluation gated by {} at alpha {}", l.gate.name(), l.gate_alpha));
        }
        if l.critics_read_lander_state {
            text.push_str("; the critics also read the lander's state");
        }
        for (name, section) in &self.compared {
            text.push_str(&format!(
                "; beside it `{name}`: paid by {}, {:?} actions, {} critics",
                section.learning_signal.name(),
                section.action_space,
                section.critics
            ));
        }
        text
    }

    /// This study with the compared learner `name` as its only learner (`None` when it has no
    /// such learner).
    pub fn with_learner(&self, name: &str) -> Option<Self> {
        let (_, section) = self.compared.iter().find(|(n, _)| n == name)?;
        let mut study = self.clone();
        study.file.learner = section.clone();
        study.file.learners.clear();
        study.compared.clear();
        Some(study)
    }

    /// The seed of the references' tuning trials (the face reader of `face_ceiling`): a stream
    /// of its own, so that nothing is fitted on a trial it is scored on.
    pub fn tuning_seed(&self) -> u64 {
        Rng::derived(self.file.study.seed, TUNING_STREAM).next_u64()
    }

    /// Subjects that feed `agent`, in the study's order.
    pub fn contributors(&self, agent: &str) -> Vec<&ResolvedSubject> {
        self.subjects.iter().filter(|s| s.agent == agent).collect()
    }

    /// The learner's name for `agent` flown with learner seed `seed` in an orchestrated study:
    /// the agent's own with one seed (so single-seed studies are what they were), else
    /// `<agent>-seed<seed>`, each seed's agent learning from sessions of its own.
    pub fn seeded_agent(&self, agent: &str, seed: u64) -> String {
        if self.learner_seeds().len() > 1 { seeded_agent_name(agent, seed) } else { agent.to_string() }
    }

    /// Every agent an orchestrated study's learner serves: each agent once per learner seed,
    /// seed by seed.
    pub fn orchestrated_agents(&self) -> Vec<SeededAgent> {
        let agents = self.agents();
        self.learner_seeds()
            .into_iter()
            .flat_map(|seed| {
                agents.iter().map(move |agent| SeededAgent {
                    name: self.seeded_agent(agent, seed),
                    agent: agent.clone(),
                    seed,
                })
            })
            .collect()
    }

    /// Agents in order of first appearance.
    pub fn agents(&self) -> Vec<String> {
        let mut agents: Vec<String> = Vec::new();
        for s in &self.subjects {
            if !agents.contains(&s.agent) {
                agents.push(s.agent.clone());
            }
        }
        agents
    }

    /// Whether `station` may fly `subject`'s sessions: the subject's own station, the worker it
    /// is pinned to, or, unpinned, a worker (a station that is no other subject's). A learner
    /// refuses registrations and transitions from any other.
    pub fn may_fly(&self, station: &str, subject: &str) -> bool {
        let Some(own) = self.subject(subject) else { return false };
        if own.station == station {
            return true;
        }
        match &own.worker {
            Some(pinned) => pinned == station,
            None => !self.subjects.iter().any(|s| s.station == station),
        }
    }

    /// `station` is flying a subject of this study that it may not fly (an unknown subject is
    /// the agent's to refuse, as not one of its contributors).
    pub fn foreign_station(&self, station: &str, subject: &str) -> bool {
        self.subject(subject).is_some() && !self.may_fly(station, subject)
    }

    pub fn subject(&self, id: &str) -> Option<&ResolvedSubject> {
        self.subjects.iter().find(|s| s.id == id)
    }

    /// The decision index of the last transition of the whole training of one subject.
    pub fn total_decisions(&self) -> u64 {
        u64::from(self.file.protocol.training_trials) * u64::from(self.file.protocol.decisions_per_trial)
    }

    /// The resolved file as TOML (saved beside results).
    pub fn resolved_toml(&self) -> String {
        toml::to_string(&self.file).unwrap_or_default()
    }

    pub fn load(path: &Path) -> Result<Self, StudyError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| StudyError::File { file: path.display().to_string(), reason: format!("cannot read: {e}") })?;
        Self::parse(&text, &path.display().to_string(), path.parent())
    }

    /// The built-in paper study.
    pub fn paper() -> Result<Self, StudyError> {
        Self::parse(PAPER_STUDY, "studies/paper.toml (built in)", None)
    }

    /// Parses and checks a study; `source` names it in errors, `base_dir` resolves
    /// `profiles_file`.
    pub fn parse(text: &str, source: &str, base_dir: Option<&Path>) -> Result<Self, StudyError> {
        let here = Locator { text, source };
        let mut file: StudyFile = toml::from_str(text).map_err(|e| here.at(e.span(), e.message().to_string()))?;
        if let Some(dir) = base_dir {
            resolve_deployment_paths(&mut file.deployment, dir);
        }
        check_header(&file, &here)?;
        check_numbers(&file)
            .map_err(|(field, reason)| here.at(here.line_for(field, 0), format!("`{field}` {reason}")))?;
        let profiles = profiles_for(&file, base_dir, &here)?;
        let subjects = resolve_subjects(&file, &profiles, &here)?;
        check_cross_subject_jobs(&file, &subjects, &here)?;
        check_station_bindings(&file, &subjects, &here)?;
        let compared = resolve_compared_learners(&file, &here)?;
        let potential = load_potential(&file, &compared, base_dir, &here)?;
        Ok(Self { file, subjects, source: source.into(), compared, potential })
    }
}

/// Each `[learners.NAME]` table over `[learner]`, checked as `[learner]` is.
fn resolve_compared_learners(
    file: &StudyFile,
    here: &Locator<'_>,
) -> Result<Vec<(String, LearnerSection)>, StudyError> {
    let mut compared = Vec::new();
    for (name, table) in &file.learners {
        let at = here.line_for(&format!("[learners.{name}]"), 0);
        if !valid_id(name) {
            return Err(here.at(at, format!("learner name `{name}` is not 1-64 of A-Z a-z 0-9 _ -")));
        }
        let mut merged = toml::Table::try_from(&file.learner)
            .map_err(|e| here.at(at.clone(), format!("[learner] as a table: {e}")))?;
        merged.extend(table.clone());
        let section: LearnerSection = toml::Value::Table(merged)
            .try_into()
            .map_err(|e: toml::de::Error| here.at(at.clone(), format!("[learners.{name}]: {}", e.message())))?;
        let mut check = file.clone();
        check.learner = section.clone();
        check_numbers(&check)
            .map_err(|(field, reason)| here.at(at.clone(), format!("[learners.{name}] `{field}` {reason}")))?;
        compared.push((name.clone(), section));
    }
    Ok(compared)
}

/// The potential of any `potential_shaped` learner of the study, checked against the study it
/// is to value: fitted at the study's rate, under its disturbance and decision period.
fn load_potential(
    file: &StudyFile,
    compared: &[(String, LearnerSection)],
    base_dir: Option<&Path>,
    here: &Locator<'_>,
) -> Result<Option<std::sync::Arc<LanderPotential>>, StudyError> {
    let learners = std::iter::once(&file.learner).chain(compared.iter().map(|(_, l)| l));
    let shaped: Vec<&LearnerSection> = learners.filter(|l| l.learning_signal.uses_potential()).collect();
    let Some(first) = shaped.first() else { return Ok(None) };
    let at = || here.line_for("potential_file", 0).or_else(|| here.line_for("learning_signal", 0));
    if shaped.iter().any(|l| l.potential_file != first.potential_file) {
        return Err(here.at(at(), "every learner paid with the lander potential (potential_shaped, autopilot_relative) must use the same potential_file".into()));
    }
    let p = &file.protocol;
    let (rate, kind, period) = (p.steps_per_s, p.disturbance.kind(), p.decision_period_steps);
    let fit_hint =
        format!("fit one with `blendlab subjects fit-potential --steps-per-s {rate}` and name it in `potential_file`");
    let potential = match &first.potential_file {
        None => LanderPotential::builtin_for(rate, kind, period)
            .map_err(|e| here.at(at(), e.to_string()))?
            .ok_or_else(|| {
                here.at(
                    at(),
                    format!(
                        "learning_signal = \"potential_shaped\" needs a potential fitted for this study ({rate} steps/s, \
                         {kind:?}, {period}-step decisions) and none is built in; {fit_hint}"
                    ),
                )
            })?,
        Some(path) => {
            let path = match base_dir {
                Some(dir) if path.is_relative() => dir.join(path),
                _ => path.clone(),
            };
            let potential = LanderPotential::load(&path).map_err(|e| here.at(at(), e.to_string()))?;
            if let Some(why) = potential.fits(rate, kind, period) {
                return Err(here.at(
                    at(),
                    format!(
                        "learning_signal = \"potential_shaped\" needs a potential fitted for this study: {} was fitted at \
                         {why}; {fit_hint}",
                        path.display()
                    ),
                ));
            }
            potential
        }
    };
    Ok(Some(std::sync::Arc::new(potential)))
}

/// Where in a study file's text a finding is, for errors that name file and line.
struct Locator<'a> {
    text: &'a str,
    source: &'a str,
}

impl Locator<'_> {
    fn at(&self, span: Option<std::ops::Range<usize>>, reason: String) -> StudyError {
        StudyError::Invalid { file: self.source.into(), line: span.map_or(1, |s| line_of(self.text, s.start)), reason }
    }

    /// Where a field sits, for the checks that serde cannot do: the `nth` occurrence of `needle`.
    fn line_for(&self, needle: &str, nth: usize) -> Option<std::ops::Range<usize>> {
        self.text.match_indices(needle).nth(nth).map(|(i, _)| i..i)
    }
}

/// The deployment's files are relative to the study file.
fn resolve_deployment_paths(d: &mut crate::study::deployment::DeploymentSection, dir: &Path) {
    for path in [
        &mut d.tls_root_ca_file,
        &mut d.tls_router_certificate_file,
        &mut d.tls_router_private_key_file,
        &mut d.credentials_file,
    ]
    .into_iter()
    .flatten()
    {
        if path.is_relative() {
            *path = dir.join(&*path);
        }
    }
}

fn check_header(file: &StudyFile, here: &Locator<'_>) -> Result<(), StudyError> {
    let s = &file.study;
    if s.format_version != STUDY_FORMAT_VERSION {
        return Err(here.at(
            here.line_for("format_version", 0),
            format!("format_version {} (this build reads {STUDY_FORMAT_VERSION})", s.format_version),
        ));
    }
    if !valid_id(&s.id) {
        return Err(here.at(here.line_for("id", 0), format!("study id `{}` is not 1-64 of A-Z a-z 0-9 _ -", s.id)));
    }
    Ok(())
}

/// The built-in profiles, with the file's `profiles_file` replacing or adding to them by name.
fn profiles_for(
    file: &StudyFile,
    base_dir: Option<&Path>,
    here: &Locator<'_>,
) -> Result<Vec<SubjectProfile>, StudyError> {
    let mut profiles = builtin_profiles().map_err(|e| here.at(None, e.to_string()))?;
    if let Some(extra) = &file.profiles_file {
        let path = base_dir.map_or_else(|| extra.clone(), |d| d.join(extra));
        let loaded = load_profiles(&path).map_err(|e| here.at(here.line_for("profiles_file", 0), e.to_string()))?;
        profiles.retain(|p| !loaded.iter().any(|l| l.name == p.name));
        profiles.extend(loaded);
    }
    Ok(profiles)
}

/// One learner seed's copy of an agent in an orchestrated study ([`Study::orchestrated_agents`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SeededAgent {
    /// Its name on the wire and in checkpoints.
    pub name: String,
    /// The study's agent it is a copy of.
    pub agent: String,
    pub seed: u64,
}

fn seeded_agent_name(agent: &str, seed: u64) -> String {
    format!("{agent}-seed{seed}")
}

/// The session id of an orchestrated session's attempt: `<subject>-a<n>`, or with several
/// learner seeds `<subject>-seed<seed>-a<n>`.
pub fn session_attempt_id(subject: &str, learner_seed: Option<u64>, attempt: usize) -> String {
    match learner_seed {
        Some(seed) => format!("{subject}-seed{seed}-a{attempt}"),
        None => format!("{subject}-a{attempt}"),
    }
}

/// Every `[[subjects]]` entry with its profile found, its ids checked and its defaults filled.
fn resolve_subjects(
    file: &StudyFile,
    profiles: &[SubjectProfile],
    here: &Locator<'_>,
) -> Result<Vec<ResolvedSubject>, StudyError> {
    if file.subjects.is_empty() {
        return Err(here.at(None, "a study needs at least one [[subjects]] entry".into()));
    }
    let mut subjects: Vec<ResolvedSubject> = Vec::new();
    for (i, entry) in file.subjects.iter().enumerate() {
        let at_entry = here.line_for("[[subjects]]", i);
        let profile = profiles.iter().find(|p| p.name == entry.profile).ok_or_else(|| {
            let known: Vec<&str> = profiles.iter().map(|p| p.name.as_str()).collect();
            here.at(
                here.line_for(&format!("\"{}\"", entry.profile), 0).or(at_entry.clone()),
                format!("subject `{}`: unknown profile `{}` (known: {})", entry.id, entry.profile, known.join(", ")),
            )
        })?;
        let agent = entry.agent.clone().unwrap_or_else(|| entry.id.clone());
        let station = entry.station.clone().unwrap_or_else(|| format!("st-{}", entry.id));
        let pin = entry.worker.iter().map(|w| ("worker", w));
        for (what, id) in [("subject id", &entry.id), ("agent", &agent), ("station", &station)].into_iter().chain(pin) {
            if !valid_id(id) {
                return Err(here.at(at_entry.clone(), format!("{what} `{id}` is not 1-64 of A-Z a-z 0-9 _ -")));
            }
        }
        // With several learner seeds the orchestrator names each seed's agent and sessions.
        if let (true, Some(&seed)) = (file.learner.seeds.len() > 1, file.learner.seeds.iter().max()) {
            let attempts = file.orchestrator.max_attempts as usize;
            for (what, id) in [
                ("agent", seeded_agent_name(&agent, seed)),
                ("session", session_attempt_id(&entry.id, Some(seed), attempts)),
            ] {
                if !valid_id(&id) {
                    return Err(here.at(
                        at_entry.clone(),
                        format!("{what} `{id}` (learner seed {seed}) is not 1-64 of A-Z a-z 0-9 _ -: a shorter id"),
                    ));
                }
            }
        }
        if subjects.iter().any(|s| s.id == entry.id) {
            return Err(here.at(at_entry, format!("subject `{}` appears twice", entry.id)));
        }
        if subjects.iter().any(|s| s.station == station) {
            return Err(here.at(at_entry, format!("station `{station}` is given two subjects")));
        }
        let seed = entry.seed.unwrap_or_else(|| Rng::derived(file.study.seed, i as u64 + 1).next_u64());
        subjects.push(ResolvedSubject {
            id: entry.id.clone(),
            profile: profile.clone(),
            agent,
            station,
            seed,
            worker: entry.worker.clone(),
        });
    }
    Ok(subjects)
}

/// A station user bound to stations must be bound to stations of this study.
fn check_station_bindings(
    file: &StudyFile,
    subjects: &[ResolvedSubject],
    here: &Locator<'_>,
) -> Result<(), StudyError> {
    for (user, stations) in file.deployment.station_users.bound() {
        let at = here.line_for("station_users", 0);
        if stations.is_empty() {
            return Err(here.at(at, format!("[deployment] station_users: user `{user}` is bound to no station")));
        }
        let flies = |st: &String| subjects.iter().any(|s| &s.station == st || s.worker.as_ref() == Some(st));
        if let Some(unknown) = stations.iter().find(|st| !flies(st)) {
            return Err(here.at(
                here.line_for(&format!("\"{unknown}\""), 0).or(at),
                format!(
                    "[deployment] station_users: user `{user}` is bound to station `{unknown}`, which is no subject's station \
                     nor a worker a subject is pinned to"
                ),
            ));
        }
    }
    Ok(())
}

fn check_cross_subject_jobs(
    file: &StudyFile,
    subjects: &[ResolvedSubject],
    here: &Locator<'_>,
) -> Result<(), StudyError> {
    for (i, job) in file.cross_subject.iter().enumerate() {
        let at_job = here.line_for("[[cross_subject]]", i);
        for id in job.subjects.iter().flatten() {
            if !subjects.iter().any(|s| &s.id == id) {
                return Err(here.at(
                    here.line_for(&format!("\"{id}\""), 0).or(at_job.clone()),
                    format!("cross_subject job {}: no subject `{id}` in this study", i + 1),
                ));
            }
        }
        let n = job.subjects.as_ref().map_or(subjects.len(), Vec::len);
        if n < 2 {
            return Err(here.at(at_job, format!("cross_subject job {}: needs at least 2 subjects, has {n}", i + 1)));
        }
        match (job.kind, job.k) {
            (CrossSubjectKind::KFold, None) => {
                return Err(here.at(at_job, format!("cross_subject job {}: k_fold needs `k`", i + 1)));
            }
            (CrossSubjectKind::KFold, Some(k)) if k < 2 || k as usize > n => {
                return Err(here.at(
                    here.line_for("k =", i).or(at_job),
                    format!("cross_subject job {}: `k` = {k} must be 2..={n} (its subjects)", i + 1),
                ));
            }
            (kind, Some(_)) if kind != CrossSubjectKind::KFold => {
                return Err(here.at(at_job, format!("cross_subject job {}: `k` is for k_fold only", i + 1)));
            }
            _ => {}
        }
        if job.gradient_steps == Some(0) || job.evaluation_trials == Some(0) {
            return Err(here.at(at_job, format!("cross_subject job {}: counts must be at least 1", i + 1)));
        }
    }
    Ok(())
}

fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].bytes().filter(|b| *b == b'\n').count() + 1
}

/// The ranges serde cannot express; the field's name and what is wrong with it.
fn check_numbers(file: &StudyFile) -> Result<(), (&'static str, String)> {
    let p = &file.protocol;
    let positive_u = [
        ("training_trials", p.training_trials),
        ("decisions_per_trial", p.decisions_per_trial),
        ("evaluation_trial_steps", p.evaluation_trial_steps),
        ("decision_period_steps", p.decision_period_steps),
        ("gradient_steps_per_transition", file.learner.gradient_steps_per_transition),
        ("autopilot_rollout_steps", file.learner.autopilot_rollout_steps),
        ("batch_size", file.learner.batch_size),
        ("game_state_period_steps", file.station.game_state_period_steps),
        ("max_attempts", file.orchestrator.max_attempts),
    ];
    for (name, v) in positive_u {
        if v == 0 {
            return Err((name, "must be at least 1".into()));
        }
    }
    let positive_f = [
        ("steps_per_s", p.steps_per_s),
        ("face_rate_hz", file.station.face_rate_hz),
        ("stale_emotion_s", file.station.stale_emotion_s),
        ("lockstep_timeout_s", file.station.lockstep_timeout_s),
        ("register_timeout_s", file.station.register_timeout_s),
        ("clock_sync_period_s", file.station.clock_sync_period_s),
        ("resend_after_s", file.station.resend_after_s),
        ("resend_max_interval_s", file.station.resend_max_interval_s),
        ("final_ack_timeout_s", file.station.final_ack_timeout_s),
        ("checkpoint_period_s", file.learner.checkpoint_period_s),
        ("learning_rate", file.learner.learning_rate),
        ("reward_scale", file.learner.reward_scale),
        ("poll_period_s", file.orchestrator.poll_period_s),
        ("station_lost_after_s", file.orchestrator.station_lost_after_s),
    ];
    for (name, v) in positive_f {
        if !(v.is_finite() && v > 0.0) {
            return Err((name, format!("must be a positive number, not {v}")));
        }
    }
    let mut seeds = file.learner.seeds.clone();
    seeds.sort_unstable();
    if let Some(w) = seeds.windows(2).find(|w| w[0] == w[1]) {
        return Err(("seeds", format!("seed {} appears twice", w[0])));
    }
    if !(0.0..1.0).contains(&file.learner.gamma) {
        return Err(("gamma", format!("must be in [0, 1), not {}", file.learner.gamma)));
    }
    if file.learner.hidden.is_empty() || file.learner.hidden.iter().any(|h| *h <= 0 || *h > 4096) {
        return Err(("hidden", format!("must be 1-4096 units per layer, not {:?}", file.learner.hidden)));
    }
    if !(file.learner.initial_temperature.is_finite() && file.learner.initial_temperature > 0.0) {
        return Err((
            "initial_temperature",
            format!("must be a positive number, not {}", file.learner.initial_temperature),
        ));
    }
    if !(2..=32).contains(&file.learner.critics) {
        return Err(("critics", format!("must be 2-32, not {}", file.learner.critics)));
    }
    let pessimism = file.learner.deviation_pessimism;
    if !(pessimism.is_finite() && pessimism >= 0.0) {
        return Err(("deviation_pessimism", format!("must be 0 or more, not {pessimism}")));
    }
    if pessimism > 0.0 && (file.learner.action_space != ActionSpace::Binary || file.learner.critics < 3) {
        return Err((
            "deviation_pessimism",
            format!(
                "is {pessimism} (a compared learner inherits [learner]'s) and needs action_space = \"binary\" and at \
                 least 3 critics: set deviation_pessimism = 0 or choose both"
            ),
        ));
    }
    if !(file.learner.autopilot_step_price.is_finite() && file.learner.autopilot_step_price >= 0.0) {
        return Err(("autopilot_step_price", format!("must be 0 or more, not {}", file.learner.autopilot_step_price)));
    }
    if !(file.learner.potential_weight.is_finite() && file.learner.potential_weight >= 0.0) {
        return Err(("potential_weight", format!("must be 0 or more, not {}", file.learner.potential_weight)));
    }
    if file.learner.gate != Gate::None && !file.learner.learning_signal.needs_autopilot_window() {
        return Err((
            "gate",
            format!(
                "is \"{}\" and needs learning_signal = \"autopilot_rollout\" or \"autopilot_relative\" (the \
                 person's advantage over the autopilot it tests is what those signals pay), not \"{}\"",
                file.learner.gate.name(),
                file.learner.learning_signal.name()
            ),
        ));
    }
    if !(file.learner.gate_alpha > 0.0 && file.learner.gate_alpha < 0.5) {
        return Err(("gate_alpha", format!("must be in (0, 0.5), not {}", file.learner.gate_alpha)));
    }
    if file.learner.torch_threads < 1 {
        return Err(("torch_threads", "must be at least 1".into()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_study_resolves_with_six_subjects_and_personal_agents() {
        let study = Study::paper().expect("paper");
        assert_eq!(study.subjects.len(), 6);
        assert_eq!(study.agents().len(), 6);
        assert_eq!(study.file.protocol.decisions_per_trial, 120);
        assert_eq!(study.subjects[0].station, "st-s01");
        let again = Study::parse(&study.resolved_toml(), "resolved", None).expect("resolved file parses");
        assert_eq!(again.file, study.file);
        assert_eq!(again.subjects, study.subjects);
    }

    #[test]
    fn an_orchestrated_study_serves_each_agent_once_per_learner_seed() {
        let one = Study::parse("[study]\nid = \"x\"\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n", "x.toml", None)
            .expect("one seed");
        let names: Vec<String> = one.orchestrated_agents().into_iter().map(|a| a.name).collect();
        assert_eq!(names, ["a"], "one seed: the agent's own name, as before");
        let text = "[study]\nid = \"x\"\n[learner]\nseeds = [4, 7]\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n\
                    [[subjects]]\nid = \"b\"\nprofile = \"stoic\"\n";
        let two = Study::parse(text, "x.toml", None).expect("two seeds");
        let agents = two.orchestrated_agents();
        let names: Vec<&str> = agents.iter().map(|a| a.name.as_str()).collect();
        assert_eq!(names, ["a-seed4", "b-seed4", "a-seed7", "b-seed7"]);
        assert_eq!((agents[3].agent.as_str(), agents[3].seed), ("b", 7));
        assert_eq!(two.with_learner_seed(7).seeded_agent("a", 7), "a", "a one-seed run names agents plainly");
        let planned = crate::study_dir::state::SessionState::planned(&two, &two.subjects[0]);
        let ids: Vec<(String, String)> = planned.iter().map(|s| (s.agent.clone(), s.next_attempt_id())).collect();
        assert_eq!(ids, [("a-seed4".into(), "a-seed4-a1".into()), ("a-seed7".into(), "a-seed7-a1".into())]);
        let long = "s".repeat(60);
        let text = format!(
            "[study]\nid = \"x\"\n[learner]\nseeds = [1, 2]\n[[subjects]]\nid = \"{long}\"\nprofile = \"stoic\"\n"
        );
        let err = Study::parse(&text, "x.toml", None).expect_err("a seeded id past 64 characters");
        assert!(err.to_string().contains("x.toml:5") && err.to_string().contains("learner seed 2"), "{err}");
    }

    #[test]
    fn a_learner_seed_flies_its_own_session_only_when_the_protocol_says_so() {
        use crate::run::session::training_seed_block;
        let mut shared = Study::paper().expect("paper");
        shared.file.protocol.training_sessions = TrainingSessions::Shared;
        let block = |study: &Study, seed: u64| training_seed_block(&study.with_learner_seed(seed), &study.subjects[0]);
        assert_eq!(block(&shared, 1), block(&shared, 2), "shared: one session per subject");
        let mut own = shared.clone();
        own.file.protocol.training_sessions = TrainingSessions::PerLearnerSeed;
        assert_ne!(block(&own, 1), block(&own, 2), "per_learner_seed: a session per seed");
        assert_eq!(block(&own, 1), block(&own, 1));
        assert_ne!(training_seed_block(&own, &own.subjects[0]), training_seed_block(&own, &own.subjects[1]));
        let text = shared
            .resolved_toml()
            .replace("training_sessions = \"shared\"", "training_sessions = \"per_learner_seed\"");
        let parsed = Study::parse(&text, "own.toml", None).expect("per_learner_seed parses");
        assert_eq!(parsed.file.protocol.training_sessions, TrainingSessions::PerLearnerSeed);
    }

    #[test]
    fn compared_learners_change_only_the_fields_they_name() {
        let base = "[study]\nid = \"x\"\n\n[learner]\ngamma = 0.7\nseeds = [1, 2, 3]\n\n\
                    [learners.paper]\nlearning_signal = \"window_reward\"\nseeds = [4]\n\n\
                    [[subjects]]\nid = \"a\"\nprofile = \"expressive\"\n";
        let study = Study::parse(base, "ok.toml", None).expect("a study with a compared learner");
        assert_eq!(study.file.learner.learning_signal, LearningSignal::PotentialShaped);
        assert!(study.potential.is_some(), "the primary learner is shaped: the potential is loaded");
        let paper = study.with_learner("paper").expect("paper");
        assert_eq!(paper.file.learner.learning_signal, LearningSignal::WindowReward);
        assert_eq!(paper.file.learner.gamma, 0.7, "inherited from [learner]");
        assert_eq!(paper.learner_seeds(), vec![4]);
        assert!(paper.compared.is_empty() && study.with_learner("nobody").is_none());
        let again = Study::parse(&study.resolved_toml(), "resolved", None).expect("the resolved file parses");
        assert_eq!(again.compared, study.compared);

        let e = error(&base.replace("seeds = [4]", "gama = 0.9"));
        assert!(e.starts_with("bad.toml:8:") && e.contains("unknown field `gama`"), "{e}");
        let e = error(&base.replace("seeds = [4]", "gamma = 1.5"));
        assert!(e.starts_with("bad.toml:8:") && e.contains("[learners.paper] `gamma`"), "{e}");
        let e = error(&base.replace("[learners.paper]", "[learners.\"a b\"]"));
        assert!(e.contains("learner name `a b`"), "{e}");
    }

    #[test]
    fn a_shaped_learner_needs_a_potential_fitted_for_its_study() {
        let base = "[study]\nid = \"x\"\n\n[protocol]\nsteps_per_s = 20.0\n\n\
                    [[subjects]]\nid = \"a\"\nprofile = \"expressive\"\n";
        let e = error(base);
        assert!(e.contains("(20 steps/s, Fog, 50-step decisions) and none is built in"), "{e}");
        assert!(e.contains("fit-potential --steps-per-s 20"), "{e}");
        for rate in [10.0, 50.0] {
            let at = base.replace("20.0", &format!("{rate:.1}"));
            let study = Study::parse(&at, "ok.toml", None).expect("a built-in potential at this rate");
            assert_eq!(study.potential.as_ref().map(|p| p.fitted_for.steps_per_s), Some(rate));
        }
        let paper = base.replace("[[subjects]]", "[learner]\nlearning_signal = \"window_reward\"\n\n[[subjects]]");
        let study = Study::parse(&paper, "ok.toml", None).expect("the paper's learner needs no potential");
        assert!(study.potential.is_none());
        let e = error(
            &paper
                .replace("\"window_reward\"", "\"window_reward\"\npotential_file = \"/nope.json\"")
                .replace("learning_signal = \"window_reward\"", "learning_signal = \"potential_shaped\""),
        );
        assert!(e.contains("/nope.json") && e.contains("cannot read"), "{e}");
    }

    #[test]
    fn the_shipped_secure_example_resolves_its_files_beside_it() {
        let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../studies"));
        let study = Study::load(&dir.join("secure-example.toml")).expect("secure example");
        let d = &study.file.deployment;
        assert_eq!(d.tls_root_ca_file.as_deref(), Some(dir.join("secure/ca.pem").as_path()));
        assert_eq!(d.viewer_users, vec!["viewer".to_string()]);
        assert!(d.uses_tls());
    }

    #[test]
    fn a_subject_is_flown_at_its_station_its_pinned_worker_or_any_worker_when_unpinned() {
        let text = "[study]\nid = \"x\"\n[[subjects]]\nid = \"a\"\nprofile = \"expressive\"\n\
                    [[subjects]]\nid = \"b\"\nprofile = \"stoic\"\nworker = \"w1\"\n";
        let study = Study::parse(text, "ok.toml", None).expect("study");
        assert!(study.may_fly("st-a", "a") && study.may_fly("w9", "a"), "its station, or a worker");
        assert!(!study.may_fly("st-b", "a"), "another subject's station");
        assert!(study.may_fly("w1", "b") && study.may_fly("st-b", "b") && !study.may_fly("w2", "b"), "pinned");
        assert!(study.foreign_station("st-b", "a") && !study.foreign_station("st-a", "zz"), "unknown: the agent's");
    }

    #[test]
    fn station_users_bind_to_the_studys_stations_or_are_refused_by_line() {
        let base = "[study]\nid = \"x\"\n\n[[subjects]]\nid = \"a\"\nprofile = \"expressive\"\n\n[deployment]\n";
        let bound = Study::parse(&format!("{base}station_users = {{ lab-a = [\"st-a\"] }}\n"), "ok.toml", None)
            .expect("bound to its station");
        let users = &bound.file.deployment.station_users;
        assert_eq!(users.bound().map(|(u, s)| (u.as_str(), s.len())).collect::<Vec<_>>(), [("lab-a", 1)]);
        let listed = Study::parse(&format!("{base}station_users = [\"station\"]\n"), "ok.toml", None).expect("list");
        assert_eq!(listed.file.deployment.station_users.unbound(), ["station".to_string()]);
        let pinned = base.replace("profile = \"expressive\"\n", "profile = \"expressive\"\nworker = \"w1\"\n");
        let worker = Study::parse(&format!("{pinned}station_users = {{ lab-a = [\"w1\"] }}\n"), "ok.toml", None)
            .expect("bound to the worker its subject is pinned to");
        assert_eq!(crate::study::access::station_scopes(&worker).get("w1"), Some(&vec!["a".to_string()]));
        let e = error(&format!("{base}station_users = {{ lab-a = [\"st-zz\"] }}\n"));
        assert!(e.starts_with("bad.toml:9:") && e.contains("lab-a") && e.contains("st-zz"), "{e}");
    }

    fn error(text: &str) -> String {
        Study::parse(text, "bad.toml", None).expect_err("refused").to_string()
    }

    #[test]
    fn bad_files_are_refused_with_file_line_and_reason() {
        let base = "[study]\nid = \"x\"\n\n[[subjects]]\nid = \"a\"\nprofile = \"expressive\"\n";
        assert!(Study::parse(base, "ok.toml", None).is_ok());
        let e = error(&base.replace("\"expressive\"", "\"nobody\""));
        assert!(e.starts_with("bad.toml:6:") && e.contains("unknown profile `nobody`"), "{e}");
        let e = error(&format!("{base}\n[protocol]\ntraining_trials = -3\n"));
        assert!(e.starts_with("bad.toml:9:"), "{e}");
        let e = error(&format!("{base}\n[protocol]\ndecisions_per_trial = 0\n"));
        assert!(e.starts_with("bad.toml:9:") && e.contains("at least 1"), "{e}");
        let e = error(&format!("{base}\n[learner]\ngama = 0.9\n"));
        assert!(e.contains("unknown field `gama`"), "{e}");
        let e = error(&base.replace("id = \"x\"", "id = \"a/b\""));
        assert!(e.starts_with("bad.toml:2:") && e.contains("a/b"), "{e}");
        let jobs = format!(
            "{base}\n[[subjects]]\nid = \"b\"\nprofile = \"stoic\"\n\n[[cross_subject]]\nkind = \"leave_one_out\"\nsubjects = [\"a\", \"zz\"]\n"
        );
        let e = error(&jobs);
        assert!(e.starts_with("bad.toml:14:") && e.contains("no subject `zz`"), "{e}");
        let e = error(&jobs.replace("\"leave_one_out\"", "\"k_fold\"").replace(", \"zz\"", ", \"b\"]\nk = 5\n#"));
        assert!(e.contains("`k` = 5 must be 2..=2"), "{e}");
        let e = error(&format!("{base}\n[orchestrator]\nmax_attempts = -1\n"));
        assert!(e.starts_with("bad.toml:9:"), "{e}");
        let twice = format!("{base}\n[[subjects]]\nid = \"a\"\nprofile = \"stoic\"\n");
        assert!(error(&twice).contains("appears twice"), "{}", error(&twice));
        let gate = format!("{base}\n[learner]\ngate = \"face_predicts_advantage\"\n");
        let e = error(&gate);
        assert!(e.starts_with("bad.toml:9:") && e.contains("needs learning_signal = \"autopilot_rollout\""), "{e}");
        let gated = gate.replace("[learner]\n", "[learner]\nlearning_signal = \"autopilot_relative\"\n");
        assert!(Study::parse(&gated, "ok.toml", None).is_ok());
        let e = error(&format!("{gated}gate_alpha = 0.7\n"));
        assert!(e.contains("gate_alpha") && e.contains("(0, 0.5)"), "{e}");
        let e = error(&format!("{base}\n[learner]\npotential_weight = -0.5\n"));
        assert!(e.starts_with("bad.toml:9:") && e.contains("potential_weight") && e.contains("-0.5"), "{e}");
        let weighed = Study::parse(&format!("{base}\n[learner]\npotential_weight = 0.5\n"), "ok.toml", None);
        assert_eq!(weighed.expect("a weight").file.learner.signal_settings().potential_weight, 0.5);
    }
}
