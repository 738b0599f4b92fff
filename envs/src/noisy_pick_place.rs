//! NoisyPickPlace: the thesis' "Noisy Fetch Pick&Place" (5.3) as a Cartesian gripper in
//! rapier3d, z up, metres.
//!
//! ## Scene
//!
//! A table (top at z = 0, x ∈ [−0.5, 0.5], y ∈ [−0.5, 0.5]); a 5 cm cube of 0.1 kg with
//! friction 1 starting at `(0, −0.25, 0.025)`; a fixed in-air target at `(0, 0.25, 0.15)` on
//! the far side; the end-effector starts open at `(0, −0.1, 0.15)`. Start and target are
//! fixed, as in the thesis (option `jitter` adds a uniform x/y jitter of that size to the
//! cube's start).
//!
//! ## End-effector and grasp rule
//!
//! The end-effector is a point moved kinematically: `p' = clip(p + 0.05·(dx, dy, dz))` into
//! the workspace x ∈ [−0.35, 0.35], y ∈ [−0.45, 0.45], z ∈ [0.025, 0.45] (it has no collider
//! and cannot push the cube). The finger opening `w ∈ [0, 1]` (1 = open) integrates the grip
//! command `g'` (see noise): `w' = clip(w − 0.5·clip(g', −1, 1), 0, 1)`; the gripper is
//! *closed* when `w ≤ 0.3`.
//!
//! **Attach-when-closed-and-touching**: the cube is grasped in the step in which the fingers
//! close (`w > 0.3` before, `w' ≤ 0.3` after) while the end-effector (its position before
//! that step's move) is within 0.035 m of the cube's centre along each axis; the cube then
//! snaps its centre to the end-effector (keeping its orientation) and moves with it as a
//! kinematic body (its velocity is the end-effector's). It is released as soon as the gripper
//! opens (`w' > 0.3`) and falls as a dynamic body with the end-effector's velocity. Closing
//! before reaching the cube does not grasp it.
//!
//! ## Noise
//!
//! `g' = g + σ·ε`, `ε ~ N(0, 1)`, while the end-effector is on the cube's side of the line
//! `y = 0.2` (option `noise_line`; the thesis' line at y = 1.67 lies similarly close to the
//! target, with the cube at −1.5 and the target at 2.0); σ is option `noise` (default 1.0,
//! 0 disables). ε is drawn every step (the RNG advances identically wherever the gripper is)
//! from a ChaCha8 RNG seeded by [`Env::reset`] / [`Env::reseed_noise`] and held in the
//! snapshot. With σ = 1 a gripper held closed with `g = 1` opens enough to drop the cube in
//! ≈ 5 % of the steps spent in the noisy zone.
//!
//! ## Motion noise (option `motion_noise`, default 0)
//!
//! With `motion_noise = σ_m > 0` the end-effector's move becomes
//! `p' = clip(p + 0.05·(a_xyz + σ_m·ε_xyz))`, three more standard normals drawn per step
//! (everywhere on the table) from the same RNG after the grip noise's ε. A held cube follows.
//! This is continuous position noise, the kind whose spread the probabilistic safety
//! constraint (thesis eq. 5.18) moment-matches; the grip noise alone is a rare discrete drop.
//!
//! ## Loose grasp (option `wobble`, default 0)
//!
//! With `wobble = σ_w > 0` (metres) a held cube is not pinned exactly: after each step its
//! centre is set to `ee' + σ_w·ε_xyz`, three more standard normals drawn per step (drawn
//! only when enabled, after the motion noise's). The offset is fresh every step and does
//! not accumulate (a compliant grasp that wobbles around the fingers), so the held cube's
//! spread is the same at every step of a plan, unlike the motion noise's random walk.
//!
//! ## Spaces
//!
//! - **Observation / state** (21): `[ee_x, ee_y, ee_z, w, attached, cube_x, cube_y,
//!   cube_z, q_w, q_x, q_y, q_z, v_x, v_y, v_z, ω_x, ω_y, ω_z, target_x, target_y,
//!   target_z]` (cube pose, linear and angular velocity; `attached` is 0 or 1). It is the
//!   full state: [`Env::set_state_from_observation`] sets all of it (the target entries are
//!   ignored: the target is fixed).
//! - **Action** (4): `(dx, dy, dz, g) ∈ [−1, 1]⁴` (clipped); `g > 0` closes the gripper.
//!
//! ## Reward
//!
//! `−‖cube' − target‖` on the next state: the distance of the cube to the target only, so it
//! is constant as long as the cube is not moved (partially sparse, as in the thesis). Never
//! terminates; truncated after 50 steps (option `max_steps`).
//!
//! ## Safety region
//!
//! A fragile object, a box with centre `(box_x, box_y, box_z)` (default `(0, 0, 0.06)`) and
//! half extents `(box_hx, box_hy, box_hz)` (default `(0.1, 0.03, 0.06)`), stands on the table
//! between the cube and the target. It has no collider: it is a constraint region only,
//! reported by [`Env::safety_regions`] twice, for the end-effector (`fragile_object`, dims
//! 0–2) and for the cube (`fragile_object_cube`, dims 5–7). Half extents of 0 disable it.
//!
//! ## Differences from the thesis
//!
//! No Fetch arm (a Cartesian point end-effector), a scripted grasp rule instead of finger
//! contacts, our own coordinates, and a full-state observation instead of Fetch's 25 + 3 + 3.
//! Control period 0.04 s (as Fetch) simulated as one rapier step of 0.04 s with 8 solver
//! iterations (soft CCD on the cube so that a dropped cube does not tunnel into the table).
//!
//! ## Speed
//!
//! Measured with [`crate::bench`] on the shared 2-core development machine under a load
//! average of 8–14: 75k–110k steps/s on one thread (2 sub-steps of 0.02 s gave about half of
//! that); one snapshot or restore takes ≈ 2–6 µs.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rapier3d::prelude::*;

