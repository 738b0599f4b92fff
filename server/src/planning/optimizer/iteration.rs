//! The steps of one iteration that every variant shares: completing the population
//! (shifted elites, the mean, kept elites), evaluating it (rollout through the model, costs,
//! auxiliary costs), ranking it, selecting the elite set and tracking the best sequence.

use std::sync::Arc;
use std::time::Instant;

use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::super::cost::{AuxiliaryCost, CandidateCost, CostFunction, AUX_EPSILON};
use super::super::{PlanError, PlanInput, PlanOutput, RolloutModel, RolloutOutput, RolloutRequest};
use super::variant::{normal, Executes};
use super::workspace::{Carry, Elites, Gaussian, Population, Predictions, Workspace};
use super::Settings;

/// What stays fixed during one planning step.
pub(super) struct Step<'a> {
    /// Optimizer settings.
    pub s: &'a Settings,
    /// The task cost (with RAZER's terms).
    pub cost: &'a CostFunction,
    /// Auxiliary costs, weighted adaptively.
    pub aux: &'a [Arc<dyn AuxiliaryCost>],
    /// The model candidates are rolled out through.
    pub model: &'a dyn RolloutModel,
    /// The query.
    pub input: &'a PlanInput<'a>,
    /// Particles per candidate (≥ 1).
    pub particles: usize,
    /// Whether the model predicts rewards.
    pub rewards: bool,
    /// The rollout seed of the step (the same for every iteration).
    pub rollout_seed: u64,
    /// When rollouts may stop.
    pub abort_at: Option<Instant>,
}

/// Alg. 2 lines 15–16: appends the best `⌊ζK⌋` elites of the previous step, shifted by
/// one time step, with a fresh last action drawn from `N(μ_{H−1}, σ²)` (clipped), at
/// candidate `at`. Returns how many were added.
pub(super) fn add_shifted_elites(
    s: &Settings,
    carry: Option<&Carry>,
    rng: &mut ChaCha8Rng,
    dist: &Gaussian,
    pop: &mut Population,
    at: usize,
) -> usize {
    let Some(c) = carry else {
        return 0;
    };
    let (a, seq) = (s.act_dim, s.horizon * s.act_dim);
    let take = s.keep.min(c.n_elites);
    for e in 0..take {
        let src = &c.elites[e * seq..(e + 1) * seq];
        let dst = &mut pop.samples[(at + e) * seq..(at + e + 1) * seq];
        dst[..seq - a].copy_from_slice(&src[a..]);
        for j in 0..a {
            let q = seq - a + j;
            dst[q] = (dist.mean[q] + dist.std[q] * normal(rng)).clamp(s.low[j], s.high[j]);
        }
    }
    take
}

/// Alg. 2 lines 19–20: appends the mean (clipped to the bounds) at candidate `at`.
pub(super) fn add_mean(s: &Settings, dist: &Gaussian, pop: &mut Population, at: usize) {
    let (a, seq) = (s.act_dim, s.horizon * s.act_dim);
    let dst = &mut pop.samples[at * seq..(at + 1) * seq];
    for (q, x) in dst.iter_mut().enumerate() {
        let jj = q % a;
        *x = dist.mean[q].clamp(s.low[jj], s.high[jj]);
    }
}

/// Alg. 2 lines 17–18: appends the best `⌊ζK⌋` elites of the previous iteration with their
/// known costs (not re-simulated: rollouts use the same seed within a step) at candidate
/// `at`. Returns how many were added.
pub(super) fn add_kept_elites(
    s: &Settings,
    n_aux: usize,
    elites: &Elites,
    pop: &mut Population,
    at: usize,
) -> usize {
    let seq = s.horizon * s.act_dim;
    let take = s.keep.min(elites.n);
    for e in 0..take {
        let (src, dst) = (e * seq, (at + e) * seq);
        pop.samples[dst..dst + seq].copy_from_slice(&elites.samples[src..src + seq]);
        pop.costs[at + e] = elites.costs[e];
        for j in 0..n_aux {
            pop.aux[(at + e) * n_aux + j] = elites.aux[e * n_aux + j];
        }
    }
    take
}

