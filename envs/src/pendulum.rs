//! Pendulum swing-up: the dynamics and reward of gymnasium's `Pendulum-v1`.
//!
//! - **State**: angle θ (0 = upright) and angular velocity θ̇, kept in `f64`.
//! - **Observation** (3): `[cos θ, sin θ, θ̇]`, bounds `[-1, -1, -8]…[1, 1, 8]`. The
//!   observation is the full state.
//! - **Action** (1): torque in `[-2, 2]` (clipped).
//! - **Dynamics**: g = 10, m = 1, l = 1, dt = 0.05;
//!   θ̇' = clip(θ̇ + (3g/2l·sin θ + 3/(ml²)·u)·dt, −8, 8), θ' = θ + θ̇'·dt.
//! - **Reward**: −(wrap(θ)² + 0.1·θ̇² + 0.001·u²), computed on the observation *before* the
//!   step (θ = atan2 of its f32 sin/cos, so that [`Env::cost_batch`] gives exactly −reward).
//! - **Reset**: θ ~ U(−π, π), θ̇ ~ U(−1, 1); truncated after 200 steps (option
//!   `max_steps`). Never terminates.
//!
//! Differences from gymnasium: none in the dynamics; the RNG differs, so the same seed gives
//! other start states than gymnasium's.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{snapshot_as, wrap_angle, Env, EnvError, Options, Snapshot, Space, StepInfo};

const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
const DT: f64 = 0.05;
const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;

#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    th: f64,
    thdot: f64,
    steps: u32,
}

/// The pendulum environment.
#[derive(Debug, Clone)]
pub struct Pendulum {
    state: State,
    max_steps: u32,
    obs_space: Space,
    act_space: Space,
}

impl Pendulum {
    /// A pendulum truncated after `max_steps`.
    pub fn new(max_steps: u32) -> Self {
        Self {
            state: State {
                th: std::f64::consts::PI,
                thdot: 0.0,
                steps: 0,
            },
            max_steps,
            obs_space: Space::new(vec![-1.0, -1.0, -8.0], vec![1.0, 1.0, 8.0]),
            act_space: Space::new(vec![-2.0], vec![2.0]),
        }
    }

    /// Registry constructor; option `max_steps` (default 200).
    pub fn from_options(mut o: Options) -> Result<Box<dyn Env>, EnvError> {
        let max_steps = o.take("max_steps", 200.0);
        o.finish("pendulum")?;
        if !(1.0..=1e9).contains(&max_steps) {
            return Err(EnvError::Option(format!(
                "max_steps {max_steps} out of range"
            )));
        }
        Ok(Box::new(Self::new(max_steps as u32)))
    }

    /// Cost of one transition from angle, velocity and torque.
    fn cost(th: f64, thdot: f64, u: f64) -> f64 {
        let th = wrap_angle(th);
        th * th + 0.1 * thdot * thdot + 0.001 * u * u
    }

    /// Cost of one transition from the observation before it and the (clipped) torque.
    fn obs_cost(o: &[f32], u: f64) -> f64 {
        Self::cost((o[1] as f64).atan2(o[0] as f64), o[2] as f64, u)
    }
}

impl Env for Pendulum {
    fn name(&self) -> &str {
        "pendulum"
    }
    fn observation_space(&self) -> &Space {
        &self.obs_space
    }
    fn action_space(&self) -> &Space {
        &self.act_space
    }
    fn max_episode_steps(&self) -> u32 {
        self.max_steps
    }
    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.state = State {
            th: rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
            thdot: rng.random_range(-1.0..1.0),
            steps: 0,
        };
        let mut o = vec![0.0; 3];
        self.observe(&mut o);
        o
    }
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        let u = (action[0] as f64).clamp(-MAX_TORQUE, MAX_TORQUE);
        // The reward is computed from the f32 observation, exactly as `cost_batch` does.
        let mut before = [0.0f32; 3];
        self.observe(&mut before);
        let reward = -Self::obs_cost(&before, u);
        let State { th, thdot, steps } = self.state;
        let newthdot = (thdot + (3.0 * G / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.state = State {
            th: th + newthdot * DT,
            thdot: newthdot,
            steps: steps + 1,
        };
        self.observe(obs);
        StepInfo {
            reward: reward as f32,
            terminated: false,
            truncated: self.state.steps >= self.max_steps,
        }
    }
    fn observe(&self, obs: &mut [f32]) {
        obs[0] = self.state.th.cos() as f32;
        obs[1] = self.state.th.sin() as f32;
        obs[2] = self.state.thdot as f32;
    }
    fn snapshot(&self) -> Snapshot {
        Box::new(self.state)
    }
    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), EnvError> {
        self.state = *snapshot_as::<State>(snapshot)?;
        Ok(())
    }
    fn set_state_from_observation(&mut self, obs: &[f32]) -> Result<(), EnvError> {
        if obs.len() != 3 {
            return Err(EnvError::Length {
                expected: 3,
                got: obs.len(),
            });
        }
        self.state.th = (obs[1] as f64).atan2(obs[0] as f64);
        self.state.thdot = obs[2] as f64;
        Ok(())
    }
    fn observation_is_state(&self) -> bool {
        true
    }
    fn cost_batch(&self, obs: &[f32], act: &[f32], _next_obs: &[f32], out: &mut [f32]) {
        for (i, c) in out.iter_mut().enumerate() {
            let u = (act[i] as f64).clamp(-MAX_TORQUE, MAX_TORQUE);
            *c = Self::obs_cost(&obs[i * 3..i * 3 + 3], u) as f32;
        }
    }
    fn boxed_clone(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_gymnasium_step() {
        // Reference values computed with gymnasium's Pendulum-v1 equations by hand:
        // th = pi/4, thdot = 0.5, u = 1.0.
        let mut p = Pendulum::new(200);
        p.state = State {
            th: std::f64::consts::FRAC_PI_4,
            thdot: 0.5,
            steps: 0,
        };
        let r = p.step(&[1.0]);
        let th = std::f64::consts::FRAC_PI_4;
        let expected_cost = th * th + 0.1 * 0.25 + 0.001;
        assert!((r.reward as f64 + expected_cost).abs() < 1e-6);
        let newthdot = 0.5 + (15.0 * th.sin() + 3.0) * 0.05;
        assert!((p.state.thdot - newthdot).abs() < 1e-12);
        assert!((p.state.th - (th + newthdot * 0.05)).abs() < 1e-12);
    }

    #[test]
    fn truncates_and_is_deterministic() {
        let mut a = Pendulum::new(10);
        let mut b = Pendulum::new(10);
        assert_eq!(a.reset(3), b.reset(3));
        for i in 0..10 {
            let ra = a.step(&[0.3]);
            let rb = b.step(&[0.3]);
            assert_eq!(ra, rb);
            assert_eq!(ra.truncated, i == 9);
        }
    }
}
