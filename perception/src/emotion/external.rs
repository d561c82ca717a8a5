//! Emotion models from outside: a TorchScript module through `tch::CModule`, or an ONNX model
//! through OpenCV's DNN module, each with a sidecar (`<model>.json`) that says what it takes.

use std::path::{Path, PathBuf};

use opencv::core::Mat;
use opencv::dnn;
use opencv::prelude::*;
use tch::{Device, Tensor};

use super::sidecar::{ModelOutput, Sidecar};
use super::{EmotionModel, EmotionProbs, ModelInput, to_canonical};
use crate::error::{OpencvContext, PerceptionError};

/// `model.pt` -> `model.json`, unless a sidecar path is given.
pub fn sidecar_path(model: &Path, sidecar: Option<&Path>) -> PathBuf {
    sidecar.map_or_else(|| model.with_extension("json"), Path::to_path_buf)
}

fn model_error(id: &str, reason: impl ToString) -> PerceptionError {
    PerceptionError::Model { model: id.into(), reason: reason.to_string() }
}

fn check_rows(id: &str, values: &[f32], n: usize) -> Result<(), PerceptionError> {
    if values.len() != n * 7 {
        return Err(model_error(id, format!("{} outputs for {n} faces; 7 per face expected", values.len())));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(model_error(id, "outputs that are not finite"));
    }
    Ok(())
}

fn flatten(crops: &[Vec<f32>], input: &ModelInput, id: &str) -> Result<Vec<f32>, PerceptionError> {
    let per = (input.channels * input.width * input.height) as usize;
    if crops.iter().any(|c| c.len() != per) {
        return Err(model_error(id, format!("crops must be {}x{}x{}", input.channels, input.height, input.width)));
    }
    Ok(crops.iter().flat_map(|c| c.iter().copied()).collect())
}

/// Runs a batch `[n, channels, height, width]` through a model; seven values per face back.
pub trait Runner {
    fn run(&mut self, flat: &[f32], shape: [i64; 4], id: &str) -> Result<Vec<f32>, PerceptionError>;
}

/// A model described by its sidecar, whatever runs it.
#[derive(Debug)]
pub struct ExternalModel<R> {
    runner: R,
    sidecar: Sidecar,
    classes: [usize; 7],
    input: ModelInput,
}

impl<R> ExternalModel<R> {
    fn new(runner: R, sidecar: Sidecar) -> Result<Self, PerceptionError> {
        let classes = sidecar.class_indices().map_err(|r| model_error(&sidecar.model_id, r))?;
        Ok(Self { runner, input: sidecar.model_input(), classes, sidecar })
    }
}

impl<R: Runner> EmotionModel for ExternalModel<R> {
    fn id(&self) -> &str {
        &self.sidecar.model_id
    }

    fn input(&self) -> &ModelInput {
        &self.input
    }

    fn predict(&mut self, crops: &[Vec<f32>]) -> Result<Vec<EmotionProbs>, PerceptionError> {
        if crops.is_empty() {
            return Ok(Vec::new());
        }
        let flat = flatten(crops, &self.input, &self.sidecar.model_id)?;
        let shape = [
            crops.len() as i64,
            i64::from(self.input.channels),
            i64::from(self.input.height),
            i64::from(self.input.width),
        ];
        let values = self.runner.run(&flat, shape, &self.sidecar.model_id)?;
        check_rows(&self.sidecar.model_id, &values, crops.len())?;
        let logits = self.sidecar.output == ModelOutput::Logits;
        Ok(values.chunks_exact(7).map(|row| to_canonical(row, &self.classes, logits)).collect())
    }
}

#[derive(Debug)]
pub struct TorchScriptRunner {
    module: tch::CModule,
    device: Device,
}

pub type TorchScriptModel = ExternalModel<TorchScriptRunner>;

impl TorchScriptModel {
    pub fn load(path: &Path, sidecar: Option<&Path>, device: Device) -> Result<Self, PerceptionError> {
        let sidecar = Sidecar::load(&sidecar_path(path, sidecar))?;
        if !path.is_file() {
            return Err(PerceptionError::BadFile {
                path: path.display().to_string(),
                reason: "no such TorchScript file".into(),
            });
        }
        let mut module = tch::CModule::load_on_device(path, device).map_err(|e| PerceptionError::BadFile {
            path: path.display().to_string(),
            reason: format!("not a TorchScript module libtorch can load: {e}"),
        })?;
        module.set_eval();
        Self::new(TorchScriptRunner { module, device }, sidecar)
    }
}

impl Runner for TorchScriptRunner {
    fn run(&mut self, flat: &[f32], shape: [i64; 4], id: &str) -> Result<Vec<f32>, PerceptionError> {
        let x = Tensor::from_slice(flat).view(shape).to_device(self.device);
        let out = tch::no_grad(|| self.module.forward_ts(&[x])).map_err(|e| model_error(id, e))?;
        Vec::<f32>::try_from(out.to_device(Device::Cpu).to_kind(tch::Kind::Float).flatten(0, -1))
            .map_err(|e| model_error(id, e))
    }
}

pub struct OnnxRunner {
    net: dnn::Net,
}

impl std::fmt::Debug for OnnxRunner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("OnnxRunner")
    }
}

pub type OnnxModel = ExternalModel<OnnxRunner>;

impl OnnxModel {
    pub fn load(path: &Path, sidecar: Option<&Path>) -> Result<Self, PerceptionError> {
        let sidecar = Sidecar::load(&sidecar_path(path, sidecar))?;
        if !path.is_file() {
            return Err(PerceptionError::BadFile {
                path: path.display().to_string(),
                reason: "no such ONNX file".into(),
            });
        }
        let net = dnn::read_net_from_onnx(&*path.to_string_lossy()).map_err(|e| PerceptionError::BadFile {
            path: path.display().to_string(),
            reason: format!("not an ONNX model OpenCV's DNN module can read: {e}"),
        })?;
        Self::new(OnnxRunner { net }, sidecar)
    }
}

impl Runner for OnnxRunner {
    fn run(&mut self, flat: &[f32], shape: [i64; 4], id: &str) -> Result<Vec<f32>, PerceptionError> {
        let shape = shape.map(|d| d as i32);
        let blob = Mat::new_nd_with_data(&shape, flat).context(|| "building the input blob".into())?;
        self.net.set_input_def(&blob).context(|| format!("{id}: setting the input"))?;
        let out = self.net.forward_single_def().context(|| format!("{id}: forward"))?;
        Ok(out.data_typed::<f32>().context(|| format!("{id}: reading the output"))?.to_vec())
    }
}
