//! What an agent's spec costs the daemon, and the daemon's limits on it.
//!
//! [`SpecCost::of`] turns a resolved [`AgentSpec`] into the resources it will take once
//! served: floating-point work per planning step, the planner's per-episode workspace, the
//! model's memory (served weights, packed copy, training copy, gradients, optimizer
//! moments), the replay buffer and its training copy, and threads. The figures are upper
//! estimates computed with saturating arithmetic from the spec alone (no allocation, no
//! model built), so a spec with absurd fields is priced, not attempted. [`Limits::check`]
//! compares them with the daemon's `[limits]`; a refusal names the field that drives the
//! cost, the computed figure and the limit, and maps to the `over_limit` error code.
//!
//! The estimate is checked where a spec enters the daemon: creation, config patch, and
//! loading a persisted spec at start (an over-limit persisted spec is refused with an event
//! and the other agents are served).

use foresight_proto::{AgentSpec, ErrorCode, ModelSpec, PlannerKind, ProtoError};
use serde::{Deserialize, Serialize};

use crate::planning::budget;

/// Nominal floating-point operations of one simulator step of a ground-truth model (the
/// environments are analytic or small rapier scenes; the figure prices a step, it does not
/// predict its time).
pub const GROUND_TRUTH_STEP_FLOPS: f64 = 2.0e4;

/// Iterations summed exactly when pricing a step; beyond them iCEM's population is at its
/// `2K` floor, so the rest is priced at the last iteration's size.
const EXACT_ITERATIONS: u64 = 4096;

/// Resources a resolved spec takes once served.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpecCost {
    /// Floating-point operations of one planning step at full iterations.
    pub step_flops: f64,
    /// Candidate sequences simulated per planning step (all iterations).
    pub trajectories_per_step: u64,
    /// Bytes of one planning step's workspace (samples, predicted states, costs, elites)
    /// and the model's rollout buffers for it: one per step running at once.
    pub workspace_bytes: u64,
    /// Bytes one live episode keeps between its steps (the shifted mean and elites).
    pub episode_bytes: u64,
    /// Bytes of the model: served weights, packed copy, and while training a second copy
    /// with gradients and two optimizer moments.
    pub model_bytes: u64,
    /// Bytes of the retained replay buffer and the copy a training job makes of it.
    pub replay_bytes: u64,
    /// Bytes of a CWYC agent's learner (its `cwyc` section): skills, forward model and goal
    /// networks with their optimiser state and the acting snapshot, and their replay
    /// buffers and goal-network samples at capacity; 0 without a `cwyc` section.
    pub cwyc_bytes: u64,
    /// Threads of the agent's own (training) pool.
    pub threads: u32,
}

