//! The Rerun bridge: subscribes to a study's key-space and logs every signal to a recording
//! (an `.rrd` file, and a live viewer when given one), with a blueprint generated from the study.
//!
//! Entities, by study / subject / station:
//! - `<study>/<subject>/<station>/emotion` (seven time series, named by class) and
//!   `.../emotion/bars` (bar chart of the newest sample, once per second of samples);
//! - `.../action` (the blending action), `.../human_in_control` (1 human, 0 autopilot) and
//!   `.../disturbed` (the true disturbance, 0/1) on every change and every tenth state,
//!   `.../lander` (position) and
//!   `.../lander/trajectory` (the last 100 positions), `.../window_reward` (reward per
//!   decision window), `.../trial_reward`, `.../events` (landings, crashes, state changes);
//! - `<study>/learner/<agent>/{critic_loss, actor_loss, alpha, replay_size, policy_version,
//!   updates_per_s, transitions}`;
//! - `<study>/progress` (every station's state changes).
//!
//! Timelines: `time` (the sender's clock from each message), `game_step` (game state) and
//! `decision` (decisions and transitions).

use std::collections::HashMap;
use std::path::Path;
use std::sync::mpsc::{Receiver, sync_channel};

use zenoh::Wait as _;

use blendlab_core::keyspace::Stream;
use blendlab_core::protocol::{
    self, DecisionBody, EmotionBody, Envelope, GameStateBody, LearnerStatusBody, StationStatusBody, StudyKeys,
    TransitionBody, limits,
};
use blendlab_core::study::Study;

