//! The dense-network kernel: an ensemble of E independent multi-layer perceptrons,
//! evaluated together on batches through `matrixmultiply::sgemm`, with a vectorised
//! activation, a backward pass and AdamW.
//!
//! Layout: member `k`, layer `i` has a row-major weight matrix `w` of shape `[in, out]` and
//! a bias `b` of shape `[out]`; the layer computes `y = act(x · w + b)` for row vectors `x`.
//! The last layer is always linear. Batches are row-major `rows × dim`.
//!
//! `sgemm` is always called single-threaded (matrixmultiply is built without its
//! `threading` feature); parallelism comes from rayon over members × row chunks, see
//! [`run_batched`].

use foresight_proto::Activation;
use rand::Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

/// Largest number of rows of one parallel task of [`run_batched`].
pub const ROW_CHUNK: usize = 256;
/// Smallest number of rows of one parallel task; every task starts at a multiple of it.
/// Results never depend on the task size.
pub const MIN_ROW_CHUNK: usize = 64;

/// Task size for `counts` rows per member: [`ROW_CHUNK`], halved (down to
/// [`MIN_ROW_CHUNK`]) until there are at least four tasks per rayon thread.
pub fn chunk_rows(counts: &[usize]) -> usize {
    let total: usize = counts.iter().sum();
    let want = 4 * rayon::current_num_threads();
    let mut chunk = ROW_CHUNK;
    while chunk > MIN_ROW_CHUNK
        && counts.iter().map(|c| c.div_ceil(chunk)).sum::<usize>() < want
        && total > 0
    {
        chunk /= 2;
    }
    chunk
}

/// `c (m×n) = a (m×k) · b (k×n) + beta · c`, all row-major contiguous (single-threaded
/// sgemm; callers split rows over rayon). Also used by the benchmarks' peak measurement.
#[inline]
pub(crate) fn gemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the asserts above bound every access of the strided views.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            k as isize,
            1,
            b.as_ptr(),
            n as isize,
            1,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// `c (k×n) = aᵀ · b + beta · c` where `a` is `m × k` and `b` is `m × n` (weight gradients).
#[inline]
fn gemm_at_b(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) {
    assert!(a.len() >= m * k && b.len() >= m * n && c.len() >= k * n);
    if k == 0 || n == 0 {
        return;
    }
    // SAFETY: the asserts above bound every access of the strided views.
    unsafe {
        matrixmultiply::sgemm(
            k,
            m,
            n,
            1.0,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            n as isize,
            1,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// `c (m×k) = a · bᵀ` where `a` is `m × n` and `b` is `k × n` (input gradients).
#[inline]
fn gemm_a_bt(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    assert!(a.len() >= m * n && b.len() >= k * n && c.len() >= m * k);
    if m == 0 || k == 0 {
        return;
    }
    // SAFETY: the asserts above bound every access of the strided views.
    unsafe {
        matrixmultiply::sgemm(
            m,
            n,
            k,
            1.0,
            a.as_ptr(),
            n as isize,
            1,
            b.as_ptr(),
            1,
            n as isize,
            0.0,
            c.as_mut_ptr(),
            k as isize,
            1,
        );
    }
}

/// `eˣ` by range reduction and a degree-6 polynomial (Cephes `expf`), ≤ 2 ulp on
/// `[-87, 88]`, inputs clamped to that range. Branch-free so that loops over slices
/// auto-vectorise.
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    exp_approx_with::<false>(x)
}

/// `a·b + c`, fused (one rounding) when `FMA` — only instantiated with `FMA = true` inside
/// functions compiled with the `fma` target feature, where it is a single instruction.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// [`exp_approx`] with fused multiply-adds when `FMA` (slightly more accurate, and about
/// a third faster in the activation loops).
#[inline(always)]
pub fn exp_approx_with<const FMA: bool>(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round x·log2(e) to the nearest integer with the 1.5·2²³ trick; the low mantissa bits
    // of `y` are then the integer itself.
    let y = madd::<FMA>(x, std::f32::consts::LOG2_E, 12_582_912.0);
    let k = (y.to_bits() as i32).wrapping_sub(0x4B40_0000);
    let kf = y - 12_582_912.0;
    let r = madd::<FMA>(kf, -0.693_359_4, x);
    let r = madd::<FMA>(kf, 2.121_944_4e-4, r);
    let mut p = 1.987_569_1e-4f32;
    p = madd::<FMA>(p, r, 1.398_199_9e-3);
    p = madd::<FMA>(p, r, 8.333_452e-3);
    p = madd::<FMA>(p, r, 4.166_579_6e-2);
    p = madd::<FMA>(p, r, 1.666_666_5e-1);
    p = madd::<FMA>(p, r, 0.5);
    let e = madd::<FMA>(p, r * r, r) + 1.0;
    e * f32::from_bits(((k + 127) as u32) << 23)
}

/// Logistic sigmoid through [`exp_approx`].
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_approx(-x))
}