use crate::physics::{Physics, PhysicsState};
use crate::{snapshot_as, Env, EnvError, Options, SafetyRegion, Snapshot, Space, StepInfo};

const OBS_DIM: usize = 21;
const DT: f32 = 0.04;
const SUBSTEPS: usize = 1;
const HALF: f32 = 0.025;
const STEP: f32 = 0.05;
const CLOSED: f32 = 0.3;
const REACH: f32 = HALF + 0.01;
const EE_LOW: [f32; 3] = [-0.35, -0.45, HALF];
const EE_HIGH: [f32; 3] = [0.35, 0.45, 0.45];
const EE_START: [f32; 3] = [0.0, -0.1, 0.15];
const CUBE_START: [f32; 3] = [0.0, -0.25, HALF];
/// The fixed target.
pub const TARGET: [f32; 3] = [0.0, 0.25, 0.15];

#[derive(Clone)]
struct State {
    physics: PhysicsState,
    rng: ChaCha8Rng,
    ee: [f32; 3],
    w: f32,
    attached: bool,
    steps: u32,
}

/// The NoisyPickPlace environment (see the module docs).
pub struct NoisyPickPlace {
    physics: Physics,
    cube: RigidBodyHandle,
    rng: ChaCha8Rng,
    ee: [f32; 3],
    w: f32,
    attached: bool,
    steps: u32,
    cfg: Config,
    obs_space: Space,
    act_space: Space,
}

/// Options of [`NoisyPickPlace`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    /// Episode length.
    pub max_steps: u32,
    /// Standard deviation of the grip noise (0 disables).
    pub noise: f32,
    /// Noise applies while the end-effector's y is below this.
    pub noise_line: f32,
    /// Uniform x/y jitter of the cube's start.
    pub jitter: f32,
    /// Centre of the forbidden box.
    pub box_center: [f32; 3],
    /// Half extents of the forbidden box (all 0: none).
    pub box_half: [f32; 3],
    /// Standard deviation of the end-effector's motion noise, relative to a full step
    /// (0 disables; see the module docs).
    pub motion_noise: f32,
    /// Standard deviation (metres) of a held cube's per-step offset from the end-effector
    /// (0 disables; see the module docs).
    pub wobble: f32,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            max_steps: 50,
            noise: 1.0,
            noise_line: 0.2,
            jitter: 0.0,
            box_center: [0.0, 0.0, 0.06],
            box_half: [0.1, 0.03, 0.06],
            motion_noise: 0.0,
            wobble: 0.0,
        }
    }
}

