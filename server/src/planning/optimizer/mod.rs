//! The sampling-based optimizers: one loop, thesis Algorithm 2 (iCEM, section 4.2.1 and
//! appendix C.1), with small per-kind pieces (sampling, distribution update, start and shift
//! of the mean, executed action) chosen once per step from [`Settings::kind`]:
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
//!
//! `optimize` is the algorithm's loop, step by step (line numbers of Alg. 2):
//!
//! | Alg. 2 | here |
//! | --- | --- |
//! | 6–10: μ_t (constant or shifted), σ_t = σ_init | `Gaussian::start` |
//! | 12: N_i | [`Settings::population_at`], shrunk or cut by the deadline (`Pacer`) |
//! | 13–14: sample | `Sampling::draw` |
//! | 15–16: add the shifted elite-set of step t − 1 | `add_shifted_elites` |
//! | 19–20: add the mean (last iteration) | `add_mean` |
//! | 21: costs | `evaluate`: rollout through the model, costs, auxiliary costs |
//! | 17–18: add the elite-set of iteration i − 1 | `add_kept_elites` (known costs, after the rollout) |
//! | 22: elite-set ← best K | `rank`, `Elites::select` |
//! | 23: fit μ_t, σ_t with momentum | `Update::fit` |
//! | 24–25: execute | `Best::output` |
//! | 9 (next step): shift μ | `Carry::advance` |
//!
//! The same random draws happen in the same order for a given seed: the rollout seed first,
//! then per iteration the new samples (candidate by candidate) and, in iteration 0, the
//! fresh last actions of the shifted elites.

mod iteration;
mod pacing;
mod variant;
mod workspace;

use std::sync::Arc;
use std::time::Instant;

use foresight_proto::{AgentSpec, PlannerKind};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::budget;
use super::cost::{ActionPrior, AuxiliaryCost};
use super::{EpisodeMemory, PlanError, PlanInput, PlanOutput, Planner, RolloutModel};
use iteration::{Best, Step};
use pacing::Pacer;
use variant::{Sampler, Variant};
pub(crate) use workspace::{Carry, Workspace};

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

    pub(super) fn centre(&self, j: usize) -> f32 {
        0.5 * (self.low[j] + self.high[j])
    }

    /// Candidates an iteration can hold: the largest population, the shifted elites of the
    /// previous step, the kept elites of the previous iteration and the mean.
    fn capacity(&self) -> usize {
        let max_pop = (0..self.iterations)
            .map(|i| self.population_at(i))
            .max()
            .unwrap_or(1);
        // + the mean and the policy's sequence (warm start).
        max_pop + 2 * self.keep + 2
    }
}

