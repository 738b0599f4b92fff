//! Success rates over the last attempts and learning progress (thesis eq. 3.3–3.5), and the
//! overall competence (eq. 3.24).
//!
//! `sr^T(i) = 1/Z · Σ_{last Z attempts of T} succ^T` (eq. 3.4, divided by `Z` even before `Z`
//! attempts, as written), and the learning progress is its change over the last `Z` attempts:
//! `ρ^T(i) = sr^T(i) − sr^T(i − Z)` (eq. 3.5 with `Δi` = one window of `Z` attempts), in
//! `[−1, 1]`: the scale at which the scheduler's `β = 0.1` is "≪ 1" against progress
//! (3.2.3). `per_trial` divides by `Z` (the change per attempt, at most `1/Z = β`, where
//! surprise would always outweigh progress).

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Window sizes (the thesis leaves `Z` open).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProgressConfig {
    /// `Z`: attempts per success rate, and the lag of the learning progress.
    pub window: usize,
    /// Divide `ρ` by `Z` (the change per attempt instead of per window).
    pub per_trial: bool,
}

impl Default for ProgressConfig {
    fn default() -> Self {
        Self {
            window: 10,
            per_trial: false,
        }
    }
}

/// Per-task attempt history.
#[derive(Debug, Clone, PartialEq)]
pub struct Competence {
    window: usize,
    per_trial: bool,
    history: Vec<VecDeque<bool>>,
    attempts: Vec<u64>,
}

impl Competence {
    /// The attempts per task and the outcomes in the window, for a checkpoint.
    pub fn state(&self) -> (Vec<Vec<bool>>, Vec<u64>) {
        (
            self.history
                .iter()
                .map(|h| h.iter().copied().collect())
                .collect(),
            self.attempts.clone(),
        )
    }

    /// Restores what [`Competence::state`] returned.
    pub fn load_state(&mut self, history: &[Vec<bool>], attempts: &[u64]) -> Result<(), String> {
        if history.len() != self.history.len() || attempts.len() != self.attempts.len() {
            return Err("success rates: task count differs".into());
        }
        for (h, s) in self.history.iter_mut().zip(history) {
            *h = s.iter().copied().collect();
        }
        self.attempts.copy_from_slice(attempts);
        Ok(())
    }

    /// For `tasks` tasks.
    pub fn new(tasks: usize, cfg: &ProgressConfig) -> Self {
        let window = cfg.window.max(1);
        Self {
            window,
            per_trial: cfg.per_trial,
            history: (0..tasks)
                .map(|_| VecDeque::with_capacity(2 * window))
                .collect(),
            attempts: vec![0; tasks],
        }
    }

    /// Records an attempt of `task` as the final task (eq. 3.3: only final tasks count).
    pub fn record(&mut self, task: usize, success: bool) {
        let h = &mut self.history[task];
        if h.len() == 2 * self.window {
            h.pop_front();
        }
        h.push_back(success);
        self.attempts[task] += 1;
    }

    fn rate(&self, task: usize, skip_newest: usize) -> f32 {
        let h = &self.history[task];
        let n = h.len().saturating_sub(skip_newest);
        let from = n.saturating_sub(self.window);
        let hits = h.range(from..n).filter(|&&s| s).count();
        hits as f32 / self.window as f32
    }

    /// `sr^T` (eq. 3.4).
    pub fn success_rate(&self, task: usize) -> f32 {
        self.rate(task, 0)
    }

    /// `ρ^T` (eq. 3.5).
    pub fn progress(&self, task: usize) -> f32 {
        let d = self.rate(task, 0) - self.rate(task, self.window);
        if self.per_trial {
            d / self.window as f32
        } else {
            d
        }
    }

    /// Learning progress of every task into `out`.
    pub fn progress_all(&self, out: &mut [f32]) {
        for (t, o) in out.iter_mut().enumerate() {
            *o = self.progress(t);
        }
    }

    /// Attempts of `task` so far.
    pub fn attempts(&self, task: usize) -> u64 {
        self.attempts[task]
    }

    /// Mean success rate over the tasks (eq. 3.24).
    pub fn competence(&self) -> f32 {
        let k = self.history.len();
        (0..k).map(|t| self.success_rate(t)).sum::<f32>() / k.max(1) as f32
    }

    /// Number of tasks.
    pub fn tasks(&self) -> usize {
        self.history.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Z = 4: attempts F F T F | T T F T. sr = 3/4 now, 1/4 four attempts ago,
    /// ρ = 3/4 − 1/4 = 1/2 (per attempt: 1/8). Only the last 2Z attempts are kept.
    #[test]
    fn success_rate_and_progress_by_hand() {
        let per_trial = ProgressConfig {
            window: 4,
            per_trial: true,
        };
        let mut c = Competence::new(2, &per_trial);
        for s in [true, true, false, false, true, false] {
            c.record(1, s);
        }
        assert_eq!(c.success_rate(0), 0.0);
        for s in [false, false, true, false, true, true, false, true] {
            c.record(0, s);
        }
        assert_eq!(c.success_rate(0), 0.75);
        assert_eq!(c.progress(0), 0.125);
        // Task 1, T T F F T F: sr = (F F T F) = 1/4, before: (T T) / 4 = 1/2, ρ = −1/16.
        assert_eq!(c.success_rate(1), 0.25);
        assert_eq!(c.progress(1), -0.0625);
        assert_eq!(c.competence(), 0.5);
        // Fewer than Z attempts still divide by Z (eq. 3.4).
        let mut d = Competence::new(1, &per_trial);
        d.record(0, true);
        assert_eq!(d.success_rate(0), 0.25);
        assert_eq!(d.progress(0), 0.0625);
        assert_eq!(d.attempts(0), 1);
        // Per window (the default): the same histories give ρ = 1/2 and −1/4.
        let mut w = Competence::new(
            2,
            &ProgressConfig {
                window: 4,
                ..ProgressConfig::default()
            },
        );
        for s in [false, false, true, false, true, true, false, true] {
            w.record(0, s);
        }
        for s in [true, true, false, false, true, false] {
            w.record(1, s);
        }
        assert_eq!(w.progress(0), 0.5);
        assert_eq!(w.progress(1), -0.25);
    }
}
