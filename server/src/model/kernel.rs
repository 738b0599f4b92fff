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

use super::ensemble::Decode;

/// Largest number of rows of one member pushed through the network in one call (one
/// sgemm per layer): bigger calls amortise the packing of the weights over more rows, but
/// the two hidden-activation buffers of a call must stay in L2.
pub const ROW_CHUNK: usize = 512;
/// Target number of rows of one parallel task of [`run_batched`] when there are many
/// more rows than threads (extra tasks let idle threads steal work).
pub const TASK_ROWS: usize = 768;
/// Parallel tasks per rayon thread of [`run_batched`] (at least, when rows allow).
pub const TASKS_PER_THREAD: usize = 4;
/// Granularity of [`BatchWorkspace`] capacities, rows.
const CAP_ROUND: usize = 64;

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

/// `ln(x)` for positive normal `x`: exponent and mantissa split, then the polynomial of
/// `ln` on `[1, 2]` (absolute error below 1e-6 on the mantissa part). Branch-free, so that
/// loops over slices vectorise (unlike `f32::ln`, a scalar libm call).
#[inline(always)]
pub fn ln_approx(x: f32) -> f32 {
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    e as f32 * std::f32::consts::LN_2 + ln_1_to_2(m)
}

/// [`ln_approx`] of every value, in place (dispatched like [`bias_activation`]).
pub fn ln_in_place(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { ln_in_place_avx512(x) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { ln_in_place_avx2(x) };
        }
    }
    ln_in_place_generic(x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn ln_in_place_avx512(x: &mut [f32]) {
    ln_in_place_generic(x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn ln_in_place_avx2(x: &mut [f32]) {
    ln_in_place_generic(x)
}

#[inline(always)]
fn ln_in_place_generic(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = ln_approx(*v));
}

/// The standard normal quantile `Φ⁻¹(u)` for `u ∈ (0, 1)`, as `√2·erfinv(2u − 1)` with
/// Giles' single-precision `erfinv` ("Approximating the erfinv function", GPU Computing
/// Gems, 2011): both polynomial branches are evaluated and one selected, so that the
/// function is branch-free and vectorises. `1 − u` and `1 + (2u − 1)` are formed as
/// `4u(1 − u)`, exact for the dyadic `u` of [`counter_normal`].
#[inline(always)]
pub fn normal_quantile(u: f32) -> f32 {
    let x = 2.0 * u - 1.0;
    let w = -ln_approx(4.0 * u * (1.0 - u));
    let c = w - 2.5;
    let mut p = 2.810_226_4e-8f32;
    p = 3.432_739_4e-7 + p * c;
    p = -3.523_387_7e-6 + p * c;
    p = -4.391_506_5e-6 + p * c;
    p = 2.185_808_7e-4 + p * c;
    p = -1.253_725e-3 + p * c;
    p = -4.177_681_6e-3 + p * c;
    p = 2.466_407_3e-1 + p * c;
    p = 1.501_409_4 + p * c;
    let t = w.max(0.0).sqrt() - 3.0;
    let mut q = -2.002_142_6e-4f32;
    q = 1.009_505_6e-4 + q * t;
    q = 1.349_343_2e-3 + q * t;
    q = -3.673_428_4e-3 + q * t;
    q = 5.739_507_7e-3 + q * t;
    q = -7.622_461_3e-3 + q * t;
    q = 9.438_870_5e-3 + q * t;
    q = 1.001_674 + q * t;
    q = 2.832_976_8 + q * t;
    let r = if w < 5.0 { p } else { q };
    std::f32::consts::SQRT_2 * r * x
}

/// MurmurHash3's 32-bit finaliser.
#[inline(always)]
fn fmix32(mut h: u32) -> u32 {
    h ^= h >> 16;
    h = h.wrapping_mul(0x85eb_ca6b);
    h ^= h >> 13;
    h = h.wrapping_mul(0xc2b2_ae35);
    h ^ (h >> 16)
}

/// Standard normal number `d` of the stream `key`: a counter-based generator (no state,
/// random access), `u = (⌊h/2⁹⌋ + ½)·2⁻²³` from two rounds of `fmix32` (the MurmurHash3
/// finaliser) over the key and the counter, then [`normal_quantile`]. Tails are cut at ±5.3σ (mass ≈ 1e-7).
#[inline(always)]
pub fn counter_normal(key: u64, d: u32) -> f32 {
    counter_normal_parts(
        key as u32,
        ((key >> 32) as u32).wrapping_add(d.wrapping_mul(0x9e37_79b9)),
    )
}

#[inline(always)]
fn counter_normal_parts(lo: u32, hi: u32) -> f32 {
    let h = fmix32(lo ^ fmix32(hi));
    let u = ((h >> 9) as i32 as f32 + 0.5) * (1.0 / 8_388_608.0);
    normal_quantile(u)
}

/// `out[r·dim + d] = counter_normal(keys[r], d)` for every row `r` of `keys`, vectorised
/// (dispatched like [`bias_activation`]; the arithmetic is identical in every build).
pub fn fill_normals(keys: &[u64], dim: usize, out: &mut [f32]) {
    assert_eq!(out.len(), keys.len() * dim);
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { fill_normals_avx512(keys, dim, out) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { fill_normals_avx2(keys, dim, out) };
        }
    }
    fill_normals_generic(keys, dim, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fill_normals_avx512(keys: &[u64], dim: usize, out: &mut [f32]) {
    fill_normals_generic(keys, dim, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn fill_normals_avx2(keys: &[u64], dim: usize, out: &mut [f32]) {
    fill_normals_generic(keys, dim, out)
}

#[inline(always)]
fn fill_normals_generic(keys: &[u64], dim: usize, out: &mut [f32]) {
    // Blocks of flat (lo, hi) counter words, so that the hash and quantile run on full
    // vectors whatever `dim` is.
    const B: usize = 256;
    let mut lo = [0u32; B];
    let mut hi = [0u32; B];
    let mut i = 0;
    let mut start = 0;
    for (r, &key) in keys.iter().enumerate() {
        for d in 0..dim {
            lo[i] = key as u32;
            hi[i] = ((key >> 32) as u32).wrapping_add((d as u32).wrapping_mul(0x9e37_79b9));
            i += 1;
            if i == B || (r + 1 == keys.len() && d + 1 == dim) {
                for ((z, &l), &h) in out[start..start + i].iter_mut().zip(&lo[..i]).zip(&hi[..i]) {
                    *z = counter_normal_parts(l, h);
                }
                start += i;
                i = 0;
            }
        }
    }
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

/// Output columns of one weight block of [`PackedNets`] (one broadcast each per `k` step
/// of the micro-kernel).
const NB: usize = 12;
/// Rows of one block of [`PackedNets::forward`]: two vectors of 16 rows.
const RB: usize = 32;
/// Widest layer (input or output) the packed kernel takes; its two per-block activation
/// buffers (`RB × MAX_WIDTH` each, 64 KiB) live on the stack. Wider networks use sgemm.
const MAX_WIDTH: usize = 512;

/// The members' weights repacked for the inference kernel: per layer, blocks of 12
/// output columns, each `in × NB` contiguous (`w[kk·NB + c]`, zero-padded), and the bias
/// padded to whole blocks. Built once per model snapshot ([`Members::packed`]) instead of
/// sgemm repacking the weights on every call, which is what makes small row batches cheap.
/// Empty (not [`PackedNets::is_ready`]) unless the CPU has AVX-512F and FMA and no layer
/// is wider than 512.
#[derive(Debug, Clone, Default)]
pub struct PackedNets {
    data: Vec<f32>,
    /// Per member and layer: offset of the blocks, offset of the padded bias.
    offsets: Vec<(usize, usize)>,
    layers: usize,
    ready: bool,
}

impl PackedNets {
    /// `members` packed (see [`PackedNets::pack`]).
    pub fn new(members: &[Mlp]) -> Self {
        let mut p = Self::default();
        p.pack(members);
        p
    }

    /// Whether the packing is usable: the CPU has AVX-512F and FMA, the members have
    /// equally many layers and none is wider than 512.
    pub fn is_ready(&self) -> bool {
        self.ready
    }

    /// Repacks `members` (allocates only when growing). Leaves the packing unused on CPUs
    /// without AVX-512F and FMA.
    pub fn pack(&mut self, members: &[Mlp]) {
        self.ready = false;
        #[cfg(target_arch = "x86_64")]
        {
            if !has_avx512_fma() {
                return;
            }
            let layers = members[0].layers.len();
            if members.iter().any(|m| {
                m.layers.len() != layers
                    || m.layers
                        .iter()
                        .any(|l| l.in_dim > MAX_WIDTH || l.out_dim > MAX_WIDTH || l.in_dim == 0)
            }) {
                return;
            }
            self.layers = layers;
            self.offsets.clear();
            let mut len = 0;
            for m in members {
                for l in &m.layers {
                    let nb = l.out_dim.div_ceil(NB);
                    self.offsets.push((len, len + nb * NB * l.in_dim));
                    len += nb * NB * (l.in_dim + 1);
                }
            }
            if self.data.len() < len {
                self.data.resize(len, 0.0);
            }
            let mut i = 0;
            for m in members {
                for l in &m.layers {
                    let (w0, b0) = self.offsets[i];
                    i += 1;
                    let (k, n) = (l.in_dim, l.out_dim);
                    let nb = n.div_ceil(NB);
                    for p in 0..nb {
                        for kk in 0..k {
                            let dst = &mut self.data[w0 + (p * k + kk) * NB..][..NB];
                            for (c, d) in dst.iter_mut().enumerate() {
                                let col = p * NB + c;
                                *d = if col < n { l.weight[kk * n + col] } else { 0.0 };
                            }
                        }
                    }
                    for (c, d) in self.data[b0..b0 + nb * NB].iter_mut().enumerate() {
                        *d = if c < n { l.bias[c] } else { 0.0 };
                    }
                }
            }
            self.ready = true;
        }
    }

    /// Forward pass of member `k` like [`Mlp::forward`]: `rows` row-major rows of `x` into
    /// row-major `out`. Rows go through all layers in blocks of [`RB`], held feature-major
    /// (`h[f·RB + r]`) in two stack buffers, so that one layer's output is the next one's
    /// input without any transposition; only the block's input and output are transposed.
    /// Results depend only on each row's input (not on `rows` or the block). With `dec`,
    /// the block's output is decoded while still feature-major ([`Decode::decode_lanes`],
    /// the same values as [`Decode::decode_rows`] on the row-major output).
    fn forward(
        &self,
        net: &Mlp,
        k: usize,
        rows: usize,
        x: &[f32],
        out: &mut [f32],
        dec: Option<&Decode<'_>>,
    ) {
        let (din, dout) = (net.in_dim(), net.out_dim());
        assert!(x.len() >= rows * din && out.len() >= rows * dout);
        assert!(dec.is_none_or(|d| {
            2 * d.dim == dout && d.target_std.len() >= d.dim && d.target_mean.len() >= d.dim
        }));
        #[cfg(target_arch = "x86_64")]
        {
            assert!(self.ready && has_avx512_fma());
            // SAFETY: the CPU supports the features; `pack` checked every width against
            // the buffers and the asserts above bound the row-major accesses.
            unsafe { self.forward_avx512(net, k, rows, x, out, dec) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("PackedNets is only used on x86_64")
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn forward_avx512(
        &self,
        net: &Mlp,
        k: usize,
        rows: usize,
        x: &[f32],
        out: &mut [f32],
        dec: Option<&Decode<'_>>,
    ) {
        let (din, dout) = (net.in_dim(), net.out_dim());
        let n = net.layers.len();
        let mut bufs = std::mem::MaybeUninit::<[[f32; RB * MAX_WIDTH]; 2]>::uninit();
        let base = bufs.as_mut_ptr() as *mut f32;
        let buf = |i: usize| base.add(i * RB * MAX_WIDTH);
        let mut r0 = 0;
        while r0 < rows {
            let nr = (rows - r0).min(RB);
            // Input block, feature-major; the lanes past `nr` are zero (computed, never
            // stored).
            let xt = buf(0);
            for f in 0..din {
                for r in 0..RB {
                    *xt.add(f * RB + r) = if r < nr {
                        *x.get_unchecked((r0 + r) * din + f)
                    } else {
                        0.0
                    };
                }
            }
            let mut src = 0;
            for (i, l) in net.layers.iter().enumerate() {
                let (w0, b0) = self.offsets[k * self.layers + i];
                let act = if i + 1 < n {
                    l.activation
                } else {
                    Activation::Identity
                };
                layer_avx512(
                    nr,
                    l.in_dim,
                    l.out_dim,
                    buf(src),
                    self.data.as_ptr().add(w0),
                    self.data.as_ptr().add(b0),
                    act,
                    buf(1 - src),
                );
                src = 1 - src;
            }
            let yt = buf(src);
            if let Some(d) = dec {
                // Inlined here, so the lane loops are compiled for AVX-512 too.
                d.decode_lanes(std::slice::from_raw_parts_mut(yt, dout * RB), RB);
            }
            for r in 0..nr {
                let row = out.get_unchecked_mut((r0 + r) * dout..(r0 + r + 1) * dout);
                for (c, v) in row.iter_mut().enumerate() {
                    *v = *yt.add(c * RB + r);
                }
            }
            r0 += nr;
        }
    }
}

/// An ensemble's member networks with their [`PackedNets`], packed lazily on first use
/// and dropped by every mutable access ([`DerefMut`](std::ops::DerefMut)), so that the
/// packed copy can never be stale: it always belongs to the weights it is read with.
/// A clone starts without a packed copy (clones are made to be trained).
#[derive(Default)]
pub struct Members {
    nets: Vec<Mlp>,
    packed: std::sync::OnceLock<PackedNets>,
}

impl Members {
    /// Wraps `nets` (packed on first [`Members::packed`]).
    pub fn new(nets: Vec<Mlp>) -> Self {
        Self {
            nets,
            packed: std::sync::OnceLock::new(),
        }
    }

    /// The packed weights for the inference kernel, built on the first call after the
    /// last change of the weights; `None` on CPUs without AVX-512F + FMA (use sgemm).
    pub fn packed(&self) -> Option<&PackedNets> {
        let p = self.packed.get_or_init(|| PackedNets::new(&self.nets));
        p.is_ready().then_some(p)
    }
}

impl std::ops::Deref for Members {
    type Target = Vec<Mlp>;
    fn deref(&self) -> &Vec<Mlp> {
        &self.nets
    }
}

impl std::ops::DerefMut for Members {
    /// Drops the packed copy: the caller may change the weights.
    fn deref_mut(&mut self) -> &mut Vec<Mlp> {
        self.packed = std::sync::OnceLock::new();
        &mut self.nets
    }
}

impl Clone for Members {
    fn clone(&self) -> Self {
        Self::new(self.nets.clone())
    }
}

impl PartialEq for Members {
    fn eq(&self, other: &Self) -> bool {
        self.nets == other.nets
    }
}

impl std::fmt::Debug for Members {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Members")
            .field("nets", &self.nets)
            .field("packed", &self.packed.get().is_some())
            .finish()
    }
}

/// One layer on one feature-major block: `y[c·RB + r] = act(Σ_kk x[kk·RB + r]·w[c, kk] +
/// b[c])` for the `nr ≤ RB` rows of the block (one or two row vectors; all 16 lanes of a
/// vector are computed), in blocks of [`NB`] columns.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn layer_avx512(
    nr: usize,
    k: usize,
    n: usize,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    act: Activation,
    y: *mut f32,
) {
    let two = nr > 16;
    let mut c0 = 0;
    while c0 < n {
        let nc = (n - c0).min(NB);
        let (wb, bb, yb) = (w.add(c0 * k), bias.add(c0), y.add(c0 * RB));
        macro_rules! go {
            ($($nc:literal)*) => {
                match (nc, two) {
                    $(($nc, true) => micro_avx512::<2, $nc>(k, x, wb, bb, act, yb),
                      ($nc, false) => micro_avx512::<1, $nc>(k, x, wb, bb, act, yb),)*
                    _ => unreachable!(),
                }
            };
        }
        go!(1 2 3 4 5 6 7 8 9 10 11 12);
        c0 += nc;
    }
}

/// `RV` row vectors (16 rows each) × `NC ≤ NB` columns: `RV·NC` zmm accumulators
/// initialised with the bias; per `kk`, `RV` contiguous loads of the block's inputs and
/// `NC` broadcasts of the weights at constant offsets (no address arithmetic), `RV·NC`
/// FMAs (FMA-bound for `RV = 2, NC = 12`: 24 accumulators, 14 loads per 24 FMAs). Then
/// the activation in registers ([`silu_avx512`]) and contiguous stores, feature-major.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn micro_avx512<const RV: usize, const NC: usize>(
    k: usize,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    act: Activation,
    y: *mut f32,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); RV]; NC];
    for (c, a) in acc.iter_mut().enumerate() {
        let b = _mm512_set1_ps(*bias.add(c));
        for v in a.iter_mut() {
            *v = b;
        }
    }
    let (mut xp, mut wp) = (x, w);
    for _ in 0..k {
        let mut xv = [_mm512_setzero_ps(); RV];
        for (v, xr) in xv.iter_mut().enumerate() {
            *xr = _mm512_loadu_ps(xp.add(16 * v));
        }
        for (c, a) in acc.iter_mut().enumerate() {
            let wv = _mm512_set1_ps(*wp.add(c));
            for v in 0..RV {
                a[v] = _mm512_fmadd_ps(xv[v], wv, a[v]);
            }
        }
        xp = xp.add(RB);
        wp = wp.add(NB);
    }
    match act {
        Activation::Identity => {}
        Activation::Silu => acc.iter_mut().flatten().for_each(|v| *v = silu_avx512(*v)),
        Activation::Relu => acc
            .iter_mut()
            .flatten()
            .for_each(|v| *v = _mm512_max_ps(*v, _mm512_setzero_ps())),
        Activation::Tanh => acc.iter_mut().flatten().for_each(|v| *v = tanh_avx512(*v)),
    }
    for (c, a) in acc.iter().enumerate() {
        for (v, &val) in a.iter().enumerate() {
            _mm512_storeu_ps(y.add(c * RB + 16 * v), val);
        }
    }
}

/// `eˣ` of 16 lanes for the fused activations: `x` clamped to `[-87, 88]` like
/// [`exp_approx`], `x = n·ln 2 + r` with `n` rounded to nearest by the 1.5·2²³ trick and
/// `r` by two-constant Cody–Waite, `eʳ = 1 + r·q(r)` with a degree-4 near-minimax `q`
/// (relative error ≈ 2e-7 in single precision, a few ulp), and `vscalefps` for `2ⁿ`.
/// Twelve vector operations, against sixteen for the Cephes form of [`exp_approx`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
pub(crate) unsafe fn exp_avx512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    exp_signed_avx512::<false>(x)
}

/// `e⁻ˣ` of 16 lanes: [`exp_avx512`] of `−x` with the negation folded in (see
/// [`exp_signed_avx512`]): the same bits, one instruction fewer (SiLU's epilogue runs it
/// once per accumulator).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn exp_neg_avx512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    exp_signed_avx512::<true>(x)
}

/// `eˣ` (`NEG = false`) or `e⁻ˣ` (`NEG = true`), the computation of [`exp_avx512`]. With
/// `NEG` it works on `y = −r` throughout: the clamp bounds are mirrored and every `fmadd`
/// on the reduced argument becomes an `fnmadd` (and the reduction's `fnmadd`s `fmadd`s).
/// Each operation then rounds the negated value of the `eˣ` one at `−x`, so both give the
/// same bits (tested).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn exp_signed_avx512<const NEG: bool>(
    x: std::arch::x86_64::__m512,
) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let c = _mm512_set1_ps;
    // `fma!(neg; a, b, c)`: `−(a·b) + c` when `neg`, else `a·b + c`. The polynomial in the
    // reduced argument uses `neg = NEG`, the Cody–Waite reduction the opposite.
    macro_rules! fma {
        ($neg:expr; $a:expr, $b:expr, $c:expr) => {
            if $neg {
                _mm512_fnmadd_ps($a, $b, $c)
            } else {
                _mm512_fmadd_ps($a, $b, $c)
            }
        };
    }
    let (lo, hi) = if NEG { (-88.0, 87.0) } else { (-87.0, 88.0) };
    let x = _mm512_min_ps(_mm512_max_ps(x, c(lo)), c(hi));
    let t = fma!(NEG; x, c(std::f32::consts::LOG2_E), c(12_582_912.0));
    let n = _mm512_sub_ps(t, c(12_582_912.0));
    let r = fma!(!NEG; n, c(0.693_359_4), x);
    let r = fma!(!NEG; n, c(-2.121_944_4e-4), r);
    let mut q = fma!(NEG; c(8.363_346e-3), r, c(4.187_685_6e-2));
    q = fma!(NEG; q, r, c(0.166_665_76));
    q = fma!(NEG; q, r, c(0.499_993_65));
    q = fma!(NEG; q, r, c(1.0));
    _mm512_scalef_ps(fma!(NEG; q, r, c(1.0)), n)
}

