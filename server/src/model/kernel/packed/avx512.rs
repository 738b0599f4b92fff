//! The AVX-512F + FMA build of the packed forward pass: on 16-lane `zmm` vectors
//! (`kernel::vector`'s `Avx512`), with micro-kernels of 2 row vectors × 12 columns (24 of
//! the 32 registers) or 1 row vector × 12 columns, and the AVX2 vectors for a block's last
//! rows.

use super::PackedNets;
use crate::model::kernel::head::Decode;
use crate::model::kernel::mlp::Mlp;
use crate::model::kernel::vector::avx512::Avx512;

impl PackedNets {
    /// [`PackedNets::forward`] on AVX-512F + FMA ([`PackedNets::forward_simd`]).
    ///
    /// # Safety
    /// The CPU has AVX-512F, AVX2 and FMA; the rest as for [`PackedNets::forward_simd`].
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn forward_avx512(
        &self,
        net: &Mlp,
        k: usize,
        rows: usize,
        x: &[f32],
        out: &mut [f32],
        dec: Option<&Decode<'_>>,
    ) {
        self.forward_simd::<Avx512, { super::RB_AVX512 }>(net, k, rows, x, out, dec)
    }
}

#[cfg(test)]
mod tests {
    use foresight_proto::Activation;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::model::kernel::dispatch::Isa;
    use crate::model::kernel::vector::avx2::Avx2;
    use crate::model::kernel::vector::Simd;

    /// [`Avx512`]'s shape in plain Rust: 16 lanes, its micro-kernel columns and AVX2 half
    /// vectors, each lane operation the one the intrinsic computes (x86 `max`/`min`
    /// return the second operand when unordered; one-rounding multiply-adds). The AVX-512
    /// instantiation of the kernel's code (block size, row covering, micro-kernel
    /// selection, decoding, transposes) then runs on any CPU with AVX2 + FMA, against the
    /// AVX2 build's bits, and against the real AVX-512 build where the CPU has it.
    struct Lanes16;

    type V16 = [f32; 16];

    #[inline(always)]
    fn lanes1(a: V16, f: fn(f32) -> f32) -> V16 {
        a.map(f)
    }

    #[inline(always)]
    fn lanes2(a: V16, b: V16, f: fn(f32, f32) -> f32) -> V16 {
        std::array::from_fn(|i| f(a[i], b[i]))
    }

    // SAFETY: plain Rust on arrays; the half vectors are AVX2, which the callers check.
    unsafe impl Simd for Lanes16 {
        type V = V16;
        type Half = Avx2;
        const W: usize = 16;
        const PAIR_COLS: usize = <Avx512 as Simd>::PAIR_COLS;
        unsafe fn pin(v: V16) -> V16 {
            v
        }
        unsafe fn splat(x: f32) -> V16 {
            [x; 16]
        }
        unsafe fn load(p: *const f32) -> V16 {
            p.cast::<V16>().read_unaligned()
        }
        unsafe fn store(p: *mut f32, v: V16) {
            p.cast::<V16>().write_unaligned(v)
        }
        unsafe fn broadcast(p: *const f32) -> V16 {
            [*p; 16]
        }
        unsafe fn fmadd(a: V16, b: V16, c: V16) -> V16 {
            std::array::from_fn(|i| a[i].mul_add(b[i], c[i]))
        }
        unsafe fn fnmadd(a: V16, b: V16, c: V16) -> V16 {
            std::array::from_fn(|i| (-a[i]).mul_add(b[i], c[i]))
        }
        unsafe fn add(a: V16, b: V16) -> V16 {
            lanes2(a, b, |x, y| x + y)
        }
        unsafe fn sub(a: V16, b: V16) -> V16 {
            lanes2(a, b, |x, y| x - y)
        }
        unsafe fn mul(a: V16, b: V16) -> V16 {
            lanes2(a, b, |x, y| x * y)
        }
        unsafe fn div(a: V16, b: V16) -> V16 {
            lanes2(a, b, |x, y| x / y)
        }
        unsafe fn max(a: V16, b: V16) -> V16 {
            lanes2(a, b, |x, y| if x > y { x } else { y })
        }
        unsafe fn min(a: V16, b: V16) -> V16 {
            lanes2(a, b, |x, y| if x < y { x } else { y })
        }
        unsafe fn shl23(v: V16) -> V16 {
            lanes1(v, |x| f32::from_bits(x.to_bits() << 23))
        }
    }

    /// [`PackedNets::forward_simd`] in the AVX-512 shape ([`Lanes16`], blocks of
    /// [`super::super::RB_AVX512`] rows).
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `pk` is packed from the members `net` belongs to.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_lanes16(
        pk: &PackedNets,
        net: &Mlp,
        k: usize,
        rows: usize,
        x: &[f32],
        out: &mut [f32],
        dec: Option<&Decode<'_>>,
    ) {
        pk.forward_simd::<Lanes16, { super::super::RB_AVX512 }>(net, k, rows, x, out, dec)
    }

