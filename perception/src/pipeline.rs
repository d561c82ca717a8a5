//! Frame in, emotion sample out: locate the operator's face, crop it as the model wants, and
//! classify it. A frame without a face gives a sample that says so and carries no vector. The
//! runner keeps a stalled camera from crashing its caller: it reports the stall, re-opens the
//! source with a back-off, and gives up only after the configured attempts.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde::Serialize;

use crate::emotion::preprocess::PaddedFrame;
use crate::emotion::{EmotionModel, EmotionProbs};
use crate::error::PerceptionError;
use crate::source::{Frame, FrameSource};
use crate::tracker::{FaceObservation, FaceTracker, Located};

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaceReport {
    pub x: i32,
    pub y: i32,
    pub width: i32,
    pub height: i32,
    pub score: Option<f64>,
    pub located: Located,
}

impl From<FaceObservation> for FaceReport {
    fn from(o: FaceObservation) -> Self {
        Self {
            x: o.face.x,
            y: o.face.y,
            width: o.face.width,
            height: o.face.height,
            score: o.score,
            located: o.located,
        }
    }
}

/// One frame's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EmotionSample {
    pub frame_index: u64,
    /// Capture time, seconds since the Unix epoch.
    pub captured_at_s: f64,
    /// From the frame in hand to the probabilities out (detection and model included).
    pub latency_ms: f64,
    pub model_id: String,
    /// `None`: no face in this frame.
    pub face: Option<FaceReport>,
    /// `None` exactly when `face` is.
    pub probs: Option<EmotionProbs>,
    /// The image file, for image-directory sources.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<String>,
}

pub struct Perceiver {
    tracker: FaceTracker,
    model: Box<dyn EmotionModel>,
}

impl std::fmt::Debug for Perceiver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Perceiver").field("tracker", &self.tracker).field("model", &self.model.id()).finish()
    }
}

impl Perceiver {
    pub fn new(tracker: FaceTracker, model: Box<dyn EmotionModel>) -> Self {
        Self { tracker, model }
    }

    pub fn model_id(&self) -> &str {
        self.model.id()
    }

    pub fn tracker_mut(&mut self) -> &mut FaceTracker {
        &mut self.tracker
    }

    pub fn process(&mut self, frame: &Frame) -> Result<EmotionSample, PerceptionError> {
        let started = Instant::now();
        let observation = self.tracker.locate(&frame.image)?;
        let probs = match observation {
            None => None,
            Some(o) => {
                let input = self.model.input().clone();
                // Gray only for a face that was found; a colour model also gets the colour frame.
                let padded = PaddedFrame::new(&frame.image, input.channels == 3)?;
                let crop = padded.crop(o.face, &input)?;
                self.model.predict(&[crop])?.into_iter().next()
            }
        };
        Ok(EmotionSample {
            frame_index: frame.index,
            captured_at_s: unix_seconds(frame.captured_at),
            latency_ms: started.elapsed().as_secs_f64() * 1e3,
            model_id: self.model.id().to_string(),
            face: observation.filter(|_| probs.is_some()).map(FaceReport::from),
            probs,
            path: frame.path.as_ref().map(|p| p.display().to_string()),
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetrySettings {
    /// Consecutive failed reads (each followed by a re-open) before the runner gives up.
    pub max_attempts: u32,
    pub backoff: Duration,
}

impl Default for RetrySettings {
    fn default() -> Self {
        Self { max_attempts: 5, backoff: Duration::from_millis(500) }
    }
}

/// What the runner tells its caller, in order.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum PerceptionEvent {
    Sample(EmotionSample),
    /// The source failed to deliver; `attempt` of `max_attempts` re-opens follows.
    SourceStalled {
        source: String,
        reason: String,
        attempt: u32,
        max_attempts: u32,
    },
    /// Frames flow again after a stall.
    SourceRecovered {
        source: String,
        after_attempts: u32,
    },
    /// The source stayed silent through every attempt; the run ends.
    SourceLost {
        source: String,
        reason: String,
    },
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSummary {
    pub frames: u64,
    pub faces: u64,
    pub stalls: u64,
    pub source_lost: bool,
}

/// Reads `source` until it ends, `max_frames` were processed, or it is lost; every sample and
/// status goes to `on_event`. Errors of the pipeline itself (a broken model) are returned.
pub fn run(
    source: &mut dyn FrameSource,
    perceiver: &mut Perceiver,
    retry: RetrySettings,
    max_frames: Option<u64>,
    mut on_event: impl FnMut(PerceptionEvent),
) -> Result<RunSummary, PerceptionError> {
    let mut summary = RunSummary { frames: 0, faces: 0, stalls: 0, source_lost: false };
    let mut attempt = 0;
    while max_frames.is_none_or(|m| summary.frames < m) {
        match source.next_frame() {
            Ok(None) => break,
            Ok(Some(frame)) => {
                if attempt > 0 {
                    on_event(PerceptionEvent::SourceRecovered { source: source.name(), after_attempts: attempt });
                    attempt = 0;
                }
                let sample = perceiver.process(&frame)?;
                summary.frames += 1;
                summary.faces += u64::from(sample.face.is_some());
                on_event(PerceptionEvent::Sample(sample));
            }
            Err(e) => {
                summary.stalls += 1;
                attempt += 1;
                let reason = e.to_string();
                if attempt > retry.max_attempts {
                    on_event(PerceptionEvent::SourceLost { source: source.name(), reason });
                    summary.source_lost = true;
                    break;
                }
                on_event(PerceptionEvent::SourceStalled {
                    source: source.name(),
                    reason,
                    attempt,
                    max_attempts: retry.max_attempts,
                });
                std::thread::sleep(retry.backoff);
                // A failed re-open counts as the next failed attempt on the next read.
                let _ = source.reopen();
            }
        }
    }
    Ok(summary)
}

/// Seconds since the Unix epoch of `t` (for callers stamping their own frames).
pub fn unix_seconds(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}
