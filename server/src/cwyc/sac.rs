//! Goal-conditioned soft actor-critic skills, one per task space (thesis 3.2.6, Table B.1 (C)):
//! SAC with a state-value network (Haarnoja et al. 2018, the variant with π, Q and V of
//! Table B.1), two Q networks (the minimum is used), a Polyak-averaged target V, a
//! tanh-squashed Gaussian policy, fixed temperature expressed as the reward scale, a uniform
//! action prior and the regulariser `reg·½(μ² + log σ²)` on the policy's outputs.
//!
//! The input is `[o, g]`, each coordinate scaled into `[−1, 1]` by the observation bounds
//! (the goal by its task's coordinates). The skill's reward is eq. 3.2 in those scaled
//! goal units, `−Σ_d ((o_d − g_d)/h_d)²` ([`SacSkill::reward`]): the thesis' squared
//! distance divided by the half-range squared (100 on Warehouse), which keeps Q small enough
//! for the learning rate of Table B.1. A transition that reaches the goal (eq. 3.19) is
//! terminal. Actions are stored in `[−1, 1]` and mapped affinely to the action bounds.
//!
//! All networks are kernel [`Mlp`]s trained with [`AdamW`] (no weight decay); an update
//! reuses its buffers, so after the first it allocates nothing itself (the sgemm packing
//! buffers inside `matrixmultiply` excepted, as everywhere in the kernel).

use foresight_proto::Activation;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::net::{input_grad, soft_update, GradScratch, MlpWeights};
use super::Scaling;
use crate::model::kernel::{AdamW, Mlp, MlpBuffers, TrainCache};

/// SAC parameters (Table B.1 (C)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    /// Adam learning rate of every network.
    pub lr: f32,
    /// Batch size.
    pub batch_size: usize,
    /// Discount γ.
    pub discount: f32,
    /// Reward scale (the inverse temperature).
    pub reward_scale: f32,
    /// Polyak weight τ of the target V.
    pub tau: f32,
    /// Updates between target updates.
    pub target_interval: u32,
    /// Transitions kept per skill (oldest dropped; grown as filled).
    pub buffer_size: usize,
    /// Hidden layers of π, Q and V.
    pub layers: usize,
    /// Width of the hidden layers.
    pub layer_size: usize,
    /// Policy output regulariser.
    pub reg: f32,
    /// Updates per trial.
    pub train_iterations: usize,
    /// Bounds of the policy's log standard deviation.
    pub log_std_min: f32,
    /// Upper bound of the policy's log standard deviation.
    pub log_std_max: f32,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            lr: 3e-4,
            batch_size: 64,
            discount: 0.99,
            reward_scale: 5.0,
            tau: 5e-3,
            target_interval: 1,
            buffer_size: 1_000_000,
            layers: 2,
            layer_size: 256,
            reg: 1e-3,
            train_iterations: 200,
            log_std_min: -20.0,
            log_std_max: 2.0,
        }
    }
}

/// Statistics of one update.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SacStats {
    /// Mean squared TD error of Q₁.
    pub q_loss: f32,
    /// Mean squared error of V.
    pub v_loss: f32,
    /// Mean `log π − min Q` (the policy loss without the regulariser).
    pub pi_loss: f32,
    /// Mean `log π` of the sampled actions.
    pub log_prob: f32,
}

/// The replay of one skill: rows of scaled inputs, actions in `[−1, 1]`, rewards, ends.
#[derive(Debug, Clone, Default)]
struct Replay {
    x: Vec<f32>,
    x2: Vec<f32>,
    a: Vec<f32>,
    r: Vec<f32>,
    done: Vec<f32>,
    next: usize,
}

