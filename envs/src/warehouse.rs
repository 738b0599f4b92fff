//! Warehouse (thesis 3.3, eq. 3.20–3.23, Table B.1): the CWYC environment, analytic and fast.
//!
//! A 20 × 20 arena (`[−10, 10]²`) with a robot the agent drives and four objects:
//!
//! | task | entity | behaviour |
//! | --- | --- | --- |
//! | 0 | robot | 2-D double integrator with friction, driven by forces `(F_x, F_y)` |
//! | 1 | forklift | picked up when the robot comes within 0.5 of it |
//! | 2 | anvil | picked up when the *held* forklift comes within 0.5 of it |
//! | 3 | cone | bolted (never moves) in a random half of the trials, else like the forklift |
//! | 4 | drone | hovers: random walk (0.2 · U(−1, 1)² per step) kept within [`HOVER`] of its home, never controllable |
//!
//! Held objects keep their offset to the robot: each step they move by the robot's
//! displacement (clamped to the arena). Possession lasts until the end of the trial. Objects
//! are not obstacles.
//!
//! - **Observation / state** (16, eq. 3.21): `[o⁰, o¹, o², o³, o⁴, ẋ, ẏ, p¹, p², p³, p⁴]` with
//!   `oᵀ = (x, y)` of robot, forklift, anvil, cone, drone (dims `2T, 2T+1`), the robot's
//!   velocity (dims 10, 11) and the possession indicators (dims 12–15, 0 or 1; `p⁴` is always 0).
//!   The state is kept as exactly these 16 `f32`, so `o = s` (eq. 3.20) holds literally.
//!   Hidden noise-process state: whether the cone is bolted, the drone's home and RNG; on
//!   [`Env::set_state_from_observation`] they stay as they are, except that `p³ = 1` implies an
//!   unbolted cone and a drone set farther than [`HOVER`] from home gets a new home there.
//! - **Action** (2, eq. 3.22): `(F_x, F_y) ∈ [−1, 1]²` (clipped).
//! - **Dynamics**: period 0.1; `v' = v + 0.1·(2·F − v)` (friction 1 s⁻¹, top speed 2 per
//!   axis), `x' = clip(x + 0.1·v')` into the arena (the velocity component into a wall is
//!   zeroed).
//! - **Reward** (eq. 3.23 for one task, on the next observation): `−‖oᵀ' − g‖²` for the task
//!   `T` = option `task` (default 2, the anvil) and the goal `g = (goal_x, goal_y)` (default
//!   `(0, 0)`). CWYC computes its own per-task rewards from [`Env::task_spaces`]; a goal is
//!   reached when `‖oᵀ − g‖ ≤ δ = 1.0` ([`DELTA`], Table B.1), see [`Warehouse::success`].
//!   Never terminates; truncated after `T_max = 1600` steps (option `max_steps`).
//! - **Reset**: the robot starts at rest in the middle; forklift, anvil, cone and drone are
//!   placed uniformly in `[−9, 9]²`, at least 2 from the robot and from each other; the cone is
//!   bolted with probability 1/2; the drone's home is where it starts.
//! - **Goals** ([`Env::sample_goal`], Alg. 1 line 3): uniform in `[−9, 9]²`, at least
//!   [`GOAL_MIN_DIST`] from the task's entity.
//! - **Smaller presets**: option `arena=h` sets the half-side (placement and goals then in
//!   `[−(h−1), h−1]²`), `grab=r` the pick-up distance; `arena=4,grab=1.5` is `experiment
//!   cwyc`'s preset (random contacts are frequent, and a robot within δ of a point within
//!   ½ δ of an object holds it).
//!   [`Warehouse::scripted_action`] is the hand-written controller that measures the
//!   ceiling of a preset.
//!
//! **Competence ceiling: 70 %** (thesis 3.5.1), i.e. `(1 + 1 + 1 + ½ + 0) / 5`: robot,
//! forklift and anvil can always be brought to their goals, the cone in the half of the trials
//! where it is free, the drone never. That needs the uncontrollable entities to reach no goal
//! by chance: a hovering drone stays within `HOVER` = 1 of its home and a bolted cone stays
//! put, while goals lie at least `GOAL_MIN_DIST` = 3.5 from the entity, more than
//! `HOVER + δ` = 2 away. (With a free random walk and goals uniform in the arena the drone
//! reached its goal by chance in 11.7 % of 4000 random-action trials and a bolted cone in
//! 0.8 %, a ceiling of 72.4 %; the test `competence_ceiling_is_seventy_percent` pins 0 %.)
//!
//! Differences from the thesis: an analytic simulator instead of MuJoCo, with our own
//! constants (grab radius, forces, friction, drone flight); the thesis gives only the arena
//! size, `T_max`, δ and the interaction rules.

