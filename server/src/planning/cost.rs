//! Planning costs: the task cost (an environment's named cost, a declarative cost, or a
//! learned reward head) and RAZER's aleatoric, epistemic and safety terms (thesis 5.2.6–5.2.7,
//! eq. 5.18–5.22). Auxiliary costs with the adaptive weight of eq. 4.6–4.7 are applied by the
//! optimizer (see [`AuxiliaryCost`]).
//!
//! All terms are evaluated per candidate on the particle trajectories a
//! [`RolloutModel`](super::RolloutModel) wrote: `P` trajectories of `H + 1` states (the start
//! state first) and the per-step uncertainties 𝔄_h, 𝔈_h of the states at `t + h + 1`.
//!
//! The total cost of candidate `n` is
//! `c^n + w_𝔄 Σ_h √𝔄_h − w_𝔈 Σ_h √𝔈_h + c_C` where
//! - `c^n` is the task cost averaged over particles at each step (eq. 5.19);
//! - `c_C = w_C Σ_h Σ_boxes ⟦p(Ŝ_{t+h+1} ∈ box) > δ⟧` (eq. 5.22), the probability from a
//!   diagonal Gaussian moment-matched per coordinate to the particles (eq. 5.18); coordinates
//!   where all particles agree (deterministic dynamics, or one particle) count as inside
//!   exactly when the state is. [`SafetyMode::ParticlePenalty`] replaces it by the PETS-style
//!   fixed penalty `w_C Σ_h (fraction of particles inside a box)`.

use foresight_envs::Env;
use foresight_proto::{AgentSpec, CostTerm, TaskCost};

use super::PlanError;

/// How box safety constraints enter the cost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SafetyMode {
    /// RAZER: Iverson bracket on the moment-matched probability exceeding δ (eq. 5.22).
    #[default]
    Probabilistic,
    /// Baseline: a fixed penalty `w_C` per particle inside a box, averaged over particles.
    ParticlePenalty,
}

/// An axis-aligned forbidden box over chosen observation coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxConstraint {
    /// Constrained coordinates.
    pub dims: Vec<usize>,
    /// Lower corner.
    pub low: Vec<f32>,
    /// Upper corner.
    pub high: Vec<f32>,
}

/// An auxiliary cost term `C_j^aux` (e.g. APEX's policy term), weighted adaptively by
/// `λ_j = c_j · R(J) / (R(C_j^aux) + ε)`, `R(X) = max X − min X` over the elite set (thesis
/// eq. 4.5–4.7). `R` is taken over the `K` best candidates by the main cost `J` of the current
/// population (the elite set `J` alone would select), then the population is ranked by
/// `J + Σ_j λ_j C_j^aux`. The weight is recomputed every iteration.
pub trait AuxiliaryCost: Send + Sync {
    /// The scaling constant `c_j` (thesis: `c ≥ 1` bounds λ; APEX uses 0.025).
    fn scale(&self) -> f32;
    /// Cost of one candidate: `obs` the start observation, `actions` its `H × act_dim`
    /// sequence, `states` its `P × (H + 1) × obs_dim` particle trajectories.
    fn cost(&self, obs: &[f32], actions: &[f32], states: &[f32], particles: usize) -> f32;
    /// Cost of one candidate with everything the optimizer knows of it ([`AuxInput`]);
    /// by default [`AuxiliaryCost::cost`].
    fn cost_of(&self, c: &AuxInput<'_>) -> f32 {
        self.cost(c.obs, c.actions, c.states, c.particles)
    }
    /// A fixed weight λ instead of the adaptive one (the GPS baseline); `None` by default.
    fn fixed_weight(&self) -> Option<f32> {
        None
    }
}

/// One candidate as an [`AuxiliaryCost`] sees it.
#[derive(Debug, Clone, Copy)]
pub struct AuxInput<'a> {
    /// The start observation.
    pub obs: &'a [f32],
    /// The query's goal values, if any.
    pub goal: Option<&'a [f32]>,
    /// The candidate's `H × act_dim` actions.
    pub actions: &'a [f32],
    /// Its `P × (H + 1) × obs_dim` particle trajectories.
    pub states: &'a [f32],
    /// Particles `P`.
    pub particles: usize,
    /// The sampling distribution's std of this iteration, `H × act_dim` (σ_a of eq. 4.4).
    pub std: &'a [f32],
}

