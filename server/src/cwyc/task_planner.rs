//! The task planner B and the backtracked task chain (thesis 3.2.4, eq. 3.12–3.13).
//!
//! Rows are the task `k` to solve, columns its predecessor `ℓ ∈ {S, 0, …, K−1}` (`S`, the
//! start of a chain, is column 0; task `ℓ` is column `ℓ + 1`; `ℓ = k` is never a column).
//! `Q_{k,ℓ} = ⟨1 − T_{ℓ→k}/T_max⟩ + γ·h^(i − j) + q₀`: the mean over the last `window`
//! attempts of `k` after `ℓ` (0 before any; a failed attempt counts `T_{ℓ→k} = T_max`), the
//! surprise term of the last trial `j` in which `k` was surprising while `ℓ` ran (`h` the
//! history weighting, as in the scheduler), and a floor `q₀` (`B` stays defined while all
//! `Q` are 0). `B_{k,ℓ} = Q_{k,ℓ} / Σ_m Q_{k,m}` (eq. 3.12).
//!
//! The chain for a final task `T*` is backtracked: from `k = T*` take the predecessor with
//! the largest `B_{k,ℓ}` among the candidates (ties go to `S`, then the lower task), or with
//! probability `sampling_eps` a candidate drawn uniformly (ε-greedy; `sampling_proportional`
//! draws ∝ `B_{k,ℓ}` instead); stop at `S`. The candidates are `S` and the tasks not yet in
//! the chain that have been solved as a final task lately ([`TaskPlanner::set_solved`], with
//! `solved_predecessors_only`): a task the agent cannot solve yet cannot prepare another one,
//! and an uncontrollable task (the drone) that a sub-goal happened to catch once would
//! otherwise hold a row whose start column only has the failures of an untrained skill.
//! The chain is returned in execution order and ends with `T*`.

use std::collections::VecDeque;

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Planner parameters (Table B.1 (F) plus the choices the thesis leaves open).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// γ: weight of surprise in Q.
    pub gamma: f32,
    /// Attempts per running average.
    pub window: usize,
    /// h: weight per trial of a past surprise.
    pub surprise_history_weighting: f32,
    /// Probability of a predecessor drawn at random instead of the best one.
    pub sampling_eps: f32,
    /// Draw the random predecessor ∝ B (else uniformly among the candidates).
    pub sampling_proportional: bool,
    /// Only tasks marked solved ([`TaskPlanner::set_solved`]) may be predecessors.
    pub solved_predecessors_only: bool,
    /// q₀ added to every Q.
    pub q_floor: f32,
    /// Longest chain (tasks, including the final one); 0 means the number of tasks.
    pub max_chain: usize,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            gamma: 1e-3,
            window: 100,
            surprise_history_weighting: 0.99,
            sampling_eps: 0.05,
            sampling_proportional: false,
            solved_predecessors_only: true,
            q_floor: 1e-4,
            max_chain: 0,
        }
    }
}

/// The predecessor of a sub-task in a chain.
pub const START: usize = usize::MAX;

/// The planner's statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskPlanner {
    cfg: PlannerConfig,
    k: usize,
    /// `k × (k + 1)` windows of `1 − T/T_max`.
    values: Vec<VecDeque<f32>>,
    last_surprise: Vec<Option<u64>>,
    trial: u64,
    /// Per task: may precede another (see [`TaskPlanner::set_solved`]).
    solved: Vec<bool>,
}

impl TaskPlanner {
    /// The runtime windows, the trial of each pair's last surprise and the trial count, for
    /// a checkpoint.
    pub fn state(&self) -> (Vec<Vec<f32>>, Vec<Option<u64>>, u64) {
        (
            self.values
                .iter()
                .map(|v| v.iter().copied().collect())
                .collect(),
            self.last_surprise.clone(),
            self.trial,
        )
    }

    /// Restores what [`TaskPlanner::state`] returned.
    pub fn load_state(
        &mut self,
        values: &[Vec<f32>],
        last: &[Option<u64>],
        trial: u64,
    ) -> Result<(), String> {
        if values.len() != self.values.len() || last.len() != self.last_surprise.len() {
            return Err("task planner: task count differs".into());
        }
        for (v, s) in self.values.iter_mut().zip(values) {
            *v = s.iter().copied().collect();
        }
        self.last_surprise.copy_from_slice(last);
        self.trial = trial;
        Ok(())
    }

