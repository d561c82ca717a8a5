//! The game window: its own thread (an X11 window belongs to the thread that made it), showing
//! the newest screen the session sent (a game frame with its heads-up display, or a text screen
//! between trials) as soon as it arrives, and writing what the keyboard does into [`Keys`].
//! Works under X11 and Xvfb (minifb over Xlib).
//!
//! Frame pacing is measured here, where it is seen: the interval between consecutive game
//! frames put on screen.

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use minifb::{Key, Window, WindowOptions};
use opencv::core::{Mat, Point, Rect, Scalar};
use opencv::imgproc;
use opencv::prelude::*;

use blendlab_core::subjects::keyboard::Keys;
use blendlab_env::render::{HEIGHT_PX, WIDTH_PX};

/// Window size: the game's 600x400 frame with a status strip below it.
pub const STRIP_PX: usize = 40;
pub const WINDOW_W_PX: usize = WIDTH_PX;
pub const WINDOW_H_PX: usize = HEIGHT_PX + STRIP_PX;

#[derive(Debug, thiserror::Error)]
pub enum WindowError {
    #[error("the game window: {0} (is DISPLAY set to an X server? under CI: xvfb-run)")]
    Open(String),
    #[error("the game window: drawing: {0}")]
    Draw(String),
}

/// What the heads-up display says over a game frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Hud {
    pub subject: String,
    pub phase: String,
    pub autopilot_flies: bool,
    pub seconds_left: f64,
    pub landings: u64,
    pub crashes: u64,
    pub stale_emotion: bool,
}

/// The camera's corner for the experimenter: a thumbnail with the face box, and the newest
/// probabilities.
#[derive(Debug, Clone, Default)]
pub struct CameraCorner {
    /// 8-bit RGB, `THUMB_W_PX` x `THUMB_H_PX`.
    pub thumbnail_rgb: Vec<u8>,
    pub probs: Option<[f32; 7]>,
    /// Counts up with every camera frame: the window redraws the corner only when it changed.
    pub version: u64,
}

pub const THUMB_W_PX: usize = 160;
pub const THUMB_H_PX: usize = 120;

#[derive(Debug, Clone)]
pub enum Screen {
    /// A game frame (8-bit RGB, 600x400) as the operator sees it.
    Game { rgb: Vec<u8>, fogged: bool, hud: Hud },
    /// Between trials: a title and lines of text.
    Text { title: String, lines: Vec<String> },
}

/// The newest screen, waiting for the window's thread.
#[derive(Debug, Default)]
struct Slot {
    screen: Mutex<(u64, Option<Screen>)>,
    arrived: Condvar,
}

/// What the window saw, for the station's report.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct WindowStats {
    pub frames_presented: u64,
    pub fog_frames_presented: u64,
    pub clear_frames_presented: u64,
    /// Screens sent that the window never showed (a newer one arrived first).
    pub frames_skipped: u64,
    /// Milliseconds between consecutive game frames put on screen.
    #[serde(skip)]
    pub frame_intervals_ms: Vec<f64>,
    pub screenshots: Vec<String>,
}

/// Where the window saves what it shows: the first fog frame and the first clear frame after
/// `after_frames` game frames (so the display has settled), as PNG.
#[derive(Debug, Clone)]
pub struct ScreenshotPlan {
    pub dir: PathBuf,
    pub after_frames: u64,
}

pub struct GameWindow {
    slot: Arc<Slot>,
    stats: Arc<Mutex<WindowStats>>,
    corner: Arc<Mutex<Option<CameraCorner>>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<(), WindowError>>>,
    sent: u64,
}

impl std::fmt::Debug for GameWindow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GameWindow").field("sent", &self.sent).finish()
    }
}

/// Intervals kept for the report (an hour at 50 frames/s).
const MAX_INTERVALS: usize = 200_000;