/// A source of actions for the warm start of thesis Table C.4 (APEX's policy): the mean
/// action for each of `rows` observations.
pub trait ActionPrior: Send + Sync {
    /// Writes the mean actions (`rows × act_dim`, inside the bounds) for `obs`
    /// (`rows × obs_dim`) and the query's goal.
    fn mean_actions(&self, obs: &[f32], rows: usize, goal: Option<&[f32]>, out: &mut [f32]);
}

/// How a policy guides one planning step (APEX, thesis 4.2.2.2): `prior` warm-starts the
/// sampling mean with its actions rolled through the model, adds that sequence to the first
/// population and fills the last action of each shifted elite; `kl` is the GPS cost added
/// to the auxiliary costs for this step.
#[derive(Clone)]
pub struct Guide<'a> {
    /// The warm-start policy.
    pub prior: &'a dyn ActionPrior,
    /// The GPS cost, if the variant uses it.
    pub kl: Option<std::sync::Arc<dyn AuxiliaryCost>>,
}

/// ε of eq. 4.6.
pub const AUX_EPSILON: f32 = 1e-6;

#[derive(Debug, Clone)]
enum Term {
    Goal {
        dims: Vec<usize>,
        weights: Vec<f32>,
        target: Vec<f32>,
    },
    Linear {
        dim: usize,
        weight: f32,
    },
    Quadratic {
        dim: usize,
        weight: f32,
        center: f32,
    },
    Angle {
        cos_dim: usize,
        sin_dim: usize,
        weight: f32,
        target: f32,
    },
    Action {
        weight: f32,
    },
}

enum Task {
    Env(Box<dyn Env>),
    Declarative {
        terms: Vec<Term>,
        terminal_weight: f32,
    },
    LearnedReward,
}

/// What one candidate costs, by term.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CandidateCost {
    /// Total (task + aleatoric − epistemic + safety).
    pub total: f32,
    /// Expected task cost over particles (eq. 5.19).
    pub task: f32,
    /// Σ_h √𝔄_h.
    pub aleatoric: f32,
    /// Σ_h √𝔈_h.
    pub epistemic: f32,
    /// Steps × boxes counted as violations (probabilistic mode) or the expected number of
    /// particle-steps inside a box (penalty mode).
    pub violations: f32,
}

/// The cost of an agent's spec.
pub struct CostFunction {
    task: Task,
    aleatoric_weight: f32,
    epistemic_weight: f32,
    safety_weight: f32,
    safety_delta: f32,
    boxes: Vec<BoxConstraint>,
    mode: SafetyMode,
    obs_dim: usize,
    act_dim: usize,
}

impl std::fmt::Debug for CostFunction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CostFunction")
            .field("aleatoric_weight", &self.aleatoric_weight)
            .field("epistemic_weight", &self.epistemic_weight)
            .field("safety_weight", &self.safety_weight)
            .field("boxes", &self.boxes)
            .field("mode", &self.mode)
            .finish()
    }
}

fn dim(d: u32, obs_dim: usize, what: &str) -> Result<usize, PlanError> {
    let d = d as usize;
    if d >= obs_dim {
        return Err(PlanError::Unsupported(format!(
            "{what}: coordinate {d} is not below obs_dim {obs_dim}"
        )));
    }
    Ok(d)
}

