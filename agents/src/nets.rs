//! Small MLPs whose initial weights come from our seeded generator, not libtorch's global one,
//! so that two learners built in parallel threads are each reproducible (see `determinism`).
//! Initialisation is PyTorch's `nn.Linear` default, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for
//! weights and biases (tch's own default is about 2.45x wider).

use blendlab_env::rng::Rng;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Relu,
    Tanh,
}

/// An MLP: `sizes[0]` inputs, hidden layers, `sizes.last()` outputs (no activation after it).
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
    activation: Activation,
}

impl Mlp {
    /// A ReLU MLP (SAC's networks).
    pub fn new(path: &nn::Path, sizes: &[i64]) -> Self {
        Self::with_activation(path, sizes, Activation::Relu)
    }

    pub fn with_activation(path: &nn::Path, sizes: &[i64], activation: Activation) -> Self {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, io)| nn::linear(path / format!("l{i}"), io[0], io[1], Default::default()))
            .collect();
        Self { layers, activation }
    }

    pub fn layers(&self) -> &[nn::Linear] {
        &self.layers
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len().saturating_sub(1);
        self.layers.iter().enumerate().fold(x.shallow_clone(), |h, (i, layer)| {
            let h = layer.forward(&h);
            match (i < last, self.activation) {
                (false, _) => h,
                (true, Activation::Relu) => h.relu(),
                (true, Activation::Tanh) => h.tanh(),
            }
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

/// SB3's `init_weights`: `torch.nn.init.orthogonal_(weight, gain)` with the normal draws taken
/// from `rng`, and a zero bias.
pub fn orthogonal_init(layer: &nn::Linear, gain: f64, rng: &mut Rng) {
    let size = layer.ws.size();
    let (rows, cols) = (size[0], size[1]);
    tch::no_grad(|| {
        let mut flat = normal(rng, rows, cols).to_kind(Kind::Double);
        if rows < cols {
            flat = flat.t_copy();
        }
        let (q, r) = Tensor::linalg_qr(&flat, "reduced");
        // Signs from R's diagonal make the decomposition unique (PyTorch does the same).
        let mut q = q * r.diagonal(0, 0, 1).sign();
        if rows < cols {
            q = q.t_copy();
        }
        let mut ws = layer.ws.shallow_clone();
        ws.copy_(&(q * gain).to_kind(Kind::Float).to_device(ws.device()));
        if let Some(bs) = &layer.bs {
            let mut bs = bs.shallow_clone();
            let _ = bs.zero_();
        }
    });
}

/// Standard-normal samples from `rng` (Box-Muller), shaped `[rows, cols]`.
pub fn normal(rng: &mut Rng, rows: i64, cols: i64) -> Tensor {
    let values = normal_values(rng, (rows * cols) as usize);
    Tensor::from_slice(&values).view([rows, cols]).to_kind(Kind::Float)
}

/// `n` standard-normal samples from `rng`, the draws `normal` makes.
pub fn normal_values(rng: &mut Rng, n: usize) -> Vec<f32> {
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
    values
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orthogonal_init_gives_orthonormal_rows_or_columns_times_the_gain() {
        let mut rng = Rng::new(7);
        for (i, o) in [(8_i64, 64_i64), (64, 4), (64, 64)] {
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let layer = nn::linear(vs.root() / "l", i, o, Default::default());
            orthogonal_init(&layer, 2.0, &mut rng);
            let w = layer.ws.to_kind(Kind::Double) / 2.0;
            // [o, i]: orthonormal columns when o >= i, orthonormal rows otherwise.
            let gram = if o >= i { w.tr().matmul(&w) } else { w.matmul(&w.tr()) };
            let n = gram.size()[0];
            let err = (gram - Tensor::eye(n, (Kind::Double, tch::Device::Cpu))).abs().max().double_value(&[]);
            assert!(err < 1e-5, "{i}->{o}: {err}");
            assert_eq!(layer.bs.as_ref().map(|b| b.abs().sum(Kind::Double).double_value(&[])), Some(0.0));
        }
    }
}
