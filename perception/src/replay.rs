//! Subjects that are not simulated: a recorded emotion stream played back in time with its
//! disturbance events, and real face images of the matching expression run through the real
//! perception pipeline.
//!
//! A recording is JSON Lines; each line is one of
//!
//! ```text
//! {"t_s": 0.33, "probs": {"angry": 0.01, ..., "neutral": 0.80}}   a sample (seven classes)
//! {"t_s": 0.66, "probs": null}                                       a frame with no face
//! {"t_s": 12.0, "disturbance": "fog", "active": true}                a disturbance starts (or ends)
//! ```
//!
//! Lines printed by `blendlab perceive --json` are read as samples too: their `captured_at_s`,
//! counted from the first line, stands for `t_s`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use opencv::core::Mat;
use serde_json::Value;

use crate::emotion::{EMOTION_CLASSES, EmotionProbs};
use crate::error::PerceptionError;
use crate::pipeline::{EmotionSample, Perceiver};
use crate::source::Frame;
use crate::synthetic_face::{FaceSample, LatentState};

#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceEvent {
    pub t_s: f64,
    pub kind: String,
    pub active: bool,
}

#[derive(Debug, Clone)]
pub struct ReplaySubject {
    samples: Vec<FaceSample>,
    events: Vec<DisturbanceEvent>,
    next: usize,
}

fn probs_from(value: &Value, line: usize, path: &Path) -> Result<Option<EmotionProbs>, PerceptionError> {
    let bad = |reason: String| PerceptionError::BadFile { path: format!("{}:{line}", path.display()), reason };
    if value.is_null() {
        return Ok(None);
    }
    let mut out = [0.0_f32; 7];
    for (i, class) in EMOTION_CLASSES.iter().enumerate() {
        out[i] =
            value.get(class).and_then(Value::as_f64).ok_or_else(|| bad(format!("probs has no number for `{class}`")))?
                as f32;
    }
    Ok(Some(EmotionProbs(out)))
}

impl ReplaySubject {
    pub fn load(path: &Path) -> Result<Self, PerceptionError> {
        let text = std::fs::read_to_string(path).map_err(|e| PerceptionError::BadFile {
            path: path.display().to_string(),
            reason: format!("cannot read the recording: {e}"),
        })?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, PerceptionError> {
        let (mut samples, mut events) = (Vec::new(), Vec::new());
        let mut first_capture = None;
        for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let n = i + 1;
            let bad = |reason: String| PerceptionError::BadFile { path: format!("{}:{n}", path.display()), reason };
            let value: Value = serde_json::from_str(line).map_err(|e| bad(format!("not JSON: {e}")))?;
            let t_s =
                match (value.get("t_s").and_then(Value::as_f64), value.get("captured_at_s").and_then(Value::as_f64)) {
                    (Some(t), _) => t,
                    (None, Some(c)) => c - *first_capture.get_or_insert(c),
                    (None, None) => return Err(bad("no `t_s` (or `captured_at_s`)".into())),
                };
            if let Some(kind) = value.get("disturbance") {
                let kind = kind.as_str().ok_or_else(|| bad("`disturbance` must be a name".into()))?.to_string();
                let active = value
                    .get("active")
                    .and_then(Value::as_bool)
                    .ok_or_else(|| bad("`active` must be true or false".into()))?;
                events.push(DisturbanceEvent { t_s, kind, active });
            } else if let Some(probs) = value.get("probs") {
                samples.push(FaceSample { t_s, probs: probs_from(probs, n, path)? });
            } else {
                return Err(bad("neither a sample (`probs`) nor an event (`disturbance`)".into()));
            }
        }
        samples.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        events.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        Ok(Self { samples, events, next: 0 })
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The recorded samples due by `t_s`, each once, in order.
    pub fn advance(&mut self, t_s: f64) -> Vec<FaceSample> {
        let start = self.next;
        while self.samples.get(self.next).is_some_and(|s| s.t_s <= t_s) {
            self.next += 1;
        }
        self.samples[start..self.next].to_vec()
    }

    /// `[start, end)` seconds of each recorded `kind` disturbance (one still on at the end of
    /// the recording lasts until its last sample), for the game to replay the same fog.
    pub fn disturbance_intervals_s(&self, kind: &str) -> Vec<[f64; 2]> {
        let end = self.samples.last().map_or(0.0, |s| s.t_s);
        let mut out = Vec::new();
        let mut open: Option<f64> = None;
        for e in self.events.iter().filter(|e| e.kind == kind) {
            match (e.active, open) {
                (true, None) => open = Some(e.t_s),
                (false, Some(start)) => {
                    out.push([start, e.t_s]);
                    open = None;
                }
                _ => {}
            }
        }
        if let Some(start) = open {
            out.push([start, end.max(start)]);
        }
        out
    }
}

/// Real faces for latent states: each state shows a photograph of its expression, run through
/// the real detector and model. The fixtures have two expressions (happy: the astronaut,
/// neutral: Grace Hopper), so losing control reads as the smile going.
#[derive(Debug)]
pub struct FaceImagesSubject {
    perceiver: Perceiver,
    images: HashMap<LatentState, Mat>,
    frames: u64,
}

impl FaceImagesSubject {
    /// `images`: the photograph for each state; every state must have one.
    pub fn new(perceiver: Perceiver, images: HashMap<LatentState, PathBuf>) -> Result<Self, PerceptionError> {
        let mut loaded = HashMap::new();
        for state in [
            LatentState::InControl,
            LatentState::LostInFog,
            LatentState::JustCrashed,
            LatentState::JustLanded,
            LatentState::WatchingAutopilot,
            LatentState::NearMiss,
        ] {
            let path =
                images.get(&state).ok_or_else(|| PerceptionError::Frame(format!("no face image for {state:?}")))?;
            loaded.insert(state, crate::haar::read_image(path)?);
        }
        Ok(Self { perceiver, images: loaded, frames: 0 })
    }