impl CostFunction {
    /// Builds the cost of a resolved spec. The environment's cost and safety regions come
    /// from `foresight_envs::make(spec.env)`.
    pub fn from_spec(spec: &AgentSpec) -> Result<Self, PlanError> {
        let obs_dim = spec.obs_dim as usize;
        let act_dim = spec.act_dim as usize;
        let c = &spec.cost;
        let make_env = || -> Result<Box<dyn Env>, PlanError> {
            let name = spec.env.as_deref().ok_or_else(|| {
                PlanError::Unsupported("cost task `env` needs the spec's `env`".into())
            })?;
            foresight_envs::make(name).map_err(|e| PlanError::Unsupported(e.to_string()))
        };
        let task = match &c.task {
            TaskCost::Env => Task::Env(make_env()?),
            TaskCost::LearnedReward => Task::LearnedReward,
            TaskCost::Declarative(dc) => {
                let mut terms = Vec::with_capacity(dc.terms.len());
                for t in &dc.terms {
                    terms.push(match t {
                        CostTerm::Goal {
                            dims,
                            weights,
                            target,
                        } => {
                            if weights.len() != dims.len()
                                || (!target.is_empty() && target.len() != dims.len())
                            {
                                return Err(PlanError::Unsupported(
                                    "goal term: dims, weights and target differ in length".into(),
                                ));
                            }
                            Term::Goal {
                                dims: dims
                                    .iter()
                                    .map(|&d| dim(d, obs_dim, "goal term"))
                                    .collect::<Result<_, _>>()?,
                                weights: weights.clone(),
                                target: target.clone(),
                            }
                        }
                        CostTerm::Linear { dim: d, weight } => Term::Linear {
                            dim: dim(*d, obs_dim, "linear term")?,
                            weight: *weight,
                        },
                        CostTerm::Quadratic {
                            dim: d,
                            weight,
                            center,
                        } => Term::Quadratic {
                            dim: dim(*d, obs_dim, "quadratic term")?,
                            weight: *weight,
                            center: *center,
                        },
                        CostTerm::Angle {
                            cos_dim,
                            sin_dim,
                            weight,
                            target,
                        } => Term::Angle {
                            cos_dim: dim(*cos_dim, obs_dim, "angle term")?,
                            sin_dim: dim(*sin_dim, obs_dim, "angle term")?,
                            weight: *weight,
                            target: *target,
                        },
                        CostTerm::Action { weight } => Term::Action { weight: *weight },
                    });
                }
                Task::Declarative {
                    terms,
                    terminal_weight: dc.terminal_weight,
                }
            }
        };
        let mut boxes = Vec::new();
        for b in &c.safety_boxes {
            if b.low.len() != b.dims.len() || b.high.len() != b.dims.len() {
                return Err(PlanError::Unsupported(
                    "safety box: dims, low and high differ in length".into(),
                ));
            }
            boxes.push(BoxConstraint {
                dims: b
                    .dims
                    .iter()
                    .map(|&d| dim(d, obs_dim, "safety box"))
                    .collect::<Result<_, _>>()?,
                low: b.low.clone(),
                high: b.high.clone(),
            });
        }
        if c.env_safety_regions {
            let env = match &task {
                Task::Env(e) => e.boxed_clone(),
                _ => make_env()?,
            };
            for r in env.safety_regions() {
                boxes.push(BoxConstraint {
                    dims: r.dims,
                    low: r.low,
                    high: r.high,
                });
            }
        }
        if let Task::Env(e) = &task {
            if e.obs_dim() != obs_dim || e.act_dim() != act_dim {
                return Err(PlanError::Unsupported(format!(
                    "env {} has dimensions {}/{}, the spec {obs_dim}/{act_dim}",
                    e.name(),
                    e.obs_dim(),
                    e.act_dim()
                )));
            }
        }
        Ok(Self {
            task,
            aleatoric_weight: c.aleatoric_weight,
            epistemic_weight: c.epistemic_weight,
            safety_weight: c.safety_weight,
            safety_delta: c.safety_delta,
            boxes,
            mode: SafetyMode::Probabilistic,
            obs_dim,
            act_dim,
        })
    }

    /// Switches the safety term to another mode.
    pub fn set_safety_mode(&mut self, mode: SafetyMode) {
        self.mode = mode;
    }

    /// The forbidden boxes in use.
    pub fn boxes(&self) -> &[BoxConstraint] {
        &self.boxes
    }

    /// Whether the task cost reads the goal sent with the query.
    pub fn needs_goal(&self) -> Option<usize> {
        match &self.task {
            Task::Declarative { terms, .. } => terms.iter().find_map(|t| match t {
                Term::Goal { dims, target, .. } if target.is_empty() => Some(dims.len()),
                _ => None,
            }),
            _ => None,
        }
    }

    /// Whether the task cost needs the model's reward head.
    pub fn needs_reward(&self) -> bool {
        matches!(self.task, Task::LearnedReward)
    }

