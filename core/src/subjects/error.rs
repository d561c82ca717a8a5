//! Why flying a subject's trial, or computing one of its baselines, failed.

#[derive(Debug, thiserror::Error)]
pub enum SubjectError {
    #[error(transparent)]
    Env(#[from] blendlab_env::EnvError),
    #[error(transparent)]
    Disturbance(#[from] blendlab_env::disturbance::DisturbanceError),
    #[error(transparent)]
    Pilot(#[from] blendlab_agents::pilot::PilotError),
    #[error("autopilot: {0}")]
    Autopilot(String),
    #[error("face: {0}")]
    Face(String),
    #[error("the hindsight reference needs a synthetic operator: a person's trial cannot be copied")]
    NotForkable,
    #[error("the face_ceiling reference needs a face reader (FaceReader::train)")]
    NoFaceReader,
}
