//! One ensemble member: a multi-layer perceptron, with its forward pass (inference and
//! training) and backward pass, on row-major batches through sgemm.
//!
//! Layout: layer `i` has a row-major weight matrix `w` of shape `[in, out]` and a bias
//! `b` of shape `[out]`; the layer computes `y = act(x · w + b)` for row vectors `x`. The
//! last layer is always linear. Batches are row-major `rows × dim`.

use foresight_proto::Activation;
use rand::Rng;
use rand_distr::StandardNormal;

use super::activation::{bias_activation, bias_activation_deriv};
use super::dispatch::simd_dispatch;
use super::gemm::{gemm, gemm_a_bt, gemm_at_b};

/// One dense layer of one member.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// Activation applied after the affine map.
    pub activation: Activation,
    /// Row-major `[in_dim, out_dim]`.
    pub weight: Vec<f32>,
    /// `[out_dim]`.
    pub bias: Vec<f32>,
}

/// One member: a multi-layer perceptron.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// Layers, input first; the last one is linear.
    pub layers: Vec<Dense>,
}

/// Activations of one member's forward pass kept for the backward pass.
#[derive(Debug, Clone, Default)]
pub struct TrainCache {
    /// `inputs[i]` is the input of layer `i` (`rows × in_i`); `inputs[0]` is the batch.
    pub inputs: Vec<Vec<f32>>,
    /// `rows × out` output of the last layer.
    pub out: Vec<f32>,
    /// `deriv[i]` is `act′(z)` of hidden layer `i` at its pre-activation `z`
    /// (`rows × out_i`), written by the forward pass's activation pass so that the
    /// backward pass only multiplies.
    deriv: Vec<Vec<f32>>,
    /// Scratch for back-propagated gradients.
    grad_a: Vec<f32>,
    grad_b: Vec<f32>,
    rows: usize,
}

impl TrainCache {
    /// Multiplies `g` (∂loss/∂output of layer `layer`, `rows × out`) by that layer's
    /// activation derivative at the last [`Mlp::forward_train`] batch, in place: `g`
    /// becomes ∂loss/∂pre-activation. The last layer is linear (nothing to do).
    pub fn apply_activation_grad(&self, layer: usize, g: &mut [f32]) {
        if let Some(d) = self.deriv.get(layer) {
            multiply(g, d);
        }
    }
}

simd_dispatch! {
    /// `g *= d` element-wise (the same bits in every build).
    fn multiply(g: &mut [f32], d: &[f32]) {
        for (g, &d) in g.iter_mut().zip(d) {
            *g *= d;
        }
    }
}

/// Parameter-shaped buffers of one member (gradients, Adam moments).
#[derive(Debug, Clone, PartialEq)]
pub struct MlpBuffers {
    /// Per layer `[in, out]`.
    pub weight: Vec<Vec<f32>>,
    /// Per layer `[out]`.
    pub bias: Vec<Vec<f32>>,
}

impl MlpBuffers {
    /// Zeros shaped like `mlp`.
    pub fn zeros_like(mlp: &Mlp) -> Self {
        Self {
            weight: mlp
                .layers
                .iter()
                .map(|l| vec![0.0; l.weight.len()])
                .collect(),
            bias: mlp.layers.iter().map(|l| vec![0.0; l.bias.len()]).collect(),
        }
    }

    /// Euclidean norm of all entries.
    pub fn norm(&self) -> f32 {
        let mut total = 0.0f64;
        for v in self.weight.iter().chain(self.bias.iter()) {
            // Sixteen partial sums so the loop vectorises.
            let mut acc = [0.0f32; 16];
            let mut it = v.chunks_exact(16);
            for c in &mut it {
                for (a, &x) in acc.iter_mut().zip(c) {
                    *a += x * x;
                }
            }
            let tail: f32 = it.remainder().iter().map(|x| x * x).sum();
            total += acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64;
        }
        total.sqrt() as f32
    }