use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{snapshot_as, Env, EnvError, Options, Snapshot, Space, StepInfo, TaskSpace};

/// Observation dimension.
pub const OBS_DIM: usize = 16;
/// Goal-reaching threshold δ (Table B.1).
pub const DELTA: f32 = 1.0;
/// Half of the arena's side.
pub const HALF_ARENA: f32 = 10.0;
/// Distance at which the robot (or the held forklift) picks an object up.
pub const GRAB: f32 = 0.5;
/// Largest distance of the drone from its home.
pub const HOVER: f32 = 1.0;
/// Smallest distance of a sampled goal from its task's entity.
pub const GOAL_MIN_DIST: f32 = 3.5;
/// Smallest half-side (option `arena`): room for four objects 2 apart and goals
/// [`GOAL_MIN_DIST`] from any point of the placement square.
pub const MIN_HALF_ARENA: f32 = 3.5;
const DT: f32 = 0.1;
const FORCE: f32 = 2.0;
const FRICTION: f32 = 1.0;
const DRONE_STEP: f32 = 0.2;
/// Task names in task order.
pub const TASKS: [&str; 5] = ["robot", "forklift", "anvil", "cone", "drone"];
/// Index of the velocity in the observation.
pub const VEL: usize = 10;
/// Index of `p¹` in the observation (`p^i` is at `POSSESS + i − 1`).
pub const POSSESS: usize = 12;

#[derive(Debug, Clone, PartialEq)]
struct State {
    s: [f32; OBS_DIM],
    bolted: bool,
    home: [f32; 2],
    rng: ChaCha8Rng,
    steps: u32,
}

/// The Warehouse environment (see the module docs).
#[derive(Debug, Clone)]
pub struct Warehouse {
    st: State,
    max_steps: u32,
    half: f32,
    grab: f32,
    task: usize,
    goal: [f32; 2],
    obs_space: Space,
    act_space: Space,
}