/// `1 / d` of 16 lanes: `vrcp14ps` and one Newton step (relative error ≈ 2⁻²⁷).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn recip_avx512(d: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let y = _mm512_rcp14_ps(d);
    _mm512_mul_ps(y, _mm512_fnmadd_ps(d, y, _mm512_set1_ps(2.0)))
}

/// `x·σ(x) = x / (1 + e⁻ˣ)` of 16 lanes ([`exp_avx512`], [`recip_avx512`]); agrees with
/// the scalar SiLU of [`activate`] to a few ulp.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
pub(crate) unsafe fn silu_avx512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let e = exp_neg_avx512(x);
    _mm512_mul_ps(x, recip_avx512(_mm512_add_ps(e, _mm512_set1_ps(1.0))))
}

/// `tanh x = 2 / (1 + e⁻²ˣ) − 1` of 16 lanes, as [`activate`] computes it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn tanh_avx512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let e = exp_avx512(_mm512_mul_ps(x, _mm512_set1_ps(-2.0)));
    let s = recip_avx512(_mm512_add_ps(e, _mm512_set1_ps(1.0)));
    _mm512_fmsub_ps(s, _mm512_set1_ps(2.0), _mm512_set1_ps(1.0))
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
    /// Rows per member the buffers hold.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Makes room for `rows` rows per member of `members` (allocates only when growing).
    pub fn reserve(&mut self, members: &[Mlp], rows: usize) {
        let cap = rows.div_ceil(CAP_ROUND).max(1) * CAP_ROUND;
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

/// Raw base pointer of a [`BatchWorkspace`] buffer, shared by the tasks of
/// [`run_batched`], which touch disjoint row ranges of it.
#[derive(Clone, Copy)]
struct SharedBuf(*mut f32);
// SAFETY: only used by `run_batched`, whose tasks access pairwise disjoint ranges.
unsafe impl Send for SharedBuf {}
// SAFETY: as above.
unsafe impl Sync for SharedBuf {}

impl SharedBuf {
    /// Rows `r0..r0 + rows` of member `k`'s region (`cap` rows of `width`).
    ///
    /// # Safety
    /// The range must lie inside the buffer and no other live slice may overlap it.
    #[allow(clippy::mut_from_ref)]
    unsafe fn rows(
        &self,
        k: usize,
        cap: usize,
        width: usize,
        r0: usize,
        rows: usize,
    ) -> &mut [f32] {
        std::slice::from_raw_parts_mut(self.0.add((k * cap + r0) * width), rows * width)
    }
}

/// Alignment of the task boundaries inside a member's rows in [`run_batched`]: one row
/// vector of the packed kernel.
const SPLIT_ALIGN: usize = 16;

/// Smallest number of rows of one parallel task (below it, fork/join costs more than
/// balancing gains).
const MIN_TASK_ROWS: usize = 48;

/// Number of parallel tasks of [`run_batched`] for `total` rows on `threads` threads: a
/// multiple of the thread count (so that equal tasks keep every thread equally busy),
/// [`TASKS_PER_THREAD`] per thread, or more when a thread has more than that many
/// [`TASK_ROWS`], or fewer when tasks would have fewer than `MIN_TASK_ROWS` (48) rows.
/// Several tasks per thread let the others steal when a thread is preempted (the trainer
/// or other processes share the cores); with the packed kernel smaller calls cost little.
pub fn task_count(total: usize, threads: usize) -> usize {
    let threads = threads.max(1);
    let per_thread = total
        .div_ceil(threads * TASK_ROWS)
        .max(TASKS_PER_THREAD)
        .min(total / (threads * MIN_TASK_ROWS))
        .max(1);
    (threads * per_thread).min(total.max(1))
}

/// Member `k`'s forward pass over `rows` rows: the packed kernel when the weights are
/// packed, else sgemm through the scratch buffers `a`, `b`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn forward_rows(
    members: &[Mlp],
    packed: Option<&PackedNets>,
    k: usize,
    rows: usize,
    inp: &[f32],
    a: &mut [f32],
    b: &mut [f32],
    o: &mut [f32],
    dec: Option<&Decode<'_>>,
) {
    match packed {
        Some(pk) => pk.forward(&members[k], k, rows, inp, o, dec),
        None => {
            members[k].forward(rows, inp, a, b, o);
            if let Some(d) = dec {
                d.decode_rows(&mut o[..rows * members[k].out_dim()]);
            }
        }
    }
}