    /// Multiplies every entry by `s`.
    pub fn scale(&mut self, s: f32) {
        for v in self.weight.iter_mut().chain(self.bias.iter_mut()) {
            v.iter_mut().for_each(|x| *x *= s);
        }
    }
}

impl Mlp {
    /// A member with layer widths `sizes` (`[in, hidden…, out]`), hidden activation `act`,
    /// weights drawn from a normal truncated at ±2σ with σ = 1/(2√in) (PETS practice),
    /// zero biases.
    pub fn new(sizes: &[usize], act: Activation, rng: &mut impl Rng) -> Self {
        let n = sizes.len() - 1;
        let layers = (0..n)
            .map(|i| {
                let (din, dout) = (sizes[i], sizes[i + 1]);
                let std = 1.0 / (2.0 * (din.max(1) as f32).sqrt());
                let weight = (0..din * dout)
                    .map(|_| loop {
                        let z: f32 = rng.sample(StandardNormal);
                        if z.abs() <= 2.0 {
                            break z * std;
                        }
                    })
                    .collect();
                Dense {
                    in_dim: din,
                    out_dim: dout,
                    activation: if i + 1 == n {
                        Activation::Identity
                    } else {
                        act
                    },
                    weight,
                    bias: vec![0.0; dout],
                }
            })
            .collect();
        Self { layers }
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.layers[0].in_dim
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out_dim)
    }

    /// Widest hidden layer (0 without hidden layers).
    pub fn max_hidden(&self) -> usize {
        let n = self.layers.len();
        self.layers[..n - 1]
            .iter()
            .map(|l| l.out_dim)
            .max()
            .unwrap_or(0)
    }

    /// Multiply-adds of one row through the network.
    pub fn macs_per_row(&self) -> usize {
        self.layers.iter().map(|l| l.in_dim * l.out_dim).sum()
    }

    /// Number of parameters.
    pub fn param_count(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.weight.len() + l.bias.len())
            .sum()
    }

    /// Forward pass of `rows` rows of `x` (`rows × in`) into `out` (`rows × out`), using
    /// `buf_a` and `buf_b` (each at least `rows × max_hidden`) as scratch. Allocation-free,
    /// single-threaded.
    pub fn forward(
        &self,
        rows: usize,
        x: &[f32],
        buf_a: &mut [f32],
        buf_b: &mut [f32],
        out: &mut [f32],
    ) {
        let n = self.layers.len();
        let mut src_is_x = true;
        let mut src_is_a = false;
        for (i, l) in self.layers.iter().enumerate() {
            let last = i + 1 == n;
            let len = rows * l.out_dim;
            // Pick source and destination among x, buf_a, buf_b, out without aliasing.
            match (src_is_x, src_is_a, last) {
                (true, _, true) => gemm(rows, l.in_dim, l.out_dim, x, &l.weight, 0.0, out),
                (true, _, false) => {
                    gemm(rows, l.in_dim, l.out_dim, x, &l.weight, 0.0, buf_a);
                }
                (false, true, true) => gemm(rows, l.in_dim, l.out_dim, buf_a, &l.weight, 0.0, out),
                (false, true, false) => {
                    gemm(rows, l.in_dim, l.out_dim, buf_a, &l.weight, 0.0, buf_b)
                }
                (false, false, true) => gemm(rows, l.in_dim, l.out_dim, buf_b, &l.weight, 0.0, out),
                (false, false, false) => {
                    gemm(rows, l.in_dim, l.out_dim, buf_b, &l.weight, 0.0, buf_a)
                }
            }
            if last {
                bias_activation(&mut out[..len], &l.bias, l.activation);
            } else {
                let dst_is_a = src_is_x || !src_is_a;
                let dst = if dst_is_a { &mut *buf_a } else { &mut *buf_b };
                bias_activation(&mut dst[..len], &l.bias, l.activation);
                src_is_x = false;
                src_is_a = dst_is_a;
            }
        }
    }

    /// Forward pass keeping what [`Mlp::backward`] needs. `x` is `rows × in`. Each layer
    /// is one sgemm into the next layer's input and one pass adding the bias and applying
    /// the activation, which also stores the activation's derivative; the outputs are the
    /// same bits as [`Mlp::forward`]'s. Allocation-free once the cache has grown.
    pub fn forward_train(&self, rows: usize, x: &[f32], cache: &mut TrainCache) {
        let n = self.layers.len();
        cache.rows = rows;
        cache.inputs.resize_with(n, Vec::new);
        cache.deriv.resize_with(n.saturating_sub(1), Vec::new);
        cache.inputs[0].clear();
        cache.inputs[0].extend_from_slice(&x[..rows * self.in_dim()]);
        for (i, l) in self.layers.iter().enumerate() {
            let len = rows * l.out_dim;
            let (src, rest) = cache.inputs.split_at_mut(i + 1);
            let y = if i + 1 == n {
                &mut cache.out
            } else {
                &mut rest[0]
            };
            y.resize(len, 0.0);
            gemm(rows, l.in_dim, l.out_dim, &src[i], &l.weight, 0.0, y);
            if i + 1 == n {
                bias_activation(y, &l.bias, l.activation);
            } else {
                let d = &mut cache.deriv[i];
                d.resize(len, 0.0);
                bias_activation_deriv(y, d, &l.bias, l.activation);
            }
        }
    }

    /// Backward pass of the batch last given to [`Mlp::forward_train`]: `d_out`
    /// (`rows × out`) is ∂loss/∂output; writes ∂loss/∂parameters into `grads`
    /// (overwriting); `d_out` is left unchanged. Allocation-free once the cache has grown,
    /// apart from sgemm's packing buffers.
    pub fn backward(&self, cache: &mut TrainCache, d_out: &mut [f32], grads: &mut MlpBuffers) {
        let rows = cache.rows;
        let n = self.layers.len();
        let TrainCache {
            inputs,
            deriv,
            grad_a,
            grad_b,
            ..
        } = cache;
        // `cur` holds ∂loss/∂pre-activation of layer i.
        grad_a.clear();
        grad_a.extend_from_slice(&d_out[..rows * self.out_dim()]);
        let (mut cur, mut nxt) = (grad_a, grad_b);
        for i in (0..n).rev() {
            let l = &self.layers[i];
            // The bias gradient (column sums) in the same pass that applies the hidden
            // layers' activation derivative (the last layer is linear).
            if i + 1 == n {
                column_sums(cur, &mut grads.bias[i]);
            } else {
                scale_column_sums(cur, &deriv[i], &mut grads.bias[i]);
            }
            gemm_at_b(
                rows,
                l.in_dim,
                l.out_dim,
                &inputs[i],
                cur,
                0.0,
                &mut grads.weight[i],
            );
            if i > 0 {
                nxt.resize(rows * l.in_dim, 0.0);
                gemm_a_bt(rows, l.out_dim, l.in_dim, cur, &l.weight, nxt);
                std::mem::swap(&mut cur, &mut nxt);
            }
        }
    }
}

