//! Batched multi-step rollouts for planning: TS1, TSinf, expectation and the PETSUS mean
//! path with the aleatoric / epistemic uncertainties of thesis eq. 5.13–5.16.

use std::ops::ControlFlow;

use foresight_proto::Propagation;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::ensemble::Ensemble;
use super::kernel::{counter_normal, fill_normals, ln_in_place, run_batched, BatchWorkspace};
use super::ModelError;

/// `0.5·ln(2πe)`: entropy of a unit Gaussian, per dimension.
const HALF_LN_2PI_E: f32 = 1.418_938_5;
/// Variance floor of the entropy form of the epistemic uncertainty.
pub const ENTROPY_VAR_FLOOR: f32 = 1e-8;

/// A batch of candidate action sequences to roll out from one start observation.
#[derive(Debug, Clone, Copy)]
pub struct RolloutRequest<'a> {
    /// Start observation, `obs_dim`.
    pub start_obs: &'a [f32],
    /// Actions, `n_seq × horizon × act_dim`, row-major (sequences back to back).
    pub actions: &'a [f32],
    /// Number of candidate sequences.
    pub n_seq: usize,
    /// Steps per sequence.
    pub horizon: usize,
    /// Particles per sequence `P` (≥ 1).
    pub particles: usize,
    /// How particles move through the members.
    pub propagation: Propagation,
    /// Also run the PETSUS mean path and report [`StepUncertainty`] per step.
    pub uncertainty: bool,
    /// Seed of member assignment and sampling noise; equal seeds give equal rollouts.
    pub seed: u64,
}

/// Uncertainties of one planning step, one value per sequence, computed on the PETSUS
/// mean path (member `k` propagates its own mean `μᵏ`, members in fixed order) and summed
/// over the observation dimensions (the reward is excluded). Variances are population
/// variances over the `E` members.
#[derive(Debug, Clone, Copy)]
pub struct StepUncertainty<'a> {
    /// 𝔄_h, eq. 5.15: `Σ_d (1/E) Σ_k Σᵏ_d`.
    pub aleatoric_var: &'a [f32],
    /// 𝔈_h, eq. 5.16: `Σ_d Var_k[μᵏ_d] + Var_k[Σᵏ_d]`.
    pub epistemic_var: &'a [f32],
    /// 𝔄_h, eq. 5.13: mean over members of the differential entropy of `N(μᵏ, Σᵏ)`,
    /// `(1/E) Σ_k Σ_d ½ ln(2πe Σᵏ_d)`.
    pub aleatoric_entropy: &'a [f32],
    /// 𝔈_h, eq. 5.14: entropy of the members' Gaussian parameters, as the entropy of a
    /// diagonal Gaussian fitted to them:
    /// `Σ_d ½ ln(2πe (Var_k[μᵏ_d] + ε)) + ½ ln(2πe (Var_k[Σᵏ_d] + ε))`, ε =
    /// [`ENTROPY_VAR_FLOOR`].
    pub epistemic_entropy: &'a [f32],
    /// Mean-path states after the step, `n_seq × E × obs_dim`.
    pub mean_path: &'a [f32],
    /// Their predicted variances `Σᵏ`, `n_seq × E × target_dim` (the observation
    /// dimensions, then the reward's if the ensemble has a reward head).
    pub mean_path_var: &'a [f32],
}

/// What the rollout hands to the callback after each step `h`. Particle `j` of sequence
/// `s` is row `s·P + j` of `states` / `next_states`.
#[derive(Debug, Clone, Copy)]
pub struct RolloutStep<'a> {
    /// Step index, `0..horizon`.
    pub h: usize,
    /// Sequences.
    pub n_seq: usize,
    /// Particles per sequence.
    pub particles: usize,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Particle states before the step, `n_seq × P × obs_dim` (the start observation,
    /// repeated, for `h = 0`).
    pub states: &'a [f32],
    /// Particle states after applying action `h`, `n_seq × P × obs_dim`.
    pub next_states: &'a [f32],
    /// Predicted rewards of the step, `n_seq × P`, if the ensemble has a reward head
    /// (sampled like the states).
    pub reward: Option<&'a [f32]>,
    /// Mean-path uncertainties, if requested.
    pub uncertainty: Option<StepUncertainty<'a>>,
}

