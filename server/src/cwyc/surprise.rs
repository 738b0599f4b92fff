//! The forward model and the surprise signal (thesis 3.2.2, eq. 3.6–3.8).
//!
//! [`ForwardModel`]: an MLP `f(o_t, a_t) → o_{t+1}` (Table B.1 (D): layers of 100, lr 1e-4,
//! batch 64, 100 iterations per trial) on the kernel, predicting the scaled change of the
//! observation. Its error per task space is `e^T(t) = ‖f(o_t, a_t)^T − o_{t+1}^T‖²`
//! (eq. 3.6 restricted to the coordinates of `T`).
//!
//! [`SurpriseDetector`]: per task, the time derivative `Δe^T(t) = e^T(t) − e^T(t − 1)` is
//! taken to be Gaussian (eq. 3.8); a step is surprising when `|Δe^T| > μ^T + θσ^T` (eq. 3.7,
//! θ = 5). The moments are those of all derivatives seen before the step (a step does not
//! raise its own threshold): exact while fewer than `moment_window` have been seen, then an
//! exponential average with weight `1/moment_window`, so the threshold follows the model as
//! it improves. No step is surprising before `warmup` derivatives have been seen.
//!
//! **Gate (a choice beyond the thesis):** an untrained model's error falls steeply and
//! unevenly, so every early step would look surprising. The detector stays closed until the
//! model has *settled* ([`ForwardModel::settled`]: at least `settle_updates` updates, and a
//! trial's mean training loss within `settle_tol` of the previous trial's); it then starts
//! its moments afresh ([`SurpriseDetector::gate`]).

use foresight_proto::Activation;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::net::MlpWeights;
use super::Scaling;
use crate::model::kernel::{AdamW, Mlp, MlpBuffers, TrainCache};

/// Forward-model and surprise parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurpriseConfig {
    /// θ: the confidence interval in standard deviations.
    pub theta: f32,
    /// Hidden layers of the forward model.
    pub layers: usize,
    /// Width of each hidden layer.
    pub layer_size: usize,
    /// Adam learning rate.
    pub lr: f32,
    /// Batch size.
    pub batch_size: usize,
    /// Updates per trial.
    pub train_iterations: usize,
    /// Transitions kept for training (oldest dropped).
    pub buffer_size: usize,
    /// Derivatives over which the moments are exact before they become an exponential
    /// average.
    pub moment_window: u64,
    /// Derivatives seen before any step may be surprising.
    pub warmup: u64,
    /// Updates before the model may count as settled (0: settled from the start).
    pub settle_updates: u64,
    /// Largest relative drop of the per-trial mean training loss of a settled model.
    pub settle_tol: f32,
}

impl Default for SurpriseConfig {
    fn default() -> Self {
        Self {
            theta: 5.0,
            layers: 9,
            layer_size: 100,
            lr: 1e-4,
            batch_size: 64,
            train_iterations: 100,
            buffer_size: 100_000,
            moment_window: 10_000,
            warmup: 100,
            settle_updates: 1000,
            settle_tol: 0.05,
        }
    }
}

/// Running moments of one task's error derivative.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Moments {
    n: u64,
    mean: f64,
    /// Exact phase: sum of squared deviations; exponential phase: variance.
    m2: f64,
}

impl Moments {
    fn std(&self, window: u64) -> f64 {
        if self.n == 0 {
            0.0
        } else if self.n <= window {
            (self.m2 / self.n as f64).sqrt()
        } else {
            self.m2.sqrt()
        }
    }

    fn push(&mut self, x: f64, window: u64) {
        self.n += 1;
        if self.n <= window {
            let d = x - self.mean;
            self.mean += d / self.n as f64;
            self.m2 += d * (x - self.mean);
            if self.n == window {
                self.m2 /= self.n as f64;
            }
        } else {
            let w = 1.0 / window as f64;
            let d = x - self.mean;
            self.mean += w * d;
            self.m2 = (1.0 - w) * (self.m2 + w * d * d);
        }
    }
}