    /// Costs one candidate. `states`: `P × (H + 1) × obs_dim`; `actions`: `H × act_dim`;
    /// `rewards`: `P × H` when the model predicts rewards; `alea`, `epi`: `H`; `scratch`: at
    /// least `H` floats.
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate(
        &self,
        states: &[f32],
        particles: usize,
        actions: &[f32],
        rewards: Option<&[f32]>,
        alea: &[f32],
        epi: &[f32],
        goal: Option<&[f32]>,
        scratch: &mut [f32],
    ) -> CandidateCost {
        let (d, a) = (self.obs_dim, self.act_dim);
        let h = alea.len();
        let traj = (h + 1) * d;
        let p = particles;
        // Expected task cost (eq. 5.19).
        let mut task = 0.0f64;
        match &self.task {
            Task::Env(env) => {
                for k in 0..p {
                    let tr = &states[k * traj..(k + 1) * traj];
                    let out = &mut scratch[..h];
                    env.cost_batch(&tr[..h * d], &actions[..h * a], &tr[d..], out);
                    task += out.iter().map(|&c| c as f64).sum::<f64>();
                }
            }
            Task::LearnedReward => {
                if let Some(r) = rewards {
                    task -= r[..p * h].iter().map(|&x| x as f64).sum::<f64>();
                }
            }
            Task::Declarative {
                terms,
                terminal_weight,
            } => {
                for k in 0..p {
                    let tr = &states[k * traj..(k + 1) * traj];
                    for step in 0..h {
                        let s = &tr[(step + 1) * d..(step + 2) * d];
                        let u = &actions[step * a..(step + 1) * a];
                        let mut c = 0.0f32;
                        for t in terms {
                            c += term_cost(t, s, u, goal);
                        }
                        if step + 1 == h {
                            c *= terminal_weight;
                        }
                        task += c as f64;
                    }
                }
            }
        }
        let task = (task / p as f64) as f32;
        let aleatoric: f32 = alea.iter().map(|&v| v.max(0.0).sqrt()).sum();
        let epistemic: f32 = epi.iter().map(|&v| v.max(0.0).sqrt()).sum();
        let violations = if self.safety_weight != 0.0 && !self.boxes.is_empty() {
            self.violations(states, p, h)
        } else {
            0.0
        };
        let total = task + self.aleatoric_weight * aleatoric - self.epistemic_weight * epistemic
            + self.safety_weight * violations;
        CandidateCost {
            total,
            task,
            aleatoric,
            epistemic,
            violations,
        }
    }

    fn violations(&self, states: &[f32], p: usize, h: usize) -> f32 {
        let d = self.obs_dim;
        let traj = (h + 1) * d;
        let mut count = 0.0f32;
        for step in 1..=h {
            for b in &self.boxes {
                match self.mode {
                    SafetyMode::Probabilistic => {
                        let mut prob = 1.0f64;
                        for (j, &dd) in b.dims.iter().enumerate() {
                            let off = step * d + dd;
                            let mean = (0..p).map(|k| states[k * traj + off] as f64).sum::<f64>()
                                / p as f64;
                            let var = (0..p)
                                .map(|k| (states[k * traj + off] as f64 - mean).powi(2))
                                .sum::<f64>()
                                / p as f64;
                            let (lo, hi) = (b.low[j] as f64, b.high[j] as f64);
                            let sd = var.sqrt();
                            prob *= if sd <= 1e-9 * (1.0 + mean.abs()) {
                                f64::from(mean >= lo && mean <= hi)
                            } else {
                                normal_cdf((hi - mean) / sd) - normal_cdf((lo - mean) / sd)
                            };
                            if prob == 0.0 {
                                break;
                            }
                        }
                        if prob > self.safety_delta as f64 {
                            count += 1.0;
                        }
                    }
                    SafetyMode::ParticlePenalty => {
                        let inside = (0..p)
                            .filter(|&k| {
                                let s = &states[k * traj + step * d..k * traj + (step + 1) * d];
                                b.dims
                                    .iter()
                                    .enumerate()
                                    .all(|(j, &dd)| s[dd] >= b.low[j] && s[dd] <= b.high[j])
                            })
                            .count();
                        count += inside as f32 / p as f32;
                    }
                }
            }
        }
        count
    }
}

fn term_cost(t: &Term, s: &[f32], u: &[f32], goal: Option<&[f32]>) -> f32 {
    match t {
        Term::Goal {
            dims,
            weights,
            target,
        } => {
            let g = if target.is_empty() {
                goal.unwrap_or(&[])
            } else {
                target.as_slice()
            };
            dims.iter()
                .zip(weights)
                .zip(g)
                .map(|((&dd, &w), &gv)| w * (s[dd] - gv).powi(2))
                .sum()
        }
        Term::Linear { dim, weight } => weight * s[*dim],
        Term::Quadratic {
            dim,
            weight,
            center,
        } => weight * (s[*dim] - center).powi(2),
        Term::Angle {
            cos_dim,
            sin_dim,
            weight,
            target,
        } => {
            let th = s[*sin_dim].atan2(s[*cos_dim]) as f64 - *target as f64;
            let w = foresight_envs::wrap_angle(th) as f32;
            weight * w * w
        }
        Term::Action { weight } => weight * u.iter().map(|x| x * x).sum::<f32>(),
    }
}

