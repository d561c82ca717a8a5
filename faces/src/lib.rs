//! What a synthetic subject's face shows: seven emotion probabilities in one canonical order,
//! the synthetic face that draws them from the subject's latent state, and how well a face tells
//! fog from clear. Its own crate, beside `perception`, because the study core needs the faces and
//! never the vision stack: without OpenCV and libtorch in its tree, `core` compiles while
//! OpenCV's bindings are still being generated (the longest step of a fresh build).

pub mod emotion_probs;
pub mod separability;
pub mod synthetic_face;

pub use emotion_probs::{EMOTION_CLASSES, EmotionProbs};