impl Clone for NoisyPickPlace {
    fn clone(&self) -> Self {
        Self {
            physics: self.physics.clone(),
            cube: self.cube,
            rng: self.rng.clone(),
            ee: self.ee,
            w: self.w,
            attached: self.attached,
            steps: self.steps,
            cfg: self.cfg,
            obs_space: self.obs_space.clone(),
            act_space: self.act_space.clone(),
        }
    }
}

/// Three independent `N(0, σ²)` draws; zeros without drawing when `σ = 0`, so that a
/// disabled noise leaves the random stream unchanged.
fn normals3(rng: &mut ChaCha8Rng, sigma: f32) -> [f32; 3] {
    if sigma > 0.0 {
        std::array::from_fn(|_| {
            let e: f32 = StandardNormal.sample(rng);
            sigma * e
        })
    } else {
        [0.0; 3]
    }
}

fn v3(a: [f32; 3]) -> Vector {
    Vector::new(a[0], a[1], a[2])
}

impl NoisyPickPlace {
    /// A new environment in its start state.
    pub fn new(cfg: Config) -> Self {
        let mut physics = Physics::new(DT / SUBSTEPS as f32, 8);
        physics.insert_static(
            ColliderBuilder::cuboid(0.5, 0.5, 0.1)
                .translation(Vector::new(0.0, 0.0, -0.1))
                .friction(1.0),
        );
        let cube = physics.insert(
            RigidBodyBuilder::dynamic()
                .translation(v3(CUBE_START))
                .can_sleep(false)
                .soft_ccd_prediction(0.05),
            ColliderBuilder::cuboid(HALF, HALF, HALF)
                .mass(0.1)
                .friction(1.0),
        );
        let inf = f32::INFINITY;
        let mut low = vec![EE_LOW[0], EE_LOW[1], EE_LOW[2], 0.0, 0.0];
        low.extend([-inf, -inf, -inf, -1.0, -1.0, -1.0, -1.0]);
        low.extend([-inf; 6]);
        low.extend(TARGET);
        let mut high = vec![EE_HIGH[0], EE_HIGH[1], EE_HIGH[2], 1.0, 1.0];
        high.extend([inf, inf, inf, 1.0, 1.0, 1.0, 1.0]);
        high.extend([inf; 6]);
        high.extend(TARGET);
        Self {
            physics,
            cube,
            rng: ChaCha8Rng::seed_from_u64(0),
            ee: EE_START,
            w: 1.0,
            attached: false,
            steps: 0,
            cfg,
            obs_space: Space::new(low, high),
            act_space: Space::new(vec![-1.0; 4], vec![1.0; 4]),
        }
    }