impl SpecCost {
    /// Prices a resolved spec (dimensions and bounds filled in, see
    /// [`crate::agent::resolve_spec`]).
    pub fn of(spec: &AgentSpec) -> Self {
        let p = &spec.planner;
        let obs = spec.obs_dim as f64;
        let act = spec.act_dim as f64;
        let horizon = p.horizon.max(1) as f64;
        let (iterations, population) = planner_shape(spec);
        let elites = p.elites as u64;
        let keep = if p.kind == PlannerKind::Icem {
            (p.keep_elites.clamp(0.0, 1.0) as f64 * elites as f64).floor() as u64
        } else {
            0
        };
        let trajectories = trajectories(spec, iterations, population);
        // Candidates held at once: the largest iteration, the shifted elites of the last
        // step and the kept ones of the last iteration, and the mean.
        let largest = if p.kind == PlannerKind::Icem {
            population.max(elites.saturating_mul(2))
        } else {
            population
        };
        let capacity = largest
            .saturating_add(keep.saturating_mul(2))
            .saturating_add(2) as f64; // the mean and a policy's sequence

        let (particles, row_flops, rollout_row_bytes, model_bytes, mean_path) = match &spec.model {
            ModelSpec::GroundTruth => (
                p.ground_truth_particles.max(1) as f64,
                GROUND_TRUTH_STEP_FLOPS,
                0.0,
                0.0,
                0.0,
            ),
            ModelSpec::Ensemble(e) => {
                let members = e.members.max(1) as f64;
                let width = e.hidden_width as f64;
                let layers = e.hidden_layers as f64;
                let input = obs + act;
                let output = 2.0 * (obs + e.predict_reward as u8 as f64);
                let macs = if layers == 0.0 {
                    input * output
                } else {
                    input * width + (layers - 1.0) * width * width + width * output
                };
                let params = macs + layers * width + output;
                // Served + packed + training copy + gradients + 2 Adam moments + best epoch.
                let model = members * params * 4.0 * 7.0;
                let uncertainty =
                    spec.cost.aleatoric_weight != 0.0 || spec.cost.epistemic_weight != 0.0;
                (
                    e.particles.max(1) as f64,
                    2.0 * macs,
                    4.0 * (input + 2.0 * width.max(output) + output),
                    model,
                    if uncertainty { members } else { 0.0 },
                )
            }
        };
        let rows_per_step = trajectories as f64 * horizon * (particles + mean_path);
        let step_flops = rows_per_step * row_flops;

        let seq = horizon * act;
        let planner_floats = capacity * seq                     // samples
            + capacity * particles * (horizon + 1.0) * obs      // predicted states
            + capacity * particles * horizon                    // rewards
            + 3.0 * capacity * horizon                          // uncertainties, scratch
            + 11.0 * capacity                                   // costs, order, weights
            + (elites as f64 + 3.0) * seq                       // elites, mean, std, best
            + 6.0 * elites as f64                               // elites' costs
            + (capacity + elites as f64) * obs; // last predicted states (policy prior)
        let rollout_bytes = capacity * (particles + mean_path) * rollout_row_bytes;
        // The colored-noise scratch (two complex buffers of H, possibly the FFT's own) and
        // the vectors' rounding: what dominates a tiny spec.
        let fixed = 32.0 * (horizon + 2.0) + 4096.0;
        let workspace_bytes = planner_floats * 4.0 + rollout_bytes + fixed;
        let episode_bytes = (elites as f64 + 1.0) * seq * 4.0 + 256.0;

        let max_t = spec.training.max_transitions as f64;
        // In memory: the record (three vectors plus fixed fields) and its key, once more
        // when retention has retired it; training copy: floats.
        let per_transition = (2.0 * obs + act) * 4.0 + 140.0 + (2.0 * obs + act + 1.0) * 4.0 + 40.0;
        let replay_bytes = match spec.model {
            ModelSpec::GroundTruth => 0.0,
            ModelSpec::Ensemble(_) => max_t * per_transition,
        };
        Self {
            step_flops,
            trajectories_per_step: trajectories,
            workspace_bytes: to_u64(workspace_bytes),
            episode_bytes: to_u64(episode_bytes),
            model_bytes: to_u64(model_bytes),
            replay_bytes: to_u64(replay_bytes),
            cwyc_bytes: spec.cwyc.as_ref().map_or(0, |c| cwyc_bytes(spec, c)),
            threads: spec.training.threads,
        }
    }

    /// Bytes the agent holds with `steps` planning steps running at once and `live`
    /// episodes kept.
    pub fn agent_bytes(&self, steps: u32, live: u32) -> u64 {
        self.model_bytes
            .saturating_add(self.replay_bytes)
            .saturating_add(self.cwyc_bytes)
            .saturating_add(self.workspace_bytes.saturating_mul(steps.max(1) as u64))
            .saturating_add(self.episode_bytes.saturating_mul(live as u64))
    }
}

/// Parameters of a fully connected network `input → hidden × layers → output`.
fn mlp_params(input: f64, hidden: f64, layers: f64, output: f64) -> f64 {
    if layers == 0.0 {
        return input * output + output;
    }
    input * hidden + hidden + (layers - 1.0) * (hidden * hidden + hidden) + hidden * output + output
}

