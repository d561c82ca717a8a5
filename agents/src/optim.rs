//! Optimisers whose state we own, so that a checkpoint can carry it and a resumed learner
//! continues exactly (tch's `nn::Optimizer` does not expose its moment estimates). The update
//! rules are PyTorch's (`torch.optim.Adam`, `torch.optim.RMSprop` without momentum or centring),
//! and `clip_grad_norm` is `torch.nn.utils.clip_grad_norm_`, the global-norm clipping SB3's A2C
//! uses (tch's `backward_step_clip` clips values instead).

use tch::{Kind, Tensor};

use crate::flat_params::FlatParams;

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

/// What an optimiser updates: each parameter with its own `.grad()`, or one flat buffer.
#[derive(Debug)]
enum Params {
    Each(Vec<Tensor>),
    Flat(FlatParams),
}

impl Params {
    /// (value, gradient) of every buffer the step updates, in state order; a gradient not
    /// defined yet is undefined here too.
    fn with_grads(&self) -> Vec<(Tensor, Tensor)> {
        match self {
            Params::Each(params) => params.iter().map(|p| (p.shallow_clone(), p.grad())).collect(),
            Params::Flat(flat) => {
                flat.grads().map(|g| (flat.values().shallow_clone(), g.shallow_clone())).into_iter().collect()
            }
        }
    }

    /// Zeroed state buffers, one per buffer the step updates.
    fn zeroed_state(&self) -> Vec<Tensor> {
        match self {
            Params::Each(params) => zeros_like_all(params),
            Params::Flat(flat) => zeros_like_all(std::slice::from_ref(flat.values())),
        }
    }

    /// A state buffer list seen parameter by parameter, as checkpoints name it.
    fn per_parameter(&self, state: &[Tensor]) -> Vec<Tensor> {
        match self {
            Params::Each(_) => state.iter().map(Tensor::shallow_clone).collect(),
            Params::Flat(flat) => state.first().map(|buffer| flat.views_of(buffer)).unwrap_or_default(),
        }
    }

    fn zero_grad(&mut self) {
        match self {
            Params::Each(params) => zero_grad(params),
            Params::Flat(flat) => flat.zero_grad(),
        }
    }
}

#[derive(Debug)]
pub struct Adam {
    pub config: AdamConfig,
    params: Params,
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
        Self::over(Params::Each(params), config)
    }

    /// Adam over parameters adopted into one buffer (with their gradients): a step is a few
    /// whole-buffer operations, and its result is each parameter's Adam update.
    pub fn flat(params: FlatParams, config: AdamConfig) -> Self {
        Self::over(Params::Flat(params), config)
    }

    fn over(params: Params, config: AdamConfig) -> Self {
        let exp_avg = params.zeroed_state();
        let exp_avg_sq = params.zeroed_state();
        Self { config, params, exp_avg, exp_avg_sq, steps: 0 }
    }

    pub fn steps(&self) -> i64 {
        self.steps
    }

    pub fn zero_grad(&mut self) {
        self.params.zero_grad();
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
        let with_grads = self.params.with_grads();
        let coefficients = AdamCoefficients {
            one_minus_beta1: 1.0 - beta1,
            beta2,
            one_minus_beta2: 1.0 - beta2,
            bias_correction2_sqrt,
            eps,
            step_size,
        };
        tch::no_grad(|| {
            for ((p, grad), (m, v)) in with_grads.into_iter().zip(self.exp_avg.iter_mut().zip(&mut self.exp_avg_sq)) {
                if grad.defined() && !fused_cpu_step(&p, &grad, m, v, &coefficients) {
                    op_by_op_step(p, &grad, m, v, &coefficients);
                }
            }
        });
    }

    /// The state a checkpoint must carry: `adam.exp_avg.i`, `adam.exp_avg_sq.i` (i counts the
    /// parameters, flat or not), `adam.steps`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = named("adam.exp_avg", &self.params.per_parameter(&self.exp_avg));
        out.extend(named("adam.exp_avg_sq", &self.params.per_parameter(&self.exp_avg_sq)));
        out.push(("adam.steps".into(), Tensor::from(self.steps)));
        out
    }

    pub fn load_state(&mut self, saved: &[(String, Tensor)]) -> Result<(), OptimError> {
        restore("adam.exp_avg", saved, &mut self.params.per_parameter(&self.exp_avg))?;
        restore("adam.exp_avg_sq", saved, &mut self.params.per_parameter(&self.exp_avg_sq))?;
        self.steps = saved_scalar("adam.steps", saved)?;
        Ok(())
    }
}