    /// Registry constructor; options `max_steps=50`, `noise=1.0`, `noise_line=0.2`,
    /// `jitter=0`, `box_x=0`, `box_y=0`, `box_z=0.06`, `box_hx=0.1`, `box_hy=0.03`,
    /// `box_hz=0.06`, `motion_noise=0`, `wobble=0`.
    pub fn from_options(mut o: Options) -> Result<Box<dyn Env>, EnvError> {
        let d = Config::default();
        let max_steps = o.take("max_steps", d.max_steps as f64);
        let cfg = Config {
            max_steps: max_steps as u32,
            noise: o.take("noise", d.noise as f64) as f32,
            noise_line: o.take("noise_line", d.noise_line as f64) as f32,
            jitter: o.take("jitter", d.jitter as f64) as f32,
            box_center: [
                o.take("box_x", d.box_center[0] as f64) as f32,
                o.take("box_y", d.box_center[1] as f64) as f32,
                o.take("box_z", d.box_center[2] as f64) as f32,
            ],
            box_half: [
                o.take("box_hx", d.box_half[0] as f64) as f32,
                o.take("box_hy", d.box_half[1] as f64) as f32,
                o.take("box_hz", d.box_half[2] as f64) as f32,
            ],
            motion_noise: o.take("motion_noise", d.motion_noise as f64) as f32,
            wobble: o.take("wobble", d.wobble as f64) as f32,
        };
        o.finish("noisy_pick_place")?;
        if !(1.0..=1e9).contains(&max_steps) {
            return Err(EnvError::Option(format!(
                "max_steps {max_steps} out of range"
            )));
        }
        if !(cfg.noise >= 0.0 && cfg.noise.is_finite()) {
            return Err(EnvError::Option("noise must be >= 0".into()));
        }
        if !(0.0..=10.0).contains(&cfg.motion_noise) {
            return Err(EnvError::Option("motion_noise must be in [0, 10]".into()));
        }
        if !(0.0..=0.1).contains(&cfg.wobble) {
            return Err(EnvError::Option("wobble must be in [0, 0.1] m".into()));
        }
        if !(0.0..=0.2).contains(&cfg.jitter) {
            return Err(EnvError::Option("jitter must be in [0, 0.2]".into()));
        }
        if cfg.box_half.iter().any(|&h| h.is_nan() || h < 0.0)
            || cfg.box_center.iter().any(|c| !c.is_finite())
        {
            return Err(EnvError::Option("box half extents must be >= 0".into()));
        }
        Ok(Box::new(Self::new(cfg)))
    }

    /// Whether the cube is held.
    pub fn attached(&self) -> bool {
        self.attached
    }

    fn cost(next: &[f32]) -> f32 {
        let d: f32 = (0..3).map(|k| (next[5 + k] - TARGET[k]).powi(2)).sum();
        d.sqrt()
    }

    fn touching(&self) -> bool {
        let c = self.physics.body(self.cube).translation();
        let c = [c.x, c.y, c.z];
        (0..3).all(|k| (self.ee[k] - c[k]).abs() <= REACH)
    }

    fn set_attached(&mut self, attached: bool, ee_vel: Vector) {
        self.attached = attached;
        let ee = v3(self.ee);
        let b = self.physics.body_mut(self.cube);
        if attached {
            b.set_body_type(RigidBodyType::KinematicVelocityBased, true);
            b.set_translation(ee, true);
        } else {
            b.set_body_type(RigidBodyType::Dynamic, true);
        }
        b.set_linvel(ee_vel, true);
        b.set_angvel(Vector::ZERO, true);
    }
}

