//! The AVX2 + FMA build of the packed forward pass: on 8-lane `ymm` vectors
//! (`kernel::vector`'s `Avx2`), with micro-kernels sized for 16 registers (2 row vectors
//! × 6 columns, or 1 row vector × 12 columns), and on 4-lane `xmm` vectors for a block's
//! last rows.

use super::PackedNets;
use crate::model::kernel::head::Decode;
use crate::model::kernel::mlp::Mlp;
use crate::model::kernel::vector::avx2::Avx2;

impl PackedNets {
    /// [`PackedNets::forward`] on AVX2 + FMA ([`PackedNets::forward_simd`]).
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; the rest as for [`PackedNets::forward_simd`].
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn forward_avx2(
        &self,
        net: &Mlp,
        k: usize,
        rows: usize,
        x: &[f32],
        out: &mut [f32],
        dec: Option<&Decode<'_>>,
    ) {
        self.forward_simd::<Avx2, { super::RB_AVX2 }>(net, k, rows, x, out, dec)
    }
}