/// The surprise test of eq. 3.7 per task space.
#[derive(Debug, Clone, PartialEq)]
pub struct SurpriseDetector {
    theta: f32,
    window: u64,
    warmup: u64,
    prev: Vec<Option<f32>>,
    moments: Vec<Moments>,
    open: bool,
}

impl SurpriseDetector {
    /// The running moments and last errors per task, for a checkpoint:
    /// `(n, mean, m2, previous error)`.
    pub fn state(&self) -> Vec<(u64, f64, f64, Option<f32>)> {
        self.moments
            .iter()
            .zip(&self.prev)
            .map(|(m, &p)| (m.n, m.mean, m.m2, p))
            .collect()
    }

    /// Restores what [`SurpriseDetector::state`] returned.
    pub fn load_state(&mut self, s: &[(u64, f64, f64, Option<f32>)]) -> Result<(), String> {
        if s.len() != self.moments.len() {
            return Err("surprise detector: task count differs".into());
        }
        for ((m, p), &(n, mean, m2, prev)) in self.moments.iter_mut().zip(&mut self.prev).zip(s) {
            *m = Moments { n, mean, m2 };
            *p = prev;
        }
        Ok(())
    }

    /// For `tasks` task spaces.
    pub fn new(tasks: usize, cfg: &SurpriseConfig) -> Self {
        Self {
            theta: cfg.theta,
            window: cfg.moment_window.max(1),
            warmup: cfg.warmup,
            prev: vec![None; tasks],
            moments: vec![Moments::default(); tasks],
            open: true,
        }
    }

    /// Opens or closes the detector: closed, no step is surprising and nothing is learnt;
    /// on opening, the moments start afresh (those of an unsettled model would mislead).
    pub fn gate(&mut self, open: bool) {
        if open && !self.open {
            self.moments
                .iter_mut()
                .for_each(|m| *m = Moments::default());
            self.prev.iter_mut().for_each(|p| *p = None);
        }
        self.open = open;
    }

    /// Whether the detector is open.
    pub fn is_open(&self) -> bool {
        self.open
    }

    /// Forgets the previous step's errors (a trial starts; `Δe` never spans two trials).
    pub fn start_trial(&mut self) {
        self.prev.iter_mut().for_each(|p| *p = None);
    }

    /// `μ^T + θσ^T`, the current threshold of task `t`.
    pub fn threshold(&self, t: usize) -> f32 {
        let m = &self.moments[t];
        (m.mean + self.theta as f64 * m.std(self.window)) as f32
    }

    /// Takes this step's errors `e[T]` and writes whether each task space is surprising.
    pub fn observe(&mut self, errors: &[f32], surprised: &mut [bool]) {
        if !self.open {
            surprised.iter_mut().for_each(|s| *s = false);
            return;
        }
        for (t, (&e, s)) in errors.iter().zip(surprised.iter_mut()).enumerate() {
            *s = false;
            if let Some(p) = self.prev[t] {
                let d = e - p;
                let m = &self.moments[t];
                *s = m.n >= self.warmup.max(1) && d.abs() > self.threshold(t);
                self.moments[t].push(d as f64, self.window);
            }
            self.prev[t] = Some(e);
        }
    }
}

/// The learned forward model with its replay.
#[derive(Debug, Clone)]
pub struct ForwardModel {
    mlp: Mlp,
    opt: AdamW,
    obs_scale: Scaling,
    act_scale: Scaling,
    task_dims: Vec<Vec<usize>>,
    cfg: SurpriseConfig,
    // Replay: rows of (obs, act, next_obs).
    data: Vec<f32>,
    next: usize,
    // Buffers.
    x: Vec<f32>,
    y: Vec<f32>,
    d_out: Vec<f32>,
    cache: TrainCache,
    grads: MlpBuffers,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    pred: Vec<f32>,
    updates: u64,
    last_loss: Option<f32>,
    settled: bool,
}

