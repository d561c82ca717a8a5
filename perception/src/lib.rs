//! From a camera frame to a facial-expression vector: frame sources, face detection (OpenCV)
//! and emotion models (tch). Synchronous; no tokio, no Zenoh, and no knowledge of the game.

pub mod bench;
pub mod camera;
pub mod emotion;
pub mod error;
pub mod haar;
pub mod opencv_info;
pub mod pipeline;
pub mod replay;
pub mod source;
pub mod ssd;
pub mod tracker;

// The faces live in their own crate (the study core needs them without OpenCV); re-exported
// so that `perception::synthetic_face` and `perception::separability` still name them.
pub use blendlab_faces::{separability, synthetic_face};
pub use error::PerceptionError;
pub use haar::{DEFAULT_HAAR_CASCADE, FaceBox, HaarDetector};
pub use opencv_info::{OpencvInfo, opencv_info};

use error::OpencvContext;

/// Limits OpenCV's own worker threads (benchmarks on one core).
pub fn set_opencv_threads(threads: i32) -> Result<(), PerceptionError> {
    opencv::core::set_num_threads(threads).context(|| format!("setting OpenCV to {threads} thread(s)"))
}
