//! The networks' Gaussian output head: a raw output row `[μ_n, raw log-variance]` per
//! target dimension, in normalised units, with the log-variance soft-clamped between the
//! spec's bounds. [`Decode`] turns raw rows into data units (prediction and rollout);
//! `nll_grad` is the training loss on them and its gradient.
//!
//! Both live here, below the ensemble, because the packed kernel fuses the decoding into
//! its last layer and training shares the clamp.

use super::approx::{exp_approx, sigmoid, softplus};
use super::dispatch::simd_dispatch;

/// Per-output decoding constants shared by prediction, rollout and training: a network's
/// raw output row `[μ_n (dim), raw log-variance (dim)]` becomes `[mean delta, variance]`
/// in data units (obtained from [`Ensemble`](crate::model::Ensemble); passed to
/// [`run_batched`](super::run_batched)).
#[derive(Debug, Clone, Copy)]
pub struct Decode<'a> {
    /// Target dimension (observation delta, plus the reward when predicted).
    pub dim: usize,
    /// Soft lower bound of the log-variance.
    pub lo: f32,
    /// Soft upper bound of the log-variance.
    pub hi: f32,
    /// Target normaliser mean, `dim` values.
    pub target_mean: &'a [f32],
    /// Target normaliser standard deviation, `dim` values.
    pub target_std: &'a [f32],
}

impl Decode<'_> {
    /// Soft clamp of a raw log-variance.
    #[inline(always)]
    pub fn clamp_logvar(&self, raw: f32) -> f32 {
        let a = self.hi - softplus(self.hi - raw);
        self.lo + softplus(a - self.lo)
    }

    /// `(e^lo, e^hi)`, the constants of [`Decode::variance_n`].
    #[inline(always)]
    pub fn variance_bounds(&self) -> (f32, f32) {
        (exp_approx(self.lo), exp_approx(self.hi))
    }

    /// `exp(clamp_logvar(raw))` in closed form, with `(elo, ehi)` from
    /// [`Decode::variance_bounds`]: since `exp(softplus(z)) = 1 + eᶻ`,
    /// `exp(lo + softplus(hi − softplus(hi − raw) − lo)) = e^lo + e^hi / (1 + e^(hi − raw))`:
    /// one exponential and one division instead of three exponentials and two logarithms.
    /// Equal to the soft-clamped variance up to rounding (relative error ≈ 1e-6).
    #[inline(always)]
    pub fn variance_n(&self, raw: f32, elo: f32, ehi: f32) -> f32 {
        elo + ehi / (1.0 + exp_approx(self.hi - raw))
    }

    /// Replaces a raw output row `[μ_n (dim), raw lv (dim)]` by `[delta mean, variance]`
    /// in data units.
    #[inline(always)]
    pub fn decode_in_place(&self, row: &mut [f32]) {
        let (mu, lv) = row.split_at_mut(self.dim);
        for ((m, &s), &t) in mu.iter_mut().zip(self.target_std).zip(self.target_mean) {
            *m = *m * s + t;
        }
        // Fixed-width blocks (padded at the end) so the transcendental part always runs in
        // vector registers, also for the last `dim mod 16` values.
        const W: usize = 16;
        let (elo, ehi) = self.variance_bounds();
        for (l, s) in lv.chunks_mut(W).zip(self.target_std.chunks(W)) {
            let n = l.len();
            let mut v = [0.0f32; W];
            let mut s2 = [0.0f32; W];
            v[..n].copy_from_slice(l);
            for (a, &b) in s2.iter_mut().zip(s) {
                *a = b * b;
            }
            for (x, &q) in v.iter_mut().zip(&s2) {
                *x = self.variance_n(*x, elo, ehi) * q;
            }
            l.copy_from_slice(&v[..n]);
        }
    }

    /// [`Decode::decode_in_place`] on a feature-major block: `y[f·lanes + r]` is output
    /// `f` of row `r`, for `2·dim` outputs. Same arithmetic per value (bit-identical), on
    /// contiguous lanes; `#[inline(always)]` so that it is compiled with the caller's
    /// target features (the packed kernel's last layer).
    #[inline(always)]
    pub fn decode_lanes(&self, y: &mut [f32], lanes: usize) {
        let dim = self.dim;
        let (mu, lv) = y[..2 * dim * lanes].split_at_mut(dim * lanes);
        for ((m, &s), &t) in mu
            .chunks_exact_mut(lanes)
            .zip(self.target_std)
            .zip(self.target_mean)
        {
            for v in m {
                *v = *v * s + t;
            }
        }
        let (elo, ehi) = self.variance_bounds();
        for (l, &s) in lv.chunks_exact_mut(lanes).zip(self.target_std) {
            let q = s * s;
            for v in l {
                *v = self.variance_n(*v, elo, ehi) * q;
            }
        }
    }

    /// [`Decode::decode_in_place`] on every `2·dim` row of `rows`, vectorised (the same
    /// bits in every build).
    pub fn decode_rows(&self, rows: &mut [f32]) {
        dispatch_decode_rows(self, rows)
    }

    #[inline(always)]
    fn decode_rows_generic(&self, rows: &mut [f32]) {
        // The log-variances of several rows are gathered into one fixed-size block, so
        // that the transcendental part runs on full vectors whatever `dim` is. Same
        // arithmetic per value as `decode_in_place`.
        const B: usize = 256;
        let dim = self.dim;
        if dim == 0 || dim > B {
            for row in rows.chunks_exact_mut(2 * dim.max(1)) {
                self.decode_in_place(row);
            }
            return;
        }
        let per = B / dim;
        let mut s2 = [0.0f32; B];
        for (i, q) in s2[..per * dim].iter_mut().enumerate() {
            let s = self.target_std[i % dim];
            *q = s * s;
        }
        let mut buf = [0.0f32; B];
        let (elo, ehi) = self.variance_bounds();
        for group in rows.chunks_mut(per * 2 * dim) {
            for (r, row) in group.chunks_exact_mut(2 * dim).enumerate() {
                let (mu, lv) = row.split_at_mut(dim);
                for ((m, &s), &t) in mu.iter_mut().zip(self.target_std).zip(self.target_mean) {
                    *m = *m * s + t;
                }
                buf[r * dim..(r + 1) * dim].copy_from_slice(lv);
            }
            for (x, &q) in buf.iter_mut().zip(&s2) {
                *x = self.variance_n(*x, elo, ehi) * q;
            }
            for (r, row) in group.chunks_exact_mut(2 * dim).enumerate() {
                row[dim..].copy_from_slice(&buf[r * dim..(r + 1) * dim]);
            }
        }
    }
}

