//! A deployed discrete A2C policy's forward pass on host memory: what the autopilot computes on
//! every step it flies, in the stations and in every subject's baselines.
//!
//! Why: through libtorch one row through two tanh layers of 64 is about a dozen operations whose
//! dispatch, allocation and copies cost far more than their 4,700 multiply-adds; it was 11% of
//! the demo's CPU time (`cpu_split.work.autopilot`, 50 of 467 s on a 2-core AMD EPYC). Here it is
//! plain f32 arithmetic in a fixed order (no fused multiply-add: Rust never contracts), with
//! `libm`'s tanh (pure Rust): the same bits on every CPU, independent of the numeric path
//! libtorch takes. Its logits agree with libtorch's to rounding and its actions (the argmax) with
//! libtorch's exactly unless two logits tie within rounding:
//! `the_host_forward_chooses_what_libtorch_chooses` checks both.

use tch::{Kind, Tensor, nn};

/// One affine layer, row-major `[outputs][inputs]` like libtorch's `Linear`.
#[derive(Debug, Clone)]
struct HostLayer {
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
}

impl HostLayer {
    fn of(layer: &nn::Linear) -> Self {
        let size = layer.ws.size();
        let (outputs, inputs) = (size[0] as usize, size[1] as usize);
        let bias = layer.bs.as_ref().map_or_else(|| vec![0.0; outputs], values);
        Self { weight: values(&layer.ws), bias, inputs }
    }

    fn outputs(&self) -> usize {
        self.bias.len()
    }

    fn forward(&self, input: &[f32], out: &mut Vec<f32>) {
        out.clear();
        out.extend(self.weight.chunks_exact(self.inputs).zip(&self.bias).map(|(row, bias)| {
            let dot = row.iter().zip(input).fold(0.0_f32, |acc, (w, x)| acc + w * x);
            dot + bias
        }));
    }
}

fn values(t: &Tensor) -> Vec<f32> {
    let t = t.detach().to_device(tch::Device::Cpu).to_kind(Kind::Float).contiguous();
    let n = t.numel();
    let mut out = vec![0.0_f32; n];
    t.copy_data(&mut out, n);
    out
}

/// The policy network (tanh after every hidden layer) and its action head.
#[derive(Debug, Clone)]
pub(crate) struct HostPolicy {
    hidden: Vec<HostLayer>,
    head: HostLayer,
    obs_dim: usize,
}

impl HostPolicy {
    pub(crate) fn new(hidden: &[nn::Linear], head: &nn::Linear, obs_dim: usize) -> Self {
        Self { hidden: hidden.iter().map(HostLayer::of).collect(), head: HostLayer::of(head), obs_dim }
    }

    /// The action head's values (a discrete policy's logits) for one observation.
    pub(crate) fn logits(&self, obs: &[f32], scratch: &mut [Vec<f32>; 2]) -> Vec<f32> {
        let [a, b] = scratch;
        a.clear();
        a.extend_from_slice(obs);
        for layer in &self.hidden {
            layer.forward(a, b);
            for v in b.iter_mut() {
                *v = libm::tanhf(*v);
            }
            std::mem::swap(a, b);
        }
        let mut logits = Vec::with_capacity(self.head.outputs());
        self.head.forward(a, &mut logits);
        logits
    }

    /// The most likely action of each whole observation row (the caller checks the batch's
    /// shape), as libtorch's `argmax` picks it (the first of equal maxima), as floats like the
    /// libtorch path's.
    pub(crate) fn act(&self, obs: &[f32]) -> Vec<f32> {
        let mut scratch = [Vec::new(), Vec::new()];
        obs.chunks_exact(self.obs_dim)
            .map(|row| {
                let logits = self.logits(row, &mut scratch);
                let best = logits.iter().enumerate().fold(0, |best, (k, v)| if *v > logits[best] { k } else { best });
                best as f32
            })
            .collect()
    }
}
