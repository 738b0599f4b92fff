//! What differs between the optimizers: how a population is sampled, how the sampling
//! distribution is refitted, where a step's mean starts, how it is shifted to the next step
//! and which action is executed. [`Variant::of`] chooses the pieces once per step from the
//! [`PlannerKind`]; each piece is a small enum whose method runs a plain loop (no dynamic
//! dispatch, no allocation).

use foresight_proto::PlannerKind;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::super::noise::{ColoredNoise, NoiseScratch};
use super::workspace::{Gaussian, Population, ShiftedTail, Start};
use super::Settings;

/// The per-kind pieces of one optimizer (the columns of the table in [`super`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Variant {
    /// Alg. 2 lines 13–14: how new candidates are drawn.
    pub sampling: Sampling,
    /// Alg. 2 line 23: how the distribution is refitted.
    pub update: Update,
    /// Alg. 2 lines 6–9: where a step's mean starts.
    pub start: Start,
    /// Eq. 4.10: the last time step of the mean shifted to the next step.
    pub shifted_tail: ShiftedTail,
    /// Alg. 2 lines 19–20: the mean joins the last iteration's population.
    pub adds_mean: bool,
    /// Alg. 2 lines 24–25: the executed action.
    pub executes: Executes,
}

impl Variant {
    /// The pieces of `kind`.
    pub fn of(kind: PlannerKind) -> Self {
        use PlannerKind as K;
        let (sampling, update) = match kind {
            K::RandomShooting => (Sampling::Uniform, Update::None),
            K::Cem => (Sampling::ClippedNormal, Update::EliteMoments),
            K::CemMpc => (Sampling::TruncatedInBounds, Update::EliteMoments),
            K::CemPets => (Sampling::TruncatedTwoSigma, Update::EliteMoments),
            K::Icem => (Sampling::ColoredNoise, Update::EliteMoments),
            K::Mppi => (Sampling::ClippedNormal, Update::CostWeighted),
        };
        Self {
            sampling,
            update,
            start: match kind {
                K::RandomShooting | K::Cem => Start::Centre,
                K::CemMpc | K::CemPets | K::Icem | K::Mppi => Start::Carried,
            },
            shifted_tail: match kind {
                K::CemMpc | K::CemPets => ShiftedTail::Centre,
                K::RandomShooting | K::Cem | K::Icem | K::Mppi => ShiftedTail::Repeat,
            },
            adds_mean: kind == K::Icem,
            executes: match kind {
                K::RandomShooting | K::Icem => Executes::BestSequence,
                K::Cem | K::CemMpc | K::CemPets | K::Mppi => Executes::Mean,
            },
        }
    }
}

/// How new candidates are drawn around the mean μ with std σ (per time step and action
/// coordinate), always inside the action bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Sampling {
    /// Uniform in the bounds (random shooting; μ and σ unused).
    Uniform,
    /// `clip(μ + σ·ε)`, white ε (CEM, MPPI).
    ClippedNormal,
    /// `μ + σ·z`, z a standard normal truncated to the bounds (CEM_MPC).
    TruncatedInBounds,
    /// `μ + σ'·z`, z truncated at ±2, σ' ≤ half the distance to the nearer bound (CEM_PETS).
    TruncatedTwoSigma,
    /// `clip(μ + C^β ⊙ σ)`, colored noise along time per action coordinate (iCEM, eq. 4.2).
    ColoredNoise,
}

/// What the sampling draws from besides the RNG.
pub(super) struct Sampler<'a> {
    /// Optimizer settings (bounds, dimensions).
    pub s: &'a Settings,
    /// The colored-noise generator (iCEM).
    pub noise: &'a ColoredNoise,
    /// Its scratch buffers.
    pub scratch: &'a mut NoiseScratch,
}

impl Sampling {
    /// Fills `out` (whole `H × A` sequences, back to back) with new candidates around
    /// `dist`. Draws from `rng` candidate by candidate, in sequence order.
    pub fn draw(
        self,
        sm: &mut Sampler<'_>,
        rng: &mut ChaCha8Rng,
        dist: &Gaussian,
        out: &mut [f32],
    ) {
        let s = sm.s;
        match self {
            Self::Uniform => uniform(s, rng, out),
            Self::ClippedNormal => clipped_normal(s, rng, dist, out),
            Self::TruncatedInBounds => truncated_in_bounds(s, rng, dist, out),
            Self::TruncatedTwoSigma => truncated_two_sigma(s, rng, dist, out),
            Self::ColoredNoise => colored(sm, rng, dist, out),
        }
    }
}

/// A standard normal draw.
pub(super) fn normal<R: Rng + ?Sized>(rng: &mut R) -> f32 {
    StandardNormal.sample(rng)
}

/// Truncated standard normal in `[lo, hi]` by accept–reject (clipped after 64 tries).
fn truncated<R: Rng + ?Sized>(rng: &mut R, lo: f32, hi: f32) -> f32 {
    for _ in 0..64 {
        let z = normal(rng);
        if z >= lo && z <= hi {
            return z;
        }
    }
    normal(rng).clamp(lo, hi)
}

fn uniform(s: &Settings, rng: &mut ChaCha8Rng, out: &mut [f32]) {
    for (x, jj) in out.iter_mut().zip((0..s.act_dim).cycle()) {
        *x = if s.low[jj] < s.high[jj] {
            rng.random_range(s.low[jj]..=s.high[jj])
        } else {
            s.low[jj]
        };
    }
}