impl ForwardModel {
    /// A model for observations in `obs_low..obs_high`, actions in `act_low..act_high`, and
    /// the task spaces' coordinates `task_dims`.
    pub fn new(
        obs_low: &[f32],
        obs_high: &[f32],
        act_low: &[f32],
        act_high: &[f32],
        task_dims: Vec<Vec<usize>>,
        cfg: &SurpriseConfig,
        rng: &mut impl Rng,
    ) -> Self {
        let (n, a) = (obs_low.len(), act_low.len());
        let mut sizes = vec![n + a];
        sizes.extend(std::iter::repeat_n(cfg.layer_size, cfg.layers));
        sizes.push(n);
        let mlp = Mlp::new(&sizes, Activation::Relu, rng);
        let b = cfg.batch_size.max(1);
        Self {
            opt: AdamW::new(&mlp, cfg.lr, 0.0),
            grads: MlpBuffers::zeros_like(&mlp),
            buf_a: vec![0.0; b.max(1) * cfg.layer_size.max(1)],
            buf_b: vec![0.0; b.max(1) * cfg.layer_size.max(1)],
            pred: vec![0.0; n],
            mlp,
            obs_scale: Scaling::from_bounds(obs_low, obs_high),
            act_scale: Scaling::from_bounds(act_low, act_high),
            task_dims,
            cfg: cfg.clone(),
            data: Vec::new(),
            next: 0,
            x: vec![0.0; b * (n + a)],
            y: vec![0.0; b * n],
            d_out: vec![0.0; b * n],
            cache: TrainCache::default(),
            updates: 0,
            last_loss: None,
            settled: cfg.settle_updates == 0,
        }
    }

    /// Whether the training error has settled (see the module docs); once settled, always.
    pub fn settled(&self) -> bool {
        self.settled
    }

