//! Cameras: which video devices this machine has, and whether one delivers a frame.

use std::path::PathBuf;

use opencv::core::Mat;
use opencv::prelude::*;
use opencv::videoio::{CAP_V4L2, VideoCapture};
use serde::Serialize;

use crate::error::{OpencvContext, PerceptionError};

/// `/dev/video*`, sorted.
pub fn video_devices() -> Vec<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir("/dev")
        .map(|dir| {
            dir.filter_map(Result::ok)
                .map(|entry| entry.path())
                .filter(|p| p.file_name().and_then(|f| f.to_str()).is_some_and(|f| f.starts_with("video")))
                .collect()
        })
        .unwrap_or_default();
    found.sort();
    found
}

#[derive(Debug, Clone, Serialize)]
pub struct CameraProbe {
    pub device: String,
    pub width: i32,
    pub height: i32,
}

/// Opens `device` through V4L2 and reads one frame.
pub fn probe_camera(device: &str) -> Result<CameraProbe, PerceptionError> {
    let mut capture = VideoCapture::from_file(device, CAP_V4L2).context(|| format!("opening {device}"))?;
    if !capture.is_opened().context(|| format!("opening {device}"))? {
        return Err(PerceptionError::BadFile { path: device.into(), reason: "could not be opened as a camera".into() });
    }
    let mut frame = Mat::default();
    let got = capture.read(&mut frame).context(|| format!("reading a frame from {device}"))?;
    if !got || frame.empty() {
        return Err(PerceptionError::BadFile { path: device.into(), reason: "opened, but delivered no frame".into() });
    }
    Ok(CameraProbe { device: device.into(), width: frame.cols(), height: frame.rows() })
}
