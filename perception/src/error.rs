//! The crate's error and the context every OpenCV call's error gets.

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