    /// Training updates done.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    fn row_len(&self) -> usize {
        2 * self.obs_scale.dim() + self.act_scale.dim()
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.data.len() / self.row_len()
    }

    /// Whether no transition is held.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The model's weights (checkpoints; its replay is not part of them).
    pub fn weights(&self) -> MlpWeights {
        MlpWeights::of(&self.mlp)
    }

    /// Restores what [`ForwardModel::weights`] returned.
    pub fn load_weights(&mut self, w: &MlpWeights) -> Result<(), String> {
        w.load_into(&mut self.mlp)
    }

    /// What decides the surprise gate: updates done, the last mean training loss, and
    /// whether the model has settled (checkpoints keep it, so a restart does not re-gate).
    pub fn gate_state(&self) -> (u64, Option<f32>, bool) {
        (self.updates, self.last_loss, self.settled)
    }

    /// Restores what [`ForwardModel::gate_state`] returned.
    pub fn load_gate_state(&mut self, (updates, last_loss, settled): (u64, Option<f32>, bool)) {
        self.updates = updates;
        self.last_loss = last_loss;
        self.settled = settled;
    }

    /// Stores a transition for training.
    pub fn push(&mut self, obs: &[f32], act: &[f32], next_obs: &[f32]) {
        let w = self.row_len();
        let cap = self.cfg.buffer_size.max(1);
        let row = if self.len() < cap {
            self.data.resize(self.data.len() + w, 0.0);
            self.len() - 1
        } else {
            self.next
        };
        self.next = (row + 1) % cap;
        let (n, a) = (obs.len(), act.len());
        let r = &mut self.data[row * w..(row + 1) * w];
        r[..n].copy_from_slice(obs);
        r[n..n + a].copy_from_slice(act);
        r[n + a..].copy_from_slice(next_obs);
    }

    fn input(&self, obs: &[f32], act: &[f32], x: &mut [f32]) {
        let n = obs.len();
        self.obs_scale.apply(obs, &mut x[..n]);
        self.act_scale.apply(act, &mut x[n..]);
    }

    /// The prediction errors per task space of one transition into `errors` (eq. 3.6).
    pub fn errors(&mut self, obs: &[f32], act: &[f32], next_obs: &[f32], errors: &mut [f32]) {
        let n = obs.len();
        let mut x = std::mem::take(&mut self.x);
        self.input(obs, act, &mut x[..n + act.len()]);
        self.mlp
            .forward(1, &x, &mut self.buf_a, &mut self.buf_b, &mut self.pred);
        self.x = x;
        for (e, dims) in errors.iter_mut().zip(&self.task_dims) {
            *e = dims
                .iter()
                .map(|&d| {
                    let p = obs[d] + self.pred[d] * self.obs_scale.half[d];
                    (p - next_obs[d]).powi(2)
                })
                .sum();
        }
    }

    /// One Adam step on a random batch (mean squared error of the scaled change); returns
    /// the loss, `None` without data. Allocation-free once the buffers have grown.
    pub fn train_step(&mut self, rng: &mut impl Rng) -> Option<f32> {
        let len = self.len();
        if len == 0 {
            return None;
        }
        let (n, a) = (self.obs_scale.dim(), self.act_scale.dim());
        let w = self.row_len();
        let b = self.cfg.batch_size.max(1);
        let mut x = std::mem::take(&mut self.x);
        for j in 0..b {
            let i = rng.random_range(0..len);
            let r = &self.data[i * w..(i + 1) * w];
            self.input(
                &r[..n],
                &r[n..n + a],
                &mut x[j * (n + a)..(j + 1) * (n + a)],
            );
            for d in 0..n {
                self.y[j * n + d] = (r[n + a + d] - r[d]) / self.obs_scale.half[d];
            }
        }
        self.mlp.forward_train(b, &x, &mut self.cache);
        self.x = x;
        let mut loss = 0.0;
        let scale = 2.0 / (b * n) as f32;
        for ((d, &p), &y) in self.d_out.iter_mut().zip(&self.cache.out).zip(&self.y) {
            let e = p - y;
            loss += e * e;
            *d = scale * e;
        }
        self.mlp
            .backward(&mut self.cache, &mut self.d_out, &mut self.grads);
        self.opt.step(&mut self.mlp, &self.grads);
        Some(loss / (b * n) as f32)
    }

    /// The configured number of training steps (Table B.1: 100 per trial).
    pub fn train(&mut self, rng: &mut impl Rng) -> Option<f32> {
        let (mut last, mut sum, mut n) = (None, 0.0f64, 0u32);
        for _ in 0..self.cfg.train_iterations {
            last = self.train_step(rng);
            if let Some(l) = last {
                sum += l as f64;
                n += 1;
            }
        }
        if n > 0 {
            self.updates += n as u64;
            let mean = (sum / n as f64) as f32;
            if let Some(prev) = self.last_loss {
                if self.updates >= self.cfg.settle_updates
                    && prev - mean <= self.cfg.settle_tol * prev
                {
                    self.settled = true;
                }
            }
            self.last_loss = Some(mean);
        }
        last
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn cfg(warmup: u64, window: u64) -> SurpriseConfig {
        SurpriseConfig {
            warmup,
            moment_window: window,
            ..SurpriseConfig::default()
        }
    }

    /// Eq. 3.7–3.8 by hand: errors 1, 2, 1, 2, 1 give derivatives +1, −1, +1, −1 (μ = 0,
    /// σ = 1, threshold 5); a jump to 7 (Δe = 6 > 5) is surprising, to 5.5 (Δe = 4.5) is not.
    #[test]
    fn threshold_by_hand() {
        let mut d = SurpriseDetector::new(1, &cfg(4, 1000));
        let mut s = [false];
        for e in [1.0, 2.0, 1.0, 2.0, 1.0] {
            d.observe(&[e], &mut s);
            assert!(!s[0]);
        }
        assert!((d.threshold(0) - 5.0).abs() < 1e-6);
        let mut d2 = d.clone();
        d.observe(&[7.0], &mut s);
        assert!(s[0], "Δe = 6 > μ + 5σ = 5");
        d2.observe(&[5.5], &mut s);
        assert!(!s[0], "Δe = 4.5 ≤ 5");
        // |Δe| counts: a drop of 6 is surprising too.
        let mut d3 = d2.clone();
        d3.start_trial();
        d3.observe(&[20.0], &mut s);
        assert!(!s[0], "no Δe across trials");
        d3.observe(&[0.0], &mut s);
        assert!(s[0], "Δe = −20, beyond the threshold of about 11");
        // Warm-up: nothing is surprising before four derivatives.
        let mut w = SurpriseDetector::new(1, &cfg(4, 1000));
        w.observe(&[0.0], &mut s);
        w.observe(&[100.0], &mut s);
        assert!(!s[0]);
        // Past the window the moments are exponential: after many zeros σ → 0.
        let mut x = SurpriseDetector::new(1, &cfg(1, 4));
        for e in [0.0, 4.0, 0.0, 4.0, 0.0] {
            x.observe(&[e], &mut s);
        }
        for _ in 0..200 {
            x.observe(&[0.0], &mut s);
        }
        assert!(x.threshold(0) < 1e-3, "{}", x.threshold(0));
    }

    /// The model learns a drifting entity and a still one: after training the error of the
    /// still one is near zero and a sudden jump of it stands out.
    #[test]
    fn forward_model_learns_and_reports_errors_per_task() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let c = SurpriseConfig {
            layers: 2,
            layer_size: 32,
            lr: 3e-3,
            ..SurpriseConfig::default()
        };
        let low = [-10.0; 4];
        let high = [10.0; 4];
        let mut m = ForwardModel::new(
            &low,
            &high,
            &[-1.0; 2],
            &[1.0; 2],
            vec![vec![0, 1], vec![2, 3]],
            &c,
            &mut rng,
        );
        for _ in 0..2000 {
            let o: Vec<f32> = (0..4).map(|_| rng.random_range(-9.0..9.0)).collect();
            let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            let next = [o[0] + 0.5 * a[0], o[1] + 0.5 * a[1], o[2], o[3]];
            m.push(&o, &a, &next);
        }
        assert_eq!(m.len(), 2000);
        let first = m.train_step(&mut rng).unwrap();
        for _ in 0..1500 {
            m.train_step(&mut rng);
        }
        let last = m.train_step(&mut rng).unwrap();
        assert!(last < first / 10.0, "loss {first} → {last}");
        let mut e = [0.0; 2];
        let o = [1.0, 2.0, 3.0, 4.0];
        m.errors(&o, &[1.0, -1.0], &[1.5, 1.5, 3.0, 4.0], &mut e);
        assert!(e[0] < 0.1 && e[1] < 0.1, "{e:?}");
        m.errors(&o, &[1.0, -1.0], &[1.5, 1.5, 4.0, 4.0], &mut e);
        assert!(e[1] > 0.5, "a jump of 1 in task 1: {e:?}");
    }

    /// The gate: closed, a jump is not surprising and leaves no trace; on opening the
    /// moments start afresh (the warm-up counts again). The model settles once its
    /// per-trial loss stops falling by more than `settle_tol`, not before `settle_updates`.
    #[test]
    fn surprise_waits_for_a_settled_model() {
        let mut d = SurpriseDetector::new(1, &cfg(2, 1000));
        let mut s = [false];
        d.gate(false);
        for e in [1.0, 2.0, 1.0, 50.0] {
            d.observe(&[e], &mut s);
            assert!(!s[0]);
        }
        d.gate(true);
        assert_eq!(d.threshold(0), 0.0, "moments start afresh");
        for e in [1.0, 2.0, 1.0] {
            d.observe(&[e], &mut s);
            assert!(!s[0], "warm-up after opening");
        }
        d.observe(&[9.0], &mut s);
        assert!(s[0]);

        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let c = SurpriseConfig {
            layers: 1,
            layer_size: 8,
            lr: 1e-2,
            train_iterations: 50,
            settle_updates: 100,
            settle_tol: 0.05,
            ..SurpriseConfig::default()
        };
        let mut m = ForwardModel::new(
            &[-1.0],
            &[1.0],
            &[-1.0],
            &[1.0],
            vec![vec![0]],
            &c,
            &mut rng,
        );
        assert!(!m.settled());
        for i in 0..200 {
            let o = [(i as f32 * 0.37).sin()];
            m.push(&o, &[0.5], &[o[0] * 0.9]);
        }
        m.train(&mut rng);
        m.train(&mut rng);
        assert_eq!(m.updates(), 100);
        let mut trials = 2;
        while !m.settled() && trials < 200 {
            m.train(&mut rng);
            trials += 1;
        }
        assert!(m.settled() && trials < 200, "never settled");
        assert!(trials > 2, "settled while the loss still fell steeply");
    }
}