    /// For `tasks` tasks, no statistics yet.
    pub fn new(tasks: usize, cfg: &PlannerConfig) -> Self {
        let cells = tasks * (tasks + 1);
        Self {
            cfg: cfg.clone(),
            k: tasks,
            values: (0..cells)
                .map(|_| VecDeque::with_capacity(cfg.window.max(1)))
                .collect(),
            last_surprise: vec![None; cells],
            trial: 0,
            solved: vec![!cfg.solved_predecessors_only; tasks],
        }
    }

    /// Marks which tasks are solved (the learner: success rate as a final task > 0); with
    /// `solved_predecessors_only` only these may be predecessors in a chain.
    pub fn set_solved(&mut self, solved: &[bool]) {
        if self.cfg.solved_predecessors_only {
            for (s, &v) in self.solved.iter_mut().zip(solved) {
                *s = v;
            }
        }
    }

    /// Whether `task` may be a predecessor now.
    pub fn may_precede(&self, task: usize) -> bool {
        self.solved.get(task).copied().unwrap_or(false)
    }

    fn col(pred: usize) -> usize {
        if pred == START {
            0
        } else {
            pred + 1
        }
    }

    fn cell(&self, task: usize, pred: usize) -> usize {
        task * (self.k + 1) + Self::col(pred)
    }

    /// Records an attempt of `task` after `pred` ([`START`] for the first of a chain) that
    /// took `runtime` steps, or `t_max` if it did not succeed.
    pub fn record(&mut self, pred: usize, task: usize, runtime: u32, t_max: u32) {
        let c = self.cell(task, pred);
        let w = &mut self.values[c];
        if w.len() == self.cfg.window.max(1) {
            w.pop_front();
        }
        w.push_back(1.0 - runtime.min(t_max) as f32 / t_max.max(1) as f32);
    }

    /// Ends a trial; `surprises` lists `(running, surprised)` task pairs: a surprising event
    /// in task space `surprised` while sub-task `running` ran.
    pub fn end_trial(&mut self, surprises: &[(usize, usize)]) {
        self.trial += 1;
        for &(running, surprised) in surprises {
            if running != surprised {
                let c = self.cell(surprised, running);
                self.last_surprise[c] = Some(self.trial);
            }
        }
    }

    /// `Q_{k,ℓ}` (eq. 3.13); 0 for `ℓ = k`.
    pub fn q(&self, task: usize, pred: usize) -> f32 {
        if pred == task {
            return 0.0;
        }
        let c = self.cell(task, pred);
        let w = &self.values[c];
        let mean = if w.is_empty() {
            0.0
        } else {
            w.iter().sum::<f32>() / w.len() as f32
        };
        let s = match self.last_surprise[c] {
            Some(j) => self
                .cfg
                .surprise_history_weighting
                .powi((self.trial - j) as i32),
            None => 0.0,
        };
        mean + self.cfg.gamma * s + self.cfg.q_floor
    }

    /// `B_{k,ℓ}` (eq. 3.12).
    pub fn b(&self, task: usize, pred: usize) -> f32 {
        let total: f32 = std::iter::once(START)
            .chain(0..self.k)
            .map(|m| self.q(task, m))
            .sum();
        if total > 0.0 {
            self.q(task, pred) / total
        } else {
            0.0
        }
    }

    /// The whole matrix, row `k` = `[B_{k,S}, B_{k,0}, …]`, row-major `k × (k + 1)`.
    pub fn matrix(&self) -> Vec<f32> {
        let mut m = Vec::with_capacity(self.k * (self.k + 1));
        for t in 0..self.k {
            m.push(self.b(t, START));
            m.extend((0..self.k).map(|l| self.b(t, l)));
        }
        m
    }

