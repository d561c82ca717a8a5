//! Frame sources: a camera, a video file, a directory of images, and frames held in memory.
//! `next_frame` gives `Ok(None)` at a clean end, and an error when a source that should deliver
//! did not (a camera that stalled, an unreadable file); the pipeline decides whether to retry.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use opencv::core::Mat;
use opencv::prelude::*;
use opencv::videoio::{self, CAP_ANY, CAP_V4L2, VideoCapture};

use crate::error::{OpencvContext, PerceptionError};

/// One captured frame (8-bit BGR).
#[derive(Debug)]
pub struct Frame {
    pub image: Mat,
    pub index: u64,
    pub captured_at: SystemTime,
    /// The file it came from, for image directories.
    pub path: Option<PathBuf>,
}

pub trait FrameSource {
    /// What the source reads, for messages (`camera:/dev/video0`, `images:DIR`, ...).
    fn name(&self) -> String;
    fn next_frame(&mut self) -> Result<Option<Frame>, PerceptionError>;
    /// Re-opens the source after a failure; sources that cannot say so.
    fn reopen(&mut self) -> Result<(), PerceptionError> {
        Err(PerceptionError::Source { source_name: self.name(), reason: "cannot be re-opened".into() })
    }
}

/// A `--source` value: `camera:0`, `camera:/dev/video2`, `video:FILE`, `images:DIR`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SourceSpec {
    Camera(String),
    Video(PathBuf),
    Images(PathBuf),
}

impl std::str::FromStr for SourceSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, rest) =
            s.split_once(':').ok_or_else(|| format!("`{s}`: expected camera:N, video:FILE or images:DIR"))?;
        if rest.is_empty() {
            return Err(format!("`{s}`: nothing after `{kind}:`"));
        }
        match kind {
            "camera" => Ok(Self::Camera(rest.into())),
            "video" => Ok(Self::Video(rest.into())),
            "images" => Ok(Self::Images(rest.into())),
            other => Err(format!("`{s}`: unknown source kind `{other}` (camera, video or images)")),
        }
    }
}

/// Camera settings; zero leaves the driver's choice.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraSettings {
    pub width_px: i32,
    pub height_px: i32,
    pub frames_per_s: f64,
}

fn stamp(image: Mat, index: u64, path: Option<PathBuf>) -> Frame {
    Frame { image, index, captured_at: SystemTime::now(), path }
}

#[derive(Debug)]
pub struct CameraSource {
    device: String,
    settings: CameraSettings,
    capture: VideoCapture,
    frames: u64,
}

impl CameraSource {
    /// `device`: an index (`0`) or a path (`/dev/video2`).
    pub fn open(device: &str, settings: CameraSettings) -> Result<Self, PerceptionError> {
        let capture = open_capture(device, settings)?;
        Ok(Self { device: device.into(), settings, capture, frames: 0 })
    }
}

fn open_capture(device: &str, settings: CameraSettings) -> Result<VideoCapture, PerceptionError> {
    let source_name = format!("camera:{device}");
    let mut capture = match device.parse::<i32>() {
        Ok(index) => VideoCapture::new(index, CAP_V4L2),
        Err(_) => VideoCapture::from_file(device, CAP_V4L2),
    }
    .context(|| format!("opening {source_name}"))?;
    if !capture.is_opened().context(|| format!("opening {source_name}"))? {
        return Err(PerceptionError::Source {
            source_name,
            reason: "no such camera, or it could not be opened".into(),
        });
    }
    // A driver may refuse a setting; what it delivers is what the frames say.
    if settings.width_px > 0 {
        let _ = capture.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(settings.width_px));
    }
    if settings.height_px > 0 {
        let _ = capture.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(settings.height_px));
    }
    if settings.frames_per_s > 0.0 {
        let _ = capture.set(videoio::CAP_PROP_FPS, settings.frames_per_s);
    }
    Ok(capture)
}

