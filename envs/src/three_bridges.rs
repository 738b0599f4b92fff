//! ThreeBridges (thesis 5.3, Fig. 5.2): steer a point mass from a start platform over one of
//! three bridges above lava to a goal platform. Simulated with rapier3d, z up.
//!
//! ## Scene (metres; the walkable surface is at z = 0)
//!
//! ```text
//!  y=3.1 ┌───────────────────────────── north wall (also the upper bridge's guard) ───┐
//!  y=3.0 │ start   ║ upper bridge, width 1.0, y ∈ [2, 3]      ║ goal                  │
//!        │ platform║                                          ║ platform              │
//!  y=0.25│ x ∈     ║ middle bridge, width 0.5, y ∈ [−¼, ¼], WIND (−y)  ║ x ∈ [2, 4.5]  │
//!        │[−4.5,−2]║                                          ║                       │
//! y=−1.25│         ║ lower bridge, width 0.5, y ∈ [−1.75, −1.25], no south wall       │
//! y=−1.75└─ south wall ─┘                                     └──── south wall ───────┘
//! ```
//!
//! Walls (0.3 m high) run along the outer edges of the landmass: west of the start platform,
//! east of the goal platform, the whole north edge (which guards the upper bridge), and the
//! south edges of both platforms, but not the south edge of the lower bridge; no edge inside
//! the landmass has a wall. The finish line is `x* = 2` (the goal platform's west edge). The
//! point mass starts at `(−3, 0)` (± 0.1 uniform jitter in x and y), so the middle bridge is
//! the shortest route (5 m), the lower one is longer (≈ 5.8 m) and the upper one longest
//! (≈ 6.7 m).
//!
//! ## Point mass
//!
//! A ball of radius 0.1 m and mass 1 kg with **locked rotations** and no friction, linear
//! damping 2 s⁻¹; the action force is `5·a` N, so the top speed is 2.5 m/s. Control period
//! 0.05 s = one rapier step (4 solver iterations). An 80-step episode is enough to cross by any
//! bridge (test `lower_and_upper_routes_never_fall_and_cross_in_time`).
//!
//! ## Wind (the aleatoric noise)
//!
//! Every 5 steps a wind force `F ~ U(0, F_max)` is drawn (option `wind`, default
//! `F_max = 7` N, more than the 5 N the agent can push with); while the ball is on the middle
//! bridge it pushes towards −y. Measured over seeds 0–49 (test `middle_bridge_statistics`): a
//! straight push along the middle bridge falls in every trial (0.5 m wide bridge); a
//! PD-controller fighting the wind with full lateral force crosses in about 40 % of the
//! trials and falls in the rest; the lower and upper routes never fall (they have no wind).
//! With `wind=1.5` the straight push still falls in ≈ 90 % of the trials, but the
//! PD-controller always crosses.
//!
//! ## Motor noise (option `motor_noise`, default 0)
//!
//! With `motor_noise = σ > 0` the applied force on each axis is `5·a·(1 + σ·ε)`,
//! `ε ~ N(0, 1)` drawn every step for each axis, everywhere on the map. Moving then always
//! spreads a ground-truth model's particles a little, in proportion to how hard the agent
//! pushes — the non-zero aleatoric variance a learned model predicts everywhere, which is what
//! makes a too large aleatoric weight w_𝔄 freeze the agent (thesis Fig. 5.7: "too afraid to
//! move at all"). With σ = 0 no extra random numbers are drawn, so the wind's stream is
//! unchanged.
//!
//! ## Spaces
//!
//! - **Observation / state** (10, eq. 5.24): `[x, y, z, a, b, c, d, ẋ, ẏ, ż]` with the
//!   quaternion `(a, b, c, d) = (w, x, y, z)` in MuJoCo order. Because rotations are locked it
//!   is always `(1, 0, 0, 0)`, and the observation is the full state (the wind's current value
//!   and phase are noise-process state and stay as they are on
//!   [`Env::set_state_from_observation`]).
//! - **Action** (2, eq. 5.23): `(F_x, F_y) ∈ [−1, 1]²` (clipped), scaled to newtons as above.
//!
//! ## Reward (eq. 5.25)
//!
//! `−1` if `z_{t+1} < −1.5` (dead in the lava; the ball then stays frozen there and every
//! remaining step pays −1), else `0` if `x_{t+1} ≥ x*`, else `−|x_t − x*| / 5`. The episode
//! never terminates and is truncated after 80 steps (option `max_steps`).
//!
//! ## Differences from the thesis
//!
//! - Our own geometry (the thesis gives none); walls as the thesis describes.
//! - The distance term is divided by the start distance (5 m), so that dying (−1 per step) is
//!   never better than living; with raw metres, falling from the middle of a bridge would pay
//!   more than walking on. Option `normalize=0` gives the raw `−|x_t − x*|`.
//! - A ball with locked rotations instead of a free cube: the quaternion is constant, but the
//!   10-D observation is then the full state, so planners can set state from observation.
//!
//! ## Speed
//!
//! One rapier step with one dynamic ball and 10 static boxes. Measured with [`crate::bench`]
//! on the shared 2-core development machine under a load average of 8–14: 95k–190k steps/s
//! on one thread; one snapshot or restore takes ≈ 2–10 µs.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rapier3d::prelude::*;

