//! Rerun self-check: log scalars, an image, points and text to an `.rrd` file, then decode the
//! file and count what came back per entity.

use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::Path;

use rerun::external::re_log_types::LogMsg;
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("rerun: {0}")]
    Stream(#[from] rerun::RecordingStreamError),
    #[error("rerun: flushing {path}: {message}")]
    Flush { path: String, message: String },
    #[error("{path}: {message}")]
    Read { path: String, message: String },
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordingRoundTrip {
    pub path: String,
    pub bytes: u64,
    /// Rows per entity path, as decoded from the file.
    pub rows_by_entity: BTreeMap<String, usize>,
    pub scalars_logged: usize,
}

pub const SCALAR_ENTITY: &str = "selfcheck/scalar";
pub const IMAGE_ENTITY: &str = "selfcheck/image";
pub const POINTS_ENTITY: &str = "selfcheck/points";
pub const TEXT_ENTITY: &str = "selfcheck/log";

/// Writes the recording to `path` and reads it back.
pub fn save_and_read_back(path: &Path, scalars: usize) -> Result<RecordingRoundTrip, RecordingError> {
    let rec = rerun::RecordingStreamBuilder::new("blendlab_selfcheck").save(path)?;
    for step in 0..scalars {
        rec.set_time_sequence("step", step as i64);
        rec.log(SCALAR_ENTITY, &rerun::Scalars::single((step as f64 * 0.1).sin()))?;
    }
    let (width, height) = (32_u32, 16_u32);
    let pixels: Vec<u8> = (0..width * height).flat_map(|i| [(i % 256) as u8, 0, 255 - (i % 256) as u8]).collect();
    rec.log(IMAGE_ENTITY, &rerun::Image::from_rgb24(pixels, [width, height]))?;
    rec.log(POINTS_ENTITY, &rerun::Points2D::new([(0.0, 0.0), (1.0, 1.0), (2.0, 0.5)]))?;
    rec.log(TEXT_ENTITY, &rerun::TextLog::new("selfcheck complete"))?;
    rec.flush_blocking()
        .map_err(|e| RecordingError::Flush { path: path.display().to_string(), message: e.to_string() })?;
    drop(rec);

    let rows_by_entity = rows_by_entity(path)?;
    let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    Ok(RecordingRoundTrip { path: path.display().to_string(), bytes, rows_by_entity, scalars_logged: scalars })
}

/// Decodes an `.rrd` file and counts rows per entity path.
pub fn rows_by_entity(path: &Path) -> Result<BTreeMap<String, usize>, RecordingError> {
    let read_err = |message: String| RecordingError::Read { path: path.display().to_string(), message };
    let file = std::fs::File::open(path).map_err(|e| read_err(e.to_string()))?;
    let decoder =
        re_log_encoding::DecoderApp::decode_eager(BufReader::new(file)).map_err(|e| read_err(e.to_string()))?;
    let mut rows = BTreeMap::new();
    for msg in decoder {
        if let LogMsg::ArrowMsg(_, arrow) = msg.map_err(|e| read_err(e.to_string()))? {
            let chunk = rerun::log::Chunk::from_arrow_msg(&arrow).map_err(|e| read_err(e.to_string()))?;
            *rows.entry(chunk.entity_path().to_string()).or_insert(0) += chunk.num_rows();
        }
    }
    Ok(rows)
}