/// Reusable rollout buffers: create one per planning thread and pass it to every
/// [`Ensemble::rollout`]. Grows to the largest request seen, then never allocates again.
#[derive(Debug, Clone, Default)]
pub struct RolloutWorkspace {
    batch: BatchWorkspace,
    cur: Vec<f32>,
    next: Vec<f32>,
    reward: Vec<f32>,
    mean_cur: Vec<f32>,
    mean_next: Vec<f32>,
    mean_var: Vec<f32>,
    mean_reward: Vec<f32>,
    rows: Vec<u32>,
    counts: Vec<usize>,
    perm: Vec<u32>,
    unc: Vec<f32>,
    ln_var: Vec<f32>,
    ent: Vec<f32>,
    cap: usize,
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// A rollout buffer that the parallel tasks of one step write row by row: each particle
/// and each mean-path (sequence, member) row is evaluated exactly once per step, so the
/// rows written are pairwise disjoint.
#[derive(Clone, Copy)]
struct RowsOut {
    ptr: *mut f32,
    len: usize,
}
// SAFETY: only used inside one step's `run_batched`, whose tasks write disjoint rows.
unsafe impl Send for RowsOut {}
// SAFETY: as above.
unsafe impl Sync for RowsOut {}

impl RowsOut {
    fn new(v: &mut [f32]) -> Self {
        Self {
            ptr: v.as_mut_ptr(),
            len: v.len(),
        }
    }