/// Prices a CWYC learner from its configuration and the environment's task spaces (an
/// unparsable configuration is priced at 0 here: it is refused as an invalid spec).
fn cwyc_bytes(spec: &AgentSpec, c: &foresight_proto::CwycSpec) -> u64 {
    let Ok(cfg) = crate::cwyc_serve::parse_config(c) else {
        return 0;
    };
    let dims: Vec<usize> = spec
        .env
        .as_deref()
        .and_then(|e| foresight_envs::make(e).ok())
        .map(|e| e.task_spaces().iter().map(|t| t.dims.len()).collect())
        .unwrap_or_default();
    let (n, a) = (spec.obs_dim as f64, spec.act_dim as f64);
    let k = dims.len() as f64;
    // Weights, gradients, two Adam moments, the acting snapshot and the checkpoint copy.
    const COPIES: f64 = 6.0;
    let s = &cfg.sac;
    let (h, l) = (s.layer_size as f64, s.layers as f64);
    let mut floats = 0.0;
    for &g in &dims {
        let x = n + g as f64;
        // π, Q₁, Q₂, V and the target V.
        let params = mlp_params(x, h, l, 2.0 * a)
            + 2.0 * mlp_params(x + a, h, l, 1.0)
            + 2.0 * mlp_params(x, h, l, 1.0);
        // A replay row: input and next input, action, reward, done.
        floats += COPIES * params + s.buffer_size as f64 * (2.0 * x + a + 2.0);
    }
    let m = &cfg.surprise;
    floats += COPIES * mlp_params(n + a, m.layer_size as f64, m.layers as f64, n)
        + m.buffer_size as f64 * (2.0 * n + a);
    let g = &cfg.goals;
    // One network per task pair: three weights per coordinate pair and γ, and its samples.
    floats += k
        * k
        * (COPIES * (3.0 * n * n + 1.0)
            + (g.positive_capacity as f64 + g.negative_capacity as f64) * n);
    to_u64(floats * 4.0)
}

fn to_u64(x: f64) -> u64 {
    if x.is_finite() && x < u64::MAX as f64 {
        x.max(0.0).ceil() as u64
    } else {
        u64::MAX
    }
}

/// (iterations, first-iteration population) as the optimizer will resolve them.
fn planner_shape(spec: &AgentSpec) -> (u64, u64) {
    let p = &spec.planner;
    let decay = if p.kind == PlannerKind::Icem {
        p.decay.max(1.0)
    } else {
        1.0
    };
    // `preset` walks populations up to the budget: cap its input so that pricing an absurd
    // budget stays cheap (the budget field has its own bound in validation).
    let (it, pop) = budget::preset(p.kind, p.budget.min(1 << 20), decay, p.elites.min(1 << 20));
    let iterations = if p.kind == PlannerKind::RandomShooting {
        1
    } else if p.iterations > 0 {
        p.iterations as u64
    } else {
        it as u64
    };
    let population = if p.population > 0 {
        p.population as u64
    } else if p.kind == PlannerKind::RandomShooting {
        p.budget.max(1) as u64
    } else {
        pop as u64
    };
    (iterations.max(1), population.max(1))
}

/// Candidate sequences simulated per step over all iterations.
fn trajectories(spec: &AgentSpec, iterations: u64, population: u64) -> u64 {
    let p = &spec.planner;
    if p.kind != PlannerKind::Icem {
        return iterations.saturating_mul(population);
    }
    let decay = p.decay.max(1.0);
    let elites = p.elites as usize;
    let exact = iterations.min(EXACT_ITERATIONS);
    let mut total: u64 = 0;
    let mut last = 0u64;
    for i in 0..exact {
        last = budget::population_at(population as usize, decay, elites, i as usize) as u64;
        total = total.saturating_add(last);
    }
    total.saturating_add((iterations - exact).saturating_mul(last))
}

