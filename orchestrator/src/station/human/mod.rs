//! The human station: a person at the keyboard and a camera on their face, in place of the
//! synthetic pilot and face. The session logic is the synthetic station's (`session.rs`); this
//! is its front end ([`HumanFrontEnd`]): the game window with its heads-up display and screens
//! (start, countdown, pause during offline updates, the experimenter's pause and abort), the
//! keyboard as the trial's operator, the camera's thread feeding the station's emotion key, and
//! the opt-in face record of Fig. 4. `blendlab play` ([`play`]) is the same window with no
//! learner, for practice.

pub mod camera;
pub mod face_record;

pub mod window;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use blendlab_env::Outcome;
use blendlab_perception::source::{CameraSettings, SourceSpec};
use serde::Serialize;

use self::camera::{CameraThread, PerceiverFactory};
use self::face_record::FaceRecorder;
use self::window::{GameWindow, Hud, Screen, ScreenshotPlan, WindowStats};
use blendlab_core::run::session::{FrontEnd, StationError, StepView};
use blendlab_core::subjects::keyboard::{KeyboardPilot, Keys};
use blendlab_core::subjects::trial::{BlendingTrial, Operator};
use blendlab_core::wire::protocol::DecisionBody;

/// How a human station (or `play`) runs. Defaults: `blendlab station --help`.
#[derive(Debug, Clone)]
pub struct HumanOptions {
    pub source: Option<SourceSpec>,
    pub camera: CameraSettings,
    /// The camera's thumbnail, face box and probabilities in a corner, for the experimenter.
    pub show_camera: bool,
    /// Opt-in: face crops and decisions kept here (`<dir>/<subject>/<session>/`).
    pub face_record_dir: Option<PathBuf>,
    pub screenshots: Option<ScreenshotPlan>,
    /// Start without waiting for Space (kiosk runs, tests).
    pub auto_start: bool,
    pub countdown_s: u32,
}

/// Frame times as the window saw them.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FrameTimes {
    pub n: usize,
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub p999_ms: f64,
    pub max_ms: f64,
    /// Frames by interval: `[upper bound ms, count]`, the last bucket unbounded.
    pub histogram: Vec<(f64, usize)>,
}

impl FrameTimes {
    pub fn of(samples_ms: &[f64]) -> Self {
        use blendlab_core::wire::latency::{nearest_rank, sorted_finite};
        let sorted = sorted_finite(samples_ms);
        if sorted.is_empty() {
            return Self::default();
        }
        let rank = |q: f64| nearest_rank(&sorted, q);
        let bounds = [15.0, 18.0, 19.0, 20.0, 21.0, 22.0, 25.0, 30.0, 40.0, f64::INFINITY];
        let histogram = bounds
            .iter()
            .enumerate()
            .map(|(i, &hi)| {
                let lo = if i == 0 { f64::NEG_INFINITY } else { bounds[i - 1] };
                (hi, sorted.iter().filter(|v| **v > lo && **v <= hi).count())
            })
            .collect();
        Self {
            n: sorted.len(),
            mean_ms: sorted.iter().sum::<f64>() / sorted.len() as f64,
            p50_ms: rank(0.5),
            p90_ms: rank(0.9),
            p99_ms: rank(0.99),
            p999_ms: rank(0.999),
            max_ms: sorted[sorted.len() - 1],
            histogram,
        }
    }
}

/// What the front end saw of the person, for the station's report.
#[derive(Debug, Clone, Default, Serialize)]
pub struct HumanReport {
    pub window: WindowStats,
    /// Between frames put on screen (what the person sees).
    pub frame_times: FrameTimes,
    /// Between game steps handed to the window (the game's own pacing, before the window).
    pub step_times: FrameTimes,
    /// Steps the person flew, by the action their keys gave: noop, left engine, main engine,
    /// right engine.
    pub human_steps_by_action: [u64; 4],
    pub autopilot_steps: u64,
    /// Mean change of the lander's vertical speed (normalised observation units) per step the
    /// person flew, with the main engine and with no engine: the keys' effect on the game.
    pub vy_change_main_engine: Option<f64>,
    pub vy_change_no_engine: Option<f64>,
    pub landings: u64,
    pub crashes: u64,
    pub camera_frames: u64,
    pub camera_faces: u64,
    pub emotion_samples_published: u64,
    pub camera_error: Option<String>,
    pub face_records: u64,
    pub face_record_dir: Option<String>,
    pub paused_s: f64,
}