/// Buffers of one update, sized by the batch.
#[derive(Debug, Clone, Default)]
struct Work {
    bx: Vec<f32>,
    bx2: Vec<f32>,
    ba: Vec<f32>,
    br: Vec<f32>,
    bd: Vec<f32>,
    eps: Vec<f32>,
    act: Vec<f32>,
    logp: Vec<f32>,
    qin: Vec<f32>,
    vt: Vec<f32>,
    target: Vec<f32>,
    d1: Vec<f32>,
    d2: Vec<f32>,
    d_in1: Vec<f32>,
    d_in2: Vec<f32>,
    d_pi: Vec<f32>,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    c_pi: TrainCache,
    c_q1p: TrainCache,
    c_q2p: TrainCache,
    c_q: TrainCache,
    c_v: TrainCache,
    scratch: GradScratch,
}

/// Buffers for [`SacSkill::act`], one per acting thread.
#[derive(Debug, Clone, Default)]
pub struct ActScratch {
    x: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    out: Vec<f32>,
}

/// The acting part of a [`SacSkill`]: its policy network and scalings, without critics,
/// optimisers or replay ([`SacSkill::actor`]).
#[derive(Debug, Clone)]
pub struct SacActor {
    pi: Mlp,
    obs: Scaling,
    goal: Scaling,
    act_low: Vec<f32>,
    act_high: Vec<f32>,
    layer_size: usize,
    log_std: (f32, f32),
}

impl SacActor {
    /// As [`SacSkill::act`] of the skill it was copied from.
    pub fn act(
        &self,
        obs: &[f32],
        goal: &[f32],
        deterministic: bool,
        rng: &mut impl Rng,
        s: &mut ActScratch,
        out: &mut [f32],
    ) {
        self.view().act(obs, goal, deterministic, rng, s, out)
    }

    fn view(&self) -> ActorView<'_> {
        ActorView {
            pi: &self.pi,
            obs: &self.obs,
            goal: &self.goal,
            act_low: &self.act_low,
            act_high: &self.act_high,
            layer_size: self.layer_size,
            log_std: self.log_std,
        }
    }
}

/// What acting reads, borrowed from a skill or an actor (one body for both).
struct ActorView<'a> {
    pi: &'a Mlp,
    obs: &'a Scaling,
    goal: &'a Scaling,
    act_low: &'a [f32],
    act_high: &'a [f32],
    layer_size: usize,
    log_std: (f32, f32),
}

impl ActorView<'_> {
    fn act(
        &self,
        obs: &[f32],
        goal: &[f32],
        deterministic: bool,
        rng: &mut impl Rng,
        s: &mut ActScratch,
        out: &mut [f32],
    ) {
        let (no, a) = (self.obs.dim(), self.act_low.len());
        let n = no + self.goal.dim();
        let h = self.layer_size.max(1);
        s.x.resize(n, 0.0);
        s.a.resize(h, 0.0);
        s.b.resize(h, 0.0);
        s.out.resize(2 * a, 0.0);
        self.obs.apply(obs, &mut s.x[..no]);
        self.goal.apply(goal, &mut s.x[no..]);
        self.pi.forward(1, &s.x, &mut s.a, &mut s.b, &mut s.out);
        for (k, o) in out.iter_mut().enumerate().take(a) {
            let mu = s.out[k];
            let u = if deterministic {
                mu
            } else {
                let ls = s.out[a + k].clamp(self.log_std.0, self.log_std.1);
                mu + ls.exp() * rng.sample::<f32, _>(StandardNormal)
            };
            let t = u.tanh();
            let (lo, hi) = (self.act_low[k], self.act_high[k]);
            *o = lo + (t + 1.0) * 0.5 * (hi - lo);
        }
    }
}

/// One goal-conditioned skill `π^T(o, g^T)` with its critics and replay.
#[derive(Debug, Clone)]
pub struct SacSkill {
    cfg: SacConfig,
    obs: Scaling,
    goal: Scaling,
    goal_dims: Vec<usize>,
    act_low: Vec<f32>,
    act_high: Vec<f32>,
    pi: Mlp,
    q1: Mlp,
    q2: Mlp,
    v: Mlp,
    v_target: Mlp,
    opt_pi: AdamW,
    opt_q1: AdamW,
    opt_q2: AdamW,
    opt_v: AdamW,
    g_pi: MlpBuffers,
    g_q1: MlpBuffers,
    g_q2: MlpBuffers,
    g_v: MlpBuffers,
    replay: Replay,
    work: Work,
    updates: u64,
}

