//! PointMass: a 1-D or 2-D double integrator (used to show colored-noise coverage).
//!
//! Registered as `point_mass_1d` (`D = 1`) and `point_mass_2d` (`D = 2`).
//!
//! - **State / observation** (`2·D`): `[p_1 … p_D, v_1 … v_D]`, kept in `f64`. The
//!   observation is the full state. Bounds: positions in `[−L, L]` (`L` = option `arena`,
//!   default 5), velocities unbounded.
//! - **Action** (`D`): force per axis in `[−1, 1]` (clipped), unit mass.
//! - **Dynamics**: semi-implicit Euler with period `dt` (option, default 0.1):
//!   `v' = v + dt·u`, `p' = p + dt·v'`; a position that leaves `[−L, L]` is clamped there and
//!   its velocity is set to 0 (an inelastic wall).
//! - **Reward** (from the next observation and the action): `−(‖p' − g‖² + 0.01·‖u‖²)`, with
//!   the goal `g = (goal, …, goal)` (option `goal`, default 0).
//! - **Reset**: `p = 0`, `v = 0` (the coverage experiments start at the origin), or with
//!   option `random_start=1`, `p ~ U(−1, 1)^D`. Never terminates; truncated after
//!   `max_steps` (default 100).
//!
//! The thesis uses point masses only as an illustration of colored-noise exploration; this
//! environment is our own definition.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{snapshot_as, Env, EnvError, Options, Snapshot, Space, StepInfo};

#[derive(Debug, Clone, Copy, PartialEq)]
struct State<const D: usize> {
    p: [f64; D],
    v: [f64; D],
    steps: u32,
}

/// The PointMass environment in `D` dimensions (see the module docs).
#[derive(Debug, Clone)]
pub struct PointMass<const D: usize> {
    state: State<D>,
    max_steps: u32,
    dt: f64,
    arena: f64,
    goal: f32,
    random_start: bool,
    obs_space: Space,
    act_space: Space,
}

impl<const D: usize> PointMass<D> {
    /// A point mass with period `dt`, walls at `±arena`, goal `(goal, …)`.
    pub fn new(max_steps: u32, dt: f64, arena: f64, goal: f32, random_start: bool) -> Self {
        let a = arena as f32;
        let inf = f32::INFINITY;
        let mut low = vec![-a; D];
        low.extend(std::iter::repeat_n(-inf, D));
        let mut high = vec![a; D];
        high.extend(std::iter::repeat_n(inf, D));
        Self {
            state: State {
                p: [0.0; D],
                v: [0.0; D],
                steps: 0,
            },
            max_steps,
            dt,
            arena,
            goal,
            random_start,
            obs_space: Space::new(low, high),
            act_space: Space::new(vec![-1.0; D], vec![1.0; D]),
        }
    }

    /// Registry name.
    pub const NAME: &'static str = if D == 1 {
        "point_mass_1d"
    } else {
        "point_mass_2d"
    };

    /// Registry constructor; options `max_steps=100`, `dt=0.1`, `arena=5`, `goal=0`,
    /// `random_start=0`.
    pub fn from_options(mut o: Options) -> Result<Box<dyn Env>, EnvError> {
        let max_steps = o.take("max_steps", 100.0);
        let dt = o.take("dt", 0.1);
        let arena = o.take("arena", 5.0);
        let goal = o.take("goal", 0.0);
        let random_start = o.take("random_start", 0.0) != 0.0;
        o.finish(Self::NAME)?;
        if !(1.0..=1e9).contains(&max_steps) {
            return Err(EnvError::Option(format!(
                "max_steps {max_steps} out of range"
            )));
        }
        if !(dt > 0.0 && dt <= 10.0) {
            return Err(EnvError::Option(format!("dt {dt} must be in (0, 10]")));
        }
        if !(arena > 0.0 && arena.is_finite()) {
            return Err(EnvError::Option(format!("arena {arena} must be > 0")));
        }
        Ok(Box::new(Self::new(
            max_steps as u32,
            dt,
            arena,
            goal as f32,
            random_start,
        )))
    }

    fn cost(&self, next_obs: &[f32], act: &[f32]) -> f32 {
        let mut c = 0.0f32;
        for d in 0..D {
            let e = next_obs[d] - self.goal;
            let u = act[d].clamp(-1.0, 1.0);
            c += e * e + 0.01 * u * u;
        }
        c
    }
}