/// The human station's front end.
pub struct HumanFrontEnd {
    subject: String,
    keys: Arc<Keys>,
    window: Option<GameWindow>,
    camera: Option<CameraThread>,
    recorder: Option<FaceRecorder>,
    options: HumanOptions,
    frame: blendlab_env::Frame,
    started: bool,
    report: HumanReport,
    vy: Option<f32>,
    vy_sums: [(f64, u64); 2],
    /// Set by `study forget`: no more face records of this session.
    pub recording_stopped: Arc<std::sync::atomic::AtomicBool>,
    last_step: Option<Instant>,
    step_intervals_ms: Vec<f64>,
}

impl std::fmt::Debug for HumanFrontEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HumanFrontEnd").field("subject", &self.subject).finish_non_exhaustive()
    }
}

impl HumanFrontEnd {
    /// Opens the window and starts the camera (publishing with `publisher`, when given).
    pub fn start(
        subject: &str,
        session: &str,
        options: HumanOptions,
        perceiver: Option<PerceiverFactory>,
        publisher: Option<crate::station::emotion_slot::EmotionPublisher>,
    ) -> Result<Self, StationError> {
        let fail = |m: String| StationError::Game { station: subject.into(), message: m };
        let keys = Arc::new(Keys::default());
        let window = GameWindow::open(&format!("blendlab - {subject}"), keys.clone(), options.screenshots.clone())
            .map_err(|e| fail(e.to_string()))?;
        let camera = match (&options.source, perceiver) {
            (Some(spec), Some(perceiver)) => {
                let corner = options.show_camera.then(|| window.corner_handle());
                Some(CameraThread::start(spec.clone(), options.camera, perceiver, publisher, corner).map_err(fail)?)
            }
            _ => None,
        };
        let recorder = match &options.face_record_dir {
            Some(dir) => Some(FaceRecorder::open(dir, subject, session).map_err(|e| fail(e.to_string()))?),
            None => None,
        };
        Ok(Self {
            subject: subject.into(),
            keys,
            window: Some(window),
            camera,
            recorder,
            options,
            frame: blendlab_env::Frame::new(blendlab_env::render::WIDTH_PX, blendlab_env::render::HEIGHT_PX),
            started: false,
            report: HumanReport::default(),
            vy: None,
            vy_sums: [(0.0, 0); 2],
            recording_stopped: Arc::default(),
            last_step: None,
            step_intervals_ms: Vec::new(),
        })
    }

    fn show(&mut self, screen: Screen) {
        if let Some(w) = &mut self.window {
            w.show(screen);
        }
    }

    fn text(&mut self, title: &str, lines: &[&str]) {
        self.show(Screen::Text { title: title.into(), lines: lines.iter().map(|l| (*l).to_string()).collect() });
    }

    fn aborted(&self) -> Result<(), StationError> {
        if self.keys.abort.load(Ordering::Relaxed) {
            return Err(StationError::Aborted {
                station: self.subject.clone(),
                reason: "Escape pressed or the window closed".into(),
            });
        }
        Ok(())
    }

    /// Waits `duration`, keeping an eye on the abort key.
    fn wait(&self, duration: Duration) -> Result<(), StationError> {
        let until = Instant::now() + duration;
        while Instant::now() < until {
            self.aborted()?;
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(())
    }

    /// Closes the window and stops the camera; what they saw.
    pub fn finish(mut self) -> HumanReport {
        let mut report = std::mem::take(&mut self.report);
        if let Some(window) = self.window.take()
            && let Ok(stats) = window.close()
        {
            report.frame_times = FrameTimes::of(&stats.frame_intervals_ms);
            report.window = stats;
        }
        if let Some(camera) = self.camera.take() {
            let s = &camera.shared;
            report.camera_frames = s.frames.load(Ordering::Relaxed);
            report.camera_faces = s.faces.load(Ordering::Relaxed);
            report.emotion_samples_published = s.published.load(Ordering::Relaxed);
            report.camera_error = s.failed.lock().ok().and_then(|f| f.clone());
        }
        report.step_times = FrameTimes::of(&self.step_intervals_ms);
        let mean = |(sum, n): (f64, u64)| (n > 0).then(|| sum / n as f64);
        report.vy_change_main_engine = mean(self.vy_sums[0]);
        report.vy_change_no_engine = mean(self.vy_sums[1]);
        if let Some(r) = &self.recorder {
            report.face_records = r.recorded;
            report.face_record_dir = Some(r.dir().display().to_string());
        }
        report
    }
}

impl FrontEnd for HumanFrontEnd {
    fn operator(&mut self) -> Option<Operator> {
        Some(Operator::Human(Box::new(KeyboardPilot { keys: self.keys.clone() })))
    }

