//! Colored (power-law) Gaussian noise C^β(d, h), thesis eq. 4.1–4.2, by the FFT method of
//! Timmer & König (1995) as in the iCEM reference code.
//!
//! For a sequence of length `H`: frequencies `f_k = k/H` for `k = 0..=H/2` (those of an
//! rfft), amplitude `s_k = max(f_k, 1/H)^(−β/2)` (the DC bin gets the amplitude of `1/H`),
//! real and imaginary parts drawn from `N(0, s_k²)`, the imaginary part of the DC bin (and,
//! for even `H`, of the Nyquist bin) set to zero and their real part multiplied by √2, then
//! an inverse real FFT (here: a complex inverse FFT of the Hermitian spectrum, taking the
//! real part). The result is divided by its exact expected standard deviation, so that every
//! time step of every sequence has unit variance in distribution, `E[y_t²] = 1` — this is the
//! normalisation of the reference code (`colorednoise.powerlaw_psd_gaussian`). Sequences are
//! not re-normalised one by one: that would remove the random low-frequency offsets that make
//! β > 0 noise explore.

use std::sync::Arc;

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

/// A generator of colored-noise sequences of a fixed length and exponent.
#[derive(Clone)]
pub struct ColoredNoise {
    len: usize,
    /// Amplitude per rfft bin, already divided by the normalising standard deviation.
    amp: Vec<f32>,
    ifft: Arc<dyn Fft<f32>>,
}

impl std::fmt::Debug for ColoredNoise {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ColoredNoise")
            .field("len", &self.len)
            .finish()
    }
}

/// Scratch buffers of [`ColoredNoise::sample_into`], allocated once.
#[derive(Debug, Clone, Default)]
pub struct NoiseScratch {
    spectrum: Vec<Complex<f32>>,
    fft: Vec<Complex<f32>>,
}

impl NoiseScratch {
    /// Bytes the buffers hold.
    pub(crate) fn bytes(&self) -> usize {
        (self.spectrum.capacity() + self.fft.capacity()) * std::mem::size_of::<Complex<f32>>()
    }
}

impl ColoredNoise {
    /// A generator of sequences of length `len ≥ 1` with PSD ∝ 1/f^β.
    pub fn new(len: usize, beta: f32) -> Self {
        assert!(len >= 1, "colored noise needs a length of at least 1");
        let n = len as f64;
        let bins = len / 2 + 1;
        let mut amp: Vec<f64> = (0..bins)
            .map(|k| (k as f64 / n).max(1.0 / n).powf(-(beta as f64) / 2.0))
            .collect();
        // Exact variance of every output sample of the unnormalised inverse transform.
        let nyquist = len.is_multiple_of(2) && len > 1;
        let mut var = 2.0 * amp[0] * amp[0];
        for (k, a) in amp.iter().enumerate().skip(1) {
            var += if nyquist && k == bins - 1 {
                2.0 * a * a
            } else {
                4.0 * a * a
            };
        }
        if len == 1 {
            var = 2.0 * amp[0] * amp[0];
        }
        let sd = var.sqrt();
        for a in &mut amp {
            *a /= sd;
        }
        let ifft = FftPlanner::new().plan_fft_inverse(len);
        Self {
            len,
            amp: amp.into_iter().map(|a| a as f32).collect(),
            ifft,
        }
    }

    /// Sequence length.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the length is 0 (never: the constructor requires `len ≥ 1`).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Scratch buffers sized for this generator.
    pub fn scratch(&self) -> NoiseScratch {
        NoiseScratch {
            spectrum: vec![Complex::new(0.0, 0.0); self.len],
            fft: vec![Complex::new(0.0, 0.0); self.ifft.get_inplace_scratch_len()],
        }
    }

    /// Draws one sequence and writes it to `out[t * stride]`, `t = 0..len` (so that one
    /// action dimension of a row-major `H × d` sequence can be filled with `stride = d`).
    /// Does not allocate once `scratch` has been sized by [`ColoredNoise::scratch`].
    pub fn sample_into<R: Rng + ?Sized>(
        &self,
        rng: &mut R,
        scratch: &mut NoiseScratch,
        out: &mut [f32],
        stride: usize,
    ) {
        let n = self.len;
        if scratch.spectrum.len() != n {
            *scratch = self.scratch();
        }
        let s = &mut scratch.spectrum;
        let bins = n / 2 + 1;
        let nyquist = n.is_multiple_of(2) && n > 1;
        let sqrt2 = std::f32::consts::SQRT_2;
        let mut normal = || -> f32 { StandardNormal.sample(&mut *rng) };
        s[0] = Complex::new(self.amp[0] * sqrt2 * normal(), 0.0);
        for k in 1..bins {
            if nyquist && k == bins - 1 {
                s[k] = Complex::new(self.amp[k] * sqrt2 * normal(), 0.0);
            } else {
                let re = self.amp[k] * normal();
                let im = self.amp[k] * normal();
                s[k] = Complex::new(re, im);
                s[n - k] = Complex::new(re, -im);
            }
        }
        self.ifft.process_with_scratch(s, &mut scratch.fft);
        for (t, c) in s.iter().enumerate() {
            out[t * stride] = c.re;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Mean of y² and the fitted log-log slope of the mean periodogram (bins 1..=H/2).
    pub(crate) fn stats(len: usize, beta: f32, seqs: usize, seed: u64) -> (f64, f64) {
        let g = ColoredNoise::new(len, beta);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut scratch = g.scratch();
        let mut y = vec![0.0f32; len];
        let mut power = vec![0.0f64; len / 2 + 1];
        let mut sq = 0.0f64;
        let fft = FftPlanner::<f64>::new().plan_fft_forward(len);
        let mut buf = vec![Complex::new(0.0f64, 0.0); len];
        for _ in 0..seqs {
            g.sample_into(&mut rng, &mut scratch, &mut y, 1);
            for (b, &v) in buf.iter_mut().zip(&y) {
                *b = Complex::new(v as f64, 0.0);
                sq += (v as f64) * (v as f64);
            }
            fft.process(&mut buf);
            for (p, b) in power.iter_mut().zip(&buf) {
                *p += b.norm_sqr();
            }
        }
        let pts: Vec<(f64, f64)> = (1..power.len())
            .map(|k| ((k as f64 / len as f64).ln(), (power[k] / seqs as f64).ln()))
            .collect();
        let mx = pts.iter().map(|p| p.0).sum::<f64>() / pts.len() as f64;
        let my = pts.iter().map(|p| p.1).sum::<f64>() / pts.len() as f64;
        let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
        let sxx: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
        (sq / (seqs * len) as f64, sxy / sxx)
    }

    #[test]
    fn unit_variance_and_slope() {
        for &len in &[30usize, 31, 256] {
            for &beta in &[0.0f32, 1.0, 2.0, 3.0] {
                // 10 seeds, each an average over 2000 sequences.
                for seed in 0..10 {
                    let (var, slope) = stats(len, beta, 2000, seed);
                    assert!((var - 1.0).abs() < 0.15, "H={len} β={beta}: variance {var}");
                    assert!(
                        (slope + beta as f64).abs() < 0.25,
                        "H={len} β={beta}: slope {slope}"
                    );
                }
            }
        }
    }

    #[test]
    fn strided_fill() {
        let g = ColoredNoise::new(5, 2.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut s = g.scratch();
        let mut out = [f32::NAN; 10];
        g.sample_into(&mut rng, &mut s, &mut out[1..], 2);
        for t in 0..5 {
            assert!(out[2 * t].is_nan());
            assert!(out[2 * t + 1].is_finite());
        }
    }
}
