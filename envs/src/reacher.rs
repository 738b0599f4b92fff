//! Reacher-2D: a two-link planar arm reaching a random target (after gymnasium's `Reacher`).
//!
//! - **Arm**: two uniform rods of length 0.1 m and mass 0.1 kg in the horizontal plane (no
//!   gravity), joint armature 0.005 kg·m², joint damping 0.01 N·m·s, torques `0.1·u` N·m;
//!   the full rigid-body dynamics of a two-link manipulator (inertia matrix with `cos q₂`
//!   coupling, Coriolis and centrifugal terms), control period 0.02 s integrated with 4
//!   semi-implicit Euler sub-steps, in `f64`. Joint angles are unlimited (the second joint of
//!   gymnasium's arm is limited to ±3 rad; here it is not).
//! - **Observation / state** (10): `[cos q₁, sin q₁, cos q₂, sin q₂, q̇₁, q̇₂, target_x,
//!   target_y, tip_x − target_x, tip_y − target_y]`. The observation is the full state (the
//!   last two entries are derived and ignored by [`Env::set_state_from_observation`]).
//! - **Action** (2): joint torques `u ∈ [−1, 1]²` (clipped).
//! - **Reward** (on the next observation): `−‖tip − target‖ − 0.01·‖u‖²`.
//! - **Reset**: `q ~ U(−0.1, 0.1)²`, `q̇ ~ U(−0.005, 0.005)²`, the target uniform in the disc of
//!   radius 0.2 (the arm's reach); never terminates, truncated after 50 steps (option
//!   `max_steps`).
//!
//! Differences from gymnasium's `Reacher-v4`: analytic dynamics with our own masses and gains
//! instead of MuJoCo's model (gear 200, armature 1), the distance on the next rather than the
//! current state, a control-cost weight of 0.01 instead of 1 (our torques are not geared), and
//! no joint limit.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{snapshot_as, Env, EnvError, Options, Snapshot, Space, StepInfo};

const OBS_DIM: usize = 10;
const L: f64 = 0.1;
const M: f64 = 0.1;
const ARMATURE: f64 = 0.005;
const DAMPING: f64 = 0.01;
const TORQUE: f64 = 0.1;
const DT: f64 = 0.02;
const SUBSTEPS: usize = 4;

#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    q: [f64; 2],
    qd: [f64; 2],
    target: [f32; 2],
    steps: u32,
}

/// The Reacher-2D environment (see the module docs).
#[derive(Debug, Clone)]
pub struct Reacher {
    state: State,
    max_steps: u32,
    obs_space: Space,
    act_space: Space,
}

impl Reacher {
    /// A reacher truncated after `max_steps`.
    pub fn new(max_steps: u32) -> Self {
        let inf = f32::INFINITY;
        let mut r = Self {
            state: State {
                q: [0.0; 2],
                qd: [0.0; 2],
                target: [0.1, 0.1],
                steps: 0,
            },
            max_steps,
            obs_space: Space::new(
                vec![-1.0, -1.0, -1.0, -1.0, -inf, -inf, -0.2, -0.2, -0.4, -0.4],
                vec![1.0, 1.0, 1.0, 1.0, inf, inf, 0.2, 0.2, 0.4, 0.4],
            ),
            act_space: Space::new(vec![-1.0; 2], vec![1.0; 2]),
        };
        r.reset(0);
        r
    }

    /// Registry constructor; option `max_steps` (default 50).
    pub fn from_options(mut o: Options) -> Result<Box<dyn Env>, EnvError> {
        let max_steps = o.take("max_steps", 50.0);
        o.finish("reacher")?;
        if !(1.0..=1e9).contains(&max_steps) {
            return Err(EnvError::Option(format!(
                "max_steps {max_steps} out of range"
            )));
        }
        Ok(Box::new(Self::new(max_steps as u32)))
    }

    /// Fingertip position for joint angles `q`.
    pub fn tip(q: [f64; 2]) -> [f64; 2] {
        [
            L * q[0].cos() + L * (q[0] + q[1]).cos(),
            L * q[0].sin() + L * (q[0] + q[1]).sin(),
        ]
    }

    fn cost(next: &[f32], act: &[f32]) -> f32 {
        let d = (next[8] * next[8] + next[9] * next[9]).sqrt();
        let u: f32 = act.iter().map(|a| a.clamp(-1.0, 1.0).powi(2)).sum();
        d + 0.01 * u
    }

