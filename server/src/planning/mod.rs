//! Trajectory optimisation: rollout models and the planners that optimise action sequences
//! on them. No I/O, no async.
//!
//! The daemon talks to this module through [`Planner`] only: built once per agent spec,
//! then [`Planner::plan`] per query with the agent's current [`RolloutModel`] and the
//! episode's [`EpisodeMemory`].
//!
//! - [`RolloutModel`]: batched prediction of particle trajectories and per-step
//!   uncertainties; [`GroundTruthModel`] runs `envs` copies with rayon.
//! - Optimizers (one loop, [`foresight_proto::PlannerKind`] picks the variant): random
//!   shooting, CEM, CEM_MPC, CEM_PETS, iCEM (thesis Alg. 2), MPPI. See [`optimizer`].
//! - [`budget`]: thesis Table 4.1 presets; [`noise`]: colored noise C^β; [`cost`]: task
//!   costs, RAZER's uncertainty and safety costs, the auxiliary-cost hook.
//!
//! **Determinism.** All sampling happens on the calling thread from a ChaCha8 RNG seeded by
//! [`PlanInput::seed`]; rollouts get one rollout seed per step and must make each
//! candidate's result depend only on its actions and that seed; ranking breaks ties by
//! index. Hence the same seed, observation and memory give the same action, whatever the
//! thread count — unless a deadline cut iterations short, which depends on timing.
//!
//! **Ground-truth particles.** [`GroundTruthModel`] uses one particle per candidate unless
//! [`GroundTruthModel::with_particles`] asks for more; for noisy environments each particle
//! is an independent noisy copy (noise RNG reseeded from the step's rollout seed and the
//! particle index, the same for every candidate: common random numbers; or also from the
//! candidate's actions with [`GroundTruthModel::with_independent_noise`]), and the aleatoric
//! measure 𝔄_h is the particle spread (sum over coordinates of the particle variance), the
//! epistemic one 0. See [`ground_truth`].
//!
//! **Reported cost.** [`PlanOutput::predicted_cost`], `aleatoric` and `epistemic` belong to
//! the best candidate evaluated in the step. Optimizers that execute the mean (CEM, CEM_MPC,
//! CEM_PETS, MPPI) do not evaluate the final mean again; their numbers are those of the
//! best sample.
//!
//! **Deadlines.** With [`PlanInput::deadline`], the planner measures its time per evaluated
//! candidate (per episode, with a planner-wide value for an episode's first step) and does not
//! start an iteration it predicts would end after the deadline; the first iteration is shrunk
//! to what fits. Rollouts also receive the deadline and may stop early, in which case the
//! unfinished iteration is dropped. The reply carries the best sequence so far and the number
//! of completed iterations.

pub mod bench;
pub mod budget;
pub mod cost;
pub mod ensemble;
pub mod ground_truth;
pub mod noise;
pub mod optimizer;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use foresight_proto::AgentSpec;

pub use cost::{
    ActionPrior, AuxInput, AuxiliaryCost, BoxConstraint, CandidateCost, CostFunction, Guide,
    SafetyMode,
};
pub use ensemble::EnsembleModel;
pub use ground_truth::GroundTruthModel;
pub use noise::ColoredNoise;
pub use optimizer::Settings;

/// Errors of planning.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The spec asks for something this planner cannot do.
    #[error("planner: {0}")]
    Unsupported(String),
    /// The model could not roll out from this observation.
    #[error("model: {0}")]
    Model(String),
}

/// A batch of candidate action sequences to roll out from one observation.
#[derive(Debug, Clone, Copy)]
pub struct RolloutRequest<'a> {
    /// Start observation (`obs_dim`).
    pub obs: &'a [f32],
    /// `candidates × horizon × act_dim`, row-major, sequences back to back.
    pub actions: &'a [f32],
    /// Number of candidate sequences.
    pub candidates: usize,
    /// Steps per sequence.
    pub horizon: usize,
    /// Seed of the rollout's randomness (particle noise, member assignment). The same for
    /// every candidate and iteration of a planning step: a candidate's result must depend
    /// only on its actions and this seed (not on batch position or thread).
    pub seed: u64,
    /// The model may stop when this instant has passed and return `Ok(false)`.
    pub abort_at: Option<Instant>,
}