impl SacSkill {
    /// A skill for the task space `goal_dims` of observations bounded by
    /// `obs_low..obs_high`, actions bounded by `act_low..act_high`.
    pub fn new(
        obs_low: &[f32],
        obs_high: &[f32],
        goal_dims: &[usize],
        act_low: &[f32],
        act_high: &[f32],
        cfg: &SacConfig,
        rng: &mut impl Rng,
    ) -> Self {
        let n = obs_low.len() + goal_dims.len();
        let a = act_low.len();
        let hidden = vec![cfg.layer_size; cfg.layers];
        let sizes = |i: usize, o: usize| -> Vec<usize> {
            let mut s = vec![i];
            s.extend(&hidden);
            s.push(o);
            s
        };
        let pi = Mlp::new(&sizes(n, 2 * a), Activation::Relu, rng);
        let q1 = Mlp::new(&sizes(n + a, 1), Activation::Relu, rng);
        let q2 = Mlp::new(&sizes(n + a, 1), Activation::Relu, rng);
        let v = Mlp::new(&sizes(n, 1), Activation::Relu, rng);
        let gl: Vec<f32> = goal_dims.iter().map(|&d| obs_low[d]).collect();
        let gh: Vec<f32> = goal_dims.iter().map(|&d| obs_high[d]).collect();
        Self {
            opt_pi: AdamW::new(&pi, cfg.lr, 0.0),
            opt_q1: AdamW::new(&q1, cfg.lr, 0.0),
            opt_q2: AdamW::new(&q2, cfg.lr, 0.0),
            opt_v: AdamW::new(&v, cfg.lr, 0.0),
            g_pi: MlpBuffers::zeros_like(&pi),
            g_q1: MlpBuffers::zeros_like(&q1),
            g_q2: MlpBuffers::zeros_like(&q2),
            g_v: MlpBuffers::zeros_like(&v),
            v_target: v.clone(),
            pi,
            q1,
            q2,
            v,
            cfg: cfg.clone(),
            obs: Scaling::from_bounds(obs_low, obs_high),
            goal: Scaling::from_bounds(&gl, &gh),
            goal_dims: goal_dims.to_vec(),
            act_low: act_low.to_vec(),
            act_high: act_high.to_vec(),
            replay: Replay::default(),
            work: Work::default(),
            updates: 0,
        }
    }

    fn in_dim(&self) -> usize {
        self.obs.dim() + self.goal.dim()
    }

    fn act_dim(&self) -> usize {
        self.act_low.len()
    }

    fn input(&self, obs: &[f32], goal: &[f32], x: &mut [f32]) {
        let n = self.obs.dim();
        self.obs.apply(obs, &mut x[..n]);
        self.goal.apply(goal, &mut x[n..]);
    }

    /// The skill's reward for reaching `next_obs` with goal `goal` (eq. 3.2 in scaled units).
    pub fn reward(&self, next_obs: &[f32], goal: &[f32]) -> f32 {
        -self
            .goal_dims
            .iter()
            .enumerate()
            .map(|(j, &d)| ((next_obs[d] - goal[j]) / self.goal.half[j]).powi(2))
            .sum::<f32>()
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.replay.r.len()
    }

    /// Whether the replay is empty.
    pub fn is_empty(&self) -> bool {
        self.replay.r.is_empty()
    }

