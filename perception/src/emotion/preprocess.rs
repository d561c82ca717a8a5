//! fer's face preprocessing (`FER.detect_emotions`), generalised to any model input size:
//! pad the whole frame by 40 px with the mean of its bottom two rows, square the box, widen it
//! by 10 px on each side, crop (clamping as numpy slicing does), resize bilinearly, scale.

use opencv::core::{BORDER_CONSTANT, Mat, Rect, Scalar, Size};
use opencv::imgproc;
use opencv::prelude::*;

use super::ModelInput;
use crate::error::{OpencvContext, PerceptionError};
use crate::haar::FaceBox;

pub const PADDING_PX: i32 = 40;
pub const OFFSET_PX: i32 = 10;

/// A frame padded once, from which every face of that frame is cropped.
#[derive(Debug)]
pub struct PaddedFrame {
    gray: Mat,
    color: Option<Mat>,
}

fn pad(image: &Mat, value: f64) -> Result<Mat, PerceptionError> {
    let mut out = Mat::default();
    opencv::core::copy_make_border(
        image,
        &mut out,
        PADDING_PX,
        PADDING_PX,
        PADDING_PX,
        PADDING_PX,
        BORDER_CONSTANT,
        Scalar::all(value),
    )
    .context(|| "padding the frame".into())?;
    Ok(out)
}

impl PaddedFrame {
    /// `bgr`: the frame as captured (8-bit BGR or gray); `color` keeps a padded colour copy for
    /// three-channel models.
    pub fn new(bgr: &Mat, color: bool) -> Result<Self, PerceptionError> {
        let gray = if bgr.channels() == 1 {
            bgr.clone()
        } else {
            let mut g = Mat::default();
            imgproc::cvt_color_def(bgr, &mut g, imgproc::COLOR_BGR2GRAY).context(|| "converting to gray".into())?;
            g
        };
        if gray.rows() < 2 || gray.cols() < 1 {
            return Err(PerceptionError::Frame(format!("a {}x{} frame is too small", gray.cols(), gray.rows())));
        }
        let bottom = gray
            .row_range(&opencv::core::Range::new(gray.rows() - 2, gray.rows()).context(|| "range".into())?)
            .context(|| "bottom rows".into())?;
        let fill = opencv::core::mean_def(&bottom).context(|| "mean of the bottom rows".into())?[0];
        let color = if color && bgr.channels() == 3 { Some(pad(bgr, fill)?) } else { None };
        Ok(Self { gray: pad(&gray, fill)?, color })
    }

    /// The crop of `face` (frame coordinates) for `input`, as `[channels, height, width]` f32.
    pub fn crop(&self, face: FaceBox, input: &ModelInput) -> Result<Vec<f32>, PerceptionError> {
        let (mut x, mut y, mut w, mut h) = (face.x, face.y, face.width, face.height);
        // fer's `tosquare`.
        if h > w {
            let diff = h - w;
            x -= diff / 2;
            w += diff;
        } else if w > h {
            let diff = w - h;
            y -= diff / 2;
            h += diff;
        }
        let x1 = (x - OFFSET_PX + PADDING_PX).max(0);
        let y1 = (y - OFFSET_PX + PADDING_PX).max(0);
        let source = if input.channels == 3 { self.color.as_ref().unwrap_or(&self.gray) } else { &self.gray };
        let x2 = (x + w + OFFSET_PX + PADDING_PX).min(source.cols());
        let y2 = (y + h + OFFSET_PX + PADDING_PX).min(source.rows());
        if x2 <= x1 || y2 <= y1 {
            return Err(PerceptionError::Frame(format!("face box {face:?} lies outside the frame")));
        }
        let roi = Mat::roi(source, Rect::new(x1, y1, x2 - x1, y2 - y1)).context(|| "cropping the face".into())?;
        let mut resized = Mat::default();
        imgproc::resize(&roi, &mut resized, Size::new(input.width, input.height), 0.0, 0.0, imgproc::INTER_LINEAR)
            .context(|| "resizing the face".into())?;
        let channels = resized.channels() as usize;
        let bytes = resized.data_bytes().context(|| "reading the face crop".into())?;
        let (hw, c) = ((input.width * input.height) as usize, input.channels as usize);
        let mut out = vec![0.0; c * hw];
        for p in 0..hw {
            for ch in 0..c {
                let source_ch = if channels == 1 {
                    0
                } else if input.rgb {
                    2 - ch
                } else {
                    ch
                };
                out[ch * hw + p] = input.normalisation.apply(f32::from(bytes[p * channels + source_ch]), ch);
            }
        }
        Ok(out)
    }
}