impl RolloutRequest<'_> {
    /// Checks the request and output buffers against a model's dimensions.
    pub fn check(
        &self,
        obs_dim: usize,
        act_dim: usize,
        particles: usize,
        out: &RolloutOutput<'_>,
    ) -> Result<(), PlanError> {
        let (n, h) = (self.candidates, self.horizon);
        let bad = |what: &str| {
            Err(PlanError::Model(format!(
                "rollout: {what} has the wrong length"
            )))
        };
        if self.obs.len() != obs_dim {
            return bad("observation");
        }
        if self.actions.len() < n * h * act_dim {
            return bad("actions");
        }
        if out.states.len() < n * particles * (h + 1) * obs_dim {
            return bad("states");
        }
        if out.aleatoric.len() < n * h || out.epistemic.len() < n * h {
            return bad("uncertainty buffers");
        }
        if let Some(r) = &out.rewards {
            if r.len() < n * particles * h {
                return bad("rewards");
            }
        }
        Ok(())
    }
}

/// Where a rollout writes its predictions (buffers owned by the planner's workspace).
#[derive(Debug)]
pub struct RolloutOutput<'a> {
    /// `candidates × particles × (horizon + 1) × obs_dim`: each particle trajectory starts
    /// with the start observation, followed by the predicted states.
    pub states: &'a mut [f32],
    /// `candidates × particles × horizon` predicted rewards, when the model has a reward
    /// head (`Some` only if [`RolloutModel::predicts_reward`]).
    pub rewards: Option<&'a mut [f32]>,
    /// `candidates × horizon`: aleatoric uncertainty 𝔄_h of the state at step `h + 1`, in
    /// variance form (thesis eq. 5.15), summed over observation coordinates.
    pub aleatoric: &'a mut [f32],
    /// `candidates × horizon`: epistemic uncertainty 𝔈_h (eq. 5.16), summed over
    /// coordinates; 0 for models without an ensemble.
    pub epistemic: &'a mut [f32],
}

/// A batched dynamics model that rolls candidate action sequences out into particle
/// trajectories.
pub trait RolloutModel: Send + Sync {
    /// Observation dimension.
    fn obs_dim(&self) -> usize;
    /// Action dimension.
    fn act_dim(&self) -> usize;
    /// Version of the model (0 for ground truth).
    fn version(&self) -> u64 {
        0
    }
    /// Particles per candidate sequence.
    fn particles(&self) -> usize;
    /// Whether [`RolloutOutput::rewards`] is filled (a learned reward head).
    fn predicts_reward(&self) -> bool {
        false
    }
    /// Rolls out `req.candidates` sequences. Returns `Ok(false)` if it stopped early at
    /// `req.abort_at` (the outputs are then incomplete), `Ok(true)` when done.
    fn rollout(
        &self,
        req: &RolloutRequest<'_>,
        out: &mut RolloutOutput<'_>,
    ) -> Result<bool, PlanError>;
}

/// What a query asks of the planner.
#[derive(Debug, Clone)]
pub struct PlanInput<'a> {
    /// Current observation.
    pub observation: &'a [f32],
    /// Goal values sent with the query, if any.
    pub goal: Option<&'a [f32]>,
    /// Stop before an iteration that would end after this instant.
    pub deadline: Option<Instant>,
    /// Seed of this step's sampling (the agent derives it from its seed, episode and step).
    pub seed: u64,
}

/// The planner's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOutput {
    /// Action to execute (inside the bounds).
    pub action: Vec<f32>,
    /// Iterations completed.
    pub iterations: u32,
    /// Model cost of the best sequence evaluated (total cost, with RAZER and auxiliary
    /// terms); 0 if no iteration completed.
    pub predicted_cost: f32,
    /// Σ √𝔄_h of the best sequence.
    pub aleatoric: f32,
    /// Σ √𝔈_h of the best sequence.
    pub epistemic: f32,
}

