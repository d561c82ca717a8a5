//! From a camera frame to a facial-expression vector: frame sources, face detection (OpenCV)
//! and emotion models (tch). Synchronous; no tokio, no Zenoh, and no knowledge of the game.

pub mod bench;
pub mod camera;
pub mod emotion;
pub mod haar;
pub mod opencv_info;
pub mod pipeline;
pub mod replay;
pub mod separability;
pub mod source;
pub mod ssd;
pub mod synthetic_face;
pub mod tracker;

pub use haar::{DEFAULT_HAAR_CASCADE, FaceBox, HaarDetector};
pub use opencv_info::{OpencvInfo, opencv_info};

#[derive(Debug, thiserror::Error)]
pub enum PerceptionError {
    #[error("OpenCV: {context}: {source}")]
    Opencv {
        context: String,
        #[source]
        source: opencv::Error,
    },
    #[error("{path}: {reason}")]
    BadFile { path: String, reason: String },
    #[error("frame: {0}")]
    Frame(String),
    #[error("emotion model {model}: {reason}")]
    Model { model: String, reason: String },
    #[error("frame source {source_name}: {reason}")]
    Source { source_name: String, reason: String },
}

pub(crate) trait OpencvContext<T> {
    fn context(self, context: impl FnOnce() -> String) -> Result<T, PerceptionError>;
}

impl<T> OpencvContext<T> for opencv::Result<T> {
    fn context(self, context: impl FnOnce() -> String) -> Result<T, PerceptionError> {
        self.map_err(|source| PerceptionError::Opencv { context: context(), source })
    }
}

/// Limits OpenCV's own worker threads (benchmarks on one core).
pub fn set_opencv_threads(threads: i32) -> Result<(), PerceptionError> {
    opencv::core::set_num_threads(threads).context(|| format!("setting OpenCV to {threads} thread(s)"))
}
