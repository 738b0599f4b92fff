//! Goal-proposal networks `G_{ℓ→k}` (thesis 3.2.5, eq. 3.14–3.18): one per task pair, an
//! attention over pairs of observation coordinates that says where sub-task `ℓ` should end
//! so that task `k` can follow.
//!
//! `G(o) = exp(−γ Σ_{a<b} (w¹_ab x_a + w²_ab x_b + w³_ab)²)` (eq. 3.14) on the scaled
//! observation `x` (see [`Scaling`]; raw coordinates of ±10 would start every `G` at 0 with
//! no gradient). Trained by regression on class-balanced batches (eq. 3.15) towards
//! `r(o_t) = min(1, succ^k·Γ_{ℓ→k}(o_t) + surprise^k(t))` (eq. 3.16–3.17, [`targets`]). The
//! sub-goal (eq. 3.18) maximises `G` over the coordinates of `ℓ` and of the tasks already
//! solved in the chain, the others fixed: a linear least-squares problem, solved exactly
//! (with a small ridge towards the current values, which fixes the directions `G` does not
//! care about). The sub-task then aims `δ` beyond that point ([`aim_beyond`]), so that it
//! ends there rather than `δ` short of it.

use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::net::FlatAdam;
use super::Scaling;

/// Goal-network parameters (Table B.1 (G) plus the choices the thesis leaves open).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GoalNetConfig {
    /// Adam learning rate.
    pub lr: f32,
    /// Batch size (half positive, half negative samples).
    pub batch_size: usize,
    /// Updates per trial.
    pub train_iterations: usize,
    /// Initial γ (trained, kept ≥ 1e-6).
    pub gamma_init: f32,
    /// Standard deviation of the initial weights.
    pub init_std: f32,
    /// Positive samples kept (oldest dropped).
    pub positive_capacity: usize,
    /// Negative samples kept (oldest dropped).
    pub negative_capacity: usize,
    /// Ridge weight towards the current observation in the sub-goal problem.
    pub ridge: f32,
    /// Whether a step counts for `G_{ℓ→k}` also when `ℓ`'s entity moved in it under
    /// another skill (every Warehouse skill drives the robot), not only when `ℓ`'s skill ran
    /// (the thesis' reading); see [`acting_steps`].
    pub credit_moved: bool,
    /// The observation coordinates `G`'s pairs range over (eq. 3.14's `o`).
    pub inputs: GoalInputs,
    /// Whether a sub-task aims `δ` beyond its proposed sub-goal, along the line from where
    /// its entity is when the sub-task starts, when that is farther than `δ` (see
    /// [`aim_beyond`]).
    pub aim_beyond: bool,
}

/// Which observation coordinates a goal network's pairs range over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GoalInputs {
    /// Every coordinate (eq. 3.14 as written).
    Observation,
    /// The coordinates of some task space only, the ones a sub-goal (eq. 3.18) can move.
    /// On Warehouse, a network over every coordinate explains its positives (a pick-up's
    /// surprise) by the possession flags and the velocity, which no sub-goal sets, and
    /// proposes robot goals no nearer the forklift than chance (`warehouse:arena=4,grab=1`,
    /// Table B.1's rates, seed 0, 2·10⁴ steps: 3.7 away on average, against 0.8 over the
    /// task spaces).
    TaskSpaces,
}

impl Default for GoalNetConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            batch_size: 64,
            train_iterations: 100,
            gamma_init: 1.0,
            init_std: 0.1,
            positive_capacity: 1_000,
            negative_capacity: 100_000,
            ridge: 1e-3,
            credit_moved: true,
            inputs: GoalInputs::TaskSpaces,
            aim_beyond: true,
        }
    }
}

/// The targets of one trial for `G_{ℓ→k}` (eq. 3.16–3.17) into `out` (one per step):
/// `switch` is the step at which the agent switched from `ℓ` to `k` (if it did),
/// `success_k` whether `k` then succeeded, and `surprise_k[t]` whether task space `k` was
/// surprising at step `t` while `ℓ` ran. Returns how many leading steps to keep: up to and
/// including the first positive one (later steps are "undetermined", 3.2.5), else all.
pub fn targets(
    switch: Option<usize>,
    success_k: bool,
    surprise_k: &[bool],
    out: &mut Vec<f32>,
) -> usize {
    out.clear();
    out.extend(surprise_k.iter().enumerate().map(|(t, &s)| {
        let gamma = (switch == Some(t)) as u8 as f32;
        (success_k as u8 as f32 * gamma + s as u8 as f32).min(1.0)
    }));
    out.iter()
        .position(|&r| r > 0.0)
        .map_or(out.len(), |p| p + 1)
}