impl FrameSource for CameraSource {
    fn name(&self) -> String {
        format!("camera:{}", self.device)
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, PerceptionError> {
        let mut image = Mat::default();
        let got = self.capture.read(&mut image).context(|| format!("reading {}", self.name()))?;
        if !got || image.empty() {
            return Err(PerceptionError::Source { source_name: self.name(), reason: "delivered no frame".into() });
        }
        self.frames += 1;
        Ok(Some(stamp(image, self.frames - 1, None)))
    }

    fn reopen(&mut self) -> Result<(), PerceptionError> {
        self.capture = open_capture(&self.device, self.settings)?;
        Ok(())
    }
}

#[derive(Debug)]
pub struct VideoFileSource {
    path: PathBuf,
    capture: VideoCapture,
    frames: u64,
}

impl VideoFileSource {
    pub fn open(path: &Path) -> Result<Self, PerceptionError> {
        let bad = |reason: &str| PerceptionError::BadFile { path: path.display().to_string(), reason: reason.into() };
        if !path.is_file() {
            return Err(bad("no such video file"));
        }
        let capture = VideoCapture::from_file(&*path.to_string_lossy(), CAP_ANY)
            .context(|| format!("opening {}", path.display()))?;
        if !capture.is_opened().context(|| format!("opening {}", path.display()))? {
            return Err(bad("not a video OpenCV can read"));
        }
        Ok(Self { path: path.to_path_buf(), capture, frames: 0 })
    }
}

impl FrameSource for VideoFileSource {
    fn name(&self) -> String {
        format!("video:{}", self.path.display())
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, PerceptionError> {
        let mut image = Mat::default();
        let got = self.capture.read(&mut image).context(|| format!("reading {}", self.name()))?;
        if !got || image.empty() {
            return Ok(None);
        }
        self.frames += 1;
        Ok(Some(stamp(image, self.frames - 1, None)))
    }
}

/// Image files of a directory in name order (png, jpg, jpeg, bmp, tif, tiff, webp).
#[derive(Debug)]
pub struct ImageDirSource {
    dir: PathBuf,
    files: Vec<PathBuf>,
    next: usize,
}

impl ImageDirSource {
    pub fn open(dir: &Path) -> Result<Self, PerceptionError> {
        let entries = std::fs::read_dir(dir).map_err(|e| PerceptionError::BadFile {
            path: dir.display().to_string(),
            reason: format!("cannot list the image directory: {e}"),
        })?;
        let mut files: Vec<PathBuf> = entries
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| {
                p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg" | "bmp" | "tif" | "tiff" | "webp")
                })
            })
            .collect();
        files.sort();
        Ok(Self { dir: dir.to_path_buf(), files, next: 0 })
    }

    pub fn len(&self) -> usize {
        self.files.len()
    }

    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }
}

impl FrameSource for ImageDirSource {
    fn name(&self) -> String {
        format!("images:{}", self.dir.display())
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, PerceptionError> {
        let Some(path) = self.files.get(self.next).cloned() else { return Ok(None) };
        self.next += 1;
        let image = crate::haar::read_image(&path)?;
        Ok(Some(stamp(image, (self.next - 1) as u64, Some(path))))
    }
}

/// What a scripted in-memory source does at one position.
#[derive(Debug)]
pub enum Scripted {
    Frame(Mat),
    /// The source fails here (a camera that stopped delivering).
    Fail,
}

/// Frames from memory (tests, generated videos), optionally failing at chosen points.
#[derive(Debug)]
pub struct MemorySource {
    items: std::collections::VecDeque<Scripted>,
    frames: u64,
    pub reopen_count: u32,
}

impl MemorySource {
    pub fn new(items: Vec<Scripted>) -> Self {
        Self { items: items.into(), frames: 0, reopen_count: 0 }
    }

    pub fn from_frames(frames: Vec<Mat>) -> Self {
        Self::new(frames.into_iter().map(Scripted::Frame).collect())
    }
}

impl FrameSource for MemorySource {
    fn name(&self) -> String {
        "memory".into()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, PerceptionError> {
        match self.items.pop_front() {
            None => Ok(None),
            Some(Scripted::Fail) => {
                Err(PerceptionError::Source { source_name: self.name(), reason: "delivered no frame".into() })
            }
            Some(Scripted::Frame(image)) => {
                self.frames += 1;
                Ok(Some(stamp(image, self.frames - 1, None)))
            }
        }
    }

    fn reopen(&mut self) -> Result<(), PerceptionError> {
        self.reopen_count += 1;
        Ok(())
    }
}

/// Opens what a `--source` names.
pub fn open_source(spec: &SourceSpec, camera: CameraSettings) -> Result<Box<dyn FrameSource>, PerceptionError> {
    Ok(match spec {
        SourceSpec::Camera(device) => Box::new(CameraSource::open(device, camera)?),
        SourceSpec::Video(path) => Box::new(VideoFileSource::open(path)?),
        SourceSpec::Images(dir) => Box::new(ImageDirSource::open(dir)?),
    })
}
