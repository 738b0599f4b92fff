//! An agent's policy side (thesis 4.2.2, Alg. 3): the served policy, the labels it learns
//! from, the APEX schedule of `auto` mode, and the policy's answers (asked for, scheduled,
//! or as the reflex for a planning request that cannot be answered in time).
//!
//! - **Serving.** The policy is a [`Slot`] snapshot like the model: a query uses the one it
//!   started with and never waits for the trainer ([`Apex::answer`]).
//! - **Labels.** Every planner answer of the agent is a label (state, goal, executed action),
//!   and in DAgger variants every state of a scheduled policy episode is queued for
//!   relabelling. The act path only pushes to an in-memory [`Inbox`]; the trainer's
//!   [`PolicyFit`](crate::trainer::policy_fit::PolicyFit) job drains it, relabels on its own
//!   threads and appends to the durable label log (a label is counted once `fsync`ed).
//! - **Schedule** (`auto`): per APEX iteration `planner_episodes` planner episodes, then one
//!   policy episode (once a trained policy is served). Episodes are numbered in the order
//!   their first step arrives.
//! - **Guidance.** For `gps_fixed` and `apex` the planner is guided by the current policy
//!   ([`Apex::guide`]): warm start, policy sample, policy-informed shift and the GPS cost.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use foresight_proto::{
    ActReply, ActRequest, AgentSpec, ApexVariant, Controller, ErrorCode, PolicySpec, ProtoError,
    PROTOCOL_VERSION,
};

use crate::planning::AuxiliaryCost;
use crate::policy::gps::PolicyKl;
use crate::policy::GaussianPolicy;
use crate::trainer::Slot;

/// Most labels waiting in the inbox; beyond it the oldest are dropped (counted).
const INBOX_CAP: usize = 200_000;

/// A label waiting for the trainer: the policy's input (observation, then the goal padded
/// to `goal_dim`) and the planner's action, or `None` for a state to relabel.
#[derive(Debug, Clone)]
pub struct Pending {
    /// Episode of the state.
    pub episode: u64,
    /// Step of the state.
    pub step: u32,
    /// `obs_dim + goal_dim` values.
    pub input: Vec<f32>,
    /// The planner's action, or `None`: relabel.
    pub action: Option<Vec<f32>>,
}

/// Labels waiting for the trainer (in memory; see the module docs).
#[derive(Debug, Default)]
pub struct Inbox {
    queue: Mutex<VecDeque<Pending>>,
    dropped: AtomicU64,
}