use crate::physics::{Physics, PhysicsState};
use crate::{snapshot_as, Env, EnvError, Options, Snapshot, Space, StepInfo};

const OBS_DIM: usize = 10;
const DT: f32 = 0.05;
const RADIUS: f32 = 0.1;
const FORCE: f32 = 5.0;
const DAMPING: f32 = 2.0;
/// Finish line.
pub const X_STAR: f32 = 2.0;
/// Height below which the point mass is dead.
pub const Z_DEATH: f32 = -1.5;
const START: (f32, f32) = (-3.0, 0.0);
const START_DIST: f32 = X_STAR - START.0;
const WIND_PERIOD: u32 = 5;
/// Default `F_max` of the wind (N).
pub const DEFAULT_WIND: f32 = 7.0;
/// The middle bridge's half width.
pub const MIDDLE_HALF_WIDTH: f32 = 0.25;
/// The lower bridge's centre line.
pub const LOWER_Y: f32 = -1.5;
/// The upper bridge's centre line.
pub const UPPER_Y: f32 = 2.5;

#[derive(Clone)]
struct State {
    physics: PhysicsState,
    rng: ChaCha8Rng,
    wind: f32,
    steps: u32,
}

/// The ThreeBridges environment (see the module docs).
pub struct ThreeBridges {
    physics: Physics,
    ball: RigidBodyHandle,
    rng: ChaCha8Rng,
    wind: f32,
    steps: u32,
    max_steps: u32,
    wind_max: f32,
    motor_noise: f32,
    normalize: bool,
    obs_space: Space,
    act_space: Space,
}

impl Clone for ThreeBridges {
    fn clone(&self) -> Self {
        Self {
            physics: self.physics.clone(),
            ball: self.ball,
            rng: self.rng.clone(),
            wind: self.wind,
            steps: self.steps,
            max_steps: self.max_steps,
            wind_max: self.wind_max,
            motor_noise: self.motor_noise,
            normalize: self.normalize,
            obs_space: self.obs_space.clone(),
            act_space: self.act_space.clone(),
        }
    }
}

/// A fixed box from its x, y, z ranges.
fn slab(x: (f32, f32), y: (f32, f32), z: (f32, f32)) -> ColliderBuilder {
    ColliderBuilder::cuboid((x.1 - x.0) / 2.0, (y.1 - y.0) / 2.0, (z.1 - z.0) / 2.0)
        .translation(Vector::new(
            (x.0 + x.1) / 2.0,
            (y.0 + y.1) / 2.0,
            (z.0 + z.1) / 2.0,
        ))
        .friction(0.0)
}

