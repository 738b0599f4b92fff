//! The sampling-based optimizers, one loop with per-variant behaviour:
//!
//! | kind | sampling | distribution update | memory across steps | executes |
//! | --- | --- | --- | --- | --- |
//! | random shooting | uniform in the bounds, 1 iteration of `budget` | — | none | best sequence |
//! | CEM | `N(μ, σ²)` clipped | elite mean / std (no momentum) | none (μ = centre of the bounds) | first action of μ |
//! | CEM_MPC | truncated normal in the bounds (accept–reject) | momentum α (eq. 4.8) | μ shifted, last step = centre of the bounds (eq. 4.9–4.10) | first action of μ |
//! | CEM_PETS | truncated normal at ±2σ with σ ≤ b/2, b the distance to the nearer bound | momentum α | as CEM_MPC | first action of μ |
//! | iCEM | `clip(μ + C^β ⊙ σ)` with decaying population | momentum α | μ shifted repeating the last step; elites shifted | best sequence found |
//! | MPPI | `clip(μ + σ·ε)`, white ε | μ ← Σ w_n a_n, w ∝ exp(−(J_n − min J)/λ) | μ shifted repeating the last step | first action of μ |
//!
//! iCEM follows thesis Alg. 2 with the reference-code details: population
//! `N_i = max(2K, ⌊N·γ^{−i}⌋)`; in iteration 0 the best `⌊ζK⌋` elites of the previous step,
//! shifted by one with a fresh last action drawn from `N(μ_{H−1}, σ²)` (clipped), are added
//! and simulated; in later iterations the best `⌊ζK⌋` elites of the previous iteration are
//! added with their known costs (not re-simulated: rollouts use the same seed within a step);
//! on the last iteration the mean is added; mean and std are refitted with momentum,
//! `new = (1 − α)·elite + α·old`; σ starts every step at `σ_init·(high − low)/2`. The first
//! action of the best sequence found in the step is executed.
//!
//! σ for all Gaussian variants starts at `init_std·(high − low)/2` per action coordinate.
//! Std refits use the population standard deviation (ddof 0) of the elites.

use std::time::Instant;

use foresight_proto::{AgentSpec, PlannerKind};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use super::budget;
use super::cost::{AuxiliaryCost, CandidateCost, AUX_EPSILON};
use super::noise::NoiseScratch;
use super::{
    EpisodeMemory, PlanError, PlanInput, PlanOutput, Planner, RolloutModel, RolloutOutput,
    RolloutRequest,
};

/// Resolved optimizer settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// Optimizer.
    pub kind: PlannerKind,
    /// Iterations per step.
    pub iterations: usize,
    /// Samples of the first iteration.
    pub population: usize,
    /// Elite-set size K.
    pub elites: usize,
    /// σ_init relative to half the action range.
    pub init_std: f32,
    /// Momentum α (0 for plain CEM).
    pub momentum: f32,
    /// Population decay γ (1 except for iCEM).
    pub decay: f32,
    /// Elites kept across iterations and steps, ⌊ζK⌋ (0 except for iCEM).
    pub keep: usize,
    /// Colored-noise exponent β (iCEM).
    pub beta: f32,
    /// MPPI temperature λ.
    pub temperature: f32,
    /// Horizon H.
    pub horizon: usize,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Lower action bounds.
    pub low: Vec<f32>,
    /// Upper action bounds.
    pub high: Vec<f32>,
}