/// `ln(y)` for `y ∈ [1, 2]` (Cephes `logf` polynomial), branch-free.
#[inline(always)]
fn ln_1_to_2(y: f32) -> f32 {
    let big = y > std::f32::consts::SQRT_2;
    let m = if big { 0.5 * y } else { y };
    let e = if big { 1.0f32 } else { 0.0 };
    let x = m - 1.0;
    let z = x * x;
    let mut p = 7.037_683_6e-2f32;
    p = p * x - 1.151_461e-1;
    p = p * x + 1.167_699_9e-1;
    p = p * x - 1.242_014_1e-1;
    p = p * x + 1.424_932_3e-1;
    p = p * x - 1.666_805_8e-1;
    p = p * x + 2.000_071_4e-1;
    p = p * x - 2.499_999_4e-1;
    p = p * x + 0.333_333_3;
    let mut r = x * (z * p);
    r += -2.121_944_4e-4 * e;
    r += -0.5 * z;
    (x + r) + 0.693_359_4 * e
}

/// `ln(1 + eˣ)`, numerically stable, through [`exp_approx`] and a polynomial logarithm
/// (absolute error below 1e-6). Used for the log-variance soft clamp in training and
/// prediction alike.
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + ln_1_to_2(1.0 + exp_approx(-x.abs()))
}

/// Applies `y = act(y + bias)` row by row, in place; `y` is `rows × bias.len()`.
///
/// Dispatches at run time to an AVX-512+FMA or AVX2+FMA build of the same loop where the
/// CPU has them (those use fused multiply-adds in `exp`, so their results differ from the
/// baseline build in the last bits; on one machine results are always reproducible).
pub fn bias_activation(y: &mut [f32], bias: &[f32], act: Activation) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512_fma() {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { bias_activation_avx512(y, bias, act) };
        }
        if has_avx2_fma() {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { bias_activation_avx2(y, bias, act) };
        }
    }
    bias_activation_generic::<false>(y, bias, act)
}

