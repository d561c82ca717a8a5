//! Seven probabilities in one canonical order, as every emotion model, synthetic face and
//! recording gives them.

use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

/// The canonical class order (fer's `_get_labels`, FER2013's).
pub const EMOTION_CLASSES: [&str; 7] = ["angry", "disgust", "fear", "happy", "sad", "surprise", "neutral"];

/// Seven probabilities in [`EMOTION_CLASSES`] order; serialised as an object keyed by class.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmotionProbs(pub [f32; 7]);

impl EmotionProbs {
    pub fn get(&self, class: &str) -> Option<f32> {
        EMOTION_CLASSES.iter().position(|c| *c == class).map(|i| self.0[i])
    }

    /// The most probable class and its probability.
    pub fn top(&self) -> (&'static str, f32) {
        let (i, p) =
            self.0.iter().enumerate().fold((0, f32::MIN), |best, (i, &p)| if p > best.1 { (i, p) } else { best });
        (EMOTION_CLASSES[i], p)
    }
}

impl Serialize for EmotionProbs {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(7))?;
        for (name, p) in EMOTION_CLASSES.iter().zip(self.0) {
            map.serialize_entry(name, &p)?;
        }
        map.end()
    }
}
