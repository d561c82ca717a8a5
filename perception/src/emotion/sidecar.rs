//! The sidecar file beside a TorchScript or ONNX emotion model: what the model takes and what
//! its outputs mean. Example (an RMN export):
//!
//! ```json
//! { "format_version": 1, "model_id": "rmn-2021", "input_width": 224, "input_height": 224,
//!   "channels": 3, "color_order": "rgb",
//!   "normalisation": { "mean_std": { "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225] } },
//!   "class_order": ["angry", "disgust", "fear", "happy", "sad", "surprise", "neutral"],
//!   "output": "logits" }
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::EMOTION_CLASSES;
use super::input::{ModelInput, Normalisation};
use crate::error::PerceptionError;

pub const SIDECAR_FORMAT_VERSION: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelOutput {
    Probabilities,
    Logits,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ColorOrder {
    Bgr,
    Rgb,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    pub format_version: u32,
    pub model_id: String,
    pub input_width: i32,
    pub input_height: i32,
    pub channels: i32,
    #[serde(default = "default_color_order")]
    pub color_order: ColorOrder,
    pub normalisation: Normalisation,
    /// The class each output index stands for; a permutation of the seven canonical names.
    pub class_order: Vec<String>,
    pub output: ModelOutput,
}

fn default_color_order() -> ColorOrder {
    ColorOrder::Bgr
}

impl Sidecar {
    /// Reads and checks a sidecar; every problem names the file and the field.
    pub fn load(path: &Path) -> Result<Self, PerceptionError> {
        let bad = |reason: String| PerceptionError::BadFile { path: path.display().to_string(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| bad(format!("cannot read the model sidecar: {e}")))?;
        let sidecar: Sidecar = serde_json::from_str(&text).map_err(|e| bad(format!("model sidecar: {e}")))?;
        sidecar.validate().map_err(bad)?;
        Ok(sidecar)
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.format_version != SIDECAR_FORMAT_VERSION {
            return Err(format!("format_version {} (this build reads {SIDECAR_FORMAT_VERSION})", self.format_version));
        }
        if !(8..=1024).contains(&self.input_width) || !(8..=1024).contains(&self.input_height) {
            return Err(format!(
                "input_width/input_height {}x{} outside 8..=1024",
                self.input_width, self.input_height
            ));
        }
        if self.channels != 1 && self.channels != 3 {
            return Err(format!("channels {} (1 or 3)", self.channels));
        }
        if let Normalisation::MeanStd { mean, std } = &self.normalisation
            && (mean.len() != self.channels as usize
                || std.len() != self.channels as usize
                || std.iter().any(|s| *s <= 0.0))
        {
            return Err(format!(
                "normalisation.mean_std needs {} means and {} positive stds",
                self.channels, self.channels
            ));
        }
        self.class_indices().map(|_| ())
    }

    /// `class_indices()[i]`: the canonical index of output `i`.
    pub fn class_indices(&self) -> Result<[usize; 7], String> {
        if self.class_order.len() != 7 {
            return Err(format!("class_order has {} names, 7 expected", self.class_order.len()));
        }
        let mut out = [0; 7];
        let mut seen = [false; 7];
        for (i, name) in self.class_order.iter().enumerate() {
            let c = EMOTION_CLASSES.iter().position(|k| k == name).ok_or_else(|| {
                format!("class_order: unknown class `{name}` (known: {})", EMOTION_CLASSES.join(", "))
            })?;
            if seen[c] {
                return Err(format!("class_order: `{name}` appears twice"));
            }
            seen[c] = true;
            out[i] = c;
        }
        Ok(out)
    }

    pub fn model_input(&self) -> ModelInput {
        ModelInput {
            width: self.input_width,
            height: self.input_height,
            channels: self.channels,
            normalisation: self.normalisation.clone(),
            rgb: self.color_order == ColorOrder::Rgb,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fer_like() -> Sidecar {
        Sidecar {
            format_version: 1,
            model_id: "m".into(),
            input_width: 64,
            input_height: 64,
            channels: 1,
            color_order: ColorOrder::Bgr,
            normalisation: Normalisation::MinusOneToOne,
            class_order: EMOTION_CLASSES.iter().map(|s| s.to_string()).collect(),
            output: ModelOutput::Probabilities,
        }
    }

    #[test]
    fn a_bad_sidecar_names_the_field() {
        assert!(fer_like().validate().is_ok());
        let mut s = fer_like();
        s.class_order[1] = "contempt".into();
        assert!(s.validate().expect_err("invalid").contains("unknown class `contempt`"));
        let mut s = fer_like();
        s.class_order[1] = "angry".into();
        assert!(s.validate().expect_err("invalid").contains("`angry` appears twice"));
        let mut s = fer_like();
        s.channels = 2;
        assert!(s.validate().expect_err("invalid").contains("channels 2"));
        let mut s = fer_like();
        s.normalisation = Normalisation::MeanStd { mean: vec![0.5], std: vec![0.0] };
        assert!(s.validate().expect_err("invalid").contains("positive stds"));
    }

    #[test]
    fn fer_scaling_maps_pixels_to_minus_one_one() {
        assert_eq!(Normalisation::MinusOneToOne.apply(0.0, 0), -1.0);
        assert_eq!(Normalisation::MinusOneToOne.apply(255.0, 0), 1.0);
    }
}
