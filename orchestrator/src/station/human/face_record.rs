//! Fig. 4 of the paper, kept on the station: at each training decision, the newest face crop
//! and what the agent decided, in `<dir>/<subject>/<session>/` (`d00007.png` and one line of
//! `decisions.jsonl` per decision). Opt-in, never published; `blendlab faces grid` lays a
//! session's record out as one image; `study forget` deletes a subject's directory.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use opencv::core::{Mat, Point, Scalar, Size, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use serde::{Deserialize, Serialize};

use super::camera::FaceCrop;
use blendlab_core::wire::protocol::DecisionBody;

#[derive(Debug, thiserror::Error)]
pub enum FaceRecordError {
    #[error("face record {path}: {message}")]
    Io { path: String, message: String },
}

fn io(path: &Path, e: impl std::fmt::Display) -> FaceRecordError {
    FaceRecordError::Io { path: path.display().to_string(), message: e.to_string() }
}

/// One line of `decisions.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaceRecordLine {
    pub decision_index: u64,
    pub game_step: u64,
    pub action: f32,
    pub controller: String,
    pub disturbed: bool,
    /// The crop's file beside this one; `None` when no face had been seen yet.
    pub image: Option<String>,
    pub probs: Option<[f32; 7]>,
    /// Seconds between the crop's capture and the decision.
    pub crop_age_s: Option<f64>,
}

#[derive(Debug)]
pub struct FaceRecorder {
    dir: PathBuf,
    lines: std::fs::File,
    pub recorded: u64,
}

/// A subject's face records under `root`.
pub fn subject_dir(root: &Path, subject: &str) -> PathBuf {
    root.join(subject)
}

/// Deletes every face record of `subject` under `root`; how many files went.
pub fn forget(root: &Path, subject: &str) -> Result<u64, FaceRecordError> {
    let dir = subject_dir(root, subject);
    if !blendlab_core::wire::protocol::valid_id(subject) || !dir.exists() {
        return Ok(0);
    }
    let mut files = 0;
    let mut stack = vec![dir.clone()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).map_err(|e| io(&d, e))? {
            let entry = entry.map_err(|e| io(&d, e))?;
            if entry.file_type().map_err(|e| io(&d, e))?.is_dir() {
                stack.push(entry.path());
            } else {
                files += 1;
            }
        }
    }
    std::fs::remove_dir_all(&dir).map_err(|e| io(&dir, e))?;
    Ok(files)
}

impl FaceRecorder {
    pub fn open(root: &Path, subject: &str, session: &str) -> Result<Self, FaceRecordError> {
        let dir = subject_dir(root, subject).join(session);
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        let path = dir.join("decisions.jsonl");
        let lines = std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(|e| io(&path, e))?;
        Ok(Self { dir, lines, recorded: 0 })
    }

