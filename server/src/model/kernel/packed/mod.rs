//! The inference kernel: the members' weights packed once per model snapshot for a
//! hand-written AVX-512 or AVX2 forward pass ([`PackedNets`]), and the member list that
//! keeps the packing in step with the weights ([`Members`]).
//!
//! sgemm repacks its right-hand matrix on every call, which dominates for the small row
//! batches of planning; packing once per snapshot removes that. Rows go through all
//! layers in blocks of 16 (AVX2) or 32 (AVX-512) held feature-major on the stack, so that
//! one layer's output is the next one's input without transposition (for members too
//! large for L2, several blocks at a time, so that each weight block is read once for all
//! of them); the hidden activation is applied to each layer's block output, and the
//! output decoding to the last layer's, before the block is transposed back. The forward
//! pass is written once (`simd.rs`) over the vector type of `kernel::vector`; `avx512.rs`
//! and `avx2.rs` compile it with their build of that type and its target features. A
//! kernel for another [`Isa`] is another such file (with its vector type), dispatched in
//! `PackedNets::forward` and enabled in [`PackedNets::pack`]. The generic path has no
//! packed kernel (sgemm).

use super::dispatch::{isa, Isa};
use super::head::Decode;
use super::mlp::Mlp;

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "x86_64")]
mod simd;

/// Output columns of one weight block of [`PackedNets`] (one broadcast each per `k` step
/// of the micro-kernel).
const NB: usize = 12;
/// Rows of one block of the AVX-512 kernel: one pair of its 16-lane vectors.
#[cfg(target_arch = "x86_64")]
const RB_AVX512: usize = 32;
/// Rows of one block of the AVX2 kernel: one pair of its 8-lane vectors. A block's
/// input activations (`RB × 200` values: 12.8 KB) and the weight block the micro-kernels
/// read against them (`200 × NB`: 9.6 KB) then fit a 32 KiB L1 together; at 32 rows
/// (25.6 KB of inputs) they did not, and the pass was slower.
#[cfg(target_arch = "x86_64")]
const RB_AVX2: usize = 16;
/// The most rows of one block of any kernel: sizes the stack buffers.
#[cfg(target_arch = "x86_64")]
const RB_MAX: usize = 32;
/// Rows a call takes through each layer together when the members' weights are large
/// ([`GROUP_MIN_BYTES`]), as consecutive blocks (a multiple of every kernel's block):
/// each weight block is then read once per group of blocks, not once per block.
#[cfg(target_arch = "x86_64")]
const GROUP_ROWS: usize = 64;
/// Packed weights of one member above which rows go through the layers in groups of
/// [`GROUP_ROWS`]. Below it (the default 5 × 4 × 200 members: 0.54 MB) a member's weights
/// come back from L2 for the next block, and a single block keeps its inputs in L1; above
/// it (Table D.1's 6 × 400: 3.3 MB) every block would stream them from memory again.
const GROUP_MIN_BYTES: usize = 1 << 20;
/// Widest layer (input or output) the packed kernel takes; its two activation buffers
/// for a group of rows (`GROUP_ROWS × MAX_WIDTH` each, 128 KiB) live on the stack. Wider
/// networks use sgemm.
const MAX_WIDTH: usize = 512;

/// The members' weights repacked for the inference kernel: per layer, blocks of 12
/// output columns, each `in × NB` contiguous (`w[kk·NB + c]`, zero-padded), and the bias
/// padded to whole blocks. Built once per model snapshot ([`Members::packed`]) instead of
/// sgemm repacking the weights on every call, which is what makes small row batches cheap.
/// Empty (not [`PackedNets::is_ready`]) on the generic path (no AVX2 + FMA, or forced by
/// `FORESIGHT_ISA=generic`) or when a layer is wider than 512.
#[derive(Debug, Clone, Default)]
pub struct PackedNets {
    data: Vec<f32>,
    /// Per member and layer: offset of the blocks, offset of the padded bias.
    offsets: Vec<(usize, usize)>,
    layers: usize,
    ready: bool,
    /// The kernel [`PackedNets::forward`] runs (never above [`Isa::detect`]).
    isa: Option<Isa>,
    /// Whether rows go through the layers in groups of [`GROUP_ROWS`] (some member's
    /// packed weights exceed [`GROUP_MIN_BYTES`]) rather than one block at a time.
    grouped: bool,
}

