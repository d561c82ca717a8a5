//! Small MLPs whose initial weights come from our seeded generator, not libtorch's global one,
//! so that two learners built in parallel threads are each reproducible (see `determinism`).
//! Initialisation is PyTorch's `nn.Linear` default, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for
//! weights and biases (tch's own default is about 2.45x wider).

use blendlab_env::rng::Rng;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// A ReLU MLP: `sizes[0]` inputs, hidden layers, `sizes.last()` outputs (no activation after it).
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
}

impl Mlp {
    pub fn new(path: &nn::Path, sizes: &[i64]) -> Self {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, io)| nn::linear(path / format!("l{i}"), io[0], io[1], Default::default()))
            .collect();
        Self { layers }
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len().saturating_sub(1);
        self.layers.iter().enumerate().fold(x.shallow_clone(), |h, (i, layer)| {
            let h = layer.forward(&h);
            if i < last { h.relu() } else { h }
        })
    }
}

/// Overwrites every variable of `vs` with PyTorch's default init drawn from `rng`, in name order.
pub fn init_like_pytorch(vs: &nn::VarStore, rng: &mut Rng) {
    let variables = vs.variables();
    let mut names: Vec<&String> = variables.keys().collect();
    names.sort();
    tch::no_grad(|| {
        for name in names {
            let tensor = &variables[name];
            let fan_in = if let Some(layer) = name.strip_suffix(".bias") {
                variables.get(&format!("{layer}.weight")).map_or(1, |w| w.size()[1])
            } else {
                tensor.size().get(1).copied().unwrap_or(1)
            };
            let bound = 1.0 / (fan_in as f64).sqrt();
            let values: Vec<f32> = (0..tensor.numel()).map(|_| rng.uniform(-bound, bound) as f32).collect();
            let mut target = tensor.shallow_clone();
            target.copy_(&Tensor::from_slice(&values).view(tensor.size().as_slice()).to_device(tensor.device()));
        }
    });
}

/// Standard-normal samples from `rng` (Box-Muller), shaped `[rows, cols]`.
pub fn normal(rng: &mut Rng, rows: i64, cols: i64) -> Tensor {
    let n = (rows * cols) as usize;
    let mut values = Vec::with_capacity(n + 1);
    while values.len() < n {
        let u1 = rng.unit().max(f64::MIN_POSITIVE);
        let u2 = rng.unit();
        let r = (-2.0 * u1.ln()).sqrt();
        let theta = std::f64::consts::TAU * u2;
        values.push((r * theta.cos()) as f32);
        values.push((r * theta.sin()) as f32);
    }
    values.truncate(n);
    Tensor::from_slice(&values).view([rows, cols]).to_kind(Kind::Float)
}