impl ThreeBridges {
    /// ThreeBridges with wind strength `wind_max` (N), truncated after `max_steps`.
    pub fn new(max_steps: u32, wind_max: f32, normalize: bool) -> Self {
        let mut physics = Physics::new(DT, 4);
        let floor = (-0.2, 0.0);
        let wall = (0.0, 0.3);
        let (north, south) = (3.0, -1.75);
        // Platforms and bridges.
        physics.insert_static(slab((-4.5, -2.0), (south, north), floor));
        physics.insert_static(slab((2.0, 4.5), (south, north), floor));
        physics.insert_static(slab((-2.0, 2.0), (2.0, 3.0), floor));
        physics.insert_static(slab(
            (-2.0, 2.0),
            (-MIDDLE_HALF_WIDTH, MIDDLE_HALF_WIDTH),
            floor,
        ));
        physics.insert_static(slab((-2.0, 2.0), (-1.75, -1.25), floor));
        // Walls: north (whole length, guards the upper bridge), west, east, platform souths.
        physics.insert_static(slab((-4.6, 4.6), (north, north + 0.1), wall));
        physics.insert_static(slab((-4.6, -4.5), (south - 0.1, north), wall));
        physics.insert_static(slab((4.5, 4.6), (south - 0.1, north), wall));
        physics.insert_static(slab((-4.6, -2.0), (south - 0.1, south), wall));
        physics.insert_static(slab((2.0, 4.6), (south - 0.1, south), wall));
        let ball = physics.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(START.0, START.1, RADIUS))
                .lock_rotations()
                .linear_damping(DAMPING)
                .can_sleep(false),
            ColliderBuilder::ball(RADIUS).mass(1.0).friction(0.0),
        );
        let inf = f32::INFINITY;
        Self {
            physics,
            ball,
            rng: ChaCha8Rng::seed_from_u64(0),
            wind: 0.0,
            steps: 0,
            max_steps,
            wind_max,
            motor_noise: 0.0,
            normalize,
            obs_space: Space::new(
                vec![-5.0, -5.0, -2.5, -1.0, -1.0, -1.0, -1.0, -inf, -inf, -inf],
                vec![5.0, 5.0, 1.0, 1.0, 1.0, 1.0, 1.0, inf, inf, inf],
            ),
            act_space: Space::new(vec![-1.0; 2], vec![1.0; 2]),
        }
    }

    /// The same environment with motor noise `sigma` (see the module docs; 0 disables it).
    pub fn with_motor_noise(mut self, sigma: f32) -> Self {
        self.motor_noise = sigma;
        self
    }

    /// Registry constructor; options `max_steps=80`, `wind=7` (F_max in N, 0 disables the
    /// wind), `motor_noise=0` (relative force noise σ), `normalize=1`.
    pub fn from_options(mut o: Options) -> Result<Box<dyn Env>, EnvError> {
        let max_steps = o.take("max_steps", 80.0);
        let wind = o.take("wind", DEFAULT_WIND as f64);
        let motor_noise = o.take("motor_noise", 0.0);
        let normalize = o.take("normalize", 1.0) != 0.0;
        o.finish("three_bridges")?;
        if !(1.0..=1e9).contains(&max_steps) {
            return Err(EnvError::Option(format!(
                "max_steps {max_steps} out of range"
            )));
        }
        if !(0.0..=1e3).contains(&wind) {
            return Err(EnvError::Option(format!(
                "wind {wind} must be in [0, 1000]"
            )));
        }
        if !(0.0..=10.0).contains(&motor_noise) {
            return Err(EnvError::Option(format!(
                "motor_noise {motor_noise} must be in [0, 10]"
            )));
        }
        Ok(Box::new(
            Self::new(max_steps as u32, wind as f32, normalize)
                .with_motor_noise(motor_noise as f32),
        ))
    }

    /// Whether the ball at `(x, y, z)` is on (or just above) the middle bridge.
    fn on_middle_bridge(x: f32, y: f32, z: f32) -> bool {
        (-2.0..=2.0).contains(&x) && y.abs() <= MIDDLE_HALF_WIDTH + RADIUS && z > -0.5
    }

    fn cost(&self, obs: &[f32], next: &[f32]) -> f32 {
        if next[2] < Z_DEATH {
            1.0
        } else if next[0] >= X_STAR {
            0.0
        } else if self.normalize {
            (obs[0] - X_STAR).abs() / START_DIST
        } else {
            (obs[0] - X_STAR).abs()
        }
    }
}

