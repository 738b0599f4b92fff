//! The bandit task scheduler (thesis 3.2.3, eq. 3.9–3.11): which final task a trial practises.
//!
//! After every trial each task's reward is `r^T = |ρ^T| + β·surprise^T` (eq. 3.9), with the
//! trial-based surprise `surprise^T = h^(i − j)` where `j` is the last trial with a surprising
//! event in `T` and `h` the surprise history weighting (`h = 1` is eq. 3.10's indicator;
//! Table B.1 uses 0.99, so old surprises fade), and `Q^T ← Q^T + α(r^T − Q^T)` (eq. 3.11).
//! The final task is drawn with probability `ε/K + (1 − ε)·(Q^T + q₀)/Σ(Q + q₀)`: the
//! `random_eps` ε of Table B.1 and a floor `q₀` that keeps `p` defined while all `Q` are 0.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Scheduler parameters (Table B.1 (E) plus the choices the thesis leaves open).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SchedulerConfig {
    /// β: weight of surprise in the reward.
    pub beta: f32,
    /// α: learning rate of Q.
    pub lr: f32,
    /// ε: probability of a uniformly drawn task.
    pub random_eps: f32,
    /// h: weight per trial of a past surprise.
    pub surprise_history_weighting: f32,
    /// q₀: added to every Q when drawing (not in the thesis).
    pub q_floor: f32,
    /// Divide `|ρ|` by its sum over the tasks (then any jitter of a mastered task's success
    /// rate takes the whole progress reward while the others have none, and the scheduler
    /// never leaves it; with `ρ` per window, raw `|ρ|` already outweighs β·surprise).
    pub normalize_progress: bool,
    /// Ablation CWYC†: every task equally likely, always.
    pub uniform: bool,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            beta: 0.1,
            lr: 0.1,
            random_eps: 0.05,
            surprise_history_weighting: 0.99,
            q_floor: 0.01,
            normalize_progress: false,
            uniform: false,
        }
    }
}

/// The scheduler's state.
#[derive(Debug, Clone, PartialEq)]
pub struct Scheduler {
    cfg: SchedulerConfig,
    q: Vec<f32>,
    last_surprise: Vec<Option<u64>>,
    trial: u64,
}

impl Scheduler {
    /// `Q`, the trial of each task's last surprise and the trial count, for a checkpoint.
    pub fn state(&self) -> (Vec<f32>, Vec<Option<u64>>, u64) {
        (self.q.clone(), self.last_surprise.clone(), self.trial)
    }

    /// Restores what [`Scheduler::state`] returned.
    pub fn load_state(
        &mut self,
        q: &[f32],
        last: &[Option<u64>],
        trial: u64,
    ) -> Result<(), String> {
        if q.len() != self.q.len() || last.len() != self.q.len() {
            return Err("scheduler: task count differs".into());
        }
        self.q.copy_from_slice(q);
        self.last_surprise.copy_from_slice(last);
        self.trial = trial;
        Ok(())
    }