fn dist2(a: &[f32], b: &[f32]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

impl Warehouse {
    /// A warehouse whose reward is task `task` (0–4) with goal `goal`.
    pub fn new(max_steps: u32, task: usize, goal: [f32; 2]) -> Self {
        Self::with_arena(max_steps, task, goal, HALF_ARENA, GRAB)
    }

    /// A warehouse with half-side `half` (≥ [`MIN_HALF_ARENA`]) and pick-up distance `grab`.
    pub fn with_arena(max_steps: u32, task: usize, goal: [f32; 2], half: f32, grab: f32) -> Self {
        assert!(task < 5, "task {task} out of range");
        assert!(half >= MIN_HALF_ARENA, "arena half-side {half} too small");
        let h = half;
        let mut low = vec![-h; 10];
        low.extend([-FORCE / FRICTION, -FORCE / FRICTION, 0.0, 0.0, 0.0, 0.0]);
        let mut high = vec![h; 10];
        high.extend([FORCE / FRICTION, FORCE / FRICTION, 1.0, 1.0, 1.0, 1.0]);
        let mut w = Self {
            st: State {
                s: [0.0; OBS_DIM],
                bolted: false,
                home: [0.0; 2],
                rng: ChaCha8Rng::seed_from_u64(0),
                steps: 0,
            },
            max_steps,
            half,
            grab,
            task,
            goal,
            obs_space: Space::new(low, high),
            act_space: Space::new(vec![-1.0; 2], vec![1.0; 2]),
        };
        w.reset(0);
        w
    }

    /// Registry constructor; options `max_steps=1600`, `task=2`, `goal_x=0`, `goal_y=0`,
    /// `arena=10` (half-side), `grab=0.5`.
    pub fn from_options(mut o: Options) -> Result<Box<dyn Env>, EnvError> {
        let max_steps = o.take("max_steps", 1600.0);
        let task = o.take("task", 2.0);
        let gx = o.take("goal_x", 0.0);
        let gy = o.take("goal_y", 0.0);
        let half = o.take("arena", HALF_ARENA as f64);
        let grab = o.take("grab", GRAB as f64);
        o.finish("warehouse")?;
        if !(MIN_HALF_ARENA as f64..=1e3).contains(&half) {
            return Err(EnvError::Option(format!(
                "arena {half} must be in {MIN_HALF_ARENA}..=1000"
            )));
        }
        if !(0.01..=2.0).contains(&grab) {
            return Err(EnvError::Option(format!("grab {grab} must be in 0.01..=2")));
        }
        if !(1.0..=1e9).contains(&max_steps) {
            return Err(EnvError::Option(format!(
                "max_steps {max_steps} out of range"
            )));
        }
        if !(0.0..=4.0).contains(&task) || task.fract() != 0.0 {
            return Err(EnvError::Option(format!("task {task} must be 0..=4")));
        }
        if !(-half..=half).contains(&gx) || !(-half..=half).contains(&gy) {
            return Err(EnvError::Option("goal must lie in the arena".into()));
        }
        Ok(Box::new(Self::with_arena(
            max_steps as u32,
            task as usize,
            [gx as f32, gy as f32],
            half as f32,
            grab as f32,
        )))
    }

    /// Whether the cone is bolted to the floor in this trial.
    pub fn cone_bolted(&self) -> bool {
        self.st.bolted
    }

    /// Whether task `task`'s entity is within δ of `goal` in `obs` (eq. 3.19).
    pub fn success(obs: &[f32], task: usize, goal: [f32; 2]) -> bool {
        dist2(&obs[2 * task..2 * task + 2], &goal) <= DELTA * DELTA
    }

    /// The scripted controller that measures the ceiling: a PD force towards what task
    /// `task` needs next (the forklift, then the anvil with the held forklift, …), with the
    /// held object's offset subtracted once it is carried. The drone's task drives to the
    /// goal (the drone cannot be moved).
    pub fn scripted_action(obs: &[f32], task: usize, goal: [f32; 2]) -> [f32; 2] {
        let at = |e: usize| [obs[2 * e], obs[2 * e + 1]];
        let held = |e: usize| obs[POSSESS + e - 1] == 1.0;
        let robot = at(0);
        // Where the robot must be for entity `e` (carried at its offset) to be at `p`.
        let carry = |e: usize, p: [f32; 2]| {
            let o = at(e);
            [p[0] - (o[0] - robot[0]), p[1] - (o[1] - robot[1])]
        };
        let target = match task {
            1 | 3 if !held(task) => at(task),
            1 | 3 => carry(task, goal),
            2 if !held(1) => at(1),
            2 if !held(2) => carry(1, at(2)),
            2 => carry(2, goal),
            _ => goal,
        };
        std::array::from_fn(|k| (2.0 * (target[k] - obs[k]) - obs[VEL + k]).clamp(-1.0, 1.0))
    }

    fn cost(&self, next: &[f32]) -> f32 {
        dist2(&next[2 * self.task..2 * self.task + 2], &self.goal)
    }
}

impl Env for Warehouse {
    fn name(&self) -> &str {
        "warehouse"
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
        let mut s = [0.0f32; OBS_DIM];
        let m = self.half - 1.0;
        for obj in 1..5 {
            loop {
                let p = [rng.random_range(-m..m), rng.random_range(-m..m)];
                if (0..obj).all(|o| dist2(&p, &s[2 * o..2 * o + 2]) >= 4.0) {
                    s[2 * obj..2 * obj + 2].copy_from_slice(&p);
                    break;
                }
            }
        }
        let bolted = rng.random_bool(0.5);
        self.st = State {
            s,
            bolted,
            home: [s[8], s[9]],
            rng,
            steps: 0,
        };
        s.to_vec()
    }
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        let h = self.half;
        let st = &mut self.st;
        let s = &mut st.s;
        let old = [s[0], s[1]];
        for k in 0..2 {
            let f = FORCE * action[k].clamp(-1.0, 1.0);
            let mut v = s[VEL + k] + DT * (f - FRICTION * s[VEL + k]);
            let mut x = s[k] + DT * v;
            if x > h || x < -h {
                x = x.clamp(-h, h);
                v = 0.0;
            }
            s[k] = x;
            s[VEL + k] = v;
        }
        let delta = [s[0] - old[0], s[1] - old[1]];
        // Held objects move with the robot.
        for obj in 1..4 {
            if s[POSSESS + obj - 1] == 1.0 {
                for k in 0..2 {
                    s[2 * obj + k] = (s[2 * obj + k] + delta[k]).clamp(-h, h);
                }
            }
        }
        // Pick-ups (after the move).
        let g2 = self.grab * self.grab;
        let robot = [s[0], s[1]];
        if s[POSSESS] == 0.0 && dist2(&robot, &s[2..4]) <= g2 {
            s[POSSESS] = 1.0;
        }
        if s[POSSESS] == 1.0 && s[POSSESS + 1] == 0.0 && dist2(&s[2..4], &s[4..6]) <= g2 {
            s[POSSESS + 1] = 1.0;
        }
        if !st.bolted && s[POSSESS + 2] == 0.0 && dist2(&robot, &s[6..8]) <= g2 {
            s[POSSESS + 2] = 1.0;
        }
        // The drone flies on its own.
        let (dx, dy): (f32, f32) = (
            st.rng.random_range(-1.0..1.0),
            st.rng.random_range(-1.0..1.0),
        );
        let mut d = [
            s[8] + DRONE_STEP * dx - st.home[0],
            s[9] + DRONE_STEP * dy - st.home[1],
        ];
        let r = (d[0] * d[0] + d[1] * d[1]).sqrt();
        if r > HOVER {
            d = [d[0] * HOVER / r, d[1] * HOVER / r];
        }
        s[8] = (st.home[0] + d[0]).clamp(-h, h);
        s[9] = (st.home[1] + d[1]).clamp(-h, h);
        st.steps += 1;
        obs.copy_from_slice(s);
        StepInfo {
            reward: -self.cost(obs),
            terminated: false,
            truncated: self.st.steps >= self.max_steps,
        }
    }
    fn observe(&self, obs: &mut [f32]) {
        obs.copy_from_slice(&self.st.s);
    }
    fn snapshot(&self) -> Snapshot {
        Box::new(self.st.clone())
    }
    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), EnvError> {
        self.st.clone_from(snapshot_as::<State>(snapshot)?);
        Ok(())
    }
    fn set_state_from_observation(&mut self, obs: &[f32]) -> Result<(), EnvError> {
        if obs.len() != OBS_DIM {
            return Err(EnvError::Length {
                expected: OBS_DIM,
                got: obs.len(),
            });
        }
        let s = &mut self.st.s;
        s.copy_from_slice(obs);
        for x in &mut s[..10] {
            *x = x.clamp(-self.half, self.half);
        }
        for p in &mut s[POSSESS..] {
            *p = if *p >= 0.5 { 1.0 } else { 0.0 };
        }
        s[POSSESS + 3] = 0.0;
        if s[POSSESS + 2] == 1.0 {
            self.st.bolted = false;
        }
        if dist2(&s[8..10], &self.st.home) > HOVER * HOVER {
            self.st.home = [s[8], s[9]];
        }
        Ok(())
    }
    fn observation_is_state(&self) -> bool {
        true
    }
    fn reseed_noise(&mut self, seed: u64) {
        self.st.rng = ChaCha8Rng::seed_from_u64(seed);
    }
    fn cost_batch(&self, _obs: &[f32], _act: &[f32], next_obs: &[f32], out: &mut [f32]) {
        for (i, c) in out.iter_mut().enumerate() {
            *c = self.cost(&next_obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
        }
    }
    fn task_spaces(&self) -> Vec<TaskSpace> {
        TASKS
            .iter()
            .enumerate()
            .map(|(t, n)| TaskSpace {
                name: n.to_string(),
                dims: vec![2 * t, 2 * t + 1],
            })
            .collect()
    }
    fn sample_goal(&self, task: usize, obs: &[f32], rng: &mut dyn RngCore, goal: &mut [f32]) {
        let at = [obs[2 * task], obs[2 * task + 1]];
        let m = self.half - 1.0;
        loop {
            let p = [rng.random_range(-m..m), rng.random_range(-m..m)];
            if dist2(&p, &at) >= GOAL_MIN_DIST * GOAL_MIN_DIST {
                goal.copy_from_slice(&p);
                return;
            }
        }
    }
    fn boxed_clone(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// PD force towards `target` for the robot.
    fn towards(o: &[f32], target: [f32; 2]) -> [f32; 2] {
        std::array::from_fn(|k| (2.0 * (target[k] - o[k]) - 1.0 * o[VEL + k]).clamp(-1.0, 1.0))
    }

    fn drive(env: &mut Warehouse, o: &mut [f32], target: impl Fn(&[f32]) -> [f32; 2], n: usize) {
        let mut next = vec![0.0; OBS_DIM];
        for _ in 0..n {
            let a = towards(o, target(o));
            let anvil_before = [o[4], o[5]];
            let held_forklift = o[POSSESS] == 1.0;
            env.step_into(&a, &mut next);
            if !held_forklift {
                assert_eq!(
                    [next[4], next[5]],
                    anvil_before,
                    "anvil moved without forklift"
                );
            }
            o.copy_from_slice(&next);
        }
    }

    #[test]
    fn anvil_moves_only_with_the_forklift() {
        let mut moved_with_forklift = 0;
        for seed in 0..20 {
            let mut env = Warehouse::new(1600, 2, [0.0, 0.0]);
            let mut o = env.reset(seed);
            let anvil0 = [o[4], o[5]];
            // Drive onto the anvil without the forklift (may pick up the forklift on the way
            // only if it happens to lie there; `drive` checks the rule every step).
            drive(&mut env, &mut o, |o| [o[4], o[5]], 150);
            if o[POSSESS] == 0.0 {
                assert_eq!([o[4], o[5]], anvil0);
                assert_eq!(o[POSSESS + 1], 0.0);
            }
            // Fetch the forklift, then the anvil, then bring it to the middle.
            drive(&mut env, &mut o, |o| [o[2], o[3]], 150);
            assert_eq!(o[POSSESS], 1.0, "seed {seed}: forklift not picked up");
            drive(
                &mut env,
                &mut o,
                |o| {
                    // Steer so that the forklift (held at an offset) reaches the anvil.
                    [o[4] - (o[2] - o[0]), o[5] - (o[3] - o[1])]
                },
                200,
            );
            assert_eq!(o[POSSESS + 1], 1.0, "seed {seed}: anvil not picked up");
            drive(&mut env, &mut o, |o| [-(o[4] - o[0]), -(o[5] - o[1])], 200);
            assert!(Warehouse::success(&o, 2, [0.0, 0.0]), "seed {seed}: {o:?}");
            moved_with_forklift += 1;
        }
        assert_eq!(moved_with_forklift, 20);
        // Random actions: the anvil stays unless the forklift is held.
        for seed in 0..20 {
            let mut env = Warehouse::new(1600, 2, [0.0, 0.0]);
            let mut o = env.reset(100 + seed);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut next = vec![0.0; OBS_DIM];
            for _ in 0..1600 {
                let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
                env.step_into(&a, &mut next);
                if o[POSSESS] == 0.0 {
                    assert_eq!([next[4], next[5]], [o[4], o[5]]);
                }
                o.copy_from_slice(&next);
            }
        }
    }

    #[test]
    fn drone_never_responds_to_actions_and_is_never_held() {
        let mut a = Warehouse::new(1600, 4, [0.0, 0.0]);
        let mut b = a.clone();
        let mut oa = a.reset(5);
        let mut ob = b.reset(5);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut moved = 0.0f32;
        for _ in 0..1600 {
            let ua = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            // b chases the drone.
            let ub = towards(&ob, [ob[8], ob[9]]);
            let prev = [oa[8], oa[9]];
            a.step_into(&ua, &mut oa);
            b.step_into(&ub, &mut ob);
            assert_eq!(
                [oa[8], oa[9]],
                [ob[8], ob[9]],
                "drone depends on the actions"
            );
            assert_eq!(ob[POSSESS + 3], 0.0);
            moved += (oa[8] - prev[0]).abs() + (oa[9] - prev[1]).abs();
        }
        assert!(moved > 10.0, "the drone must fly");
    }

    /// Random actions for many trials: with goals from `sample_goal`, the drone and a bolted
    /// cone never reach theirs, so the ceiling is (3 + ½) / 5; the robot, forklift and anvil
    /// are reachable (see `anvil_moves_only_with_the_forklift`), and a free cone is carried
    /// like the forklift (see the cone test).
    #[test]
    fn competence_ceiling_is_seventy_percent() {
        let mut env = Warehouse::new(1600, 4, [0.0, 0.0]);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut obs = vec![0.0; OBS_DIM];
        let (mut bolted, mut trials, mut drone_hits, mut cone_hits) = (0, 0, 0, 0);
        for seed in 0..400 {
            let o = env.reset(seed);
            let home = [o[8], o[9]];
            let (mut gd, mut gc) = ([0.0f32; 2], [0.0f32; 2]);
            env.sample_goal(4, &o, &mut rng, &mut gd);
            env.sample_goal(3, &o, &mut rng, &mut gc);
            assert!(dist2(&gd, &o[8..10]) >= GOAL_MIN_DIST * GOAL_MIN_DIST);
            assert!(gd.iter().all(|g| g.abs() <= 9.0));
            let is_bolted = env.cone_bolted();
            let (mut hit_d, mut hit_c) = (false, false);
            for _ in 0..1600 {
                let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
                env.step_into(&a, &mut obs);
                assert!(dist2(&obs[8..10], &home) <= HOVER * HOVER * 1.0001);
                hit_d |= Warehouse::success(&obs, 4, gd);
                hit_c |= Warehouse::success(&obs, 3, gc);
            }
            trials += 1;
            drone_hits += hit_d as u32;
            if is_bolted {
                bolted += 1;
                cone_hits += hit_c as u32;
            }
        }
        assert_eq!(drone_hits, 0, "the drone reached a goal by chance");
        assert_eq!(cone_hits, 0, "a bolted cone reached a goal by chance");
        let free = (trials - bolted) as f32 / trials as f32;
        let ceiling = (3.0 + free) / 5.0;
        assert!((ceiling - 0.7).abs() < 0.02, "ceiling {ceiling}");
    }

    /// The scripted controller reaches sampled goals for robot, forklift and anvil in
    /// every trial and for the cone exactly when it is free, on the full arena and the quick
    /// preset, so the measured ceiling is the thesis' 70 % up to the share of bolted cones.
    #[test]
    fn scripted_controller_reaches_the_ceiling() {
        for (name, trials) in [
            ("warehouse", 40u64),
            ("warehouse:arena=4,grab=1.5,max_steps=200", 100),
        ] {
            let mut env = crate::make(name).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let mut next = vec![0.0; OBS_DIM];
            for task in 0..5 {
                let mut hits = 0;
                for seed in 0..trials {
                    let mut o = env.reset(seed);
                    let mut g = [0.0f32; 2];
                    env.sample_goal(task, &o, &mut rng, &mut g);
                    let mut hit = false;
                    for _ in 0..env.max_episode_steps() {
                        env.step_into(&Warehouse::scripted_action(&o, task, g), &mut next);
                        std::mem::swap(&mut o, &mut next);
                        if Warehouse::success(&o, task, g) {
                            hit = true;
                            break;
                        }
                    }
                    let bolted = snapshot_as::<State>(&env.snapshot()).unwrap().bolted;
                    match task {
                        3 => assert_eq!(hit, !bolted, "{name} seed {seed}: cone"),
                        4 => assert!(!hit, "{name}: the drone reached a goal"),
                        _ => hits += hit as u64,
                    }
                }
                if task < 3 {
                    assert!(
                        hits * 100 >= trials * 95,
                        "{name} task {task}: {hits}/{trials}"
                    );
                }
            }
        }
        assert!(crate::make("warehouse:arena=3").is_err());
        assert!(crate::make("warehouse:grab=0").is_err());
    }

    #[test]
    fn cone_is_bolted_in_about_half_of_the_resets_and_then_never_moves() {
        let mut env = Warehouse::new(1600, 3, [0.0, 0.0]);
        let bolted = (0..1000u64)
            .filter(|&s| {
                env.reset(s);
                env.cone_bolted()
            })
            .count();
        assert!((400..=600).contains(&bolted), "bolted in {bolted} of 1000");
        let (mut saw_bolted, mut saw_free) = (false, false);
        for seed in 0..10 {
            let mut o = env.reset(seed);
            let cone0 = [o[6], o[7]];
            drive(&mut env, &mut o, |o| [o[6], o[7]], 150);
            drive(&mut env, &mut o, |_| [0.0, 0.0], 150);
            if env.cone_bolted() {
                saw_bolted = true;
                assert_eq!([o[6], o[7]], cone0, "bolted cone moved");
                assert_eq!(o[POSSESS + 2], 0.0);
            } else {
                saw_free = true;
                assert_eq!(o[POSSESS + 2], 1.0);
                assert!(
                    dist2(&o[6..8], &[0.0, 0.0]) < 1.0,
                    "free cone not carried: {o:?}"
                );
            }
        }
        assert!(saw_bolted && saw_free);
    }

    #[test]
    fn robot_is_a_damped_double_integrator_in_the_arena() {
        let mut env = Warehouse::new(1600, 0, [0.0, 0.0]);
        let mut o = env.reset(0);
        assert_eq!(&o[0..2], &[0.0, 0.0]);
        env.step_into(&[1.0, 0.0], &mut o);
        assert!((o[VEL] - 0.2).abs() < 1e-6 && (o[0] - 0.02).abs() < 1e-6);
        for _ in 0..1000 {
            env.step_into(&[1.0, -1.0], &mut o);
        }
        assert_eq!((o[0], o[1]), (HALF_ARENA, -HALF_ARENA));
        assert_eq!(env.task_spaces().len(), 5);
        assert_eq!(env.task_spaces()[3].dims, vec![6, 7]);
    }
}
