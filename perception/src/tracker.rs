//! Finding the operator's face fast enough for a live camera: a full detection at reduced
//! resolution every few frames, and between them a detection only in a window around the last
//! face, scaled so that the face is small. The operator is the largest face, kept across frames
//! by overlap, so that a passer-by in the background does not take over.

use opencv::core::{Mat, Rect, Size};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{OpencvContext, PerceptionError};
use crate::haar::{FaceBox, HaarDetector};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerSettings {
    /// Width full-frame detection runs at (0: full resolution, fer's own behaviour).
    pub detect_width_px: i32,
    /// Frames between full detections while a face is tracked (1: detect on every frame).
    pub redetect_every_frames: u32,
    /// The window searched between full detections: the last box widened by this share of its
    /// size on every side.
    pub window_margin: f64,
    /// Width the face is scaled to inside the window.
    pub window_face_px: i32,
    /// Consecutive frames without a face in the window before the track is dropped.
    pub lost_after_misses: u32,
    /// Smallest face, in full-resolution pixels (fer: 50).
    pub min_face_px: i32,
}

impl Default for TrackerSettings {
    fn default() -> Self {
        Self {
            detect_width_px: 320,
            redetect_every_frames: 15,
            window_margin: 0.4,
            window_face_px: 72,
            lost_after_misses: 3,
            min_face_px: 50,
        }
    }
}

impl TrackerSettings {
    /// fer's behaviour: every frame, full resolution, no tracking (still images).
    pub fn per_image() -> Self {
        Self { detect_width_px: 0, redetect_every_frames: 1, ..Self::default() }
    }
}

/// How the face of a frame was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Located {
    /// A full-frame detection.
    Detected,
    /// A detection inside the window around the last face.
    Tracked,
    /// Not found this frame; the last box is kept for up to `lost_after_misses` frames.
    Held,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FaceObservation {
    pub face: FaceBox,
    /// The cascade's final-stage weight (higher is surer); `None` for a held box.
    pub score: Option<f64>,
    pub located: Located,
}

/// A face detector the tracker can drive: scored boxes, largest first, in `image` (8-bit, gray
/// or BGR) of at least `min_face_px`.
pub trait FaceDetector: std::fmt::Debug {
    fn detect_scored(&mut self, image: &Mat, min_face_px: i32) -> Result<Vec<(FaceBox, f64)>, PerceptionError>;
}

impl FaceDetector for HaarDetector {
    fn detect_scored(&mut self, image: &Mat, min_face_px: i32) -> Result<Vec<(FaceBox, f64)>, PerceptionError> {
        HaarDetector::detect_scored(self, image, min_face_px)
    }
}

#[derive(Debug)]
pub struct FaceTracker {
    detector: Box<dyn FaceDetector>,
    settings: TrackerSettings,
    track: Option<FaceBox>,
    since_detection: u32,
    misses: u32,
}

fn resize(image: &Mat, factor: f64) -> Result<Mat, PerceptionError> {
    if (factor - 1.0).abs() < 1e-9 {
        return Ok(image.clone());
    }
    let mut out = Mat::default();
    let size = Size::new(
        ((f64::from(image.cols()) * factor).round() as i32).max(1),
        ((f64::from(image.rows()) * factor).round() as i32).max(1),
    );
    imgproc::resize(image, &mut out, size, 0.0, 0.0, imgproc::INTER_AREA)
        .context(|| "resizing for detection".into())?;
    Ok(out)
}

impl FaceTracker {
    pub fn new(haar: HaarDetector, settings: TrackerSettings) -> Self {
        Self::with_detector(Box::new(haar), settings)
    }

    /// A tracker over any detector (the SSD one, say).
    pub fn with_detector(detector: Box<dyn FaceDetector>, settings: TrackerSettings) -> Self {
        Self { detector, settings, track: None, since_detection: 0, misses: 0 }
    }