/// One Adam step's scalars.
struct AdamCoefficients {
    one_minus_beta1: f64,
    beta2: f64,
    one_minus_beta2: f64,
    bias_correction2_sqrt: f64,
    eps: f64,
    step_size: f64,
}

/// PyTorch's single-tensor Adam, op for op, in place where it is: the step wherever the fused
/// one does not apply.
fn op_by_op_step(mut p: Tensor, grad: &Tensor, m: &mut Tensor, v: &mut Tensor, c: &AdamCoefficients) {
    let _ = m.lerp_(grad, c.one_minus_beta1);
    *v *= c.beta2;
    let _ = v.addcmul_(&(grad * c.one_minus_beta2), grad);
    let mut denom = v.sqrt();
    denom /= c.bias_correction2_sqrt;
    denom += c.eps;
    let mut update = &*m / &denom;
    update *= c.step_size;
    p -= update;
}

/// Adam's step over contiguous f32 CPU buffers in one pass over memory instead of ten: on the
/// blending shape's 205k parameters the op-by-op step cost 0.95 ms of a 6.8 ms SAC gradient
/// step, almost all of it memory traffic and temporaries. Returns false, touching nothing, where
/// the buffers are not all contiguous f32 on the CPU of one length in distinct allocations (CUDA
/// takes the op-by-op path). The elements agree with the op path up to libtorch's use of fused
/// multiply-adds in its vector loops.
// The workspace denies unsafe code; this exception reads tensors' memory as slices, after the
// checks below establish what the slices require.
#[allow(unsafe_code)]
fn fused_cpu_step(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor, c: &AdamCoefficients) -> bool {
    let buffers = [p, g, m, v];
    let len = p.numel();
    let eligible = buffers
        .iter()
        .all(|t| t.device() == tch::Device::Cpu && t.kind() == Kind::Float && t.is_contiguous() && t.numel() == len);
    let starts: Vec<usize> = buffers.iter().map(|t| t.data_ptr() as usize).collect();
    let bytes = len * std::mem::size_of::<f32>();
    let disjoint = starts.iter().enumerate().all(|(i, a)| starts[i + 1..].iter().all(|b| a.abs_diff(*b) >= bytes));
    if !eligible || !disjoint || len == 0 || starts.iter().any(|&s| s % std::mem::align_of::<f32>() != 0) {
        return false;
    }
    // SAFETY: each tensor is a contiguous CPU f32 buffer of `len` elements starting at its
    // data pointer (checked above, aligned and non-null since `len > 0`), the four do not
    // overlap, and this optimiser owns them for the duration of the step: no other reference
    // reads or writes them while the slices live (the step runs outside any autograd pass).
    let (p, g, m, v) = unsafe {
        (
            std::slice::from_raw_parts_mut(starts[0] as *mut f32, len),
            std::slice::from_raw_parts(starts[1] as *const f32, len),
            std::slice::from_raw_parts_mut(starts[2] as *mut f32, len),
            std::slice::from_raw_parts_mut(starts[3] as *mut f32, len),
        )
    };
    // The scalars in the buffers' precision, as libtorch's kernels take them.
    let k = ElementCoefficients {
        one_minus_beta1: c.one_minus_beta1 as f32,
        beta2: c.beta2 as f32,
        one_minus_beta2: c.one_minus_beta2 as f32,
        bias_correction2_sqrt: c.bias_correction2_sqrt as f32,
        eps: c.eps as f32,
        step_size: c.step_size as f32,
    };
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (detected just above), all this function requires.
        unsafe { adam_elements_avx512(p, g, m, v, &k) };
        return true;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (detected just above), all this function requires.
        unsafe { adam_elements_avx2(p, g, m, v, &k) };
        return true;
    }
    adam_elements(p, g, m, v, &k);
    true
}

#[derive(Debug, Clone, Copy)]
struct ElementCoefficients {
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    bias_correction2_sqrt: f32,
    eps: f32,
    step_size: f32,
}