    /// Row `i` of width `w`.
    ///
    /// # Safety
    /// No other live slice may overlap the row (bounds are checked).
    #[allow(clippy::mut_from_ref)]
    unsafe fn row(&self, i: usize, w: usize) -> &mut [f32] {
        assert!((i + 1) * w <= self.len);
        std::slice::from_raw_parts_mut(self.ptr.add(i * w), w)
    }
}

/// SplitMix64 finaliser, to derive independent stream seeds.
#[inline]
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Ensemble {
    /// Rolls out `n_seq` action sequences with `P` particles each and calls `on_step` once
    /// per step with the particle states before and after it (and, if requested, the
    /// mean-path uncertainties), so that a planner can accumulate costs without storing
    /// the whole trajectory tensor.
    ///
    /// Propagation (thesis 5.2.3):
    /// - [`Propagation::Ts1`]: at every step each sequence's particles are randomly
    ///   permuted and dealt to the members (particle `j` goes to member `π(j) mod E`), then
    ///   each particle samples `s' = s + μᵏ + √Σᵏ·ε`.
    /// - [`Propagation::TsInf`]: particle `j` stays with member `j mod E`; sampled likewise.
    /// - [`Propagation::Expectation`]: particle `j` follows the mean path of member
    ///   `j mod E` (no sampling).
    ///
    /// All per-step work is batched into one parallel ensemble evaluation (particles and
    /// mean-path rows together): input normalisation, the network, decoding, sampling and
    /// the residual add run inside the parallel tasks, one pass over each row. Sampling
    /// noise is counter-based ([`counter_normal`] keyed by seed, step and particle), so it
    /// does not depend on how rows are split into tasks. Does not allocate once `ws` has
    /// grown to the request.
    pub fn rollout<F>(
        &self,
        req: &RolloutRequest<'_>,
        ws: &mut RolloutWorkspace,
        mut on_step: F,
    ) -> Result<(), ModelError>
    where
        F: FnMut(&RolloutStep<'_>),
    {
        self.rollout_until(req, ws, |st| {
            on_step(st);
            ControlFlow::Continue(())
        })
        .map(|_| ())
    }

    /// [`Ensemble::rollout`] with an early stop: when `on_step` returns
    /// [`ControlFlow::Break`] after step `h`, the remaining steps are skipped (e.g. because a
    /// deadline passed). Returns `Ok(true)` if all `horizon` steps ran, `Ok(false)` if the
    /// callback stopped it.
    pub fn rollout_until<F>(
        &self,
        req: &RolloutRequest<'_>,
        ws: &mut RolloutWorkspace,
        mut on_step: F,
    ) -> Result<bool, ModelError>
    where
        F: FnMut(&RolloutStep<'_>) -> ControlFlow<()>,
    {
        let (od, ad, dim, e) = (
            self.obs_dim,
            self.act_dim,
            self.target_dim(),
            self.members(),
        );
        let (ns, hz, p) = (req.n_seq, req.horizon, req.particles);
        if req.start_obs.len() != od {
            return Err(ModelError::Shape(format!(
                "start_obs has {} values, want {od}",
                req.start_obs.len()
            )));
        }
        if req.actions.len() != ns * hz * ad {
            return Err(ModelError::Shape(format!(
                "actions has {} values, want n_seq {ns} × horizon {hz} × act_dim {ad}",
                req.actions.len()
            )));
        }
        if p == 0 {
            return Err(ModelError::Shape("particles must be at least 1".into()));
        }
        if ns == 0 || hz == 0 {
            return Ok(true);
        }
        let expectation = req.propagation == Propagation::Expectation;
        let sample = !expectation;
        let mean_path = req.uncertainty || expectation;
        let n = ns * p;

        // Sizes and buffers.
        let per_seq = if sample { p.div_ceil(e) } else { 0 };
        let cap = ns * per_seq + if mean_path { ns } else { 0 };
        ws.batch.reserve(&self.members, cap);
        // The weights packed for the inference kernel, once per model snapshot.
        let packed = self.packed();
        let cap = ws.batch.capacity();
        if ws.rows.len() < e * cap {
            ws.rows.resize(e * cap, 0);
        }
        ws.cap = cap;
        ws.counts.clear();
        ws.counts.resize(e, 0);
        if ws.perm.len() < p {
            ws.perm.resize(p, 0);
        }
        grow(&mut ws.cur, n * od);
        grow(&mut ws.next, n * od);
        grow(&mut ws.reward, n);
        grow(&mut ws.mean_cur, ns * e * od);
        grow(&mut ws.mean_next, ns * e * od);
        grow(&mut ws.mean_var, ns * e * dim);
        grow(&mut ws.mean_reward, ns * e);
        grow(&mut ws.unc, 4 * ns);
        if req.uncertainty {
            grow(&mut ws.ln_var, ns * e * dim);
            grow(&mut ws.ent, 2 * ns * od);
        }
        for i in 0..n {
            ws.cur[i * od..(i + 1) * od].copy_from_slice(req.start_obs);
        }
        for i in 0..ns * e {
            ws.mean_cur[i * od..(i + 1) * od].copy_from_slice(req.start_obs);
        }

        let dec = self.decoder();
        let ind = od + ad;
        let has_reward = self.predicts_reward();
        for h in 0..hz {
            // 1. Deal particles (and mean-path rows) to members.
            let RolloutWorkspace {
                batch,
                cur,
                next,
                reward,
                mean_cur,
                mean_next,
                mean_var,
                mean_reward,
                rows,
                counts,
                perm,
                unc,
                ln_var,
                ent,
                ..
            } = &mut *ws;
            counts.iter_mut().for_each(|c| *c = 0);
            if sample {
                let mut rng = ChaCha8Rng::seed_from_u64(mix(req.seed ^ mix(h as u64)));
                let perm = &mut perm[..p];
                for s in 0..ns {
                    if req.propagation == Propagation::Ts1 {
                        for (j, v) in perm.iter_mut().enumerate() {
                            *v = j as u32;
                        }
                        for j in (1..p).rev() {
                            let i = rng.random_range(0..=j);
                            perm.swap(i, j);
                        }
                    }
                    for (j, &pj) in perm.iter().enumerate() {
                        let slot = if req.propagation == Propagation::Ts1 {
                            pj as usize
                        } else {
                            j
                        };
                        let k = slot % e;
                        rows[k * cap + counts[k]] = (s * p + j) as u32;
                        counts[k] += 1;
                    }
                }
            }
            if mean_path {
                for k in 0..e {
                    for s in 0..ns {
                        rows[k * cap + counts[k]] = (n + s) as u32;
                        counts[k] += 1;
                    }
                }
            }

            // 2. One parallel ensemble evaluation; sampling inside the tasks.
            let step_key = mix(req.seed ^ mix(0x6e6f_6973_6500_0000 ^ h as u64));
            let (rows_r, cur_r, mean_cur_r) = (&*rows, &*cur, &*mean_cur);
            let state_of = |k: usize, idx: usize| -> (&[f32], usize) {
                if idx < n {
                    (&cur_r[idx * od..(idx + 1) * od], idx / p)
                } else {
                    let s = idx - n;
                    (&mean_cur_r[(s * e + k) * od..(s * e + k + 1) * od], s)
                }
            };
            // Every task writes its rows straight into particle order (no serial scatter).
            let (next_w, reward_w) = (
                RowsOut::new(&mut next[..n * od]),
                RowsOut::new(&mut reward[..n]),
            );
            let (mnext_w, mvar_w, mreward_w) = (
                RowsOut::new(&mut mean_next[..ns * e * od]),
                RowsOut::new(&mut mean_var[..ns * e * dim]),
                RowsOut::new(&mut mean_reward[..ns * e]),
            );
            let scatter = |k: usize, r0: usize, o: &[f32]| {
                for (j, row) in o.chunks_exact(2 * dim).enumerate() {
                    let idx = rows_r[k * cap + r0 + j] as usize;
                    // SAFETY: `idx` (a particle) or `m` (a mean-path row) is evaluated by
                    // exactly one task at this step; `RowsOut` checks the bounds.
                    unsafe {
                        if idx < n {
                            next_w.row(idx, od).copy_from_slice(&row[..od]);
                            if has_reward {
                                reward_w.row(idx, 1)[0] = row[od];
                            }
                        } else {
                            let m = (idx - n) * e + k;
                            mnext_w.row(m, od).copy_from_slice(&row[..od]);
                            mvar_w.row(m, dim).copy_from_slice(&row[dim..]);
                            if has_reward {
                                mreward_w.row(m, 1)[0] = row[od];
                            }
                        }
                    }
                }
            };
            run_batched(
                &self.members,
                packed,
                &counts[..],
                batch,
                |k, r0, inp| {
                    for (j, row) in inp.chunks_exact_mut(ind).enumerate() {
                        let idx = rows_r[k * cap + r0 + j] as usize;
                        let (st, s) = state_of(k, idx);
                        let a = &req.actions[(s * hz + h) * ad..(s * hz + h + 1) * ad];
                        self.normalize_input(st, a, row);
                    }
                },
                |k, r0, o| {
                    dec.decode_rows(o);
                    let rows_of = |j: usize| rows_r[k * cap + r0 + j] as usize;
                    if !sample {
                        for (j, row) in o.chunks_exact_mut(2 * dim).enumerate() {
                            let (st, _) = state_of(k, rows_of(j));
                            for d in 0..od {
                                row[d] += st[d];
                            }
                        }
                        scatter(k, r0, o);
                        return;
                    }
                    // Noise of the particle rows of a block, generated in one vectorised
                    // pass, then `s' = s + μ + √Σ·ε` row by row.
                    const NB: usize = 1024;
                    let per = (NB / dim.max(1)).max(1);
                    let mut keys = [0u64; NB];
                    let mut z = [0.0f32; NB];
                    for (b, block) in o.chunks_mut(per * 2 * dim).enumerate() {
                        let j0 = b * per;
                        let nrows = block.len() / (2 * dim);
                        let mut np = 0;
                        for j in 0..nrows {
                            let idx = rows_of(j0 + j);
                            if idx < n {
                                keys[np] = mix(step_key ^ idx as u64);
                                np += 1;
                            }
                        }
                        let vectorised = np * dim <= NB;
                        if vectorised {
                            fill_normals(&keys[..np], dim, &mut z[..np * dim]);
                        }
                        let mut q = 0;
                        for (j, row) in block.chunks_exact_mut(2 * dim).enumerate() {
                            let idx = rows_of(j0 + j);
                            let (st, _) = state_of(k, idx);
                            if idx < n {
                                for d in 0..dim {
                                    let eps = if vectorised {
                                        z[q * dim + d]
                                    } else {
                                        counter_normal(keys[q], d as u32)
                                    };
                                    let base = if d < od { st[d] } else { 0.0 };
                                    row[d] = base + row[d] + row[dim + d].sqrt() * eps;
                                }
                                q += 1;
                            } else {
                                for d in 0..od {
                                    row[d] += st[d];
                                }
                            }
                        }
                    }
                    scatter(k, r0, o);
                },
            );

            // 3. Particles following a mean path (expectation) copy it.
            if expectation {
                for s in 0..ns {
                    for j in 0..p {
                        let (i, m) = (s * p + j, s * e + j % e);
                        next[i * od..(i + 1) * od]
                            .copy_from_slice(&mean_next[m * od..(m + 1) * od]);
                        if has_reward {
                            reward[i] = mean_reward[m];
                        }
                    }
                }
            }

            // 4. Uncertainties of the mean path.
            if req.uncertainty {
                let ef = e as f32;
                // Logarithms in two flat vectorised passes instead of scalar `ln` calls.
                let ln_var = &mut ln_var[..ns * e * dim];
                ln_var.copy_from_slice(&mean_var[..ns * e * dim]);
                ln_in_place(ln_var);
                let ent = &mut ent[..2 * ns * od];
                let (ale_v, rest) = unc[..4 * ns].split_at_mut(ns);
                let (epi_v, rest) = rest.split_at_mut(ns);
                let (ale_h, epi_h) = rest.split_at_mut(ns);
                for s in 0..ns {
                    let (mut av, mut ev, mut ah) = (0.0f32, 0.0f32, 0.0f32);
                    for d in 0..od {
                        let (mut m1, mut v1, mut v2, mut lv) = (0.0f32, 0.0, 0.0, 0.0);
                        for k in 0..e {
                            let mu = mean_next[(s * e + k) * od + d];
                            let var = mean_var[(s * e + k) * dim + d];
                            m1 += mu;
                            v1 += var;
                            v2 += var * var;
                            lv += ln_var[(s * e + k) * dim + d];
                        }
                        let (m1, v1) = (m1 / ef, v1 / ef);
                        // Two-pass variance of the means for accuracy at large offsets.
                        let mut vm = 0.0f32;
                        for k in 0..e {
                            let mu = mean_next[(s * e + k) * od + d] - m1;
                            vm += mu * mu;
                        }
                        let vm = vm / ef;
                        let vv = (v2 / ef - v1 * v1).max(0.0);
                        av += v1;
                        ev += vm + vv;
                        ah += HALF_LN_2PI_E + 0.5 * lv / ef;
                        ent[2 * (s * od + d)] = vm + ENTROPY_VAR_FLOOR;
                        ent[2 * (s * od + d) + 1] = vv + ENTROPY_VAR_FLOOR;
                    }
                    ale_v[s] = av;
                    epi_v[s] = ev;
                    ale_h[s] = ah;
                }
                ln_in_place(ent);
                for (s, eh) in epi_h.iter_mut().enumerate() {
                    let lns = &ent[2 * s * od..2 * (s + 1) * od];
                    *eh = od as f32 * 2.0 * HALF_LN_2PI_E + 0.5 * lns.iter().sum::<f32>();
                }
            }

            // 5. Report and advance.
            let unc_view = req.uncertainty.then(|| StepUncertainty {
                aleatoric_var: &unc[..ns],
                epistemic_var: &unc[ns..2 * ns],
                aleatoric_entropy: &unc[2 * ns..3 * ns],
                epistemic_entropy: &unc[3 * ns..4 * ns],
                mean_path: &mean_next[..ns * e * od],
                mean_path_var: &mean_var[..ns * e * dim],
            });
            let step = RolloutStep {
                h,
                n_seq: ns,
                particles: p,
                obs_dim: od,
                states: &cur[..n * od],
                next_states: &next[..n * od],
                reward: has_reward.then(|| &reward[..n]),
                uncertainty: unc_view,
            };
            let flow = on_step(&step);
            std::mem::swap(cur, next);
            std::mem::swap(mean_cur, mean_next);
            if flow.is_break() {
                return Ok(h + 1 == hz);
            }
        }
        Ok(true)
    }

    /// [`Ensemble::rollout`] that stores everything (for tests and diagnostics):
    /// allocates.
    pub fn rollout_collect(&self, req: &RolloutRequest<'_>) -> Result<Trajectories, ModelError> {
        let mut ws = RolloutWorkspace::default();
        let mut t = Trajectories::default();
        self.rollout(req, &mut ws, |st| {
            t.states.extend_from_slice(st.next_states);
            if let Some(r) = st.reward {
                t.reward.extend_from_slice(r);
            }
            if let Some(u) = st.uncertainty {
                t.aleatoric_var.extend_from_slice(u.aleatoric_var);
                t.epistemic_var.extend_from_slice(u.epistemic_var);
                t.aleatoric_entropy.extend_from_slice(u.aleatoric_entropy);
                t.epistemic_entropy.extend_from_slice(u.epistemic_entropy);
                t.mean_path.extend_from_slice(u.mean_path);
            }
        })?;
        Ok(t)
    }
}

/// Everything a rollout produced, step-major. Empty vectors for what was not computed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectories {
    /// `[horizon, n_seq, P, obs_dim]` particle states after each step.
    pub states: Vec<f32>,
    /// `[horizon, n_seq, P]` predicted rewards.
    pub reward: Vec<f32>,
    /// `[horizon, n_seq]` eq. 5.15.
    pub aleatoric_var: Vec<f32>,
    /// `[horizon, n_seq]` eq. 5.16.
    pub epistemic_var: Vec<f32>,
    /// `[horizon, n_seq]` eq. 5.13.
    pub aleatoric_entropy: Vec<f32>,
    /// `[horizon, n_seq]` eq. 5.14.
    pub epistemic_entropy: Vec<f32>,
    /// `[horizon, n_seq, E, obs_dim]` mean-path states.
    pub mean_path: Vec<f32>,
}
