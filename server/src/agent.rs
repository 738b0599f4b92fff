//! Agents: one hosted controller each.
//!
//! An [`Agent`] owns its resolved spec, the rollout model it plans on, its [`Planner`],
//! planner memory per live episode, its replay store, its [`Events`], its statistics and,
//! for a learned ensemble, the model [`Slot`] and the [`Trainer`] running its learning
//! jobs. It knows nothing of Zenoh: the service layer decodes messages and calls
//! [`Agent::act`], [`Agent::ingest`], [`Agent::status`] and [`Agent::reconfigure`].
//!
//! The agent hands its jobs only what they need (the replay store, a read handle on the
//! spec, a clone of its events and the slot each publishes to); the trainer never sees the
//! agent. When the model fit publishes into the slot, the slot's publish hook rebuilds
//! the served rollout model with the current spec and swaps it in atomically: a query
//! keeps the snapshot it started with and never waits for training.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use arc_swap::ArcSwap;
use foresight_proto::{
    validate, ActMode, ActReply, ActRequest, AgentSpec, AgentStatus, ConfigPatch, Controller,
    CwycSpec, ErrorCode, Event, EventKind, IngestAck, ModelSpec, ProtoError, TransitionBatch,
    PROTOCOL_VERSION,
};
use hdrhistogram::Histogram;