/// Alg. 2 line 21: rolls the first `m` candidates out through the model and costs them.
/// Returns `Ok(false)` if the rollout stopped at the deadline (the costs are then not
/// computed).
pub(super) fn evaluate(
    step: &Step<'_>,
    pop: &mut Population,
    pred: &mut Predictions,
    m: usize,
) -> Result<bool, PlanError> {
    if !roll_out(step, &pop.samples, pred, m)? {
        return Ok(false);
    }
    cost_candidates(step, pop, pred, m);
    Ok(true)
}

fn roll_out(
    step: &Step<'_>,
    samples: &[f32],
    pred: &mut Predictions,
    m: usize,
) -> Result<bool, PlanError> {
    let (h, d, p) = (step.s.horizon, step.s.obs_dim, step.particles);
    let seq = h * step.s.act_dim;
    let req = RolloutRequest {
        obs: step.input.observation,
        actions: &samples[..m * seq],
        candidates: m,
        horizon: h,
        seed: step.rollout_seed,
        abort_at: step.abort_at,
    };
    let mut out = RolloutOutput {
        states: &mut pred.states[..m * p * (h + 1) * d],
        rewards: if step.rewards {
            Some(&mut pred.rewards[..m * p * h])
        } else {
            None
        },
        aleatoric: &mut pred.alea[..m * h],
        epistemic: &mut pred.epi[..m * h],
    };
    step.model.rollout(&req, &mut out)
}

/// Main cost J and the auxiliary costs of the first `m` candidates, in parallel.
fn cost_candidates(step: &Step<'_>, pop: &mut Population, pred: &mut Predictions, m: usize) {
    let (h, p) = (step.s.horizon, step.particles);
    let seq = h * step.s.act_dim;
    let traj = p * (h + 1) * step.s.obs_dim;
    let Predictions {
        states,
        rewards: rw,
        alea,
        epi,
        scratch,
    } = pred;
    let (states, rw, alea, epi) = (&*states, &*rw, &*alea, &*epi);
    let Population {
        samples,
        costs,
        aux: aux_costs,
        ..
    } = pop;
    let samples = &*samples;
    let (cost, aux, rewards) = (step.cost, step.aux, step.rewards);
    let (goal, obs) = (step.input.goal, step.input.observation);
    let aux_stride = aux.len().max(1);
    costs[..m]
        .par_iter_mut()
        .zip(scratch[..m * h].par_chunks_mut(h))
        .zip(aux_costs[..m * aux_stride].par_chunks_mut(aux_stride))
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

/// Ranks the `total` candidates best first into `pop.order`: by the main cost J, or, with
/// auxiliary costs, by `J + Σ_j λ_j C_j^aux` (eq. 4.6–4.7, see [`AuxiliaryCost`]); ties
/// by index. Leaves the ranking cost in `pop.combined` and returns the elite-set size
/// `K = min(elites, total)`.
pub(super) fn rank(
    pop: &mut Population,
    total: usize,
    elites: usize,
    aux: &[Arc<dyn AuxiliaryCost>],
) -> usize {
    let Population {
        costs,
        aux: aux_costs,
        combined,
        order,
        ..
    } = pop;
    let order = &mut order[..total];
    for (o, idx) in order.iter_mut().zip(0..) {
        *o = idx;
    }
    order.sort_unstable_by(|&x, &y| costs[x].total.total_cmp(&costs[y].total).then(x.cmp(&y)));
    let k = elites.min(total);
    for c in 0..total {
        combined[c] = costs[c].total;
    }
    if !aux.is_empty() {
        add_weighted_auxiliary(aux, costs, aux_costs, &order[..k], &mut combined[..total]);
        order.sort_unstable_by(|&x, &y| combined[x].total_cmp(&combined[y]).then(x.cmp(&y)));
    }
    k
}

/// Adds `λ_j C_j^aux` to `combined` (one value per candidate), `λ_j = c_j R(J) / (R(C_j^aux)
/// + ε)` with the ranges `R` over the candidates `best_by_j` (the `K` best by J).
fn add_weighted_auxiliary(
    aux: &[Arc<dyn AuxiliaryCost>],
    costs: &[CandidateCost],
    aux_costs: &[f32],
    best_by_j: &[usize],
    combined: &mut [f32],
) {
    let n_aux = aux.len();
    let (jmin, jmax) = range(best_by_j.iter().map(|&c| costs[c].total));
    for (j, hook) in aux.iter().enumerate() {
        let (amin, amax) = range(best_by_j.iter().map(|&c| aux_costs[c * n_aux + j]));
        let lambda = hook.scale() * (jmax - jmin) / ((amax - amin) + AUX_EPSILON);
        for (c, x) in combined.iter_mut().enumerate() {
            *x += lambda * aux_costs[c * n_aux + j];
        }
    }
}

fn range(it: impl Iterator<Item = f32>) -> (f32, f32) {
    it.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    })
}