    /// The two-expression mapping of the fixtures: happy when things go well, neutral otherwise.
    pub fn fixture_mapping(happy: &Path, neutral: &Path) -> HashMap<LatentState, PathBuf> {
        HashMap::from([
            (LatentState::InControl, happy.to_path_buf()),
            (LatentState::JustLanded, happy.to_path_buf()),
            (LatentState::WatchingAutopilot, happy.to_path_buf()),
            (LatentState::LostInFog, neutral.to_path_buf()),
            (LatentState::JustCrashed, neutral.to_path_buf()),
            (LatentState::NearMiss, neutral.to_path_buf()),
        ])
    }

    /// One frame of the subject's face in `state`, through the pipeline.
    pub fn sample(&mut self, state: LatentState) -> Result<EmotionSample, PerceptionError> {
        let image =
            self.images.get(&state).ok_or_else(|| PerceptionError::Frame(format!("no face image for {state:?}")))?;
        let frame =
            Frame { image: image.clone(), index: self.frames, captured_at: std::time::SystemTime::now(), path: None };
        self.frames += 1;
        self.perceiver.process(&frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_plays_back_in_time_with_its_fog() {
        let text = r#"
{"t_s": 0.0, "probs": {"angry":0,"disgust":0,"fear":0.1,"happy":0.2,"sad":0,"surprise":0,"neutral":0.7}}
{"t_s": 5.0, "disturbance": "fog", "active": true}
{"t_s": 5.5, "probs": null}
{"t_s": 6.0, "probs": {"angry":0,"disgust":0,"fear":0.6,"happy":0.1,"sad":0,"surprise":0.1,"neutral":0.2}}
{"t_s": 9.0, "disturbance": "fog", "active": false}
{"t_s": 10.0, "probs": {"angry":0,"disgust":0,"fear":0.1,"happy":0.2,"sad":0,"surprise":0,"neutral":0.7}}
"#;
        let mut r = ReplaySubject::parse(text, Path::new("rec.jsonl")).expect("parse");
        assert_eq!(r.len(), 4);
        assert_eq!(r.disturbance_intervals_s("fog"), vec![[5.0, 9.0]]);
        assert_eq!(r.advance(1.0).len(), 1);
        let fogged = r.advance(6.0);
        assert_eq!(fogged.len(), 2);
        assert!(fogged[0].probs.is_none());
        assert!(fogged[1].probs.is_some_and(|p| p.get("fear") == Some(0.6)));
        assert!(r.advance(6.0).is_empty(), "each sample once");
        let err = ReplaySubject::parse("{\"t_s\": 1, \"probs\": {\"happy\": 1}}", Path::new("rec.jsonl"))
            .expect_err("classes");
        assert!(err.to_string().contains("rec.jsonl:1") && err.to_string().contains("angry"), "{err}");
    }
}