impl<const D: usize> Env for PointMass<D> {
    fn name(&self) -> &str {
        Self::NAME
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
        let mut p = [0.0; D];
        if self.random_start {
            for x in &mut p {
                *x = rng.random_range(-1.0..1.0);
            }
        }
        self.state = State {
            p,
            v: [0.0; D],
            steps: 0,
        };
        let mut o = vec![0.0; 2 * D];
        self.observe(&mut o);
        o
    }
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        let s = &mut self.state;
        for (d, &a) in action.iter().enumerate().take(D) {
            let u = a.clamp(-1.0, 1.0) as f64;
            s.v[d] += self.dt * u;
            s.p[d] += self.dt * s.v[d];
            if s.p[d].abs() > self.arena {
                s.p[d] = s.p[d].clamp(-self.arena, self.arena);
                s.v[d] = 0.0;
            }
        }
        s.steps += 1;
        self.observe(obs);
        StepInfo {
            reward: -self.cost(obs, action),
            terminated: false,
            truncated: self.state.steps >= self.max_steps,
        }
    }
    fn observe(&self, obs: &mut [f32]) {
        for d in 0..D {
            obs[d] = self.state.p[d] as f32;
            obs[D + d] = self.state.v[d] as f32;
        }
    }
    fn snapshot(&self) -> Snapshot {
        Box::new(self.state)
    }
    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), EnvError> {
        self.state = *snapshot_as::<State<D>>(snapshot)?;
        Ok(())
    }
    fn set_state_from_observation(&mut self, obs: &[f32]) -> Result<(), EnvError> {
        if obs.len() != 2 * D {
            return Err(EnvError::Length {
                expected: 2 * D,
                got: obs.len(),
            });
        }
        for d in 0..D {
            self.state.p[d] = (obs[d] as f64).clamp(-self.arena, self.arena);
            self.state.v[d] = obs[D + d] as f64;
        }
        Ok(())
    }
    fn observation_is_state(&self) -> bool {
        true
    }
    fn cost_batch(&self, _obs: &[f32], act: &[f32], next_obs: &[f32], out: &mut [f32]) {
        for (i, c) in out.iter_mut().enumerate() {
            *c = self.cost(
                &next_obs[i * 2 * D..(i + 1) * 2 * D],
                &act[i * D..(i + 1) * D],
            );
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
    fn double_integrator_and_walls() {
        let mut e = PointMass::<2>::new(100, 0.1, 5.0, 0.0, false);
        let mut o = e.reset(0);
        assert_eq!(o, vec![0.0; 4]);
        e.step_into(&[1.0, -0.5], &mut o);
        assert!((o[2] - 0.1).abs() < 1e-7 && (o[3] + 0.05).abs() < 1e-7);
        assert!((o[0] - 0.01).abs() < 1e-7 && (o[1] + 0.005).abs() < 1e-7);
        for _ in 0..200 {
            e.step_into(&[1.0, 0.0], &mut o);
        }
        assert_eq!(o[0], 5.0);
        assert_eq!(o[2], 0.0);
        // Out-of-bounds actions are clipped.
        let mut a = PointMass::<1>::new(100, 0.1, 5.0, 0.0, false);
        let mut b = a.clone();
        let (mut oa, mut ob) = ([0.0; 2], [0.0; 2]);
        let ra = a.step_into(&[7.0], &mut oa);
        let rb = b.step_into(&[1.0], &mut ob);
        assert_eq!((oa, ra), (ob, rb));
    }
}