    /// Updates done.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Stores a transition taken towards `goal` (the action in the environment's bounds);
    /// `done` when it reached the goal.
    pub fn push(
        &mut self,
        obs: &[f32],
        goal: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        done: bool,
    ) {
        let (n, a) = (self.in_dim(), self.act_dim());
        let cap = self.cfg.buffer_size.max(1);
        let row = if self.len() < cap {
            let r = &mut self.replay;
            r.x.resize(r.x.len() + n, 0.0);
            r.x2.resize(r.x2.len() + n, 0.0);
            r.a.resize(r.a.len() + a, 0.0);
            r.r.push(0.0);
            r.done.push(0.0);
            r.r.len() - 1
        } else {
            self.replay.next
        };
        self.replay.next = (row + 1) % cap;
        let mut x = std::mem::take(&mut self.replay.x);
        self.input(obs, goal, &mut x[row * n..(row + 1) * n]);
        self.replay.x = x;
        let mut x2 = std::mem::take(&mut self.replay.x2);
        self.input(next_obs, goal, &mut x2[row * n..(row + 1) * n]);
        self.replay.x2 = x2;
        for (k, &act) in action.iter().enumerate().take(a) {
            let (lo, hi) = (self.act_low[k], self.act_high[k]);
            let u = if hi > lo {
                2.0 * (act - lo) / (hi - lo) - 1.0
            } else {
                0.0
            };
            self.replay.a[row * a + k] = u.clamp(-1.0, 1.0);
        }
        self.replay.r[row] = reward;
        self.replay.done[row] = done as u8 as f32;
    }

    /// An action for `obs` towards `goal` into `out` (environment bounds): the mean when
    /// `deterministic`, else a sample.
    pub fn act(
        &self,
        obs: &[f32],
        goal: &[f32],
        deterministic: bool,
        rng: &mut impl Rng,
        s: &mut ActScratch,
        out: &mut [f32],
    ) {
        self.view().act(obs, goal, deterministic, rng, s, out)
    }