    /// The task chain for `final_task`, in execution order.
    pub fn chain(&self, final_task: usize, rng: &mut impl Rng) -> Vec<usize> {
        let max = if self.cfg.max_chain == 0 {
            self.k
        } else {
            self.cfg.max_chain
        };
        let mut chain = vec![final_task];
        let mut cur = final_task;
        while chain.len() < max {
            let cands: Vec<usize> = std::iter::once(START)
                .chain((0..self.k).filter(|&t| !chain.contains(&t) && self.solved[t]))
                .collect();
            let w: Vec<f32> = cands.iter().map(|&c| self.b(cur, c)).collect();
            let pick = if rng.random_range(0.0..1.0) >= self.cfg.sampling_eps {
                // First maximum: S before tasks, lower tasks first.
                let mut best = 0;
                for i in 1..w.len() {
                    if w[i] > w[best] {
                        best = i;
                    }
                }
                best
            } else if !self.cfg.sampling_proportional {
                rng.random_range(0..cands.len())
            } else {
                let total: f32 = w.iter().sum();
                let mut u = rng.random_range(0.0..1.0) * total;
                let mut idx = cands.len() - 1;
                for (i, &x) in w.iter().enumerate() {
                    if u < x {
                        idx = i;
                        break;
                    }
                    u -= x;
                }
                idx
            };
            if cands[pick] == START {
                break;
            }
            cur = cands[pick];
            chain.push(cur);
        }
        chain.reverse();
        chain
    }