    pub fn settings(&self) -> &TrackerSettings {
        &self.settings
    }

    /// Forgets the face (a new subject, a cut in the video).
    pub fn reset(&mut self) {
        self.track = None;
        self.misses = 0;
    }

    /// The operator's face in `image` (the frame as captured, 8-bit gray or BGR), or `None`.
    pub fn locate(&mut self, image: &Mat) -> Result<Option<FaceObservation>, PerceptionError> {
        let due = self.since_detection + 1 >= self.settings.redetect_every_frames.max(1);
        if self.track.is_none() || due {
            self.since_detection = 0;
            return self.detect_full(image);
        }
        self.since_detection += 1;
        self.detect_in_window(image)
    }

    fn choose(&self, faces: Vec<(FaceBox, f64)>) -> Option<(FaceBox, f64)> {
        if let Some(last) = self.track {
            let best = faces.iter().copied().max_by(|a, b| a.0.iou(&last).total_cmp(&b.0.iou(&last)));
            if let Some(best) = best.filter(|b| b.0.iou(&last) > 0.2) {
                return Some(best);
            }
        }
        faces.into_iter().next()
    }

    fn detect_full(&mut self, gray: &Mat) -> Result<Option<FaceObservation>, PerceptionError> {
        let factor = if self.settings.detect_width_px > 0 && gray.cols() > self.settings.detect_width_px {
            f64::from(self.settings.detect_width_px) / f64::from(gray.cols())
        } else {
            1.0
        };
        let small = resize(gray, factor)?;
        let min = (f64::from(self.settings.min_face_px) * factor).round() as i32;
        let faces: Vec<(FaceBox, f64)> = self
            .detector
            .detect_scored(&small, min)?
            .into_iter()
            .map(|(f, s)| (f.scaled(1.0 / factor, 0, 0), s))
            .collect();
        Ok(self.settle(self.choose(faces), Located::Detected))
    }

    fn detect_in_window(&mut self, gray: &Mat) -> Result<Option<FaceObservation>, PerceptionError> {
        let Some(last) = self.track else { return Ok(None) };
        let margin = (f64::from(last.width.max(last.height)) * self.settings.window_margin).round() as i32;
        let x1 = (last.x - margin).max(0);
        let y1 = (last.y - margin).max(0);
        let x2 = (last.x + last.width + margin).min(gray.cols());
        let y2 = (last.y + last.height + margin).min(gray.rows());
        if x2 - x1 < 8 || y2 - y1 < 8 {
            return Ok(self.settle(None, Located::Tracked));
        }
        let window = Mat::roi(gray, Rect::new(x1, y1, x2 - x1, y2 - y1)).context(|| "the tracking window".into())?;
        let factor = (f64::from(self.settings.window_face_px) / f64::from(last.width.max(1))).min(1.0);
        let small = resize(&window.try_clone().context(|| "copying the window".into())?, factor)?;
        // Faces may shrink between frames, but not to less than half.
        let min = ((f64::from(last.width) * factor * 0.5).round() as i32).max(12);
        let faces: Vec<(FaceBox, f64)> = self
            .detector
            .detect_scored(&small, min)?
            .into_iter()
            .map(|(f, s)| (f.scaled(1.0 / factor, x1, y1), s))
            .collect();
        Ok(self.settle(self.choose(faces), Located::Tracked))
    }

    fn settle(&mut self, found: Option<(FaceBox, f64)>, how: Located) -> Option<FaceObservation> {
        match found {
            Some((face, score)) => {
                self.track = Some(face);
                self.misses = 0;
                Some(FaceObservation { face, score: Some(score), located: how })
            }
            None => {
                self.misses += 1;
                if self.misses >= self.settings.lost_after_misses.max(1) || how == Located::Detected {
                    self.track = None;
                    return None;
                }
                self.track.map(|face| FaceObservation { face, score: None, located: Located::Held })
            }
        }
    }
}
