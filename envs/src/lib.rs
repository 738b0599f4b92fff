//! # Foresight environments
//!
//! Simulators that play two roles: the world a simulator client runs, and the ground-truth
//! model a planner rolls out on. Every environment implements [`Env`]:
//!
//! - seeded [`Env::reset`]; [`Env::step_into`] writes the next observation into a caller's
//!   buffer (no allocation on the planner's hot path);
//! - [`Env::snapshot`] / [`Env::restore`] of the *whole* state, including the noise RNG, so
//!   that a planner can restore a start state once per candidate;
//! - [`Env::set_state_from_observation`] where the observation is the full state;
//! - [`Env::cost_batch`], the cost (−reward) of many transitions at once;
//! - metadata for later algorithms: [`Env::task_spaces`] (CWYC) and
//!   [`Env::safety_regions`] (RAZER).
//!
//! Environments are created by name through the registry: [`make`] takes
//! `"name"` or `"name:key=value,key=value"` (see each environment's options).
//!
//! | name | obs | act | steps | module |
//! | --- | --- | --- | --- | --- |
//! | `pendulum` | 3 | 1 | 200 | [`pendulum`] |
//! | `cartpole` | 5 | 1 | 200 | [`cartpole`] (swing-up from hanging) |
//! | `point_mass_1d`, `point_mass_2d` | 2, 4 | 1, 2 | 100 | [`point_mass`] |
//! | `reacher` | 10 | 2 | 50 | [`reacher`] (two-link planar arm) |
//! | `three_bridges` | 10 | 2 | 80 | [`three_bridges`] (rapier3d, wind noise) |
//! | `noisy_pick_place` | 21 | 4 | 50 | [`noisy_pick_place`] (rapier3d, grip noise, safety box) |
//! | `warehouse` | 16 | 2 | 1600 | [`warehouse`] (CWYC, five task spaces) |
//!
//! In every environment the reward is computed from the `f32` observations (and the
//! clipped action) with the same function that [`Env::cost_batch`] uses, so the batched cost
//! is exactly −reward. Throughput: [`mod@bench`].

#![warn(missing_docs)]

use std::any::Any;
use std::collections::BTreeMap;

pub mod bench;
pub mod cartpole;
pub mod noisy_pick_place;
pub mod pendulum;
pub mod physics;
pub mod point_mass;
pub mod reacher;
pub mod three_bridges;
pub mod warehouse;

pub use cartpole::CartPole;
pub use noisy_pick_place::NoisyPickPlace;
pub use pendulum::Pendulum;
pub use point_mass::PointMass;
pub use reacher::Reacher;
pub use three_bridges::ThreeBridges;
pub use warehouse::Warehouse;

/// Bounds of an observation or action space (observations may have infinite bounds).
#[derive(Debug, Clone, PartialEq)]
pub struct Space {
    /// Lower bounds.
    pub low: Vec<f32>,
    /// Upper bounds.
    pub high: Vec<f32>,
}

impl Space {
    /// A space from bounds.
    pub fn new(low: Vec<f32>, high: Vec<f32>) -> Self {
        assert_eq!(low.len(), high.len(), "space bounds differ in length");
        Self { low, high }
    }
    /// Dimension.
    pub fn dim(&self) -> usize {
        self.low.len()
    }
    /// Clips `v` into the bounds, in place.
    pub fn clip(&self, v: &mut [f32]) {
        for ((x, &lo), &hi) in v.iter_mut().zip(&self.low).zip(&self.high) {
            *x = x.clamp(lo, hi);
        }
    }
}

/// What a step reports besides the observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Reward of the transition.
    pub reward: f32,
    /// The episode reached a terminal state.
    pub terminated: bool,
    /// The episode hit its time limit.
    pub truncated: bool,
}

/// A step's full result (the allocating convenience form of [`Env::step_into`]).
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    /// Next observation.
    pub observation: Vec<f32>,
    /// Reward.
    pub reward: f32,
    /// Terminal state reached.
    pub terminated: bool,
    /// Time limit hit.
    pub truncated: bool,
}

/// A group of observation coordinates that form one task space (e.g. an object's (x, y)).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskSpace {
    /// Name, e.g. `"forklift"`.
    pub name: String,
    /// Observation coordinates.
    pub dims: Vec<usize>,
}

/// An axis-aligned box in observation space whose entry is a safety violation.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyRegion {
    /// Name, e.g. `"fragile_object"`.
    pub name: String,
    /// Constrained coordinates.
    pub dims: Vec<usize>,
    /// Lower corner.
    pub low: Vec<f32>,
    /// Upper corner.
    pub high: Vec<f32>,
}

impl SafetyRegion {
    /// Whether `obs` lies inside the box.
    pub fn contains(&self, obs: &[f32]) -> bool {
        self.dims
            .iter()
            .enumerate()
            .all(|(j, &d)| obs[d] >= self.low[j] && obs[d] <= self.high[j])
    }
}

/// An opaque copy of an environment's whole state.
pub type Snapshot = Box<dyn Any + Send + Sync>;