/// Checks a batched call's row counts against the workspace and returns
/// `(members, row capacity, input width, output width, widest hidden layer)`.
fn batch_shape(
    members: &[Mlp],
    counts: &[usize],
    ws: &BatchWorkspace,
) -> (usize, usize, usize, usize, usize) {
    let e = members.len();
    assert_eq!(counts.len(), e);
    let cap = ws.cap;
    assert!(
        counts.iter().all(|&c| c <= cap),
        "BatchWorkspace::reserve first"
    );
    let m = &members[0];
    (e, cap, m.in_dim(), m.out_dim(), m.max_hidden().max(1))
}

/// Evaluates `counts[k]` rows on member `k`, for all members at once, in parallel.
///
/// The rows of all members, concatenated, are cut into [`task_count`] equal contiguous
/// ranges, one rayon task each (a multiple of the thread count, so every thread gets the
/// same number of rows, whatever the member count), each boundary moved to a multiple of
/// 16 rows of the member it falls in (full row vectors for the packed kernel); inside a
/// task every member's segment goes through the network in calls of at most
/// [`ROW_CHUNK`] rows. For each call, `gather(k, row0, input)` fills the call's
/// input rows (`input.len() / in_dim` rows starting at member row `row0`), the rows are
/// pushed through member `k` (the packed kernel with `packed`, which must be
/// `members` packed, e.g. [`Members::packed`]; sgemm without), and `post(k, row0, out)`
/// may transform the output rows in place. Afterwards [`BatchWorkspace::output`] holds the
/// outputs. With `dec`, every output row is decoded ([`Decode::decode_rows`]: data-unit
/// mean delta and variance) before `post` sees it; on the packed kernel this is fused into
/// the last layer. The result of a row depends only on its inputs (not on the thread count
/// or the split). Call [`BatchWorkspace::reserve`] first; does not allocate.
pub fn run_batched<G, P>(
    members: &[Mlp],
    packed: Option<&PackedNets>,
    counts: &[usize],
    ws: &mut BatchWorkspace,
    dec: Option<&Decode<'_>>,
    gather: G,
    post: P,
) where
    G: Fn(usize, usize, &mut [f32]) + Sync,
    P: Fn(usize, usize, &mut [f32]) + Sync,
{
    let (e, cap, din, dout, dh) = batch_shape(members, counts, ws);
    let total: usize = counts.iter().sum();
    if total == 0 {
        return;
    }
    for (v, width) in [
        (&ws.input, din),
        (&ws.buf_a, dh),
        (&ws.buf_b, dh),
        (&ws.out, dout),
    ] {
        assert!(v.len() >= e * cap * width, "BatchWorkspace::reserve first");
    }
    let tasks = task_count(total, rayon::current_num_threads());
    let packed = packed.filter(|p| p.is_ready());
    let (input, buf_a, buf_b, out) = (
        SharedBuf(ws.input.as_mut_ptr()),
        SharedBuf(ws.buf_a.as_mut_ptr()),
        SharedBuf(ws.buf_b.as_mut_ptr()),
        SharedBuf(ws.out.as_mut_ptr()),
    );
    // A task's share of member `k` starts and ends at a multiple of [`SPLIT_ALIGN`] rows
    // of the member (or at its end), so that the packed kernel's row vectors are full
    // except at the end of each member.
    let cut = |t: usize, start: usize, count: usize| -> usize {
        let x = (total * t / tasks).saturating_sub(start);
        if x >= count {
            count
        } else {
            (x.div_ceil(SPLIT_ALIGN) * SPLIT_ALIGN).min(count)
        }
    };
    let run = |t: usize| {
        let mut start = 0;
        for (k, &count) in counts.iter().enumerate() {
            let (seg0, seg1) = (cut(t, start, count), cut(t + 1, start, count));
            start += count;
            let mut r0 = seg0;
            while r0 < seg1 {
                let rows = (seg1 - r0).min(ROW_CHUNK);
                // SAFETY: tasks cover disjoint global row ranges, hence disjoint member row
                // ranges `r0..r0 + rows` (< counts[k] ≤ cap) of every buffer, whose sizes
                // were checked above.
                let (inp, a, b, o) = unsafe {
                    (
                        input.rows(k, cap, din, r0, rows),
                        buf_a.rows(k, cap, dh, r0, rows),
                        buf_b.rows(k, cap, dh, r0, rows),
                        out.rows(k, cap, dout, r0, rows),
                    )
                };
                gather(k, r0, inp);
                forward_rows(members, packed, k, rows, inp, a, b, o, dec);
                post(k, r0, o);
                r0 += rows;
            }
        }
    };
    if tasks == 1 {
        run(0);
    } else {
        (0..tasks).into_par_iter().with_max_len(1).for_each(run);
    }
}

