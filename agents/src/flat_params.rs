//! A network's parameters moved into one contiguous buffer, each parameter a view of it, and
//! their gradients views of a second buffer. An optimiser step or a Polyak average is then a
//! handful of whole-buffer operations instead of a handful per tensor (the 14 tensors of the
//! blending shape's actor and critics), and one pass over memory where the step is fused.
//!
//! The parameters keep their identity (`set_data` repoints each one's storage), so the
//! `VarStore` that owns them, the layers that hold them, checkpoints and `copy_` all see the
//! buffer. Gradients accumulate into the gradient buffer because autograd adds in place into a
//! gradient that is already defined; zeroing the buffer keeps them defined.
//!
//! Updating the buffer in place does not bump the parameters' own version counters, so
//! autograd cannot catch a graph that saved a parameter and is back-propagated after a step:
//! callers step only between one graph's backward and the next graph's forward, as SAC does.

use tch::{Kind, Tensor};

#[derive(Debug)]
pub struct FlatParams {
    values: Tensor,
    grads: Option<Tensor>,
    shapes: Vec<Vec<i64>>,
}

fn flat_len(shapes: &[Vec<i64>]) -> i64 {
    shapes.iter().map(|s| s.iter().product::<i64>()).sum()
}

impl FlatParams {
    /// Moves the values of `params` (one kind, one device, at least one) into one buffer, in
    /// order. For parameters nothing trains (Polyak targets).
    pub fn adopt(params: &[Tensor]) -> Self {
        let shapes: Vec<Vec<i64>> = params.iter().map(Tensor::size).collect();
        let options = params.first().map_or((Kind::Float, tch::Device::Cpu), |p| (p.kind(), p.device()));
        let values = Tensor::zeros([flat_len(&shapes)], options);
        let flat = Self { values, grads: None, shapes };
        tch::no_grad(|| {
            for (param, mut view) in params.iter().zip(flat.views_of(&flat.values)) {
                view.copy_(param);
                let mut param = param.shallow_clone();
                param.set_data(&view);
            }
        });
        flat
    }

    /// As `adopt`, and the gradients of `params` (all trainable: each must require a gradient)
    /// become views of a zeroed gradient buffer.
    pub fn adopt_with_grads(params: &[Tensor]) -> Self {
        let mut flat = Self::adopt(params);
        let grads = flat.values.zeros_like();
        if !params.is_empty() {
            // A backward pass of zero defines every gradient; each is then repointed.
            let probe = params.iter().map(|p| p.sum(p.kind())).fold(Tensor::from(0.0_f32), |acc, s| acc + s) * 0.0;
            probe.backward();
        }
        tch::no_grad(|| {
            for (param, view) in params.iter().zip(flat.views_of(&grads)) {
                let mut grad = param.grad();
                grad.set_data(&view);
            }
        });
        flat.grads = Some(grads);
        flat.zero_grad();
        flat
    }

    pub fn values(&self) -> &Tensor {
        &self.values
    }

    /// The gradient buffer, where the parameters were adopted with theirs.
    pub fn grads(&self) -> Option<&Tensor> {
        self.grads.as_ref()
    }

    pub fn zero_grad(&mut self) {
        if let Some(grads) = &mut self.grads {
            let _ = grads.zero_();
        }
    }

    /// `buffer` (as long as the values) cut into one view per parameter, shaped like it.
    pub fn views_of(&self, buffer: &Tensor) -> Vec<Tensor> {
        let mut offset = 0;
        self.shapes
            .iter()
            .map(|shape| {
                let len: i64 = shape.iter().product();
                let view = buffer.narrow(0, offset, len).view(shape.as_slice());
                offset += len;
                view
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::determinism::with_torch_seed;
    use tch::Device;
    use tch::nn::{self, Module};

    #[test]
    fn adopted_parameters_keep_their_values_and_share_the_buffer() {
        with_torch_seed(1, || {
            let vs = nn::VarStore::new(Device::Cpu);
            let layer = nn::linear(vs.root() / "l", 3, 4, Default::default());
            let x = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
            let before = layer.forward(&x).detach().copy();
            let flat = FlatParams::adopt_with_grads(&vs.trainable_variables());
            assert_eq!(flat.values().numel(), 16);
            assert!(layer.forward(&x).equal(&before), "values moved");
            tch::no_grad(|| {
                let mut values = flat.values().shallow_clone();
                let _ = values.fill_(0.5);
            });
            let all_half = layer.ws.eq(0.5).all().int64_value(&[]) == 1;
            assert!(all_half, "the layer does not see the buffer");
        });
    }

    #[test]
    fn gradients_accumulate_into_the_buffer_and_zero_with_it() {
        with_torch_seed(2, || {
            let vs = nn::VarStore::new(Device::Cpu);
            let layer = nn::linear(vs.root() / "l", 3, 2, Default::default());
            let mut reference_vs = nn::VarStore::new(Device::Cpu);
            let reference = nn::linear(reference_vs.root() / "l", 3, 2, Default::default());
            reference_vs.copy(&vs).expect("same layout");
            let mut flat = FlatParams::adopt_with_grads(&vs.trainable_variables());
            let x = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
            for _ in 0..2 {
                layer.forward(&x).square().sum(Kind::Float).backward();
                reference.forward(&x).square().sum(Kind::Float).backward();
            }
            // Twice accumulated, in the order the parameters were adopted in.
            let each: Vec<Tensor> = reference_vs.trainable_variables().iter().map(|p| p.grad().reshape([-1])).collect();
            let expected = Tensor::cat(&each, 0);
            let grads = flat.grads().expect("grads").shallow_clone();
            assert!(expected.abs().sum(Kind::Float).double_value(&[]) > 0.0);
            assert!(grads.equal(&expected), "{grads:?} against {expected:?}");
            flat.zero_grad();
            assert_eq!(layer.ws.grad().abs().sum(Kind::Float).double_value(&[]), 0.0);
        });
    }
}