/// The daemon's limits on what agents may cost (`[limits]` in the daemon config).
///
/// ```toml
/// [limits]
/// max_step_flops = 2e11        # work of one planning step
/// max_agent_bytes = 2147483648 # model + replay + workspaces + live episodes
/// max_agent_threads = 64       # training.threads
/// max_agents = 64
/// max_live_episodes = 64       # per agent; least recently used evicted beyond
/// max_live_episodes_total = 1024 # over all agents; least recently used evicted beyond
/// heavy_step_flops = 2e9       # steps priced above plan on the low-priority pool
/// ```
///
/// An agent's bytes count one planning workspace per planning thread (the most steps of
/// one agent that run at once) and `max_live_episodes` kept episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Floating-point operations of one planning step.
    pub max_step_flops: f64,
    /// Bytes of one agent: model, replay buffer, a workspace per planning thread and
    /// `max_live_episodes` kept episodes.
    pub max_agent_bytes: u64,
    /// Threads of one agent's training pool.
    pub max_agent_threads: u32,
    /// Agents hosted at once.
    pub max_agents: u32,
    /// Live episodes (with planner memory) per agent; the least recently used beyond it is
    /// evicted.
    pub max_live_episodes: u32,
    /// Live episodes over all agents; the least recently used beyond it is evicted.
    pub max_live_episodes_total: u32,
    /// Planning steps priced above this many FLOPs run on the daemon's heavy planning pool,
    /// whose threads run at a lower priority (`heavy_nice`): the OS scheduler then preempts
    /// them for the light steps, so a large agent slows the others by a fraction of a
    /// core, not by its whole step.
    pub heavy_step_flops: f64,
    /// Planning threads of the daemon (not configured here: set from `compute_threads`),
    /// the most steps of one agent that run at once.
    #[serde(skip)]
    pub planning_threads: u32,
}

impl Default for Limits {
    /// Limits that fit a small machine (2 cores, a few GiB for the daemon): a step of about
    /// a second at that machine's sgemm rate, 2 GiB per agent, 64 agents.
    fn default() -> Self {
        Self {
            max_step_flops: 2.0e11,
            max_agent_bytes: 2 << 30,
            max_agent_threads: 64,
            max_agents: 64,
            max_live_episodes: 64,
            max_live_episodes_total: 1024,
            heavy_step_flops: 2.0e9,
            planning_threads: 2,
        }
    }
}

/// A spec over one of the daemon's limits.
#[derive(Debug, Clone, PartialEq)]
pub struct OverLimit {
    /// The limit exceeded (its `[limits]` key).
    pub limit: &'static str,
    /// The spec fields that drive the cost.
    pub fields: &'static str,
    /// The computed cost.
    pub cost: f64,
    /// The limit's value.
    pub max: f64,
}

impl From<OverLimit> for ProtoError {
    fn from(e: OverLimit) -> Self {
        ProtoError::new(ErrorCode::OverLimit, e.to_string())
    }
}

impl std::fmt::Display for OverLimit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the spec costs {} against limits.{} = {} (driven by {})",
            human(self.cost),
            self.limit,
            human(self.max),
            self.fields
        )
    }
}

fn human(x: f64) -> String {
    if x >= 1e4 {
        format!("{x:.3e}")
    } else {
        format!("{x}")
    }
}

impl Limits {
    /// Prices a resolved spec and checks it (see [`Limits::check`]).
    pub fn check_spec(&self, spec: &AgentSpec) -> Result<SpecCost, OverLimit> {
        let cost = SpecCost::of(spec);
        self.check(&cost).map(|()| cost)
    }