simd_dispatch! {
    /// The body of [`Decode::decode_rows`].
    fn dispatch_decode_rows(dec: &Decode<'_>, rows: &mut [f32]) {
        dec.decode_rows_generic(rows)
    }
}

simd_dispatch! {
    /// Mean Gaussian NLL over `rows` of raw outputs `out` (`rows × 2·dim`: mean, raw
    /// log-variance) against `y` (`rows × dim`), with the soft clamp between `lo` and `hi`;
    /// writes ∂NLL/∂out into `d`. Vectorised; the same bits in every build.
    pub(crate) fn nll_grad(
        out: &[f32],
        y: &[f32],
        rows: usize,
        dim: usize,
        lo: f32,
        hi: f32,
        d: &mut [f32],
    ) -> f64 {
        nll_grad_generic(out, y, rows, dim, lo, hi, d)
    }
}

/// Per-value NLL term and gradients: `(term, ∂/∂mean, ∂/∂raw)`, the gradients scaled by
/// `inv`.
#[inline(always)]
fn nll_value(err: f32, raw: f32, lo: f32, hi: f32, inv: f32) -> (f32, f32, f32) {
    let a = hi - softplus(hi - raw);
    let da = sigmoid(hi - raw);
    let lv = lo + softplus(a - lo);
    let dlv = sigmoid(a - lo) * da;
    let iv = exp_approx(-lv);
    (
        0.5 * (err * err * iv + lv),
        err * iv * inv,
        0.5 * (1.0 - err * err * iv) * dlv * inv,
    )
}

