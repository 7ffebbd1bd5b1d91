//! A multilayer perceptron with tanh hidden layers, batched forward and backward
//! passes over row-major `f32` matrices, the products done by `faer`.
//!
//! Parameters live in one flat vector (per layer: the `in x out` weight matrix
//! row-major, then the `out` biases), so the optimiser and checkpoints see one slice.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use crate::filter::noise::standard_normal_pair;

/// The network: layer sizes and the flat parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Mlp {
    /// `[inputs, hidden..., outputs]`.
    pub sizes: Vec<usize>,
    /// Every layer's weights (row-major `in x out`) then biases.
    pub params: Vec<f32>,
}

/// Activations of one forward pass, kept for the backward pass.
#[derive(Clone, Debug, Default)]
pub struct MlpCache {
    /// `acts[0]` is the input, `acts[l]` the output of layer l (tanh for hidden layers).
    acts: Vec<Vec<f32>>,
    rows: usize,
    delta: Vec<f32>,
    next_delta: Vec<f32>,
}

/// `out (m x n) = a (m x k) * b (k x n)` (or `+=` with `accumulate`), row-major slices.
pub fn matmul_rm(
    a: &[f32],
    b: &[f32],
    out: &mut [f32],
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
) {
    let a = MatRef::from_row_major_slice(a, m, k);
    let b = MatRef::from_row_major_slice(b, k, n);
    let out = MatMut::from_row_major_slice_mut(out, m, n);
    let accum = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    matmul(out, accum, a, b, 1.0f32, Par::Seq);
}

impl Mlp {
    /// A network of `sizes` with scaled normal weights (1/sqrt(fan-in), the last layer
    /// times `out_scale`) and zero biases.
    pub fn new(sizes: &[usize], out_scale: f32, rng: &mut Xoshiro256PlusPlus) -> Self {
        let mut params = Vec::new();
        for (l, w) in sizes.windows(2).enumerate() {
            let (fan_in, fan_out) = (w[0], w[1]);
            let scale = (1.0 / fan_in as f64).sqrt()
                * if l + 2 == sizes.len() {
                    f64::from(out_scale)
                } else {
                    1.0
                };
            for _ in 0..fan_in * fan_out {
                params.push((standard_normal_pair(rng).0 * scale) as f32);
            }
            params.extend(std::iter::repeat_n(0.0, fan_out));
        }
        Self {
            sizes: sizes.to_vec(),
            params,
        }
    }

    /// Number of parameters.
    pub fn n_params(&self) -> usize {
        self.params.len()
    }

    /// Inputs per row.
    pub fn inputs(&self) -> usize {
        self.sizes[0]
    }

    /// Outputs per row.
    pub fn outputs(&self) -> usize {
        *self.sizes.last().expect("at least two sizes")
    }

    fn layer_offsets(&self, l: usize) -> (usize, usize, usize) {
        let mut at = 0;
        for w in self.sizes.windows(2).take(l) {
            at += w[0] * w[1] + w[1];
        }
        let (i, o) = (self.sizes[l], self.sizes[l + 1]);
        (at, at + i * o, at + i * o + o)
    }

    /// Forward pass of `rows` input rows (`x`: rows x inputs); returns rows x outputs.
    pub fn forward<'c>(&self, x: &[f32], rows: usize, cache: &'c mut MlpCache) -> &'c [f32] {
        let layers = self.sizes.len() - 1;
        cache.acts.resize_with(layers + 1, Vec::new);
        cache.rows = rows;
        cache.acts[0].clear();
        cache.acts[0].extend_from_slice(&x[..rows * self.inputs()]);
        for l in 0..layers {
            let (wi, bi, end) = self.layer_offsets(l);
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let (done, rest) = cache.acts.split_at_mut(l + 1);
            let out = &mut rest[0];
            out.clear();
            out.resize(rows * o, 0.0);
            matmul_rm(&done[l], &self.params[wi..bi], out, rows, i, o, false);
            let bias = &self.params[bi..end];
            for row in out.chunks_exact_mut(o) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v += b;
                }
                if l + 1 < layers {
                    row.iter_mut().for_each(|v| *v = v.tanh());
                }
            }
        }
        &cache.acts[layers]
    }

    /// Backward pass after [`Self::forward`]: `dout` is dLoss/dOutput (rows x outputs);
    /// the parameter gradient is **added** to `grad`.
    pub fn backward(&self, cache: &mut MlpCache, dout: &[f32], grad: &mut [f32]) {
        let layers = self.sizes.len() - 1;
        let rows = cache.rows;
        cache.delta.clear();
        cache
            .delta
            .extend_from_slice(&dout[..rows * self.outputs()]);
        for l in (0..layers).rev() {
            let (wi, bi, end) = self.layer_offsets(l);
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let input = &cache.acts[l];
            // dW = input^T * delta, db = column sums of delta.
            let xt = MatRef::from_row_major_slice(input, rows, i).transpose();
            let d = MatRef::from_row_major_slice(&cache.delta, rows, o);
            let gw = MatMut::from_row_major_slice_mut(&mut grad[wi..bi], i, o);
            matmul(gw, Accum::Add, xt, d, 1.0f32, Par::Seq);
            for row in cache.delta.chunks_exact(o) {
                for (g, v) in grad[bi..end].iter_mut().zip(row) {
                    *g += v;
                }
            }
            if l == 0 {
                break;
            }
            // delta_prev = (delta * W^T) * (1 - a^2) (tanh).
            cache.next_delta.clear();
            cache.next_delta.resize(rows * i, 0.0);
            let w = MatRef::from_row_major_slice(&self.params[wi..bi], i, o).transpose();
            let nd = MatMut::from_row_major_slice_mut(&mut cache.next_delta, rows, i);
            matmul(nd, Accum::Replace, d, w, 1.0f32, Par::Seq);
            for (nd, a) in cache.next_delta.iter_mut().zip(input) {
                *nd *= 1.0 - a * a;
            }
            std::mem::swap(&mut cache.delta, &mut cache.next_delta);
        }
    }
}