/// Standard normal CDF Φ(x) = erfc(−x/√2)/2.
pub fn normal_cdf(x: f64) -> f64 {
    0.5 * erfc(-x / std::f64::consts::SQRT_2)
}

/// Complementary error function (Numerical Recipes `erfcc`, relative error < 1.2e-7).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use foresight_proto::{AgentSpec, CostSpec, DeclarativeCost, SafetyBox};

    fn spec(cost: CostSpec) -> AgentSpec {
        let mut s = AgentSpec::for_env("t", "pendulum");
        s.obs_dim = 3;
        s.act_dim = 1;
        s.action_low = vec![-2.0];
        s.action_high = vec![2.0];
        s.cost = cost;
        s
    }

    #[test]
    fn cdf_values() {
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-7);
        assert!((normal_cdf(1.96) - 0.975).abs() < 1e-4);
        assert!((normal_cdf(-1.0) - 0.158_655_25).abs() < 1e-6);
    }

    #[test]
    fn env_cost_matches_step_reward() {
        let c = CostFunction::from_spec(&spec(CostSpec::default())).unwrap();
        let mut env = foresight_envs::make("pendulum").unwrap();
        let o0 = env.reset(3);
        let acts = [0.5f32, -1.0, 2.0];
        let mut states = o0.clone();
        let mut ret = 0.0;
        for u in acts {
            let r = env.step(&[u]);
            ret += r.reward;
            states.extend_from_slice(&r.observation);
        }
        let z = [0.0f32; 3];
        let cc = c.evaluate(&states, 1, &acts, None, &z, &z, None, &mut [0.0; 3]);
        assert!((cc.task + ret).abs() < 1e-4, "{} vs {}", cc.task, -ret);
    }

    #[test]
    fn declarative_and_safety() {
        let cost = CostSpec {
            task: TaskCost::Declarative(DeclarativeCost {
                terms: vec![
                    CostTerm::Goal {
                        dims: vec![2],
                        weights: vec![2.0],
                        target: vec![],
                    },
                    CostTerm::Action { weight: 1.0 },
                ],
                terminal_weight: 10.0,
            }),
            safety_weight: 100.0,
            safety_delta: 0.1,
            safety_boxes: vec![SafetyBox {
                dims: vec![0],
                low: vec![0.5],
                high: vec![2.0],
            }],
            ..Default::default()
        };
        let c = CostFunction::from_spec(&spec(cost)).unwrap();
        assert_eq!(c.needs_goal(), Some(1));
        // Two particles, H = 2; particle states [x0, x1, x2].
        let states = [
            0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 3.0, //
            0.0, 0.0, 0.0, 1.0, 0.0, 3.0, 0.0, 0.0, 3.0,
        ];
        let z = [0.0f32; 2];
        let cc = c.evaluate(
            &states,
            2,
            &[1.0, 0.0],
            None,
            &z,
            &z,
            Some(&[1.0]),
            &mut [0.0; 2],
        );
        // Step 0: goal 0 or 8, action 1 → mean 5; step 1 (terminal): 2·(3−1)²·10 = 80.
        assert!((cc.task - 85.0).abs() < 1e-4, "{}", cc.task);
        // Step 1: both particles at x0 = 1 → inside; step 2: x0 = 0 → outside.
        assert_eq!(cc.violations, 1.0);
        assert!((cc.total - 185.0).abs() < 1e-3);
    }

    #[test]
    fn moment_matched_probability() {
        let cost = CostSpec {
            safety_weight: 1.0,
            safety_delta: 0.3,
            safety_boxes: vec![SafetyBox {
                dims: vec![0],
                low: vec![0.0],
                high: vec![10.0],
            }],
            ..Default::default()
        };
        let mut c = CostFunction::from_spec(&spec(cost)).unwrap();
        // H = 1, two particles at x0 = −1 and +0.6: mean −0.2, sd 0.8 → p(x0 ≥ 0) ≈ 0.40.
        let states = [0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.6, 0.0, 0.0];
        let z = [0.0f32; 1];
        let cc = c.evaluate(&states, 2, &[0.0], None, &z, &z, None, &mut [0.0; 1]);
        assert_eq!(cc.violations, 1.0);
        c.set_safety_mode(SafetyMode::ParticlePenalty);
        let cc = c.evaluate(&states, 2, &[0.0], None, &z, &z, None, &mut [0.0; 1]);
        assert_eq!(cc.violations, 0.5);
    }
}