    /// Checks a spec's cost against the limits.
    pub fn check(&self, cost: &SpecCost) -> Result<(), OverLimit> {
        let bytes = cost.agent_bytes(self.planning_threads, self.max_live_episodes);
        if bytes > self.max_agent_bytes {
            return Err(OverLimit {
                limit: "max_agent_bytes",
                fields: if cost.cwyc_bytes > bytes / 2 {
                    "cwyc.config: sac.buffer_size/layer_size/layers, surprise.buffer_size, goals capacities"
                } else {
                    "model size, training.max_transitions, planner population/horizon/elites, particles"
                },
                cost: bytes as f64,
                max: self.max_agent_bytes as f64,
            });
        }
        if cost.threads > self.max_agent_threads {
            return Err(OverLimit {
                limit: "max_agent_threads",
                fields: "training.threads",
                cost: cost.threads as f64,
                max: self.max_agent_threads as f64,
            });
        }
        if cost.step_flops > self.max_step_flops {
            return Err(OverLimit {
                limit: "max_step_flops",
                fields: "planner.budget/iterations/population/horizon, particles, model size",
                cost: cost.step_flops,
                max: self.max_step_flops,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use foresight_proto::EnsembleSpec;

    fn pendulum() -> AgentSpec {
        crate::agent::resolve_spec(AgentSpec::for_env("p", "pendulum")).expect("resolve")
    }

    #[test]
    fn ensemble_flops_count_every_row_of_every_step() {
        let mut s = pendulum();
        s.planner.kind = PlannerKind::RandomShooting;
        s.planner.budget = 100;
        s.planner.horizon = 10;
        s.model = ModelSpec::Ensemble(EnsembleSpec {
            members: 5,
            hidden_layers: 2,
            hidden_width: 8,
            particles: 4,
            ..EnsembleSpec::default()
        });
        let c = SpecCost::of(&s);
        // Pendulum: obs 3, act 1 → 4·8 + 8·8 + 8·6 MACs per row.
        let macs = (4 * 8 + 8 * 8 + 8 * 6) as f64;
        assert_eq!(c.trajectories_per_step, 100);
        assert_eq!(c.step_flops, 100.0 * 10.0 * 4.0 * 2.0 * macs);
        // The mean path adds one row per member when an uncertainty cost is on.
        s.cost.epistemic_weight = 1.0;
        assert_eq!(
            SpecCost::of(&s).step_flops,
            100.0 * 10.0 * (4.0 + 5.0) * 2.0 * macs
        );
    }

    #[test]
    fn icem_trajectories_follow_the_population_decay() {
        let s = pendulum();
        let settings = crate::planning::Settings::from_spec(&s).expect("settings");
        let c = SpecCost::of(&s);
        assert_eq!(
            c.trajectories_per_step,
            settings.trajectories_per_step() as u64
        );
    }

    #[test]
    fn absurd_fields_are_priced_not_attempted() {
        // Memory is checked first: it is what would abort the daemon.
        let mut s = pendulum();
        s.planner.population = u32::MAX;
        s.planner.iterations = u32::MAX;
        s.planner.elites = 1 << 31;
        let c = SpecCost::of(&s);
        assert!(c.step_flops > 1e20, "{c:?}");
        let e = Limits::default().check(&c).unwrap_err();
        assert_eq!(e.limit, "max_agent_bytes");
        assert!(e.to_string().contains("limits.max_agent_bytes"), "{e}");

        // Endless iterations of a small population: the work per step is over.
        let mut s = pendulum();
        s.planner.iterations = u32::MAX;
        let e = Limits::default().check(&SpecCost::of(&s)).unwrap_err();
        assert_eq!(e.limit, "max_step_flops");
        assert!(e.to_string().contains("planner.budget/iterations"), "{e}");

        // Each field within a loose bound, together far over: a large ensemble and replay.
        let mut s = pendulum();
        s.model = ModelSpec::Ensemble(EnsembleSpec {
            members: 64,
            hidden_layers: 16,
            hidden_width: 4096,
            ..EnsembleSpec::default()
        });
        s.planner.budget = 1;
        s.planner.horizon = 1;
        let c = SpecCost::of(&s);
        let e = Limits::default().check(&c).unwrap_err();
        assert_eq!(e.limit, "max_agent_bytes", "{c:?}");
    }

    #[test]
    fn the_memory_estimate_bounds_what_planning_holds() {
        use crate::planning::{EpisodeMemory, GroundTruthModel, PlanInput, Planner, RolloutModel};
        for (kind, budget, horizon, particles) in [
            (PlannerKind::Icem, 300, 30, 1),
            (PlannerKind::Icem, 2000, 50, 4),
            (PlannerKind::CemMpc, 500, 20, 2),
            (PlannerKind::Mppi, 400, 25, 1),
        ] {
            let mut s = pendulum();
            s.planner.kind = kind;
            s.planner.budget = budget;
            s.planner.horizon = horizon;
            s.planner.ground_truth_particles = particles;
            let cost = SpecCost::of(&s);
            let planner = Planner::new(&s).unwrap();
            let model = GroundTruthModel::new(foresight_envs::make("pendulum").unwrap())
                .unwrap()
                .with_particles(particles as usize);
            let mut mem = EpisodeMemory::default();
            for t in 0..2 {
                let inp = PlanInput {
                    observation: &[1.0, 0.0, 0.0],
                    goal: None,
                    deadline: None,
                    seed: t,
                };
                planner
                    .plan(&model as &dyn RolloutModel, &inp, &mut mem)
                    .unwrap();
            }
            let real = mem.bytes() as u64;
            let priced = cost.workspace_bytes + cost.episode_bytes;
            assert!(
                priced >= real && priced <= 3 * real,
                "{kind:?} budget {budget}: priced {priced} B, holds {real} B"
            );
        }
    }

    /// A CWYC section is priced by its networks and replay capacities: the defaults fit, a
    /// replay of 10⁸ transitions per skill is refused by the memory limit naming the CWYC
    /// fields, and the figure grows with the capacity.
    #[test]
    fn a_cwyc_section_is_priced_by_its_networks_and_buffers() {
        let mut s = crate::agent::resolve_spec(AgentSpec::for_env("w", "warehouse")).unwrap();
        s.cwyc = Some(foresight_proto::CwycSpec::default());
        let limits = Limits::default();
        let default = limits.check_spec(&s).expect("the default CWYC agent fits");
        // Five skills of 10⁶ transitions of (2·(obs + goal) + act + 2) floats at least.
        let row = (2 * (s.obs_dim + 2) + s.act_dim + 2) as u64 * 4;
        assert!(default.cwyc_bytes >= 5 * 1_000_000 * row, "{default:?}");
        assert!(default.cwyc_bytes < 2 * 5 * 1_000_000 * row, "{default:?}");
        s.cwyc = Some(foresight_proto::CwycSpec {
            config: r#"{"sac": {"buffer_size": 100000000}}"#.into(),
            ..Default::default()
        });
        let e = limits.check_spec(&s).unwrap_err();
        assert_eq!(e.limit, "max_agent_bytes");
        assert!(e.to_string().contains("sac.buffer_size"), "{e}");
        assert_eq!(
            ProtoError::from(e).code,
            ErrorCode::OverLimit,
            "refused with the resource-limit code"
        );
        // Wide networks alone are priced too.
        s.cwyc = Some(foresight_proto::CwycSpec {
            config: r#"{"sac": {"buffer_size": 10, "layer_size": 65536, "layers": 3}}"#.into(),
            ..Default::default()
        });
        assert_eq!(limits.check_spec(&s).unwrap_err().limit, "max_agent_bytes");
    }

    #[test]
    fn the_default_agents_fit_the_default_limits() {
        let limits = Limits::default();
        limits.check(&SpecCost::of(&pendulum())).expect("pendulum");
        let mut s = pendulum();
        s.model = ModelSpec::Ensemble(EnsembleSpec::default());
        s.planner.budget = 300;
        limits.check(&SpecCost::of(&s)).expect("learned pendulum");
    }
}