/// Errors of environment construction and state setting.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvError {
    /// No environment of that name.
    #[error("unknown environment {0:?} (see `foresight envs`)")]
    Unknown(String),
    /// A bad option.
    #[error("environment option error: {0}")]
    Option(String),
    /// The observation is not the full state.
    #[error("{0}: the observation is not the full state, so the state cannot be set from it")]
    NotFullState(String),
    /// A vector of the wrong length.
    #[error("expected {expected} values, got {got}")]
    Length {
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A snapshot of another environment type.
    #[error("snapshot does not belong to this environment")]
    ForeignSnapshot,
}

/// A simulated environment.
pub trait Env: Send + Sync {
    /// Registry name.
    fn name(&self) -> &str;
    /// Observation bounds.
    fn observation_space(&self) -> &Space;
    /// Action bounds (actions outside are clipped).
    fn action_space(&self) -> &Space;
    /// Steps after which an episode is truncated.
    fn max_episode_steps(&self) -> u32;
    /// Resets to a start state drawn from `seed` and returns the first observation. The
    /// noise RNG is seeded from `seed` too.
    fn reset(&mut self, seed: u64) -> Vec<f32>;
    /// Applies `action` and writes the next observation into `obs` (length `obs_dim`).
    fn step_into(&mut self, action: &[f32], obs: &mut [f32]) -> StepInfo;
    /// Writes the current observation into `obs`.
    fn observe(&self, obs: &mut [f32]);
    /// Copies the whole state (including the step counter and noise RNG).
    fn snapshot(&self) -> Snapshot;
    /// Restores a state taken by [`Env::snapshot`] of the same environment type.
    fn restore(&mut self, snapshot: &Snapshot) -> Result<(), EnvError>;
    /// Sets the state from an observation, where the observation is the full state.
    fn set_state_from_observation(&mut self, obs: &[f32]) -> Result<(), EnvError>;
    /// Whether [`Env::set_state_from_observation`] is supported.
    fn observation_is_state(&self) -> bool;
    /// Reseeds only the noise RNG (used to draw independent noise per planner particle).
    fn reseed_noise(&mut self, _seed: u64) {}
    /// Cost (−reward) of `n` transitions at once: `obs` and `next_obs` are `n × obs_dim`,
    /// `act` is `n × act_dim`, row-major; writes `n` costs into `out`. Equal to −reward of
    /// [`Env::step_into`] on the same transitions.
    fn cost_batch(&self, obs: &[f32], act: &[f32], next_obs: &[f32], out: &mut [f32]);
    /// Task spaces (for CWYC). Default: none.
    fn task_spaces(&self) -> Vec<TaskSpace> {
        Vec::new()
    }
    /// Writes a goal for task `task` (its [`TaskSpace::dims`], in order) drawn for a trial
    /// starting at `obs` (CWYC's final goals, Alg. 1 line 3). Default: uniform within the
    /// observation bounds of the task's coordinates (±1 where a bound is infinite).
    fn sample_goal(
        &self,
        task: usize,
        _obs: &[f32],
        rng: &mut dyn rand::RngCore,
        goal: &mut [f32],
    ) {
        use rand::Rng;
        let space = self.observation_space();
        for (g, &d) in goal.iter_mut().zip(&self.task_spaces()[task].dims) {
            let lo = if space.low[d].is_finite() {
                space.low[d]
            } else {
                -1.0
            };
            let hi = if space.high[d].is_finite() {
                space.high[d]
            } else {
                1.0
            };
            *g = if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            };
        }
    }
    /// Safety regions (for RAZER). Default: none.
    fn safety_regions(&self) -> Vec<SafetyRegion> {
        Vec::new()
    }
    /// An independent copy in the same state.
    fn boxed_clone(&self) -> Box<dyn Env>;

    /// Observation dimension.
    fn obs_dim(&self) -> usize {
        self.observation_space().dim()
    }
    /// Action dimension.
    fn act_dim(&self) -> usize {
        self.action_space().dim()
    }
    /// Allocating form of [`Env::step_into`].
    fn step(&mut self, action: &[f32]) -> StepResult {
        let mut observation = vec![0.0; self.obs_dim()];
        let info = self.step_into(action, &mut observation);
        StepResult {
            observation,
            reward: info.reward,
            terminated: info.terminated,
            truncated: info.truncated,
        }
    }
}

/// Options parsed from `"name:key=value,key=value"`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Options {
    values: BTreeMap<String, f64>,
}