    /// Number of tasks.
    pub fn tasks(&self) -> usize {
        self.k
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn greedy() -> PlannerConfig {
        PlannerConfig {
            sampling_eps: 0.0,
            solved_predecessors_only: false,
            ..PlannerConfig::default()
        }
    }

    /// Eq. 3.12–3.13 on three tasks with T_max = 100, γ = 1e-3, q₀ = 1e-4.
    #[test]
    fn b_by_hand() {
        let mut p = TaskPlanner::new(3, &greedy());
        // Task 1 after S: failed (T_max) twice → ⟨0⟩; after task 0: 40 and 60 steps →
        // ⟨1 − 0.4, 1 − 0.6⟩ = 0.5.
        p.record(START, 1, 100, 100);
        p.record(START, 1, 100, 100);
        p.record(0, 1, 40, 100);
        p.record(0, 1, 60, 100);
        p.end_trial(&[]);
        let q_s = 1e-4;
        let q_0 = 0.5 + 1e-4;
        let q_2 = 1e-4;
        assert!((p.q(1, START) - q_s).abs() < 1e-7);
        assert!((p.q(1, 0) - q_0).abs() < 1e-6);
        assert_eq!(p.q(1, 1), 0.0);
        let total = q_s + q_0 + q_2;
        assert!((p.b(1, 0) - q_0 / total).abs() < 1e-6);
        assert!((p.b(1, START) - q_s / total).abs() < 1e-6);
        // A surprise in task 2 while task 1 ran: Q_{2,1} = γ + q₀, fading by h = 0.99 per trial.
        p.end_trial(&[(1, 2)]);
        assert!((p.q(2, 1) - (1e-3 + 1e-4)).abs() < 1e-7);
        p.end_trial(&[]);
        assert!((p.q(2, 1) - (0.99e-3 + 1e-4)).abs() < 1e-7);
        // The window keeps the last `window` attempts.
        let mut w = TaskPlanner::new(
            2,
            &PlannerConfig {
                window: 2,
                ..greedy()
            },
        );
        for t in [0, 100, 50] {
            w.record(START, 0, t, 100);
        }
        assert!((w.q(0, START) - (0.0 + 0.5) / 2.0 - 1e-4).abs() < 1e-6);
        let m = p.matrix();
        for row in m.chunks(4) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }

    /// With no statistics every chain is the final task alone; once 1 succeeds after 0 and 2
    /// after 1 (and the direct attempts fail), the greedy chain for 2 is 0 → 1 → 2.
    #[test]
    fn chain_backtracks_through_prerequisites() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut p = TaskPlanner::new(4, &greedy());
        assert_eq!(p.chain(2, &mut rng), vec![2]);
        p.record(START, 0, 20, 100);
        p.record(START, 1, 100, 100);
        p.record(0, 1, 30, 100);
        p.record(START, 2, 100, 100);
        p.record(0, 2, 100, 100);
        p.record(1, 2, 50, 100);
        p.end_trial(&[]);
        assert_eq!(p.chain(2, &mut rng), vec![0, 1, 2]);
        assert_eq!(p.chain(1, &mut rng), vec![0, 1]);
        assert_eq!(p.chain(0, &mut rng), vec![0]);
        // A surprise alone (γ) is enough to try a predecessor.
        p.end_trial(&[(0, 3)]);
        assert_eq!(p.chain(3, &mut rng), vec![0, 3]);
        // ε-greedy: with sampling_eps = 1 (and equal B) chains vary but stay valid.
        let e = TaskPlanner::new(
            4,
            &PlannerConfig {
                sampling_eps: 1.0,
                solved_predecessors_only: false,
                ..PlannerConfig::default()
            },
        );
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..200 {
            let c = e.chain(2, &mut rng);
            assert_eq!(*c.last().unwrap(), 2);
            let mut sorted = c.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), c.len(), "a task twice in {c:?}");
            seen.insert(c);
        }
        assert!(seen.len() > 2, "{seen:?}");
    }

    /// Only solved tasks precede: with `B_{1,0}` high but task 0 unsolved the chain for 1 is
    /// 1 alone, greedy or not; once 0 is solved it is 0 → 1. Unsolved tasks never appear.
    #[test]
    fn only_solved_tasks_precede() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut p = TaskPlanner::new(3, &PlannerConfig::default());
        p.record(START, 1, 100, 100);
        p.record(0, 1, 20, 100);
        p.record(2, 0, 10, 100);
        p.end_trial(&[]);
        assert!(p.b(1, 0) > 0.99);
        assert!(!p.may_precede(0));
        for _ in 0..200 {
            assert_eq!(p.chain(1, &mut rng), vec![1]);
        }
        p.set_solved(&[true, false, false]);
        assert!(p.may_precede(0) && !p.may_precede(2));
        let mut with_0 = 0;
        for _ in 0..1000 {
            let c = p.chain(1, &mut rng);
            assert!(c == vec![0, 1] || c == vec![1], "{c:?}");
            // Greedy picks 0 (then S for 0, since 2 is unsolved); ε = 0.05 draws S or 0
            // uniformly, so [1] comes about 2.5 % of the time.
            with_0 += (c == vec![0, 1]) as usize;
        }
        assert!((950..=995).contains(&with_0), "{with_0}");
        // Without the rule every task may precede from the start.
        let free = TaskPlanner::new(
            3,
            &PlannerConfig {
                solved_predecessors_only: false,
                ..PlannerConfig::default()
            },
        );
        assert!((0..3).all(|t| free.may_precede(t)));
    }

    /// ε-greedy draws uniformly among the candidates: with `B_{2,0}` ≈ 1 and ε = 1, S, 0 and
    /// 1 each come first about a third of the time; drawn ∝ B (`sampling_proportional`), S
    /// and 1 almost never.
    #[test]
    fn epsilon_draws_uniformly_among_candidates() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for proportional in [false, true] {
            let mut p = TaskPlanner::new(
                3,
                &PlannerConfig {
                    sampling_eps: 1.0,
                    sampling_proportional: proportional,
                    ..PlannerConfig::default()
                },
            );
            p.set_solved(&[true, true, true]);
            p.record(START, 2, 100, 100);
            p.record(0, 2, 10, 100);
            p.end_trial(&[]);
            // Q = (1e-4, 0.9 + 1e-4, 1e-4): B_{2,0} = 0.9001 / 0.9003.
            assert!((p.b(2, 0) - 0.9001 / 0.9003).abs() < 1e-6);
            let mut first = [0usize; 3]; // S, 0, 1 as the predecessor of 2
            let n = 3000;
            for _ in 0..n {
                let c = p.chain(2, &mut rng);
                assert_eq!(*c.last().unwrap(), 2);
                match c.len().checked_sub(2).map(|i| c[i]) {
                    None => first[0] += 1,
                    Some(pred) => first[pred + 1] += 1,
                }
            }
            let f: Vec<f32> = first.iter().map(|&c| c as f32 / n as f32).collect();
            if proportional {
                assert!(f[1] > 0.99, "{f:?}");
            } else {
                assert!(f.iter().all(|x| (x - 1.0 / 3.0).abs() < 0.04), "{f:?}");
            }
        }
    }
}