    /// For `tasks` tasks, all `Q = 0`.
    pub fn new(tasks: usize, cfg: &SchedulerConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            q: vec![0.0; tasks],
            last_surprise: vec![None; tasks],
            trial: 0,
        }
    }

    /// The trial-based surprise of `task` (eq. 3.10 with history weighting).
    pub fn trial_surprise(&self, task: usize) -> f32 {
        match self.last_surprise[task] {
            Some(j) => self
                .cfg
                .surprise_history_weighting
                .powi((self.trial - j) as i32),
            None => 0.0,
        }
    }

    /// After a trial: `progress[T]` is ρ^T now, `surprised[T]` whether any step of the trial
    /// was surprising in task space `T`.
    pub fn update(&mut self, progress: &[f32], surprised: &[bool]) {
        self.trial += 1;
        for (t, &s) in surprised.iter().enumerate() {
            if s {
                self.last_surprise[t] = Some(self.trial);
            }
        }
        let norm = if self.cfg.normalize_progress {
            progress.iter().map(|p| p.abs()).sum::<f32>()
        } else {
            1.0
        };
        for (t, &rho) in progress.iter().enumerate().take(self.q.len()) {
            let lp = if norm > 0.0 { rho.abs() / norm } else { 0.0 };
            let r = lp + self.cfg.beta * self.trial_surprise(t);
            self.q[t] += self.cfg.lr * (r - self.q[t]);
        }
    }

    /// `Q^T`.
    pub fn q(&self) -> &[f32] {
        &self.q
    }

    /// The probability of each task being drawn, into `out`.
    pub fn probabilities(&self, out: &mut [f32]) {
        let k = self.q.len() as f32;
        if self.cfg.uniform {
            out.iter_mut().for_each(|p| *p = 1.0 / k);
            return;
        }
        let eps = self.cfg.random_eps;
        let total: f32 = self.q.iter().map(|q| q + self.cfg.q_floor).sum();
        for (p, q) in out.iter_mut().zip(&self.q) {
            let greedy = if total > 0.0 {
                (q + self.cfg.q_floor) / total
            } else {
                1.0 / k
            };
            *p = eps / k + (1.0 - eps) * greedy;
        }
    }

    /// Draws the final task of the next trial.
    pub fn sample(&self, rng: &mut impl Rng) -> usize {
        let mut p = vec![0.0; self.q.len()];
        self.probabilities(&mut p);
        let mut u: f32 = rng.random_range(0.0..1.0);
        for (t, &pt) in p.iter().enumerate() {
            if u < pt {
                return t;
            }
            u -= pt;
        }
        p.len() - 1
    }

    /// Trials seen.
    pub fn trials(&self) -> u64 {
        self.trial
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn raw() -> SchedulerConfig {
        SchedulerConfig {
            normalize_progress: false,
            q_floor: 0.0,
            ..SchedulerConfig::default()
        }
    }

    /// Eq. 3.9–3.11 with β = 0.1, α = 0.1, h = 0.99, ε = 0.05 on two tasks.
    #[test]
    fn update_and_probabilities_by_hand() {
        let mut s = Scheduler::new(2, &raw());
        // Trial 1: ρ = (0.02, 0), task 1 surprised: r = (0.02, 0.1), Q = (0.002, 0.01).
        s.update(&[0.02, 0.0], &[false, true]);
        assert!((s.q()[0] - 0.002).abs() < 1e-7 && (s.q()[1] - 0.01).abs() < 1e-7);
        // Trial 2: ρ = (−0.03, 0) (|ρ| counts), no surprise: r = (0.03, 0.1·0.99),
        // Q = (0.002 + 0.1·0.028, 0.01 + 0.1·0.089) = (0.0048, 0.0189).
        s.update(&[-0.03, 0.0], &[false, false]);
        assert!((s.q()[0] - 0.0048).abs() < 1e-7, "{:?}", s.q());
        assert!((s.q()[1] - 0.0189).abs() < 1e-7, "{:?}", s.q());
        assert!((s.trial_surprise(1) - 0.99).abs() < 1e-7);
        // p = ε/2 + (1 − ε)·Q/ΣQ.
        let mut p = [0.0; 2];
        s.probabilities(&mut p);
        let want0 = 0.025 + 0.95 * 0.0048 / 0.0237;
        assert!((p[0] - want0).abs() < 1e-5 && (p[0] + p[1] - 1.0).abs() < 1e-6);
        // Normalised progress: |ρ| / Σ|ρ| = (0.75, 0.25) with a floor of 0.01.
        let mut n = Scheduler::new(
            2,
            &SchedulerConfig {
                normalize_progress: true,
                ..SchedulerConfig::default()
            },
        );
        n.update(&[0.03, -0.01], &[false, false]);
        assert!((n.q()[0] - 0.075).abs() < 1e-7 && (n.q()[1] - 0.025).abs() < 1e-7);
        n.probabilities(&mut p);
        assert!((p[0] - (0.025 + 0.95 * 0.085 / 0.12)).abs() < 1e-5);
    }

    #[test]
    fn sampling_follows_the_probabilities_and_uniform_ignores_q() {
        let mut s = Scheduler::new(3, &SchedulerConfig::default());
        for _ in 0..50 {
            s.update(&[0.0, 0.5, 0.0], &[false, false, false]);
        }
        let mut p = [0.0; 3];
        s.probabilities(&mut p);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut counts = [0usize; 3];
        for _ in 0..10_000 {
            counts[s.sample(&mut rng)] += 1;
        }
        for t in 0..3 {
            let f = counts[t] as f32 / 10_000.0;
            assert!((f - p[t]).abs() < 0.02, "task {t}: {f} vs {}", p[t]);
        }
        assert!(p[1] > 0.9);
        let u = Scheduler::new(
            3,
            &SchedulerConfig {
                uniform: true,
                ..SchedulerConfig::default()
            },
        );
        u.probabilities(&mut p);
        assert_eq!(p, [1.0 / 3.0; 3]);
    }
}