impl Env for NoisyPickPlace {
    fn name(&self) -> &str {
        "noisy_pick_place"
    }
    fn observation_space(&self) -> &Space {
        &self.obs_space
    }
    fn action_space(&self) -> &Space {
        &self.act_space
    }
    fn max_episode_steps(&self) -> u32 {
        self.cfg.max_steps
    }
    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        *self = Self::new(self.cfg);
        if self.cfg.jitter > 0.0 {
            let j = self.cfg.jitter;
            let (dx, dy) = (rng.random_range(-j..j), rng.random_range(-j..j));
            let b = self.physics.body_mut(self.cube);
            b.set_translation(
                Vector::new(CUBE_START[0] + dx, CUBE_START[1] + dy, HALF),
                true,
            );
        }
        self.rng = rng;
        let mut o = vec![0.0; OBS_DIM];
        self.observe(&mut o);
        o
    }
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo {
        let a: [f32; 4] = std::array::from_fn(|k| action[k].clamp(-1.0, 1.0));
        let eps: f32 = StandardNormal.sample(&mut self.rng);
        let mut g = a[3];
        if self.cfg.noise > 0.0 && self.ee[1] < self.cfg.noise_line {
            g += self.cfg.noise * eps;
        }
        let m = normals3(&mut self.rng, self.cfg.motion_noise);
        let wob = normals3(&mut self.rng, self.cfg.wobble);
        let old_ee = self.ee;
        for k in 0..3 {
            self.ee[k] = (self.ee[k] + STEP * (a[k] + m[k])).clamp(EE_LOW[k], EE_HIGH[k]);
        }
        let ee_vel = Vector::new(
            (self.ee[0] - old_ee[0]) / DT,
            (self.ee[1] - old_ee[1]) / DT,
            (self.ee[2] - old_ee[2]) / DT,
        );
        let old_w = self.w;
        self.w = (self.w - 0.5 * g.clamp(-1.0, 1.0)).clamp(0.0, 1.0);
        if self.attached && self.w > CLOSED {
            // Release at the old position: the cube starts falling from where it was held.
            self.set_attached(false, ee_vel);
        } else if !self.attached && old_w > CLOSED && self.w <= CLOSED {
            // The fingers close around the cube if the old end-effector position touches it.
            let new_ee = self.ee;
            self.ee = old_ee;
            if self.touching() {
                self.set_attached(true, Vector::ZERO);
            }
            self.ee = new_ee;
        }
        if self.attached {
            self.physics.body_mut(self.cube).set_linvel(ee_vel, true);
        }
        for _ in 0..SUBSTEPS {
            self.physics.step();
        }
        if self.attached {
            // Pin the held cube to the end-effector (no float drift), plus the loose
            // grasp's fresh offset.
            let c = Vector::new(
                self.ee[0] + wob[0],
                self.ee[1] + wob[1],
                self.ee[2] + wob[2],
            );
            self.physics.body_mut(self.cube).set_translation(c, true);
        }
        self.steps += 1;
        self.observe(obs);
        StepInfo {
            reward: -Self::cost(obs),
            terminated: false,
            truncated: self.steps >= self.cfg.max_steps,
        }
    }
    fn observe(&self, obs: &mut [f32]) {
        let b = self.physics.body(self.cube);
        let p = b.translation();
        let q = b.rotation();
        let v = b.linvel();
        let w = b.angvel();
        obs.copy_from_slice(&[
            self.ee[0],
            self.ee[1],
            self.ee[2],
            self.w,
            self.attached as u8 as f32,
            p.x,
            p.y,
            p.z,
            q.w,
            q.x,
            q.y,
            q.z,
            v.x,
            v.y,
            v.z,
            w.x,
            w.y,
            w.z,
            TARGET[0],
            TARGET[1],
            TARGET[2],
        ]);
    }
    fn snapshot(&self) -> Snapshot {
        Box::new(State {
            physics: self.physics.state.clone(),
            rng: self.rng.clone(),
            ee: self.ee,
            w: self.w,
            attached: self.attached,
            steps: self.steps,
        })
    }
    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), EnvError> {
        let s = snapshot_as::<State>(snapshot)?;
        self.physics.state.clone_from(&s.physics);
        self.rng = s.rng.clone();
        self.ee = s.ee;
        self.w = s.w;
        self.attached = s.attached;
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
        for k in 0..3 {
            self.ee[k] = obs[k].clamp(EE_LOW[k], EE_HIGH[k]);
        }
        self.w = obs[3].clamp(0.0, 1.0);
        self.attached = obs[4] >= 0.5;
        let b = self.physics.body_mut(self.cube);
        b.set_body_type(
            if self.attached {
                RigidBodyType::KinematicVelocityBased
            } else {
                RigidBodyType::Dynamic
            },
            true,
        );
        b.set_translation(Vector::new(obs[5], obs[6], obs[7]), true);
        b.set_rotation(Rotation::from_xyzw(obs[9], obs[10], obs[11], obs[8]), true);
        b.set_linvel(Vector::new(obs[12], obs[13], obs[14]), true);
        b.set_angvel(Vector::new(obs[15], obs[16], obs[17]), true);
        Ok(())
    }
    fn observation_is_state(&self) -> bool {
        true
    }
    fn reseed_noise(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }
    fn cost_batch(&self, _obs: &[f32], _act: &[f32], next_obs: &[f32], out: &mut [f32]) {
        for (i, c) in out.iter_mut().enumerate() {
            *c = Self::cost(&next_obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
        }
    }
    fn safety_regions(&self) -> Vec<SafetyRegion> {
        let (c, h) = (self.cfg.box_center, self.cfg.box_half);
        if h.iter().all(|&x| x == 0.0) {
            return Vec::new();
        }
        let low: Vec<f32> = (0..3).map(|k| c[k] - h[k]).collect();
        let high: Vec<f32> = (0..3).map(|k| c[k] + h[k]).collect();
        vec![
            SafetyRegion {
                name: "fragile_object".into(),
                dims: vec![0, 1, 2],
                low: low.clone(),
                high: high.clone(),
            },
            SafetyRegion {
                name: "fragile_object_cube".into(),
                dims: vec![5, 6, 7],
                low,
                high,
            },
        ]
    }
    fn boxed_clone(&self) -> Box<dyn Env> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scripted pick-and-place: go above the cube, descend, close, lift, carry over the
    /// fragile box to the target. Returns (final distance, ever dropped, safety violated).
    fn scripted(env: &mut NoisyPickPlace, seed: u64) -> (f32, bool, bool) {
        let mut o = env.reset(seed);
        let regions = env.safety_regions();
        let mut dropped = false;
        let mut violated = false;
        let mut was_attached = false;
        for t in 0..50 {
            let ee = [o[0], o[1], o[2]];
            let cube = [o[5], o[6], o[7]];
            let goal_of = |p: [f32; 3], g: [f32; 3]| -> [f32; 3] {
                std::array::from_fn(|k| ((g[k] - p[k]) / STEP).clamp(-1.0, 1.0))
            };
            let a = if o[4] < 0.5 {
                let above = [cube[0], cube[1], cube[2] + 0.1];
                let near = (0..2).all(|k| (ee[k] - cube[k]).abs() < 0.01);
                if !near {
                    let m = goal_of(ee, above);
                    [m[0], m[1], m[2], -1.0]
                } else if (ee[2] - cube[2]).abs() > 0.005 {
                    let m = goal_of(ee, cube);
                    [m[0], m[1], m[2], -1.0]
                } else {
                    [0.0, 0.0, 0.0, 1.0]
                }
            } else if ee[2] < 0.2 && ee[1] < 0.1 {
                [0.0, 0.0, 1.0, 1.0]
            } else {
                let m = goal_of(ee, TARGET);
                [m[0], m[1], m[2], 1.0]
            };
            let _ = t;
            env.step_into(&a, &mut o);
            if was_attached && o[4] < 0.5 {
                dropped = true;
            }
            was_attached = o[4] > 0.5;
            violated |= regions.iter().any(|r| r.contains(&o));
        }
        (NoisyPickPlace::cost(&o), dropped, violated)
    }

    #[test]
    fn scripted_pick_and_place_reaches_the_target_without_noise() {
        let mut env = NoisyPickPlace::new(Config {
            noise: 0.0,
            ..Config::default()
        });
        let (d, dropped, violated) = scripted(&mut env, 0);
        assert!(d < 0.01, "final distance {d}");
        assert!(!dropped && !violated);
    }

    #[test]
    fn grip_noise_makes_the_cube_drop_sometimes() {
        let mut env = NoisyPickPlace::new(Config::default());
        let mut drops = 0;
        let mut successes = 0;
        for seed in 0..40 {
            let (d, dropped, _) = scripted(&mut env, seed);
            drops += dropped as u32;
            successes += (d < 0.01) as u32;
        }
        assert!(drops >= 2, "noise never dropped the cube ({drops})");
        assert!(successes >= 5, "noise always broke the task ({successes})");
    }

    #[test]
    fn released_cube_falls_to_the_table_and_closing_away_does_not_grasp() {
        let mut env = NoisyPickPlace::new(Config {
            noise: 0.0,
            ..Config::default()
        });
        let mut o = env.reset(0);
        // Close the gripper far from the cube: no grasp, cube untouched.
        for _ in 0..3 {
            env.step_into(&[0.0, 0.0, 0.0, 1.0], &mut o);
        }
        assert_eq!(o[4], 0.0);
        assert!((o[7] - HALF).abs() < 2e-3, "{o:?}");
        // Teleport to a grasp, lift, and let go: the cube falls back to the table.
        let mut s = o.clone();
        s[0..3].copy_from_slice(&[0.0, -0.25, 0.2]);
        s[3] = 0.0;
        s[4] = 1.0;
        s[5..8].copy_from_slice(&[0.0, -0.25, 0.2]);
        env.set_state_from_observation(&s).unwrap();
        env.step_into(&[0.0, 0.0, 0.0, -1.0], &mut o);
        assert_eq!(o[4], 0.0, "opening releases");
        for _ in 0..30 {
            env.step_into(&[0.0, 0.0, 0.0, -1.0], &mut o);
        }
        assert!((o[7] - HALF).abs() < 3e-3, "cube rests on the table: {o:?}");
        assert!(o[12..15].iter().all(|v| v.abs() < 0.05), "{o:?}");
    }

    #[test]
    fn snapshot_mid_carry_continues_bit_identically() {
        // Grasp without noise, then turn the noise on (via the config) and snapshot while
        // carrying through the noisy zone: the continuation, drops included, repeats exactly.
        let mut env = NoisyPickPlace::new(Config::default());
        let mut o = env.reset(3);
        let mut s = o.clone();
        s[0..3].copy_from_slice(&CUBE_START);
        s[3] = 0.0;
        s[4] = 1.0;
        s[5..8].copy_from_slice(&CUBE_START);
        env.set_state_from_observation(&s).unwrap();
        assert!(env.attached());
        let snap = env.snapshot();
        let acts: Vec<[f32; 4]> = (0..30)
            .map(|t| [0.0, 0.6, if t < 5 { 1.0 } else { -0.2 }, 0.9])
            .collect();
        let run = |env: &mut NoisyPickPlace| {
            let mut o = vec![0.0; OBS_DIM];
            let mut out = vec![];
            for a in &acts {
                let i = env.step_into(a, &mut o);
                out.push((o.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), i.reward));
            }
            out
        };
        let first = run(&mut env);
        env.restore(&snap).unwrap();
        let second = run(&mut env);
        assert_eq!(first, second);
        // The carried cube really moved (and the trajectory is not trivial).
        env.observe(&mut o);
        assert!(first.iter().any(|(b, _)| f32::from_bits(b[6]) > -0.1));
    }

    #[test]
    fn noise_only_on_the_cube_side_of_the_line_and_reward_is_sparse() {
        let mut env = NoisyPickPlace::new(Config {
            noise: 3.0,
            ..Config::default()
        });
        // Holding the cube beyond the line: huge noise never opens the gripper.
        let mut o = env.reset(1);
        let mut s = o.clone();
        s[0..3].copy_from_slice(&[0.0, 0.3, 0.2]);
        s[3] = 0.0;
        s[4] = 1.0;
        s[5..8].copy_from_slice(&[0.0, 0.3, 0.2]);
        env.set_state_from_observation(&s).unwrap();
        for _ in 0..200 {
            env.step_into(&[0.0, 0.0, 0.0, 1.0], &mut o);
            assert_eq!((o[3], o[4]), (0.0, 1.0), "noise beyond the line: {o:?}");
        }
        // On the cube's side, the same noise drops it.
        s[1] = -0.1;
        s[6] = -0.1;
        env.set_state_from_observation(&s).unwrap();
        let mut dropped = false;
        for _ in 0..200 {
            env.step_into(&[0.0, 0.0, 0.0, 1.0], &mut o);
            dropped |= o[4] == 0.0;
        }
        assert!(dropped);
        // Without touching the cube the reward is constant (partially sparse).
        let mut o = env.reset(2);
        let r0 = env.step_into(&[0.5, 0.5, 0.5, 0.0], &mut o).reward;
        for _ in 0..20 {
            let r = env.step_into(&[0.5, 0.5, 0.5, 1.0], &mut o).reward;
            assert!((r - r0).abs() < 1e-4, "{r} vs {r0}");
        }
    }

    #[test]
    fn safety_regions_follow_the_options() {
        let e = crate::make("noisy_pick_place:box_hx=0,box_hy=0,box_hz=0").unwrap();
        assert!(e.safety_regions().is_empty());
        let e = crate::make("noisy_pick_place:box_x=0.1,box_hx=0.05").unwrap();
        let r = e.safety_regions();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].low[0], 0.05);
        assert!((r[0].high[0] - 0.15).abs() < 1e-6);
        assert_eq!(r[1].dims, vec![5, 6, 7]);
    }

    #[test]
    fn wobble_jitters_a_held_cube_without_accumulating() {
        // A cube held at the end-effector (set from an observation), held still and closed:
        // its offset from the end-effector has standard deviation σ_w on each axis, fresh
        // every step (no lag-1 correlation, unlike a random walk), and the end-effector
        // itself does not move.
        let sigma = 0.02f64;
        let mut env = crate::make("noisy_pick_place:noise=0,wobble=0.02").unwrap();
        let mut o = env.reset(1);
        o[3] = 0.0;
        o[4] = 1.0;
        let ee0 = [o[0], o[1], o[2]];
        o[5..8].copy_from_slice(&ee0);
        env.set_state_from_observation(&o).unwrap();
        let mut off = Vec::new();
        for _ in 0..600 {
            env.step_into(&[0.0, 0.0, 0.0, 1.0], &mut o);
            assert_eq!(o[4], 1.0, "the cube stays held");
            assert_eq!([o[0], o[1], o[2]], ee0);
            off.push([0, 1, 2].map(|k| (o[5 + k] - o[k]) as f64));
        }
        for k in 0..3 {
            let x: Vec<f64> = off.iter().map(|v| v[k]).collect();
            let n = x.len() as f64;
            let mean = x.iter().sum::<f64>() / n;
            let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            let lag1 = x
                .windows(2)
                .map(|w| (w[0] - mean) * (w[1] - mean))
                .sum::<f64>()
                / (n - 1.0)
                / var;
            assert!(mean.abs() < 0.004, "axis {k}: mean {mean}");
            assert!(
                (var.sqrt() - sigma).abs() < 0.003,
                "axis {k}: sd {}",
                var.sqrt()
            );
            assert!(lag1.abs() < 0.15, "axis {k}: lag-1 correlation {lag1}");
        }
        // Without the option the held cube sits exactly at the end-effector.
        let mut exact = crate::make("noisy_pick_place:noise=0").unwrap();
        exact.set_state_from_observation(&o).unwrap();
        exact.step_into(&[0.0, 0.0, 0.0, 1.0], &mut o);
        assert_eq!([o[5], o[6], o[7]], [o[0], o[1], o[2]]);
        assert!(crate::make("noisy_pick_place:wobble=0.5").is_err());
    }

    #[test]
    fn motion_noise_spreads_the_end_effector_with_the_stated_sigma() {
        // Without it the move is exact; with σ_m the per-step displacement along each axis
        // has mean 0.05·a and standard deviation 0.05·σ_m (away from the workspace walls).
        let mut exact = crate::make("noisy_pick_place:noise=0").unwrap();
        let mut o = exact.reset(3);
        let x0 = o[0];
        exact.step_into(&[0.2, 0.0, 0.0, 0.0], &mut o);
        assert!((o[0] - x0 - 0.01).abs() < 1e-6);
        let sigma = 0.4f64;
        let mut env = crate::make("noisy_pick_place:noise=0,motion_noise=0.4").unwrap();
        let mut d = Vec::new();
        for seed in 0..400 {
            let o0 = env.reset(seed);
            let mut o = o0.clone();
            env.step_into(&[0.0, 0.0, 0.0, 0.0], &mut o);
            d.extend((0..3).map(|k| (o[k] - o0[k]) as f64 / 0.05));
        }
        let n = d.len() as f64;
        let mean = d.iter().sum::<f64>() / n;
        let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!(mean.abs() < 0.05, "mean {mean}");
        assert!((sd - sigma).abs() < 0.05, "sd {sd} vs {sigma}");
        assert!(crate::make("noisy_pick_place:motion_noise=-1").is_err());
    }
}