    pub fn record(
        &mut self,
        decision: &DecisionBody,
        disturbed: bool,
        face: Option<&FaceCrop>,
        now_unix_s: f64,
    ) -> Result<(), FaceRecordError> {
        let image = match face {
            Some(face) => {
                let name = format!("d{:05}.png", decision.decision_index);
                let path = self.dir.join(&name);
                let written = imgcodecs::imwrite(&path, &face.image, &Vector::new()).map_err(|e| io(&path, e))?;
                if !written {
                    return Err(io(&path, "not written"));
                }
                Some(name)
            }
            None => None,
        };
        let line = FaceRecordLine {
            decision_index: decision.decision_index,
            game_step: decision.game_step,
            action: decision.action,
            controller: decision.controller.clone(),
            disturbed,
            image,
            probs: face.map(|f| f.probs),
            crop_age_s: face.map(|f| now_unix_s - f.captured_at_s),
        };
        let path = self.dir.join("decisions.jsonl");
        let mut text = serde_json::to_vec(&line).map_err(|e| io(&path, e))?;
        text.push(b'\n');
        self.lines.write_all(&text).map_err(|e| io(&path, e))?;
        self.recorded += 1;
        Ok(())
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

/// The session's record as one image: a row of tiles per `columns` decisions, each the face
/// (96x96) over its decision index, who was given control, and whether the fog was on.
pub fn grid(session_dir: &Path, columns: usize, out: &Path) -> Result<usize, FaceRecordError> {
    const TILE: i32 = 96;
    const LABEL: i32 = 34;
    let path = session_dir.join("decisions.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| io(&path, e))?;
    let mut lines = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let parsed: FaceRecordLine =
            serde_json::from_str(line).map_err(|e| io(&path, format!("line {}: {e}", i + 1)))?;
        lines.push(parsed);
    }
    if lines.is_empty() {
        return Err(io(&path, "no decisions recorded"));
    }
    let columns = columns.max(1);
    let rows = lines.len().div_ceil(columns);
    let cv = |e: opencv::Error| io(out, e);
    let mut canvas = Mat::new_rows_cols_with_default(
        rows as i32 * (TILE + LABEL),
        columns as i32 * TILE,
        opencv::core::CV_8UC3,
        Scalar::all(30.0),
    )
    .map_err(cv)?;
    for (i, line) in lines.iter().enumerate() {
        let (x, y) = ((i % columns) as i32 * TILE, (i / columns) as i32 * (TILE + LABEL));
        if let Some(name) = &line.image {
            let face = imgcodecs::imread(session_dir.join(name), imgcodecs::IMREAD_COLOR).map_err(cv)?;
            if !face.empty() {
                let mut tile = Mat::default();
                imgproc::resize(&face, &mut tile, Size::new(TILE, TILE), 0.0, 0.0, imgproc::INTER_AREA).map_err(cv)?;
                let mut target = Mat::roi_mut(&mut canvas, opencv::core::Rect::new(x, y, TILE, TILE)).map_err(cv)?;
                tile.copy_to(&mut target).map_err(cv)?;
            }
        }
        // BGR: green for the person, orange for the autopilot.
        let colour = if line.controller == "human" {
            Scalar::new(90.0, 220.0, 0.0, 0.0)
        } else {
            Scalar::new(0.0, 170.0, 255.0, 0.0)
        };
        let label = format!("{} {}", line.decision_index, if line.controller == "human" { "human" } else { "auto" });
        let put = |img: &mut Mat, s: &str, dy: i32, c: Scalar| {
            imgproc::put_text(
                img,
                s,
                Point::new(x + 4, y + TILE + dy),
                imgproc::FONT_HERSHEY_SIMPLEX,
                0.4,
                c,
                1,
                imgproc::LINE_AA,
                false,
            )
        };
        put(&mut canvas, &label, 13, colour).map_err(cv)?;
        let fog = if line.disturbed { "fog" } else { "clear" };
        put(&mut canvas, &format!("{fog} a={:+.2}", line.action), 28, Scalar::all(200.0)).map_err(cv)?;
    }
    if let Some(parent) = out.parent() {
        std::fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
    }
    if !imgcodecs::imwrite(out, &canvas, &Vector::new()).map_err(cv)? {
        return Err(io(out, "not written"));
    }
    Ok(lines.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decision(index: u64, controller: &str) -> DecisionBody {
        DecisionBody {
            decision_index: index,
            game_step: index * 50,
            action: if controller == "human" { 0.4 } else { -0.4 },
            controller: controller.into(),
            policy_version: 1,
            stale_emotion: false,
        }
    }

    #[test]
    fn a_record_lays_out_as_a_grid_and_forgetting_the_subject_deletes_it() {
        let root = tempfile::tempdir().expect("dir");
        let mut recorder = FaceRecorder::open(root.path(), "p01", "p01-a1").expect("open");
        let image =
            Mat::new_rows_cols_with_default(64, 48, opencv::core::CV_8UC3, Scalar::new(40.0, 120.0, 200.0, 0.0))
                .expect("mat");
        let face = FaceCrop { image, probs: [0.0, 0.0, 0.0, 0.9, 0.0, 0.0, 0.1], captured_at_s: 99.5 };
        recorder.record(&decision(0, "autopilot"), false, None, 100.0).expect("no face yet");
        recorder.record(&decision(1, "human"), true, Some(&face), 100.0).expect("record");
        let dir = recorder.dir().to_path_buf();
        let lines: Vec<FaceRecordLine> = std::fs::read_to_string(dir.join("decisions.jsonl"))
            .expect("lines")
            .lines()
            .map(|l| serde_json::from_str(l).expect("line"))
            .collect();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0].image, None);
        assert_eq!(lines[1].image.as_deref(), Some("d00001.png"));
        assert_eq!(lines[1].crop_age_s, Some(0.5));
        let out = dir.join("grid.png");
        assert_eq!(grid(&dir, 10, &out).expect("grid"), 2);
        let laid_out = imgcodecs::imread(&out, imgcodecs::IMREAD_COLOR).expect("read");
        assert_eq!((laid_out.cols(), laid_out.rows()), (960, 130), "ten columns of 96 px, one row of 96 + 34");
        std::fs::create_dir_all(subject_dir(root.path(), "p02")).expect("another subject");
        assert_eq!(forget(root.path(), "p01").expect("forget"), 3, "the crop, the lines and the grid");
        assert!(!subject_dir(root.path(), "p01").exists());
        assert!(subject_dir(root.path(), "p02").exists(), "only that subject");
        assert_eq!(forget(root.path(), "../p02").expect("a hostile id"), 0);
    }
}