    fn before_trial(&mut self, phase: &'static str, stage: u32, trial: u32) -> Result<(), StationError> {
        if !self.started {
            let who = format!("Participant {}", self.subject);
            self.text(
                &who,
                &[
                    "Fly the lander with the arrow keys:",
                    "  Up: main engine    Left / Right: side engines",
                    "Land between the flags, as softly as you can.",
                    "Fog will sometimes hide the lander. An assistant may",
                    "take over for a while; just keep flying when it hands back.",
                    "",
                    "Press SPACE to start.",
                ],
            );
            while !self.options.auto_start && !self.keys.take_start() {
                self.aborted()?;
                std::thread::sleep(Duration::from_millis(20));
            }
            self.started = true;
        }
        let title = match phase {
            "training" => format!("Trial {}", trial + 1),
            _ => format!("Test flight {} (after trial {})", trial + 1, stage + 1),
        };
        for n in (1..=self.options.countdown_s).rev() {
            self.text(&title, &[&format!("Starting in {n}...")]);
            self.wait(Duration::from_secs(1))?;
        }
        self.vy = None;
        self.last_step = None;
        Ok(())
    }

    fn after_step(&mut self, trial: &BlendingTrial, view: &StepView) -> Result<(), StationError> {
        self.aborted()?;
        let obs = trial.lander_obs();
        match view.outcome {
            Some(Outcome::Landed) => self.report.landings += 1,
            Some(Outcome::Crash | Outcome::OutOfBounds) => self.report.crashes += 1,
            _ => {}
        }
        if view.autopilot_flies {
            self.report.autopilot_steps += 1;
        } else {
            let action = self.keys.last_action();
            self.report.human_steps_by_action[action as usize] += 1;
            // A landing or crash restarts the lander: that step's change is not the keys'.
            if let (Some(before), None) = (self.vy, view.outcome) {
                let slot = match action {
                    2 => Some(0),
                    0 => Some(1),
                    _ => None,
                };
                if let Some(i) = slot {
                    self.vy_sums[i].0 += f64::from(obs[3] - before);
                    self.vy_sums[i].1 += 1;
                }
            }
        }
        self.vy = Some(obs[3]);
        trial.render_into(&mut self.frame);
        let hud = Hud {
            subject: self.subject.clone(),
            phase: view.phase.to_string(),
            autopilot_flies: view.autopilot_flies,
            seconds_left: view.trial_steps.saturating_sub(view.game_step) as f64 / view.steps_per_s,
            landings: self.report.landings,
            crashes: self.report.crashes,
            stale_emotion: view.stale_emotion,
        };
        let rgb = self.frame.rgb.clone();
        self.show(Screen::Game { rgb, fogged: trial.fogged(), hud });
        let now = Instant::now();
        if let Some(before) = self.last_step.replace(now)
            && self.step_intervals_ms.len() < 200_000
        {
            self.step_intervals_ms.push((now - before).as_secs_f64() * 1e3);
        }
        if self.keys.paused.load(Ordering::Relaxed) {
            let paused = Instant::now();
            self.text("Paused", &["The experimenter paused the session.", "P resumes, Escape ends it."]);
            while self.keys.paused.load(Ordering::Relaxed) {
                self.aborted()?;
                std::thread::sleep(Duration::from_millis(20));
            }
            self.report.paused_s += paused.elapsed().as_secs_f64();
            self.last_step = None;
        }
        Ok(())
    }

    fn decided(&mut self, decision: &DecisionBody, disturbed: bool) {
        if self.recording_stopped.load(Ordering::Relaxed) {
            return;
        }
        let face = self.camera.as_ref().and_then(CameraThread::newest_face);
        if let Some(recorder) = &mut self.recorder
            && let Err(e) = recorder.record(decision, disturbed, face.as_ref(), blendlab_core::wire::time::unix_now_s())
        {
            tracing::warn!("{e}");
        }
    }