/// Planner state carried from step to step of one episode: the shifted mean and the elites
/// of the previous step (iCEM, CEM_MPC, CEM_PETS, MPPI), the preallocated workspace of the
/// optimizer and the measured time per candidate. A new episode starts from
/// `EpisodeMemory::default()`; dropping it is all eviction needs.
#[derive(Debug, Default)]
pub struct EpisodeMemory {
    pub(crate) carry: Option<optimizer::Carry>,
    pub(crate) ws: optimizer::Workspace,
    /// Measured seconds per evaluated candidate, 0 before the first step.
    pub(crate) secs_per_candidate: f64,
    /// Steps planned in this episode.
    pub(crate) steps: u64,
    /// When set, the mean sampling std (action units, over the horizon and action
    /// coordinates) after each optimizer iteration is appended (diagnostics only).
    pub(crate) std_trace: Option<Vec<f32>>,
}

impl EpisodeMemory {
    /// Bytes the memory holds: what carries to the next step, and its own workspace when it
    /// plans without a [`WorkspacePool`].
    pub fn bytes(&self) -> usize {
        self.carry.as_ref().map_or(0, |c| c.bytes()) + self.ws.bytes()
    }

    /// Steps planned with this memory.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Starts recording the sampling std after every optimizer iteration of the steps
    /// planned with this memory (see [`EpisodeMemory::std_trace`]).
    pub fn trace_std(&mut self) {
        self.std_trace.get_or_insert_with(Vec::new);
    }

    /// The recorded mean sampling std (action units) after each optimizer iteration, in
    /// order over the steps; empty unless [`EpisodeMemory::trace_std`] was called.
    pub fn std_trace(&self) -> &[f32] {
        self.std_trace.as_deref().unwrap_or(&[])
    }
}

/// Optimizer workspaces lent to episodes one planning step at a time.
///
/// An episode keeps only what carries over between its steps (the shifted mean and
/// elites, the measured pace); the large buffers of a step (samples, predicted states,
/// costs) come from this pool for the step and go back after it. The pool holds as many
/// workspaces as steps ran at once, so an agent's planner memory grows with its concurrent
/// steps, not with its live episodes. A workspace holds no state between steps: every
/// buffer is written before it is read, so which one a step gets does not change its result.
#[derive(Debug, Default)]
pub struct WorkspacePool(std::sync::Mutex<Vec<optimizer::Workspace>>);

impl WorkspacePool {
    /// Runs `f` (a planning step) with a pooled workspace in `memory`, then returns the
    /// workspace to the pool.
    pub fn with<R>(
        &self,
        memory: &mut EpisodeMemory,
        f: impl FnOnce(&mut EpisodeMemory) -> R,
    ) -> R {
        let lent = self
            .0
            .lock()
            .expect("workspace pool")
            .pop()
            .unwrap_or_default();
        let own = std::mem::replace(&mut memory.ws, lent);
        let out = f(memory);
        let lent = std::mem::replace(&mut memory.ws, own);
        self.0.lock().expect("workspace pool").push(lent);
        out
    }

    /// Drops the pooled workspaces (after the planner's shape changed, so that buffers
    /// grown for a larger one are not kept).
    pub fn clear(&self) {
        self.0.lock().expect("workspace pool").clear();
    }

    /// Bytes of the pooled workspaces.
    pub fn bytes(&self) -> usize {
        let pool = self.0.lock().expect("workspace pool");
        pool.iter().map(|w| w.bytes()).sum()
    }

    /// Workspaces pooled now.
    pub fn len(&self) -> usize {
        self.0.lock().expect("workspace pool").len()
    }

    /// Whether no workspace is pooled.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A configured planner for one agent.
pub struct Planner {
    settings: Settings,
    cost: CostFunction,
    aux: Vec<Arc<dyn AuxiliaryCost>>,
    noise: ColoredNoise,
    /// Planner-wide seconds per candidate (f64 bits), for an episode's first step.
    secs_per_candidate: AtomicU64,
}

impl std::fmt::Debug for Planner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Planner")
            .field("settings", &self.settings)
            .field("cost", &self.cost)
            .field("aux", &self.aux.len())
            .finish()
    }
}

impl Planner {
    /// Builds the planner of a resolved spec (dimensions and bounds filled in).
    pub fn new(spec: &AgentSpec) -> Result<Self, PlanError> {
        let settings = Settings::from_spec(spec)?;
        let cost = CostFunction::from_spec(spec)?;
        Ok(Self::with_cost(settings, cost))
    }

