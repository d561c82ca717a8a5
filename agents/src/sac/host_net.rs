//! Networks on host memory for the fused gradient steps: every layer read out of libtorch's
//! parameters each step, every product through `dense`, every gradient written back into the
//! flat gradient buffers the optimisers read. `dense`'s products give one sequence of f32
//! operations per output on every CPU, so a step built on these depends on the study file
//! alone, whichever kernels the CPU runs.

use tch::Tensor;

use super::state::{Actor, CriticEnsemble};
use crate::dense::{self, Strided};

/// The values of a contiguous f32 CPU tensor.
pub(super) fn host(t: &Tensor) -> Vec<f32> {
    let n = t.numel();
    let mut out = vec![0.0_f32; n];
    t.contiguous().copy_data(&mut out, n);
    out
}

/// Rows of `a` (width `wa`) beside rows of `b` (width `wb`): a critic's input.
pub(super) fn side_by_side(a: &[f32], wa: usize, b: &[f32], wb: usize, rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * (wa + wb));
    for r in 0..rows {
        out.extend_from_slice(&a[r * wa..(r + 1) * wa]);
        out.extend_from_slice(&b[r * wb..(r + 1) * wb]);
    }
    out
}

/// The first `keep` of every `width` values per row.
pub(super) fn leading_columns(values: &[f32], width: usize, keep: usize) -> Vec<f32> {
    if keep == width {
        return values.to_vec();
    }
    values.chunks_exact(width).flat_map(|row| &row[..keep]).copied().collect()
}

/// How a network stores each layer's weight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Layout {
    /// `[inputs][outputs]`: the critic ensemble's batched layers.
    InputsByOutputs,
    /// `[outputs][inputs]`: libtorch's `Linear`.
    OutputsByInputs,
}

/// One layer on host memory, its weight as the forward pass reads it, `[inputs][outputs]`.
pub(super) struct HostLayer {
    forward: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
    outputs: usize,
}

impl HostLayer {
    pub(super) fn new(weight: &[f32], bias: &[f32], inputs: usize, outputs: usize, layout: Layout) -> Self {
        let forward = match layout {
            Layout::InputsByOutputs => weight.to_vec(),
            Layout::OutputsByInputs => dense::transpose(weight, outputs, inputs),
        };
        Self { forward, bias: bias.to_vec(), inputs, outputs }
    }

    /// The weight as the backward pass reads it, `[outputs][inputs]` (most nets read here
    /// only run forward, so it is made when asked for).
    fn backward_weight(&self) -> Vec<f32> {
        dense::transpose(&self.forward, self.inputs, self.outputs)
    }
}

/// An MLP, ReLU after every layer but the last.
pub(super) struct HostNet {
    pub(super) layers: Vec<HostLayer>,
    pub(super) layout: Layout,
}

/// Every layer's output for `rows` inputs: ReLU'd for hidden layers, raw for the last.
pub(super) struct Tape {
    pub(super) outputs: Vec<Vec<f32>>,
}

impl Tape {
    pub(super) fn last(&self) -> &[f32] {
        self.outputs.last().map_or(&[], Vec::as_slice)
    }

    pub(super) fn into_last(mut self) -> Vec<f32> {
        self.outputs.pop().unwrap_or_default()
    }
}

/// A layer's weight and bias gradients, in the network's own layout.
pub(super) struct LayerGradient {
    pub(super) weight: Vec<f32>,
    pub(super) bias: Vec<f32>,
}

impl HostNet {
    pub(super) fn forward(&self, input: &[f32], rows: usize) -> Tape {
        let mut outputs: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let x = if i == 0 { input } else { &outputs[i - 1] };
            let mut z = vec![0.0_f32; rows * layer.outputs];
            dense::product(Strided::rows(x, layer.inputs), &layer.forward, layer.inputs, rows, layer.outputs, &mut z);
            for row in z.chunks_exact_mut(layer.outputs) {
                for (v, b) in row.iter_mut().zip(&layer.bias) {
                    *v += b;
                    if i < last {
                        *v = v.max(0.0);
                    }
                }
            }
            outputs.push(z);
        }
        Tape { outputs }
    }

    /// Every layer's gradients for the tape's first `rows` rows, from dL/d(last output).
    pub(super) fn backward(&self, input: &[f32], tape: &Tape, d_output: Vec<f32>, rows: usize) -> Vec<LayerGradient> {
        let mut gradients = Vec::with_capacity(self.layers.len());
        let mut d_z = d_output;
        for (i, layer) in self.layers.iter().enumerate().rev() {
            let x = if i == 0 { &input[..rows * layer.inputs] } else { &tape.outputs[i - 1][..rows * layer.inputs] };
            let mut weight = vec![0.0_f32; layer.inputs * layer.outputs];
            match self.layout {
                Layout::InputsByOutputs => dense::product(
                    Strided::transposed(x, layer.inputs),
                    &d_z,
                    rows,
                    layer.inputs,
                    layer.outputs,
                    &mut weight,
                ),
                Layout::OutputsByInputs => dense::product(
                    Strided::transposed(&d_z, layer.outputs),
                    x,
                    rows,
                    layer.outputs,
                    layer.inputs,
                    &mut weight,
                ),
            }
            gradients.push(LayerGradient { weight, bias: dense::column_sums(&d_z, layer.outputs) });
            if i > 0 {
                d_z = through_relu(layer_input_gradient(layer, &d_z, rows), x);
            }
        }
        gradients.reverse();
        gradients
    }

    /// dL/d(input) for the tape's first `rows` rows, from dL/d(last output), and no weight
    /// gradients (the actor's loss needs a critic's slope in its action only).
    pub(super) fn input_gradient(&self, tape: &Tape, d_output: &[f32], rows: usize) -> Vec<f32> {
        let mut d_z = d_output.to_vec();
        for (i, layer) in self.layers.iter().enumerate().rev() {
            let d_x = layer_input_gradient(layer, &d_z, rows);
            d_z = if i == 0 { d_x } else { through_relu(d_x, &tape.outputs[i - 1][..rows * layer.inputs]) };
        }
        d_z
    }
}