fn clipped_normal(s: &Settings, rng: &mut ChaCha8Rng, dist: &Gaussian, out: &mut [f32]) {
    let a = s.act_dim;
    let seq = s.horizon * a;
    for cand in out.chunks_exact_mut(seq) {
        for (q, x) in cand.iter_mut().enumerate() {
            let jj = q % a;
            let z = normal(rng);
            *x = (dist.mean[q] + dist.std[q] * z).clamp(s.low[jj], s.high[jj]);
        }
    }
}

fn truncated_in_bounds(s: &Settings, rng: &mut ChaCha8Rng, dist: &Gaussian, out: &mut [f32]) {
    let a = s.act_dim;
    let seq = s.horizon * a;
    for cand in out.chunks_exact_mut(seq) {
        for (q, x) in cand.iter_mut().enumerate() {
            let jj = q % a;
            let (m, sd) = (dist.mean[q], dist.std[q]);
            *x = if sd > 0.0 {
                let z = truncated(rng, (s.low[jj] - m) / sd, (s.high[jj] - m) / sd);
                (m + sd * z).clamp(s.low[jj], s.high[jj])
            } else {
                m.clamp(s.low[jj], s.high[jj])
            };
        }
    }
}

fn truncated_two_sigma(s: &Settings, rng: &mut ChaCha8Rng, dist: &Gaussian, out: &mut [f32]) {
    let a = s.act_dim;
    let seq = s.horizon * a;
    for cand in out.chunks_exact_mut(seq) {
        for (q, x) in cand.iter_mut().enumerate() {
            let jj = q % a;
            let m = dist.mean[q].clamp(s.low[jj], s.high[jj]);
            let b = (m - s.low[jj]).min(s.high[jj] - m);
            let sd = dist.std[q].min(0.5 * b);
            let z = truncated(rng, -2.0, 2.0);
            *x = (m + sd * z).clamp(s.low[jj], s.high[jj]);
        }
    }
}

fn colored(sm: &mut Sampler<'_>, rng: &mut ChaCha8Rng, dist: &Gaussian, out: &mut [f32]) {
    let s = sm.s;
    let a = s.act_dim;
    let seq = s.horizon * a;
    for cand in out.chunks_exact_mut(seq) {
        // One noise sequence along time per action coordinate, written with stride A.
        for j in 0..a {
            sm.noise.sample_into(rng, sm.scratch, &mut cand[j..], a);
        }
        for (q, x) in cand.iter_mut().enumerate() {
            let jj = q % a;
            *x = (dist.mean[q] + dist.std[q] * *x).clamp(s.low[jj], s.high[jj]);
        }
    }
}

/// How the distribution is refitted after the elites are selected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Update {
    /// Nothing to refit (random shooting).
    None,
    /// Mean and population std (ddof 0) of the elites, with momentum α (eq. 4.8):
    /// `new = (1 − α)·elite + α·old` (α = 0 for plain CEM).
    EliteMoments,
    /// MPPI: `μ ← Σ w_n a_n / Σ w_n`, `w_n = exp(−(J_n − min J)/λ)` over the whole
    /// population (σ stays).
    CostWeighted,
}

impl Update {
    /// Refits `dist` from the ranked population (`total` candidates, `pop.order` sorted
    /// best first by combined cost) and the `k` elites in `elites`.
    pub fn fit(
        self,
        s: &Settings,
        dist: &mut Gaussian,
        pop: &mut Population,
        total: usize,
        elites: &[f32],
        k: usize,
    ) {
        match self {
            Self::None => {}
            Self::EliteMoments => elite_moments(s, dist, elites, k),
            Self::CostWeighted => cost_weighted(s, dist, pop, total),
        }
    }
}

fn elite_moments(s: &Settings, dist: &mut Gaussian, elites: &[f32], k: usize) {
    let seq = s.horizon * s.act_dim;
    let alpha = s.momentum;
    for q in 0..seq {
        let mut mu = 0.0f32;
        for e in 0..k {
            mu += elites[e * seq + q];
        }
        mu /= k as f32;
        let mut var = 0.0f32;
        for e in 0..k {
            var += (elites[e * seq + q] - mu).powi(2);
        }
        let sd = (var / k as f32).sqrt();
        dist.mean[q] = (1.0 - alpha) * mu + alpha * dist.mean[q];
        dist.std[q] = (1.0 - alpha) * sd + alpha * dist.std[q];
    }
}

fn cost_weighted(s: &Settings, dist: &mut Gaussian, pop: &mut Population, total: usize) {
    let seq = s.horizon * s.act_dim;
    let lambda = s.temperature.max(1e-12) as f64;
    let jmin = pop.combined[pop.order[0]] as f64;
    let mut wsum = 0.0f64;
    for c in 0..total {
        let w = (-(pop.combined[c] as f64 - jmin) / lambda).exp();
        pop.weights[c] = w;
        wsum += w;
    }
    for q in 0..seq {
        let mut acc = 0.0f64;
        for c in 0..total {
            acc += pop.weights[c] * pop.samples[c * seq + q] as f64;
        }
        dist.mean[q] = (acc / wsum) as f32;
    }
}

/// The action a step executes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Executes {
    /// The first action of the refitted mean (CEM, CEM_MPC, CEM_PETS, MPPI).
    Mean,
    /// The first action of the best sequence evaluated (random shooting, iCEM).
    BestSequence,
}