impl Settings {
    /// Settings of a resolved spec: iterations and population from the budget (thesis
    /// Table 4.1) unless the spec sets them.
    pub fn from_spec(spec: &AgentSpec) -> Result<Self, PlanError> {
        let p = &spec.planner;
        let act_dim = spec.act_dim as usize;
        if spec.action_low.len() != act_dim || spec.action_high.len() != act_dim || act_dim == 0 {
            return Err(PlanError::Unsupported(
                "the spec is not resolved: action bounds must have act_dim ≥ 1 values".into(),
            ));
        }
        if spec
            .action_low
            .iter()
            .zip(&spec.action_high)
            .any(|(l, h)| l > h || !l.is_finite() || !h.is_finite())
        {
            return Err(PlanError::Unsupported(
                "action bounds must be finite with low ≤ high".into(),
            ));
        }
        if p.horizon == 0 || p.elites == 0 {
            return Err(PlanError::Unsupported(
                "horizon and elites must be at least 1".into(),
            ));
        }
        let icem = p.kind == PlannerKind::Icem;
        let decay = if icem { p.decay.max(1.0) } else { 1.0 };
        let (mut iterations, mut population) = budget::preset(p.kind, p.budget, decay, p.elites);
        if p.iterations > 0 {
            iterations = p.iterations;
        }
        if p.population > 0 {
            population = p.population;
        }
        if p.kind == PlannerKind::RandomShooting {
            iterations = 1;
        }
        Ok(Self {
            kind: p.kind,
            iterations: iterations.max(1) as usize,
            population: population.max(1) as usize,
            elites: p.elites as usize,
            init_std: p.init_std,
            momentum: match p.kind {
                PlannerKind::CemMpc | PlannerKind::CemPets | PlannerKind::Icem => p.momentum,
                _ => 0.0,
            },
            decay,
            keep: if icem {
                (p.keep_elites * p.elites as f32).floor() as usize
            } else {
                0
            },
            beta: p.beta,
            temperature: p.temperature,
            horizon: p.horizon as usize,
            obs_dim: spec.obs_dim as usize,
            act_dim,
            low: spec.action_low.clone(),
            high: spec.action_high.clone(),
        })
    }

    /// Samples drawn in iteration `i`.
    pub fn population_at(&self, i: usize) -> usize {
        if self.kind == PlannerKind::Icem {
            budget::population_at(self.population, self.decay, self.elites, i)
        } else {
            self.population
        }
    }

    /// Trajectories simulated per step at full iterations (the budget actually spent).
    pub fn trajectories_per_step(&self) -> usize {
        (0..self.iterations).map(|i| self.population_at(i)).sum()
    }

    fn centre(&self, j: usize) -> f32 {
        0.5 * (self.low[j] + self.high[j])
    }

    fn executes_mean(&self) -> bool {
        matches!(
            self.kind,
            PlannerKind::Cem | PlannerKind::CemMpc | PlannerKind::CemPets | PlannerKind::Mppi
        )
    }
}

/// What carries from one step of an episode to the next.
#[derive(Debug, Clone)]
pub(crate) struct Carry {
    horizon: usize,
    act_dim: usize,
    /// The optimised mean, already shifted for the next step.
    mean: Vec<f32>,
    /// The final elites (sorted, best first), not yet shifted: `n_elites × H × A`.
    elites: Vec<f32>,
    n_elites: usize,
}

/// Preallocated buffers of one planning step (kept in [`EpisodeMemory`] so that iterations
/// and steps do not allocate).
#[derive(Debug, Default)]
pub(crate) struct Workspace {
    samples: Vec<f32>,
    costs: Vec<CandidateCost>,
    aux: Vec<f32>,
    combined: Vec<f32>,
    order: Vec<usize>,
    states: Vec<f32>,
    rewards: Vec<f32>,
    alea: Vec<f32>,
    epi: Vec<f32>,
    scratch: Vec<f32>,
    elites: Vec<f32>,
    elite_costs: Vec<CandidateCost>,
    elite_aux: Vec<f32>,
    n_elites: usize,
    mean: Vec<f32>,
    std: Vec<f32>,
    best: Vec<f32>,
    weights: Vec<f64>,
    noise: NoiseScratch,
}

fn grow<T: Clone + Default>(v: &mut Vec<T>, n: usize) {
    if v.len() < n {
        v.resize(n, T::default());
    }
}