/// Moves the sub-goal `goal` of an entity now at `at` by `delta` further along the line
/// from `at`, when it is farther than `delta`; returns whether it moved it.
///
/// A sub-task ends as soon as its entity is within `δ` of the sub-goal (eq. 3.19), that is
/// `δ` short of it on the side it comes from. `G`'s maximum lies where task `k` becomes
/// possible, and on Warehouse its positives, the first contacts, lie on the ring of pick-up
/// distance around the object on the side the robot came from: a robot stopping `δ` short
/// of that holds nothing. Aiming `δ` beyond makes the sub-task end at the proposed point.
pub fn aim_beyond(goal: &mut [f32], at: &[f32], delta: f32) -> bool {
    let d2: f32 = goal.iter().zip(at).map(|(g, x)| (g - x) * (g - x)).sum();
    if d2 <= delta * delta {
        return false;
    }
    let s = delta / d2.sqrt();
    goal.iter_mut()
        .zip(at)
        .for_each(|(g, x)| *g += s * (*g - x));
    true
}

/// The steps of a trial that act for task `l` (into `out`, one per step): those its skill
/// ran (`running[t] == l`) and, with `credit_moved`, those in which its entity moved
/// (`moved[t·K + l]`, `K` tasks). A surprise in task space `k` at such a step counts for
/// `G_{l→k}` (eq. 3.16), and `G_{l→k}` takes the trial's data when any step acts for `l`
/// (the return value).
pub fn acting_steps(
    l: usize,
    k: usize,
    running: &[usize],
    moved: &[bool],
    credit_moved: bool,
    out: &mut Vec<bool>,
) -> bool {
    out.clear();
    out.extend(
        running
            .iter()
            .enumerate()
            .map(|(t, &run)| run == l || credit_moved && moved[t * k + l]),
    );
    out.iter().any(|&a| a)
}

/// A ring of observations.
#[derive(Debug, Clone, PartialEq)]
struct Ring {
    dim: usize,
    cap: usize,
    data: Vec<f32>,
    next: usize,
}

impl Ring {
    fn new(dim: usize, cap: usize) -> Self {
        Self {
            dim,
            cap: cap.max(1),
            data: Vec::new(),
            next: 0,
        }
    }
    fn len(&self) -> usize {
        self.data.len() / self.dim
    }
    fn push(&mut self, x: &[f32]) {
        if self.len() < self.cap {
            self.data.extend_from_slice(x);
        } else {
            self.data[self.next * self.dim..(self.next + 1) * self.dim].copy_from_slice(x);
        }
        self.next = (self.next + 1) % self.cap;
    }
    fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// One goal-proposal network `G_{ℓ→k}` with its training data.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalNet {
    n: usize,
    /// `(a, b)` for every pair `a < b`, in order.
    pairs: Vec<(usize, usize)>,
    /// Parameters: `w¹` (one per pair), `w²`, `w³`, then γ.
    params: Vec<f32>,
    grads: Vec<f32>,
    adam: FlatAdam,
    scaling: Scaling,
    low: Vec<f32>,
    high: Vec<f32>,
    cfg: GoalNetConfig,
    pos: Ring,
    neg: Ring,
    x: Vec<f32>,
}

impl GoalNet {
    /// A network over every coordinate of observations bounded by `low`/`high` (whatever
    /// `cfg.inputs` says; [`GoalNet::for_tasks`] follows it), weights drawn from `rng`.
    pub fn new(low: &[f32], high: &[f32], cfg: &GoalNetConfig, rng: &mut impl Rng) -> Self {
        let all: Vec<usize> = (0..low.len()).collect();
        Self::with_inputs(low, high, &all, cfg, rng)
    }