#[cfg(target_arch = "x86_64")]
fn has_avx512_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn bias_activation_avx512(y: &mut [f32], bias: &[f32], act: Activation) {
    bias_activation_generic::<true>(y, bias, act)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn bias_activation_avx2(y: &mut [f32], bias: &[f32], act: Activation) {
    bias_activation_generic::<true>(y, bias, act)
}

#[inline(always)]
fn bias_activation_generic<const FMA: bool>(y: &mut [f32], bias: &[f32], act: Activation) {
    let n = bias.len();
    if n == 0 {
        return;
    }
    for row in y.chunks_exact_mut(n) {
        for (v, &b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    }
    // One flat pass, so that only the very end of the buffer misses the vector loop.
    activate_generic::<FMA>(y, act);
}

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
    /// `pre[i]` is the pre-activation `x·w + b` of layer `i` (`rows × out_i`).
    pub pre: Vec<Vec<f32>>,
    /// `rows × out` output of the last layer.
    pub out: Vec<f32>,
    /// Scratch for back-propagated gradients.
    grad_a: Vec<f32>,
    grad_b: Vec<f32>,
    rows: usize,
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

    /// Forward pass keeping what [`Mlp::backward`] needs. `x` is `rows × in`.
    pub fn forward_train(&self, rows: usize, x: &[f32], cache: &mut TrainCache) {
        let n = self.layers.len();
        cache.rows = rows;
        cache.inputs.resize_with(n, Vec::new);
        cache.pre.resize_with(n, Vec::new);
        cache.inputs[0].clear();
        cache.inputs[0].extend_from_slice(&x[..rows * self.in_dim()]);
        for (i, l) in self.layers.iter().enumerate() {
            let len = rows * l.out_dim;
            let pre = &mut cache.pre[i];
            pre.resize(len, 0.0);
            gemm(
                rows,
                l.in_dim,
                l.out_dim,
                &cache.inputs[i],
                &l.weight,
                0.0,
                pre,
            );
            bias_activation(pre, &l.bias, Activation::Identity);
            let next = if i + 1 == n {
                &mut cache.out
            } else {
                &mut cache.inputs[i + 1]
            };
            next.clear();
            next.extend_from_slice(&cache.pre[i]);
            activate(next, l.activation);
        }
    }

    /// Backward pass of the batch last given to [`Mlp::forward_train`]: `d_out`
    /// (`rows × out`) is ∂loss/∂output; writes ∂loss/∂parameters into `grads`
    /// (overwriting). `d_out` is used as scratch.
    pub fn backward(&self, cache: &mut TrainCache, d_out: &mut [f32], grads: &mut MlpBuffers) {
        let rows = cache.rows;
        let n = self.layers.len();
        let TrainCache {
            inputs,
            pre,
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
            // Activation derivative (the last layer is linear).
            if l.activation != Activation::Identity {
                activation_grad(cur, &pre[i], &inputs[i + 1], l.activation);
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
            let gb = &mut grads.bias[i];
            gb.iter_mut().for_each(|x| *x = 0.0);
            for row in cur.chunks_exact(l.out_dim) {
                for (b, &g) in gb.iter_mut().zip(row) {
                    *b += g;
                }
            }
            if i > 0 {
                nxt.resize(rows * l.in_dim, 0.0);
                gemm_a_bt(rows, l.out_dim, l.in_dim, cur, &l.weight, nxt);
                std::mem::swap(&mut cur, &mut nxt);
            }
        }
    }
}

/// Applies `act` element-wise in place (dispatching like [`bias_activation`]).
pub fn activate(y: &mut [f32], act: Activation) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512_fma() {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { activate_avx512(y, act) };
        }
        if has_avx2_fma() {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { activate_avx2(y, act) };
        }
    }
    activate_generic::<false>(y, act)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn activate_avx512(y: &mut [f32], act: Activation) {
    activate_generic::<true>(y, act)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn activate_avx2(y: &mut [f32], act: Activation) {
    activate_generic::<true>(y, act)
}

#[inline(always)]
fn activate_generic<const FMA: bool>(y: &mut [f32], act: Activation) {
    match act {
        Activation::Silu => y
            .iter_mut()
            .for_each(|v| *v /= 1.0 + exp_approx_with::<FMA>(-*v)),
        Activation::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
        Activation::Tanh => y
            .iter_mut()
            .for_each(|v| *v = 2.0 / (1.0 + exp_approx_with::<FMA>(-2.0 * *v)) - 1.0),
        Activation::Identity => {}
    }
}

/// Multiplies `g` (∂loss/∂activation) by the activation's derivative, in place: `z` is
/// the pre-activation and `a = act(z)`. Dispatched like [`bias_activation`].
pub fn activation_grad(g: &mut [f32], z: &[f32], a: &[f32], act: Activation) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { activation_grad_avx512(g, z, a, act) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { activation_grad_avx2(g, z, a, act) };
        }
    }
    activation_grad_generic(g, z, a, act)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn activation_grad_avx512(g: &mut [f32], z: &[f32], a: &[f32], act: Activation) {
    activation_grad_generic(g, z, a, act)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn activation_grad_avx2(g: &mut [f32], z: &[f32], a: &[f32], act: Activation) {
    activation_grad_generic(g, z, a, act)
}

#[inline(always)]
fn activation_grad_generic(g: &mut [f32], z: &[f32], a: &[f32], act: Activation) {
    match act {
        Activation::Silu => {
            for (g, &zz) in g.iter_mut().zip(z.iter()) {
                let s = sigmoid(zz);
                *g *= s * (1.0 + zz * (1.0 - s));
            }
        }
        Activation::Relu => {
            for (g, &zz) in g.iter_mut().zip(z.iter()) {
                *g = if zz > 0.0 { *g } else { 0.0 };
            }
        }
        Activation::Tanh => {
            for (g, &aa) in g.iter_mut().zip(a.iter()) {
                *g *= 1.0 - aa * aa;
            }
        }
        Activation::Identity => {}
    }
}

/// AdamW (decoupled weight decay on the weight matrices, not on biases).
#[derive(Debug, Clone)]
pub struct AdamW {
    /// Learning rate.
    pub lr: f32,
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// ε.
    pub eps: f32,
    /// Decoupled weight decay.
    pub weight_decay: f32,
    m: MlpBuffers,
    v: MlpBuffers,
    t: u32,
}

impl AdamW {
    /// Optimiser state for one member.
    pub fn new(mlp: &Mlp, lr: f32, weight_decay: f32) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            m: MlpBuffers::zeros_like(mlp),
            v: MlpBuffers::zeros_like(mlp),
            t: 0,
        }
    }

    /// One update of `mlp` with gradients `g`.
    pub fn step(&mut self, mlp: &mut Mlp, g: &MlpBuffers) {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        let step = self.lr / c1;
        let c2s = 1.0 / c2.sqrt();
        let (eps, decay) = (self.eps, self.lr * self.weight_decay);
        for (i, l) in mlp.layers.iter_mut().enumerate() {
            for (((w, &gw), m), v) in l
                .weight
                .iter_mut()
                .zip(&g.weight[i])
                .zip(self.m.weight[i].iter_mut())
                .zip(self.v.weight[i].iter_mut())
            {
                *m = b1 * *m + (1.0 - b1) * gw;
                *v = b2 * *v + (1.0 - b2) * gw * gw;
                *w -= step * *m / (v.sqrt() * c2s + eps) + decay * *w;
            }
            for (((w, &gw), m), v) in l
                .bias
                .iter_mut()
                .zip(&g.bias[i])
                .zip(self.m.bias[i].iter_mut())
                .zip(self.v.bias[i].iter_mut())
            {
                *m = b1 * *m + (1.0 - b1) * gw;
                *v = b2 * *v + (1.0 - b2) * gw * gw;
                *w -= step * *m / (v.sqrt() * c2s + eps);
            }
        }
    }
}

