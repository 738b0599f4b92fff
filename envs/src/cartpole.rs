//! CartPole swing-up with a continuous force (the task of the PETS / iCEM papers).
//!
//! - **State**: cart position x, cart velocity ẋ, pole angle θ (0 = upright, π = hanging
//!   down, positive = tip to +x) and angular velocity θ̇, kept in `f64`.
//! - **Observation** (5): `[x, ẋ, cos θ, sin θ, θ̇]`, unbounded except `cos`/`sin` in
//!   `[-1, 1]`. The observation is the full state ([`Env::set_state_from_observation`]
//!   works; θ is recovered with `atan2`).
//! - **Action** (1): force command `u ∈ [-1, 1]` (clipped); the force on the cart is
//!   `10·u` N.
//! - **Dynamics**: the classic Barto–Sutton–Anderson cart-pole equations (as in gymnasium's
//!   `CartPole`) without friction, cart mass 0.5 kg, pole mass 0.5 kg, pole length 0.6 m
//!   (half-length 0.3), g = 9.81, control period 0.05 s integrated with 5 semi-implicit Euler
//!   sub-steps of 0.01 s. The track has no walls.
//! - **Reward** (computed from the *next* observation and the action, as in PETS):
//!   `exp(−‖tip − target‖² / 0.6²) − 0.01·u²`, with the pole tip at `(x + 0.6·sin θ,
//!   0.6·cos θ)` and the target at `(0, 0.6)` (pole upright above the origin). The maximum
//!   is 1 per step.
//! - **Reset**: hanging down, `x, ẋ, θ̇ ~ U(−0.05, 0.05)`, `θ = π + U(−0.05, 0.05)`;
//!   never terminates, truncated after 200 steps (option `max_steps`).
//!
//! Differences from the thesis' CartPole (MuJoCo, PETS variant): an analytic simulator with
//! the same masses, pole length, cost and action bound semantics, not MuJoCo; the observation
//! uses `(cos θ, sin θ)` instead of the raw angle.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{snapshot_as, Env, EnvError, Options, Snapshot, Space, StepInfo};

const G: f64 = 9.81;
const M_CART: f64 = 0.5;
const M_POLE: f64 = 0.5;
const HALF_LEN: f64 = 0.3;
const POLE_LEN: f64 = 2.0 * HALF_LEN;
const FORCE_MAG: f64 = 10.0;
const DT: f64 = 0.05;
const SUBSTEPS: usize = 5;
const OBS_DIM: usize = 5;

#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    x: f64,
    xdot: f64,
    th: f64,
    thdot: f64,
    steps: u32,
}

/// The CartPole swing-up environment (see the module docs).
#[derive(Debug, Clone)]
pub struct CartPole {
    state: State,
    max_steps: u32,
    obs_space: Space,
    act_space: Space,
}

impl CartPole {
    /// A cart-pole truncated after `max_steps`, hanging at rest.
    pub fn new(max_steps: u32) -> Self {
        let inf = f32::INFINITY;
        Self {
            state: State {
                x: 0.0,
                xdot: 0.0,
                th: std::f64::consts::PI,
                thdot: 0.0,
                steps: 0,
            },
            max_steps,
            obs_space: Space::new(
                vec![-inf, -inf, -1.0, -1.0, -inf],
                vec![inf, inf, 1.0, 1.0, inf],
            ),
            act_space: Space::new(vec![-1.0], vec![1.0]),
        }
    }

    /// Registry constructor; option `max_steps` (default 200).
    pub fn from_options(mut o: Options) -> Result<Box<dyn Env>, EnvError> {
        let max_steps = o.take("max_steps", 200.0);
        o.finish("cartpole")?;
        if !(1.0..=1e9).contains(&max_steps) {
            return Err(EnvError::Option(format!(
                "max_steps {max_steps} out of range"
            )));
        }
        Ok(Box::new(Self::new(max_steps as u32)))
    }

    /// Cost (−reward) of one transition from the action and the next observation.
    fn cost(next_obs: &[f32], u: f32) -> f32 {
        let u = u.clamp(-1.0, 1.0) as f64;
        let x = next_obs[0] as f64;
        let (c, s) = (next_obs[2] as f64, next_obs[3] as f64);
        let dx = x + POLE_LEN * s;
        let dy = POLE_LEN * c - POLE_LEN;
        let d2 = dx * dx + dy * dy;
        (-(-d2 / (POLE_LEN * POLE_LEN)).exp() + 0.01 * u * u) as f32
    }

    fn integrate(&mut self, force: f64) {
        let h = DT / SUBSTEPS as f64;
        let total = M_CART + M_POLE;
        let s = &mut self.state;
        for _ in 0..SUBSTEPS {
            let (sin, cos) = s.th.sin_cos();
            let temp = (force + M_POLE * HALF_LEN * s.thdot * s.thdot * sin) / total;
            let thacc =
                (G * sin - cos * temp) / (HALF_LEN * (4.0 / 3.0 - M_POLE * cos * cos / total));
            let xacc = temp - M_POLE * HALF_LEN * thacc * cos / total;
            s.xdot += h * xacc;
            s.thdot += h * thacc;
            s.x += h * s.xdot;
            s.th += h * s.thdot;
        }
        s.th = crate::wrap_angle(s.th);
    }
}