    /// A network for tasks whose spaces are the coordinates `dims`, over the coordinates
    /// `cfg.inputs` names.
    pub fn for_tasks(
        low: &[f32],
        high: &[f32],
        dims: &[Vec<usize>],
        cfg: &GoalNetConfig,
        rng: &mut impl Rng,
    ) -> Self {
        let inputs: Vec<usize> = match cfg.inputs {
            GoalInputs::Observation => (0..low.len()).collect(),
            GoalInputs::TaskSpaces => {
                let mut d: Vec<usize> = dims.iter().flatten().copied().collect();
                d.sort_unstable();
                d.dedup();
                d
            }
        };
        Self::with_inputs(low, high, &inputs, cfg, rng)
    }

    /// A network whose pairs range over the coordinates `inputs` (increasing) only.
    pub fn with_inputs(
        low: &[f32],
        high: &[f32],
        inputs: &[usize],
        cfg: &GoalNetConfig,
        rng: &mut impl Rng,
    ) -> Self {
        let n = low.len();
        assert!(inputs.windows(2).all(|w| w[0] < w[1]) && inputs.iter().all(|&d| d < n));
        let pairs: Vec<(usize, usize)> = inputs
            .iter()
            .enumerate()
            .flat_map(|(i, &a)| inputs[i + 1..].iter().map(move |&b| (a, b)))
            .collect();
        let p = pairs.len();
        let mut params: Vec<f32> = (0..3 * p)
            .map(|_| cfg.init_std * rng.sample::<f32, _>(StandardNormal))
            .collect();
        params.push(cfg.gamma_init);
        Self {
            n,
            pairs,
            grads: vec![0.0; params.len()],
            adam: FlatAdam::new(params.len(), cfg.lr),
            params,
            scaling: Scaling::from_bounds(low, high),
            low: low.to_vec(),
            high: high.to_vec(),
            cfg: cfg.clone(),
            pos: Ring::new(n, cfg.positive_capacity),
            neg: Ring::new(n, cfg.negative_capacity),
            x: vec![0.0; n],
        }
    }

    /// The parameters (`w¹`, `w²`, `w³` per pair, then γ), for a checkpoint.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Restores what [`GoalNet::params`] returned.
    pub fn load_params(&mut self, p: &[f32]) -> Result<(), String> {
        if p.len() != self.params.len() {
            return Err("goal network: parameter count differs".into());
        }
        self.params.copy_from_slice(p);
        Ok(())
    }

    /// A copy without training data or optimiser state: what proposing sub-goals needs
    /// (the snapshot acting reads while this network trains).
    pub fn proposer(&self) -> Self {
        Self {
            n: self.n,
            pairs: self.pairs.clone(),
            params: self.params.clone(),
            grads: Vec::new(),
            adam: FlatAdam::new(0, self.cfg.lr),
            scaling: self.scaling.clone(),
            low: self.low.clone(),
            high: self.high.clone(),
            cfg: self.cfg.clone(),
            pos: Ring::new(self.n, self.cfg.positive_capacity),
            neg: Ring::new(self.n, self.cfg.negative_capacity),
            x: vec![0.0; self.n],
        }
    }

    /// Sets `w¹_ab, w²_ab, w³_ab` of pair `(a, b)`, `a < b` (oracles and tests).
    pub fn set_pair(&mut self, a: usize, b: usize, w: [f32; 3]) {
        let i = self.pair_index(a, b);
        let p = self.pairs.len();
        self.params[i] = w[0];
        self.params[p + i] = w[1];
        self.params[2 * p + i] = w[2];
    }

    /// Sets every weight to 0 and γ to `gamma`.
    pub fn clear(&mut self, gamma: f32) {
        self.params.iter_mut().for_each(|w| *w = 0.0);
        *self.params.last_mut().unwrap() = gamma;
    }

    fn pair_index(&self, a: usize, b: usize) -> usize {
        self.pairs
            .iter()
            .position(|&p| p == (a, b))
            .unwrap_or_else(|| panic!("({a}, {b}) is not a pair of this network"))
    }

    /// γ.
    pub fn gamma(&self) -> f32 {
        *self.params.last().unwrap()
    }