    fn state(&mut self, state: &str) {
        match state {
            "registering" => self.text("Connecting to the study...", &["The session starts in a moment."]),
            "offline_wait" => {
                self.text("Short break", &["The assistant is learning from your flight.", "Please wait."])
            }
            "done" => self.text("Session complete", &["Thank you!"]),
            _ => {}
        }
    }
}

/// How `play` runs.
#[derive(Debug, Clone)]
pub struct PlayOptions {
    pub duration_s: f64,
    pub steps_per_s: f64,
    pub seed: u64,
    /// Fog on during these `[start, end)` seconds; `None`: the study's default schedule.
    pub fog_intervals_s: Option<Vec<(f64, f64)>>,
}

/// A practice session: one trial of `duration_s`, the person flying throughout, no learner.
pub fn play(
    options: &PlayOptions,
    human: HumanOptions,
    perceiver: Option<PerceiverFactory>,
) -> Result<HumanReport, StationError> {
    use blendlab_env::{DisturbanceConfig, DisturbanceKind, ScheduleConfig};
    let fail = |m: String| StationError::Game { station: "play".into(), message: m };
    let profile = blendlab_core::subjects::builtin_profiles().map_err(|e| fail(e.to_string()))?.remove(0);
    let disturbance = match &options.fog_intervals_s {
        Some(intervals) => DisturbanceConfig {
            kind: DisturbanceKind::Fog,
            schedule: ScheduleConfig::Intervals {
                intervals_steps: intervals
                    .iter()
                    .map(|(a, b)| [(a * options.steps_per_s) as u64, (b * options.steps_per_s) as u64])
                    .collect(),
            },
            seed: options.seed,
            ..DisturbanceConfig::default()
        },
        None => {
            blendlab_core::subjects::trial::default_disturbance(DisturbanceKind::Fog, options.steps_per_s, options.seed)
        }
    };
    let mut front = HumanFrontEnd::start("practice", "play", human, perceiver, None)?;
    let operator = front.operator().ok_or_else(|| fail("no operator".into()))?;
    let mut trial =
        BlendingTrial::with_operator(&profile, disturbance, operator, options.steps_per_s, 3.0, options.seed)
            .map_err(|e| fail(e.to_string()))?;
    let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).map_err(|e| fail(e.to_string()))?;
    let steps = (options.duration_s * options.steps_per_s).round() as u64;
    let outcome = (|| {
        front.before_trial("training", 0, 0)?;
        let mut pacer = blendlab_core::run::session::Pacer::real_time(options.steps_per_s);
        for _ in 0..steps {
            let step = trial.step(false, &autopilot).map_err(|e| fail(e.to_string()))?;
            let view = StepView {
                phase: "flight",
                stage: 0,
                autopilot_flies: false,
                stale_emotion: false,
                disturbed: trial.disturbed(),
                game_step: trial.game_step(),
                trial_steps: steps,
                steps_per_s: options.steps_per_s,
                outcome: step.outcome,
            };
            front.after_step(&trial, &view)?;
            pacer.tick();
        }
        front.state("done");
        Ok(())
    })();
    let report = front.finish();
    outcome.map(|()| report)
}

/// A person's session of `study` as `subject`: the camera publishes on the station's emotion
/// key (the session reads it there, as from a perception process), the keys fly, the window
/// shows it. Transitions go through the station's durable outbox in `outbox_dir`.
#[allow(clippy::too_many_arguments)]
pub fn run_human_session(
    session: &zenoh::Session,
    study: &blendlab_core::study::Study,
    subject: &blendlab_core::study::ResolvedSubject,
    session_id: &str,
    options: HumanOptions,
    perceiver: PerceiverFactory,
    outbox_dir: Option<PathBuf>,
    metrics: Option<Arc<crate::telemetry::Metrics>>,
) -> Result<(blendlab_core::wire::record::SessionResult, HumanReport), StationError> {
    let fail = |m: String| StationError::Link { station: subject.station.clone(), message: m };
    if options.source.is_none() {
        return Err(fail("a human station needs a camera (--source camera:N, video:FILE or images:DIR)".into()));
    }
    let study = HumanWorker::study(study);
    let outbox = super::link::open_outbox(session, &study, &subject.station, outbox_dir)?;
    let mut link =
        super::link::ZenohStationLink::open_with_outbox(session, &study, subject, session_id, metrics, outbox)?;
    let autopilot = blendlab_agents::autopilot::builtin_policy(tch::Device::Cpu).map_err(|e| fail(e.to_string()))?;
    let face_root = options.face_record_dir.clone();
    let mut front = session_front_end(session, &study, subject, session_id, options, perceiver)?;
    let _forget = serve_forget(session, &study, &subject.station, face_root, front.recording_stopped.clone())
        .map_err(|e| fail(e.to_string()))?;
    let result = blendlab_core::run::session::run_session_with(
        &study,
        subject,
        &autopilot,
        &mut link,
        0,
        &mut |_| {},
        &mut front,
    );
    if let Err(e) = &result {
        blendlab_core::run::session::end_failed_session(&mut link, &study, subject, e);
    }
    let report = front.finish();
    result.map(|r| (r, report))
}