simd_dispatch! {
    /// `sums[j] = Σ_r g[r, j]` over the rows of `g` (`rows × sums.len()`), vectorised
    /// across columns (the same bits in every build).
    fn column_sums(g: &[f32], sums: &mut [f32]) {
        sums.iter_mut().for_each(|x| *x = 0.0);
        for row in g.chunks_exact(sums.len().max(1)) {
            for (s, &v) in sums.iter_mut().zip(row) {
                *s += v;
            }
        }
    }
}

simd_dispatch! {
    /// `g *= d` element-wise, then `sums[j] = Σ_r g[r, j]`, in one pass (the same bits in
    /// every build).
    fn scale_column_sums(g: &mut [f32], d: &[f32], sums: &mut [f32]) {
        sums.iter_mut().for_each(|x| *x = 0.0);
        let w = sums.len().max(1);
        for (row, dr) in g.chunks_exact_mut(w).zip(d.chunks_exact(w)) {
            for ((s, v), &dv) in sums.iter_mut().zip(row).zip(dr) {
                *v *= dv;
                *s += *v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn numeric_loss(mlp: &Mlp, x: &[f32], rows: usize, w: &[f32]) -> f64 {
        let mut out = vec![0.0; rows * mlp.out_dim()];
        let mut a = vec![0.0; rows * mlp.max_hidden()];
        let mut b = a.clone();
        mlp.forward(rows, x, &mut a, &mut b, &mut out);
        out.iter().zip(w).map(|(&o, &w)| (o * w) as f64).sum()
    }

    /// The unfused training pass this module used before the activation pass stored the
    /// derivative: sgemm, bias, a copy and the activation per layer forward; the
    /// derivative recomputed from the pre-activation and the bias gradient as a second
    /// pass backward. Returns the output and the gradients.
    fn unfused_pass(mlp: &Mlp, rows: usize, x: &[f32], d_out: &[f32]) -> (Vec<f32>, MlpBuffers) {
        use super::super::activation::{activate, activation_grad};
        let n = mlp.layers.len();
        let mut inputs = vec![x[..rows * mlp.in_dim()].to_vec()];
        let mut pre = vec![];
        for l in &mlp.layers {
            let mut z = vec![0.0; rows * l.out_dim];
            gemm(
                rows,
                l.in_dim,
                l.out_dim,
                inputs.last().unwrap(),
                &l.weight,
                0.0,
                &mut z,
            );
            bias_activation(&mut z, &l.bias, Activation::Identity);
            let mut a = z.clone();
            activate(&mut a, l.activation);
            pre.push(z);
            inputs.push(a);
        }
        let mut g = MlpBuffers::zeros_like(mlp);
        let mut cur = d_out.to_vec();
        for i in (0..n).rev() {
            let l = &mlp.layers[i];
            if l.activation != Activation::Identity {
                activation_grad(&mut cur, &pre[i], &inputs[i + 1], l.activation);
            }
            gemm_at_b(
                rows,
                l.in_dim,
                l.out_dim,
                &inputs[i],
                &cur,
                0.0,
                &mut g.weight[i],
            );
            for row in cur.chunks_exact(l.out_dim) {
                for (b, &v) in g.bias[i].iter_mut().zip(row) {
                    *b += v;
                }
            }
            let mut nxt = vec![0.0; rows * l.in_dim];
            gemm_a_bt(rows, l.out_dim, l.in_dim, &cur, &l.weight, &mut nxt);
            cur = nxt;
        }
        (inputs.pop().unwrap(), g)
    }

    /// The fused training pass (activation and its derivative in one pass, the derivative
    /// and the bias gradient in one pass) gives the unfused pass's outputs bit for bit and
    /// its gradients bit for bit on the generic path; the AVX paths' exponential uses
    /// fused multiply-adds, so there the derivative may differ in the last bits. Several
    /// row counts (vector tails) and every activation; also run on every lower path by
    /// `determinism_holds_on_every_lower_path`.
    #[test]
    fn training_pass_matches_the_unfused_path() {
        use super::super::dispatch::{isa, Isa};
        for act in [Activation::Silu, Activation::Tanh, Activation::Relu] {
            for rows in [1usize, 7, 64, 131] {
                let mut rng = ChaCha8Rng::seed_from_u64(rows as u64);
                let mut mlp = Mlp::new(&[5, 24, 19, 6], act, &mut rng);
                for l in &mut mlp.layers {
                    l.bias
                        .iter_mut()
                        .for_each(|b| *b = rng.random_range(-0.5..0.5));
                }
                let x: Vec<f32> = (0..rows * 5).map(|_| rng.random_range(-2.0..2.0)).collect();
                let d: Vec<f32> = (0..rows * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
                let (out, want) = unfused_pass(&mlp, rows, &x, &d);
                let mut cache = TrainCache::default();
                let mut g = MlpBuffers::zeros_like(&mlp);
                // Twice through one cache: the second pass reuses grown buffers.
                for _ in 0..2 {
                    mlp.forward_train(rows, &x, &mut cache);
                    let mut dd = d.clone();
                    mlp.backward(&mut cache, &mut dd, &mut g);
                    assert_eq!(dd, d, "d_out is left unchanged");
                }
                assert_eq!(cache.out, out, "{act:?}, {rows} rows: outputs");
                let pairs = want
                    .weight
                    .iter()
                    .chain(&want.bias)
                    .zip(g.weight.iter().chain(&g.bias));
                for (w, h) in pairs {
                    if isa() == Isa::Generic {
                        assert_eq!(w, h, "{act:?}, {rows} rows: generic gradients");
                    }
                    let scale = w.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
                    for (a, b) in w.iter().zip(h) {
                        assert!(
                            (a - b).abs() <= 1e-5 * scale,
                            "{act:?}, {rows} rows: gradient {a} vs {b}"
                        );
                    }
                }
            }
        }
    }

    /// Backward pass against central finite differences for every activation, on a
    /// linear functional of the output.
    #[test]
    fn backward_matches_finite_differences() {
        for act in [Activation::Silu, Activation::Tanh, Activation::Relu] {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut mlp = Mlp::new(&[3, 8, 8, 4], act, &mut rng);
            for l in &mut mlp.layers {
                l.bias
                    .iter_mut()
                    .for_each(|b| *b = rng.random_range(-0.5..0.5));
            }
            let rows = 6;
            let x: Vec<f32> = (0..rows * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
            let w: Vec<f32> = (0..rows * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut cache = TrainCache::default();
            mlp.forward_train(rows, &x, &mut cache);
            let mut plain = vec![0.0; rows * 4];
            let mut a = vec![0.0; rows * 8];
            let mut b = a.clone();
            mlp.forward(rows, &x, &mut a, &mut b, &mut plain);
            assert_eq!(plain, cache.out, "forward and forward_train agree");
            let mut d = w.clone();
            let mut g = MlpBuffers::zeros_like(&mlp);
            mlp.backward(&mut cache, &mut d, &mut g);
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for li in 0..mlp.layers.len() {
                for pi in 0..mlp.layers[li].weight.len() + mlp.layers[li].bias.len() {
                    let h = 1e-2f32;
                    let get = |m: &mut Mlp| -> *mut f32 {
                        let l = &mut m.layers[li];
                        if pi < l.weight.len() {
                            &mut l.weight[pi]
                        } else {
                            &mut l.bias[pi - l.weight.len()]
                        }
                    };
                    let p = get(&mut mlp);
                    // SAFETY: p points into mlp, which is not otherwise borrowed here.
                    let orig = unsafe { *p };
                    unsafe { *p = orig + h };
                    let lp = numeric_loss(&mlp, &x, rows, &w);
                    unsafe { *p = orig - h };
                    let lm = numeric_loss(&mlp, &x, rows, &w);
                    unsafe { *p = orig };
                    let fd = (lp - lm) / (2.0 * h as f64);
                    let an = if pi < mlp.layers[li].weight.len() {
                        g.weight[li][pi]
                    } else {
                        g.bias[li][pi - mlp.layers[li].weight.len()]
                    } as f64;
                    num += (fd - an).powi(2);
                    den += fd.powi(2);
                }
            }
            let rel = (num / den).sqrt();
            // ReLU has kinks, so finite differences are rougher there.
            let tol = if act == Activation::Relu { 3e-2 } else { 3e-3 };
            assert!(rel < tol, "{act:?}: relative gradient error {rel}");
        }
    }
}