impl PackedNets {
    /// `members` packed (see [`PackedNets::pack`]) for the process's path, [`isa`].
    pub fn new(members: &[Mlp]) -> Self {
        Self::for_isa(members, isa())
    }

    /// `members` packed for the kernel of `want`, capped at what the CPU has
    /// ([`Isa::detect`]): lets tests and benchmarks run every packed kernel the machine
    /// supports in one process, whatever [`isa`] chose. Not ready on the generic path.
    pub fn for_isa(members: &[Mlp], want: Isa) -> Self {
        let mut p = Self {
            isa: Some(want.min(Isa::detect())),
            ..Self::default()
        };
        p.pack(members);
        p
    }

    /// The kernel this packing runs: `Some(Avx512)` or `Some(Avx2)` when
    /// [`PackedNets::is_ready`], else `None`.
    pub fn kernel(&self) -> Option<Isa> {
        self.isa.filter(|_| self.ready)
    }

    /// Whether the packing is usable: [`isa`] is AVX-512 or AVX2, the members have
    /// equally many layers and none is wider than 512.
    pub fn is_ready(&self) -> bool {
        self.ready
    }

    /// Repacks `members` (allocates only when growing) for the kernel chosen at
    /// construction ([`isa`] for [`PackedNets::new`] and `Default`). Leaves the packing
    /// unused on the generic path. Both packed kernels read the same layout.
    pub fn pack(&mut self, members: &[Mlp]) {
        self.ready = false;
        let target = *self.isa.get_or_insert_with(isa);
        if !cfg!(target_arch = "x86_64") || target < Isa::Avx2 {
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
        let (mut len, mut largest) = (0, 0);
        for m in members {
            let start = len;
            for l in &m.layers {
                let nb = l.out_dim.div_ceil(NB);
                self.offsets.push((len, len + nb * NB * l.in_dim));
                len += nb * NB * (l.in_dim + 1);
            }
            largest = largest.max(len - start);
        }
        self.grouped = largest * std::mem::size_of::<f32>() > GROUP_MIN_BYTES;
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
                    let (c0, w) = (p * NB, (n - p * NB).min(NB));
                    for kk in 0..k {
                        let dst = &mut self.data[w0 + (p * k + kk) * NB..][..NB];
                        dst[..w].copy_from_slice(&l.weight[kk * n + c0..][..w]);
                        dst[w..].fill(0.0);
                    }
                }
                for (c, d) in self.data[b0..b0 + nb * NB].iter_mut().enumerate() {
                    *d = if c < n { l.bias[c] } else { 0.0 };
                }
            }
        }
        self.ready = true;
    }

    /// Runs rows through the layers in groups of [`GROUP_ROWS`] (`true`) or one block at
    /// a time, whatever the members' size chose: tests compare the two.
    #[cfg(test)]
    pub(super) fn set_grouped(&mut self, grouped: bool) {
        self.grouped = grouped;
    }

    /// Forward pass of member `k` like [`Mlp::forward`]: `rows` row-major rows of `x` into
    /// row-major `out`. Rows go through all layers in blocks of `RB` rows ([`RB_AVX2`],
    /// [`RB_AVX512`]), one block or a group of blocks at a time ([`GROUP_MIN_BYTES`]),
    /// held feature-major (`h[f·RB + r]` per block) in two stack buffers, so that one
    /// layer's output is the next one's input without any transposition; only the
    /// block's input and output are transposed.
    /// Results depend only on each row's input (not on `rows`, the block or the group).
    /// With `dec`, the block's output is decoded while still feature-major
    /// ([`Decode::decode_lanes`], the same values as [`Decode::decode_rows`] on the
    /// row-major output).
    pub(super) fn forward(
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
        assert!(self.ready, "PackedNets::forward on an unusable packing");
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `pack` made the packing ready only for AVX-512 or AVX2, never above
            // what `Isa::detect` found on this CPU, and checked
            // every width against the buffers; the asserts above bound the row-major
            // accesses.
            Some(Isa::Avx512) => unsafe { self.forward_avx512(net, k, rows, x, out, dec) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Some(Isa::Avx2) => unsafe { self.forward_avx2(net, k, rows, x, out, dec) },
            _ => unreachable!("the packing is never made ready on the generic path"),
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
    /// last change of the weights; `None` on the generic path (use sgemm).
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

#[cfg(test)]
mod tests {
    use foresight_proto::Activation;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::model::kernel::{run_batched, BatchWorkspace};

    /// The packed kernels this CPU can run, whatever path the process chose.
    fn kernels() -> Vec<Isa> {
        [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .filter(|&i| i <= Isa::detect())
            .collect()
    }

    /// `n` members of `sizes` with `act`, their biases random in ±0.5 (not zero, so that
    /// they count).
    pub(super) fn random_members(
        sizes: &[usize],
        act: Activation,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Vec<Mlp> {
        (0..n)
            .map(|_| {
                let mut m = Mlp::new(sizes, act, rng);
                for l in &mut m.layers {
                    l.bias
                        .iter_mut()
                        .for_each(|b| *b = rng.random_range(-0.5..0.5));
                }
                m
            })
            .collect()
    }

    /// Row-major forward pass of `m` in f64 (the exact activations).
    fn reference(m: &Mlp, rows: usize, x: &[f32]) -> Vec<f64> {
        let mut h: Vec<f64> = x[..rows * m.in_dim()].iter().map(|&v| v as f64).collect();
        for (i, l) in m.layers.iter().enumerate() {
            let (k, n) = (l.in_dim, l.out_dim);
            let mut y = vec![0.0f64; rows * n];
            for r in 0..rows {
                for c in 0..n {
                    let mut s = l.bias[c] as f64;
                    for kk in 0..k {
                        s += h[r * k + kk] * l.weight[kk * n + c] as f64;
                    }
                    y[r * n + c] = if i + 1 == m.layers.len() {
                        s
                    } else {
                        match l.activation {
                            Activation::Silu => s / (1.0 + (-s).exp()),
                            Activation::Tanh => s.tanh(),
                            Activation::Relu => s.max(0.0),
                            Activation::Identity => s,
                        }
                    };
                }
            }
            h = y;
        }
        h
    }

    /// Every packed kernel the CPU has agrees with sgemm + bias + activation and with an
    /// f64 reference for every shape class (one to four row vectors, partial row blocks
    /// and column blocks, several blocks per call, inputs wider than the packed kernel
    /// takes, which fall back to sgemm), and its rows do not depend on how many rows a
    /// call has (the same bits for row 0 alone and in any batch).
    #[test]
    fn packed_forward_matches_sgemm_and_f64_on_every_kernel() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let kernels = kernels();
        for (sizes, act) in [
            (vec![24usize, 200, 200, 36], Activation::Silu),
            (vec![3, 5, 17], Activation::Silu),
            (vec![300, 33, 16, 1], Activation::Silu),
            (vec![600, 8, 3], Activation::Silu),
            (vec![7, 64], Activation::Silu),
            (vec![24, 40, 40, 36], Activation::Tanh),
            (vec![24, 40, 40, 36], Activation::Relu),
        ] {
            let members = random_members(&sizes, act, 3, &mut rng);
            let (din, dout) = (sizes[0], *sizes.last().unwrap());
            let fits = sizes.iter().all(|&w| w <= MAX_WIDTH);
            for rows in [1usize, 5, 8, 9, 12, 13, 16, 17, 24, 25, 31, 33, 40, 56, 70] {
                let x: Vec<f32> = (0..rows * din)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect();
                let run = |pk: Option<&PackedNets>, n: usize, xs: &[f32]| {
                    let mut ws = BatchWorkspace::default();
                    ws.reserve(&members, n);
                    run_batched(
                        &members,
                        pk,
                        &[n; 3],
                        &mut ws,
                        None,
                        |_, r0, inp| inp.copy_from_slice(&xs[r0 * din..r0 * din + inp.len()]),
                        |_, _, _| {},
                    );
                    (0..3)
                        .flat_map(|k| ws.output(&members, k)[..n * dout].to_vec())
                        .collect::<Vec<f32>>()
                };
                let want: Vec<f64> = members
                    .iter()
                    .flat_map(|m| reference(m, rows, &x))
                    .collect();
                let u = run(None, rows, &x);
                let scale = want.iter().fold(1.0f64, |a, b| a.max(b.abs()));
                for (a, b) in u.iter().zip(&want) {
                    assert!(
                        (*a as f64 - b).abs() <= 2e-5 * scale,
                        "sgemm {sizes:?} rows {rows}: {a} vs {b}"
                    );
                }
                for &kernel in &kernels {
                    let pk = PackedNets::for_isa(&members, kernel);
                    assert_eq!(pk.kernel(), fits.then_some(kernel));
                    let p = run(Some(&pk), rows, &x);
                    for ((a, b), w) in p.iter().zip(&u).zip(&want) {
                        assert!(
                            (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                            "{kernel:?} {sizes:?} rows {rows}: {a} vs sgemm {b}"
                        );
                        assert!(
                            (*a as f64 - w).abs() <= 2e-5 * scale,
                            "{kernel:?} {sizes:?} rows {rows}: {a} vs f64 {w}"
                        );
                    }
                    // Row 0 alone gives the same bits as row 0 of the batch.
                    if rows > 1 {
                        let one = run(Some(&pk), 1, &x);
                        for k in 0..3 {
                            assert_eq!(
                                one[k * dout..(k + 1) * dout],
                                p[k * rows * dout..k * rows * dout + dout],
                                "{kernel:?} {sizes:?} rows {rows} member {k}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// Running a call's rows through the layers in groups of blocks changes no bits:
    /// every kernel gives the block-at-a-time outputs with groups forced on, for one and
    /// several groups, partial blocks and half vectors.
    #[test]
    fn row_groups_change_no_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for (sizes, act) in [
            (vec![24usize, 400, 400, 36], Activation::Silu),
            (vec![13, 200, 37, 6], Activation::Tanh),
        ] {
            let members = random_members(&sizes, act, 2, &mut rng);
            let (din, dout) = (sizes[0], *sizes.last().unwrap());
            for &kernel in &kernels() {
                let mut pk = PackedNets::for_isa(&members, kernel);
                for rows in [1usize, 5, 16, 33, 64, 65, 100, 131] {
                    let x: Vec<f32> = (0..rows * din)
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect();
                    let mut outs = vec![];
                    for grouped in [false, true] {
                        pk.set_grouped(grouped);
                        let mut out = vec![f32::NAN; 2 * rows * dout];
                        for (k, net) in members.iter().enumerate() {
                            let o = &mut out[k * rows * dout..(k + 1) * rows * dout];
                            pk.forward(net, k, rows, &x, o, None);
                        }
                        outs.push(out.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
                    }
                    assert!(outs[0] == outs[1], "{kernel:?} {sizes:?} rows {rows}");
                }
            }
        }
    }

    /// Rows go in groups exactly when a member's packed weights pass [`GROUP_MIN_BYTES`]:
    /// Table D.1's 6 × 400 members do, the default 4 × 200 ones do not.
    #[test]
    fn large_members_run_in_row_groups() {
        if Isa::detect() < Isa::Avx2 {
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for (hidden, width, want) in [(6usize, 400usize, true), (4, 200, false)] {
            let mut sizes = vec![24];
            sizes.extend(std::iter::repeat_n(width, hidden));
            sizes.push(36);
            let members = vec![Mlp::new(&sizes, Activation::Silu, &mut rng)];
            let pk = PackedNets::for_isa(&members, Isa::Avx2);
            assert_eq!(pk.grouped, want, "{hidden} × {width}");
        }
    }

    /// The packing follows the process's path: ready for the kernel of [`isa`] (when it
    /// is AVX2 or AVX-512), never for the generic path.
    #[test]
    fn packing_follows_the_dispatched_path() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let members = vec![Mlp::new(&[4, 16, 2], Activation::Silu, &mut rng)];
        let want = (isa() >= Isa::Avx2).then_some(isa());
        assert_eq!(PackedNets::new(&members).kernel(), want);
        assert_eq!(
            Members::new(members.clone()).packed().is_some(),
            want.is_some()
        );
        assert_eq!(PackedNets::for_isa(&members, Isa::Generic).kernel(), None);
    }
}
