//! Counter-based standard normal numbers: the `d`-th number of stream `key` is a pure
//! function of `(key, d)`.
//!
//! Rollouts draw their noise from these rather than from a sequential generator so that
//! a particle's noise does not depend on which thread or task evaluates it, nor in which
//! order: results are the same for any thread count or split, and any number can be
//! regenerated without replaying a stream.

use super::approx::{
    normal_quantile, quantile_central, quantile_finish, quantile_select, QUANTILE_TAIL_W,
};
use super::dispatch::simd_dispatch;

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
/// finaliser) over the key and the counter, then [`normal_quantile`].
/// Tails are cut at ±5.3σ (mass ≈ 1e-7).
#[inline(always)]
pub fn counter_normal(key: u64, d: u32) -> f32 {
    counter_normal_parts(key as u32, counter_hi((key >> 32) as u32, d))
}

/// The counter word of number `d` of a stream whose key has the high half `key_hi`.
#[inline(always)]
fn counter_hi(key_hi: u32, d: u32) -> u32 {
    key_hi.wrapping_add(d.wrapping_mul(0x9e37_79b9))
}

#[inline(always)]
fn counter_normal_parts(lo: u32, hi: u32) -> f32 {
    normal_quantile(counter_uniform(lo, hi))
}

/// The uniform number `u ∈ (0, 1)` of the counter words `(lo, hi)`.
#[inline(always)]
fn counter_uniform(lo: u32, hi: u32) -> f32 {
    let h = fmix32(lo ^ fmix32(hi));
    ((h >> 9) as i32 as f32 + 0.5) * (1.0 / 8_388_608.0)
}

simd_dispatch! {
    /// `out[r·dim + d] = counter_normal(keys[r], d)` for every row `r` of `keys`, vectorised
    /// (the same bits in every build).
    pub fn fill_normals(keys: &[u64], dim: usize, out: &mut [f32]) {
        assert_eq!(out.len(), keys.len() * dim);
        // Blocks of flat (lo, hi) counter words, so that the hash and quantile run on full
        // vectors whatever `dim` is. A row's words are written as slices (a fill and an
        // arithmetic sequence, both vectorised): word by word they cost as much as the
        // hash and the quantile together.
        const B: usize = 256;
        let mut lo = [0u32; B];
        let mut hi = [0u32; B];
        let mut i = 0;
        let mut start = 0;
        // Per chunk of `C` numbers the quantile's tail branch runs only if one of them
        // needs it (one chunk in about 18): the same bits as `counter_normal_parts`.
        const C: usize = 16;
        // A macro, not a closure: a closure is not compiled with the dispatched features.
        macro_rules! flush {
            ($n:expr) => {{
                let n = $n;
                let whole = n / C * C;
                let block = out[start..start + whole].chunks_exact_mut(C);
                let words = lo[..whole].chunks_exact(C).zip(hi[..whole].chunks_exact(C));
                for (z, (l, h)) in block.zip(words) {
                    let mut u = [0.0f32; C];
                    let mut w = [0.0f32; C];
                    let mut r = [0.0f32; C];
                    for j in 0..C {
                        u[j] = counter_uniform(l[j], h[j]);
                        let (wj, pj) = quantile_central(u[j]);
                        w[j] = wj;
                        r[j] = pj;
                    }
                    // A count rather than `any`, which stops early and so stays scalar.
                    let tail = w.iter().fold(0u32, |t, &x| t + u32::from(x >= QUANTILE_TAIL_W));
                    if tail > 0 {
                        for j in 0..C {
                            r[j] = quantile_select(w[j], r[j]);
                        }
                    }
                    for j in 0..C {
                        z[j] = quantile_finish(u[j], r[j]);
                    }
                }
                let rest = out[start + whole..start + n].iter_mut();
                for ((z, &l), &h) in rest.zip(&lo[whole..n]).zip(&hi[whole..n]) {
                    *z = counter_normal_parts(l, h);
                }
                start += n;
            }};
        }
        for &key in keys {
            let (klo, khi) = (key as u32, (key >> 32) as u32);
            let mut d0 = 0;
            while d0 < dim {
                let n = (dim - d0).min(B - i);
                lo[i..i + n].fill(klo);
                for (j, h) in hi[i..i + n].iter_mut().enumerate() {
                    *h = counter_hi(khi, (d0 + j) as u32);
                }
                i += n;
                d0 += n;
                if i == B {
                    flush!(B);
                    i = 0;
                }
            }
        }
        if i > 0 {
            flush!(i);
        }
        debug_assert_eq!(start, out.len());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        // Every number, for row lengths below, at and above a block's 256 (rows that
        // straddle blocks, rows spanning several).
        let bits = |keys: &[u64], dim: usize, z: &[f32]| {
            for (r, &k) in keys.iter().enumerate() {
                for d in 0..dim {
                    assert_eq!(
                        z[r * dim + d].to_bits(),
                        counter_normal(k, d as u32).to_bits(),
                        "row {r} of {dim}, number {d}"
                    );
                }
            }
        };
        bits(&keys, dim, &z);
        for d in [1, 8, 255, 256, 600] {
            let mut zd = vec![0.0f32; 7 * d];
            fill_normals(&keys[..7], d, &mut zd);
            bits(&keys[..7], d, &zd);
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
}