impl Env for CartPole {
    fn name(&self) -> &str {
        "cartpole"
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
            x: rng.random_range(-0.05..0.05),
            xdot: rng.random_range(-0.05..0.05),
            th: std::f64::consts::PI + rng.random_range(-0.05..0.05),
            thdot: rng.random_range(-0.05..0.05),
            steps: 0,
        };
        self.state.th = crate::wrap_angle(self.state.th);
        let mut o = vec![0.0; OBS_DIM];
        self.observe(&mut o);
        o
    }
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        let u = action[0].clamp(-1.0, 1.0);
        self.integrate(FORCE_MAG * u as f64);
        self.state.steps += 1;
        self.observe(obs);
        StepInfo {
            reward: -Self::cost(obs, u),
            terminated: false,
            truncated: self.state.steps >= self.max_steps,
        }
    }
    fn observe(&self, obs: &mut [f32]) {
        let s = &self.state;
        obs[0] = s.x as f32;
        obs[1] = s.xdot as f32;
        obs[2] = s.th.cos() as f32;
        obs[3] = s.th.sin() as f32;
        obs[4] = s.thdot as f32;
    }
    fn snapshot(&self) -> Snapshot {
        Box::new(self.state)
    }
    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), EnvError> {
        self.state = *snapshot_as::<State>(snapshot)?;
        Ok(())
    }
    fn set_state_from_observation(&mut self, obs: &[f32]) -> Result<(), EnvError> {
        if obs.len() != OBS_DIM {
            return Err(EnvError::Length {
                expected: OBS_DIM,
                got: obs.len(),
            });
        }
        self.state.x = obs[0] as f64;
        self.state.xdot = obs[1] as f64;
        self.state.th = (obs[3] as f64).atan2(obs[2] as f64);
        self.state.thdot = obs[4] as f64;
        Ok(())
    }
    fn observation_is_state(&self) -> bool {
        true
    }
    fn cost_batch(&self, _obs: &[f32], act: &[f32], next_obs: &[f32], out: &mut [f32]) {
        for (i, c) in out.iter_mut().enumerate() {
            *c = Self::cost(&next_obs[i * OBS_DIM..(i + 1) * OBS_DIM], act[i]);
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
    fn hangs_still_without_force_and_upright_is_unstable() {
        let mut c = CartPole::new(200);
        c.state = State {
            x: 0.0,
            xdot: 0.0,
            th: std::f64::consts::PI,
            thdot: 0.0,
            steps: 0,
        };
        let mut o = [0.0; 5];
        for _ in 0..100 {
            c.step_into(&[0.0], &mut o);
        }
        assert!(
            (o[2] + 1.0).abs() < 1e-6,
            "hanging pole must stay down: {o:?}"
        );
        // Upright with a tiny perturbation falls over.
        c.state = State {
            x: 0.0,
            xdot: 0.0,
            th: 0.01,
            thdot: 0.0,
            steps: 0,
        };
        let mut min_cos = 1.0f32;
        for _ in 0..60 {
            c.step_into(&[0.0], &mut o);
            min_cos = min_cos.min(o[2]);
        }
        assert!(
            min_cos < -0.9,
            "upright pole must fall through the bottom: {min_cos}"
        );
        // Pushing the cart to +x swings the hanging pole's tip towards −x first... and the
        // cart moves in the direction of the force.
        c.reset(1);
        for _ in 0..5 {
            c.step_into(&[1.0], &mut o);
        }
        assert!(o[0] > 0.05 && o[1] > 0.5, "{o:?}");
    }

    #[test]
    fn reward_is_max_upright_at_origin() {
        let up = [0.0f32, 0.0, 1.0, 0.0, 0.0];
        let down = [0.0f32, 0.0, -1.0, 0.0, 0.0];
        assert!((CartPole::cost(&up, 0.0) + 1.0).abs() < 1e-6);
        assert!(CartPole::cost(&down, 0.0) > -0.1);
        assert!(CartPole::cost(&up, 1.0) > CartPole::cost(&up, 0.0));
    }

    #[test]
    fn bang_bang_energy_pumping_swings_up() {
        // Apply force in the direction of the pole's angular velocity at the cart:
        // a simple energy pump must raise the pole well above horizontal at some point.
        let mut c = CartPole::new(200);
        let mut o = c.reset(0);
        let mut best_cos = -1.0f32;
        for _ in 0..200 {
            let u = if o[4] * o[2] < 0.0 { 1.0 } else { -1.0 };
            c.step_into(&[u], &mut o);
            best_cos = best_cos.max(o[2]);
        }
        assert!(best_cos > 0.5, "pumping reached cos θ = {best_cos}");
    }
}