/// Reusable buffers of [`run_batched`]: per member `cap` rows of input, two hidden
/// scratch buffers and the output. Grows on demand, never shrinks.
#[derive(Debug, Clone, Default)]
pub struct BatchWorkspace {
    cap: usize,
    input: Vec<f32>,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    out: Vec<f32>,
}

impl BatchWorkspace {
    /// Rows per member the buffers hold (a multiple of [`ROW_CHUNK`]).
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Makes room for `rows` rows per member of `members` (allocates only when growing).
    pub fn reserve(&mut self, members: &[Mlp], rows: usize) {
        let cap = rows.div_ceil(ROW_CHUNK).max(1) * ROW_CHUNK;
        let e = members.len();
        let (din, dout, dh) = (
            members[0].in_dim(),
            members[0].out_dim(),
            members[0].max_hidden().max(1),
        );
        // Also correct when the workspace moves to an ensemble of another shape.
        self.cap = cap.max(self.cap);
        let cap = self.cap;
        for (v, width) in [
            (&mut self.input, din),
            (&mut self.buf_a, dh),
            (&mut self.buf_b, dh),
            (&mut self.out, dout),
        ] {
            if v.len() < e * cap * width {
                v.resize(e * cap * width, 0.0);
            }
        }
    }

    /// Output of member `k` after [`run_batched`]: `cap × out` rows (only the first
    /// `counts[k]` are meaningful).
    pub fn output(&self, members: &[Mlp], k: usize) -> &[f32] {
        let dout = members[0].out_dim();
        &self.out[k * self.cap * dout..(k + 1) * self.cap * dout]
    }
}

