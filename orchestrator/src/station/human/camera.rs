//! The camera's thread: frames through the perception pipeline at the camera's own rate, each
//! sample published on the station's emotion key (where the session reads its newest one, as
//! from a `perceive --publish` process), the newest face crop kept for the face record, and a
//! thumbnail with the face box for the experimenter's corner. Frames and crops never leave the
//! process: only probabilities are published.
//!
//! A video file or an image directory stands in for a camera: it is read at the camera's
//! rate, not as fast as it decodes, and starts again at its end.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use blendlab_perception::pipeline::Perceiver;
use blendlab_perception::source::{CameraSettings, SourceSpec, open_source};
use opencv::core::{Mat, Rect, Scalar, Size};
use opencv::imgproc;
use opencv::prelude::*;

use super::window::{CameraCorner, THUMB_H_PX, THUMB_W_PX};
use crate::station::emotion_slot::EmotionPublisher;

/// The newest face the camera saw: the crop (8-bit BGR) and its probabilities.
#[derive(Debug, Clone)]
pub struct FaceCrop {
    pub image: Mat,
    pub probs: [f32; 7],
    pub captured_at_s: f64,
}

#[derive(Debug, Default)]
pub struct CameraShared {
    pub newest_face: Mutex<Option<FaceCrop>>,
    pub frames: AtomicU64,
    pub faces: AtomicU64,
    pub published: AtomicU64,
    /// The source failed for good: the station is flying on stale samples (the autopilot).
    pub failed: Mutex<Option<String>>,
}

pub type PerceiverFactory = Box<dyn FnOnce() -> Result<Perceiver, String> + Send>;

pub struct CameraThread {
    pub shared: Arc<CameraShared>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl std::fmt::Debug for CameraThread {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraThread").field("frames", &self.shared.frames.load(Ordering::Relaxed)).finish()
    }
}

impl CameraThread {
    /// Starts reading `spec`; `corner`, when given, gets the thumbnail and probabilities.
    pub fn start(
        spec: SourceSpec,
        settings: CameraSettings,
        perceiver: PerceiverFactory,
        mut publisher: Option<EmotionPublisher>,
        corner: Option<Arc<Mutex<Option<CameraCorner>>>>,
    ) -> Result<Self, String> {
        let shared = Arc::new(CameraShared::default());
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (shared, stop) = (shared.clone(), stop.clone());
            std::thread::Builder::new()
                .name("camera".into())
                .spawn(move || {
                    // One core at most, and the game's and the window's threads first: a late
                    // camera frame only ages a sample, a late game frame is seen.
                    if let Err(e) = thread_priority::set_current_thread_priority(thread_priority::ThreadPriority::Min) {
                        tracing::warn!(
                            "camera: could not lower its thread's priority ({e:?}); frame pacing may suffer"
                        );
                    }
                    tch::set_num_threads(1);
                    let _ = blendlab_perception::set_opencv_threads(1);
                    let outcome =
                        read_loop(&spec, settings, perceiver, publisher.as_mut(), corner.as_deref(), &shared, &stop);
                    if let Err(e) = outcome {
                        tracing::warn!("camera {spec:?}: {e}; the station flies on stale samples (the autopilot)");
                        if let Ok(mut failed) = shared.failed.lock() {
                            *failed = Some(e);
                        }
                    }
                })
                .map_err(|e| e.to_string())?
        };
        Ok(Self { shared, stop, thread: Some(thread) })
    }

    pub fn newest_face(&self) -> Option<FaceCrop> {
        self.shared.newest_face.lock().ok().and_then(|f| f.clone())
    }
}

impl Drop for CameraThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn read_loop(
    spec: &SourceSpec,
    settings: CameraSettings,
    perceiver: PerceiverFactory,
    mut publisher: Option<&mut EmotionPublisher>,
    corner: Option<&Mutex<Option<CameraCorner>>>,
    shared: &CameraShared,
    stop: &AtomicBool,
) -> Result<(), String> {
    let mut perceiver = perceiver()?;
    let mut source = open_source(spec, settings).map_err(|e| e.to_string())?;
    let live = matches!(spec, SourceSpec::Camera(_));
    let period = Duration::from_secs_f64(1.0 / settings.frames_per_s.max(1.0));
    let mut next = Instant::now();
    let mut failures = 0;
    while !stop.load(Ordering::Relaxed) {
        let frame = match source.next_frame() {
            Ok(Some(frame)) => frame,
            Ok(None) if !live => {
                source = open_source(spec, settings).map_err(|e| e.to_string())?;
                continue;
            }
            Ok(None) => return Err("the camera stopped delivering".into()),
            Err(e) => {
                failures += 1;
                if failures > 5 {
                    return Err(e.to_string());
                }
                std::thread::sleep(Duration::from_millis(200 * failures));
                let _ = source.reopen();
                continue;
            }
        };
        failures = 0;
        let sample = perceiver.process(&frame).map_err(|e| e.to_string())?;
        shared.frames.fetch_add(1, Ordering::Relaxed);
        let probs = sample.probs.map(|p| p.0);
        if let Some(publisher) = publisher.as_deref_mut() {
            publisher.publish(probs, &sample.model_id, sample.captured_at_s).map_err(|e| e.to_string())?;
            shared.published.fetch_add(1, Ordering::Relaxed);
        }
        let face = sample.face.as_ref().map(|f| Rect::new(f.x, f.y, f.width, f.height));
        if let (Some(rect), Some(probs)) = (face, probs) {
            shared.faces.fetch_add(1, Ordering::Relaxed);
            let bounds = Rect::new(0, 0, frame.image.cols(), frame.image.rows());
            let rect = rect & bounds;
            if rect.width > 0
                && rect.height > 0
                && let Ok(roi) = Mat::roi(&frame.image, rect)
                && let Ok(image) = roi.try_clone()
                && let Ok(mut newest) = shared.newest_face.lock()
            {
                *newest = Some(FaceCrop { image, probs, captured_at_s: sample.captured_at_s });
            }
        }
        if let Some(corner) = corner {
            let thumbnail_rgb = thumbnail(&frame.image, face).unwrap_or_default();
            let version = shared.frames.load(Ordering::Relaxed);
            if let Ok(mut c) = corner.lock() {
                *c = Some(CameraCorner { thumbnail_rgb, probs, version });
            }
        }
        if !live {
            next += period;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                next = now;
            }
        }
    }
    Ok(())
}

fn thumbnail(image: &Mat, face: Option<Rect>) -> Result<Vec<u8>, opencv::Error> {
    let mut small = Mat::default();
    imgproc::resize(image, &mut small, Size::new(THUMB_W_PX as i32, THUMB_H_PX as i32), 0.0, 0.0, imgproc::INTER_AREA)?;
    if let Some(f) = face {
        let (sx, sy) = (THUMB_W_PX as f64 / f64::from(image.cols()), THUMB_H_PX as f64 / f64::from(image.rows()));
        let r = Rect::new(
            (f64::from(f.x) * sx) as i32,
            (f64::from(f.y) * sy) as i32,
            (f64::from(f.width) * sx) as i32,
            (f64::from(f.height) * sy) as i32,
        );
        imgproc::rectangle(&mut small, r, Scalar::new(0.0, 255.0, 0.0, 0.0), 1, imgproc::LINE_8, 0)?;
    }
    let mut rgb = Mat::default();
    imgproc::cvt_color_def(&small, &mut rgb, imgproc::COLOR_BGR2RGB)?;
    Ok(rgb.data_bytes()?.to_vec())
}
