//! Optimisers whose state we own, so that a checkpoint can carry it and a resumed learner
//! continues exactly (tch's `nn::Optimizer` does not expose its moment estimates). The update
//! rules are PyTorch's (`torch.optim.Adam`, `torch.optim.RMSprop` without momentum or centring),
//! and `clip_grad_norm` is `torch.nn.utils.clip_grad_norm_`, the global-norm clipping SB3's A2C
//! uses (tch's `backward_step_clip` clips values instead).

use tch::{Kind, Tensor};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OptimError {
    #[error("optimiser state: {0}")]
    State(String),
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    /// PyTorch's defaults with SB3's SAC learning rate.
    fn default() -> Self {
        Self { lr: 3e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

#[derive(Debug)]
pub struct Adam {
    pub config: AdamConfig,
    params: Vec<Tensor>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    steps: i64,
}

fn zeros_like_all(params: &[Tensor]) -> Vec<Tensor> {
    tch::no_grad(|| params.iter().map(Tensor::zeros_like).collect())
}

pub fn zero_grad(params: &mut [Tensor]) {
    for p in params.iter_mut() {
        p.zero_grad();
    }
}

/// Scales the gradients of `params` so that their global L2 norm is at most `max_norm`;
/// returns the norm before clipping.
pub fn clip_grad_norm(params: &[Tensor], max_norm: f64) -> f64 {
    tch::no_grad(|| {
        let grads: Vec<Tensor> = params.iter().map(Tensor::grad).filter(Tensor::defined).collect();
        let total = grads.iter().map(|g| g.square().sum(Kind::Double).double_value(&[])).sum::<f64>().sqrt();
        let coef = max_norm / (total + 1e-6);
        if coef < 1.0 {
            for g in &grads {
                let mut g = g.shallow_clone();
                g *= coef;
            }
        }
        total
    })
}

/// Named copies of a list of state tensors, `prefix.i`.
fn named(prefix: &str, tensors: &[Tensor]) -> Vec<(String, Tensor)> {
    tensors.iter().enumerate().map(|(i, t)| (format!("{prefix}.{i}"), t.detach().copy())).collect()
}

/// Copies `prefix.i` from `saved` into `into`, checking that every one is there with its shape.
fn restore(prefix: &str, saved: &[(String, Tensor)], into: &mut [Tensor]) -> Result<(), OptimError> {
    tch::no_grad(|| {
        for (i, target) in into.iter_mut().enumerate() {
            let name = format!("{prefix}.{i}");
            let source = saved
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, t)| t)
                .ok_or_else(|| OptimError::State(format!("`{name}` is missing")))?;
            if source.size() != target.size() {
                return Err(OptimError::State(format!(
                    "`{name}` has shape {:?}, the parameter has {:?}",
                    source.size(),
                    target.size()
                )));
            }
            target.copy_(&source.to_device(target.device()).to_kind(target.kind()));
        }
        Ok(())
    })
}

fn saved_scalar(prefix: &str, saved: &[(String, Tensor)]) -> Result<i64, OptimError> {
    saved
        .iter()
        .find(|(n, _)| n == prefix)
        .map(|(_, t)| t.int64_value(&[]))
        .ok_or_else(|| OptimError::State(format!("`{prefix}` is missing")))
}

impl Adam {
    pub fn new(params: Vec<Tensor>, config: AdamConfig) -> Self {
        let exp_avg = zeros_like_all(&params);
        let exp_avg_sq = zeros_like_all(&params);
        Self { config, params, exp_avg, exp_avg_sq, steps: 0 }
    }

    pub fn steps(&self) -> i64 {
        self.steps
    }

    pub fn zero_grad(&mut self) {
        zero_grad(&mut self.params);
    }

    /// Zeroes the gradients, back-propagates `loss`, and takes a step.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step();
    }

    pub fn step(&mut self) {
        let AdamConfig { lr, beta1, beta2, eps } = self.config;
        self.steps += 1;
        let bias_correction1 = 1.0 - beta1.powi(self.steps as i32);
        let bias_correction2_sqrt = (1.0 - beta2.powi(self.steps as i32)).sqrt();
        let step_size = lr / bias_correction1;
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter().zip(&mut self.exp_avg).zip(&mut self.exp_avg_sq) {
                let grad = p.grad();
                if !grad.defined() {
                    continue;
                }
                // PyTorch's single-tensor Adam, op for op, in place where it is.
                let _ = m.lerp_(&grad, 1.0 - beta1);
                *v *= beta2;
                let _ = v.addcmul_(&(&grad * (1.0 - beta2)), &grad);
                let mut denom = v.sqrt();
                denom /= bias_correction2_sqrt;
                denom += eps;
                let mut update = &*m / &denom;
                update *= step_size;
                let mut p = p.shallow_clone();
                p -= update;
            }
        });
    }

    /// The state a checkpoint must carry: `adam.exp_avg.i`, `adam.exp_avg_sq.i`, `adam.steps`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = named("adam.exp_avg", &self.exp_avg);
        out.extend(named("adam.exp_avg_sq", &self.exp_avg_sq));
        out.push(("adam.steps".into(), Tensor::from(self.steps)));
        out
    }

    pub fn load_state(&mut self, saved: &[(String, Tensor)]) -> Result<(), OptimError> {
        restore("adam.exp_avg", saved, &mut self.exp_avg)?;
        restore("adam.exp_avg_sq", saved, &mut self.exp_avg_sq)?;
        self.steps = saved_scalar("adam.steps", saved)?;
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RmsPropConfig {
    pub lr: f64,
    pub alpha: f64,
    pub eps: f64,
}

impl Default for RmsPropConfig {
    /// SB3's A2C: lr 7e-4, alpha 0.99, eps 1e-5 (tch's default eps is 1e-8).
    fn default() -> Self {
        Self { lr: 7e-4, alpha: 0.99, eps: 1e-5 }
    }
}

#[derive(Debug)]
pub struct RmsProp {
    pub config: RmsPropConfig,
    params: Vec<Tensor>,
    square_avg: Vec<Tensor>,
    steps: i64,
}

impl RmsProp {
    pub fn new(params: Vec<Tensor>, config: RmsPropConfig) -> Self {
        let square_avg = zeros_like_all(&params);
        Self { config, params, square_avg, steps: 0 }
    }

    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    pub fn zero_grad(&mut self) {
        zero_grad(&mut self.params);
    }

    pub fn step(&mut self) {
        let RmsPropConfig { lr, alpha, eps } = self.config;
        self.steps += 1;
        tch::no_grad(|| {
            for (p, s) in self.params.iter().zip(&mut self.square_avg) {
                let grad = p.grad();
                if !grad.defined() {
                    continue;
                }
                *s *= alpha;
                *s += &grad * &grad * (1.0 - alpha);
                let avg = s.sqrt() + eps;
                let mut p = p.shallow_clone();
                p -= (&grad / avg) * lr;
            }
        });
    }

    /// `rmsprop.square_avg.i` and `rmsprop.steps`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = named("rmsprop.square_avg", &self.square_avg);
        out.push(("rmsprop.steps".into(), Tensor::from(self.steps)));
        out
    }

    pub fn load_state(&mut self, saved: &[(String, Tensor)]) -> Result<(), OptimError> {
        restore("rmsprop.square_avg", saved, &mut self.square_avg)?;
        self.steps = saved_scalar("rmsprop.steps", saved)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::determinism::with_torch_seed;
    use tch::Device;
    use tch::nn::{self, Module, OptimizerConfig};

    fn problem() -> (Tensor, Tensor) {
        let x = Tensor::randn([64, 3], (Kind::Float, Device::Cpu));
        let y = (x.sum_dim_intlist(1, true, Kind::Float) * 0.7).tanh();
        (x, y)
    }

    fn net(vs: &nn::VarStore) -> nn::Sequential {
        nn::seq().add(nn::linear(vs.root() / "a", 3, 8, Default::default())).add_fn(|t| t.tanh()).add(nn::linear(
            vs.root() / "b",
            8,
            1,
            Default::default(),
        ))
    }

    /// Runs `steps` of a reference tch optimiser and of ours from the same initial weights.
    fn compare(
        steps: usize,
        ours: impl Fn(Vec<Tensor>) -> Box<dyn FnMut(&Tensor)>,
        theirs: impl Fn(&nn::VarStore) -> nn::Optimizer,
    ) -> f64 {
        with_torch_seed(11, || {
            let (x, y) = problem();
            let reference_vs = nn::VarStore::new(Device::Cpu);
            let reference = net(&reference_vs);
            let mut our_vs = nn::VarStore::new(Device::Cpu);
            let our_net = net(&our_vs);
            our_vs.copy(&reference_vs).expect("same layout");
            let mut their_opt = theirs(&reference_vs);
            let mut our_step = ours(our_vs.trainable_variables());
            for _ in 0..steps {
                their_opt.backward_step(&reference.forward(&x).mse_loss(&y, tch::Reduction::Mean));
                our_step(&our_net.forward(&x).mse_loss(&y, tch::Reduction::Mean));
            }
            tch::no_grad(|| (reference.forward(&x) - our_net.forward(&x)).abs().max().double_value(&[]))
        })
    }

    #[test]
    fn adam_follows_libtorch_s_adam() {
        let diff = compare(
            50,
            |params| {
                let mut adam = Adam::new(params, AdamConfig { lr: 1e-2, ..Default::default() });
                Box::new(move |loss: &Tensor| adam.backward_step(loss))
            },
            |vs| nn::Adam::default().build(vs, 1e-2).expect("adam"),
        );
        assert!(diff < 1e-5, "outputs differ by {diff}");
    }

    #[test]
    fn rmsprop_follows_libtorch_s_rmsprop() {
        let diff = compare(
            50,
            |params| {
                let mut rms = RmsProp::new(params, RmsPropConfig { lr: 1e-2, ..Default::default() });
                Box::new(move |loss: &Tensor| {
                    rms.zero_grad();
                    loss.backward();
                    rms.step();
                })
            },
            |vs| nn::RmsProp { eps: 1e-5, ..Default::default() }.build(vs, 1e-2).expect("rmsprop"),
        );
        assert!(diff < 1e-5, "outputs differ by {diff}");
    }

    #[test]
    fn adam_resumes_exactly_from_its_saved_state() {
        with_torch_seed(3, || {
            let (x, y) = problem();
            let vs = nn::VarStore::new(Device::Cpu);
            let model = net(&vs);
            let mut adam = Adam::new(vs.trainable_variables(), AdamConfig { lr: 1e-2, ..Default::default() });
            for _ in 0..10 {
                adam.backward_step(&model.forward(&x).mse_loss(&y, tch::Reduction::Mean));
            }
            let saved_state = adam.state();
            let mut resumed_vs = nn::VarStore::new(Device::Cpu);
            let resumed_model = net(&resumed_vs);
            resumed_vs.copy(&vs).expect("layout");
            let mut resumed = Adam::new(resumed_vs.trainable_variables(), adam.config);
            resumed.load_state(&saved_state).expect("state");
            for _ in 0..10 {
                let a = model.forward(&x).mse_loss(&y, tch::Reduction::Mean);
                let b = resumed_model.forward(&x).mse_loss(&y, tch::Reduction::Mean);
                assert_eq!(a.double_value(&[]).to_bits(), b.double_value(&[]).to_bits());
                adam.backward_step(&a);
                resumed.backward_step(&b);
            }
            assert_eq!(resumed.steps(), 20);
        });
    }

    #[test]
    fn a_state_of_other_shapes_is_refused_by_name() {
        with_torch_seed(0, || {
            let vs = nn::VarStore::new(Device::Cpu);
            let _ = net(&vs);
            let mut adam = Adam::new(vs.trainable_variables(), AdamConfig::default());
            let mut state = adam.state();
            state[0].1 = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu));
            let err = adam.load_state(&state).expect_err("wrong shape");
            assert!(err.to_string().contains("adam.exp_avg.0"), "{err}");
            let err = adam.load_state(&state[1..]).expect_err("missing");
            assert!(err.to_string().contains("missing"), "{err}");
        });
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        with_torch_seed(0, || {
            let vs = nn::VarStore::new(Device::Cpu);
            let model = net(&vs);
            let (x, y) = problem();
            (model.forward(&x).mse_loss(&y, tch::Reduction::Sum) * 100.0).backward();
            let params = vs.trainable_variables();
            let before = clip_grad_norm(&params, 0.5);
            assert!(before > 0.5, "{before}");
            let after = clip_grad_norm(&params, 1e9);
            assert!((after - 0.5).abs() < 1e-4, "{after}");
        });
    }
}
