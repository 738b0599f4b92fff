//! Agents: one hosted controller each.
//!
//! An [`Agent`] owns its resolved spec, the rollout model it plans on (swapped atomically
//! when the trainer publishes a new one: a query keeps the snapshot it started with), its
//! [`Planner`], planner memory per live episode, its replay store and its statistics. It
//! knows nothing of Zenoh: the service layer decodes messages and calls [`Agent::act`],
//! [`Agent::ingest`], [`Agent::status`] and [`Agent::reconfigure`].

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use arc_swap::ArcSwap;
use foresight_proto::{
    validate, ActReply, ActRequest, AgentSpec, AgentStatus, ConfigPatch, Controller, ErrorCode,
    IngestAck, ModelSpec, ProtoError, TransitionBatch, PROTOCOL_VERSION,
};
use hdrhistogram::Histogram;

use crate::planning::{EpisodeMemory, GroundTruthModel, PlanInput, Planner, RolloutModel};
use crate::store::{Recovery, ReplayStore};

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

/// Builds the rollout model a resolved spec asks for.
pub fn build_model(spec: &AgentSpec) -> Result<Arc<dyn RolloutModel>, ProtoError> {
    let invalid = |m: String| ProtoError::new(ErrorCode::InvalidSpec, m);
    match &spec.model {
        ModelSpec::GroundTruth => {
            let name = spec.env.as_deref().unwrap_or_default();
            let env = foresight_envs::make(name).map_err(|e| invalid(e.to_string()))?;
            let model = GroundTruthModel::new(env).map_err(|e| invalid(e.to_string()))?;
            Ok(Arc::new(model))
        }
        ModelSpec::Ensemble(_) => Err(invalid(
            "learned ensemble models are not served by this build yet".to_string(),
        )),
    }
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

struct LiveEpisode {
    memory: EpisodeMemory,
    last_step: u32,
    last_used: Instant,
}

struct Stats {
    latency_us: Histogram<u64>,
    acts: u64,
    iterations: u64,
    last_error: Option<String>,
}

/// One hosted agent.
pub struct Agent {
    spec: ArcSwap<AgentSpec>,
    planner: ArcSwap<Planner>,
    model: ArcSwap<Arc<dyn RolloutModel>>,
    episodes: Mutex<HashMap<u64, LiveEpisode>>,
    store: Mutex<ReplayStore>,
    stats: Mutex<Stats>,
    dir: PathBuf,
    started: Instant,
}

/// Name of the persisted spec inside an agent's directory.
pub const SPEC_FILE: &str = "spec.json";

impl Agent {
    /// Opens an agent from a resolved spec, with its data in `dir` (created if needed; the
    /// spec is persisted there). Returns what the replay store recovered.
    pub fn open(spec: AgentSpec, dir: &Path) -> Result<(Self, Recovery), ProtoError> {
        let spec = resolve_spec(spec)?;
        let model = build_model(&spec)?;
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
        write_spec(dir, &spec).map_err(storage)?;
        let agent = Self {
            spec: ArcSwap::from_pointee(spec),
            planner: ArcSwap::from_pointee(planner),
            model: ArcSwap::from_pointee(model),
            episodes: Mutex::new(HashMap::new()),
            store: Mutex::new(store),
            stats: Mutex::new(Stats {
                latency_us: Histogram::new_with_bounds(1, 600_000_000, 3).expect("bounds"),
                acts: 0,
                iterations: 0,
                last_error: None,
            }),
            dir: dir.to_path_buf(),
            started: Instant::now(),
        };
        Ok((agent, recovery))
    }

    /// The current effective spec.
    pub fn spec(&self) -> Arc<AgentSpec> {
        self.spec.load_full()
    }

    /// The agent's name.
    pub fn name(&self) -> String {
        self.spec.load().name.clone()
    }

    /// Answers an `act` query. `received` is when the query arrived (the deadline and the
    /// latency statistics count from it).
    pub fn act(&self, req: &ActRequest, received: Instant) -> Result<ActReply, ProtoError> {
        let spec = self.spec.load_full();
        validate::act_request(req, spec.obs_dim as usize)?;
        let model = self.model.load_full();
        let planner = self.planner.load_full();
        let mut live = self.take_episode(req.episode, req.step);
        let input = PlanInput {
            observation: &req.observation,
            goal: req.goal.as_ref().map(|g| g.values.as_slice()),
            deadline: req
                .deadline_us
                .map(|us| received + Duration::from_micros(us)),
            seed: step_seed(spec.seed, req.episode, req.step),
        };
        let started = Instant::now();
        let out = planner
            .plan(model.as_ref().as_ref(), &input, &mut live.memory)
            .map_err(|e| ProtoError::new(ErrorCode::Internal, e.to_string()));
        let planning_us = started.elapsed().as_micros() as u64;
        live.last_step = req.step;
        live.last_used = Instant::now();
        self.episodes
            .lock()
            .expect("episodes lock")
            .insert(req.episode, live);
        let out = out?;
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
        };
        let mut st = self.stats.lock().expect("stats lock");
        let total = received.elapsed().as_micros() as u64;
        let _ = st.latency_us.record(total.max(1));
        st.acts += 1;
        st.iterations += out.iterations as u64;
        Ok(reply)
    }

    /// Takes the planner memory of an episode out of the map (a new one for step 0 or an
    /// unknown episode), evicting episodes idle for longer than the spec allows.
    fn take_episode(&self, episode: u64, step: u32) -> LiveEpisode {
        let idle = Duration::from_secs(self.spec.load().planner.episode_idle_s as u64);
        let mut map = self.episodes.lock().expect("episodes lock");
        let now = Instant::now();
        map.retain(|_, e| now.duration_since(e.last_used) <= idle);
        match map.remove(&episode) {
            Some(e) if step > e.last_step => e,
            _ => LiveEpisode {
                memory: EpisodeMemory::default(),
                last_step: 0,
                last_used: now,
            },
        }
    }

    /// Validates and durably stores a batch of transitions.
    pub fn ingest(&self, batch: &TransitionBatch) -> Result<IngestAck, ProtoError> {
        let spec = self.spec.load();
        validate::transition_batch(batch, spec.obs_dim as usize, spec.act_dim as usize)?;
        let mut store = self.store.lock().expect("store lock");
        let out = store.append(&batch.transitions).map_err(|e| {
            let msg = format!("could not store the batch durably: {e}");
            self.stats.lock().expect("stats lock").last_error = Some(msg.clone());
            ProtoError::new(ErrorCode::Storage, msg)
        })?;
        Ok(IngestAck {
            version: PROTOCOL_VERSION,
            accepted: out.accepted,
            duplicates: out.duplicates,
            stored_total: out.total,
        })
    }

    /// The agent's status.
    pub fn status(&self) -> AgentStatus {
        let (transitions, episodes) = {
            let s = self.store.lock().expect("store lock");
            (s.len(), s.episodes())
        };
        let st = self.stats.lock().expect("stats lock");
        let live = self.episodes.lock().expect("episodes lock").len() as u32;
        AgentStatus {
            version: PROTOCOL_VERSION,
            name: self.name(),
            model_version: self.model.load().version(),
            transitions,
            episodes,
            training: false,
            trainings_done: 0,
            last_train_loss: None,
            last_validation: None,
            last_error: st.last_error.clone(),
            acts: st.acts,
            act_p50_us: st.latency_us.value_at_quantile(0.5),
            act_p99_us: st.latency_us.value_at_quantile(0.99),
            mean_iterations: if st.acts == 0 {
                0.0
            } else {
                st.iterations as f32 / st.acts as f32
            },
            live_episodes: live,
            uptime_s: self.started.elapsed().as_secs(),
        }
    }

    /// Applies a config patch: validated, persisted with the spec, then served.
    pub fn reconfigure(&self, patch: &ConfigPatch) -> Result<AgentSpec, ProtoError> {
        let current = self.spec.load_full();
        let next = validate::config_patch(&current, patch)?;
        let planner = Planner::new(&next)
            .map_err(|e| ProtoError::new(ErrorCode::InvalidConfig, e.to_string()))?;
        write_spec(&self.dir, &next).map_err(|e| {
            ProtoError::new(ErrorCode::Storage, format!("could not persist the spec: {e}"))
        })?;
        self.planner.store(Arc::new(planner));
        self.spec.store(Arc::new(next.clone()));
        Ok(next)
    }

    /// Flushes the replay log.
    pub fn flush(&self) -> std::io::Result<()> {
        self.store.lock().expect("store lock").sync()
    }
}

/// Writes `spec.json` atomically (temp file, fsync, rename, fsync of the directory).
pub fn write_spec(dir: &Path, spec: &AgentSpec) -> std::io::Result<()> {
    let json = serde_json::to_vec_pretty(spec).map_err(std::io::Error::other)?;
    write_atomic(&dir.join(SPEC_FILE), &json)
}

/// Writes a file atomically: temp file in the same directory, fsync, rename, fsync dir.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let tmp = path.with_extension("tmp");
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    std::fs::File::open(dir)?.sync_all()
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
        assert!(resolve_spec(unknown).unwrap_err().message.contains("no_such_env"));
    }

    #[test]
    fn step_seed_separates_steps_and_episodes() {
        assert_ne!(step_seed(0, 1, 0), step_seed(0, 1, 1));
        assert_ne!(step_seed(0, 1, 0), step_seed(0, 2, 0));
        assert_eq!(step_seed(5, 1, 3), step_seed(5, 1, 3));
    }
}