/// dL/d(layer input) from dL/d(layer output) `d_z`, `rows` rows.
fn layer_input_gradient(layer: &HostLayer, d_z: &[f32], rows: usize) -> Vec<f32> {
    let mut d_x = vec![0.0_f32; rows * layer.inputs];
    dense::product(
        Strided::rows(d_z, layer.outputs),
        &layer.backward_weight(),
        layer.outputs,
        rows,
        layer.inputs,
        &mut d_x,
    );
    d_x
}

/// ReLU's backward from its output `h`, as autograd's threshold_backward.
fn through_relu(mut d_x: Vec<f32>, h: &[f32]) -> Vec<f32> {
    for (d, &h) in d_x.iter_mut().zip(h) {
        *d = if h <= 0.0 { 0.0 } else { *d };
    }
    d_x
}

/// Every critic of an ensemble on host memory.
pub(super) fn read_ensemble(ensemble: &CriticEnsemble) -> Vec<HostNet> {
    let critics = ensemble.weights.first().map_or(0, |w| w.size()[0] as usize);
    read_members(ensemble, &(0..critics).collect::<Vec<_>>())
}

/// The critics `members` of an ensemble on host memory, in that order (a REDQ target reads
/// the two of its subset, not all ten).
pub(super) fn read_members(ensemble: &CriticEnsemble, members: &[usize]) -> Vec<HostNet> {
    let weights: Vec<(Vec<f32>, Vec<i64>)> = ensemble.weights.iter().map(|w| (host(w), w.size())).collect();
    let biases: Vec<Vec<f32>> = ensemble.biases.iter().map(host).collect();
    members
        .iter()
        .map(|&k| HostNet {
            layers: weights
                .iter()
                .zip(&biases)
                .map(|((w, size), b)| {
                    let (inputs, outputs) = (size[1] as usize, size[2] as usize);
                    let weight = &w[k * inputs * outputs..(k + 1) * inputs * outputs];
                    HostLayer::new(weight, &b[k * outputs..(k + 1) * outputs], inputs, outputs, Layout::InputsByOutputs)
                })
                .collect(),
            layout: Layout::InputsByOutputs,
        })
        .collect()
}

/// Writes every critic's gradients into the ensemble's (flat) gradient buffers.
pub(super) fn write_ensemble_gradients(ensemble: &CriticEnsemble, per_critic: &[Vec<LayerGradient>]) {
    for (l, (w, b)) in ensemble.weights.iter().zip(&ensemble.biases).enumerate() {
        let weight: Vec<f32> = per_critic.iter().flat_map(|g| g[l].weight.iter().copied()).collect();
        let bias: Vec<f32> = per_critic.iter().flat_map(|g| g[l].bias.iter().copied()).collect();
        w.grad().copy_(&Tensor::from_slice(&weight).view(w.size().as_slice()));
        b.grad().copy_(&Tensor::from_slice(&bias).view(b.size().as_slice()));
    }
}

/// The actor's body and `heads` on host memory, the heads as one last layer (their outputs side
/// by side, in `heads`' order).
pub(super) fn read_actor(actor: &Actor, heads: &[&tch::nn::Linear]) -> HostNet {
    let bias = |layer: &tch::nn::Linear| layer.bs.as_ref().map_or_else(|| vec![0.0; layer.ws.size()[0] as usize], host);
    let linear = |layer: &tch::nn::Linear| {
        let size = layer.ws.size();
        let (outputs, inputs) = (size[0] as usize, size[1] as usize);
        HostLayer::new(&host(&layer.ws), &bias(layer), inputs, outputs, Layout::OutputsByInputs)
    };
    let mut layers: Vec<HostLayer> = actor.body.layers().iter().map(linear).collect();
    // `[outputs][inputs]` weights, so the heads' rows one after another are the joined layer's.
    let weight: Vec<f32> = heads.iter().flat_map(|h| host(&h.ws)).collect();
    let biases: Vec<f32> = heads.iter().flat_map(|h| bias(h)).collect();
    let inputs = heads.first().map_or(0, |h| h.ws.size()[1] as usize);
    layers.push(HostLayer::new(&weight, &biases, inputs, biases.len(), Layout::OutputsByInputs));
    HostNet { layers, layout: Layout::OutputsByInputs }
}

/// The gradients of [`read_actor`]'s net into the actor's buffers: the body's, then the joined
/// layer's split among `heads`.
pub(super) fn write_actor_gradients(actor: &Actor, heads: &[&tch::nn::Linear], gradients: &[LayerGradient]) {
    let write = |layer: &tch::nn::Linear, weight: &[f32], bias: &[f32]| {
        layer.ws.grad().copy_(&Tensor::from_slice(weight).view(layer.ws.size().as_slice()));
        if let Some(b) = &layer.bs {
            b.grad().copy_(&Tensor::from_slice(bias));
        }
    };
    let body = actor.body.layers();
    for (layer, gradient) in body.iter().zip(gradients) {
        write(layer, &gradient.weight, &gradient.bias);
    }
    let Some(joined) = gradients.get(body.len()) else { return };
    let (mut row, inputs) = (0, heads.first().map_or(0, |h| h.ws.size()[1] as usize));
    for head in heads {
        let outputs = head.ws.size()[0] as usize;
        write(head, &joined.weight[row * inputs..(row + outputs) * inputs], &joined.bias[row..row + outputs]);
        row += outputs;
    }
}