    /// `Σ (w¹x_a + w²x_b + w³)²` of a scaled observation.
    fn energy(&self, x: &[f32]) -> f32 {
        let p = self.pairs.len();
        let (w1, rest) = self.params.split_at(p);
        let (w2, rest) = rest.split_at(p);
        let w3 = &rest[..p];
        self.pairs
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| {
                let u = w1[i] * x[a] + w2[i] * x[b] + w3[i];
                u * u
            })
            .sum()
    }

    /// `G(o)` (eq. 3.14).
    pub fn value(&mut self, o: &[f32]) -> f32 {
        let mut x = std::mem::take(&mut self.x);
        self.scaling.apply(o, &mut x);
        let g = (-self.gamma() * self.energy(&x)).exp();
        self.x = x;
        g
    }

    /// Adds the first `keep` steps of a trial (`obs` is `steps × n`, targets from
    /// [`targets`]) to the positive and negative samples.
    pub fn add_trial(&mut self, obs: &[f32], targets: &[f32], keep: usize) {
        for (t, &r) in targets.iter().enumerate().take(keep) {
            let o = &obs[t * self.n..(t + 1) * self.n];
            if r > 0.5 {
                self.pos.push(o);
            } else {
                self.neg.push(o);
            }
        }
    }

    /// Positive and negative samples held.
    pub fn samples(&self) -> (usize, usize) {
        (self.pos.len(), self.neg.len())
    }

    /// One gradient step on a class-balanced batch; returns the batch loss, or `None` while
    /// either class is empty. Allocation-free.
    pub fn train_step(&mut self, rng: &mut impl Rng) -> Option<f32> {
        if self.pos.len() == 0 || self.neg.len() == 0 {
            return None;
        }
        let half = (self.cfg.batch_size / 2).max(1);
        self.grads.iter_mut().for_each(|g| *g = 0.0);
        let mut x = std::mem::take(&mut self.x);
        let mut loss = 0.0;
        let inv = 1.0 / (2 * half) as f32;
        for j in 0..2 * half {
            let (ring, r) = if j < half {
                (&self.pos, 1.0)
            } else {
                (&self.neg, 0.0)
            };
            let i = rng.random_range(0..ring.len());
            self.scaling.apply(ring.row(i), &mut x);
            loss += self.accumulate(&x, r, inv);
        }
        self.x = x;
        self.adam.step(&mut self.params, &self.grads);
        let g = self.params.last_mut().unwrap();
        *g = g.max(1e-6);
        Some(loss * inv)
    }

    /// Adds `scale · ∂(G − r)²/∂params` of one sample to the gradients; returns `(G − r)²`.
    fn accumulate(&mut self, x: &[f32], r: f32, scale: f32) -> f32 {
        let p = self.pairs.len();
        let gamma = self.gamma();
        let e = self.energy(x);
        let g = (-gamma * e).exp();
        let d_g = 2.0 * (g - r) * scale;
        // ∂G/∂γ = −E·G; ∂G/∂u = −2γ·u·G.
        self.grads[3 * p] += d_g * (-e * g);
        let k = d_g * (-2.0 * gamma * g);
        for (i, &(a, b)) in self.pairs.iter().enumerate() {
            let u = self.params[i] * x[a] + self.params[p + i] * x[b] + self.params[2 * p + i];
            let du = k * u;
            self.grads[i] += du * x[a];
            self.grads[p + i] += du * x[b];
            self.grads[2 * p + i] += du;
        }
        (g - r) * (g - r)
    }

    /// Runs the configured number of training steps (Table B.1: 100 per trial).
    pub fn train(&mut self, rng: &mut impl Rng) -> Option<f32> {
        let mut last = None;
        for _ in 0..self.cfg.train_iterations {
            last = self.train_step(rng);
        }
        last
    }

    /// The sub-goal of a sub-task over the coordinates `dims` (its task space), started at
    /// `o`: [`GoalNet::propose`] with `free` free, at `dims`, aimed beyond by `delta`
    /// ([`aim_beyond`]) when `aim_beyond` is configured.
    pub fn sub_goal(&self, o: &[f32], free: &[usize], dims: &[usize], delta: f32) -> Vec<f32> {
        let mut star = vec![0.0; o.len()];
        self.propose(o, free, &mut star);
        let mut goal: Vec<f32> = dims.iter().map(|&d| star[d]).collect();
        if self.cfg.aim_beyond {
            let at: Vec<f32> = dims.iter().map(|&d| o[d]).collect();
            aim_beyond(&mut goal, &at, delta);
        }
        goal
    }

    /// The sub-goal observation `o*` (eq. 3.18) into `out`: `G` maximised over the
    /// coordinates in `free`, all others as in `o`; clipped to the bounds.
    pub fn propose(&self, o: &[f32], free: &[usize], out: &mut [f32]) {
        let m = free.len();
        let p = self.pairs.len();
        let mut x = vec![0.0; self.n];
        self.scaling.apply(o, &mut x);
        let mut slot = vec![usize::MAX; self.n];
        for (j, &d) in free.iter().enumerate() {
            slot[d] = j;
        }
        // Normal equations (Σ c cᵀ + λI) v = λ v₀ − Σ κ c over the free coordinates.
        let lambda = self.cfg.ridge;
        let mut a = vec![0.0f64; m * m];
        let mut rhs = vec![0.0f64; m];
        for (j, &d) in free.iter().enumerate() {
            a[j * m + j] += lambda as f64;
            rhs[j] += (lambda * x[d]) as f64;
        }
        for (i, &(ia, ib)) in self.pairs.iter().enumerate() {
            let (w1, w2, w3) = (self.params[i], self.params[p + i], self.params[2 * p + i]);
            let mut kappa = w3 as f64;
            let mut coef: [(usize, f64); 2] = [(usize::MAX, 0.0); 2];
            for (c, (d, w)) in [(ia, w1), (ib, w2)].into_iter().enumerate() {
                if slot[d] == usize::MAX {
                    kappa += (w * x[d]) as f64;
                } else {
                    coef[c] = (slot[d], w as f64);
                }
            }
            for &(r, cr) in &coef {
                if r == usize::MAX {
                    continue;
                }
                rhs[r] -= kappa * cr;
                for &(c, cc) in &coef {
                    if c != usize::MAX {
                        a[r * m + c] += cr * cc;
                    }
                }
            }
        }
        let v = solve(&mut a, &mut rhs, m);
        out.copy_from_slice(o);
        for (j, &d) in free.iter().enumerate() {
            let raw = v[j] as f32 * self.scaling.half[d] + self.scaling.center[d];
            out[d] = raw.clamp(self.low[d], self.high[d]);
        }
    }
}