impl Elites {
    /// Alg. 2 line 22: the `k` best candidates of the ranked population, best first.
    pub(super) fn select(&mut self, pop: &Population, k: usize, seq: usize, n_aux: usize) {
        for (e, &c) in pop.order[..k].iter().enumerate() {
            self.samples[e * seq..(e + 1) * seq]
                .copy_from_slice(&pop.samples[c * seq..(c + 1) * seq]);
            self.costs[e] = pop.costs[c];
            for j in 0..n_aux {
                self.aux[e * n_aux + j] = pop.aux[c * n_aux + j];
            }
        }
        self.n = k;
    }
}

/// The best candidate evaluated in the step so far (its sequence is in
/// [`Workspace::best`]).
#[derive(Debug)]
pub(super) struct Best {
    cost: Option<CandidateCost>,
    /// Its ranking cost; +∞ before the first iteration.
    combined: f32,
}

impl Best {
    /// Nothing evaluated yet.
    pub(super) fn new() -> Self {
        Self {
            cost: None,
            combined: f32::INFINITY,
        }
    }

    /// Takes the best of a ranked population if it beats the best so far. With auxiliary
    /// costs this compares ranking costs of different iterations, whose weights λ differ.
    pub(super) fn track(&mut self, pop: &Population, seq: usize, best: &mut [f32]) {
        let b = pop.order[0];
        if pop.combined[b] < self.combined || self.cost.is_none() {
            self.combined = pop.combined[b];
            self.cost = Some(pop.costs[b]);
            best[..seq].copy_from_slice(&pop.samples[b * seq..(b + 1) * seq]);
        }
    }

    /// Alg. 2 lines 24–25: the reply of a step that completed `iterations` iterations. The
    /// action is the first of the refitted mean or of the best sequence (the mean's when no
    /// iteration completed), clipped to the bounds.
    pub(super) fn output(
        &self,
        s: &Settings,
        executes: Executes,
        ws: &Workspace,
        iterations: u32,
    ) -> PlanOutput {
        let a = s.act_dim;
        let mut action = vec![0.0f32; a];
        if iterations > 0 && executes == Executes::BestSequence {
            action.copy_from_slice(&ws.best[..a]);
        } else {
            action.copy_from_slice(&ws.dist.mean[..a]);
        }
        for (j, x) in action.iter_mut().enumerate() {
            *x = x.clamp(s.low[j], s.high[j]);
        }
        let bc = self.cost.unwrap_or_default();
        PlanOutput {
            action,
            iterations,
            predicted_cost: if iterations > 0 { self.combined } else { 0.0 },
            aleatoric: bc.aleatoric,
            epistemic: bc.epistemic,
        }
    }
}