/// The station's answer to `study forget`: the subject's face records on this machine go (and
/// recording stops, if it is the subject flying now).
fn serve_forget(
    session: &zenoh::Session,
    study: &blendlab_core::study::Study,
    station: &str,
    face_root: Option<PathBuf>,
    recording_stopped: Arc<std::sync::atomic::AtomicBool>,
) -> Result<zenoh::query::Queryable<()>, zenoh::Error> {
    use zenoh::Wait as _;
    let keys = blendlab_core::wire::protocol::StudyKeys::new(study.id()).map_err(|e| e.to_string())?;
    let (study_id, machine) = (study.id().to_string(), format!("station/{station}"));
    session
        .declare_queryable(keys.forget())
        .callback(move |query| {
            let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let answer = blendlab_core::wire::protocol::ForgetRequest::decode(&study_id, &bytes).and_then(|request| {
                recording_stopped.store(true, Ordering::Relaxed);
                let files = match &face_root {
                    Some(root) => face_record::forget(root, &request.subject).map_err(|e| e.to_string())?,
                    None => 0,
                };
                Ok(blendlab_core::wire::protocol::ForgetReply {
                    protocol_version: blendlab_core::wire::protocol::PROTOCOL_VERSION,
                    study: study_id.clone(),
                    machine: machine.clone(),
                    subject: request.subject,
                    files_removed: files,
                    ..blendlab_core::wire::protocol::ForgetReply::default()
                })
            });
            let _ = match answer {
                Ok(reply) => {
                    query.reply(query.key_expr().clone(), serde_json::to_vec(&reply).unwrap_or_default()).wait()
                }
                Err(reason) => query.reply_err(reason).wait(),
            };
        })
        .wait()
}

/// A human station as an orchestrator's worker (`station --human --worker ID`): each session it
/// is given opens the window for that subject, with a camera of its own.
pub struct HumanWorker {
    pub options: HumanOptions,
    /// A fresh perception pipeline for each session's camera thread.
    pub perceiver: Box<dyn Fn() -> PerceiverFactory + Send + Sync>,
}

impl std::fmt::Debug for HumanWorker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HumanWorker").field("options", &self.options).finish_non_exhaustive()
    }
}

impl HumanWorker {
    /// The study as a human station flies it: the person's face comes from the camera,
    /// whatever the study's other stations use.
    pub fn study(study: &blendlab_core::study::Study) -> blendlab_core::study::Study {
        let mut study = study.clone();
        study.file.station.emotion_source = blendlab_core::study::EmotionSource::External;
        study
    }

    /// The front end of `subject`'s session `session_id`, flown at `station`.
    pub fn front_end(
        &self,
        session: &zenoh::Session,
        study: &blendlab_core::study::Study,
        subject: &blendlab_core::study::ResolvedSubject,
        session_id: &str,
    ) -> Result<HumanFrontEnd, StationError> {
        session_front_end(session, study, subject, session_id, self.options.clone(), (self.perceiver)())
    }
}

/// The window, keys and camera of `subject`'s session, the camera publishing on the station's
/// emotion key.
fn session_front_end(
    session: &zenoh::Session,
    study: &blendlab_core::study::Study,
    subject: &blendlab_core::study::ResolvedSubject,
    session_id: &str,
    options: HumanOptions,
    perceiver: PerceiverFactory,
) -> Result<HumanFrontEnd, StationError> {
    let publisher = crate::station::emotion_slot::EmotionPublisher::new(
        session,
        study.id(),
        &subject.station,
        &subject.id,
        session_id,
    )
    .map_err(|e| StationError::Link { station: subject.station.clone(), message: e.to_string() })?;
    HumanFrontEnd::start(&subject.id, session_id, options, Some(perceiver), Some(publisher))
}