impl Workspace {
    fn ensure(&mut self, s: &Settings, cap: usize, particles: usize, n_aux: usize, rewards: bool) {
        let (h, a, d) = (s.horizon, s.act_dim, s.obs_dim);
        let seq = h * a;
        grow(&mut self.samples, cap * seq);
        grow(&mut self.costs, cap);
        grow(&mut self.aux, cap * n_aux.max(1));
        grow(&mut self.combined, cap);
        grow(&mut self.order, cap);
        grow(&mut self.states, cap * particles * (h + 1) * d);
        if rewards {
            grow(&mut self.rewards, cap * particles * h);
        }
        grow(&mut self.alea, cap * h);
        grow(&mut self.epi, cap * h);
        grow(&mut self.scratch, cap * h);
        grow(&mut self.elites, s.elites * seq);
        grow(&mut self.elite_costs, s.elites);
        grow(&mut self.elite_aux, s.elites * n_aux.max(1));
        grow(&mut self.mean, seq);
        grow(&mut self.std, seq);
        grow(&mut self.best, seq);
        grow(&mut self.weights, cap);
    }
}

fn normal<R: Rng + ?Sized>(rng: &mut R) -> f32 {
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

/// Runs one planning step.
pub(crate) fn optimize(
    planner: &Planner,
    aux: &[std::sync::Arc<dyn AuxiliaryCost>],
    model: &dyn RolloutModel,
    input: &PlanInput<'_>,
    memory: &mut EpisodeMemory,
) -> Result<PlanOutput, PlanError> {
    let s = &planner.settings;
    let cost = &planner.cost;
    let (h, a, d) = (s.horizon, s.act_dim, s.obs_dim);
    let seq = h * a;
    let p = model.particles().max(1);
    let n_aux = aux.len();
    let rewards = model.predicts_reward();
    let k_max = s.elites;
    let max_pop = (0..s.iterations)
        .map(|i| s.population_at(i))
        .max()
        .unwrap_or(1);
    let cap = max_pop + 2 * s.keep + 1;
    let EpisodeMemory {
        carry,
        ws,
        secs_per_candidate,
        ..
    } = memory;
    ws.ensure(s, cap, p, n_aux, rewards);
    if carry
        .as_ref()
        .is_some_and(|c| c.horizon != h || c.act_dim != a)
    {
        *carry = None;
    }

    // Aim to be done a little before the deadline (10 % of the time left, at most 1 ms), so
    // that joining the workers and replying fit in.
    let target = input.deadline.map(|d| {
        let left = d.saturating_duration_since(Instant::now());
        d - (left / 10).min(std::time::Duration::from_millis(1))
    });
    let mut rng = ChaCha8Rng::seed_from_u64(input.seed);
    let rollout_seed = rng.next_u64();

    // Initial mean and std.
    let std0: Vec<f32> = (0..a)
        .map(|j| s.init_std * 0.5 * (s.high[j] - s.low[j]))
        .collect();
    let uses_carry = !matches!(s.kind, PlannerKind::Cem | PlannerKind::RandomShooting);
    match carry.as_ref() {
        Some(c) if uses_carry => ws.mean[..seq].copy_from_slice(&c.mean),
        _ => {
            for t in 0..h {
                for j in 0..a {
                    ws.mean[t * a + j] = s.centre(j);
                }
            }
        }
    }
    for t in 0..h {
        ws.std[t * a..(t + 1) * a].copy_from_slice(&std0);
    }

    let mut iterations = 0u32;
    let mut best_cost: Option<CandidateCost> = None;
    let mut best_combined = f32::INFINITY;
    ws.n_elites = 0;

    for i in 0..s.iterations {
        let started = Instant::now();
        let last = i + 1 == s.iterations;
        let mut n_new = s.population_at(i);
        // Deadline: do not start an iteration predicted to overrun; shrink the first.
        if let Some(deadline) = target {
            let left = deadline.saturating_duration_since(started).as_secs_f64();
            let rate = *secs_per_candidate;
            if rate <= 0.0 && i == 0 {
                // Nothing measured yet: probe with a small first iteration.
                n_new = n_new.min(4 * s.elites);
            }
            if rate > 0.0 {
                let extra = if i == 0 { s.keep } else { 0 } + usize::from(last);
                let predicted = rate * (n_new + extra) as f64 * 1.25 + 50e-6;
                if predicted > left {
                    if i > 0 {
                        break;
                    }
                    let fit = ((left - 50e-6) / (rate * 1.25)).floor();
                    n_new = (fit.max(1.0) as usize).min(n_new);
                }
            }
            if left <= 0.0 && i > 0 {
                break;
            }
        }

        // --- sample the new candidates into samples[0..n_new] ---
        {
            let samples = &mut ws.samples[..n_new * seq];
            match s.kind {
                PlannerKind::RandomShooting => {
                    for (x, jj) in samples.iter_mut().zip((0..a).cycle()) {
                        *x = if s.low[jj] < s.high[jj] {
                            rng.random_range(s.low[jj]..=s.high[jj])
                        } else {
                            s.low[jj]
                        };
                    }
                }
                PlannerKind::Icem => {
                    for c in 0..n_new {
                        let sq = &mut samples[c * seq..(c + 1) * seq];
                        for j in 0..a {
                            planner
                                .noise()
                                .sample_into(&mut rng, &mut ws.noise, &mut sq[j..], a);
                        }
                        for (q, x) in sq.iter_mut().enumerate() {
                            let jj = q % a;
                            *x = (ws.mean[q] + ws.std[q] * *x).clamp(s.low[jj], s.high[jj]);
                        }
                    }
                }
                PlannerKind::Cem | PlannerKind::Mppi => {
                    for c in 0..n_new {
                        for q in 0..seq {
                            let jj = q % a;
                            let z = normal(&mut rng);
                            samples[c * seq + q] =
                                (ws.mean[q] + ws.std[q] * z).clamp(s.low[jj], s.high[jj]);
                        }
                    }
                }
                PlannerKind::CemMpc => {
                    for c in 0..n_new {
                        for q in 0..seq {
                            let jj = q % a;
                            let (m, sd) = (ws.mean[q], ws.std[q]);
                            samples[c * seq + q] = if sd > 0.0 {
                                let z = truncated(
                                    &mut rng,
                                    (s.low[jj] - m) / sd,
                                    (s.high[jj] - m) / sd,
                                );
                                (m + sd * z).clamp(s.low[jj], s.high[jj])
                            } else {
                                m.clamp(s.low[jj], s.high[jj])
                            };
                        }
                    }
                }
                PlannerKind::CemPets => {
                    for c in 0..n_new {
                        for q in 0..seq {
                            let jj = q % a;
                            let m = ws.mean[q].clamp(s.low[jj], s.high[jj]);
                            let b = (m - s.low[jj]).min(s.high[jj] - m);
                            let sd = ws.std[q].min(0.5 * b);
                            let z = truncated(&mut rng, -2.0, 2.0);
                            samples[c * seq + q] = (m + sd * z).clamp(s.low[jj], s.high[jj]);
                        }
                    }
                }
            }
        }
        let mut m = n_new;
        // Shifted elites of the previous step (iteration 0) — simulated.
        if i == 0 && s.keep > 0 {
            if let Some(c) = carry.as_ref() {
                let take = s.keep.min(c.n_elites);
                for e in 0..take {
                    let src = &c.elites[e * seq..(e + 1) * seq];
                    let dst = &mut ws.samples[m * seq..(m + 1) * seq];
                    dst[..seq - a].copy_from_slice(&src[a..]);
                    for j in 0..a {
                        let q = seq - a + j;
                        dst[q] =
                            (ws.mean[q] + ws.std[q] * normal(&mut rng)).clamp(s.low[j], s.high[j]);
                    }
                    m += 1;
                }
            }
        }
        // The mean, on the last iteration (iCEM).
        if last && s.kind == PlannerKind::Icem {
            for q in 0..seq {
                let jj = q % a;
                ws.samples[m * seq + q] = ws.mean[q].clamp(s.low[jj], s.high[jj]);
            }
            m += 1;
        }

        // --- roll out and cost samples[0..m] ---
        let complete = {
            let req = RolloutRequest {
                obs: input.observation,
                actions: &ws.samples[..m * seq],
                candidates: m,
                horizon: h,
                seed: rollout_seed,
                abort_at: target,
            };
            let mut out = RolloutOutput {
                states: &mut ws.states[..m * p * (h + 1) * d],
                rewards: if rewards {
                    Some(&mut ws.rewards[..m * p * h])
                } else {
                    None
                },
                aleatoric: &mut ws.alea[..m * h],
                epistemic: &mut ws.epi[..m * h],
            };
            model.rollout(&req, &mut out)?
        };
        if !complete {
            break;
        }
        {
            let traj = p * (h + 1) * d;
            let states = &ws.states;
            let samples = &ws.samples;
            let alea = &ws.alea;
            let epi = &ws.epi;
            let rw = &ws.rewards;
            let goal = input.goal;
            let obs = input.observation;
            let aux_stride = n_aux.max(1);
            ws.costs[..m]
                .par_iter_mut()
                .zip(ws.scratch[..m * h].par_chunks_mut(h))
                .zip(ws.aux[..m * aux_stride].par_chunks_mut(aux_stride))
                .enumerate()
                .with_min_len(8)
                .for_each(|(c, ((out, sc), ax))| {
                    let st = &states[c * traj..(c + 1) * traj];
                    let acts = &samples[c * seq..(c + 1) * seq];
                    let r = if rewards {
                        Some(&rw[c * p * h..(c + 1) * p * h])
                    } else {
                        None
                    };
                    *out = cost.evaluate(
                        st,
                        p,
                        acts,
                        r,
                        &alea[c * h..(c + 1) * h],
                        &epi[c * h..(c + 1) * h],
                        goal,
                        sc,
                    );
                    for (j, hook) in aux.iter().enumerate() {
                        ax[j] = hook.cost(obs, acts, st, p);
                    }
                });
        }
        // Kept elites of the previous iteration, with their known costs.
        let mut total = m;
        if i > 0 && s.keep > 0 {
            let take = s.keep.min(ws.n_elites);
            for e in 0..take {
                let (src, dst) = (e * seq, total * seq);
                ws.samples[dst..dst + seq].copy_from_slice(&ws.elites[src..src + seq]);
                ws.costs[total] = ws.elite_costs[e];
                for j in 0..n_aux {
                    ws.aux[total * n_aux + j] = ws.elite_aux[e * n_aux + j];
                }
                total += 1;
            }
        }

        // --- rank: main cost J, adaptive auxiliary weights (eq. 4.6–4.7), total ---
        let order = &mut ws.order[..total];
        for (o, idx) in order.iter_mut().zip(0..) {
            *o = idx;
        }
        let costs = &ws.costs;
        order.sort_unstable_by(|&x, &y| costs[x].total.total_cmp(&costs[y].total).then(x.cmp(&y)));
        let k = k_max.min(total);
        for c in 0..total {
            ws.combined[c] = ws.costs[c].total;
        }
        if n_aux > 0 {
            let (jmin, jmax) = range(order[..k].iter().map(|&c| ws.costs[c].total));
            for (j, hook) in aux.iter().enumerate() {
                let (amin, amax) = range(order[..k].iter().map(|&c| ws.aux[c * n_aux + j]));
                let lambda = hook.scale() * (jmax - jmin) / ((amax - amin) + AUX_EPSILON);
                for c in 0..total {
                    ws.combined[c] += lambda * ws.aux[c * n_aux + j];
                }
            }
            let combined = &ws.combined;
            order.sort_unstable_by(|&x, &y| combined[x].total_cmp(&combined[y]).then(x.cmp(&y)));
        }

        // Best so far.
        let b = order[0];
        if ws.combined[b] < best_combined || best_cost.is_none() {
            best_combined = ws.combined[b];
            best_cost = Some(ws.costs[b]);
            ws.best[..seq].copy_from_slice(&ws.samples[b * seq..(b + 1) * seq]);
        }
        // New elite set.
        for (e, &c) in order[..k].iter().enumerate() {
            ws.elites[e * seq..(e + 1) * seq].copy_from_slice(&ws.samples[c * seq..(c + 1) * seq]);
            ws.elite_costs[e] = ws.costs[c];
            for j in 0..n_aux {
                ws.elite_aux[e * n_aux + j] = ws.aux[c * n_aux + j];
            }
        }
        ws.n_elites = k;

        // --- refit the distribution ---
        match s.kind {
            PlannerKind::RandomShooting => {}
            PlannerKind::Mppi => {
                let lambda = s.temperature.max(1e-12) as f64;
                let jmin = ws.combined[order[0]] as f64;
                let mut wsum = 0.0f64;
                for c in 0..total {
                    let w = (-(ws.combined[c] as f64 - jmin) / lambda).exp();
                    ws.weights[c] = w;
                    wsum += w;
                }
                for q in 0..seq {
                    let mut acc = 0.0f64;
                    for c in 0..total {
                        acc += ws.weights[c] * ws.samples[c * seq + q] as f64;
                    }
                    ws.mean[q] = (acc / wsum) as f32;
                }
            }
            _ => {
                let alpha = s.momentum;
                for q in 0..seq {
                    let mut mu = 0.0f32;
                    for e in 0..k {
                        mu += ws.elites[e * seq + q];
                    }
                    mu /= k as f32;
                    let mut var = 0.0f32;
                    for e in 0..k {
                        var += (ws.elites[e * seq + q] - mu).powi(2);
                    }
                    let sd = (var / k as f32).sqrt();
                    ws.mean[q] = (1.0 - alpha) * mu + alpha * ws.mean[q];
                    ws.std[q] = (1.0 - alpha) * sd + alpha * ws.std[q];
                }
            }
        }
        iterations += 1;
        let elapsed = started.elapsed().as_secs_f64();
        let rate = elapsed / m.max(1) as f64;
        *secs_per_candidate = if *secs_per_candidate > 0.0 {
            rate.max(0.5 * (*secs_per_candidate + rate))
        } else {
            rate
        };
    }

    // --- the action ---
    let mut action = vec![0.0f32; a];
    if iterations > 0 && !s.executes_mean() {
        action.copy_from_slice(&ws.best[..a]);
    } else {
        action.copy_from_slice(&ws.mean[..a]);
    }
    for (j, x) in action.iter_mut().enumerate() {
        *x = x.clamp(s.low[j], s.high[j]);
    }
    let bc = best_cost.unwrap_or_default();
    let out = PlanOutput {
        action,
        iterations,
        predicted_cost: if iterations > 0 { best_combined } else { 0.0 },
        aleatoric: bc.aleatoric,
        epistemic: bc.epistemic,
    };

    // --- carry to the next step: shift the mean (and keep the elites for shifting) ---
    let c = carry.get_or_insert_with(|| Carry {
        horizon: h,
        act_dim: a,
        mean: vec![0.0; seq],
        elites: vec![0.0; k_max * seq],
        n_elites: 0,
    });
    c.mean[..seq - a].copy_from_slice(&ws.mean[a..seq]);
    for j in 0..a {
        let q = seq - a + j;
        c.mean[q] = match s.kind {
            PlannerKind::CemMpc | PlannerKind::CemPets => s.centre(j),
            _ => ws.mean[q],
        };
    }
    if iterations > 0 {
        let ne = ws.n_elites;
        c.elites[..ne * seq].copy_from_slice(&ws.elites[..ne * seq]);
        c.n_elites = ne;
    } else {
        // Nothing new: age the stored elites by one step so that the next shift lines up.
        for e in 0..c.n_elites {
            let el = &mut c.elites[e * seq..(e + 1) * seq];
            el.copy_within(a.., 0);
        }
    }
    Ok(out)
}

fn range(it: impl Iterator<Item = f32>) -> (f32, f32) {
    it.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    })
}
