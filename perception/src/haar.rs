//! Face detection with OpenCV's Haar cascade, with the parameters of the `fer` package
//! (scale factor 1.1, 5 neighbours, faces of at least 50x50, `CASCADE_SCALE_IMAGE`), which the
//! reference results in `docs/perception.md` were measured with.

use std::path::{Path, PathBuf};

use opencv::core::{Mat, Rect, Size, Vector};
use opencv::objdetect::{CASCADE_SCALE_IMAGE, CascadeClassifier};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use serde::Serialize;

use crate::error::{OpencvContext, PerceptionError};

/// Where Debian's `opencv-data` installs the frontal-face cascade.
pub const DEFAULT_HAAR_CASCADE: &str = "/usr/share/opencv4/haarcascades/haarcascade_frontalface_default.xml";

/// A face in pixel coordinates of the image it was found in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct FaceBox {
    pub x: i32,
    pub y: i32,
    pub width: i32,
    pub height: i32,
}

impl FaceBox {
    pub fn area(&self) -> i64 {
        i64::from(self.width) * i64::from(self.height)
    }

    /// Intersection over union.
    pub fn iou(&self, other: &FaceBox) -> f64 {
        let x1 = self.x.max(other.x);
        let y1 = self.y.max(other.y);
        let x2 = (self.x + self.width).min(other.x + other.width);
        let y2 = (self.y + self.height).min(other.y + other.height);
        let inter = i64::from((x2 - x1).max(0)) * i64::from((y2 - y1).max(0));
        let union = self.area() + other.area() - inter;
        if union <= 0 { 0.0 } else { inter as f64 / union as f64 }
    }

    /// This box in a frame scaled by `factor` (a detection at reduced resolution, mapped back).
    pub fn scaled(&self, factor: f64, dx: i32, dy: i32) -> FaceBox {
        FaceBox {
            x: (f64::from(self.x) * factor).round() as i32 + dx,
            y: (f64::from(self.y) * factor).round() as i32 + dy,
            width: (f64::from(self.width) * factor).round() as i32,
            height: (f64::from(self.height) * factor).round() as i32,
        }
    }
}

impl From<Rect> for FaceBox {
    fn from(r: Rect) -> Self {
        Self { x: r.x, y: r.y, width: r.width, height: r.height }
    }
}

#[derive(Debug)]
pub struct HaarDetector {
    classifier: CascadeClassifier,
    cascade_path: PathBuf,
    pub scale_factor: f64,
    pub min_neighbors: i32,
    pub min_face_px: i32,
}

impl HaarDetector {
    /// Loads a cascade file; a missing or malformed file is an error naming it.
    pub fn open(cascade_path: &Path) -> Result<Self, PerceptionError> {
        if !cascade_path.is_file() {
            return Err(PerceptionError::BadFile {
                path: cascade_path.display().to_string(),
                reason: "no such cascade file (Debian package opencv-data installs the default one)".into(),
            });
        }
        let classifier =
            CascadeClassifier::new(cascade_path).context(|| format!("loading cascade {}", cascade_path.display()))?;
        // OpenCV reports a file it could not parse as an empty classifier, not as an error.
        if classifier.empty().context(|| "querying the cascade".into())? {
            return Err(PerceptionError::BadFile {
                path: cascade_path.display().to_string(),
                reason: "not a cascade OpenCV can read".into(),
            });
        }
        Ok(Self {
            classifier,
            cascade_path: cascade_path.to_path_buf(),
            scale_factor: 1.1,
            min_neighbors: 5,
            min_face_px: 50,
        })
    }

    pub fn cascade_path(&self) -> &Path {
        &self.cascade_path
    }

    /// Faces in an 8-bit BGR or grayscale image, largest first.
    pub fn detect(&mut self, image: &Mat) -> Result<Vec<FaceBox>, PerceptionError> {
        let gray = if image.channels() == 1 {
            image.clone()
        } else {
            let mut gray = Mat::default();
            imgproc::cvt_color_def(image, &mut gray, imgproc::COLOR_BGR2GRAY)
                .context(|| "converting to gray".into())?;
            gray
        };
        let mut found = Vector::<Rect>::new();
        let min = Size::new(self.min_face_px, self.min_face_px);
        self.classifier
            .detect_multi_scale(
                &gray,
                &mut found,
                self.scale_factor,
                self.min_neighbors,
                CASCADE_SCALE_IMAGE,
                min,
                Size::new(0, 0),
            )
            .context(|| "detectMultiScale".into())?;
        // detectMultiScale may return the same boxes in another order between calls.
        let mut faces: Vec<FaceBox> = found.iter().map(FaceBox::from).collect();
        faces.sort_by_key(|f| (std::cmp::Reverse(f.area()), f.x, f.y));
        Ok(faces)
    }

    /// Faces in an 8-bit grayscale image with the cascade's final-stage weight of each (higher
    /// is surer), largest first. `min_face_px` overrides the detector's minimum size.
    pub fn detect_scored(&mut self, image: &Mat, min_face_px: i32) -> Result<Vec<(FaceBox, f64)>, PerceptionError> {
        let gray = if image.channels() == 1 {
            image.clone()
        } else {
            let mut g = Mat::default();
            imgproc::cvt_color_def(image, &mut g, imgproc::COLOR_BGR2GRAY).context(|| "converting to gray".into())?;
            g
        };
        let mut found = Vector::<Rect>::new();
        let mut levels = Vector::<i32>::new();
        let mut weights = Vector::<f64>::new();
        let min = Size::new(min_face_px.max(1), min_face_px.max(1));
        self.classifier
            .detect_multi_scale3(
                &gray,
                &mut found,
                &mut levels,
                &mut weights,
                self.scale_factor,
                self.min_neighbors,
                CASCADE_SCALE_IMAGE,
                min,
                Size::new(0, 0),
                true,
            )
            .context(|| "detectMultiScale3".into())?;
        let mut faces: Vec<(FaceBox, f64)> = found
            .iter()
            .zip(weights.iter().chain(std::iter::repeat(0.0)))
            .map(|(r, w)| (FaceBox::from(r), w))
            .collect();
        faces.sort_by_key(|(f, _)| (std::cmp::Reverse(f.area()), f.x, f.y));
        Ok(faces)
    }

    /// Reads an image file and detects faces in it.
    pub fn detect_in_file(&mut self, image_path: &Path) -> Result<Vec<FaceBox>, PerceptionError> {
        let image = read_image(image_path)?;
        self.detect(&image)
    }
}

/// Reads an image as 8-bit BGR; an unreadable file is an error naming it.
pub fn read_image(path: &Path) -> Result<Mat, PerceptionError> {
    let image = imgcodecs::imread(path, imgcodecs::IMREAD_COLOR).context(|| format!("reading {}", path.display()))?;
    if image.empty() {
        return Err(PerceptionError::BadFile {
            path: path.display().to_string(),
            reason: "missing or not an image".into(),
        });
    }
    Ok(image)
}