/// The op path's arithmetic for every element, in its order. Rust never contracts these into
/// fused multiply-adds, so every instruction set computes the same bits; wider vectors only
/// take more elements at a time (the baseline x86-64 build has 4 lanes, AVX2 8, AVX-512 16:
/// the step was about half divide latency).
///
/// One case is computed another way, to the same bits: a zero gradient with a subnormal first
/// moment (see `decaying_moment`). Blocks without one take the plain loop; a block with one
/// cost 2.2 us per 1000 elements against 9.4 us for the plain loop's assists (1.0 without).
#[inline(always)]
fn adam_elements(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: &ElementCoefficients) {
    const BLOCK: usize = 64;
    let shortcut = decaying_moment_applies(k);
    let blocks = p.chunks_mut(BLOCK).zip(g.chunks(BLOCK)).zip(m.chunks_mut(BLOCK).zip(v.chunks_mut(BLOCK)));
    for ((p, g), (m, v)) in blocks {
        let any_decaying = shortcut
            && p.iter()
                .zip(g)
                .zip(m.iter().zip(v.iter()))
                .fold(false, |any, ((&p, &g), (&m, &v))| any | decaying_moment(p, g, m, v));
        let lanes = p.iter_mut().zip(g).zip(m.iter_mut().zip(v.iter_mut()));
        if any_decaying {
            for ((p, &g), (m, v)) in lanes {
                let decaying = decaying_moment(*p, g, *m, *v);
                let m_in = if decaying { 0.0 } else { *m };
                let m_next = adam_element(p, g, m_in, v, k);
                *m = if decaying { decayed_subnormal(*m, k.one_minus_beta1) } else { m_next };
            }
        } else {
            for ((p, &g), (m, v)) in lanes {
                *m = adam_element(p, g, *m, v, k);
            }
        }
    }
}

/// One element's step from first moment `m`; updates `p` and `v` and returns the new moment.
#[inline(always)]
fn adam_element(p: &mut f32, g: f32, m: f32, v: &mut f32, k: &ElementCoefficients) -> f32 {
    let m_next = m + k.one_minus_beta1 * (g - m);
    *v = *v * k.beta2 + (g * k.one_minus_beta2) * g;
    let denom = v.sqrt() / k.bias_correction2_sqrt + k.eps;
    *p -= (m_next / denom) * k.step_size;
    m_next
}

/// A dead ReLU's weight: gradient exactly zero, first moment subnormal (it decays by `beta1` a
/// step through the subnormal range). Every vector operation with a subnormal lane takes a
/// microcode assist: at the study's shapes, from about 750 steps on, a quarter of the critics'
/// first moments were subnormal and their step took 1.3 ms instead of 0.25 (PyTorch's Adam
/// pays the same). For such an element the op path computes, bit for bit:
/// - the first moment `decayed_subnormal` computes;
/// - the same second moment (it does not read the first);
/// - the same parameter, unchanged: the subnormal moment over a denominator of at least `eps`,
///   times the step size, is below 2^-126 x 2^40 = 2^-86 (`decaying_moment_applies` bounds
///   the step size by 2^40 eps), less than half an ulp of any |p| >= 2^-60, so `p - update`
///   rounds to `p`. A first moment of zero gives that too, so the loop runs the ordinary
///   arithmetic with zero in its place, and no lane holds a subnormal.
#[inline(always)]
fn decaying_moment(p: f32, g: f32, m: f32, v: f32) -> bool {
    let (m_bits, g_bits) = (m.to_bits(), g.to_bits());
    let subnormal_m = m_bits & 0x7f80_0000 == 0 && m_bits & 0x007f_ffff != 0;
    subnormal_m && g_bits & 0x7fff_ffff == 0 && p.abs() >= MIN_UNMOVED_PARAMETER && !v.is_nan()
}

/// 2^-60.
const MIN_UNMOVED_PARAMETER: f32 = f32::from_bits((127 - 60) << 23);

fn decaying_moment_applies(k: &ElementCoefficients) -> bool {
    (0.0..=1.0).contains(&k.one_minus_beta1)
        && k.eps > 0.0
        && (0.0..=k.eps * f32::from_bits((127 + 40) << 23)).contains(&k.step_size)
}

