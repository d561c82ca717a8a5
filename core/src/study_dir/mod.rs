//! A study directory (`blendlab orchestrate --dir`): where each of its files lives, and the lock
//! that lets one process at a time change it. Below the scheduler and the report, which both
//! read and write it. Its children: the orchestrator's persisted state (`state`) and the
//! recorder's streams read back (`recordings`).

pub mod recordings;
pub mod state;

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct StudyDirError {
    pub path: String,
    pub message: String,
}

/// The study directory's files.
#[derive(Debug, Clone)]
pub struct StudyDir {
    pub root: PathBuf,
}

impl StudyDir {
    pub fn new(root: &Path) -> Self {
        Self { root: root.to_path_buf() }
    }
    pub fn state(&self) -> PathBuf {
        self.root.join("state.json")
    }
    pub fn study_file(&self) -> PathBuf {
        self.root.join("study.toml")
    }
    pub fn assignment(&self) -> PathBuf {
        self.root.join("assignment.json")
    }
    pub fn recordings(&self) -> PathBuf {
        self.root.join("recordings")
    }
    pub fn results(&self) -> PathBuf {
        self.root.join("results.json")
    }
    pub fn report(&self) -> PathBuf {
        self.root.join("report.md")
    }
    /// Held by the one process that may change the directory (an orchestrator, `study forget`).
    pub fn lock(&self) -> Result<std::fs::File, StudyDirError> {
        std::fs::create_dir_all(&self.root)
            .map_err(|e| StudyDirError { path: self.root.display().to_string(), message: e.to_string() })?;
        let path = self.root.join("orchestrator.lock");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| StudyDirError { path: path.display().to_string(), message: e.to_string() })?;
        if file.try_lock().is_err() {
            return Err(StudyDirError {
                path: self.root.display().to_string(),
                message: "another orchestrator (or `study forget`) is working on this directory".into(),
            });
        }
        Ok(file)
    }

    /// The recorded stream `stream` of session `session`.
    pub fn session_stream(&self, session: &str, stream: &str) -> PathBuf {
        self.recordings().join("sessions").join(session).join(format!("{stream}.jsonl"))
    }
}