impl Inbox {
    /// Queues a label.
    pub fn push(&self, p: Pending) {
        let mut q = self.queue.lock().expect("inbox");
        if q.len() >= INBOX_CAP {
            q.pop_front();
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
        q.push_back(p);
    }

    /// Takes everything queued.
    pub fn drain(&self) -> Vec<Pending> {
        self.queue.lock().expect("inbox").drain(..).collect()
    }

    /// Labels queued.
    pub fn len(&self) -> usize {
        self.queue.lock().expect("inbox").len()
    }

    /// Whether nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

struct EpisodeInfo {
    controller: Controller,
    last_used: Instant,
}

/// Episodes whose controller the `auto` schedule remembers (the least recently used beyond
/// it is forgotten).
const SCHEDULED_EPISODES: usize = 16_384;

/// An agent's policy side (see the module docs).
pub struct Apex {
    slot: Arc<Slot<GaussianPolicy>>,
    inbox: Arc<Inbox>,
    /// Durably stored labels (set by the trainer's job).
    labels: Arc<AtomicU64>,
    episodes: Mutex<HashMap<u64, EpisodeInfo>>,
    started_episodes: AtomicU64,
    policy_acts: AtomicU64,
}

impl Apex {
    /// The policy side serving `slot`, with `inbox` and the durable label count shared with
    /// the trainer's job.
    pub fn new(slot: Arc<Slot<GaussianPolicy>>, inbox: Arc<Inbox>, labels: Arc<AtomicU64>) -> Self {
        Self {
            slot,
            inbox,
            labels,
            episodes: Mutex::new(HashMap::new()),
            started_episodes: AtomicU64::new(0),
            policy_acts: AtomicU64::new(0),
        }
    }

    /// The policy served now.
    pub fn policy(&self) -> Arc<GaussianPolicy> {
        self.slot.load()
    }

    /// Its version (0 = untrained).
    pub fn version(&self) -> u64 {
        self.slot.version()
    }

    /// Durably stored labels.
    pub fn labels(&self) -> u64 {
        self.labels.load(Ordering::Acquire)
    }

    /// Acts answered by the policy.
    pub fn policy_acts(&self) -> u64 {
        self.policy_acts.load(Ordering::Relaxed)
    }

    /// The policy's input for a query: the observation, then the goal (checked against
    /// `goal_dim`: a goal-conditioned policy needs one of exactly that size).
    pub fn input(&self, spec: &PolicySpec, req: &ActRequest) -> Result<Vec<f32>, ProtoError> {
        let gd = spec.goal_dim as usize;
        let mut x = req.observation.clone();
        if gd > 0 {
            let got = req.goal.as_ref().map_or(0, |g| g.values.len());
            if got != gd {
                return Err(ProtoError::new(
                    ErrorCode::WrongLength,
                    format!("the agent's policy is goal-conditioned: the goal must have {gd} values, it has {got}"),
                ));
            }
            x.extend_from_slice(&req.goal.as_ref().expect("checked").values);
        }
        Ok(x)
    }

    /// Answers `req` from the policy with `controller` (policy, or the reflex), the model
    /// version served being `model_version`. Counts the answer.
    pub fn answer(
        &self,
        spec: &PolicySpec,
        req: &ActRequest,
        controller: Controller,
        model_version: u64,
    ) -> Result<ActReply, ProtoError> {
        let x = self.input(spec, req)?;
        let (policy, version) = self.slot.snapshot();
        let started = Instant::now();
        let (obs, goal) = x.split_at(policy.obs_dim());
        let action = policy.act(obs, Some(goal));
        let us = started.elapsed().as_micros() as u64;
        self.policy_acts.fetch_add(1, Ordering::Relaxed);
        Ok(ActReply {
            version: PROTOCOL_VERSION,
            episode: req.episode,
            step: req.step,
            action,
            controller,
            model_version,
            planning_us: us,
            iterations: 0,
            predicted_cost: 0.0,
            aleatoric: 0.0,
            epistemic: 0.0,
            policy_version: version,
            cwyc: None,
        })
    }

    /// Which controller the APEX schedule gives this step of an `auto` episode. An
    /// episode's controller is decided at its first step seen; a policy episode comes once
    /// a trained policy is served.
    pub fn scheduled(&self, spec: &AgentSpec, req: &ActRequest) -> Controller {
        let Some(p) = &spec.policy else {
            return Controller::Planner;
        };
        let idle = Duration::from_secs(spec.planner.episode_idle_s as u64);
        let now = Instant::now();
        let mut map = self.episodes.lock().expect("apex episodes");
        map.retain(|_, e| now.duration_since(e.last_used) <= idle);
        // Invented episode ids must not grow the schedule without bound: beyond the cap the
        // least recently used entry goes (its episode is then scheduled afresh).
        if map.len() >= SCHEDULED_EPISODES && !map.contains_key(&req.episode) {
            if let Some(&old) = map.iter().min_by_key(|(_, e)| e.last_used).map(|(k, _)| k) {
                map.remove(&old);
            }
        }
        let trained = self.version() > 0;
        let e = map.entry(req.episode).or_insert_with(|| {
            let k = self.started_episodes.fetch_add(1, Ordering::Relaxed);
            let n = p.planner_episodes as u64;
            EpisodeInfo {
                controller: if trained && k % (n + 1) == n {
                    Controller::Policy
                } else {
                    Controller::Planner
                },
                last_used: now,
            }
        });
        e.last_used = now;
        e.controller
    }

    /// Queues a label: a planner answer (`action`) or a state to relabel (`None`).
    pub fn label(&self, req: &ActRequest, input: Vec<f32>, action: Option<Vec<f32>>) {
        self.inbox.push(Pending {
            episode: req.episode,
            step: req.step,
            input,
            action,
        });
    }

    /// What guides the planner for `variant`: the policy snapshot (warm start) and the GPS
    /// cost; `None` for the BC variants.
    pub fn guide(
        &self,
        spec: &PolicySpec,
    ) -> Option<(Arc<GaussianPolicy>, Arc<dyn AuxiliaryCost>)> {
        let policy = self.policy();
        let kl = gps_cost(spec, &policy)?;
        Some((policy, kl))
    }
}

/// The GPS cost of `policy` for the spec's variant: fixed λ for `gps_fixed`, adaptive for
/// `apex`, `None` for the BC variants (they do not guide the planner).
pub fn gps_cost(spec: &PolicySpec, policy: &Arc<GaussianPolicy>) -> Option<Arc<dyn AuxiliaryCost>> {
    match spec.variant {
        ApexVariant::Bc | ApexVariant::BcDagger => None,
        ApexVariant::GpsFixed => Some(Arc::new(PolicyKl::fixed(policy.clone(), spec.fixed_lambda))),
        ApexVariant::Apex => Some(Arc::new(PolicyKl::adaptive(
            policy.clone(),
            spec.guidance_scale,
        ))),
    }
}