use crate::apex::{Apex, Inbox};
use crate::cwyc::Learner;
use crate::cwyc_serve::CwycServed;
use crate::episodes::{EpisodeCap, Episodes};
use crate::fsutil::write_atomic;
use crate::model::Ensemble;
use crate::planning::{
    EnsembleModel, EpisodeMemory, GroundTruthModel, Guide, PlanInput, PlanOutput, Planner,
    RolloutModel, WorkspacePool,
};
use crate::policy::GaussianPolicy;
use crate::resources::SpecCost;
use crate::store::labels::LabelLog;
use crate::store::{AppendOutcome, Recovery, ReplayStore, SharedStore, StoreConfig};
use crate::trainer::cwyc_fit::{self, CwycFit};
use crate::trainer::policy_fit::{self, PolicyFit, Teacher};
use crate::trainer::{
    model_fit, Events, JobEnv, LearningJob, ModelFit, Slot, SpecHandle, Trainer, TrainerOptions,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub use crate::trainer::EventSink;

/// Fills in an agent spec's dimensions and action bounds from its environment and
/// validates the result.
pub fn resolve_spec(mut spec: AgentSpec) -> Result<AgentSpec, ProtoError> {
    let invalid = |m: String| ProtoError::new(ErrorCode::InvalidSpec, m);
    if spec.version != PROTOCOL_VERSION {
        return Err(ProtoError::new(
            ErrorCode::VersionMismatch,
            format!(
                "agent spec has protocol version {}, this daemon speaks {PROTOCOL_VERSION}",
                spec.version
            ),
        ));
    }
    if let Some(name) = &spec.env {
        let env = foresight_envs::make(name).map_err(|e| invalid(format!("env: {e}")))?;
        let (od, ad) = (env.obs_dim() as u32, env.act_dim() as u32);
        if spec.obs_dim == 0 {
            spec.obs_dim = od;
        }
        if spec.act_dim == 0 {
            spec.act_dim = ad;
        }
        if spec.obs_dim != od || spec.act_dim != ad {
            return Err(invalid(format!(
                "env {name} has obs_dim {od} and act_dim {ad}, the spec says {} and {}",
                spec.obs_dim, spec.act_dim
            )));
        }
        if spec.action_low.is_empty() {
            spec.action_low = env.action_space().low.clone();
        }
        if spec.action_high.is_empty() {
            spec.action_high = env.action_space().high.clone();
        }
        if let Some(c) = &spec.cwyc {
            if env.task_spaces().is_empty() {
                return Err(invalid(format!(
                    "cwyc: env {name} has no task spaces; a CWYC agent needs an environment \
                     that declares them (e.g. warehouse)"
                )));
            }
            crate::cwyc_serve::parse_config(c)?;
        }
        if matches!(spec.model, ModelSpec::GroundTruth) && !env.observation_is_state() {
            return Err(invalid(format!(
                "env {name}: its observation is not the full state, so it cannot serve as a \
                 ground-truth model; use model = {{ ensemble = {{}} }}"
            )));
        }
    }
    validate::spec(&spec)?;
    Ok(spec)
}

/// Builds the rollout model a resolved spec asks for. For an ensemble spec this is an
/// untrained ensemble (version 0); [`Agent::open`] loads the last checkpoint instead.
pub fn build_model(spec: &AgentSpec) -> Result<Arc<dyn RolloutModel>, ProtoError> {
    let invalid = |m: String| ProtoError::new(ErrorCode::InvalidSpec, m);
    match &spec.model {
        ModelSpec::GroundTruth => {
            let name = spec.env.as_deref().unwrap_or_default();
            let env = foresight_envs::make(name).map_err(|e| invalid(e.to_string()))?;
            let model = GroundTruthModel::new(env)
                .map_err(|e| invalid(e.to_string()))?
                .with_particles(spec.planner.ground_truth_particles as usize);
            Ok(Arc::new(model))
        }
        ModelSpec::Ensemble(e) => {
            let ens = Ensemble::new(e, spec.obs_dim as usize, spec.act_dim as usize, spec.seed)
                .map_err(|e| invalid(format!("ensemble: {e}")))?;
            Ok(ensemble_model(Arc::new(ens), spec))
        }
    }
}

/// Wraps an ensemble snapshot as the rollout model of `spec`. The PETSUS mean path (which
/// costs `members` extra rows per candidate and step) runs only when the cost uses the
/// uncertainties (a non-zero aleatoric or epistemic weight); otherwise the reply's
/// `aleatoric` and `epistemic` are 0.
pub fn ensemble_model(ensemble: Arc<Ensemble>, spec: &AgentSpec) -> Arc<dyn RolloutModel> {
    let ModelSpec::Ensemble(e) = &spec.model else {
        unreachable!("ensemble_model needs an ensemble spec")
    };
    let uncertainty = spec.cost.aleatoric_weight != 0.0 || spec.cost.epistemic_weight != 0.0;
    Arc::new(EnsembleModel::new(ensemble, e).with_uncertainty(uncertainty))
}

/// Deterministic per-step seed: the same agent seed, episode and step give the same
/// planner randomness whatever the thread timing.
pub fn step_seed(agent_seed: u64, episode: u64, step: u32) -> u64 {
    // SplitMix64 finaliser over the combined words.
    let mut z = agent_seed
        ^ episode.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (step as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The rollout model served now. Rebuilt (with the current spec) when the model fit
/// publishes and when the cost changes; the lock makes each rebuild read the newest model
/// and spec, so the last rebuild wins with both.
struct Served {
    model: ArcSwap<Arc<dyn RolloutModel>>,
    lock: Mutex<()>,
}

impl Served {
    fn new(model: Arc<dyn RolloutModel>) -> Self {
        Self {
            model: ArcSwap::from_pointee(model),
            lock: Mutex::new(()),
        }
    }

    fn version(&self) -> u64 {
        self.model.load().version()
    }

    fn serve(&self, build: impl FnOnce() -> Arc<dyn RolloutModel>) {
        let _g = self.lock.lock().expect("serve lock");
        self.model.store(Arc::new(build()));
    }
}

struct Stats {
    latency_us: Histogram<u64>,
    acts: u64,
    iterations: u64,
    last_error: Option<String>,
}

/// One hosted agent.
///
/// **Learned ensembles.** An ensemble agent starts with the last good checkpoint in its
/// directory, or with an untrained ensemble at model version 0. Until the first training
/// job has published a model, the agent **plans on the untrained ensemble** (randomly
/// initialised weights, identity normaliser): its predictions carry no information, so
/// the actions are in effect arbitrary — the random exploration PETS starts from — but
/// each query costs what a planned query costs, so a simulator client cannot race through
/// its first episodes before the first model exists (answering instant random actions
/// did exactly that: with nothing to slow them, several episodes of random data went by
/// while the first job ran). The training worker ([`crate::trainer`]) runs on its own
/// threads once [`Agent::start_training`] is called.
pub struct Agent {
    spec: SpecHandle,
    planner: Arc<ArcSwap<Planner>>,
    served: Arc<Served>,
    /// The learned ensemble the model fit publishes into (ensemble agents).
    ensemble: Option<Arc<Slot<Ensemble>>>,
    trainer: Option<Trainer>,
    /// The policy side (agents with a `policy` section).
    apex: Option<Arc<Apex>>,
    /// The CWYC side (agents with a `cwyc` section).
    cwyc: Option<Arc<CwycServed>>,
    episodes: Episodes,
    workspaces: WorkspacePool,
    /// Priced FLOPs of one planning step of the current spec (`f64` bits).
    step_flops: std::sync::atomic::AtomicU64,
    store: Arc<SharedStore>,
    stats: Mutex<Stats>,
    dir: PathBuf,
    started: Instant,
    events: Events,
}

/// Where an agent is hosted: the daemon's settings an agent needs beyond its spec.
#[derive(Clone)]
pub struct Hosting {
    /// How the replay log is `fsync`ed (the daemon's `[store]`).
    pub store: StoreConfig,
    /// Live episodes of this agent (`limits.max_live_episodes`).
    pub max_live_episodes: u32,
    /// The daemon-wide cap on live episodes (`limits.max_live_episodes_total`).
    pub episode_cap: Arc<EpisodeCap>,
}

impl Default for Hosting {
    /// The defaults of [`crate::resources::Limits`], for an agent hosted alone.
    fn default() -> Self {
        let limits = crate::resources::Limits::default();
        Self {
            store: StoreConfig::default(),
            max_live_episodes: limits.max_live_episodes,
            episode_cap: EpisodeCap::new(limits.max_live_episodes_total),
        }
    }
}

/// Name of the persisted spec inside an agent's directory.
pub const SPEC_FILE: &str = "spec.json";

impl Agent {
    /// Opens an agent from a resolved spec, with its data in `dir` (created if needed; the
    /// spec is persisted there): the replay log (a torn or corrupt tail is cut and
    /// quarantined) and, for an ensemble, the last good checkpoint (a corrupt one is
    /// quarantined). Returns what the replay store recovered; every problem found is also
    /// queued as an event, sent once [`Agent::set_event_sink`] is called. `hosting` holds
    /// the daemon's settings (how the log is `fsync`ed, the caps on live episodes).
    pub fn open(
        spec: AgentSpec,
        dir: &Path,
        hosting: Hosting,
    ) -> Result<(Self, Recovery), ProtoError> {
        let store_config = hosting.store;
        let spec = resolve_spec(spec)?;
        let planner = Planner::new(&spec)
            .map_err(|e| ProtoError::new(ErrorCode::InvalidSpec, e.to_string()))?;
        let storage = |e: std::io::Error| {
            ProtoError::new(
                ErrorCode::Storage,
                format!("agent {}: data directory {}: {e}", spec.name, dir.display()),
            )
        };
        let (store, recovery) =
            ReplayStore::open(dir, spec.training.max_transitions).map_err(storage)?;
        let mut startup = Vec::new();
        if let Some(problem) = &recovery.problem {
            startup.push((
                EventKind::StoreRecovered,
                format!(
                    "replay log repaired: {problem}; kept {} records, cut {} bytes{}",
                    recovery.records,
                    recovery.truncated_bytes,
                    recovery
                        .quarantined
                        .as_ref()
                        .map(|q| format!(", saved to {}", q.display()))
                        .unwrap_or_default()
                ),
            ));
        }
        let stored = store.len();
        let store = Arc::new(SharedStore::new(store, store_config));
        let spec_handle: SpecHandle = Arc::new(ArcSwap::from_pointee(spec.clone()));
        let (served, ensemble) = match &spec.model {
            ModelSpec::GroundTruth => (Arc::new(Served::new(build_model(&spec)?)), None),
            ModelSpec::Ensemble(e) => {
                let (ens, events) = model_fit::open_ensemble(&spec, e, dir).map_err(|e| {
                    ProtoError::new(ErrorCode::InvalidSpec, format!("ensemble: {e}"))
                })?;
                startup.extend(events);
                let version = ens.version();
                let ens = Arc::new(ens);
                let served = Arc::new(Served::new(ensemble_model(ens.clone(), &spec)));
                let slot = Slot::new(ens, version).on_publish({
                    let (served, spec) = (served.clone(), spec_handle.clone());
                    move |ens| served.serve(|| ensemble_model(ens.clone(), &spec.load()))
                });
                (served, Some(Arc::new(slot)))
            }
        };
        write_spec(dir, &spec).map_err(storage)?;
        let last_error = startup.last().map(|(_, m)| m.clone());
        let events = Events::new(spec.name.clone(), {
            let served = served.clone();
            move || served.version()
        });
        let planner = Arc::new(ArcSwap::from_pointee(planner));
        let mut jobs: Vec<Box<dyn LearningJob>> = Vec::new();
        if let Some(slot) = &ensemble {
            jobs.push(Box::new(ModelFit::new(slot.clone(), dir, stored)));
        }
        let apex = match &spec.policy {
            None => None,
            Some(_) => {
                let (apex, job, problems) =
                    open_apex(&spec, dir, &spec_handle, &served, &planner).map_err(storage)?;
                startup.extend(problems);
                jobs.push(job);
                Some(apex)
            }
        };
        let cwyc = match &spec.cwyc {
            None => None,
            Some(c) => {
                let (served, job, problems) =
                    open_cwyc(&spec, c, dir, hosting.max_live_episodes as usize)?;
                startup.extend(problems);
                jobs.push(job);
                Some(served)
            }
        };
        let trainer = (!jobs.is_empty()).then(|| {
            let env = JobEnv {
                agent: spec.name.clone(),
                spec: spec_handle.clone(),
                transitions: store.clone(),
                events: events.clone(),
            };
            Trainer::new(env, jobs)
        });
        let agent = Self {
            spec: spec_handle,
            planner,
            served,
            ensemble,
            trainer,
            apex,
            cwyc,
            episodes: Episodes::new(hosting.max_live_episodes, hosting.episode_cap),
            workspaces: WorkspacePool::default(),
            step_flops: std::sync::atomic::AtomicU64::new(SpecCost::of(&spec).step_flops.to_bits()),
            store,
            stats: Mutex::new(Stats {
                latency_us: Histogram::new_with_bounds(1, 600_000_000, 3).expect("bounds"),
                acts: 0,
                iterations: 0,
                last_error,
            }),
            dir: dir.to_path_buf(),
            started: Instant::now(),
            events,
        };
        for (kind, msg) in startup {
            tracing::error!(agent = %agent.name(), "{msg}");
            agent.emit(kind, msg);
        }
        Ok((agent, recovery))
    }

    /// Starts the training worker (ensemble agents and agents with a policy; a no-op
    /// otherwise).
    pub fn start_training(&self, opts: TrainerOptions) {
        if let Some(t) = &self.trainer {
            t.start(self.spec.load().training.threads as usize, opts);
        }
    }

    /// The trainer running the agent's learning jobs (ensemble agents).
    pub fn trainer(&self) -> Option<&Trainer> {
        self.trainer.as_ref()
    }

    /// Sets where events go from now on and returns the events queued until now (the
    /// startup problems), for the caller to deliver.
    pub fn set_event_sink(&self, sink: EventSink) -> Vec<Event> {
        self.events.set_sink(sink)
    }

    /// Publishes an event (numbered per agent) or queues it until a sink is set.
    pub fn emit(&self, kind: EventKind, message: String) {
        self.events.emit(kind, message)
    }

    /// The current effective spec.
    pub fn spec(&self) -> Arc<AgentSpec> {
        self.spec.load_full()
    }

    /// The agent's name.
    pub fn name(&self) -> String {
        self.spec.load().name.clone()
    }

    /// FLOPs of one planning step of the current spec, as priced by
    /// [`SpecCost::of`] (the service plans steps over `limits.heavy_step_flops` on its
    /// low-priority pool).
    pub fn step_flops(&self) -> f64 {
        f64::from_bits(self.step_flops.load(std::sync::atomic::Ordering::Relaxed))
    }

    /// The version of the model served now.
    pub fn model_version(&self) -> u64 {
        self.served.version()
    }

    /// Answers an `act` query. `received` is when the query arrived (the deadline and the
    /// latency statistics count from it).
    pub fn act(&self, req: &ActRequest, received: Instant) -> Result<ActReply, ProtoError> {
        let spec = self.spec.load_full();
        validate::act_request(req, spec.obs_dim as usize)?;
        if let Some(c) = &self.cwyc {
            let started = Instant::now();
            let mut action = vec![0.0; spec.act_dim as usize];
            let info = c.act(
                req,
                step_seed(spec.seed, req.episode, req.step),
                &mut action,
            )?;
            let reply = ActReply {
                version: PROTOCOL_VERSION,
                episode: req.episode,
                step: req.step,
                action,
                controller: Controller::Cwyc,
                model_version: 0,
                planning_us: started.elapsed().as_micros() as u64,
                iterations: 0,
                predicted_cost: 0.0,
                aleatoric: 0.0,
                epistemic: 0.0,
                policy_version: 0,
                cwyc: Some(info),
            };
            if reply.cwyc.as_ref().is_some_and(|i| i.reached) {
                // The trial may be complete already: the trainer may learn from it.
                if let Some(t) = &self.trainer {
                    t.poke();
                }
            }
            self.record_act(received, 0);
            return Ok(reply);
        }
        if let Some(reply) = self.act_by_policy(&spec, req, received)? {
            return Ok(reply);
        }
        let model = self.served.model.load_full();
        let planner = self.planner.load_full();
        let idle = Duration::from_secs(spec.planner.episode_idle_s as u64);
        let mut memory = self.episodes.take(req.episode, req.step, idle);
        let input = PlanInput {
            observation: &req.observation,
            goal: req.goal.as_ref().map(|g| g.values.as_slice()),
            deadline: req
                .deadline_us
                .map(|us| received + Duration::from_micros(us)),
            seed: step_seed(spec.seed, req.episode, req.step),
        };
        // Policy reflex: a deadline the planner cannot meet is answered by the policy.
        if let (Some(apex), Some(p), Some(deadline)) = (&self.apex, &spec.policy, input.deadline) {
            if !planner.can_meet(deadline, &memory) {
                self.episodes.put(req.episode, req.step, memory);
                let reply = apex.answer(p, req, Controller::PolicyReflex, model.version())?;
                self.record_act(received, 0);
                return Ok(reply);
            }
        }
        let started = Instant::now();
        let out = self
            .workspaces
            .with(&mut memory, |m| {
                self.plan_step(&spec, &planner, model.as_ref().as_ref(), &input, m)
            })
            .map_err(|e| ProtoError::new(ErrorCode::Internal, e.to_string()));
        let planning_us = started.elapsed().as_micros() as u64;
        self.episodes.put(req.episode, req.step, memory);
        let out = out?;
        if let (Some(apex), Some(p)) = (&self.apex, &spec.policy) {
            if out.iterations == 0 && input.deadline.is_some() {
                // Not one iteration fitted the deadline: the policy's action, not a guess.
                let reply = apex.answer(p, req, Controller::PolicyReflex, model.version())?;
                self.record_act(received, 0);
                return Ok(reply);
            }
            apex.label(req, apex.input(p, req)?, Some(out.action.clone()));
            if let Some(t) = &self.trainer {
                t.poke();
            }
        }
        let reply = ActReply {
            version: PROTOCOL_VERSION,
            episode: req.episode,
            step: req.step,
            action: out.action,
            controller: Controller::Planner,
            model_version: model.version(),
            planning_us,
            iterations: out.iterations,
            predicted_cost: out.predicted_cost,
            aleatoric: out.aleatoric,
            epistemic: out.epistemic,
            policy_version: self.apex.as_ref().map_or(0, |a| a.version()),
            cwyc: None,
        };
        self.record_act(received, out.iterations);
        Ok(reply)
    }

    /// The policy's answer when the mode (or, for `auto`, the APEX schedule) asks for it;
    /// `None` when the planner answers. States of scheduled policy episodes are queued for
    /// relabelling (DAgger variants).
    fn act_by_policy(
        &self,
        spec: &AgentSpec,
        req: &ActRequest,
        received: Instant,
    ) -> Result<Option<ActReply>, ProtoError> {
        let (apex, p) = match (&self.apex, &spec.policy) {
            (Some(a), Some(p)) => (a, p),
            _ if req.mode == ActMode::Policy => {
                return Err(ProtoError::new(
                    ErrorCode::NoPolicy,
                    format!(
                    "agent {} has no policy; give its spec a policy section or ask with mode plan",
                    spec.name
                ),
                ))
            }
            _ => return Ok(None),
        };
        let controller = match req.mode {
            ActMode::Policy => Controller::Policy,
            ActMode::Plan => return Ok(None),
            ActMode::Auto => apex.scheduled(spec, req),
        };
        if controller == Controller::Planner {
            return Ok(None);
        }
        let reply = apex.answer(p, req, Controller::Policy, self.model_version())?;
        if req.mode == ActMode::Auto && p.variant.relabels() {
            apex.label(req, apex.input(p, req)?, None);
            if let Some(t) = &self.trainer {
                t.poke();
            }
        }
        self.record_act(received, 0);
        Ok(Some(reply))
    }

    /// Answers a planning request the daemon cannot plan now (its compute pool is full) from
    /// the policy, marked as the reflex; `None` for an agent without a policy.
    pub fn reflex(
        &self,
        req: &ActRequest,
        received: Instant,
    ) -> Option<Result<ActReply, ProtoError>> {
        let spec = self.spec.load_full();
        let (apex, p) = (self.apex.as_ref()?, spec.policy.as_ref()?);
        if let Err(e) = validate::act_request(req, spec.obs_dim as usize) {
            return Some(Err(e));
        }
        let controller = if req.mode == ActMode::Policy {
            Controller::Policy
        } else {
            Controller::PolicyReflex
        };
        let r = apex.answer(p, req, controller, self.model_version());
        if r.is_ok() {
            self.record_act(received, 0);
        }
        Some(r)
    }

    /// One planning step, guided by the policy for the `gps_fixed` and `apex` variants.
    fn plan_step(
        &self,
        spec: &AgentSpec,
        planner: &Planner,
        model: &dyn RolloutModel,
        input: &PlanInput<'_>,
        memory: &mut EpisodeMemory,
    ) -> Result<PlanOutput, crate::planning::PlanError> {
        let guide = match (&self.apex, &spec.policy) {
            (Some(a), Some(p)) => a.guide(p),
            _ => None,
        };
        match &guide {
            Some((policy, kl)) => planner.plan_guided(
                model,
                input,
                memory,
                Some(&Guide {
                    prior: policy.as_ref(),
                    kl: Some(kl.clone()),
                }),
            ),
            None => planner.plan(model, input, memory),
        }
    }

    fn record_act(&self, received: Instant, iterations: u32) {
        let total = received.elapsed().as_micros() as u64;
        let mut st = self.stats.lock().expect("stats lock");
        let _ = st.latency_us.record(total.max(1));
        st.acts += 1;
        st.iterations += iterations as u64;
    }

    /// Validates and durably stores a batch of transitions (written and fsynced before
    /// this returns), then tells the training worker how many are new.
    pub fn ingest(&self, batch: &TransitionBatch) -> Result<IngestAck, ProtoError> {
        self.validate_batch(batch)?;
        let out = self.store.append(&batch.transitions);
        self.finish_ingest(out, ends(batch), self.cwyc.is_some().then_some(batch))
    }

    /// Like [`Agent::ingest`], but returns once the batch is written: `done` gets the
    /// acknowledgement after the `fsync` covering the batch has returned (with group commit,
    /// on the thread that ran that `fsync`), or the error — a failed `fsync` fails every
    /// batch it was to cover with [`ErrorCode::Storage`]. An invalid batch is answered at
    /// once. `done` must not block for long: it may hold up the rest of its group.
    pub fn ingest_then(
        self: &Arc<Self>,
        batch: &TransitionBatch,
        done: impl FnOnce(Result<IngestAck, ProtoError>) + Send + 'static,
    ) {
        if let Err(e) = self.validate_batch(batch) {
            return done(Err(e));
        }
        let agent = Arc::downgrade(self);
        let ended = ends(batch);
        let for_cwyc = self.cwyc.is_some().then(|| batch.clone());
        self.store.append_then(
            &batch.transitions,
            Box::new(move |out| match agent.upgrade() {
                Some(a) => done(a.finish_ingest(out, ended, for_cwyc.as_ref())),
                None => done(out.map(ack).map_err(storage_error)),
            }),
        );
    }

    fn validate_batch(&self, batch: &TransitionBatch) -> Result<(), ProtoError> {
        let spec = self.spec.load();
        validate::transition_batch(batch, spec.obs_dim as usize, spec.act_dim as usize)
    }

    /// After the batch is on disk: ends the episodes it ended (their planner memory is
    /// freed) and tells the trainer what is new.
    fn finish_ingest(
        &self,
        out: std::io::Result<AppendOutcome>,
        ended: Vec<u64>,
        cwyc_batch: Option<&TransitionBatch>,
    ) -> Result<IngestAck, ProtoError> {
        let out = out.map_err(|e| {
            let e = storage_error(e);
            self.stats.lock().expect("stats lock").last_error = Some(e.message.clone());
            e
        })?;
        let ended = self.episodes.end(ended);
        if let (Some(c), Some(b)) = (&self.cwyc, cwyc_batch) {
            // On disk now: the trials that acted at these steps may learn from them.
            if c.record(&b.transitions) > 0 {
                if let Some(t) = &self.trainer {
                    t.poke();
                }
            }
        }
        if let Some(t) = &self.trainer {
            t.notify_new(out.accepted as u64, ended);
        }
        Ok(ack(out))
    }

    /// `fsync` calls the replay log has made for ingests (with group commit, fewer than
    /// ingests under concurrent load).
    pub fn store_fsyncs(&self) -> u64 {
        self.store.fsyncs()
    }

    /// Transitions stored.
    pub fn stored(&self) -> u64 {
        self.store.lock().len()
    }

    /// The agent's status.
    pub fn status(&self) -> AgentStatus {
        let (transitions, episodes) = {
            let s = self.store.lock();
            (s.len(), s.episodes())
        };
        let train = self.trainer.as_ref().map(|t| t.stats()).unwrap_or_default();
        let st = self.stats.lock().expect("stats lock");
        let live = self.episodes.live() as u32;
        AgentStatus {
            version: PROTOCOL_VERSION,
            name: self.name(),
            model_version: self.served.version(),
            transitions,
            episodes,
            training: train.training,
            trainings_done: train.trainings_done,
            last_train_loss: train.last_loss,
            last_validation: train.last_validation,
            last_error: train.last_error.or_else(|| st.last_error.clone()),
            acts: st.acts,
            act_p50_us: st.latency_us.value_at_quantile(0.5),
            act_p99_us: st.latency_us.value_at_quantile(0.99),
            mean_iterations: if st.acts == 0 {
                0.0
            } else {
                st.iterations as f32 / st.acts as f32
            },
            live_episodes: live,
            episodes_finished: self.episodes.finished(),
            episodes_trained: train.episodes_trained,
            episodes_evicted: self.episodes.evicted(),
            uptime_s: self.started.elapsed().as_secs(),
            policy_version: self.apex.as_ref().map_or(0, |a| a.version()),
            policy_labels: self.apex.as_ref().map_or(0, |a| a.labels()),
            policy_acts: self.apex.as_ref().map_or(0, |a| a.policy_acts()),
            cwyc: self.cwyc.as_ref().map(|c| c.status()),
        }
    }

    /// Applies a config patch: validated, persisted with the spec, then served (a new
    /// training schedule takes effect at the worker's next look).
    pub fn reconfigure(&self, patch: &ConfigPatch) -> Result<AgentSpec, ProtoError> {
        let current = self.spec.load_full();
        let next = validate::config_patch(&current, patch)?;
        let planner = Planner::new(&next)
            .map_err(|e| ProtoError::new(ErrorCode::InvalidConfig, e.to_string()))?;
        write_spec(&self.dir, &next).map_err(|e| {
            ProtoError::new(
                ErrorCode::Storage,
                format!("could not persist the spec: {e}"),
            )
        })?;
        self.planner.store(Arc::new(planner));
        // Workspaces grown for the old shape would stay at its size.
        self.workspaces.clear();
        self.step_flops.store(
            SpecCost::of(&next).step_flops.to_bits(),
            std::sync::atomic::Ordering::Relaxed,
        );
        self.spec.store(Arc::new(next.clone()));
        if let Some(slot) = &self.ensemble {
            // The cost weights decide whether the mean path runs.
            self.served
                .serve(|| ensemble_model(slot.load(), &self.spec.load()));
        }
        if let Some(t) = &self.trainer {
            t.poke();
        }
        Ok(next)
    }

    /// Flushes the replay log (after completing every ingest in progress).
    pub fn flush(&self) -> std::io::Result<()> {
        self.store.flush()
    }

    /// Graceful stop: stops the training worker (a running job may finish within
    /// `grace`), flushes the replay log and writes a checkpoint of the served model if it
    /// has none yet. Problems are logged and returned as text.
    pub fn shutdown(&self, grace: Duration) -> Vec<String> {
        let mut problems = Vec::new();
        let name = self.name();
        if let Some(t) = &self.trainer {
            if !t.stop(grace) {
                problems.push(format!(
                    "agent {name}: a training job was still running after {grace:?}; its result is discarded"
                ));
            }
        }
        if let Err(e) = self.flush() {
            problems.push(format!("agent {name}: flushing the replay log: {e}"));
        }
        if let Some(t) = &self.trainer {
            match t.checkpoint_if_needed() {
                Ok(written) => {
                    for v in written {
                        tracing::info!(agent = %name, version = v, "checkpoint written at shutdown")
                    }
                }
                Err(e) => problems.push(format!("agent {name}: checkpoint at shutdown: {e}")),
            }
        }
        for p in &problems {
            tracing::error!("{p}");
        }
        problems
    }
}

/// An agent's policy side, its learning job and the problems found opening them.
type OpenedApex = (Arc<Apex>, Box<dyn LearningJob>, Vec<(EventKind, String)>);

/// Opens an agent's policy side: the last good policy checkpoint (or an untrained policy),
/// the label log, and the APEX job whose teacher is the agent's planner (guided by the
/// policy for the guiding variants). Returns the problems found, as events.
fn open_apex(
    spec: &AgentSpec,
    dir: &Path,
    spec_handle: &SpecHandle,
    served: &Arc<Served>,
    planner: &Arc<ArcSwap<Planner>>,
) -> std::io::Result<OpenedApex> {
    let invalid = |e: crate::policy::PolicyError| std::io::Error::other(e.to_string());
    let (loaded, problems) = policy_fit::policy_checkpoints(dir).load(|p| p.matches(spec));
    let mut events: Vec<(EventKind, String)> = problems
        .into_iter()
        .map(|m| (EventKind::StoreQuarantined, m))
        .collect();
    let policy = match loaded {
        Some(p) => p,
        None => GaussianPolicy::new(spec).map_err(invalid)?,
    };
    let version = policy.version();
    let slot = Arc::new(Slot::new(Arc::new(policy), version));
    let p = spec.policy.as_ref().expect("policy section");
    let width = (spec.obs_dim + p.goal_dim + spec.act_dim) as usize;
    let labels = LabelLog::open(&dir.join(policy_fit::LABELS_FILE), width)?;
    if labels.truncated > 0 {
        events.push((
            EventKind::StoreRecovered,
            format!(
                "policy label log repaired: cut a torn tail of {} bytes; kept {} labels",
                labels.truncated,
                labels.len()
            ),
        ));
    }
    let inbox = Arc::new(Inbox::default());
    let durable = Arc::new(std::sync::atomic::AtomicU64::new(labels.len() as u64));
    let apex = Arc::new(Apex::new(slot.clone(), inbox.clone(), durable.clone()));
    let teacher: Teacher = {
        let (served, planner, spec_h, apex) = (
            served.clone(),
            planner.clone(),
            spec_handle.clone(),
            Arc::downgrade(&apex),
        );
        Arc::new(move |obs, goal, memory, seed| {
            let spec = spec_h.load_full();
            let model = served.model.load_full();
            let planner = planner.load_full();
            let input = PlanInput {
                observation: obs,
                goal,
                deadline: None,
                seed,
            };
            let guide = match (apex.upgrade(), &spec.policy) {
                (Some(a), Some(p)) => a.guide(p),
                _ => None,
            };
            let out = match &guide {
                Some((policy, kl)) => planner.plan_guided(
                    model.as_ref().as_ref(),
                    &input,
                    memory,
                    Some(&Guide {
                        prior: policy.as_ref(),
                        kl: Some(kl.clone()),
                    }),
                ),
                None => planner.plan(model.as_ref().as_ref(), &input, memory),
            };
            out.map(|o| o.action).map_err(|e| e.to_string())
        })
    };
    let job = PolicyFit::new(
        slot,
        dir,
        labels,
        inbox,
        durable,
        teacher,
        spec.obs_dim as usize,
    );
    Ok((apex, Box::new(job), events))
}

/// An agent's CWYC side, its learning job and the problems found opening them.
type OpenedCwyc = (
    Arc<CwycServed>,
    Box<dyn LearningJob>,
    Vec<(EventKind, String)>,
);

/// Opens an agent's CWYC side: the learner of the last good checkpoint in `dir` (or a new
/// one seeded from the spec), its snapshot served, and the job that learns from finished
/// trials; at most `max_episodes` live episodes keep trials. Returns the problems found, as
/// events.
fn open_cwyc(
    spec: &AgentSpec,
    c: &CwycSpec,
    dir: &Path,
    max_episodes: usize,
) -> Result<OpenedCwyc, ProtoError> {
    let invalid = |m: String| ProtoError::new(ErrorCode::InvalidSpec, m);
    let cfg = crate::cwyc_serve::parse_config(c)?;
    let name = spec.env.as_deref().unwrap_or_default();
    let env = foresight_envs::make(name).map_err(|e| invalid(format!("env: {e}")))?;
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let mut learner =
        Learner::new(env.as_ref(), &cfg, &mut rng).map_err(|e| invalid(format!("cwyc: {e}")))?;
    let names: Vec<String> = env.task_spaces().into_iter().map(|t| t.name).collect();
    let mut mastered = vec![false; names.len()];
    let (loaded, problems) = cwyc_fit::cwyc_checkpoints(dir).load(|ck| {
        // Only a checkpoint that fits this configuration is accepted.
        let mut probe = Learner::new(env.as_ref(), &cfg, &mut ChaCha8Rng::seed_from_u64(0))
            .map_err(|e| e.to_string())?;
        probe.load_state(&ck.learner)?;
        (ck.mastered.len() == names.len())
            .then_some(())
            .ok_or_else(|| "task count differs".to_string())
    });
    let events: Vec<(EventKind, String)> = problems
        .into_iter()
        .map(|m| (EventKind::StoreQuarantined, m))
        .collect();
    if let Some(ck) = loaded {
        learner
            .load_state(&ck.learner)
            .map_err(|e| invalid(format!("cwyc checkpoint: {e}")))?;
        rng = ck.rng();
        mastered = ck.mastered;
    }
    let snap = learner.snapshot();
    let status = cwyc_fit::status(&learner, &names, &mastered, snap.version());
    let t_max = if c.trial_steps > 0 {
        c.trial_steps
    } else {
        env.max_episode_steps()
    };
    let trials = learner.trials();
    let served =
        Arc::new(CwycServed::new(snap, status, env, t_max, trials).with_max_episodes(max_episodes));
    let job = CwycFit::new(
        served.clone(),
        learner,
        rng,
        names,
        mastered,
        c.mastery,
        dir,
        c.checkpoint_every_trials,
    );
    Ok((served, Box::new(job), events))
}

fn storage_error(e: std::io::Error) -> ProtoError {
    ProtoError::new(
        ErrorCode::Storage,
        format!("could not store the batch durably: {e}"),
    )
}

/// Episodes a batch ends: those with a terminal or truncated transition.
fn ends(batch: &TransitionBatch) -> Vec<u64> {
    batch
        .transitions
        .iter()
        .filter(|t| t.terminated || t.truncated)
        .map(|t| t.episode)
        .collect()
}

fn ack(out: AppendOutcome) -> IngestAck {
    IngestAck {
        version: PROTOCOL_VERSION,
        accepted: out.accepted,
        duplicates: out.duplicates,
        stored_total: out.total,
    }
}

/// Writes `spec.json` atomically ([`write_atomic`]).
pub fn write_spec(dir: &Path, spec: &AgentSpec) -> std::io::Result<()> {
    let json = serde_json::to_vec_pretty(spec).map_err(std::io::Error::other)?;
    write_atomic(&dir.join(SPEC_FILE), &json)
}

/// Reads a persisted spec.
pub fn read_spec(dir: &Path) -> std::io::Result<AgentSpec> {
    let bytes = std::fs::read(dir.join(SPEC_FILE))?;
    serde_json::from_slice(&bytes).map_err(std::io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolve_fills_from_env_and_rejects_mismatch() {
        let s = resolve_spec(AgentSpec::for_env("p", "pendulum")).unwrap();
        assert_eq!((s.obs_dim, s.act_dim), (3, 1));
        assert_eq!(s.action_low, vec![-2.0]);
        let mut bad = AgentSpec::for_env("p", "pendulum");
        bad.obs_dim = 4;
        assert_eq!(resolve_spec(bad).unwrap_err().code, ErrorCode::InvalidSpec);
        let unknown = AgentSpec::for_env("p", "no_such_env");
        assert!(resolve_spec(unknown)
            .unwrap_err()
            .message
            .contains("no_such_env"));
    }

    #[test]
    fn ground_truth_particles_from_the_spec_reach_the_planner() {
        // On ThreeBridges' windy middle bridge, several noisy copies per candidate show the
        // wind as aleatoric spread; one copy cannot.
        let aleatoric = |particles: u32| {
            let mut s = AgentSpec::for_env("b", "three_bridges:wind=12");
            s.planner.ground_truth_particles = particles;
            s.planner.budget = 20;
            s.planner.horizon = 10;
            s.cost.aleatoric_weight = 0.3;
            let s = resolve_spec(s).unwrap();
            let model = build_model(&s).unwrap();
            let planner = Planner::new(&s).unwrap();
            let on_bridge = [-1.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
            let input = PlanInput {
                observation: &on_bridge,
                goal: None,
                deadline: None,
                seed: 3,
            };
            let out = planner
                .plan(model.as_ref(), &input, &mut Default::default())
                .unwrap();
            out.aleatoric
        };
        assert_eq!(aleatoric(1), 0.0);
        assert!(aleatoric(4) > 0.0);
        let mut bad = AgentSpec::for_env("b", "three_bridges");
        bad.planner.ground_truth_particles = 0;
        assert_eq!(resolve_spec(bad).unwrap_err().code, ErrorCode::InvalidSpec);
    }

    #[test]
    fn step_seed_separates_steps_and_episodes() {
        assert_ne!(step_seed(0, 1, 0), step_seed(0, 1, 1));
        assert_ne!(step_seed(0, 1, 0), step_seed(0, 2, 0));
        assert_eq!(step_seed(5, 1, 3), step_seed(5, 1, 3));
    }
}