    fn view(&self) -> ActorView<'_> {
        ActorView {
            pi: &self.pi,
            obs: &self.obs,
            goal: &self.goal,
            act_low: &self.act_low,
            act_high: &self.act_high,
            layer_size: self.cfg.layer_size,
            log_std: (self.cfg.log_std_min, self.cfg.log_std_max),
        }
    }

    /// The skill's networks and update count, for a checkpoint (optimiser moments and the
    /// replay are not part of it).
    pub fn weights(&self) -> (Vec<MlpWeights>, u64) {
        let nets = [&self.pi, &self.q1, &self.q2, &self.v, &self.v_target];
        (
            nets.iter().map(|m| MlpWeights::of(m)).collect(),
            self.updates,
        )
    }

    /// Restores what [`SacSkill::weights`] returned.
    pub fn load_weights(&mut self, nets: &[MlpWeights], updates: u64) -> Result<(), String> {
        if nets.len() != 5 {
            return Err(format!(
                "a skill has 5 networks, the checkpoint {}",
                nets.len()
            ));
        }
        let mine = [
            &mut self.pi,
            &mut self.q1,
            &mut self.q2,
            &mut self.v,
            &mut self.v_target,
        ];
        for (w, m) in nets.iter().zip(mine) {
            w.load_into(m)?;
        }
        self.updates = updates;
        Ok(())
    }

    /// A copy of the acting part alone (the policy network and its scalings), for the
    /// snapshot acting reads while this skill trains.
    pub fn actor(&self) -> SacActor {
        let v = self.view();
        SacActor {
            pi: v.pi.clone(),
            obs: v.obs.clone(),
            goal: v.goal.clone(),
            act_low: v.act_low.to_vec(),
            act_high: v.act_high.to_vec(),
            layer_size: v.layer_size,
            log_std: v.log_std,
        }
    }

    fn size_work(&mut self) {
        let b = self.cfg.batch_size.max(1);
        let (n, a) = (self.in_dim(), self.act_dim());
        let h = self.cfg.layer_size.max(1);
        let w = &mut self.work;
        w.bx.resize(b * n, 0.0);
        w.bx2.resize(b * n, 0.0);
        w.ba.resize(b * a, 0.0);
        w.br.resize(b, 0.0);
        w.bd.resize(b, 0.0);
        w.eps.resize(b * a, 0.0);
        w.act.resize(b * a, 0.0);
        w.logp.resize(b, 0.0);
        w.qin.resize(b * (n + a), 0.0);
        w.vt.resize(b, 0.0);
        w.target.resize(b, 0.0);
        w.d1.resize(b, 0.0);
        w.d2.resize(b, 0.0);
        w.d_in1.resize(b * (n + a), 0.0);
        w.d_in2.resize(b * (n + a), 0.0);
        w.d_pi.resize(b * 2 * a, 0.0);
        w.buf_a.resize(b * h, 0.0);
        w.buf_b.resize(b * h, 0.0);
    }

    /// One SAC update on a random batch; `None` while the replay holds fewer transitions
    /// than a batch.
    pub fn update(&mut self, rng: &mut impl Rng) -> Option<SacStats> {
        let b = self.cfg.batch_size.max(1);
        let len = self.len();
        if len < b {
            return None;
        }
        self.size_work();
        let (n, a) = (self.in_dim(), self.act_dim());
        let cfg = self.cfg.clone();
        let Self {
            pi,
            q1,
            q2,
            v,
            v_target,
            opt_pi,
            opt_q1,
            opt_q2,
            opt_v,
            g_pi,
            g_q1,
            g_q2,
            g_v,
            replay,
            work: w,
            ..
        } = self;
        for j in 0..b {
            let i = rng.random_range(0..len);
            w.bx[j * n..(j + 1) * n].copy_from_slice(&replay.x[i * n..(i + 1) * n]);
            w.bx2[j * n..(j + 1) * n].copy_from_slice(&replay.x2[i * n..(i + 1) * n]);
            w.ba[j * a..(j + 1) * a].copy_from_slice(&replay.a[i * a..(i + 1) * a]);
            w.br[j] = replay.r[i];
            w.bd[j] = replay.done[i];
        }
        let inv_b = 1.0 / b as f32;
        let half_ln_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();

        // Policy sample a = tanh(μ + σε) and its log-probability.
        pi.forward_train(b, &w.bx, &mut w.c_pi);
        for j in 0..b {
            let mut lp = 0.0;
            for k in 0..a {
                let mu = w.c_pi.out[j * 2 * a + k];
                let ls = w.c_pi.out[j * 2 * a + a + k].clamp(cfg.log_std_min, cfg.log_std_max);
                let e: f32 = rng.sample(StandardNormal);
                let t = (mu + ls.exp() * e).tanh();
                w.eps[j * a + k] = e;
                w.act[j * a + k] = t;
                lp += -0.5 * e * e - ls - half_ln_2pi - (1.0 - t * t + 1e-6).ln();
            }
            w.logp[j] = lp;
            w.qin[j * (n + a)..j * (n + a) + n].copy_from_slice(&w.bx[j * n..(j + 1) * n]);
            w.qin[j * (n + a) + n..(j + 1) * (n + a)].copy_from_slice(&w.act[j * a..(j + 1) * a]);
        }
        q1.forward_train(b, &w.qin, &mut w.c_q1p);
        q2.forward_train(b, &w.qin, &mut w.c_q2p);

        // V towards min Q(s, ã) − log π(ã|s).
        v.forward_train(b, &w.bx, &mut w.c_v);
        let mut stats = SacStats::default();
        for j in 0..b {
            let qmin = w.c_q1p.out[j].min(w.c_q2p.out[j]);
            let e = w.c_v.out[j] - (qmin - w.logp[j]);
            stats.v_loss += e * e * inv_b;
            stats.pi_loss += (w.logp[j] - qmin) * inv_b;
            stats.log_prob += w.logp[j] * inv_b;
            w.d1[j] = e * inv_b;
        }
        v.backward(&mut w.c_v, &mut w.d1, g_v);
        opt_v.step(v, g_v);

        // Policy: ∂/∂θ mean(log π − min Q) + reg·½·mean(μ² + log σ²), reparameterised.
        for j in 0..b {
            let first = w.c_q1p.out[j] <= w.c_q2p.out[j];
            w.d1[j] = if first { 1.0 } else { 0.0 };
            w.d2[j] = 1.0 - w.d1[j];
        }
        input_grad(q1, &w.c_q1p, b, &w.d1, &mut w.scratch, &mut w.d_in1);
        input_grad(q2, &w.c_q2p, b, &w.d2, &mut w.scratch, &mut w.d_in2);
        let reg = cfg.reg * inv_b / a as f32;
        for j in 0..b {
            for k in 0..a {
                let col = j * (n + a) + n + k;
                let dq = w.d_in1[col] + w.d_in2[col];
                let t = w.act[j * a + k];
                let dlogp_dt = 2.0 * t / (1.0 - t * t + 1e-6);
                let du = (dlogp_dt - dq) * (1.0 - t * t) * inv_b;
                let mu = w.c_pi.out[j * 2 * a + k];
                let raw_ls = w.c_pi.out[j * 2 * a + a + k];
                let ls = raw_ls.clamp(cfg.log_std_min, cfg.log_std_max);
                w.d_pi[j * 2 * a + k] = du + reg * mu;
                w.d_pi[j * 2 * a + a + k] = if raw_ls == ls {
                    -inv_b + du * ls.exp() * w.eps[j * a + k] + reg * ls
                } else {
                    0.0
                };
            }
        }
        pi.backward(&mut w.c_pi, &mut w.d_pi, g_pi);
        opt_pi.step(pi, g_pi);

        // Q towards scale·r + γ(1 − done)·V̄(s').
        v_target.forward(b, &w.bx2, &mut w.buf_a, &mut w.buf_b, &mut w.vt);
        for j in 0..b {
            w.target[j] = cfg.reward_scale * w.br[j] + cfg.discount * (1.0 - w.bd[j]) * w.vt[j];
            w.qin[j * (n + a)..j * (n + a) + n].copy_from_slice(&w.bx[j * n..(j + 1) * n]);
            w.qin[j * (n + a) + n..(j + 1) * (n + a)].copy_from_slice(&w.ba[j * a..(j + 1) * a]);
        }
        for (q, opt, g, is_first) in [
            (&mut *q1, opt_q1, g_q1, true),
            (&mut *q2, opt_q2, g_q2, false),
        ] {
            q.forward_train(b, &w.qin, &mut w.c_q);
            for j in 0..b {
                let e = w.c_q.out[j] - w.target[j];
                if is_first {
                    stats.q_loss += e * e * inv_b;
                }
                w.d1[j] = e * inv_b;
            }
            q.backward(&mut w.c_q, &mut w.d1, g);
            opt.step(q, g);
        }

        self.updates += 1;
        if self
            .updates
            .is_multiple_of(cfg.target_interval.max(1) as u64)
        {
            soft_update(&mut self.v_target, &self.v, cfg.tau);
        }
        Some(stats)
    }

    /// The configured number of updates (Table B.1: 200 per trial); the last statistics.
    pub fn train(&mut self, rng: &mut impl Rng) -> Option<SacStats> {
        let mut last = None;
        for _ in 0..self.cfg.train_iterations {
            last = self.update(rng);
        }
        last
    }
}

