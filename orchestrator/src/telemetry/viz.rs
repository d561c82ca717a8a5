//! The Rerun bridge: subscribes to a study's key-space and logs every signal to a recording
//! (an `.rrd` file, and a live viewer when given one), with a blueprint generated from the study.
//!
//! Entities, by study / subject / station:
//! - `<study>/<subject>/<station>/emotion` (seven time series, named by class) and
//!   `.../emotion/bars` (bar chart of the newest sample, once per second of samples);
//! - `.../action` (the blending action), `.../human_in_control` (1 human, 0 autopilot) and
//!   `.../disturbed` (the true disturbance, 0/1) on every change and every tenth state,
//!   `.../lander` (position) and
//!   `.../lander/trajectory` (the last 100 positions), the scene in world metres (y down):
//!   `.../lander/{terrain, pad, flags}` once per lander, `.../lander/body` (hull and legs, orange
//!   while a person flies, blue for the autopilot), `.../lander/flames`, `.../lander/fog` (a
//!   translucent image over the world while the disturbance is on), `.../window_reward` (reward per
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

use blendlab_core::study::Study;
use blendlab_core::wire::keyspace::Stream;
use blendlab_core::wire::protocol::{
    self, DecisionBody, EmotionBody, Envelope, GameStateBody, LearnerStatusBody, StationStatusBody, StudyKeys,
    TransitionBody, limits,
};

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
            Logger { rec: rec.clone(), keys: keys.clone(), stations: HashMap::new(), learners: HashMap::new() };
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
    keys: StudyKeys,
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
        format!("{}/{}/{}", self.keys.study(), envelope.subject, envelope.station)
    }

    fn scalar(&self, path: String, value: f64) -> Result<(), rerun::RecordingStreamError> {
        self.rec.log(path, &rerun::Scalars::single(value))
    }

    fn log(&mut self, key: &str, bytes: &[u8], hlc_s: Option<f64>) -> Result<(), rerun::RecordingStreamError> {
        let study = self.keys.study().to_string();
        let Some(parsed) = self.keys.parse(key).map(|k| k.stream) else { return Ok(()) };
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
        let human = g.body.controller == "human";
        // In world metres (y down, as the viewer draws) with a scene; in observation units without.
        let (x, y, radius) = match &g.body.scene {
            Some(scene) => {
                let (cx, cy) = centroid(&scene.hull);
                (cx as f32, cy as f32, 0.08)
            }
            None => (g.body.lander.first().copied().unwrap_or(0.0), g.body.lander.get(1).copied().unwrap_or(0.0), 0.02),
        };
        self.rec.log(format!("{root}/lander"), &rerun::Points2D::new([(x, -y)]).with_radii([radius]))?;
        let fog_changed = self.trace(&root).control.is_none_or(|(disturbed, _)| disturbed != g.body.disturbed);
        if let Some(scene) = &g.body.scene {
            log_scene(&self.rec, &root, scene, human, g.body.disturbed, fog_changed)?;
        }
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
        let now = hlc_s.unwrap_or_else(blendlab_core::wire::time::unix_now_s);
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

fn centroid(points: &[[f64; 2]]) -> (f64, f64) {
    let n = points.len().max(1) as f64;
    let (x, y) = points.iter().fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
    (x / n, y / n)
}

/// World metres (y up) to the viewer's 2D space (y down).
fn view(points: &[[f64; 2]]) -> Vec<[f32; 2]> {
    points.iter().map(|p| [p[0] as f32, -p[1] as f32]).collect()
}

fn closed(points: &[[f64; 2]]) -> Vec<[f32; 2]> {
    let mut strip = view(points);
    if let Some(first) = strip.first().copied() {
        strip.push(first);
    }
    strip
}

/// RGB of the hull when a person flies, when the autopilot does, and of the engines' flames.
const HUMAN_RGB: [u8; 3] = [255, 150, 30];
const AUTOPILOT_RGB: [u8; 3] = [80, 160, 255];
const FLAME_RGB: [u8; 3] = [255, 110, 40];

fn rgb([r, g, b]: [u8; 3]) -> rerun::Color {
    rerun::Color::from_rgb(r, g, b)
}

/// The game as the operator saw it, in world coordinates: the terrain, pad and flags once per
/// lander, the hull and legs at their poses in the controller's colour, the engines' flames,
/// and the fog as an overlay while the disturbance is on.
pub fn log_scene(
    rec: &rerun::RecordingStream,
    root: &str,
    scene: &blendlab_core::wire::protocol::SceneBody,
    human: bool,
    disturbed: bool,
    fog_changed: bool,
) -> Result<(), rerun::RecordingStreamError> {
    use blendlab_env::lander::constants::{
        HELIPAD_X1_M, HELIPAD_X2_M, HELIPAD_Y_M, SCALE, VIEWPORT_H_PX, VIEWPORT_W_PX,
    };
    let (world_w, world_h) = (VIEWPORT_W_PX as f64 / SCALE, VIEWPORT_H_PX as f64 / SCALE);
    if let Some(terrain) = &scene.terrain {
        let ground = rerun::LineStrips2D::new([view(terrain)])
            .with_colors([rerun::Color::from_rgb(220, 220, 220)])
            .with_radii([0.04]);
        rec.log(format!("{root}/lander/terrain"), &ground)?;
        let pad_y = terrain.get(CHUNK_OF_PAD).map_or(HELIPAD_Y_M, |p| p[1]);
        let pad = rerun::LineStrips2D::new([view(&[[HELIPAD_X1_M, pad_y], [HELIPAD_X2_M, pad_y]])])
            .with_colors([rerun::Color::from_rgb(204, 204, 0)])
            .with_radii([0.05]);
        rec.log(format!("{root}/lander/pad"), &pad)?;
        let (pole, flag_h, flag_w) = (50.0 / SCALE, 10.0 / SCALE, 25.0 / SCALE);
        let flags: Vec<Vec<[f32; 2]>> = [HELIPAD_X1_M, HELIPAD_X2_M]
            .iter()
            .flat_map(|&x| {
                let top = HELIPAD_Y_M + pole;
                [
                    view(&[[x, HELIPAD_Y_M], [x, top]]),
                    closed(&[[x, top], [x, top - flag_h], [x + flag_w, top - flag_h / 2.0]]),
                ]
            })
            .collect();
        rec.log(
            format!("{root}/lander/flags"),
            &rerun::LineStrips2D::new(flags).with_colors([rerun::Color::from_rgb(204, 204, 0)]).with_radii([0.02]),
        )?;
    }
    let colour = rgb(if human { HUMAN_RGB } else { AUTOPILOT_RGB });
    let body = [closed(&scene.hull), closed(&scene.legs[0]), closed(&scene.legs[1])];
    rec.log(
        format!("{root}/lander/body"),
        &rerun::LineStrips2D::new(body).with_colors([colour]).with_radii([0.03]).with_draw_order(10.0),
    )?;
    rec.log(
        format!("{root}/lander/flames"),
        &rerun::LineStrips2D::new(flames(scene)).with_colors([rgb(FLAME_RGB)]).with_radii([0.06]).with_draw_order(9.0),
    )?;
    if fog_changed {
        if disturbed {
            // A grey sheet over the whole world at half opacity: half-metre pixels, placed by a
            // transform (an image's pixels are the view's units), drawn above everything.
            let (w, h) = ((world_w * 2.0).ceil() as u32, (world_h * 2.0).ceil() as u32);
            let sheet = [170u8, 170, 180, 255].repeat((w * h) as usize);
            rec.log(
                format!("{root}/lander/fog"),
                &rerun::Transform3D::from_translation([0.0, -world_h as f32, 0.0]).with_scale(0.5),
            )?;
            let fog = rerun::Image::from_rgba32(sheet, [w, h]).with_opacity(0.55).with_draw_order(100.0);
            rec.log(format!("{root}/lander/fog"), &fog)?;
        } else {
            rec.log(format!("{root}/lander/fog"), &rerun::Clear::flat())?;
        }
    }
    Ok(())
}

/// The terrain point at the pad's middle (the pad spans chunks 4 to 6 of 11).
const CHUNK_OF_PAD: usize = 5;

/// The main engine's flame out of the hull's bottom, a side engine's out of its side, each as
/// long as its throttle.
fn flames(scene: &blendlab_core::wire::protocol::SceneBody) -> Vec<Vec<[f32; 2]>> {
    // The hull polygon is Gymnasium's LANDER_POLY: top-left, left, bottom-left, bottom-right, right, top-right.
    let h = &scene.hull;
    if h.len() != 6 {
        return Vec::new();
    }
    let mid = |a: [f64; 2], b: [f64; 2]| [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
    let (top, bottom) = (mid(h[0], h[5]), mid(h[2], h[3]));
    let down = [bottom[0] - top[0], bottom[1] - top[1]];
    let norm = (down[0].hypot(down[1])).max(1e-9);
    let down = [down[0] / norm, down[1] / norm];
    let mut out = Vec::new();
    if scene.main_power > 0.0 {
        let len = 0.8 * scene.main_power;
        out.push(view(&[bottom, [bottom[0] + down[0] * len, bottom[1] + down[1] * len]]));
    }
    if scene.side_power > 0.0 {
        // -1: the left engine fires, its flame out of the hull's left side.
        let (side, outward) = if scene.side_direction < 0 { (h[1], -1.0) } else { (h[4], 1.0) };
        let across = [-down[1] * outward, down[0] * outward];
        let len = 0.5 * scene.side_power;
        out.push(view(&[side, [side[0] + across[0] * len, side[1] + across[1] * len]]));
    }
    out
}