/// Gaussian elimination with partial pivoting of the symmetric positive definite system
/// (`a` is `m × m`, destroyed); returns the solution.
fn solve(a: &mut [f64], b: &mut [f64], m: usize) -> Vec<f64> {
    for col in 0..m {
        let piv = (col..m)
            .max_by(|&i, &j| a[i * m + col].abs().total_cmp(&a[j * m + col].abs()))
            .unwrap();
        if piv != col {
            for k in 0..m {
                a.swap(col * m + k, piv * m + k);
            }
            b.swap(col, piv);
        }
        let d = a[col * m + col];
        for r in col + 1..m {
            let f = a[r * m + col] / d;
            for k in col..m {
                a[r * m + k] -= f * a[col * m + k];
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = vec![0.0; m];
    for r in (0..m).rev() {
        let s: f64 = (r + 1..m).map(|k| a[r * m + k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r * m + r];
    }
    x
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// A goal 5 away moves 1 further along the line (3, 4) → (3.6, 4.8); one within δ
    /// stays.
    #[test]
    fn aim_beyond_by_hand() {
        let mut g = [4.0, 6.0];
        assert!(aim_beyond(&mut g, &[1.0, 2.0], 1.0));
        assert!(
            (g[0] - 4.6).abs() < 1e-6 && (g[1] - 6.8).abs() < 1e-6,
            "{g:?}"
        );
        let mut g = [1.5, 2.5];
        assert!(!aim_beyond(&mut g, &[1.0, 2.0], 1.0));
        assert_eq!(g, [1.5, 2.5]);
    }

    /// Eq. 3.16–3.17 by hand: a surprise at step 2 while ℓ ran, a switch at step 4 and
    /// success of k: r = (0, 0, 1, 0, 1, 0), keep the first three steps.
    #[test]
    fn targets_by_hand() {
        let mut r = Vec::new();
        let s = [false, false, true, false, false, false];
        assert_eq!(targets(Some(4), true, &s, &mut r), 3);
        assert_eq!(r, vec![0.0, 0.0, 1.0, 0.0, 1.0, 0.0]);
        // Switch without success of k: only the surprise counts; min(1, ·) caps 1 + 1.
        assert_eq!(targets(Some(4), false, &s, &mut r), 3);
        assert_eq!(r, vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        let s2 = [false, false, false, false, true, false];
        assert_eq!(targets(Some(4), true, &s2, &mut r), 5);
        assert_eq!(r[4], 1.0);
        // Nothing positive: all steps are negatives.
        assert_eq!(targets(None, true, &[false; 4], &mut r), 4);
        assert_eq!(r, vec![0.0; 4]);
    }

    /// Steps act for a task when its skill ran, or (with `credit_moved`) when its entity
    /// moved under another skill: 4 steps, 3 tasks, skill 1 runs steps 0–1, skill 2 steps
    /// 2–3; task 0's entity moves in steps 1 and 2, task 2's in step 3.
    #[test]
    fn steps_act_for_the_running_skill_and_the_moved_entities() {
        let running = [1, 1, 2, 2];
        #[rustfmt::skip]
        let moved = [
            false, true, false,
            true, true, false,
            true, false, true,
            false, false, true,
        ];
        let mut out = Vec::new();
        assert!(!acting_steps(0, 3, &running, &moved, false, &mut out));
        assert_eq!(out, vec![false; 4]);
        assert!(acting_steps(0, 3, &running, &moved, true, &mut out));
        assert_eq!(out, vec![false, true, true, false]);
        assert!(acting_steps(1, 3, &running, &moved, false, &mut out));
        assert_eq!(out, vec![true, true, false, false]);
        assert!(acting_steps(2, 3, &running, &moved, true, &mut out));
        assert_eq!(out, vec![false, false, true, true]);
    }

    fn unit_net(n: usize) -> GoalNet {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let low = vec![-1.0; n];
        let high = vec![1.0; n];
        let mut g = GoalNet::new(&low, &high, &GoalNetConfig::default(), &mut rng);
        g.clear(0.5);
        g
    }

    /// Eq. 3.14 and 3.18 by hand on (x⁰, y⁰, x¹, y¹) with the oracle of Fig. 3.12: w¹ = 1,
    /// w² = −1 on (x⁰, x¹) and (y⁰, y¹), so G = exp(−γ‖o⁰ − o¹‖²) and the best robot
    /// position is the forklift's.
    #[test]
    fn value_and_subgoal_by_hand() {
        let mut g = unit_net(4);
        g.set_pair(0, 2, [1.0, -1.0, 0.0]);
        g.set_pair(1, 3, [1.0, -1.0, 0.0]);
        let o = [0.5, 0.0, -0.5, 0.25];
        let want = (-0.5f32 * (1.0 + 0.0625)).exp();
        assert!((g.value(&o) - want).abs() < 1e-6);
        let mut star = [0.0; 4];
        g.propose(&o, &[0, 1], &mut star);
        assert!(
            (star[0] + 0.5).abs() < 3e-3 && (star[1] - 0.25).abs() < 3e-3,
            "{star:?}"
        );
        assert_eq!(&star[2..], &o[2..], "fixed coordinates stay");
        // An offset w³ = 0.2 on (x⁰, x¹): x⁰ − x¹ + 0.2 = 0 → x⁰ = −0.7.
        g.set_pair(0, 2, [1.0, -1.0, 0.2]);
        g.propose(&o, &[0, 1], &mut star);
        assert!((star[0] + 0.7).abs() < 3e-3, "{star:?}");
        // Coordinates G ignores stay where they are (ridge).
        g.propose(&o, &[0, 1, 3], &mut star);
        assert!((star[1] - star[3]).abs() < 1e-3);
    }

    /// The analytic gradient of the loss against central differences.
    #[test]
    fn gradient_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut g = GoalNet::new(
            &[-1.0; 3],
            &[1.0; 3],
            &GoalNetConfig {
                init_std: 0.5,
                ..GoalNetConfig::default()
            },
            &mut rng,
        );
        let x = [0.3f32, -0.6, 0.9];
        g.grads.iter_mut().for_each(|v| *v = 0.0);
        g.accumulate(&x, 1.0, 1.0);
        let analytic = g.grads.clone();
        for (i, &an) in analytic.iter().enumerate() {
            let h = 1e-3;
            let orig = g.params[i];
            g.params[i] = orig + h;
            let lp = (-g.gamma() * g.energy(&x)).exp() - 1.0;
            g.params[i] = orig - h;
            let lm = (-g.gamma() * g.energy(&x)).exp() - 1.0;
            g.params[i] = orig;
            let fd = (lp * lp - lm * lm) / (2.0 * h);
            assert!((fd - an).abs() < 2e-3, "{i}: {fd} vs {an}");
        }
    }

    /// Positives "robot at the forklift", negatives anywhere: after training, the proposed
    /// robot goal is near the forklift.
    #[test]
    fn learns_the_relation_from_few_positives() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let cfg = GoalNetConfig {
            lr: 1e-2,
            train_iterations: 1500,
            ..GoalNetConfig::default()
        };
        let mut g = GoalNet::new(&[-10.0; 4], &[10.0; 4], &cfg, &mut rng);
        let mut obs = Vec::new();
        let mut r = Vec::new();
        for _ in 0..12 {
            let f = [rng.random_range(-9.0..9.0), rng.random_range(-9.0..9.0)];
            obs.extend([f[0], f[1], f[0], f[1]]);
        }
        r.extend(std::iter::repeat_n(1.0, 12));
        for _ in 0..500 {
            for _ in 0..4 {
                obs.push(rng.random_range(-9.0..9.0));
            }
        }
        r.extend(std::iter::repeat_n(0.0, 500));
        g.add_trial(&obs, &r, r.len());
        assert_eq!(g.samples(), (12, 500));
        g.train(&mut rng);
        let mut err = 0.0;
        for _ in 0..20 {
            let o = [
                rng.random_range(-9.0..9.0),
                rng.random_range(-9.0..9.0),
                rng.random_range(-9.0..9.0),
                rng.random_range(-9.0..9.0),
            ];
            let mut star = [0.0; 4];
            g.propose(&o, &[0, 1], &mut star);
            err += ((star[0] - o[2]).powi(2) + (star[1] - o[3]).powi(2)).sqrt() / 20.0;
        }
        assert!(
            err < 1.0,
            "mean distance of the proposal from the forklift: {err}"
        );
    }

    /// Tasks over the coordinates {0} and {2} of three: with `task_spaces` inputs the one
    /// pair is (0, 2), and the third coordinate changes neither `G` nor the sub-goal, which
    /// keeps it where it is; with `observation` inputs all three pairs are there.
    #[test]
    fn inputs_restrict_the_pairs() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut cfg = GoalNetConfig {
            inputs: GoalInputs::Observation,
            ..GoalNetConfig::default()
        };
        let dims = [vec![0], vec![2]];
        let g = GoalNet::for_tasks(&[-1.0; 3], &[1.0; 3], &dims, &cfg, &mut rng);
        assert_eq!(g.params().len(), 3 * 3 + 1);
        cfg.inputs = GoalInputs::TaskSpaces;
        let mut g = GoalNet::for_tasks(&[-1.0; 3], &[1.0; 3], &dims, &cfg, &mut rng);
        assert_eq!(g.params().len(), 3 + 1);
        g.clear(0.5);
        g.set_pair(0, 2, [1.0, -1.0, 0.0]);
        let v = g.value(&[0.5, 0.0, -0.5]);
        assert!((v - (-0.5f32).exp()).abs() < 1e-6);
        assert_eq!(g.value(&[0.5, 0.9, -0.5]), v);
        let mut star = [0.0; 3];
        g.propose(&[0.5, 0.9, -0.5], &[0, 1], &mut star);
        assert!(
            (star[0] + 0.5).abs() < 3e-3 && (star[1] - 0.9).abs() < 3e-3,
            "{star:?}"
        );
        let set = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            g.set_pair(0, 1, [1.0, 1.0, 1.0])
        }));
        assert!(set.is_err(), "(0, 1) is not a pair of this network");
    }
}