/// Evaluates `counts[k]` rows on member `k`, for all members at once, in parallel over
/// members × chunks of [`chunk_rows`] rows (a power of two between [`MIN_ROW_CHUNK`] and
/// [`ROW_CHUNK`], so chunks start at multiples of [`MIN_ROW_CHUNK`]). For each chunk, `gather(k, row0, input)` fills
/// the chunk's input rows (`input.len() / in_dim` rows starting at member row `row0`), the
/// chunk is pushed through the network, and `post(k, row0, out)` may transform the output
/// rows in place. Afterwards [`BatchWorkspace::output`] holds the outputs. The result of a
/// row depends only on its inputs (not on the thread count). Call
/// [`BatchWorkspace::reserve`] first; does not allocate.
pub fn run_batched<G, P>(
    members: &[Mlp],
    counts: &[usize],
    ws: &mut BatchWorkspace,
    gather: G,
    post: P,
) where
    G: Fn(usize, usize, &mut [f32]) + Sync,
    P: Fn(usize, usize, &mut [f32]) + Sync,
{
    let e = members.len();
    assert_eq!(counts.len(), e);
    let cap = ws.cap;
    assert!(
        counts.iter().all(|&c| c <= cap),
        "BatchWorkspace::reserve first"
    );
    let din = members[0].in_dim();
    let dout = members[0].out_dim();
    let dh = members[0].max_hidden().max(1);
    let chunk = chunk_rows(counts);
    let chunks_per_member = cap / chunk;
    let BatchWorkspace {
        input,
        buf_a,
        buf_b,
        out,
        ..
    } = ws;
    input[..e * cap * din]
        .par_chunks_mut(chunk * din)
        .zip(buf_a[..e * cap * dh].par_chunks_mut(chunk * dh))
        .zip(buf_b[..e * cap * dh].par_chunks_mut(chunk * dh))
        .zip(out[..e * cap * dout].par_chunks_mut(chunk * dout))
        .enumerate()
        .with_max_len(1)
        .for_each(|(t, (((inp, a), b), o))| {
            let k = t / chunks_per_member;
            let row0 = (t % chunks_per_member) * chunk;
            if row0 >= counts[k] {
                return;
            }
            let rows = (counts[k] - row0).min(chunk);
            let inp = &mut inp[..rows * din];
            gather(k, row0, inp);
            let o = &mut o[..rows * dout];
            members[k].forward(rows, inp, a, b, o);
            post(k, row0, o);
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn exp_approx_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let e = exp_approx(x) as f64;
            let t = (x as f64).exp();
            worst = worst.max(((e - t) / t).abs());
            x += 0.0137;
        }
        assert!(worst < 5e-7, "relative error {worst}");
        let mut x = -87.0f32;
        while x < 88.0 {
            let t = (x as f64).exp();
            let e = exp_approx_with::<true>(x) as f64;
            assert!(((e - t) / t).abs() < 5e-7, "fma variant at {x}");
            x += 0.0137;
        }
        assert_eq!(exp_approx(-1000.0), exp_approx(-87.0));
        assert!(exp_approx(1000.0).is_finite());
    }

    #[test]
    fn softplus_is_accurate() {
        let mut x = -30.0f32;
        while x < 30.0 {
            let t = (x as f64).exp().ln_1p();
            let s = softplus(x) as f64;
            assert!(
                (s - t).abs() < 1e-6 * (1.0 + t),
                "softplus({x}) = {s}, want {t}"
            );
            x += 0.0071;
        }
    }

    #[test]
    fn activations_match_reference() {
        let xs: Vec<f32> = (0..200).map(|i| (i as f32 - 100.0) * 0.173).collect();
        for act in [
            Activation::Silu,
            Activation::Relu,
            Activation::Tanh,
            Activation::Identity,
        ] {
            let mut y = xs.clone();
            bias_activation(&mut y, &[0.25], act);
            let mut g = xs.clone();
            bias_activation_generic::<false>(&mut g, &[0.25], act);
            for (&a, &b) in y.iter().zip(&g) {
                assert!(
                    (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                    "dispatched and baseline builds agree"
                );
            }
            for (&x, &y) in xs.iter().zip(&y) {
                let z = (x + 0.25) as f64;
                let r = match act {
                    Activation::Silu => z / (1.0 + (-z).exp()),
                    Activation::Relu => z.max(0.0),
                    Activation::Tanh => z.tanh(),
                    Activation::Identity => z,
                };
                assert!((y as f64 - r).abs() < 1e-5 * (1.0 + r.abs()), "{act:?} {z}");
            }
        }
    }

    fn numeric_loss(mlp: &Mlp, x: &[f32], rows: usize, w: &[f32]) -> f64 {
        let mut out = vec![0.0; rows * mlp.out_dim()];
        let mut a = vec![0.0; rows * mlp.max_hidden()];
        let mut b = a.clone();
        mlp.forward(rows, x, &mut a, &mut b, &mut out);
        out.iter().zip(w).map(|(&o, &w)| (o * w) as f64).sum()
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