impl Env for ThreeBridges {
    fn name(&self) -> &str {
        "three_bridges"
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
        let x = START.0 + rng.random_range(-0.1..0.1);
        let y = START.1 + rng.random_range(-0.1..0.1);
        *self = Self::new(self.max_steps, self.wind_max, self.normalize)
            .with_motor_noise(self.motor_noise);
        let b = self.physics.body_mut(self.ball);
        b.set_translation(Vector::new(x, y, RADIUS), true);
        self.rng = rng;
        self.wind = 0.0;
        self.steps = 0;
        let mut o = vec![0.0; OBS_DIM];
        self.observe(&mut o);
        o
    }
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        let mut before = [0.0f32; OBS_DIM];
        self.observe(&mut before);
        if self.steps % WIND_PERIOD == 0 {
            self.wind = if self.wind_max > 0.0 {
                self.rng.random_range(0.0..self.wind_max)
            } else {
                0.0
            };
        }
        if before[2] >= Z_DEATH {
            let mut fx = action[0].clamp(-1.0, 1.0) * FORCE;
            let mut fy = action[1].clamp(-1.0, 1.0) * FORCE;
            if self.motor_noise > 0.0 {
                let (ex, ey): (f32, f32) = (
                    self.rng.sample(StandardNormal),
                    self.rng.sample(StandardNormal),
                );
                fx *= 1.0 + self.motor_noise * ex;
                fy *= 1.0 + self.motor_noise * ey;
            }
            if Self::on_middle_bridge(before[0], before[1], before[2]) {
                fy -= self.wind;
            }
            let b = self.physics.body_mut(self.ball);
            b.reset_forces(false);
            b.add_force(Vector::new(fx, fy, 0.0), true);
            self.physics.step();
            let b = self.physics.body_mut(self.ball);
            if b.translation().z < Z_DEATH {
                // Dead: the lava holds the ball where it is.
                b.set_linvel(Vector::ZERO, false);
                b.set_body_type(RigidBodyType::Fixed, false);
            }
        }
        self.steps += 1;
        self.observe(obs);
        StepInfo {
            reward: -self.cost(&before, obs),
            terminated: false,
            truncated: self.steps >= self.max_steps,
        }
    }
    fn observe(&self, obs: &mut [f32]) {
        let b = self.physics.body(self.ball);
        let p = b.translation();
        let q = b.rotation();
        let v = b.linvel();
        obs.copy_from_slice(&[p.x, p.y, p.z, q.w, q.x, q.y, q.z, v.x, v.y, v.z]);
    }
    fn snapshot(&self) -> Snapshot {
        Box::new(State {
            physics: self.physics.state.clone(),
            rng: self.rng.clone(),
            wind: self.wind,
            steps: self.steps,
        })
    }
    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), EnvError> {
        let s = snapshot_as::<State>(snapshot)?;
        self.physics.state.clone_from(&s.physics);
        self.rng = s.rng.clone();
        self.wind = s.wind;
        self.steps = s.steps;
        Ok(())
    }
    fn set_state_from_observation(&mut self, obs: &[f32]) -> Result<(), EnvError> {
        if obs.len() != OBS_DIM {
            return Err(EnvError::Length {
                expected: OBS_DIM,
                got: obs.len(),
            });
        }
        let b = self.physics.body_mut(self.ball);
        let dead = obs[2] < Z_DEATH;
        b.set_body_type(
            if dead {
                RigidBodyType::Fixed
            } else {
                RigidBodyType::Dynamic
            },
            true,
        );
        b.set_translation(Vector::new(obs[0], obs[1], obs[2]), true);
        b.set_rotation(Rotation::from_xyzw(obs[4], obs[5], obs[6], obs[3]), true);
        b.set_linvel(Vector::new(obs[7], obs[8], obs[9]), true);
        b.set_angvel(Vector::ZERO, true);
        Ok(())
    }
    fn observation_is_state(&self) -> bool {
        true
    }
    fn reseed_noise(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }
    fn cost_batch(&self, obs: &[f32], _act: &[f32], next_obs: &[f32], out: &mut [f32]) {
        for (i, c) in out.iter_mut().enumerate() {
            let r = i * OBS_DIM..(i + 1) * OBS_DIM;
            *c = self.cost(&obs[r.clone()], &next_obs[r]);
        }
    }
    fn boxed_clone(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Drives to `(x, y_lane)` lanes with a P-controller: first to the lane on the start
    /// platform, then straight along +x. Returns (crossed, fell).
    fn run(seed: u64, lane: f32, correct_on_bridge: bool) -> (bool, bool) {
        run_wind(seed, lane, correct_on_bridge, DEFAULT_WIND)
    }

    fn run_wind(seed: u64, lane: f32, correct_on_bridge: bool, wind: f32) -> (bool, bool) {
        let mut env = ThreeBridges::new(80, wind, true);
        let mut o = env.reset(seed);
        let mut fell = false;
        for _ in 0..80 {
            let on_platform = o[0] < -2.1;
            let ey = lane - o[1];
            let a = if on_platform && ey.abs() > 0.05 {
                [0.3, (3.0 * ey - 1.0 * o[8]).clamp(-1.0, 1.0)]
            } else if on_platform || correct_on_bridge {
                [1.0, (3.0 * ey - 1.0 * o[8]).clamp(-1.0, 1.0)]
            } else {
                [1.0, 0.0]
            };
            let i = env.step_into(&a, &mut o);
            if o[2] < Z_DEATH {
                assert_eq!(i.reward, -1.0);
                fell = true;
            }
            if o[0] >= X_STAR && o[2] >= Z_DEATH {
                assert_eq!(i.reward, 0.0);
            }
        }
        // Crossed: standing on the goal platform at the end.
        let crossed = o[0] >= X_STAR && o[2] > 0.0;
        (crossed, fell)
    }

    #[test]
    fn straight_push_over_the_middle_bridge_falls_more_often_than_it_crosses() {
        let (mut crossed, mut fell) = (0, 0);
        for seed in 0..50 {
            let (c, f) = run(seed, 0.0, false);
            crossed += c as u32;
            fell += f as u32;
        }
        assert!(fell > crossed, "fell {fell}, crossed {crossed}");
        assert!(fell >= 35, "fell only {fell} of 50");
    }

    #[test]
    fn middle_bridge_statistics() {
        // Straight push: mostly falls. With lateral feedback against the wind: crossable, but
        // not always safe — the bridge is risky, not impossible.
        let count = |correct: bool| {
            let (mut c, mut f) = (0, 0);
            for seed in 0..50 {
                let (cr, fe) = run(seed, 0.0, correct);
                c += cr as u32;
                f += fe as u32;
            }
            (c, f)
        };
        let (c0, f0) = count(false);
        let (c1, f1) = count(true);
        eprintln!("straight: crossed {c0} fell {f0}; feedback: crossed {c1} fell {f1}");
        assert!(f0 >= 45, "straight push fell only {f0} of 50");
        assert!((8..=40).contains(&c1), "feedback crossed {c1} of 50");
        assert_eq!(c1 + f1, 50);
    }

    #[test]
    fn snapshot_on_the_windy_bridge_continues_bit_identically() {
        let mut env = ThreeBridges::new(80, DEFAULT_WIND, true);
        let mut o = env.reset(9);
        for _ in 0..16 {
            env.step_into(&[1.0, 0.0], &mut o);
        }
        assert!(ThreeBridges::on_middle_bridge(o[0], o[1], o[2]), "{o:?}");
        let snap = env.snapshot();
        let run = |env: &mut ThreeBridges| {
            let mut o = [0.0f32; OBS_DIM];
            (0..40)
                .map(|_| {
                    env.step_into(&[0.8, 0.1], &mut o);
                    o.map(f32::to_bits)
                })
                .collect::<Vec<_>>()
        };
        let a = run(&mut env);
        env.restore(&snap).unwrap();
        let b = run(&mut env);
        assert_eq!(a, b);
        // The wind is really random: another noise seed gives another trajectory.
        env.restore(&snap).unwrap();
        env.reseed_noise(12345);
        let c = run(&mut env);
        assert_ne!(a, c);
    }

    #[test]
    fn lower_and_upper_routes_never_fall_and_cross_in_time() {
        for seed in 0..50 {
            assert_eq!(
                run(seed, LOWER_Y, true),
                (true, false),
                "lower, seed {seed}"
            );
        }
        for seed in 0..10 {
            assert_eq!(
                run(seed, UPPER_Y, true),
                (true, false),
                "upper, seed {seed}"
            );
        }
    }

    #[test]
    fn without_wind_the_middle_bridge_is_safe_and_the_walls_hold() {
        let mut env = ThreeBridges::new(80, 0.0, true);
        let mut o = env.reset(0);
        for _ in 0..80 {
            env.step_into(&[1.0, 0.0], &mut o);
        }
        assert!(o[0] >= X_STAR && o[2] > 0.0, "{o:?}");
        // Pushing west into the wall keeps the ball on the platform.
        let mut o = env.reset(0);
        for _ in 0..80 {
            env.step_into(&[-1.0, 0.5], &mut o);
        }
        assert!(o[0] > -4.5 && o[1] < 3.0 && o[2] > 0.0, "{o:?}");
        // Rotations are locked: the quaternion stays the identity.
        assert_eq!(&o[3..7], &[1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn motor_noise_spreads_moving_copies_only() {
        // Copies with different noise seeds: pushing spreads them, standing still does not,
        // and equal seeds give equal trajectories.
        let run = |seed: u64, action: [f32; 2]| {
            let mut env = ThreeBridges::new(80, 0.0, true).with_motor_noise(0.2);
            let mut o = env.reset(3);
            env.reseed_noise(seed);
            for _ in 0..20 {
                env.step_into(&action, &mut o);
            }
            o
        };
        let xs: Vec<f32> = (0..16).map(|s| run(s, [1.0, 0.0])[0]).collect();
        let mean = xs.iter().sum::<f32>() / 16.0;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 16.0).sqrt();
        assert!(sd > 0.01, "pushing copies did not spread: sd {sd}");
        let still: Vec<f32> = (0..4).map(|s| run(s, [0.0, 0.0])[0]).collect();
        assert!(still.iter().all(|&x| x == still[0]), "{still:?}");
        assert_eq!(run(7, [0.5, 0.3]), run(7, [0.5, 0.3]));
        // The registry option reaches the environment.
        let mut e = crate::make("three_bridges:wind=0,motor_noise=0.2").unwrap();
        let mut o = e.reset(3);
        e.reseed_noise(1);
        for _ in 0..20 {
            e.step_into(&[1.0, 0.0], &mut o);
        }
        assert_eq!(o, run(1, [1.0, 0.0]));
        assert!(crate::make("three_bridges:motor_noise=-1").is_err());
    }

    #[test]
    fn dead_is_absorbing_with_reward_minus_one() {
        let mut env = ThreeBridges::new(80, 0.0, true);
        let mut o = env.reset(0);
        // Go onto the middle bridge, then sideways into the lava.
        for _ in 0..20 {
            env.step_into(&[1.0, 0.0], &mut o);
        }
        let mut rewards = vec![];
        for _ in 0..40 {
            rewards.push(env.step_into(&[0.0, -1.0], &mut o).reward);
        }
        assert!(o[2] < Z_DEATH);
        let frozen = o.clone();
        for _ in 0..5 {
            let i = env.step_into(&[1.0, 1.0], &mut o);
            assert_eq!(i.reward, -1.0);
        }
        assert_eq!(o, frozen);
        assert_eq!(*rewards.last().unwrap(), -1.0);
        // Setting a live state from an observation revives the ball (velocity included).
        let mut live = frozen.clone();
        live[0..3].copy_from_slice(&[-2.5, 0.0, RADIUS]);
        live[7..10].copy_from_slice(&[1.0, 0.5, 0.0]);
        env.set_state_from_observation(&live).unwrap();
        let i = env.step_into(&[0.0, 0.0], &mut o);
        assert!(i.reward > -1.0 && o[2] > 0.0, "{o:?}");
        assert!(
            o[0] > -2.5 + 0.04 && o[1] > 0.02,
            "velocity was not set: {o:?}"
        );
    }
}