#[inline(always)]
fn nll_grad_generic(
    out: &[f32],
    y: &[f32],
    rows: usize,
    dim: usize,
    lo: f32,
    hi: f32,
    d: &mut [f32],
) -> f64 {
    let inv = 1.0 / rows as f32;
    // Values of several rows are processed as one fixed-size block, so the
    // transcendental part runs on full vectors whatever `dim` is.
    const B: usize = 256;
    if dim == 0 || dim > B {
        let mut total = 0.0f64;
        for r in 0..rows {
            for j in 0..dim {
                let o = &out[r * 2 * dim..(r + 1) * 2 * dim];
                let (t, gm, gl) = nll_value(o[j] - y[r * dim + j], o[dim + j], lo, hi, inv);
                total += t as f64;
                d[r * 2 * dim + j] = gm;
                d[r * 2 * dim + dim + j] = gl;
            }
        }
        return total / rows.max(1) as f64;
    }
    let per = B / dim;
    let mut total = 0.0f64;
    let (mut err, mut raw) = ([0.0f32; B], [0.0f32; B]);
    let (mut term, mut gmu, mut glv) = ([0.0f32; B], [0.0f32; B], [0.0f32; B]);
    let mut r0 = 0;
    while r0 < rows {
        let nr = per.min(rows - r0);
        for r in 0..nr {
            let o = &out[(r0 + r) * 2 * dim..(r0 + r + 1) * 2 * dim];
            let t = &y[(r0 + r) * dim..(r0 + r + 1) * dim];
            for ((e, &m), &t) in err[r * dim..(r + 1) * dim].iter_mut().zip(&o[..dim]).zip(t) {
                *e = m - t;
            }
            raw[r * dim..(r + 1) * dim].copy_from_slice(&o[dim..]);
        }
        for i in 0..B {
            let (t, gm, gl) = nll_value(err[i], raw[i], lo, hi, inv);
            term[i] = t;
            gmu[i] = gm;
            glv[i] = gl;
        }
        total += term[..nr * dim].iter().map(|&t| t as f64).sum::<f64>();
        for r in 0..nr {
            let g = &mut d[(r0 + r) * 2 * dim..(r0 + r + 1) * 2 * dim];
            g[..dim].copy_from_slice(&gmu[r * dim..(r + 1) * dim]);
            g[dim..].copy_from_slice(&glv[r * dim..(r + 1) * dim]);
        }
        r0 += nr;
    }
    total / rows as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The blocked, vectorised decoding equals the row-by-row reference bit for bit.
    #[test]
    fn blocked_decode_matches_row_decode() {
        for dim in [1usize, 3, 18, 19, 40] {
            let tm: Vec<f32> = (0..dim).map(|d| d as f32 * 0.1 - 0.3).collect();
            let ts: Vec<f32> = (0..dim).map(|d| 0.5 + d as f32 * 0.07).collect();
            let dec = Decode {
                dim,
                lo: -10.0,
                hi: 0.5,
                target_mean: &tm,
                target_std: &ts,
            };
            let rows = 37;
            let raw: Vec<f32> = (0..rows * 2 * dim)
                .map(|i| ((i * 7919 % 1000) as f32 / 50.0) - 10.0)
                .collect();
            let mut a = raw.clone();
            dec.decode_rows(&mut a);
            let mut b = raw.clone();
            for row in b.chunks_exact_mut(2 * dim) {
                dec.decode_in_place(row);
            }
            assert_eq!(
                a.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                b.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                "dim {dim}"
            );
            // The feature-major form the packed kernel fuses into its last layer: same bits.
            let lanes = 40;
            let mut fm = vec![0.0f32; 2 * dim * lanes];
            for r in 0..rows.min(lanes) {
                for f in 0..2 * dim {
                    fm[f * lanes + r] = raw[r * 2 * dim + f];
                }
            }
            dec.decode_lanes(&mut fm, lanes);
            for r in 0..rows.min(lanes) {
                for f in 0..2 * dim {
                    assert_eq!(
                        fm[f * lanes + r].to_bits(),
                        b[r * 2 * dim + f].to_bits(),
                        "dim {dim} row {r} output {f}"
                    );
                }
            }
        }
    }

    /// The closed-form variance `e^lo + e^hi / (1 + e^(hi − raw))` equals the exponential of
    /// the soft-clamped log-variance (what training's likelihood uses) over the whole range,
    /// including raw values far outside the bounds.
    #[test]
    fn closed_form_variance_matches_soft_clamp() {
        for (lo, hi) in [(-10.0f32, 0.5f32), (-30.0, -29.0), (-5.0, 2.0)] {
            let dec = Decode {
                dim: 1,
                lo,
                hi,
                target_mean: &[0.0],
                target_std: &[1.0],
            };
            let (elo, ehi) = dec.variance_bounds();
            let mut raw = -200.0f32;
            while raw < 200.0 {
                let want = (dec.clamp_logvar(raw) as f64).exp();
                let got = dec.variance_n(raw, elo, ehi) as f64;
                assert!(
                    ((got - want) / want).abs() < 2e-6,
                    "lo {lo} hi {hi} raw {raw}: {got} vs {want}"
                );
                raw += 0.173;
            }
        }
    }
}
