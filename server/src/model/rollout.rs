//! Batched multi-step rollouts for planning: TS1, TSinf, expectation and the PETSUS mean
//! path with the aleatoric / epistemic uncertainties of thesis eq. 5.13–5.16.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use foresight_proto::Propagation;
use rayon::prelude::*;

use super::ensemble::Ensemble;
use super::kernel::dispatch::simd_dispatch;
use super::kernel::{counter_normal, fill_normals, ln_in_place, run_members, BatchWorkspace};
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
    /// 𝔄_h at the sampled particles (eq. 5.13 in variance form): `(1/P) Σ_j Σ_d
    /// Σ^{k(j)}_d(ŝ_j)`, the variance predicted by particle `j`'s member at the particle's
    /// own state (with expectation propagation the particles are mean paths, so it equals
    /// `aleatoric_var` when `P` is a multiple of `E`).
    pub aleatoric_particles: &'a [f32],
    /// Mean-path states after the step, `n_seq × E × obs_dim`.
    pub mean_path: &'a [f32],
    /// Their predicted variances `Σᵏ`, `n_seq × E × target_dim` (the observation
    /// dimensions, then the reward's if the ensemble has a reward head).
    pub mean_path_var: &'a [f32],
}

/// What the rollout hands to the callback after each step `h`, for the `n_seq`
/// consecutive sequences `seq0..seq0 + n_seq` (one rollout task's share in
/// [`Ensemble::rollout_until`], all sequences in [`Ensemble::rollout`]). Particle `j` of
/// sequence `seq0 + s` is row `s·P + j` of `states` / `next_states`; per-sequence values
/// are indexed by `s`.
#[derive(Debug, Clone, Copy)]
pub struct RolloutStep<'a> {
    /// Step index, `0..horizon`.
    pub h: usize,
    /// First sequence reported.
    pub seq0: usize,
    /// Sequences reported.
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

/// Reusable rollout buffers: create one per planning thread (or pool them) and pass it to
/// every [`Ensemble::rollout`] / [`Ensemble::rollout_until`]. Holds one set of buffers per
/// rollout task; grows to the largest request seen, then never allocates again.
#[derive(Debug, Clone, Default)]
pub struct RolloutWorkspace {
    tasks: Vec<TaskWorkspace>,
    /// One per rollout worker (index as `tasks`): how idle workers take over part of its
    /// sequences.
    handoff: Vec<Handoff>,
    replay: Replay,
}

/// Work sharing between rollout workers. A worker asks the worker with the most work left
/// for part of its sequences when it starts its own last step (so that the answer tends
/// to be there when it finishes) or, without an answer pending, once it has finished; that
/// worker answers at its next step boundary (or when it finishes) by handing over the
/// upper part of its sequences with their current particle and mean-path states, sized so
/// that both finish together, and both go on from the same step. Every result is keyed by
/// global sequence and particle indices, so who runs a sequence changes nothing, and each
/// (step, sequence) is still computed and reported once, in step order per sequence.
#[derive(Default)]
struct Handoff {
    /// Sequences × steps the worker could still hand over at its next step boundary (0
    /// before it starts, in its last step and once it has finished).
    remaining: AtomicUsize,
    /// Another worker waits for an answer in `gift` (set and cleared under its lock).
    asked: AtomicBool,
    /// The answer to the last request is in `gift`.
    answered: AtomicBool,
    gift: Mutex<Gift>,
}

/// What a worker hands over: sequences `s0..s1` from step `h0` on, with `state` holding
/// their particle rows then their mean-path rows (`(s1 − s0)·(P + E)·obs_dim` values);
/// `s0 == s1` is a refusal. `alive` is whether the worker runs a task (may be asked);
/// `waiter` is the asking thread, woken with the answer, from the request until it has
/// read the answer (no other request is taken meanwhile, so that an answer is never
/// overwritten before it is read); `work` the sequences × steps that thread still had to
/// run when it asked.
#[derive(Default)]
struct Gift {
    alive: bool,
    work: usize,
    s0: usize,
    s1: usize,
    h0: usize,
    state: Vec<f32>,
    /// The asking worker's thread, unparked with the answer; `None` once it has read it.
    waiter: Option<std::thread::Thread>,
}

impl Handoff {
    /// A fresh slot, keeping the gift's buffer: a rollout that unwound (a panicking
    /// callback) may have left a request pending or an answer unread, which would make
    /// the slot refuse every later request.
    fn reset(&mut self) {
        *self.remaining.get_mut() = 0;
        *self.asked.get_mut() = false;
        *self.answered.get_mut() = false;
        self.gift.clear_poison();
        let g = self
            .gift
            .get_mut()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        (g.alive, g.waiter) = (false, None);
    }
}

impl Clone for Handoff {
    /// Fresh slots (the state of a finished rollout is not worth copying).
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for Handoff {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Handoff")
            .field("remaining", &self.remaining.load(Ordering::Relaxed))
            .finish()
    }
}

/// The buffers of one rollout task (its sequences, for the whole horizon).
#[derive(Debug, Clone, Default)]
struct TaskWorkspace {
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
    /// Per particle row: the predicted variance summed over the observation coordinates.
    part_var: Vec<f32>,
    /// Scratch of [`mean_path_uncertainty`]: five sums over the members per coordinate.
    mp_sums: Vec<f32>,
    /// The longest step this task's worker has run in the current rollout (bounds its
    /// wait for a handoff's answer, [`handoff_wait`]).
    longest_step: std::time::Duration,
}

/// Per-sequence uncertainty values of a step, in this order in `unc`: 𝔄 var (mean path),
/// 𝔈 var, 𝔄 entropy, 𝔈 entropy, 𝔄 var at the particles.
const UNC_SLOTS: usize = 5;

/// Whole-horizon buffers of [`Ensemble::rollout`], which reports all sequences per step.
#[derive(Debug, Clone, Default)]
struct Replay {
    states: Vec<f32>,
    reward: Vec<f32>,
    unc: Vec<f32>,
    mean: Vec<f32>,
    mean_var: Vec<f32>,
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// A buffer that concurrent tasks write in pairwise disjoint ranges (each task owns a
/// set of sequences, and every range written belongs to one sequence set). It holds the
/// buffer's mutable borrow for `'a`, so the buffer outlives every use.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut<'a> {
    ptr: *mut f32,
    len: usize,
    _borrow: std::marker::PhantomData<&'a mut [f32]>,
}
// SAFETY: only handed to tasks that write pairwise disjoint ranges (see `range`).
unsafe impl Send for SharedOut<'_> {}
// SAFETY: as above.
unsafe impl Sync for SharedOut<'_> {}

impl<'a> SharedOut<'a> {
    /// Wraps `v` for the duration of its borrow.
    pub(crate) fn new(v: &'a mut [f32]) -> Self {
        Self {
            ptr: v.as_mut_ptr(),
            len: v.len(),
            _borrow: std::marker::PhantomData,
        }
    }