impl GameWindow {
    /// Opens the window (on its own thread) and waits until it is up.
    pub fn open(title: &str, keys: Arc<Keys>, screenshots: Option<ScreenshotPlan>) -> Result<Self, WindowError> {
        let slot = Arc::new(Slot::default());
        let stats = Arc::new(Mutex::new(WindowStats::default()));
        let corner: Arc<Mutex<Option<CameraCorner>>> = Arc::default();
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (ready_tx, ready) = std::sync::mpsc::channel();
        let thread = {
            let (slot, stats, corner, stop, title) =
                (slot.clone(), stats.clone(), corner.clone(), stop.clone(), title.to_string());
            std::thread::Builder::new()
                .name("game-window".into())
                .spawn(move || {
                    let window = Window::new(&title, WINDOW_W_PX, WINDOW_H_PX, WindowOptions::default());
                    let mut window = match window {
                        Ok(w) => {
                            let _ = ready_tx.send(Ok(()));
                            w
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e.to_string()));
                            return Ok(());
                        }
                    };
                    // The session paces the frames; the window must not add its own limit.
                    window.set_target_fps(0);
                    window.set_input_callback(Box::new(KeyEvents { keys: keys.clone() }));
                    present_loop(&mut window, &slot, &stats, &corner, &keys, &stop, screenshots)
                })
                .map_err(|e| WindowError::Open(e.to_string()))?
        };
        match ready.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(WindowError::Open(e)),
            Err(_) => return Err(WindowError::Open("no window within 10 s".into())),
        }
        Ok(Self { slot, stats, corner, stop, thread: Some(thread), sent: 0 })
    }

    /// Replaces whatever the window has not shown yet by `screen`.
    pub fn show(&mut self, screen: Screen) {
        self.sent += 1;
        if let Ok(mut slot) = self.slot.screen.lock() {
            if slot.1.is_some()
                && let Ok(mut stats) = self.stats.lock()
            {
                stats.frames_skipped += 1;
            }
            *slot = (self.sent, Some(screen));
            self.slot.arrived.notify_all();
        }
    }

    pub fn corner_handle(&self) -> Arc<Mutex<Option<CameraCorner>>> {
        self.corner.clone()
    }

    pub fn stats(&self) -> WindowStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Closes the window and reports what it showed.
    pub fn close(mut self) -> Result<WindowStats, WindowError> {
        self.stop.store(true, Ordering::Relaxed);
        self.slot.arrived.notify_all();
        if let Some(thread) = self.thread.take() {
            thread.join().map_err(|_| WindowError::Draw("the window's thread panicked".into()))??;
        }
        Ok(self.stats())
    }
}

impl Drop for GameWindow {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.slot.arrived.notify_all();
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// What is drawn with OpenCV only when it changes: the status strip and the camera corner,
/// kept as window words and copied over each frame.
#[derive(Default)]
struct Overlays {
    strip_text: Option<(String, String, bool)>,
    strip: Vec<u32>,
    corner_version: u64,
    corner: Vec<u32>,
}

const CORNER_W_PX: usize = THUMB_W_PX;
const CORNER_H_PX: usize = THUMB_H_PX + 112;

fn present_loop(
    window: &mut Window,
    slot: &Slot,
    stats: &Mutex<WindowStats>,
    corner: &Mutex<Option<CameraCorner>>,
    keys: &Keys,
    stop: &std::sync::atomic::AtomicBool,
    screenshots: Option<ScreenshotPlan>,
) -> Result<(), WindowError> {
    let mut buffer = vec![0u32; WINDOW_W_PX * WINDOW_H_PX];
    let mut overlays = Overlays::default();
    let mut shown = 0u64;
    let mut last_game_frame: Option<Instant> = None;
    let (mut fog_shot, mut clear_shot) = (false, false);
    while !stop.load(Ordering::Relaxed) {
        let next = {
            let guard = slot.screen.lock().map_err(|_| WindowError::Draw("screen slot poisoned".into()))?;
            // Events are pumped at least every 10 ms, a new screen is shown at once.
            let (mut guard, _) = slot
                .arrived
                .wait_timeout_while(guard, Duration::from_millis(10), |s| s.0 == shown && !stop.load(Ordering::Relaxed))
                .map_err(|_| WindowError::Draw("screen slot poisoned".into()))?;
            if guard.0 != shown {
                shown = guard.0;
                guard.1.take()
            } else {
                None
            }
        };
        match next {
            Some(Screen::Game { rgb, fogged, hud }) => {
                let corner = corner.lock().ok().and_then(|c| c.clone());
                draw_game(&rgb, &hud, corner.as_ref(), &mut overlays, &mut buffer)?;
                window
                    .update_with_buffer(&buffer, WINDOW_W_PX, WINDOW_H_PX)
                    .map_err(|e| WindowError::Draw(e.to_string()))?;
                let now = Instant::now();
                let Ok(mut s) = stats.lock() else { continue };
                if let Some(before) = last_game_frame
                    && s.frame_intervals_ms.len() < MAX_INTERVALS
                {
                    s.frame_intervals_ms.push((now - before).as_secs_f64() * 1e3);
                }
                last_game_frame = Some(now);
                s.frames_presented += 1;
                if fogged {
                    s.fog_frames_presented += 1;
                } else {
                    s.clear_frames_presented += 1;
                }
                if let Some(plan) = &screenshots
                    && s.frames_presented > plan.after_frames
                    && ((fogged && !fog_shot) || (!fogged && !clear_shot))
                {
                    let name = if fogged { "window-fog.png" } else { "window-clear.png" };
                    let path = plan.dir.join(name);
                    save_png(&buffer, &path)?;
                    s.screenshots.push(path.display().to_string());
                    if fogged {
                        fog_shot = true;
                    } else {
                        clear_shot = true;
                    }
                }
            }
            Some(text_screen) => {
                let composed = compose_text(&text_screen)?;
                blendlab_env::render::rgb_to_0rgb(composed.data_bytes().map_err(cv)?, &mut buffer);
                window
                    .update_with_buffer(&buffer, WINDOW_W_PX, WINDOW_H_PX)
                    .map_err(|e| WindowError::Draw(e.to_string()))?;
                last_game_frame = None;
            }
            None => window.update(),
        }
        read_keys(window, keys);
    }
    Ok(())
}

/// Presses as events, so that one is never missed: a press and its release can both arrive
/// between two polls of the key states (a quick tap, or a synthetic key event).
struct KeyEvents {
    keys: Arc<Keys>,
}

impl minifb::InputCallback for KeyEvents {
    fn add_char(&mut self, _uni_char: u32) {}