/// `m + c1 (0 - m)` for a subnormal m = n 2^-149, as f32 rounds it: `0 - m` is `-m`; `c1 (-m)`
/// with 0 <= c1 <= 1 lies on the subnormal grid's range, so it rounds to the nearest multiple
/// of 2^-149, ties to even, which is `round_ties_even(-c1 n)` with the product exact in f64
/// (24 + 23 bits); the sum of two subnormals is exact, and a zero sum is +0.
#[inline(always)]
fn decayed_subnormal(m: f32, one_minus_beta1: f32) -> f32 {
    let bits = m.to_bits();
    let magnitude = f64::from(bits & 0x007f_ffff);
    let grid_m = if bits >> 31 == 1 { -magnitude } else { magnitude };
    let grid_next = grid_m + (f64::from(one_minus_beta1) * -grid_m).round_ties_even();
    let sign = if grid_next < 0.0 { 0x8000_0000 } else { 0 };
    f32::from_bits(sign | grid_next.abs() as u32)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn adam_elements_avx512(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: &ElementCoefficients) {
    adam_elements(p, g, m, v, k);
}

/// For CPUs without AVX-512 (AMD before Zen 4): 8 lanes instead of the baseline's 4. AVX2
/// alone, not FMA, though every AVX2 CPU has both: the loop's bits must not depend on the CPU.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn adam_elements_avx2(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: &ElementCoefficients) {
    adam_elements(p, g, m, v, k);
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

    /// The op path's arithmetic, element by element, with nothing computed another way.
    fn reference_element(p: &mut f32, g: f32, m: &mut f32, v: &mut f32, k: &ElementCoefficients) {
        *m += k.one_minus_beta1 * (g - *m);
        *v = *v * k.beta2 + (g * k.one_minus_beta2) * g;
        let denom = v.sqrt() / k.bias_correction2_sqrt + k.eps;
        *p -= (*m / denom) * k.step_size;
    }

    /// The element loop against the op path's arithmetic on every lane, with subnormal first
    /// moments (the smallest and largest among them) beside signed zero gradients, parameters
    /// on both sides of the shortcut's 2^-60, zero, tiny, NaN and infinite second moments, and
    /// coefficients whose products tie.
    #[test]
    fn decaying_subnormal_moments_get_the_op_path_s_bits() {
        let mut rng = blendlab_env::rng::Rng::new(3);
        let n = 30_000;
        let subnormal = |rng: &mut blendlab_env::rng::Rng| {
            let magnitude = match rng.integers(0, 4) {
                0 => 1,
                1 => 0x007f_ffff,
                _ => rng.integers(1, 0x0080_0000) as u32,
            };
            f32::from_bits(magnitude | (rng.integers(0, 2) as u32) << 31)
        };
        let wide = |rng: &mut blendlab_env::rng::Rng| {
            (rng.uniform(-1.0, 1.0) * 10f64.powi(rng.integers(-44, 3) as i32)) as f32
        };
        let m0: Vec<f32> = (0..n).map(|i| if i % 3 == 2 { wide(&mut rng) } else { subnormal(&mut rng) }).collect();
        let g: Vec<f32> = (0..n)
            .map(|i| match i % 5 {
                0 | 1 => 0.0,
                2 => -0.0,
                3 => wide(&mut rng),
                _ => subnormal(&mut rng),
            })
            .collect();
        let v0: Vec<f32> = (0..n)
            .map(|i| match i % 11 {
                0 => 0.0,
                1 => f32::NAN,
                2 => f32::INFINITY,
                3 => subnormal(&mut rng).abs(),
                _ => wide(&mut rng).abs(),
            })
            .collect();
        let p0: Vec<f32> = (0..n)
            .map(|i| match i % 7 {
                0 => MIN_UNMOVED_PARAMETER,
                1 => -MIN_UNMOVED_PARAMETER * 0.999,
                2 => 0.0,
                _ => wide(&mut rng),
            })
            .collect();
        for (c1, beta2, steps, lr) in
            [(0.1_f32, 0.999_f32, 3_i32, 3e-4_f32), (0.5, 0.9, 1, 1e-2), (0.25, 0.99, 40, 1.0), (1.0, 0.5, 2, 3e-4)]
        {
            let k = ElementCoefficients {
                one_minus_beta1: c1,
                beta2,
                one_minus_beta2: 1.0 - beta2,
                bias_correction2_sqrt: (1.0 - beta2.powi(steps)).sqrt(),
                eps: 1e-8,
                step_size: lr / (1.0 - (1.0 - c1).powi(steps)),
            };
            let (mut p, mut m, mut v) = (p0.clone(), m0.clone(), v0.clone());
            let (mut pr, mut mr, mut vr) = (p0.clone(), m0.clone(), v0.clone());
            let shortcut = (0..n).filter(|&i| decaying_moment(p0[i], g[i], m0[i], v0[i])).count();
            assert!(shortcut > 3000, "the draw takes the shortcut often ({shortcut} lanes)");
            for _ in 0..steps {
                adam_elements(&mut p, &g, &mut m, &mut v, &k);
                for i in 0..n {
                    reference_element(&mut pr[i], g[i], &mut mr[i], &mut vr[i], &k);
                }
            }
            for i in 0..n {
                assert_eq!(
                    (p[i].to_bits(), m[i].to_bits(), v[i].to_bits()),
                    (pr[i].to_bits(), mr[i].to_bits(), vr[i].to_bits()),
                    "c1 {c1}, element {i}: p0 {:e}, m0 {:e}, g {:e}, v0 {:e}",
                    p0[i],
                    m0[i],
                    g[i],
                    v0[i]
                );
            }
        }
    }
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
    fn flat_adam_takes_each_parameter_s_adam_step() {
        let diff = compare(
            50,
            |params| {
                let mut adam =
                    Adam::flat(FlatParams::adopt_with_grads(&params), AdamConfig { lr: 1e-2, ..Default::default() });
                Box::new(move |loss: &Tensor| adam.backward_step(loss))
            },
            |vs| nn::Adam::default().build(vs, 1e-2).expect("adam"),
        );
        assert!(diff < 1e-5, "outputs differ by {diff}");
        // Against our own per-tensor Adam the arithmetic is the same element by element.
        with_torch_seed(5, || {
            let (x, y) = problem();
            let each_vs = nn::VarStore::new(Device::Cpu);
            let each_net = net(&each_vs);
            let mut flat_vs = nn::VarStore::new(Device::Cpu);
            let flat_net = net(&flat_vs);
            flat_vs.copy(&each_vs).expect("same layout");
            let config = AdamConfig { lr: 1e-2, ..Default::default() };
            let mut each = Adam::new(each_vs.trainable_variables(), config);
            let mut flat = Adam::flat(FlatParams::adopt_with_grads(&flat_vs.trainable_variables()), config);
            for _ in 0..30 {
                each.backward_step(&each_net.forward(&x).mse_loss(&y, tch::Reduction::Mean));
                flat.backward_step(&flat_net.forward(&x).mse_loss(&y, tch::Reduction::Mean));
            }
            let (a, b) = tch::no_grad(|| (each_net.forward(&x), flat_net.forward(&x)));
            assert!(a.equal(&b), "flat and per-tensor Adam part: {}", (a - b).abs().max().double_value(&[]));
            let (each_state, flat_state) = (each.state(), flat.state());
            assert_eq!(each_state.len(), flat_state.len());
            for ((name_a, a), (name_b, b)) in each_state.iter().zip(&flat_state) {
                assert_eq!(name_a, name_b);
                assert!(a.equal(b), "{name_a} differs");
            }
        });
    }

    #[test]
    fn the_fused_cpu_step_agrees_with_the_op_by_op_step_and_refuses_what_it_cannot_take() {
        with_torch_seed(9, || {
            // Not a multiple of any vector width, so that the loops' tails are exercised too.
            let n = 1031;
            let opts = (Kind::Float, Device::Cpu);
            let grad = Tensor::randn([n], opts) * 1e-2;
            let (p, m, v) = (Tensor::randn([n], opts), Tensor::randn([n], opts) * 1e-3, Tensor::rand([n], opts) * 1e-4);
            let c = AdamCoefficients {
                one_minus_beta1: 0.1,
                beta2: 0.999,
                one_minus_beta2: 1.0 - 0.999,
                bias_correction2_sqrt: (1.0_f64 - 0.999_f64.powi(3)).sqrt(),
                eps: 1e-8,
                step_size: 3e-4 / (1.0 - 0.9_f64.powi(3)),
            };
            let (fused_p, fused_m, fused_v) = (p.copy(), m.copy(), v.copy());
            assert!(fused_cpu_step(&fused_p, &grad, &fused_m, &fused_v, &c));
            let (op_p, mut op_m, mut op_v) = (p.copy(), m.copy(), v.copy());
            op_by_op_step(op_p.shallow_clone(), &grad, &mut op_m, &mut op_v, &c);
            for (name, fused, op, before) in
                [("param", &fused_p, &op_p, &p), ("exp_avg", &fused_m, &op_m, &m), ("exp_avg_sq", &fused_v, &op_v, &v)]
            {
                let moved = (op - before).abs().max().double_value(&[]);
                let apart = (fused - op).abs().max().double_value(&[]);
                assert!(moved > 0.0, "{name} did not move");
                assert!(
                    apart <= 1e-6 * moved,
                    "{name}: fused and op-by-op differ by {apart} (the step moved it {moved})"
                );
            }
            let strided = Tensor::zeros([n, 2], opts).select(1, 0);
            assert!(!fused_cpu_step(&strided, &grad, &fused_m, &fused_v, &c), "a strided parameter");
            assert!(!fused_cpu_step(&fused_p, &grad, &fused_p, &fused_v, &c), "a moment that is the parameter");
            let doubles = fused_p.to_kind(Kind::Double);
            assert!(!fused_cpu_step(&doubles, &grad, &fused_m, &fused_v, &c), "another kind");
            assert!(!fused_cpu_step(&fused_p.narrow(0, 0, 10), &grad, &fused_m, &fused_v, &c), "another length");
        });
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