    /// A planner from explicit settings and cost.
    pub fn with_cost(settings: Settings, cost: CostFunction) -> Self {
        let noise = ColoredNoise::new(settings.horizon, settings.beta);
        Self {
            settings,
            cost,
            aux: Vec::new(),
            noise,
            secs_per_candidate: AtomicU64::new(0f64.to_bits()),
        }
    }

    /// Adds an auxiliary cost with the adaptive weight of thesis eq. 4.6–4.7.
    pub fn add_auxiliary(&mut self, aux: Arc<dyn AuxiliaryCost>) {
        self.aux.push(aux);
    }

    /// Switches the safety term between RAZER's probabilistic constraint and the fixed
    /// per-particle penalty baseline.
    pub fn set_safety_mode(&mut self, mode: SafetyMode) {
        self.cost.set_safety_mode(mode);
    }

    /// The optimizer settings in effect (iterations and population resolved from the budget).
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// The cost function.
    pub fn cost(&self) -> &CostFunction {
        &self.cost
    }

    /// Plans one step.
    pub fn plan(
        &self,
        model: &dyn RolloutModel,
        input: &PlanInput<'_>,
        memory: &mut EpisodeMemory,
    ) -> Result<PlanOutput, PlanError> {
        self.plan_guided(model, input, memory, None)
    }

    /// Whether a step with this memory can complete one iteration before `deadline`: the
    /// smallest first iteration (`2K` candidates) at the measured time per candidate
    /// (the episode's, else the planner-wide one). Unmeasured counts as possible.
    pub fn can_meet(&self, deadline: Instant, memory: &EpisodeMemory) -> bool {
        let rate = if memory.secs_per_candidate > 0.0 {
            memory.secs_per_candidate
        } else {
            f64::from_bits(self.secs_per_candidate.load(Ordering::Relaxed))
        };
        let left = deadline
            .saturating_duration_since(Instant::now())
            .as_secs_f64();
        left > 0.0 && rate * (2 * self.settings.elites) as f64 <= left
    }

    /// Plans one step guided by a policy (warm start and GPS cost, see [`Guide`]).
    pub fn plan_guided(
        &self,
        model: &dyn RolloutModel,
        input: &PlanInput<'_>,
        memory: &mut EpisodeMemory,
        guide: Option<&Guide<'_>>,
    ) -> Result<PlanOutput, PlanError> {
        let s = &self.settings;
        if model.obs_dim() != s.obs_dim || model.act_dim() != s.act_dim {
            return Err(PlanError::Model(format!(
                "model has dimensions {}/{}, the planner {}/{}",
                model.obs_dim(),
                model.act_dim(),
                s.obs_dim,
                s.act_dim
            )));
        }
        if input.observation.len() != s.obs_dim {
            return Err(PlanError::Model(format!(
                "observation has {} values, expected {}",
                input.observation.len(),
                s.obs_dim
            )));
        }
        if let Some(n) = self.cost.needs_goal() {
            if input.goal.is_none_or(|g| g.len() < n) {
                return Err(PlanError::Unsupported(format!(
                    "the cost needs a goal with {n} values in the query"
                )));
            }
        }
        if self.cost.needs_reward() && !model.predicts_reward() {
            return Err(PlanError::Unsupported(
                "the cost is the learned reward but the model has no reward head".into(),
            ));
        }
        if memory.secs_per_candidate <= 0.0 {
            memory.secs_per_candidate =
                f64::from_bits(self.secs_per_candidate.load(Ordering::Relaxed));
        }
        let with_kl: Vec<Arc<dyn AuxiliaryCost>>;
        let aux: &[Arc<dyn AuxiliaryCost>] = match guide.and_then(|g| g.kl.clone()) {
            Some(kl) => {
                with_kl = self.aux.iter().cloned().chain([kl]).collect();
                &with_kl
            }
            None => &self.aux,
        };
        let prior = guide.map(|g| g.prior);
        let out = optimizer::optimize(self, aux, model, input, memory, prior)?;
        if memory.secs_per_candidate > 0.0 {
            self.secs_per_candidate
                .store(memory.secs_per_candidate.to_bits(), Ordering::Relaxed);
        }
        memory.steps += 1;
        Ok(out)
    }