    fn set_key_state(&mut self, key: Key, down: bool) {
        if !down {
            return;
        }
        match key {
            Key::Space => self.keys.press_start(),
            Key::P => {
                self.keys.paused.fetch_xor(true, Ordering::Relaxed);
            }
            Key::Escape => self.keys.abort.store(true, Ordering::Relaxed),
            _ => {}
        }
    }
}

/// The held keys, polled after every update.
fn read_keys(window: &Window, keys: &Keys) {
    if !window.is_open() {
        keys.abort.store(true, Ordering::Relaxed);
        return;
    }
    let down = |k: Key| window.is_key_down(k);
    keys.up.store(down(Key::Up) || down(Key::W), Ordering::Relaxed);
    keys.left.store(down(Key::Left) || down(Key::A), Ordering::Relaxed);
    keys.right.store(down(Key::Right) || down(Key::D), Ordering::Relaxed);
}

/// A black 8-bit RGB image.
fn black(rows: usize, cols: usize) -> Result<Mat, WindowError> {
    Mat::new_rows_cols_with_default(rows as i32, cols as i32, opencv::core::CV_8UC3, Scalar::all(0.0)).map_err(cv)
}

fn cv(e: opencv::Error) -> WindowError {
    WindowError::Draw(e.to_string())
}

const WHITE: (f64, f64, f64) = (255.0, 255.0, 255.0);

fn rgb(c: (f64, f64, f64)) -> Scalar {
    Scalar::new(c.0, c.1, c.2, 0.0)
}

fn text(img: &mut Mat, s: &str, x: i32, y: i32, scale: f64, color: (f64, f64, f64)) -> Result<(), WindowError> {
    imgproc::put_text(
        img,
        s,
        Point::new(x, y),
        imgproc::FONT_HERSHEY_SIMPLEX,
        scale,
        rgb(color),
        1,
        imgproc::LINE_AA,
        false,
    )
    .map_err(cv)
}

/// A game frame with its strip (and the camera corner) into the window's words.
fn draw_game(
    frame: &[u8],
    hud: &Hud,
    corner: Option<&CameraCorner>,
    overlays: &mut Overlays,
    buffer: &mut [u32],
) -> Result<(), WindowError> {
    let game = WIDTH_PX * HEIGHT_PX;
    if frame.len() == game * 3 {
        blendlab_env::render::rgb_to_0rgb(frame, &mut buffer[..game]);
    }
    let who = if hud.autopilot_flies { "AUTOPILOT" } else { "YOU FLY" };
    let status = format!(
        "{} {}   {:>3.0} s left   landed {}  crashed {}{}",
        hud.subject,
        hud.phase,
        hud.seconds_left.max(0.0).ceil(),
        hud.landings,
        hud.crashes,
        if hud.stale_emotion { "   no face" } else { "" }
    );
    let key = (who.to_string(), status, hud.autopilot_flies);
    if overlays.strip_text.as_ref() != Some(&key) {
        let mut strip = black(STRIP_PX, WINDOW_W_PX)?;
        let colour = if hud.autopilot_flies { (255.0, 170.0, 0.0) } else { (0.0, 220.0, 90.0) };
        text(&mut strip, &key.0, 10, 27, 0.7, colour)?;
        text(&mut strip, &key.1, 150, 27, 0.5, WHITE)?;
        overlays.strip = vec![0; STRIP_PX * WINDOW_W_PX];
        blendlab_env::render::rgb_to_0rgb(strip.data_bytes().map_err(cv)?, &mut overlays.strip);
        overlays.strip_text = Some(key);
    }
    buffer[game..game + overlays.strip.len()].copy_from_slice(&overlays.strip);
    if let Some(corner) = corner {
        if overlays.corner.is_empty() || overlays.corner_version != corner.version {
            overlays.corner = draw_corner(corner)?;
            overlays.corner_version = corner.version;
        }
        let x0 = WIDTH_PX - CORNER_W_PX - 6;
        for row in 0..CORNER_H_PX {
            let to = (6 + row) * WINDOW_W_PX + x0;
            buffer[to..to + CORNER_W_PX].copy_from_slice(&overlays.corner[row * CORNER_W_PX..(row + 1) * CORNER_W_PX]);
        }
    }
    Ok(())
}

/// A text screen, 8-bit RGB, `WINDOW_W_PX` x `WINDOW_H_PX`.
fn compose_text(screen: &Screen) -> Result<Mat, WindowError> {
    let mut img = black(WINDOW_H_PX, WINDOW_W_PX)?;
    if let Screen::Text { title, lines } = screen {
        text(&mut img, title, 30, 80, 1.0, WHITE)?;
        for (i, line) in lines.iter().enumerate() {
            text(&mut img, line, 30, 130 + 28 * i as i32, 0.55, (210.0, 210.0, 210.0))?;
        }
    }
    Ok(img)
}

/// The camera corner as window words, `CORNER_W_PX` x `CORNER_H_PX`.
fn draw_corner(corner: &CameraCorner) -> Result<Vec<u32>, WindowError> {
    let mut img = black(CORNER_H_PX, CORNER_W_PX)?;
    if corner.thumbnail_rgb.len() == THUMB_W_PX * THUMB_H_PX * 3 {
        let bytes = img.data_bytes_mut().map_err(cv)?;
        bytes[..corner.thumbnail_rgb.len()].copy_from_slice(&corner.thumbnail_rgb);
    }
    if let Some(probs) = corner.probs {
        for (i, (name, p)) in blendlab_perception::emotion::EMOTION_CLASSES.iter().zip(probs).enumerate() {
            let y = (THUMB_H_PX + 14 + 14 * i) as i32;
            let width = (f64::from(p) * 80.0) as i32;
            imgproc::rectangle(
                &mut img,
                Rect::new(70, y - 9, width.max(1), 9),
                rgb((0.0, 200.0, 255.0)),
                -1,
                imgproc::LINE_8,
                0,
            )
            .map_err(cv)?;
            text(&mut img, name, 2, y, 0.35, WHITE)?;
        }
    }
    let mut words = vec![0u32; CORNER_W_PX * CORNER_H_PX];
    blendlab_env::render::rgb_to_0rgb(img.data_bytes().map_err(cv)?, &mut words);
    Ok(words)
}

fn save_png(buffer: &[u32], path: &std::path::Path) -> Result<(), WindowError> {
    // Window words back to BGR, as OpenCV writes them.
    let bgr: Vec<u8> =
        buffer.iter().flat_map(|w| [(w & 0xFF) as u8, ((w >> 8) & 0xFF) as u8, ((w >> 16) & 0xFF) as u8]).collect();
    let flat = Mat::from_slice(&bgr).map_err(cv)?;
    let image = flat.reshape(3, WINDOW_H_PX as i32).map_err(cv)?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| WindowError::Draw(format!("{}: {e}", dir.display())))?;
    }
    let ok = opencv::imgcodecs::imwrite(path, &image, &opencv::core::Vector::new()).map_err(cv)?;
    if !ok {
        return Err(WindowError::Draw(format!("{}: not written", path.display())));
    }
    Ok(())
}
