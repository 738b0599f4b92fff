//! The steps of one iteration that every variant shares: completing the population
//! (shifted elites, the mean, kept elites), evaluating it (rollout through the model, costs,
//! auxiliary costs), ranking it, selecting the elite set and tracking the best sequence.

use std::sync::Arc;
use std::time::Instant;

use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::super::cost::{
    ActionPrior, AuxInput, AuxiliaryCost, CandidateCost, CostFunction, AUX_EPSILON,
};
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
/// candidate `at`; with a policy (APEX's policy-informed shift, 4.2.2.2) the last action is
/// instead the policy's at the elite's predicted last state. Returns how many were added.
pub(super) fn add_shifted_elites(
    s: &Settings,
    carry: Option<&Carry>,
    rng: &mut ChaCha8Rng,
    dist: &Gaussian,
    pop: &mut Population,
    at: usize,
    prior: Option<(&dyn ActionPrior, Option<&[f32]>)>,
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
        if let Some((p, goal)) = prior {
            let d = s.obs_dim;
            let last = &c.last_states[e * d..(e + 1) * d];
            p.mean_actions(last, 1, goal, &mut dst[seq - a..]);
            for j in 0..a {
                dst[seq - a + j] = dst[seq - a + j].clamp(s.low[j], s.high[j]);
            }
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
        let d = s.obs_dim;
        pop.last[(at + e) * d..(at + e + 1) * d].copy_from_slice(&elites.last[e * d..(e + 1) * d]);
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
    std: &[f32],
) -> Result<bool, PlanError> {
    if !roll_out(step, &pop.samples, pred, m)? {
        return Ok(false);
    }
    cost_candidates(step, pop, pred, m, std);
    last_states(step, pop, pred, m);
    Ok(true)
}

/// The particle mean of each simulated candidate's last predicted state.
fn last_states(step: &Step<'_>, pop: &mut Population, pred: &Predictions, m: usize) {
    let (h, d, p) = (step.s.horizon, step.s.obs_dim, step.particles);
    let traj = p * (h + 1) * d;
    for c in 0..m {
        let dst = &mut pop.last[c * d..(c + 1) * d];
        dst.iter_mut().for_each(|x| *x = 0.0);
        for q in 0..p {
            let st = &pred.states[c * traj + q * (h + 1) * d + h * d..][..d];
            for (x, &v) in dst.iter_mut().zip(st) {
                *x += v / p as f32;
            }
        }
    }
}

/// Rolls the policy through the model from the query's observation (particle means, one
/// step at a time): `out` (`H × A`) gets its action sequence, the warm start of Table C.4.
pub(super) fn policy_sequence(
    step: &Step<'_>,
    prior: &dyn ActionPrior,
    out: &mut [f32],
) -> Result<(), PlanError> {
    let (h, a, d, p) = (
        step.s.horizon,
        step.s.act_dim,
        step.s.obs_dim,
        step.particles,
    );
    let goal = step.input.goal;
    let mut state = step.input.observation.to_vec();
    let mut states = vec![0.0f32; p * 2 * d];
    let mut rewards = vec![0.0f32; p];
    let (mut alea, mut epi) = ([0.0f32], [0.0f32]);
    for t in 0..h {
        let act = &mut out[t * a..(t + 1) * a];
        prior.mean_actions(&state, 1, goal, act);
        for (j, x) in act.iter_mut().enumerate() {
            *x = x.clamp(step.s.low[j], step.s.high[j]);
        }
        if t + 1 == h {
            break;
        }
        let req = RolloutRequest {
            obs: &state,
            actions: act,
            candidates: 1,
            horizon: 1,
            seed: step.rollout_seed ^ (t as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            abort_at: None,
        };
        let mut o = RolloutOutput {
            states: &mut states,
            rewards: step.rewards.then_some(&mut rewards[..]),
            aleatoric: &mut alea,
            epistemic: &mut epi,
        };
        step.model.rollout(&req, &mut o)?;
        for (c, x) in state.iter_mut().enumerate() {
            *x = (0..p).map(|q| states[q * 2 * d + d + c]).sum::<f32>() / p as f32;
        }
    }
    Ok(())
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
fn cost_candidates(
    step: &Step<'_>,
    pop: &mut Population,
    pred: &mut Predictions,
    m: usize,
    std: &[f32],
) {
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
                ax[j] = hook.cost_of(&AuxInput {
                    obs,
                    goal,
                    actions: acts,
                    states: st,
                    particles: p,
                    std: &std[..seq],
                });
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
        lambdas,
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
        add_weighted_auxiliary(
            aux,
            costs,
            aux_costs,
            &order[..k],
            &mut combined[..total],
            lambdas,
        );
        order.sort_unstable_by(|&x, &y| combined[x].total_cmp(&combined[y]).then(x.cmp(&y)));
    }
    k
}

/// Adds `λ_j C_j^aux` to `combined` (one value per candidate), `λ_j = c_j R(J) / (R(C_j^aux)
/// + ε)` with the ranges `R` over the candidates `best_by_j` (the `K` best by J), or the
/// term's fixed weight; the weights go to `lambdas`.
fn add_weighted_auxiliary(
    aux: &[Arc<dyn AuxiliaryCost>],
    costs: &[CandidateCost],
    aux_costs: &[f32],
    best_by_j: &[usize],
    combined: &mut [f32],
    lambdas: &mut [f32],
) {
    let n_aux = aux.len();
    let (jmin, jmax) = range(best_by_j.iter().map(|&c| costs[c].total));
    for (j, hook) in aux.iter().enumerate() {
        let (amin, amax) = range(best_by_j.iter().map(|&c| aux_costs[c * n_aux + j]));
        let lambda = hook
            .fixed_weight()
            .unwrap_or_else(|| hook.scale() * (jmax - jmin) / ((amax - amin) + AUX_EPSILON));
        lambdas[j] = lambda;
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
    pub(super) fn select(
        &mut self,
        pop: &Population,
        k: usize,
        seq: usize,
        n_aux: usize,
        d: usize,
    ) {
        for (e, &c) in pop.order[..k].iter().enumerate() {
            self.samples[e * seq..(e + 1) * seq]
                .copy_from_slice(&pop.samples[c * seq..(c + 1) * seq]);
            self.costs[e] = pop.costs[c];
            for j in 0..n_aux {
                self.aux[e * n_aux + j] = pop.aux[c * n_aux + j];
            }
            self.last[e * d..(e + 1) * d].copy_from_slice(&pop.last[c * d..(c + 1) * d]);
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
    /// costs both are compared under this iteration's weights λ (the best so far is
    /// re-weighted with them from its stored J and auxiliary costs), since λ is recomputed
    /// every iteration; `best_aux` holds the best's auxiliary costs.
    pub(super) fn track(
        &mut self,
        pop: &Population,
        seq: usize,
        n_aux: usize,
        best: &mut [f32],
        best_aux: &mut [f32],
    ) {
        let b = pop.order[0];
        let so_far = self.cost.map(|c| {
            c.total
                + (0..n_aux)
                    .map(|j| pop.lambdas[j] * best_aux[j])
                    .sum::<f32>()
        });
        match so_far {
            Some(v) if pop.combined[b] >= v => self.combined = v,
            _ => {
                self.combined = pop.combined[b];
                self.cost = Some(pop.costs[b]);
                best[..seq].copy_from_slice(&pop.samples[b * seq..(b + 1) * seq]);
                best_aux[..n_aux].copy_from_slice(&pop.aux[b * n_aux..(b + 1) * n_aux]);
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The best-so-far is compared under the current iteration's λ: a candidate that won
    /// under a small λ with a large auxiliary cost loses to one that is better under the
    /// new λ, though its old combined cost was lower.
    #[test]
    fn best_so_far_is_compared_under_one_lambda() {
        let seq = 1;
        let cand = |total: f32| CandidateCost {
            total,
            ..Default::default()
        };
        let mut pop = Population {
            samples: vec![0.1, 0.2],
            costs: vec![cand(1.0), cand(2.0)],
            aux: vec![10.0, 0.0],
            combined: vec![0.0; 2],
            order: vec![0, 1],
            last: vec![],
            lambdas: vec![0.01],
            weights: vec![],
        };
        let (mut best_seq, mut best_aux) = (vec![0.0], vec![0.0]);
        let mut best = Best::new();
        // Iteration 1, λ = 0.01: candidate 0 (J 1 + 0.1) is best.
        pop.combined = vec![1.0 + 0.01 * 10.0, 2.0];
        pop.order = vec![0, 1];
        best.track(&pop, seq, 1, &mut best_seq, &mut best_aux);
        assert_eq!(best_seq, [0.1]);
        // Iteration 2, λ = 1: candidate 1 (J 2 + 0) beats candidate 0 re-weighted (1 + 10),
        // though candidate 0's old combined cost 1.1 is lower than 2.
        pop.lambdas = vec![1.0];
        pop.samples = vec![0.3, 0.2];
        pop.costs = vec![cand(5.0), cand(2.0)];
        pop.aux = vec![0.0, 0.0];
        pop.combined = vec![5.0, 2.0];
        pop.order = vec![1, 0];
        best.track(&pop, seq, 1, &mut best_seq, &mut best_aux);
        assert_eq!(best_seq, [0.2]);
        assert_eq!(best.combined, 2.0);
    }
}