    fn integrate(&mut self, tau: [f64; 2]) {
        let h = DT / SUBSTEPS as f64;
        let lc = L / 2.0;
        let inertia = M * L * L / 12.0;
        let s = &mut self.state;
        for _ in 0..SUBSTEPS {
            let (s2, c2) = s.q[1].sin_cos();
            let m11 =
                2.0 * inertia + M * lc * lc + M * (L * L + lc * lc + 2.0 * L * lc * c2) + ARMATURE;
            let m12 = inertia + M * (lc * lc + L * lc * c2);
            let m22 = inertia + M * lc * lc + ARMATURE;
            let hh = M * L * lc * s2;
            let (qd1, qd2) = (s.qd[0], s.qd[1]);
            let b1 = tau[0] - DAMPING * qd1 + hh * qd2 * qd2 + 2.0 * hh * qd1 * qd2;
            let b2 = tau[1] - DAMPING * qd2 - hh * qd1 * qd1;
            let det = m11 * m22 - m12 * m12;
            let a1 = (m22 * b1 - m12 * b2) / det;
            let a2 = (m11 * b2 - m12 * b1) / det;
            s.qd[0] += h * a1;
            s.qd[1] += h * a2;
            s.q[0] += h * s.qd[0];
            s.q[1] += h * s.qd[1];
        }
        s.q = s.q.map(crate::wrap_angle);
    }
}

impl Env for Reacher {
    fn name(&self) -> &str {
        "reacher"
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
        let q = [rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1)];
        let qd = [
            rng.random_range(-0.005..0.005),
            rng.random_range(-0.005..0.005),
        ];
        let target = loop {
            let t: [f32; 2] = [rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.2)];
            if t[0] * t[0] + t[1] * t[1] < 0.04 {
                break t;
            }
        };
        self.state = State {
            q,
            qd,
            target,
            steps: 0,
        };
        let mut o = vec![0.0; OBS_DIM];
        self.observe(&mut o);
        o
    }
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        let u = [action[0].clamp(-1.0, 1.0), action[1].clamp(-1.0, 1.0)];
        self.integrate([TORQUE * u[0] as f64, TORQUE * u[1] as f64]);
        self.state.steps += 1;
        self.observe(obs);
        StepInfo {
            reward: -Self::cost(obs, &u),
            terminated: false,
            truncated: self.state.steps >= self.max_steps,
        }
    }
    fn observe(&self, obs: &mut [f32]) {
        let s = &self.state;
        let tip = Self::tip(s.q);
        obs.copy_from_slice(&[
            s.q[0].cos() as f32,
            s.q[0].sin() as f32,
            s.q[1].cos() as f32,
            s.q[1].sin() as f32,
            s.qd[0] as f32,
            s.qd[1] as f32,
            s.target[0],
            s.target[1],
            (tip[0] - s.target[0] as f64) as f32,
            (tip[1] - s.target[1] as f64) as f32,
        ]);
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
        let s = &mut self.state;
        s.q = [
            (obs[1] as f64).atan2(obs[0] as f64),
            (obs[3] as f64).atan2(obs[2] as f64),
        ];
        s.qd = [obs[4] as f64, obs[5] as f64];
        s.target = [obs[6], obs[7]];
        Ok(())
    }
    fn observation_is_state(&self) -> bool {
        true
    }
    fn cost_batch(&self, _obs: &[f32], act: &[f32], next_obs: &[f32], out: &mut [f32]) {
        for (i, c) in out.iter_mut().enumerate() {
            *c = Self::cost(
                &next_obs[i * OBS_DIM..(i + 1) * OBS_DIM],
                &act[i * 2..i * 2 + 2],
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
    fn joint_space_pd_reaches_a_target() {
        // Inverse kinematics of the target, then PD in joint space: the tip must get there.
        let mut env = Reacher::new(200);
        let mut o = env.reset(11);
        let (tx, ty) = (o[6] as f64, o[7] as f64);
        let r2 = tx * tx + ty * ty;
        let c2 = ((r2 - 2.0 * L * L) / (2.0 * L * L)).clamp(-1.0, 1.0);
        let q2 = c2.acos();
        let q1 = ty.atan2(tx) - (L * q2.sin()).atan2(L + L * q2.cos());
        let goal = [q1, q2];
        for _ in 0..200 {
            let q = [
                (o[1] as f64).atan2(o[0] as f64),
                (o[3] as f64).atan2(o[2] as f64),
            ];
            let u: Vec<f32> = (0..2)
                .map(|k| (20.0 * crate::wrap_angle(goal[k] - q[k]) - 2.0 * o[4 + k] as f64) as f32)
                .collect();
            env.step_into(&u, &mut o);
        }
        let d = (o[8] * o[8] + o[9] * o[9]).sqrt();
        assert!(d < 0.01, "tip {d} from the target: {o:?}");
    }

    #[test]
    fn no_torque_no_motion_and_energy_is_damped() {
        let mut env = Reacher::new(500);
        env.state.qd = [0.0; 2];
        let mut o = vec![0.0; OBS_DIM];
        env.observe(&mut o);
        let start = o.clone();
        env.step_into(&[0.0, 0.0], &mut o);
        assert_eq!(o, start);
        env.state.qd = [5.0, -3.0];
        for _ in 0..500 {
            env.step_into(&[0.0, 0.0], &mut o);
        }
        assert!(o[4].abs() < 0.5 && o[5].abs() < 0.5, "{o:?}");
    }
}