/// Runs one planning step: thesis Alg. 2 lines 6–25 for step `t` of an episode, whose
/// memory carries the shifted mean and elites of step `t − 1`.
pub(crate) fn optimize(
    planner: &Planner,
    aux: &[Arc<dyn AuxiliaryCost>],
    model: &dyn RolloutModel,
    input: &PlanInput<'_>,
    memory: &mut EpisodeMemory,
    prior: Option<&dyn ActionPrior>,
) -> Result<PlanOutput, PlanError> {
    let s = &planner.settings;
    let variant = Variant::of(s.kind);
    let seq = s.horizon * s.act_dim;
    let n_aux = aux.len();
    let EpisodeMemory {
        carry,
        ws,
        secs_per_candidate,
        std_trace,
        ..
    } = memory;
    let particles = model.particles().max(1);
    if carry
        .as_ref()
        .is_some_and(|c| c.horizon != s.horizon || c.act_dim != s.act_dim)
    {
        *carry = None;
    }
    let mut pacer = Pacer::new(input.deadline, secs_per_candidate);
    let mut rng = ChaCha8Rng::seed_from_u64(input.seed);
    let step = Step {
        s,
        cost: &planner.cost,
        aux,
        model,
        input,
        particles,
        rewards: model.predicts_reward(),
        rollout_seed: rng.next_u64(),
        abort_at: pacer.target(),
    };

    // Lines 6–10: μ_t constant or shifted from step t − 1, σ_t = σ_init; with a policy
    // (warm start, Table C.4) μ_t is the policy's actions rolled through the model.
    ws.ensure_distribution(s, n_aux);
    ws.dist.start(s, variant.start, carry.as_ref());
    if let Some(p) = prior {
        iteration::policy_sequence(&step, p, &mut ws.prior_seq)?;
        ws.dist.mean[..seq].copy_from_slice(&ws.prior_seq[..seq]);
    }
    let mut best = Best::new();
    let mut iterations = 0u32;
    ws.elites.n = 0;
    // Growing the buffers (an episode's first step at a large size) takes time too: a step
    // whose deadline passed before it started (or while they grew) answers with the mean.
    let planned = if pacer.expired() {
        0
    } else {
        ws.ensure(s, s.capacity(), particles, n_aux, model.predicts_reward());
        if pacer.expired() {
            0
        } else {
            s.iterations
        }
    };
    for i in 0..planned {
        let started = Instant::now();
        let last = i + 1 == s.iterations;
        // Line 12: N_i, unless the deadline shrinks or cuts the iteration.
        let Some(n_new) = pacer.population(s, i, started) else {
            break;
        };
        // Lines 13–14: new samples around μ_t, σ_t.
        let mut sampler = Sampler {
            s,
            noise: planner.noise(),
            scratch: &mut ws.noise,
        };
        let new = &mut ws.pop.samples[..n_new * seq];
        variant.sampling.draw(&mut sampler, &mut rng, &ws.dist, new);
        let mut m = n_new;
        // Lines 15–16: the shifted elite-set of step t − 1 (simulated).
        if i == 0 {
            m += iteration::add_shifted_elites(
                s,
                carry.as_ref(),
                &mut rng,
                &ws.dist,
                &mut ws.pop,
                m,
                prior.map(|p| (p, input.goal)),
            );
            // Table C.4 "Add Policy Sample": the policy's sequence joins the population.
            if prior.is_some() {
                let dst = &mut ws.pop.samples[m * seq..(m + 1) * seq];
                dst.copy_from_slice(&ws.prior_seq[..seq]);
                m += 1;
            }
        }
        // Lines 19–20: the mean, on the last iteration.
        if last && variant.adds_mean {
            iteration::add_mean(s, &ws.dist, &mut ws.pop, m);
            m += 1;
        }
        // Line 21: costs of the simulated candidates. A rollout cut by the deadline drops
        // the iteration: the best of the completed ones is returned.
        if !iteration::evaluate(&step, &mut ws.pop, &mut ws.pred, m, &ws.dist.std)? {
            break;
        }
        // Lines 17–18: the elite-set of iteration i − 1, with its known costs.
        let total = if i > 0 {
            m + iteration::add_kept_elites(s, n_aux, &ws.elites, &mut ws.pop, m)
        } else {
            m
        };
        // Line 22: rank (with the auxiliary costs) and select the elite-set.
        let k = iteration::rank(&mut ws.pop, total, s.elites, aux);
        best.track(&ws.pop, seq, n_aux, &mut ws.best, &mut ws.best_aux);
        ws.elites.select(&ws.pop, k, seq, n_aux, s.obs_dim);
        // Line 23: refit μ_t, σ_t.
        let elites = &ws.elites.samples;
        variant
            .update
            .fit(s, &mut ws.dist, &mut ws.pop, total, elites, k);
        if let Some(t) = std_trace.as_mut() {
            let sd = &ws.dist.std[..seq];
            t.push(sd.iter().sum::<f32>() / seq.max(1) as f32);
        }
        iterations += 1;
        pacer.record(started, m);
    }
    // Lines 24–25: the executed action; line 9 of the next step: the shifted mean.
    let out = best.output(s, variant.executes, ws, iterations);
    Carry::advance(carry, s, variant.shifted_tail, ws, iterations);
    Ok(out)
}