    pub(crate) fn noise(&self) -> &ColoredNoise {
        &self.noise
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use foresight_proto::PlannerKind;

    fn spec(kind: PlannerKind, budget: u32) -> AgentSpec {
        let mut s = AgentSpec::for_env("t", "pendulum");
        s.obs_dim = 3;
        s.act_dim = 1;
        s.action_low = vec![-2.0];
        s.action_high = vec![2.0];
        s.planner.kind = kind;
        s.planner.budget = budget;
        s
    }

    fn model() -> GroundTruthModel {
        GroundTruthModel::new(foresight_envs::make("pendulum").unwrap()).unwrap()
    }

    fn steps(planner: &Planner, m: &dyn RolloutModel, n: u64) -> Vec<Vec<f32>> {
        let mut mem = EpisodeMemory::default();
        let mut env = foresight_envs::make("pendulum").unwrap();
        let mut obs = env.reset(5);
        (0..n)
            .map(|t| {
                let inp = PlanInput {
                    observation: &obs,
                    goal: None,
                    deadline: None,
                    seed: 42 + t,
                };
                let out = planner.plan(m, &inp, &mut mem).unwrap();
                obs = env.step(&out.action).observation;
                out.action
            })
            .collect()
    }

    #[test]
    fn every_kind_plans_within_bounds() {
        for kind in [
            PlannerKind::RandomShooting,
            PlannerKind::Cem,
            PlannerKind::CemMpc,
            PlannerKind::CemPets,
            PlannerKind::Icem,
            PlannerKind::Mppi,
        ] {
            let p = Planner::new(&spec(kind, 100)).unwrap();
            let mut mem = EpisodeMemory::default();
            let obs = [-1.0f32, 0.0, 0.0];
            for t in 0..3 {
                let inp = PlanInput {
                    observation: &obs,
                    goal: None,
                    deadline: None,
                    seed: t,
                };
                let out = p.plan(&model(), &inp, &mut mem).unwrap();
                assert_eq!(out.iterations as usize, p.settings().iterations, "{kind:?}");
                assert!(out.action[0].abs() <= 2.0 && out.predicted_cost.is_finite());
            }
            assert_eq!(mem.steps(), 3);
        }
    }

    #[test]
    fn deterministic_and_thread_independent() {
        for kind in [PlannerKind::Icem, PlannerKind::CemPets, PlannerKind::Mppi] {
            let p = Planner::new(&spec(kind, 200)).unwrap();
            let m = model().with_particles(3);
            let a = steps(&p, &m, 5);
            let b = steps(&p, &m, 5);
            assert_eq!(a, b, "{kind:?}");
            let one = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap();
            let c = one.install(|| steps(&p, &m, 5));
            let three = rayon::ThreadPoolBuilder::new()
                .num_threads(3)
                .build()
                .unwrap();
            let d = three.install(|| steps(&p, &m, 5));
            assert_eq!(a, c, "{kind:?}: 1 thread differs");
            assert_eq!(a, d, "{kind:?}: 3 threads differ");
        }
    }

    #[test]
    fn a_pooled_workspace_does_not_change_a_step() {
        let es = foresight_proto::EnsembleSpec {
            members: 3,
            hidden_layers: 2,
            hidden_width: 32,
            particles: 4,
            ..Default::default()
        };
        let ens = EnsembleModel::new(
            Arc::new(crate::model::Ensemble::new(&es, 3, 1, 1).unwrap()),
            &es,
        );
        let truth = model().with_particles(3);
        let models: [&dyn RolloutModel; 2] = [&truth, &ens];
        for (m, kind) in models
            .into_iter()
            .zip([PlannerKind::Icem, PlannerKind::Mppi])
        {
            let p = Planner::new(&spec(kind, 150)).unwrap();
            let starts = [[-1.0f32, 0.0, 0.3], [0.5, 0.8, -1.0]];
            let plan = |t: u64, e: usize, mem: &mut EpisodeMemory| {
                let inp = PlanInput {
                    observation: &starts[e],
                    goal: None,
                    deadline: None,
                    seed: 7 + t * 2 + e as u64,
                };
                p.plan(m, &inp, mem).unwrap().action
            };
            // Alone, each episode with its own workspace.
            let alone: Vec<Vec<Vec<f32>>> = (0..2)
                .map(|e| {
                    let mut mem = EpisodeMemory::default();
                    (0..3).map(|t| plan(t, e, &mut mem)).collect()
                })
                .collect();
            // Interleaved, the two episodes sharing one pooled workspace.
            let pool = WorkspacePool::default();
            let mut mems = [EpisodeMemory::default(), EpisodeMemory::default()];
            let mut shared = vec![Vec::new(), Vec::new()];
            for t in 0..3 {
                for e in [1, 0] {
                    let a = pool.with(&mut mems[e], |mem| plan(t, e, mem));
                    shared[e].push(a);
                }
            }
            assert_eq!(alone, shared, "{kind:?}");
            assert_eq!(pool.len(), 1, "steps one at a time share one workspace");
            assert_eq!(mems[0].ws.bytes(), 0, "episodes keep no workspace");
        }
    }

    #[test]
    fn a_step_past_its_deadline_grows_no_workspace() {
        let mut s = spec(PlannerKind::Icem, 20_000);
        s.planner.horizon = 100;
        let p = Planner::new(&s).unwrap();
        let m = model().with_particles(8);
        let mut mem = EpisodeMemory::default();
        let inp = PlanInput {
            observation: &[1.0, 0.0, 0.0],
            goal: None,
            deadline: Some(Instant::now()),
            seed: 1,
        };
        let out = p.plan(&m, &inp, &mut mem).unwrap();
        assert_eq!(out.iterations, 0);
        assert!(out.action[0].abs() <= 2.0);
        // Only the distribution and the carried mean (H × A each), not the population's
        // predicted states (hundreds of MB at this size).
        assert!(mem.bytes() < 64 << 10, "{} bytes", mem.bytes());
    }

    #[test]
    fn past_deadline_returns_quickly_with_few_iterations() {
        let p = Planner::new(&spec(PlannerKind::Icem, 4000)).unwrap();
        let mut mem = EpisodeMemory::default();
        let obs = [-1.0f32, 0.0, 0.0];
        // Calibrate the time per candidate once.
        let inp = PlanInput {
            observation: &obs,
            goal: None,
            deadline: None,
            seed: 1,
        };
        assert_eq!(p.plan(&model(), &inp, &mut mem).unwrap().iterations, 10);
        let inp = PlanInput {
            observation: &obs,
            goal: None,
            deadline: Some(Instant::now()),
            seed: 2,
        };
        let t = Instant::now();
        let out = p.plan(&model(), &inp, &mut mem).unwrap();
        assert!(out.iterations <= 1, "{}", out.iterations);
        assert!(t.elapsed().as_millis() < 50);
        assert!(out.action[0].abs() <= 2.0);
    }

    struct PreferNegative;
    impl AuxiliaryCost for PreferNegative {
        fn scale(&self) -> f32 {
            100.0
        }
        fn cost(&self, _obs: &[f32], actions: &[f32], _s: &[f32], _p: usize) -> f32 {
            actions[0]
        }
    }

    #[test]
    fn auxiliary_cost_weight_adapts() {
        // Hanging still: the task prefers some swing direction; a strong auxiliary term on
        // the first action pushes it negative.
        let mut p = Planner::new(&spec(PlannerKind::Icem, 300)).unwrap();
        let obs = [-1.0f32, 0.01, 0.0];
        let inp = PlanInput {
            observation: &obs,
            goal: None,
            deadline: None,
            seed: 3,
        };
        p.add_auxiliary(Arc::new(PreferNegative));
        let out = p
            .plan(&model(), &inp, &mut EpisodeMemory::default())
            .unwrap();
        assert!(out.action[0] < -1.0, "{:?}", out.action);
    }

    /// A deadline that falls inside a learned-ensemble iteration cuts its rollout between
    /// steps: the partial iteration is dropped, the reply comes long before the iteration
    /// would have ended, and later steps plan normally.
    #[test]
    fn deadline_cuts_an_ensemble_rollout_mid_iteration() {
        let es = foresight_proto::EnsembleSpec {
            members: 5,
            hidden_layers: 3,
            hidden_width: 128,
            particles: 5,
            ..Default::default()
        };
        let ens = crate::model::Ensemble::new(&es, 3, 1, 1).unwrap();
        let m = EnsembleModel::new(Arc::new(ens), &es);
        let p = Planner::new(&spec(PlannerKind::Icem, 1000)).unwrap();
        let obs = [1.0f32, 0.0, 0.0];
        let plan = |deadline, mem: &mut EpisodeMemory| {
            let inp = PlanInput {
                observation: &obs,
                goal: None,
                deadline,
                seed: 9,
            };
            let t = Instant::now();
            let out = p.plan(&m, &inp, mem).unwrap();
            (out, t.elapsed())
        };
        let (full, full_t) = plan(None, &mut EpisodeMemory::default());
        assert_eq!(full.iterations as usize, p.settings().iterations);
        // Pretend candidates are nearly free, so that the planner starts the first
        // iteration in full; only the rollout's own check can then meet the deadline.
        let mut mem = EpisodeMemory {
            secs_per_candidate: 1e-12,
            ..Default::default()
        };
        let first_iter = full_t / p.settings().iterations as u32;
        let (cut, cut_t) = plan(Some(Instant::now() + first_iter / 10), &mut mem);
        assert_eq!(cut.iterations, 0, "the cut iteration is discarded");
        assert_eq!(cut.predicted_cost, 0.0);
        assert!(cut.action[0].abs() <= 2.0);
        assert!(
            cut_t < first_iter / 2,
            "reply after {cut_t:?}, a full iteration takes about {first_iter:?}"
        );
        let (next, _) = plan(None, &mut mem);
        assert_eq!(next.iterations as usize, p.settings().iterations);
    }

    /// `aleatoric_at` picks the measure the planner sees: with the aleatoric weight 0 the
    /// same sequence wins, and its reported 𝔄 differs between the mean path and the
    /// particles.
    #[test]
    fn ensemble_aleatoric_at_the_particles_is_a_spec_option() {
        let mut es = foresight_proto::EnsembleSpec {
            members: 3,
            hidden_layers: 1,
            hidden_width: 16,
            particles: 6,
            ..Default::default()
        };
        let ens = Arc::new(crate::model::Ensemble::new(&es, 3, 1, 1).unwrap());
        let p = Planner::new(&spec(PlannerKind::Icem, 50)).unwrap();
        let obs = [1.0f32, 0.0, 0.0];
        let inp = PlanInput {
            observation: &obs,
            goal: None,
            deadline: None,
            seed: 3,
        };
        let plan = |es: &foresight_proto::EnsembleSpec| {
            let m = EnsembleModel::new(ens.clone(), es);
            p.plan(&m, &inp, &mut EpisodeMemory::default()).unwrap()
        };
        let mean_path = plan(&es);
        es.aleatoric_at = foresight_proto::AleatoricAt::Particles;
        let particles = plan(&es);
        assert_eq!(mean_path.action, particles.action);
        assert!(particles.aleatoric > 0.0 && mean_path.aleatoric > 0.0);
        assert_ne!(particles.aleatoric, mean_path.aleatoric);
    }

    #[test]
    fn ensemble_model_reports_uncertainty() {
        let es = foresight_proto::EnsembleSpec {
            members: 3,
            hidden_layers: 1,
            hidden_width: 16,
            particles: 4,
            ..Default::default()
        };
        let ens = crate::model::Ensemble::new(&es, 3, 1, 1).unwrap();
        let m = EnsembleModel::new(Arc::new(ens), &es);
        let p = Planner::new(&spec(PlannerKind::Icem, 50)).unwrap();
        let obs = [1.0f32, 0.0, 0.0];
        let inp = PlanInput {
            observation: &obs,
            goal: None,
            deadline: None,
            seed: 3,
        };
        let out = p.plan(&m, &inp, &mut EpisodeMemory::default()).unwrap();
        assert!(out.aleatoric > 0.0 && out.epistemic > 0.0, "{out:?}");
        let again = p.plan(&m, &inp, &mut EpisodeMemory::default()).unwrap();
        assert_eq!(out, again);
    }
}