impl Options {
    /// Parses `key=value,key=value` (values are numbers; `true`/`false` are 1/0).
    pub fn parse(s: &str) -> Result<Self, EnvError> {
        let mut values = BTreeMap::new();
        for kv in s.split(',').map(str::trim).filter(|kv| !kv.is_empty()) {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| EnvError::Option(format!("{kv:?} is not key=value")))?;
            let v = match v.trim() {
                "true" => 1.0,
                "false" => 0.0,
                v => v
                    .parse::<f64>()
                    .map_err(|_| EnvError::Option(format!("{k}: {v:?} is not a number")))?,
            };
            values.insert(k.trim().to_string(), v);
        }
        Ok(Self { values })
    }

    /// Sets an option.
    pub fn set(&mut self, key: &str, value: f64) -> &mut Self {
        self.values.insert(key.to_string(), value);
        self
    }

    /// Takes an option (removing it) or returns `default`.
    pub fn take(&mut self, key: &str, default: f64) -> f64 {
        self.values.remove(key).unwrap_or(default)
    }

    /// Fails if options remain that no one took.
    pub fn finish(self, env: &str) -> Result<(), EnvError> {
        match self.values.keys().next() {
            None => Ok(()),
            Some(k) => Err(EnvError::Option(format!("{env} has no option {k:?}"))),
        }
    }
}

/// A registry entry.
pub struct EnvInfo {
    /// Name used by [`make`].
    pub name: &'static str,
    /// One-line description.
    pub description: &'static str,
    /// Options it takes, as `key=default` text.
    pub options: &'static str,
    /// Constructor.
    pub make: fn(Options) -> Result<Box<dyn Env>, EnvError>,
}

/// All environments, in listing order.
pub fn registry() -> &'static [EnvInfo] {
    &[
        EnvInfo {
            name: "pendulum",
            description: "Pendulum swing-up, the dynamics and reward of gymnasium's Pendulum-v1",
            options: "max_steps=200",
            make: pendulum::Pendulum::from_options,
        },
        EnvInfo {
            name: "cartpole",
            description:
                "CartPole swing-up from hanging, continuous force, PETS tip-distance reward",
            options: "max_steps=200",
            make: cartpole::CartPole::from_options,
        },
        EnvInfo {
            name: "point_mass_1d",
            description: "1-D double integrator with walls, reward −(p² + 0.01·u²)",
            options: "max_steps=100,dt=0.1,arena=5,goal=0,random_start=0",
            make: point_mass::PointMass::<1>::from_options,
        },
        EnvInfo {
            name: "point_mass_2d",
            description: "2-D double integrator with walls, reward −(‖p‖² + 0.01·‖u‖²)",
            options: "max_steps=100,dt=0.1,arena=5,goal=0,random_start=0",
            make: point_mass::PointMass::<2>::from_options,
        },
        EnvInfo {
            name: "reacher",
            description: "Reacher-2D: two-link planar arm reaching a random target",
            options: "max_steps=50",
            make: reacher::Reacher::from_options,
        },
        EnvInfo {
            name: "three_bridges",
            description: "ThreeBridges (thesis 5.3): point mass over three bridges above lava, \
                          wind on the middle one (rapier3d)",
            options: "max_steps=80,wind=7,motor_noise=0,normalize=1",
            make: three_bridges::ThreeBridges::from_options,
        },
        EnvInfo {
            name: "noisy_pick_place",
            description: "Noisy Fetch Pick&Place analogue (thesis 5.3): Cartesian gripper, cube, \
                          in-air target, grip noise, fragile-box safety region (rapier3d)",
            options: "max_steps=50,noise=1.0,noise_line=0.2,jitter=0,box_x=0,box_y=0,box_z=0.06,\
                      box_hx=0.1,box_hy=0.03,box_hz=0.06",
            make: noisy_pick_place::NoisyPickPlace::from_options,
        },
        EnvInfo {
            name: "warehouse",
            description: "Warehouse (thesis 3.3): robot, forklift, anvil, cone (bolted in half \
                          the trials), drone; 16-D, five (x, y) task spaces (analytic)",
            options: "max_steps=1600,task=2,goal_x=0,goal_y=0",
            make: warehouse::Warehouse::from_options,
        },
    ]
}

/// Creates an environment from `"name"` or `"name:key=value,..."`.
pub fn make(spec: &str) -> Result<Box<dyn Env>, EnvError> {
    let (name, opts) = spec.split_once(':').unwrap_or((spec, ""));
    let info = registry()
        .iter()
        .find(|e| e.name == name.trim())
        .ok_or_else(|| EnvError::Unknown(name.to_string()))?;
    (info.make)(Options::parse(opts)?)
}

/// Downcasts a snapshot to the concrete state type `T`.
pub fn snapshot_as<T: 'static>(s: &Snapshot) -> Result<&T, EnvError> {
    s.downcast_ref::<T>().ok_or(EnvError::ForeignSnapshot)
}

/// Wraps an angle into `[-π, π)`.
pub fn wrap_angle(x: f64) -> f64 {
    use std::f64::consts::PI;
    (x + PI).rem_euclid(2.0 * PI) - PI
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_parses_options() {
        assert!(make("pendulum").is_ok());
        assert!(make("pendulum:max_steps=50").is_ok());
        assert!(matches!(make("pendulum:nope=1"), Err(EnvError::Option(_))));
        assert!(matches!(make("nope"), Err(EnvError::Unknown(_))));
        let e = make("pendulum:max_steps=50").unwrap();
        assert_eq!(e.max_episode_steps(), 50);
    }
}