    /// The AVX-512 kernel's code, run in its own shape through [`Lanes16`] with rows in
    /// groups of blocks, gives the AVX2 kernel's bits for every shape class (one and
    /// several 32-row blocks and groups, a last odd
    /// vector, a last half vector, partial column blocks, every activation, with and
    /// without output decoding); where the CPU has AVX-512, the real AVX-512 build gives
    /// the same bits too (which checks [`Lanes16`] itself). On CPUs without AVX-512 this
    /// is what tests the AVX-512 kernel's logic.
    #[test]
    fn the_avx512_shape_gives_the_avx2_bits() {
        if Isa::detect() < Isa::Avx2 {
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for (sizes, act, decode) in [
            (vec![24usize, 200, 200, 36], Activation::Silu, true),
            (vec![3, 5, 17], Activation::Silu, false),
            (vec![30, 33, 16, 2], Activation::Silu, true),
            (vec![7, 64], Activation::Silu, false),
            (vec![24, 40, 40, 36], Activation::Tanh, true),
            (vec![24, 40, 40, 36], Activation::Relu, false),
        ] {
            let members = super::super::tests::random_members(&sizes, act, 2, &mut rng);
            let (din, dout) = (sizes[0], *sizes.last().unwrap());
            let dim = dout / 2;
            let mean: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let std: Vec<f32> = (0..dim).map(|_| rng.random_range(0.1..2.0)).collect();
            let d = Decode {
                dim,
                lo: -10.0,
                hi: 0.5,
                target_mean: &mean,
                target_std: &std,
            };
            let dec = decode.then_some(&d);
            let avx2 = PackedNets::for_isa(&members, Isa::Avx2);
            let avx512 = PackedNets::for_isa(&members, Isa::Avx512);
            assert_eq!(avx2.kernel(), Some(Isa::Avx2));
            // The AVX-512 shape runs its rows in groups of blocks, the AVX2 reference one
            // block at a time (these members are small): both orders must give these bits.
            let mut grouped = avx2.clone();
            grouped.set_grouped(true);
            for rows in [
                1usize, 4, 8, 9, 15, 16, 17, 24, 25, 31, 32, 33, 40, 47, 56, 65, 75, 100,
            ] {
                let x: Vec<f32> = (0..rows * din)
                    .map(|_| rng.random_range(-3.0..3.0))
                    .collect();
                for (k, net) in members.iter().enumerate() {
                    let mut want = vec![0.0f32; rows * dout];
                    avx2.forward(net, k, rows, &x, &mut want, dec);
                    let mut got = vec![f32::NAN; rows * dout];
                    // SAFETY: the CPU has AVX2 + FMA (checked above); packed from `members`.
                    unsafe { forward_lanes16(&grouped, net, k, rows, &x, &mut got, dec) };
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "{sizes:?} {act:?} rows {rows} member {k}"
                    );
                    if avx512.kernel() == Some(Isa::Avx512) {
                        let mut real = vec![f32::NAN; rows * dout];
                        avx512.forward(net, k, rows, &x, &mut real, dec);
                        assert_eq!(bits(&real), bits(&want), "avx512 {sizes:?} rows {rows}");
                    }
                }
            }
        }
    }

    /// The vector `exp`, SiLU and tanh in the AVX-512 shape ([`Lanes16`]), on CPUs with
    /// AVX2 + FMA: the same checks as for the real builds.
    #[test]
    fn lanes16_activations_are_accurate() {
        if Isa::detect() < Isa::Avx2 {
            return;
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn check() {
            crate::model::kernel::vector::tests::check_activations::<Lanes16>()
        }
        // SAFETY: the CPU has the features.
        unsafe { check() }
    }

    /// The SiLU rows pass of the sgemm-based layers in the AVX-512 shape ([`Lanes16`])
    /// gives the AVX2 build's bits, and so does the real AVX-512 build where the CPU has
    /// it (each also checked against f64).
    #[test]
    fn the_avx512_shape_gives_the_avx2_silu_rows() {
        if Isa::detect() < Isa::Avx2 {
            return;
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn lanes() -> (Vec<f32>, Vec<f32>) {
            use crate::model::kernel::vector::tests::check_silu_rows;
            (check_silu_rows::<Lanes16>(), check_silu_rows::<Avx2>())
        }
        #[target_feature(enable = "avx512f,avx2,fma")]
        unsafe fn real() -> Vec<f32> {
            crate::model::kernel::vector::tests::check_silu_rows::<Avx512>()
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        // SAFETY: the CPU has the features.
        let (l16, avx2) = unsafe { lanes() };
        assert_eq!(bits(&l16), bits(&avx2));
        if Isa::detect() >= Isa::Avx512 {
            // SAFETY: as above.
            assert_eq!(bits(&unsafe { real() }), bits(&avx2));
        }
    }
}
