//! What a model takes in: the crop's size and channels and how its pixels are normalised (a
//! sidecar file states them for external models).

use serde::{Deserialize, Serialize};

/// What a model needs as input, so that the pipeline can crop and scale faces for it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelInput {
    pub width: i32,
    pub height: i32,
    /// 1 (gray) or 3 (BGR order unless the sidecar says RGB).
    pub channels: i32,
    pub normalisation: Normalisation,
    pub rgb: bool,
}

/// How pixel values (0..255) become model inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Normalisation {
    /// fer's `(x / 255 - 0.5) * 2`, into [-1, 1].
    MinusOneToOne,
    /// `x / 255`.
    ZeroToOne,
    /// `(x / 255 - mean[c]) / std[c]`, one pair per channel.
    MeanStd { mean: Vec<f32>, std: Vec<f32> },
}

impl Normalisation {
    pub fn apply(&self, value_0_255: f32, channel: usize) -> f32 {
        let x = value_0_255 / 255.0;
        match self {
            Self::MinusOneToOne => (x - 0.5) * 2.0,
            Self::ZeroToOne => x,
            Self::MeanStd { mean, std } => (x - mean[channel]) / std[channel],
        }
    }
}
