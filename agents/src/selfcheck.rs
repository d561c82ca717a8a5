//! A libtorch self-check: fit a tiny network, save its VarStore, load it into a fresh one.
//!
//! It exercises what every learner here relies on (autograd, an optimiser step, safetensors
//! round-trips) on the device the caller names, so the same check answers "does CUDA work" on
//! a GPU box.

use std::path::Path;

use serde::Serialize;
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum TorchCheckError {
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("the reloaded network differs from the saved one by {max_abs_diff} (expected 0)")]
    ReloadMismatch { max_abs_diff: f64 },
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainCheck {
    pub device: String,
    pub steps: usize,
    pub loss_first: f64,
    pub loss_last: f64,
    pub parameters: i64,
    /// Largest difference between the outputs of the saved and the reloaded network.
    pub reload_max_abs_diff: f64,
}

fn network(root: nn::Path) -> nn::Sequential {
    nn::seq().add(nn::linear(&root / "hidden", 2, 16, Default::default())).add_fn(|x| x.relu()).add(nn::linear(
        &root / "out",
        16,
        1,
        Default::default(),
    ))
}

/// Fits `y = 3 x0 - 2 x1 + 0.5` for `steps` Adam steps, then saves to `dir/selfcheck.safetensors`
/// and reloads.
pub fn train_and_reload(device: Device, steps: usize, seed: i64, dir: &Path) -> Result<TrainCheck, TorchCheckError> {
    crate::determinism::with_torch_seed(seed, || fit_save_reload(device, steps, dir))
}

fn fit_save_reload(device: Device, steps: usize, dir: &Path) -> Result<TrainCheck, TorchCheckError> {
    let vs = nn::VarStore::new(device);
    let net = network(vs.root());
    let mut opt = nn::Adam::default().build(&vs, 1e-2)?;
    let x = Tensor::randn([256, 2], (Kind::Float, device));
    let y = (x.select(1, 0) * 3.0 - x.select(1, 1) * 2.0 + 0.5).unsqueeze(1);

    let mut loss_first = f64::NAN;
    let mut loss_last = f64::NAN;
    for step in 0..steps {
        let loss = net.forward(&x).mse_loss(&y, tch::Reduction::Mean);
        opt.backward_step(&loss);
        let value = loss.double_value(&[]);
        if step == 0 {
            loss_first = value;
        }
        loss_last = value;
    }

    let path = dir.join("selfcheck.safetensors");
    vs.save(&path)?;
    let mut reloaded_vs = nn::VarStore::new(device);
    let reloaded = network(reloaded_vs.root());
    reloaded_vs.load(&path)?;
    let max_abs_diff = tch::no_grad(|| (net.forward(&x) - reloaded.forward(&x)).abs().max().double_value(&[]));
    if max_abs_diff != 0.0 {
        return Err(TorchCheckError::ReloadMismatch { max_abs_diff });
    }
    let parameters = vs.trainable_variables().iter().map(Tensor::numel).sum::<usize>() as i64;
    Ok(TrainCheck {
        device: format!("{device:?}"),
        steps,
        loss_first,
        loss_last,
        parameters,
        reload_max_abs_diff: max_abs_diff,
    })
}
