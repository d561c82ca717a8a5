//! The pipeline's speed on a video of a real face that moves and changes size: the face of a
//! fixture photograph, pasted over a textured background on a path that translates and scales
//! it, so that tracking and re-detection are both exercised. Capture is excluded; detection,
//! cropping and the model are in every frame's latency.

use opencv::core::{CV_8UC3, Mat, Rect, Scalar, Size};
use opencv::imgproc;
use opencv::prelude::*;
use serde::Serialize;

use crate::error::{OpencvContext, PerceptionError};
use crate::haar::HaarDetector;
use crate::pipeline::Perceiver;
use crate::source::Frame;
use crate::tracker::Located;

pub const BENCH_WIDTH_PX: i32 = 640;
pub const BENCH_HEIGHT_PX: i32 = 480;

/// `frames` 640x480 BGR frames: the largest face of `photo` (with some of its surroundings)
/// moving on a Lissajous path while its size swings between 0.55x and 1.1x.
pub fn moving_face_video(photo: &Mat, haar: &mut HaarDetector, frames: usize) -> Result<Vec<Mat>, PerceptionError> {
    let face = haar
        .detect(photo)?
        .into_iter()
        .next()
        .ok_or_else(|| PerceptionError::Frame("the bench photograph has no face the cascade finds".into()))?;
    // The face with a margin of half its size, clamped to the photograph.
    let margin = face.width / 2;
    let x1 = (face.x - margin).max(0);
    let y1 = (face.y - margin).max(0);
    let x2 = (face.x + face.width + margin).min(photo.cols());
    let y2 = (face.y + face.height + margin).min(photo.rows());
    let patch = Mat::roi(photo, Rect::new(x1, y1, x2 - x1, y2 - y1)).context(|| "cutting the face".into())?;
    let base = 220.0 / f64::from(patch.cols().max(1));
    let mut background = Mat::new_rows_cols_with_default(BENCH_HEIGHT_PX, BENCH_WIDTH_PX, CV_8UC3, Scalar::all(0.0))
        .context(|| "background".into())?;
    for y in 0..BENCH_HEIGHT_PX {
        for x in 0..BENCH_WIDTH_PX {
            let v = background.at_2d_mut::<opencv::core::Vec3b>(y, x).context(|| "background".into())?;
            let stripes = if (x / 40 + y / 40) % 2 == 0 { 40 } else { 0 };
            *v = opencv::core::Vec3b::from([(60 + stripes + y / 8) as u8, (90 + x / 10) as u8, (70 + stripes) as u8]);
        }
    }
    let mut out = Vec::with_capacity(frames);
    for i in 0..frames {
        let t = i as f64 / 30.0;
        let scale = base * (0.825 + 0.275 * (0.7 * t).sin());
        let mut scaled = Mat::default();
        let size = Size::new(
            ((f64::from(patch.cols()) * scale) as i32).max(8),
            ((f64::from(patch.rows()) * scale) as i32).max(8),
        );
        imgproc::resize(&patch, &mut scaled, size, 0.0, 0.0, imgproc::INTER_LINEAR).context(|| "scaling".into())?;
        let free_x = (BENCH_WIDTH_PX - size.width).max(0);
        let free_y = (BENCH_HEIGHT_PX - size.height).max(0);
        let x = (f64::from(free_x) * (0.5 + 0.45 * (0.9 * t).sin())) as i32;
        let y = (f64::from(free_y) * (0.5 + 0.45 * (1.3 * t + 0.5).cos())) as i32;
        let mut frame = background.try_clone().context(|| "frame".into())?;
        let mut target =
            Mat::roi_mut(&mut frame, Rect::new(x, y, size.width.min(BENCH_WIDTH_PX), size.height.min(BENCH_HEIGHT_PX)))
                .context(|| "placing the face".into())?;
        scaled.copy_to(&mut target).context(|| "placing the face".into())?;
        out.push(frame);
    }
    Ok(out)
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencyReport {
    pub frames: usize,
    /// Frames over the summed per-frame latencies.
    pub frames_per_s: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub face_found_fraction: f64,
    pub full_detection_frames: usize,
}

/// Runs `perceiver` over `frames` and summarises every frame's latency.
pub fn measure(perceiver: &mut Perceiver, frames: &[Mat]) -> Result<LatencyReport, PerceptionError> {
    let mut latencies = Vec::with_capacity(frames.len());
    let (mut faces, mut detections) = (0, 0);
    for (i, image) in frames.iter().enumerate() {
        let frame =
            Frame { image: image.clone(), index: i as u64, captured_at: std::time::SystemTime::now(), path: None };
        let sample = perceiver.process(&frame)?;
        latencies.push(sample.latency_ms);
        if let Some(face) = &sample.face {
            faces += 1;
            detections += usize::from(face.located == Located::Detected);
        }
    }
    let total_ms: f64 = latencies.iter().sum();
    let mut sorted = latencies.clone();
    sorted.sort_by(f64::total_cmp);
    let pct = |q: f64| sorted.get(((sorted.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(0.0);
    Ok(LatencyReport {
        frames: frames.len(),
        frames_per_s: if total_ms > 0.0 { frames.len() as f64 * 1e3 / total_ms } else { 0.0 },
        p50_ms: pct(0.5),
        p99_ms: pct(0.99),
        max_ms: sorted.last().copied().unwrap_or(0.0),
        face_found_fraction: if frames.is_empty() { 0.0 } else { faces as f64 / frames.len() as f64 },
        full_detection_frames: detections,
    })
}

/// Writes `frames` as a Motion-JPEG AVI at `fps` (OpenCV's own writer: no codec library
/// needed), so that a video of a moving face can stand in for a camera (`video:FILE`).
pub fn write_video(frames: &[Mat], path: &std::path::Path, fps: f64) -> Result<(), PerceptionError> {
    use opencv::videoio::{CAP_OPENCV_MJPEG, VideoWriter, VideoWriterTrait as _, VideoWriterTraitConst as _};
    let fail = |m: String| PerceptionError::Frame(format!("{}: {m}", path.display()));
    let first = frames.first().ok_or_else(|| fail("no frames to write".into()))?;
    let size = Size::new(first.cols(), first.rows());
    let fourcc = VideoWriter::fourcc('M', 'J', 'P', 'G').map_err(|e| fail(e.to_string()))?;
    let mut writer = VideoWriter::new_with_backend(path, CAP_OPENCV_MJPEG, fourcc, fps, size, true)
        .map_err(|e| fail(e.to_string()))?;
    if !writer.is_opened().map_err(|e| fail(e.to_string()))? {
        return Err(fail("OpenCV's MJPEG writer did not open".into()));
    }
    for frame in frames {
        writer.write(frame).map_err(|e| fail(e.to_string()))?;
    }
    writer.release().map_err(|e| fail(e.to_string()))
}