/// Whether the coordinates `dims` of `obs` are within `delta` of `goal` (eq. 3.19).
pub fn reached(obs: &[f32], dims: &[usize], goal: &[f32], delta: f32) -> bool {
    dims.iter()
        .zip(goal)
        .map(|(&d, &g)| (obs[d] - g).powi(2))
        .sum::<f32>()
        <= delta * delta
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// A 2-D point in `[−1, 1]²` moved by `0.15·a` per step towards a random goal; an episode
    /// ends at the goal (within 0.1) or after 25 steps.
    fn episode(
        skill: &mut SacSkill,
        rng: &mut ChaCha8Rng,
        mode: Mode,
        scratch: &mut ActScratch,
    ) -> bool {
        let mut o = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let g = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let mut a = [0.0f32; 2];
        for _ in 0..25 {
            match mode {
                Mode::Random => a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)],
                Mode::Explore => skill.act(&o, &g, false, rng, scratch, &mut a),
                Mode::Greedy => skill.act(&o, &g, true, rng, scratch, &mut a),
            }
            let next = [
                (o[0] + 0.15 * a[0]).clamp(-1.0, 1.0),
                (o[1] + 0.15 * a[1]).clamp(-1.0, 1.0),
            ];
            let done = reached(&next, &[0, 1], &g, 0.1);
            if !matches!(mode, Mode::Greedy) {
                let r = skill.reward(&next, &g);
                skill.push(&o, &g, &a, r, &next, done);
                skill.update(rng);
            }
            o = next;
            if done {
                return true;
            }
        }
        false
    }

    #[derive(Clone, Copy)]
    enum Mode {
        Random,
        Explore,
        Greedy,
    }

    /// The skill learns to reach goals: greedy success after 6000 updates is far above the
    /// random policy's (measured: 93 against 18 of 200).
    #[test]
    fn skill_learns_to_reach_goals() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let cfg = SacConfig {
            layer_size: 64,
            lr: 1e-3,
            ..SacConfig::default()
        };
        let mut skill = SacSkill::new(
            &[-1.0; 2],
            &[1.0; 2],
            &[0, 1],
            &[-1.0; 2],
            &[1.0; 2],
            &cfg,
            &mut rng,
        );
        let mut s = ActScratch::default();
        let random = (0..200)
            .filter(|_| episode(&mut skill, &mut rng, Mode::Random, &mut s))
            .count();
        let mut steps = 0;
        while skill.updates() < 6000 {
            episode(&mut skill, &mut rng, Mode::Explore, &mut s);
            steps += 1;
            assert!(steps < 10_000);
        }
        let greedy = (0..200)
            .filter(|_| episode(&mut skill, &mut rng, Mode::Greedy, &mut s))
            .count();
        assert!(
            greedy > 60 && greedy > 3 * random,
            "greedy {greedy}/200, random {random}/200"
        );
    }

    /// Reward (eq. 3.2 in scaled units), termination (eq. 3.19) and the replay's action
    /// mapping by hand.
    #[test]
    fn reward_and_replay_by_hand() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut skill = SacSkill::new(
            &[-10.0, -10.0, 0.0],
            &[10.0, 10.0, 1.0],
            &[0, 1],
            &[0.0],
            &[4.0],
            &SacConfig {
                buffer_size: 2,
                layer_size: 8,
                ..SacConfig::default()
            },
            &mut rng,
        );
        // (3 − 1)² + (−4 − 0)² = 20 → /100 = 0.2.
        assert!((skill.reward(&[3.0, -4.0, 0.5], &[1.0, 0.0]) + 0.2).abs() < 1e-6);
        assert!(reached(&[1.6, 0.8, 0.0], &[0, 1], &[1.0, 0.0], 1.0));
        assert!(!reached(&[1.7, 0.8, 0.0], &[0, 1], &[1.0, 0.0], 1.0));
        for (i, act) in [0.0f32, 4.0, 3.0].into_iter().enumerate() {
            skill.push(&[0.0; 3], &[0.0; 2], &[act], -(i as f32), &[0.0; 3], false);
        }
        // Capacity 2: the third transition replaced the first.
        assert_eq!(skill.len(), 2);
        assert_eq!(skill.replay.a, vec![0.5, 1.0]);
        assert_eq!(skill.replay.r, vec![-2.0, -1.0]);
        // Inputs are scaled: o = (0, 0, 0) → (0, 0, −1), goal (0, 0) → (0, 0).
        assert_eq!(&skill.replay.x[..5], &[0.0, 0.0, -1.0, 0.0, 0.0]);
        let mut out = [0.0];
        skill.act(
            &[0.0; 3],
            &[0.0; 2],
            true,
            &mut rng,
            &mut ActScratch::default(),
            &mut out,
        );
        assert!((0.0..=4.0).contains(&out[0]));
    }
}