    /// Values `start..start + n`.
    ///
    /// # Safety
    /// No other live slice from this buffer may overlap the range (bounds are checked).
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn range(&self, start: usize, n: usize) -> &mut [f32] {
        assert!(start + n <= self.len);
        std::slice::from_raw_parts_mut(self.ptr.add(start), n)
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

/// Domain tag of the TS1 shuffle keys.
const PERM_TAG: u64 = 0x7065_726d_0000_0000;
/// Domain tag of the sampling noise keys.
const NOISE_TAG: u64 = 0x6e6f_6973_6500_0000;

/// Fewest sequences per rollout task (below it a task is not worth a rayon job).
const MIN_SEQ_PER_TASK: usize = 4;
/// Rollout tasks per thread. One: the largest row segments per member and kernel call
/// (full row vectors) and no scheduling overhead; measured faster on the 2-core VM than
/// two per thread. A thread that finishes first takes over part of another's remaining
/// sequences instead ([`Handoff`]).
const ROLLOUT_TASKS_PER_THREAD: usize = 1;
/// Fewest steps left for a handoff to be worth its copy and the smaller calls after it:
/// one, as a worker that idles for a step costs more than a step of smaller calls.
const MIN_STEPS_TO_HAND_OFF: usize = 1;

/// Whether a task with `ns` sequences and `left` steps to run hands part of them over
/// when asked (and so advertises its work as worth asking for).
fn worth_handing_off(ns: usize, left: usize) -> bool {
    ns >= 2 * MIN_SEQ_PER_TASK && left >= MIN_STEPS_TO_HAND_OFF
}

/// Number of rollout tasks for `n_seq` sequences on `threads` threads: up to
/// [`ROLLOUT_TASKS_PER_THREAD`] per thread, a multiple of the thread count when there is
/// more than one per thread, each with at least [`MIN_SEQ_PER_TASK`] sequences when
/// possible. The split changes no result (sequences are independent, and every random
/// draw is keyed by global sequence / particle indices).
fn rollout_task_count(n_seq: usize, threads: usize) -> usize {
    let threads = threads.max(1);
    let tasks = (threads * ROLLOUT_TASKS_PER_THREAD)
        .min(n_seq / MIN_SEQ_PER_TASK)
        .max(1);
    if tasks > threads {
        tasks / threads * threads
    } else {
        tasks
    }
}

/// Sequences per unit of the split between rollout tasks (and of a handoff): the fewest
/// whose rows fill whole 8-lane vectors in every member's call, when every member gets the
/// same number of rows per sequence and step (`P/E` sampled particles when `E` divides
/// `P`, plus one mean-path row). A call's last partial vector costs a whole one, so at
/// small budgets (two tasks of 17 sequences at 5 particles: 34 rows per member) splitting
/// on this grain leaves one such vector where there were two. 1 when the counts vary.
fn seq_grain(req: &RolloutRequest<'_>, members: usize) -> usize {
    let mean = usize::from(runs_mean_path(req));
    let particles = match req.propagation {
        Propagation::Expectation => 0,
        _ if req.particles.is_multiple_of(members) => req.particles / members,
        _ => return 1,
    };
    match particles + mean {
        0 => 1,
        r => 8 / gcd(8, r),
    }
}

/// Whether the request runs the PETSUS mean path: for its uncertainties, or as the
/// particles' paths under expectation propagation.
fn runs_mean_path(req: &RolloutRequest<'_>) -> bool {
    req.uncertainty || req.propagation == Propagation::Expectation
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// The first sequence of task `t` of `tasks` over `ns` sequences: the even split rounded
/// to a multiple of `grain` when every task has at least two grains (so that rounding
/// keeps the tasks apart), else the even split; `ns` for `t = tasks`.
fn task_start(ns: usize, t: usize, tasks: usize, grain: usize) -> usize {
    let even = ns * t / tasks;
    if t == 0 || t >= tasks || ns / tasks < 2 * grain {
        even
    } else {
        (even + grain / 2) / grain * grain
    }
}

/// What every rollout task shares.
struct TaskCtx<'a> {
    req: &'a RolloutRequest<'a>,
    packed: Option<&'a super::kernel::PackedNets>,
    stop: &'a AtomicBool,
    /// One per worker.
    slots: &'a [Handoff],
    /// [`seq_grain`] of the request.
    grain: usize,
}

/// How long a worker waits (parked) for an answer to its request for sequences before it
/// stops helping, beyond twice the longest step it has run itself in this rollout
/// ([`handoff_wait`]). A worker answers at its next step boundary, about one step of
/// comparable work away, so this is only reached when the asked worker cannot run (a
/// preempted thread, or a callback that blocks).
const HANDOFF_WAIT: std::time::Duration = std::time::Duration::from_millis(50);

/// How long a worker waits for an answer when its own longest step took `longest`:
/// [`HANDOFF_WAIT`] plus twice that, so that steps longer than `HANDOFF_WAIT` (large
/// models or batches) do not make it give up before the asked worker's next boundary.
fn handoff_wait(longest: std::time::Duration) -> std::time::Duration {
    HANDOFF_WAIT + 2 * longest
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// How many of a task's `ns` sequences, with `left` steps to go from this boundary, it
/// hands to a worker that asked with `work` sequences × steps of its own still to run: half
/// the sequences less what makes up for the asker's work (half of what it had when it
/// asked, on average what is left of it now), spread over the steps to go, so that both
/// finish together; on the split's grain ([`seq_grain`]) where that leaves at least
/// `MIN_SEQ_PER_TASK`. 0 (a refusal) when fewer than `2 · MIN_SEQ_PER_TASK` sequences or
/// [`MIN_STEPS_TO_HAND_OFF`] steps are left ([`worth_handing_off`]) or the share would be
/// below `MIN_SEQ_PER_TASK`.
fn handoff_share(ns: usize, left: usize, work: usize, grain: usize) -> usize {
    if !worth_handing_off(ns, left) {
        return 0;
    }
    // Both finish together when (ns − give)·left = give·left + work / 2.
    let share = (ns * left).saturating_sub(work / 2) / (2 * left);
    let on_grain = share / grain * grain;
    if on_grain >= MIN_SEQ_PER_TASK {
        on_grain
    } else if share >= MIN_SEQ_PER_TASK {
        share
    } else {
        0
    }
}

/// Answers a pending request on `slot` at the start of step `h`: hands over the upper
/// [`handoff_share`] of the task's sequences with their current states, or refuses.
fn hand_off(slot: &Handoff, sh: &mut TaskShape, ws: &TaskWorkspace, h: usize, grain: usize) {
    let mut g = lock(&slot.gift);
    if !slot.asked.load(Ordering::Relaxed) {
        return;
    }
    slot.asked.store(false, Ordering::Relaxed);
    let give = handoff_share(sh.ns, sh.hz - h, g.work, grain);
    let keep = sh.ns - give;
    (g.s0, g.s1, g.h0) = (sh.s0 + keep, sh.s0 + sh.ns, h);
    if give > 0 {
        let (p, e, od) = (sh.p, sh.e, sh.od);
        let np = give * p * od;
        g.state[..np].copy_from_slice(&ws.cur[keep * p * od..sh.ns * p * od]);
        if sh.mean_path {
            g.state[np..np + give * e * od]
                .copy_from_slice(&ws.mean_cur[keep * e * od..sh.ns * e * od]);
        }
        sh.ns = keep;
        sh.n = keep * p;
    }
    slot.answered.store(true, Ordering::Release);
    if let Some(t) = &g.waiter {
        t.unpark();
    }
}

/// Marks the worker of `slot` as not running a task, refusing a pending request.
fn retire(slot: &Handoff) {
    let mut g = lock(&slot.gift);
    g.alive = false;
    slot.remaining.store(0, Ordering::Relaxed);
    if slot.asked.swap(false, Ordering::Relaxed) {
        (g.s0, g.s1) = (0, 0);
        slot.answered.store(true, Ordering::Release);
        if let Some(t) = &g.waiter {
            t.unpark();
        }
    }
}

/// Asks the worker other than `w` with the most work left for part of its sequences, for
/// this thread (`work`: the sequences × steps it still has to run itself), passing over
/// a worker that has another worker's request pending or its answer unread, or is
/// finishing, to the one with the next most (so that several idle workers help several
/// busy ones at once). Returns the asked worker, or `None` when none with more work than
/// `work` can be asked.
fn post_request(slots: &[Handoff], w: usize, work: usize) -> Option<usize> {
    // Candidates in decreasing (work left, index) order: each pass takes the largest
    // below the last one tried.
    let mut below = (usize::MAX, usize::MAX);
    for _ in 0..slots.len() {
        let (most, v) = slots
            .iter()
            .enumerate()
            .filter(|&(i, _)| i != w)
            .map(|(i, s)| (s.remaining.load(Ordering::Relaxed), i))
            .filter(|&c| c < below)
            .max()?;
        if most <= work {
            return None;
        }
        below = (most, v);
        let victim = &slots[v];
        let mut g = lock(&victim.gift);
        if !g.alive || g.waiter.is_some() {
            // Finishing, or asked by another worker that has not read the answer yet.
            continue;
        }
        g.waiter = Some(std::thread::current());
        g.work = work;
        victim.answered.store(false, Ordering::Relaxed);
        victim.asked.store(true, Ordering::Release);
        return Some(v);
    }
    None
}

/// Takes back a request on `slot` whose answer will not be used (the rollout stopped):
/// a gift already made is dropped with the rollout's unfinished steps.
fn withdraw(slot: &Handoff) {
    let mut g = lock(&slot.gift);
    slot.asked.store(false, Ordering::Relaxed);
    slot.answered.store(false, Ordering::Relaxed);
    g.waiter = None;
}

impl Ensemble {
    fn check_request(&self, req: &RolloutRequest<'_>) -> Result<(), ModelError> {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let (ns, hz) = (req.n_seq, req.horizon);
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
        if req.particles == 0 {
            return Err(ModelError::Shape("particles must be at least 1".into()));
        }
        Ok(())
    }

    /// Rolls out `n_seq` action sequences with `P` particles each and calls `on_step` once
    /// per step with the particle states of all sequences before and after it (and, if
    /// requested, the mean-path uncertainties).
    ///
    /// Runs [`Ensemble::rollout_until`], keeping every step of the horizon in `ws`, and
    /// then reports the steps in order on the calling thread, so that `on_step` may be
    /// `FnMut` (tests, diagnostics, benchmarks). Same results as `rollout_until`. Does not
    /// allocate once `ws` has grown to the request.
    pub fn rollout<F>(
        &self,
        req: &RolloutRequest<'_>,
        ws: &mut RolloutWorkspace,
        mut on_step: F,
    ) -> Result<(), ModelError>
    where
        F: FnMut(&RolloutStep<'_>),
    {
        self.check_request(req)?;
        let (od, dim, e) = (self.obs_dim, self.target_dim(), self.members());
        let (ns, hz, p) = (req.n_seq, req.horizon, req.particles);
        let n = ns * p;
        if ns == 0 || hz == 0 {
            return Ok(());
        }
        let mut rp = std::mem::take(&mut ws.replay);
        grow(&mut rp.states, (hz + 1) * n * od);
        grow(&mut rp.reward, hz * n);
        if req.uncertainty {
            grow(&mut rp.unc, hz * UNC_SLOTS * ns);
            grow(&mut rp.mean, hz * ns * e * od);
            grow(&mut rp.mean_var, hz * ns * e * dim);
        }
        for i in 0..n {
            rp.states[i * od..(i + 1) * od].copy_from_slice(req.start_obs);
        }
        let (st_w, rw_w) = (
            SharedOut::new(&mut rp.states),
            SharedOut::new(&mut rp.reward),
        );
        let (unc_w, mean_w, mvar_w) = (
            SharedOut::new(&mut rp.unc),
            SharedOut::new(&mut rp.mean),
            SharedOut::new(&mut rp.mean_var),
        );
        let res = self.rollout_until(req, ws, |st| {
            let (h, s0, m) = (st.h, st.seq0, st.n_seq);
            // SAFETY: every (step, sequence) is reported exactly once, by the task that
            // owns the sequence; the ranges below belong to sequences `s0..s0 + m` of step
            // `h` only, and the buffers outlive the rollout.
            unsafe {
                st_w.range(((h + 1) * n + s0 * p) * od, m * p * od)
                    .copy_from_slice(st.next_states);
                if let Some(r) = st.reward {
                    rw_w.range(h * n + s0 * p, m * p).copy_from_slice(r);
                }
                if let Some(u) = st.uncertainty {
                    let base = h * UNC_SLOTS * ns + s0;
                    unc_w.range(base, m).copy_from_slice(u.aleatoric_var);
                    unc_w.range(base + ns, m).copy_from_slice(u.epistemic_var);
                    unc_w
                        .range(base + 2 * ns, m)
                        .copy_from_slice(u.aleatoric_entropy);
                    unc_w
                        .range(base + 3 * ns, m)
                        .copy_from_slice(u.epistemic_entropy);
                    unc_w
                        .range(base + 4 * ns, m)
                        .copy_from_slice(u.aleatoric_particles);
                    mean_w
                        .range((h * ns + s0) * e * od, m * e * od)
                        .copy_from_slice(u.mean_path);
                    mvar_w
                        .range((h * ns + s0) * e * dim, m * e * dim)
                        .copy_from_slice(u.mean_path_var);
                }
            }
            ControlFlow::Continue(())
        });
        if res.is_ok() {
            let has_reward = self.predicts_reward();
            for h in 0..hz {
                let u = rp.unc.get(h * UNC_SLOTS * ns..).unwrap_or(&[]);
                let step = RolloutStep {
                    h,
                    seq0: 0,
                    n_seq: ns,
                    particles: p,
                    obs_dim: od,
                    states: &rp.states[h * n * od..(h + 1) * n * od],
                    next_states: &rp.states[(h + 1) * n * od..(h + 2) * n * od],
                    reward: has_reward.then(|| &rp.reward[h * n..(h + 1) * n]),
                    uncertainty: req.uncertainty.then(|| StepUncertainty {
                        aleatoric_var: &u[..ns],
                        epistemic_var: &u[ns..2 * ns],
                        aleatoric_entropy: &u[2 * ns..3 * ns],
                        epistemic_entropy: &u[3 * ns..4 * ns],
                        aleatoric_particles: &u[4 * ns..5 * ns],
                        mean_path: &rp.mean[h * ns * e * od..(h + 1) * ns * e * od],
                        mean_path_var: &rp.mean_var[h * ns * e * dim..(h + 1) * ns * e * dim],
                    }),
                };
                on_step(&step);
            }
        }
        ws.replay = rp;
        res.map(|_| ())
    }

    /// Rolls out `n_seq` action sequences with `P` particles each, in parallel, and calls
    /// `on_step` after every step of every rollout task with the particle states of the
    /// task's sequences before and after it (and, if requested, their mean-path
    /// uncertainties), so that a planner can accumulate costs without storing the whole
    /// trajectory tensor. When `on_step` returns [`ControlFlow::Break`] (e.g. because a
    /// deadline passed) every task stops before its next step. Returns `Ok(true)` if all
    /// `horizon` steps ran for every sequence, `Ok(false)` if the callback stopped it.
    ///
    /// The sequences are cut into contiguous sets, one rayon task each, and each task runs
    /// the **whole horizon** for its sequences (all their particles and mean-path rows, on
    /// every member they need), with its own buffers: no synchronisation between steps.
    /// A task about to finish takes over the upper part of another task's remaining
    /// sequences at that task's next step boundary (see `Handoff`), so a sequence's steps
    /// may be reported by two tasks in turn, and the ranges reported change mid-horizon.
    /// `on_step` is therefore called concurrently from several threads (for disjoint
    /// sequence ranges; every (step, sequence) once, in step order per sequence) and must
    /// be `Fn + Sync`.
    ///
    /// Propagation (thesis 5.2.3):
    /// - [`Propagation::Ts1`]: at every step each sequence's particles are randomly
    ///   permuted and dealt to the members (particle `j` goes to member `π(j) mod E`), then
    ///   each particle samples `s' = s + μᵏ + √Σᵏ·ε`. The permutation is counter-based
    ///   too, keyed by (seed, step, sequence).
    /// - [`Propagation::TsInf`]: particle `j` stays with member `j mod E`; sampled likewise.
    /// - [`Propagation::Expectation`]: particle `j` follows the mean path of member
    ///   `j mod E` (no sampling).
    ///
    /// Input normalisation, the network, decoding, sampling and the residual add run in
    /// one pass over each row. Sampling noise is counter-based ([`counter_normal`] keyed
    /// by seed, step and particle), so no result depends on the thread count or the split.
    /// Does not allocate once `ws` has grown to the request (and the thread count).
    pub fn rollout_until<F>(
        &self,
        req: &RolloutRequest<'_>,
        ws: &mut RolloutWorkspace,
        on_step: F,
    ) -> Result<bool, ModelError>
    where
        F: Fn(&RolloutStep<'_>) -> ControlFlow<()> + Sync,
    {
        self.check_request(req)?;
        let ns = req.n_seq;
        if ns == 0 || req.horizon == 0 {
            return Ok(true);
        }
        let tasks = rollout_task_count(ns, rayon::current_num_threads());
        if ws.tasks.len() < tasks {
            ws.tasks.resize_with(tasks, TaskWorkspace::default);
        }
        if ws.handoff.len() < tasks {
            ws.handoff.resize_with(tasks, Handoff::default);
        }
        ws.handoff[..tasks].iter_mut().for_each(Handoff::reset);
        let stop = AtomicBool::new(false);
        let RolloutWorkspace {
            tasks: task_ws,
            handoff,
            ..
        } = ws;
        let ctx = TaskCtx {
            req,
            // The weights packed for the inference kernel, once per model snapshot.
            packed: self.packed(),
            stop: &stop,
            slots: &handoff[..tasks],
            grain: seq_grain(req, self.members()),
        };
        let run = |w: usize, tw: &mut TaskWorkspace| {
            let g = ctx.grain;
            let (s0, s1) = (task_start(ns, w, tasks, g), task_start(ns, w + 1, tasks, g));
            self.rollout_worker(&ctx, w, tw, s0, s1, &on_step)
        };
        let done = if tasks == 1 {
            run(0, &mut task_ws[0])
        } else {
            task_ws[..tasks]
                .par_iter_mut()
                .with_max_len(1)
                .enumerate()
                .map(|(w, tw)| run(w, tw))
                .reduce(|| true, |a, b| a && b)
        };
        Ok(done)
    }

    /// Rollout worker `w`: its own sequences `s0..s1` for the whole horizon, then parts
    /// of the others' ([`Handoff`]) until none is worth taking. Returns whether every step
    /// it ran was reported without a stop.
    fn rollout_worker<F>(
        &self,
        ctx: &TaskCtx<'_>,
        w: usize,
        ws: &mut TaskWorkspace,
        s0: usize,
        s1: usize,
        on_step: &F,
    ) -> bool
    where
        F: Fn(&RolloutStep<'_>) -> ControlFlow<()> + Sync,
    {
        let slot = &ctx.slots[w];
        let mut sh = self.prepare_task(ctx.req, ws, s0, s1, true);
        let shared = ctx.slots.len() > 1;
        ws.longest_step = std::time::Duration::ZERO;
        if shared {
            // Room for the largest gift this worker can make, before anyone may ask.
            let mut g = lock(&slot.gift);
            grow(&mut g.state, sh.ns * (sh.p + sh.e) * sh.od);
            g.alive = true;
        }
        // The worker this one asked ahead for part of its sequences, if any.
        let mut pending = None;
        let mut done = self.rollout_task(ctx, w, ws, &mut sh, 0, on_step, &mut pending);
        if !shared {
            return done;
        }
        retire(slot);
        while done {
            let Some((mut sh, h0)) = self.take_over(ctx, w, ws, pending.take()) else {
                break;
            };
            done = self.rollout_task(ctx, w, ws, &mut sh, h0, on_step, &mut pending);
            retire(slot);
        }
        if let Some(v) = pending {
            withdraw(&ctx.slots[v]);
        }
        done
    }

    /// Waits for the answer of worker `pending` (asked ahead) or, without one, asks the
    /// worker with the most work left for part of its sequences ([`post_request`]) and
    /// waits for that answer; on a gift, loads its states into `ws` and returns its shape
    /// and first step, with this worker's slot open to requests again. `None` when no
    /// worker with enough left can be asked (each is already asked or finishing), the
    /// rollout stops, or no answer came in time (a worker answers at its next step
    /// boundary; the request is withdrawn after [`handoff_wait`]). Waits parked, never
    /// spinning.
    fn take_over(
        &self,
        ctx: &TaskCtx<'_>,
        w: usize,
        ws: &mut TaskWorkspace,
        mut pending: Option<usize>,
    ) -> Option<(TaskShape, usize)> {
        loop {
            // An answer asked for ahead is collected even when the rollout stops: the
            // asked worker answers at its next boundary or when it retires.
            let v = match pending.take() {
                Some(v) => v,
                None if ctx.stop.load(Ordering::Relaxed) => return None,
                None => post_request(ctx.slots, w, 0)?,
            };
            let victim = &ctx.slots[v];
            // Parked, not spinning: the thread's core may serve others meanwhile.
            let start = std::time::Instant::now();
            let limit = handoff_wait(ws.longest_step);
            while !victim.answered.load(Ordering::Acquire) {
                let waited = start.elapsed();
                if waited < limit {
                    std::thread::park_timeout(limit - waited);
                    continue;
                }
                let mut g = lock(&victim.gift);
                if victim.answered.load(Ordering::Acquire) {
                    break;
                }
                // Withdrawn under the lock: the worker will not answer it.
                victim.asked.store(false, Ordering::Relaxed);
                g.waiter = None;
                return None;
            }
            let mut g = lock(&victim.gift);
            victim.answered.store(false, Ordering::Relaxed);
            g.waiter = None;
            if g.s1 > g.s0 {
                let sh = self.prepare_task(ctx.req, ws, g.s0, g.s1, false);
                let (np, nm) = (sh.n * sh.od, sh.ns * sh.e * sh.od);
                ws.cur[..np].copy_from_slice(&g.state[..np]);
                if sh.mean_path {
                    ws.mean_cur[..nm].copy_from_slice(&g.state[np..np + nm]);
                }
                let h0 = g.h0;
                drop(g);
                lock(&ctx.slots[w].gift).alive = true;
                return Some((sh, h0));
            }
        }
    }

    /// One rollout task: the sequences of `sh` from step `h0` to the end of the horizon.
    /// Returns whether every step ran. Each step: answer a pending request for part of
    /// the sequences ([`Handoff`]) and, at the last one, ask another worker ahead for part
    /// of its own (the worker asked is left in `pending`), deal the rows to the members
    /// ([`deal_rows`]), run them through the members with sampling in the same pass
    /// ([`Ensemble::predict_step`]), let expectation particles follow their mean path
    /// ([`follow_mean_paths`]), compute the mean-path uncertainties
    /// ([`mean_path_uncertainty`]), report and advance.
    #[allow(clippy::too_many_arguments)]
    fn rollout_task<F>(
        &self,
        ctx: &TaskCtx<'_>,
        w: usize,
        ws: &mut TaskWorkspace,
        sh: &mut TaskShape,
        h0: usize,
        on_step: &F,
        pending: &mut Option<usize>,
    ) -> bool
    where
        F: Fn(&RolloutStep<'_>) -> ControlFlow<()> + Sync,
    {
        let (req, slot) = (ctx.req, &ctx.slots[w]);
        // Step times bound the wait for a handoff's answer (timed only when shared).
        let timed = ctx.slots.len() > 1;
        for h in h0..sh.hz {
            if h > 0 && ctx.stop.load(Ordering::Relaxed) {
                return false;
            }
            let started = timed.then(std::time::Instant::now);
            if slot.asked.load(Ordering::Acquire) {
                hand_off(slot, sh, ws, h, ctx.grain);
            }
            let left = sh.hz - h;
            // What the next boundary could hand over.
            let after = left - 1;
            let stealable = worth_handing_off(sh.ns, after);
            slot.remaining
                .store(if stealable { sh.ns * after } else { 0 }, Ordering::Relaxed);
            if after == 0 && pending.is_none() {
                // The last step: ask now, so that the answer comes while it runs.
                *pending = post_request(ctx.slots, w, sh.ns);
            }
            let sh = &*sh;
            deal_rows(sh, req, h, ws);
            self.predict_step(ctx, sh, h, ws);
            if sh.expectation {
                follow_mean_paths(sh, ws);
            }
            if req.uncertainty {
                mean_path_uncertainty(sh, ws);
                particle_uncertainty(sh, ws);
            }
            let flow = on_step(&report(sh, h, req.uncertainty, ws));
            if let Some(t) = started {
                ws.longest_step = ws.longest_step.max(t.elapsed());
            }
            std::mem::swap(&mut ws.cur, &mut ws.next);
            std::mem::swap(&mut ws.mean_cur, &mut ws.mean_next);
            if flow.is_break() {
                if h + 1 < sh.hz {
                    ctx.stop.store(true, Ordering::Relaxed);
                }
                return h + 1 == sh.hz;
            }
        }
        true
    }

    /// The shape of the task for sequences `s0..s1`: grows its buffers to it and, with
    /// `from_start`, starts every particle and mean-path row at the start observation.
    fn prepare_task(
        &self,
        req: &RolloutRequest<'_>,
        ws: &mut TaskWorkspace,
        s0: usize,
        s1: usize,
        from_start: bool,
    ) -> TaskShape {
        let (od, dim, e) = (self.obs_dim, self.target_dim(), self.members());
        let (ns, p) = (s1 - s0, req.particles);
        let expectation = req.propagation == Propagation::Expectation;
        let sample = !expectation;
        let mean_path = runs_mean_path(req);
        let n = ns * p;
        let per_seq = if sample { p.div_ceil(e) } else { 0 };
        ws.batch
            .reserve(&self.members, ns * per_seq + if mean_path { ns } else { 0 });
        let cap = ws.batch.capacity();
        if ws.rows.len() < e * cap {
            ws.rows.resize(e * cap, 0);
        }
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
        grow(&mut ws.unc, UNC_SLOTS * ns);
        if req.uncertainty {
            grow(&mut ws.ln_var, ns * e * dim);
            grow(&mut ws.ent, 2 * ns * od);
            grow(&mut ws.mp_sums, 5 * od);
            grow(&mut ws.part_var, n);
        }
        if from_start {
            for i in 0..n {
                ws.cur[i * od..(i + 1) * od].copy_from_slice(req.start_obs);
            }
            for i in 0..ns * e {
                ws.mean_cur[i * od..(i + 1) * od].copy_from_slice(req.start_obs);
            }
        }
        TaskShape {
            od,
            ad: self.act_dim,
            dim,
            e,
            s0,
            ns,
            hz: req.horizon,
            p,
            n,
            cap,
            sample,
            expectation,
            mean_path,
            ts1: req.propagation == Propagation::Ts1,
            has_reward: self.predicts_reward(),
        }
    }

    /// Step `h` of the task's rows through the members (as dealt by [`deal_rows`]):
    /// gathers and normalises each row's input, and in the same pass over each output
    /// row adds the residual to the state (with sampling noise for particle rows) and
    /// writes the row straight into particle / mean-path order.
    fn predict_step(&self, ctx: &TaskCtx<'_>, sh: &TaskShape, h: usize, ws: &mut TaskWorkspace) {
        let req = ctx.req;
        let TaskWorkspace {
            batch,
            cur,
            next,
            reward,
            mean_cur,
            mean_next,
            mean_var,
            mean_reward,
            part_var,
            rows,
            counts,
            ..
        } = ws;
        let (n, ns, e, od, dim) = (sh.n, sh.ns, sh.e, sh.od, sh.dim);
        let step_key = mix(req.seed ^ mix(NOISE_TAG ^ h as u64));
        let rows = &*rows;
        let states = RowStates {
            cur: &cur[..],
            mean_cur: &mean_cur[..],
            n,
            p: sh.p,
            e,
            od,
        };
        let mut out = StepOut {
            next: &mut next[..n * od],
            reward: &mut reward[..n],
            mean_next: &mut mean_next[..ns * e * od],
            mean_var: &mut mean_var[..ns * e * dim],
            mean_reward: &mut mean_reward[..ns * e],
            part_var: req.uncertainty.then(|| &mut part_var[..n]),
        };
        let dec = self.decoder();
        let cap = sh.cap;
        run_members(
            &self.members,
            ctx.packed,
            &counts[..],
            batch,
            Some(&dec),
            |k, r0, inp| gather_inputs(self, sh, req, h, &rows[k * cap + r0..], &states, k, inp),
            |k, r0, o| finish_rows(sh, step_key, &rows[k * cap + r0..], &states, k, o, &mut out),
        );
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
                t.aleatoric_particles
                    .extend_from_slice(u.aleatoric_particles);
                t.mean_path.extend_from_slice(u.mean_path);
            }
        })?;
        Ok(t)
    }
}

/// The fixed sizes of one rollout task.
#[derive(Debug, Clone, Copy)]
struct TaskShape {
    /// Observation, action and target dimensions; ensemble members.
    od: usize,
    ad: usize,
    dim: usize,
    e: usize,
    /// First (global) sequence of the task, its sequences, the horizon, particles per
    /// sequence.
    s0: usize,
    ns: usize,
    hz: usize,
    p: usize,
    /// Particle rows `ns·P`; mean-path row `n + s` follows them for local sequence `s`.
    n: usize,
    /// Row capacity per member (the stride of `rows`).
    cap: usize,
    /// Particles sample `s' = s + μ + √Σ·ε` (TS1, TS∞).
    sample: bool,
    /// Particles follow the mean path of member `j mod E` (no sampling).
    expectation: bool,
    /// The PETSUS mean path runs (uncertainties requested, or expectation).
    mean_path: bool,
    /// TS1: particles are reshuffled to the members at every step.
    ts1: bool,
    /// The ensemble predicts a reward (target coordinate `od`).
    has_reward: bool,
}

/// Fisher–Yates permutation of `0..perm.len()` with counter-based draws keyed by `key`.
#[inline]
fn ts1_shuffle(perm: &mut [u32], key: u64) {
    for (j, v) in perm.iter_mut().enumerate() {
        *v = j as u32;
    }
    for j in (1..perm.len()).rev() {
        let r = mix(key ^ j as u64);
        let i = ((r as u128 * (j as u128 + 1)) >> 64) as usize;
        perm.swap(i, j);
    }
}

/// Deals the task's rows of step `h` to the members. Rows are task-local: particle
/// `s·P + j` of local sequence `s`, mean-path row `n + s`. TS1 permutes each sequence's
/// particles first (keyed by seed, step and global sequence: independent of the split);
/// TS∞ keeps particle `j` on member `j mod E`; every member gets every mean-path row.
fn deal_rows(sh: &TaskShape, req: &RolloutRequest<'_>, h: usize, ws: &mut TaskWorkspace) {
    let (p, e, cap) = (sh.p, sh.e, sh.cap);
    let TaskWorkspace {
        rows, counts, perm, ..
    } = ws;
    counts.iter_mut().for_each(|c| *c = 0);
    if sh.sample {
        let perm = &mut perm[..p];
        let perm_key = mix(req.seed ^ mix(PERM_TAG ^ h as u64));
        for s in 0..sh.ns {
            if sh.ts1 {
                ts1_shuffle(perm, mix(perm_key ^ (sh.s0 + s) as u64));
            }
            for (j, &pj) in perm.iter().enumerate() {
                let slot = if sh.ts1 { pj as usize } else { j };
                let k = slot % e;
                rows[k * cap + counts[k]] = (s * p + j) as u32;
                counts[k] += 1;
            }
        }
    }
    if sh.mean_path {
        for k in 0..e {
            for s in 0..sh.ns {
                rows[k * cap + counts[k]] = (sh.n + s) as u32;
                counts[k] += 1;
            }
        }
    }
}

/// The states rows start from in a step.
struct RowStates<'a> {
    cur: &'a [f32],
    mean_cur: &'a [f32],
    n: usize,
    p: usize,
    e: usize,
    od: usize,
}

impl<'a> RowStates<'a> {
    /// The state of row `idx` on member `k` (a mean-path row has one state per member)
    /// and its local sequence.
    #[inline]
    fn of(&self, k: usize, idx: usize) -> (&'a [f32], usize) {
        let od = self.od;
        if idx < self.n {
            (&self.cur[idx * od..(idx + 1) * od], idx / self.p)
        } else {
            let s = idx - self.n;
            let m = s * self.e + k;
            (&self.mean_cur[m * od..(m + 1) * od], s)
        }
    }
}

/// Where a step's output rows go: particle order and mean-path order.
struct StepOut<'a> {
    next: &'a mut [f32],
    reward: &'a mut [f32],
    mean_next: &'a mut [f32],
    mean_var: &'a mut [f32],
    mean_reward: &'a mut [f32],
    /// Particle rows' predicted variance summed over the observation coordinates (when
    /// the uncertainties are requested).
    part_var: Option<&'a mut [f32]>,
}

simd_dispatch! {
    /// Fills member `k`'s input block `inp` for step `h`: the normalised state and action
    /// of each row listed in `rows`. Dispatched so that the normalisation runs in the
    /// widest vectors the CPU has (the same bits in every build).
    #[allow(clippy::too_many_arguments)]
    fn gather_inputs(
        ens: &Ensemble,
        sh: &TaskShape,
        req: &RolloutRequest<'_>,
        h: usize,
        rows: &[u32],
        states: &RowStates<'_>,
        k: usize,
        inp: &mut [f32],
    ) {
        let ad = sh.ad;
        for (row, &idx) in inp.chunks_exact_mut(sh.od + ad).zip(rows) {
            let (st, s) = states.of(k, idx as usize);
            let s = sh.s0 + s;
            let a = &req.actions[(s * sh.hz + h) * ad..(s * sh.hz + h + 1) * ad];
            ens.normalize_input(st, a, row);
        }
    }
}

simd_dispatch! {
    /// Member `k`'s decoded output block `o` (`[μ | Σ]` per row, rows listed in `rows`)
    /// into the step's states, written straight to particle and mean-path order: `s' = s
    /// + μ + √Σ·ε` for particle rows when sampling (the noise of each sub-block of
    /// particle rows generated in one vectorised pass, keyed by (seed, step, global
    /// particle)), `s' = s + μ` for expectation particles and mean-path rows, which also
    /// keep their predicted variance. Dispatched, so that these per-row loops run in the
    /// widest vectors the CPU has (the same bits in every build).
    #[allow(clippy::too_many_arguments)]
    fn finish_rows(
        sh: &TaskShape,
        step_key: u64,
        rows: &[u32],
        states: &RowStates<'_>,
        k: usize,
        o: &[f32],
        out: &mut StepOut<'_>,
    ) {
        const NB: usize = 1024;
        let (n, e, od, dim) = (sh.n, sh.e, sh.od, sh.dim);
        debug_assert_eq!(dim, od + usize::from(sh.has_reward));
        // Global index of the task's first particle: noise keys use global indices.
        let p0 = sh.s0 * sh.p;
        let per = (NB / dim.max(1)).max(1);
        let mut keys = [0u64; NB];
        let mut z = [0.0f32; NB];
        for (b, block) in o.chunks(per * 2 * dim).enumerate() {
            let brows = &rows[b * per..b * per + block.len() / (2 * dim)];
            let mut np = 0;
            if sh.sample {
                for &idx in brows {
                    if (idx as usize) < n {
                        keys[np] = mix(step_key ^ (p0 + idx as usize) as u64);
                        np += 1;
                    }
                }
            }
            // Rows wider than the block draw their numbers one by one.
            let vectorised = np * dim <= NB;
            if vectorised {
                fill_normals(&keys[..np], dim, &mut z[..np * dim]);
            }
            let mut q = 0;
            for (row, &idx) in block.chunks_exact(2 * dim).zip(brows) {
                let idx = idx as usize;
                let (st, _) = states.of(k, idx);
                let (mu, var) = row.split_at(dim);
                if idx >= n {
                    let m = (idx - n) * e + k;
                    let nx = &mut out.mean_next[m * od..(m + 1) * od];
                    for ((y, &u), &s) in nx.iter_mut().zip(mu).zip(st) {
                        *y = u + s;
                    }
                    out.mean_var[m * dim..(m + 1) * dim].copy_from_slice(var);
                    if sh.has_reward {
                        out.mean_reward[m] = mu[od];
                    }
                    continue;
                }
                let nx = &mut out.next[idx * od..(idx + 1) * od];
                if !sh.sample {
                    for ((y, &u), &s) in nx.iter_mut().zip(mu).zip(st) {
                        *y = u + s;
                    }
                    if sh.has_reward {
                        out.reward[idx] = mu[od];
                    }
                } else if vectorised {
                    let eps = &z[q * dim..(q + 1) * dim];
                    for d in 0..od {
                        nx[d] = st[d] + mu[d] + var[d].sqrt() * eps[d];
                    }
                    if sh.has_reward {
                        out.reward[idx] = mu[od] + var[od].sqrt() * eps[od];
                    }
                    q += 1;
                } else {
                    let eps = |d: usize| counter_normal(keys[q], d as u32);
                    for d in 0..od {
                        nx[d] = st[d] + mu[d] + var[d].sqrt() * eps(d);
                    }
                    if sh.has_reward {
                        out.reward[idx] = mu[od] + var[od].sqrt() * eps(od);
                    }
                    q += 1;
                }
                if let Some(pv) = out.part_var.as_deref_mut() {
                    pv[idx] = var[..od].iter().sum();
                }
            }
        }
    }
}

/// Expectation: particle `j` of each sequence copies the mean path of member `j mod E`.
fn follow_mean_paths(sh: &TaskShape, ws: &mut TaskWorkspace) {
    let (p, e, od) = (sh.p, sh.e, sh.od);
    for s in 0..sh.ns {
        for j in 0..p {
            let (i, m) = (s * p + j, s * e + j % e);
            ws.next[i * od..(i + 1) * od].copy_from_slice(&ws.mean_next[m * od..(m + 1) * od]);
            if sh.has_reward {
                ws.reward[i] = ws.mean_reward[m];
            }
        }
    }
}

simd_dispatch! {
    /// The uncertainties of eq. 5.13–5.16 per sequence from the mean path's member means
    /// and variances, into `ws.unc` (`[𝔄 var | 𝔈 var | 𝔄 entropy | 𝔈 entropy]`, `ns`
    /// each). The per-coordinate sums over the members run members-outer, coordinates
    /// inner (in vectors; each sum still adds the members in order, so the bits are those
    /// of the coordinate-by-coordinate loop), and the logarithms in two flat vectorised
    /// passes instead of scalar `ln` calls.
    fn mean_path_uncertainty(sh: &TaskShape, ws: &mut TaskWorkspace) {
        let (ns, e, od, dim) = (sh.ns, sh.e, sh.od, sh.dim);
        let TaskWorkspace {
            mean_next,
            mean_var,
            unc,
            ln_var,
            ent,
            mp_sums,
            ..
        } = ws;
        let ef = e as f32;
        let ln_var = &mut ln_var[..ns * e * dim];
        ln_var.copy_from_slice(&mean_var[..ns * e * dim]);
        ln_in_place(ln_var);
        let ent = &mut ent[..2 * ns * od];
        let (ale_v, rest) = unc[..4 * ns].split_at_mut(ns);
        let (epi_v, rest) = rest.split_at_mut(ns);
        let (ale_h, epi_h) = rest.split_at_mut(ns);
        for s in 0..ns {
            // Per coordinate: Σ μ, Σ Σ, Σ Σ², Σ ln Σ and Σ (μ − mean μ)² over the members.
            let sums = &mut mp_sums[..5 * od];
            sums.fill(0.0);
            let (m1, rest) = sums.split_at_mut(od);
            let (v1, rest) = rest.split_at_mut(od);
            let (v2, rest) = rest.split_at_mut(od);
            let (lv, vm) = rest.split_at_mut(od);
            for k in 0..e {
                let r = s * e + k;
                let mu = &mean_next[r * od..(r + 1) * od];
                let var = &mean_var[r * dim..r * dim + od];
                let lnv = &ln_var[r * dim..r * dim + od];
                add_member_sums([&mut *m1, &mut *v1, &mut *v2, &mut *lv], mu, var, lnv);
            }
            for (m, v) in m1.iter_mut().zip(v1.iter_mut()) {
                *m /= ef;
                *v /= ef;
            }
            // Two-pass variance of the means for accuracy at large offsets.
            for k in 0..e {
                let r = s * e + k;
                let mu = &mean_next[r * od..(r + 1) * od];
                for ((w, &u), &m) in vm.iter_mut().zip(mu).zip(&*m1) {
                    let c = u - m;
                    *w += c * c;
                }
            }
            let (mut av, mut ev, mut ah) = (0.0f32, 0.0f32, 0.0f32);
            for d in 0..od {
                let vmd = vm[d] / ef;
                let vv = (v2[d] / ef - v1[d] * v1[d]).max(0.0);
                av += v1[d];
                ev += vmd + vv;
                ah += HALF_LN_2PI_E + 0.5 * lv[d] / ef;
                ent[2 * (s * od + d)] = vmd + ENTROPY_VAR_FLOOR;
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
}

/// One member's terms of [`mean_path_uncertainty`]'s sums: `Σ μ`, `Σ Σ`, `Σ Σ²` and
/// `Σ ln Σ` per coordinate. A function of its own so that the compiler knows the four
/// sums are disjoint (and vectorises the loop).
#[inline(always)]
fn add_member_sums(sums: [&mut [f32]; 4], mu: &[f32], var: &[f32], lnv: &[f32]) {
    let [m1, v1, v2, lv] = sums;
    let n = mu.len();
    let (m1, v1, v2, lv, var, lnv) = (
        &mut m1[..n],
        &mut v1[..n],
        &mut v2[..n],
        &mut lv[..n],
        &var[..n],
        &lnv[..n],
    );
    for d in 0..n {
        m1[d] += mu[d];
        v1[d] += var[d];
        v2[d] += var[d] * var[d];
        lv[d] += lnv[d];
    }
}

/// 𝔄_h at the sampled particles per sequence, into `ws.unc[4·ns..5·ns]`: the mean over
/// particles of their predicted variance (summed over observation coordinates). With
/// expectation propagation particle `j` is the mean path of member `j mod E`.
fn particle_uncertainty(sh: &TaskShape, ws: &mut TaskWorkspace) {
    let (ns, p, e, od, dim) = (sh.ns, sh.p, sh.e, sh.od, sh.dim);
    let out = &mut ws.unc[4 * ns..5 * ns];
    for (s, o) in out.iter_mut().enumerate() {
        let acc: f32 = if sh.sample {
            ws.part_var[s * p..(s + 1) * p].iter().sum()
        } else {
            (0..p)
                .map(|j| {
                    let m = s * e + j % e;
                    ws.mean_var[m * dim..m * dim + od].iter().sum::<f32>()
                })
                .sum()
        };
        *o = acc / p as f32;
    }
}

/// The callback's view of step `h` of the task.
fn report<'a>(
    sh: &TaskShape,
    h: usize,
    uncertainty: bool,
    ws: &'a TaskWorkspace,
) -> RolloutStep<'a> {
    let (n, ns, e, od, dim) = (sh.n, sh.ns, sh.e, sh.od, sh.dim);
    let unc = &ws.unc;
    RolloutStep {
        h,
        seq0: sh.s0,
        n_seq: ns,
        particles: sh.p,
        obs_dim: od,
        states: &ws.cur[..n * od],
        next_states: &ws.next[..n * od],
        reward: sh.has_reward.then(|| &ws.reward[..n]),
        uncertainty: uncertainty.then(|| StepUncertainty {
            aleatoric_var: &unc[..ns],
            epistemic_var: &unc[ns..2 * ns],
            aleatoric_entropy: &unc[2 * ns..3 * ns],
            epistemic_entropy: &unc[3 * ns..4 * ns],
            aleatoric_particles: &unc[4 * ns..5 * ns],
            mean_path: &ws.mean_next[..ns * e * od],
            mean_path_var: &ws.mean_var[..ns * e * dim],
        }),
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
    /// `[horizon, n_seq]` eq. 5.13 in variance form, at the sampled particles.
    pub aleatoric_particles: Vec<f32>,
    /// `[horizon, n_seq, E, obs_dim]` mean-path states.
    pub mean_path: Vec<f32>,
}

#[cfg(test)]
mod split_tests {
    use super::*;

    /// The split's grain fills whole vectors where the rows per member are fixed, and the
    /// task bounds stay ordered, non-empty and on the grain when the tasks are large.
    #[test]
    fn split_follows_the_grain() {
        let req = |particles, propagation, uncertainty| RolloutRequest {
            start_obs: &[],
            actions: &[],
            n_seq: 0,
            horizon: 1,
            particles,
            propagation,
            uncertainty,
            seed: 0,
        };
        // P = E = 5 with the mean path: 2 rows per sequence and member, 4 sequences fill 8.
        assert_eq!(seq_grain(&req(5, Propagation::Ts1, true), 5), 4);
        // P = 20, E = 5: 4 + 1 rows, 8 sequences.
        assert_eq!(seq_grain(&req(20, Propagation::TsInf, true), 5), 8);
        // Without the mean path, P = 10, E = 5: 2 rows.
        assert_eq!(seq_grain(&req(10, Propagation::Ts1, false), 5), 4);
        // Expectation: one mean-path row per member.
        assert_eq!(seq_grain(&req(7, Propagation::Expectation, false), 5), 8);
        // P = 7 on 5 members: the counts vary with the shuffle.
        assert_eq!(seq_grain(&req(7, Propagation::Ts1, true), 5), 1);
        assert_eq!(task_start(34, 1, 2, 4), 16);
        for ns in 1..200 {
            for tasks in 1..=4usize.min(ns) {
                for grain in [1, 4, 8] {
                    let b: Vec<usize> = (0..=tasks)
                        .map(|t| task_start(ns, t, tasks, grain))
                        .collect();
                    assert_eq!((b[0], b[tasks]), (0, ns));
                    assert!(
                        b.windows(2).all(|w| w[0] < w[1]),
                        "{ns} {tasks} {grain}: {b:?}"
                    );
                    if ns / tasks >= 2 * grain {
                        assert!(b[..tasks].iter().all(|&x| x % grain == 0), "{b:?}");
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Asked by a worker that has finished, a task gives half its sequences on the grain;
    /// asked ahead, less, so that both finish together; never more than it keeps, never
    /// fewer than `MIN_SEQ_PER_TASK`, and nothing when too little is left.
    #[test]
    fn handoff_shares_balance_the_work() {
        assert_eq!(handoff_share(40, 10, 0, 4), 20);
        assert_eq!(handoff_share(42, 10, 0, 4), 20);
        assert_eq!(handoff_share(9, 3, 0, 8), 4);
        // Asked ahead at the asker's last step of 80 sequences (40 left on average):
        // 60 kept for one step against the asker's 40 + 20.
        assert_eq!(handoff_share(80, 1, 80, 4), 20);
        // Over more steps the asker's last step weighs less.
        assert_eq!(handoff_share(80, 10, 80, 4), 36);
        // Refusals: too few sequences, no step left, or a share below the minimum.
        assert_eq!(handoff_share(7, 10, 0, 1), 0);
        assert_eq!(handoff_share(40, 0, 0, 4), 0);
        assert_eq!(handoff_share(16, 1, 30, 1), 0);
        for ns in 0..60 {
            for left in 0..6 {
                for work in [0, 1, ns, 2 * ns, 3 * ns * left] {
                    for grain in [1, 2, 4, 8] {
                        let give = handoff_share(ns, left, work, grain);
                        if give > 0 {
                            assert!(give >= MIN_SEQ_PER_TASK && give <= ns - give);
                            // The asker ends up with no more work than the giver keeps.
                            assert!(give * left + work / 2 <= (ns - give) * left + grain);
                        }
                    }
                }
            }
        }
    }
}