/// [`run_batched`] on the calling thread, for callers that parallelise at a coarser
/// grain (e.g. a rollout task that owns a set of sequences for the whole horizon):
/// member `k`'s `counts[k]` rows go through the network in calls of at most
/// [`ROW_CHUNK`] rows, each call's input filled by `gather(k, row0, input)` and its
/// output (decoded first with `dec`) handed to `post(k, row0, out)`. Same per-row results
/// as [`run_batched`]. Call [`BatchWorkspace::reserve`] first; does not allocate.
pub fn run_members<G, P>(
    members: &[Mlp],
    packed: Option<&PackedNets>,
    counts: &[usize],
    ws: &mut BatchWorkspace,
    dec: Option<&Decode<'_>>,
    mut gather: G,
    mut post: P,
) where
    G: FnMut(usize, usize, &mut [f32]),
    P: FnMut(usize, usize, &mut [f32]),
{
    let (_, cap, din, dout, dh) = batch_shape(members, counts, ws);
    let packed = packed.filter(|p| p.is_ready());
    let BatchWorkspace {
        input,
        buf_a,
        buf_b,
        out,
        ..
    } = ws;
    for (k, &count) in counts.iter().enumerate() {
        let mut r0 = 0;
        while r0 < count {
            let rows = (count - r0).min(ROW_CHUNK);
            let base = k * cap + r0;
            let inp = &mut input[base * din..(base + rows) * din];
            let a = &mut buf_a[base * dh..(base + rows) * dh];
            let b = &mut buf_b[base * dh..(base + rows) * dh];
            let o = &mut out[base * dout..(base + rows) * dout];
            gather(k, r0, inp);
            forward_rows(members, packed, k, rows, inp, a, b, o, dec);
            post(k, r0, o);
            r0 += rows;
        }
    }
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
    fn ln_approx_is_accurate() {
        let mut x = 1e-30f32;
        while x < 1e30 {
            let (a, t) = (ln_approx(x) as f64, (x as f64).ln());
            assert!(
                (a - t).abs() < 2e-6 * (1.0 + t.abs()),
                "ln({x}) = {a}, want {t}"
            );
            x *= 1.0137;
        }
        let mut v: Vec<f32> = (1..1000).map(|i| i as f32 * 0.01).collect();
        let want: Vec<f32> = v.iter().map(|&x| ln_approx(x)).collect();
        ln_in_place(&mut v);
        assert_eq!(v, want, "dispatched build matches the scalar function");
    }

    #[test]
    fn normal_quantile_matches_reference_values() {
        // (u, Φ⁻¹(u)) to 7 digits.
        for (u, z) in [
            (0.5f32, 0.0f64),
            (0.975, 1.959_964),
            (0.841_344_7, 1.0),
            (0.158_655_3, -1.0),
            (0.998_650_1, 3.0),
            (0.001_349_9, -3.0),
            (3.167_124e-5, -4.0),
            (0.9, 1.281_551_6),
        ] {
            let q = normal_quantile(u) as f64;
            assert!(
                (q - z).abs() < 2e-4 * (1.0 + z.abs()),
                "Φ⁻¹({u}) = {q}, want {z}"
            );
        }
    }

    /// The counter-based sampler: vectorised fill equals the scalar function bit for bit,
    /// and the numbers are standard normal (moments, tail mass, no correlation between
    /// neighbouring counters or keys).
    #[test]
    fn counter_normals_are_standard_normal() {
        let dim = 19;
        let keys: Vec<u64> = (0..20_000u64)
            .map(|i| i.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 77)
            .collect();
        let mut z = vec![0.0f32; keys.len() * dim];
        fill_normals(&keys, dim, &mut z);
        for (r, &k) in keys.iter().enumerate().step_by(97) {
            for d in 0..dim {
                assert_eq!(
                    z[r * dim + d].to_bits(),
                    counter_normal(k, d as u32).to_bits()
                );
            }
        }
        let n = z.len() as f64;
        let m1 = z.iter().map(|&x| x as f64).sum::<f64>() / n;
        let m2 = z.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / n;
        let m4 = z.iter().map(|&x| (x as f64).powi(4)).sum::<f64>() / n;
        let tail = z.iter().filter(|&&x| x.abs() > 1.959_964).count() as f64 / n;
        let lag = z.windows(2).map(|w| (w[0] * w[1]) as f64).sum::<f64>() / n;
        let se = (1.0 / n).sqrt();
        assert!(m1.abs() < 5.0 * se, "mean {m1}");
        assert!((m2 - 1.0).abs() < 5.0 * (2.0 / n).sqrt(), "variance {m2}");
        assert!(
            (m4 - 3.0).abs() < 5.0 * (96.0 / n).sqrt(),
            "fourth moment {m4}"
        );
        assert!(
            (tail - 0.05).abs() < 5.0 * (0.05 * 0.95 / n).sqrt(),
            "tail {tail}"
        );
        assert!(lag.abs() < 5.0 * se, "lag-1 correlation {lag}");
        // Adjacent keys (as particle indices are) give unrelated streams.
        let (a, b): (Vec<f32>, Vec<f32>) = (0..50_000u64)
            .map(|i| (counter_normal(i, 0), counter_normal(i + 1, 0)))
            .unzip();
        let c = a.iter().zip(&b).map(|(&x, &y)| (x * y) as f64).sum::<f64>() / 50_000.0;
        assert!(
            c.abs() < 5.0 / 50_000f64.sqrt(),
            "adjacent keys correlate: {c}"
        );
    }

    /// The vector `exp`, SiLU and tanh of the packed kernel's store stage against f64
    /// references, on CPUs with AVX-512F + FMA.
    #[test]
    fn fused_activations_are_accurate() {
        #[cfg(target_arch = "x86_64")]
        if has_avx512_fma() {
            use std::arch::x86_64::*;
            #[target_feature(enable = "avx512f,fma")]
            unsafe fn eval(xs: &[f32], f: unsafe fn(__m512) -> __m512) -> Vec<f32> {
                xs.chunks(16)
                    .flat_map(|c| {
                        let mut v = [0.0f32; 16];
                        v[..c.len()].copy_from_slice(c);
                        let mut out = [0.0f32; 16];
                        _mm512_storeu_ps(out.as_mut_ptr(), f(_mm512_loadu_ps(v.as_ptr())));
                        out[..c.len()].to_vec()
                    })
                    .collect()
            }
            let xs: Vec<f32> = (0..200_000).map(|i| -100.0 + i as f32 * 0.001).collect();
            // The folded e⁻ˣ gives the bits of eˣ at −x (also ±0, the clamps, ±∞).
            #[target_feature(enable = "avx512f,fma")]
            unsafe fn exp_of_neg(x: __m512) -> __m512 {
                exp_avx512(_mm512_sub_ps(_mm512_setzero_ps(), x))
            }
            let mut edge = xs.clone();
            edge.extend([
                0.0,
                -0.0,
                87.5,
                -88.5,
                1e30,
                -1e30,
                f32::INFINITY,
                -f32::INFINITY,
            ]);
            // SAFETY: the CPU has the features.
            let (a, b) = unsafe { (eval(&edge, exp_neg_avx512), eval(&edge, exp_of_neg)) };
            for ((x, a), b) in edge.iter().zip(&a).zip(&b) {
                assert_eq!(a.to_bits(), b.to_bits(), "e^-x at {x}: {a} vs {b}");
            }
            // SAFETY: the CPU has the features.
            let (e, s, t) = unsafe {
                (
                    eval(&xs, exp_avx512),
                    eval(&xs, silu_avx512),
                    eval(&xs, tanh_avx512),
                )
            };
            for (i, &x) in xs.iter().enumerate() {
                let xd = x as f64;
                let want = xd.clamp(-87.0, 88.0).exp();
                assert!(
                    ((e[i] as f64 - want) / want).abs() < 4e-7,
                    "exp({x}) = {}, want {want}",
                    e[i]
                );
                let want = xd / (1.0 + (-xd).exp());
                assert!(
                    (s[i] as f64 - want).abs() < 5e-7 * (1.0 + want.abs()),
                    "silu({x}) = {}, want {want}",
                    s[i]
                );
                assert!(
                    (t[i] as f64 - xd.tanh()).abs() < 5e-7,
                    "tanh({x}) = {}",
                    t[i]
                );
            }
            let big = [f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30];
            // SAFETY: as above.
            let s = unsafe { eval(&big, silu_avx512) };
            assert_eq!(s[0], f32::INFINITY);
            assert_eq!(s[2], 1e30);
            assert!(s[1] <= 0.0 && s[3] <= 0.0 && s[3] > -1e-6, "{s:?}");
        }
    }

    /// The packed kernel agrees with sgemm + bias + activation for every shape class
    /// (one or two row vectors, partial row blocks and column blocks, several blocks per
    /// call, inputs wider than the packed kernel takes, which fall back to sgemm), and its
    /// rows do not depend on how many rows a call has.
    #[test]
    fn packed_forward_matches_sgemm_forward() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for (sizes, act) in [
            (vec![24usize, 200, 200, 36], Activation::Silu),
            (vec![3, 5, 17], Activation::Silu),
            (vec![300, 33, 16, 1], Activation::Silu),
            (vec![600, 8, 3], Activation::Silu),
            (vec![7, 64], Activation::Silu),
            (vec![24, 40, 40, 36], Activation::Tanh),
            (vec![24, 40, 40, 36], Activation::Relu),
        ] {
            let members: Vec<Mlp> = (0..3)
                .map(|_| {
                    let mut m = Mlp::new(&sizes, act, &mut rng);
                    for l in &mut m.layers {
                        l.bias
                            .iter_mut()
                            .for_each(|b| *b = rng.random_range(-0.5..0.5));
                    }
                    m
                })
                .collect();
            let (din, dout) = (sizes[0], *sizes.last().unwrap());
            for rows in [1usize, 5, 8, 9, 12, 13, 16, 17, 24, 25, 40, 56, 70] {
                let x: Vec<f32> = (0..rows * din)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                let counts = vec![rows; 3];
                let run = |packed: bool| {
                    let mut ws = BatchWorkspace::default();
                    ws.reserve(&members, rows);
                    let pk = PackedNets::new(&members);
                    run_batched(
                        &members,
                        packed.then_some(&pk),
                        &counts,
                        &mut ws,
                        None,
                        |_, r0, inp| inp.copy_from_slice(&x[r0 * din..r0 * din + inp.len()]),
                        |_, _, _| {},
                    );
                    (0..3)
                        .flat_map(|k| ws.output(&members, k)[..rows * dout].to_vec())
                        .collect::<Vec<f32>>()
                };
                let (p, u) = (run(true), run(false));
                for (a, b) in p.iter().zip(&u) {
                    assert!(
                        (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                        "{sizes:?} rows {rows}: {a} vs {b}"
                    );
                }
                // Row 0 alone gives the same bits as row 0 of the batch.
                if rows > 1 {
                    let mut ws = BatchWorkspace::default();
                    ws.reserve(&members, 1);
                    let pk = PackedNets::new(&members);
                    run_batched(
                        &members,
                        Some(&pk),
                        &[1, 1, 1],
                        &mut ws,
                        None,
                        |_, _, inp| inp.copy_from_slice(&x[..din]),
                        |_, _, _| {},
                    );
                    assert_eq!(
                        ws.output(&members, 1)[..dout],
                        p[rows * dout..rows * dout + dout]
                    );
                }
            }
        }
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
