//! Deadline pacing: the measured time per simulated candidate decides whether the next
//! iteration starts and how large the first one may be.

use std::time::{Duration, Instant};

use super::Settings;

/// Fixed overhead of an iteration in the prediction, seconds.
const ITERATION_OVERHEAD: f64 = 50e-6;
/// Safety factor on the predicted time of an iteration.
const MARGIN: f64 = 1.25;

/// Paces the iterations of one planning step against the query's deadline.
pub(super) struct Pacer<'a> {
    /// When to be done: a little before the deadline.
    target: Option<Instant>,
    /// The episode's measured seconds per simulated candidate (0 before any measurement).
    secs_per_candidate: &'a mut f64,
}

impl<'a> Pacer<'a> {
    /// Aims to be done a little before `deadline` (10 % of the time left, at most 1 ms), so
    /// that joining the workers and replying fit in.
    pub fn new(deadline: Option<Instant>, secs_per_candidate: &'a mut f64) -> Self {
        let target = deadline.map(|d| {
            let left = d.saturating_duration_since(Instant::now());
            d - (left / 10).min(Duration::from_millis(1))
        });
        Self {
            target,
            secs_per_candidate,
        }
    }

    /// The deadline's target has passed (a step then answers with what it has).
    pub fn expired(&self) -> bool {
        self.target.is_some_and(|t| Instant::now() >= t)
    }

    /// The instant rollouts may stop at.
    pub fn target(&self) -> Option<Instant> {
        self.target
    }

    /// New samples of iteration `i` started at `started`: `N_i`, or fewer in the first
    /// iteration if that is what fits (a small probe when nothing is measured yet); `None`
    /// when a later iteration is predicted to overrun (the step ends with the completed
    /// ones).
    pub fn population(&self, s: &Settings, i: usize, started: Instant) -> Option<usize> {
        let mut n_new = s.population_at(i);
        let Some(deadline) = self.target else {
            return Some(n_new);
        };
        let last = i + 1 == s.iterations;
        let left = deadline.saturating_duration_since(started).as_secs_f64();
        let rate = *self.secs_per_candidate;
        if rate <= 0.0 && i == 0 {
            // Nothing measured yet: probe with a small first iteration.
            n_new = n_new.min(4 * s.elites);
        }
        if rate > 0.0 {
            // Beyond N_i: the shifted elites (iteration 0) and the mean (last iteration).
            let extra = if i == 0 { s.keep } else { 0 } + usize::from(last);
            let predicted = rate * (n_new + extra) as f64 * MARGIN + ITERATION_OVERHEAD;
            if predicted > left {
                if i > 0 {
                    return None;
                }
                let fit = ((left - ITERATION_OVERHEAD) / (rate * MARGIN)).floor();
                n_new = (fit.max(1.0) as usize).min(n_new);
            }
        }
        if left <= 0.0 && i > 0 {
            return None;
        }
        Some(n_new)
    }

    /// Records a completed iteration that simulated `simulated` candidates: the rate
    /// follows slowdowns at once and speed-ups halfway.
    pub fn record(&mut self, started: Instant, simulated: usize) {
        let elapsed = started.elapsed().as_secs_f64();
        let rate = elapsed / simulated.max(1) as f64;
        let old = *self.secs_per_candidate;
        *self.secs_per_candidate = if old > 0.0 {
            rate.max(0.5 * (old + rate))
        } else {
            rate
        };
    }
}