#[derive(Debug, thiserror::Error)]
pub enum VizError {
    #[error("rerun: {0}")]
    Rerun(#[from] rerun::RecordingStreamError),
    #[error("rerun: {0}")]
    File(#[from] rerun::sink::FileSinkError),
    #[error("rerun viewer at {url}: {message}")]
    Viewer { url: String, message: String },
    #[error("viz: subscribing to {key}: {message}")]
    Subscribe { key: String, message: String },
}

const TRAJECTORY_POINTS: usize = 100;
/// The bar chart shows the newest sample; once per this many samples is live enough.
const EMOTION_BAR_EVERY: u64 = 3;

/// Logs a study while it lives; flushes the recording when dropped.
pub struct VizBridge {
    rec: rerun::RecordingStream,
    subscriber: Option<zenoh::pubsub::Subscriber<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl std::fmt::Debug for VizBridge {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VizBridge").finish_non_exhaustive()
    }
}

impl VizBridge {
    /// Starts logging `study`'s key-space on `session` into `rrd` and, with `viewer`
    /// (`rerun+http://127.0.0.1:9876/proxy`), to a live viewer too.
    pub fn start(session: &zenoh::Session, study: &Study, rrd: &Path, viewer: Option<&str>) -> Result<Self, VizError> {
        let builder = rerun::RecordingStreamBuilder::new("blendlab").recording_name(study.id());
        let rec = match viewer {
            None => builder.save(rrd)?,
            Some(url) => {
                let grpc = rerun::sink::GrpcSink::new(
                    url.parse().map_err(|e| VizError::Viewer { url: url.into(), message: format!("{e}") })?,
                );
                builder.set_sinks((rerun::sink::FileSink::new(rrd)?, grpc))?
            }
        };
        blueprint(study).send(&rec, rerun::blueprint::BlueprintActivation { make_active: true, make_default: true })?;
        let keys = StudyKeys::new(study.id())
            .map_err(|e| VizError::Subscribe { key: study.id().into(), message: e.to_string() })?;
        let (tx, rx) = sync_channel::<(String, Vec<u8>, Option<f64>)>(1 << 16);
        let key = keys.everything();
        let subscriber = session
            .declare_subscriber(&key)
            .callback(move |sample| {
                let hlc_s = sample
                    .timestamp()
                    .map(|t| t.get_time().to_system_time())
                    .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                    .map(|d| d.as_secs_f64());
                let _ = tx.send((sample.key_expr().to_string(), sample.payload().to_bytes().into_owned(), hlc_s));
            })
            .wait()
            .map_err(|e| VizError::Subscribe { key: key.clone(), message: e.to_string() })?;
        let logger =
            Logger { rec: rec.clone(), study: study.id().into(), stations: HashMap::new(), learners: HashMap::new() };
        let thread = std::thread::Builder::new()
            .name("viz".into())
            .spawn(move || logger.run(rx))
            .map_err(|e| VizError::Subscribe { key: "viz thread".into(), message: e.to_string() })?;
        Ok(Self { rec, subscriber: Some(subscriber), thread: Some(thread) })
    }

    /// Stops logging and writes everything out.
    pub fn finish(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        // Undeclaring the subscriber drops its callback and with it the channel's sender, which
        // ends the logging thread once it has logged what was queued.
        if let Some(subscriber) = self.subscriber.take() {
            let _ = subscriber.undeclare().wait();
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        let _ = self.rec.flush_blocking();
    }
}

impl Drop for VizBridge {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The viewer's layout: a tab per subject (emotions, the lander, control and disturbance,
/// events), one for the learner's agents and one for the study's progress.
pub fn blueprint(study: &Study) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{BarChartView, ContainerLike, Grid, Spatial2DView, Tabs, TextLogView, TimeSeriesView};
    let mut tabs: Vec<ContainerLike> = Vec::new();
    for s in &study.subjects {
        let root = format!("{}/{}/{}", study.id(), s.id, s.station);
        let views: Vec<ContainerLike> = vec![
            TimeSeriesView::new("emotion").with_origin(format!("{root}/emotion")).into(),
            BarChartView::new("newest sample").with_origin(format!("{root}/emotion/bars")).into(),
            Spatial2DView::new("lander").with_origin(format!("{root}/lander")).into(),
            TimeSeriesView::new("control and disturbance")
                .with_origin(root.clone())
                .with_contents([
                    format!("+ {root}/action"),
                    format!("+ {root}/human_in_control"),
                    format!("+ {root}/disturbed"),
                ])
                .into(),
            TimeSeriesView::new("rewards")
                .with_origin(root.clone())
                .with_contents([format!("+ {root}/window_reward"), format!("+ {root}/trial_reward")])
                .into(),
            TextLogView::new("events").with_origin(format!("{root}/events")).into(),
        ];
        tabs.push(Grid::new(views).with_name(format!("{} ({})", s.id, s.profile.name)).into());
    }
    tabs.push(TimeSeriesView::new("learner").with_origin(format!("{}/learner", study.id())).into());
    tabs.push(TextLogView::new("progress").with_origin(format!("{}/progress", study.id())).into());
    // The selection panel (per-entity details) starts collapsed: the views are what a
    // researcher watching a study wants first.
    rerun::blueprint::Blueprint::new(Tabs::new(tabs)).with_selection_panel(
        rerun::blueprint::SelectionPanel::new().with_state(rerun::blueprint::components::PanelState::Collapsed),
    )
}

#[derive(Default)]
struct StationTrace {
    trajectory: std::collections::VecDeque<[f32; 2]>,
    states: u64,
    emotion_samples: u64,
    last_state: String,
    /// (disturbed, human in control) as last logged.
    control: Option<(bool, bool)>,
}

struct Logger {
    rec: rerun::RecordingStream,
    study: String,
    stations: HashMap<String, StationTrace>,
    /// Per agent: (time, gradient steps) of its last status, for updates per second.
    learners: HashMap<String, (f64, u64)>,
}

impl Logger {
    fn run(mut self, inbox: Receiver<(String, Vec<u8>, Option<f64>)>) {
        while let Ok((key, bytes, hlc_s)) = inbox.recv() {
            if let Err(e) = self.log(&key, &bytes, hlc_s) {
                tracing::warn!("viz: {key}: {e}");
            }
        }
    }

    fn trace(&mut self, root: &str) -> &mut StationTrace {
        self.stations.entry(root.to_string()).or_default()
    }

    fn at<T>(&self, envelope: &Envelope<T>) -> String {
        format!("{}/{}/{}", self.study, envelope.subject, envelope.station)
    }

    fn scalar(&self, path: String, value: f64) -> Result<(), rerun::RecordingStreamError> {
        self.rec.log(path, &rerun::Scalars::single(value))
    }

    fn log(&mut self, key: &str, bytes: &[u8], hlc_s: Option<f64>) -> Result<(), rerun::RecordingStreamError> {
        let study = self.study.clone();
        let Some(parsed) = StudyKeys::new(&study).ok().and_then(|keys| keys.parse(key).map(|k| k.stream)) else {
            return Ok(());
        };
        match parsed {
            Stream::Emotion => self.log_emotion(&study, bytes),
            Stream::GameState => self.log_game_state(&study, bytes),
            Stream::Decision => self.log_decision(&study, bytes),
            Stream::Transition => self.log_transition(&study, bytes),
            Stream::StationStatus => self.log_station_status(&study, bytes),
            Stream::LearnerStatus => self.log_learner_status(&study, bytes, hlc_s),
            _ => Ok(()),
        }
    }

    fn log_emotion(&mut self, study: &str, bytes: &[u8]) -> Result<(), rerun::RecordingStreamError> {
        let Ok(e) = protocol::decode::<EmotionBody>(study, bytes, limits::EMOTION) else { return Ok(()) };
        self.rec.set_timestamp_secs_since_epoch("time", e.t_unix_s);
        let root = self.at(&e);
        if let Some(probs) = &e.body.probs {
            let values: Vec<f64> = blendlab_perception::emotion::EMOTION_CLASSES
                .iter()
                .map(|class| f64::from(probs.get(*class).copied().unwrap_or(0.0)))
                .collect();
            let trace = self.trace(&root);
            let first = trace.emotion_samples == 0;
            trace.emotion_samples += 1;
            let bars_due = trace.emotion_samples % EMOTION_BAR_EVERY == 1;
            if first {
                let names = blendlab_perception::emotion::EMOTION_CLASSES;
                self.rec.log_static(format!("{root}/emotion"), &rerun::SeriesLines::new().with_names(names))?;
            }
            self.rec.log(format!("{root}/emotion"), &rerun::Scalars::new(values.clone()))?;
            if bars_due {
                self.rec.log(format!("{root}/emotion/bars"), &rerun::BarChart::new(values))?;
            }
        }
        Ok(())
    }

    fn log_game_state(&mut self, study: &str, bytes: &[u8]) -> Result<(), rerun::RecordingStreamError> {
        let Ok(g) = protocol::decode::<GameStateBody>(study, bytes, limits::GAME_STATE) else { return Ok(()) };
        self.rec.set_timestamp_secs_since_epoch("time", g.t_unix_s);
        self.rec.set_time_sequence("game_step", g.body.game_step as i64);
        let root = self.at(&g);
        let (x, y) = (g.body.lander.first().copied().unwrap_or(0.0), g.body.lander.get(1).copied().unwrap_or(0.0));
        self.rec.log(format!("{root}/lander"), &rerun::Points2D::new([(x, -y)]).with_radii([0.02]))?;
        let human = g.body.controller == "human";
        let trace = self.trace(&root);
        trace.trajectory.push_back([x, -y]);
        if trace.trajectory.len() > TRAJECTORY_POINTS {
            trace.trajectory.pop_front();
        }
        trace.states += 1;
        let tenth = trace.states.is_multiple_of(10);
        let changed = trace.control != Some((g.body.disturbed, human));
        trace.control = Some((g.body.disturbed, human));
        let strip: Option<Vec<[f32; 2]>> = tenth.then(|| trace.trajectory.iter().copied().collect());
        if let Some(strip) = strip {
            self.rec.log(format!("{root}/lander/trajectory"), &rerun::LineStrips2D::new([strip]))?;
            self.scalar(format!("{root}/trial_reward"), g.body.trial_reward)?;
        }
        if changed || tenth {
            self.scalar(format!("{root}/disturbed"), f64::from(u8::from(g.body.disturbed)))?;
            self.scalar(format!("{root}/human_in_control"), f64::from(u8::from(human)))?;
        }
        if let Some(outcome) = &g.body.outcome {
            let level = if outcome == "landed" { rerun::TextLogLevel::INFO } else { rerun::TextLogLevel::WARN };
            let text = format!("{} trial {}: {outcome}", g.body.phase, g.body.trial);
            self.rec.log(format!("{root}/events"), &rerun::TextLog::new(text).with_level(level))?;
        }
        Ok(())
    }

    fn log_decision(&mut self, study: &str, bytes: &[u8]) -> Result<(), rerun::RecordingStreamError> {
        let Ok(d) = protocol::decode::<DecisionBody>(study, bytes, limits::DECISION) else { return Ok(()) };
        self.rec.set_timestamp_secs_since_epoch("time", d.t_unix_s);
        self.rec.set_time_sequence("decision", d.body.decision_index as i64);
        self.rec.set_time_sequence("game_step", d.body.game_step as i64);
        self.scalar(format!("{}/action", self.at(&d)), f64::from(d.body.action))?;
        Ok(())
    }

    fn log_transition(&mut self, study: &str, bytes: &[u8]) -> Result<(), rerun::RecordingStreamError> {
        let Ok(t) = protocol::decode::<TransitionBody>(study, bytes, limits::TRANSITION) else {
            return Ok(());
        };
        self.rec.set_timestamp_secs_since_epoch("time", t.t_unix_s);
        self.rec.set_time_sequence("decision", t.body.decision_index as i64);
        self.scalar(format!("{}/window_reward", self.at(&t)), f64::from(t.body.reward))?;
        Ok(())
    }

    fn log_station_status(&mut self, study: &str, bytes: &[u8]) -> Result<(), rerun::RecordingStreamError> {
        let Ok(s) = protocol::decode::<StationStatusBody>(study, bytes, limits::STATUS) else { return Ok(()) };
        self.rec.set_timestamp_secs_since_epoch("time", s.t_unix_s);
        let root = self.at(&s);
        let trace = self.trace(&root);
        if trace.last_state != s.body.state {
            trace.last_state = s.body.state.clone();
            let text = format!(
                "{} ({}): {} trial {} decision {} policy v{}{}",
                s.subject,
                s.station,
                s.body.state,
                s.body.trial,
                s.body.decision_index,
                s.body.policy_version,
                s.body.stage_means.as_ref().map_or(String::new(), |m| format!(", stage means {m:.1?}"))
            );
            self.rec.log(format!("{root}/events"), &rerun::TextLog::new(text.clone()))?;
            self.rec.log(format!("{study}/progress"), &rerun::TextLog::new(text))?;
        }
        Ok(())
    }

    fn log_learner_status(
        &mut self,
        study: &str,
        bytes: &[u8],
        hlc_s: Option<f64>,
    ) -> Result<(), rerun::RecordingStreamError> {
        if bytes.len() > limits::STATUS {
            return Ok(());
        }
        let Ok(l) = serde_json::from_slice::<LearnerStatusBody>(bytes) else { return Ok(()) };
        let now = hlc_s.unwrap_or_else(blendlab_core::time::unix_now_s);
        self.rec.set_timestamp_secs_since_epoch("time", now);
        let root = format!("{study}/learner/{}", l.agent);
        for (name, value) in [
            ("critic_loss", l.critic_loss),
            ("actor_loss", l.actor_loss),
            ("alpha", Some(l.alpha)),
            ("replay_size", Some(l.replay_size as f64)),
            ("policy_version", Some(l.policy_version as f64)),
            ("transitions", Some(l.transitions_ingested as f64)),
        ] {
            if let Some(v) = value {
                self.scalar(format!("{root}/{name}"), v)?;
            }
        }
        if let Some((then, steps)) = self.learners.insert(l.agent.clone(), (now, l.gradient_steps))
            && now > then
        {
            let rate = l.gradient_steps.saturating_sub(steps) as f64 / (now - then);
            self.scalar(format!("{root}/updates_per_s"), rate)?;
        }
        Ok(())
    }
}

/// Writes `study`'s blueprint alone as a `.rbl` file (for `rerun FILE.rbl` beside a recording).
pub fn save_blueprint(study: &Study, path: &Path) -> Result<(), VizError> {
    let rec = rerun::RecordingStreamBuilder::new("blendlab").blueprint().save(path)?;
    blueprint(study).send(&rec, rerun::blueprint::BlueprintActivation { make_active: true, make_default: true })?;
    rec.flush_blocking().map_err(|e| VizError::Viewer { url: path.display().to_string(), message: e.to_string() })?;
    Ok(())
}
