//! The dynamics-model fit: the learning job of an ensemble agent.
//!
//! A run copies the retained transitions out of the replay store (its lock is held only
//! for the copy), clones the served ensemble (warm start: training continues from the
//! current weights; the served snapshot is never touched), fits the clone on the trainer's
//! pool, and publishes it as the next version: checkpoint under `model/` first, then the
//! swap of the [`Slot`]. Due every `every_transitions` new transitions, every
//! `every_episodes` ended episodes and/or every `every_seconds` while new data exists
//! ([`foresight_proto::TrainingSpec`]), and at once after a restart that found data but no
//! trained model.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use foresight_proto::{AgentSpec, EnsembleSpec, EventKind, ModelSpec};

use super::job::{Due, JobClock, JobContext, JobReport, LearningJob, Publication, TrainError};
use super::slot::{Checkpointed, Publisher, Slot};
use crate::model::checkpoint::{CheckpointDir, EnsembleFormat};
use crate::model::{Ensemble, ModelError, TrainConfig, Transitions};
use crate::store::SharedStore;

/// Sub-directory of an agent's directory holding its model checkpoints.
pub const MODEL_DIR: &str = "model";
/// Fewest stored transitions that make a restart with an untrained model train at once.
pub const MIN_TRANSITIONS: u64 = 10;

/// The model checkpoints of an agent whose data lives in `agent_dir`.
pub fn model_checkpoints(agent_dir: &Path) -> CheckpointDir<EnsembleFormat> {
    CheckpointDir::new(agent_dir.join(MODEL_DIR), EnsembleFormat)
}

/// Loads the newest good checkpoint under `model_dir` (see
/// [`CheckpointDir`]), checking that it matches
/// the agent's dimensions and architecture. Returns the problems found as events.
pub fn load_checkpoint(
    model_dir: &Path,
    spec: &AgentSpec,
    ens: &EnsembleSpec,
) -> (Option<Ensemble>, Vec<(EventKind, String)>) {
    let (model, problems) =
        CheckpointDir::new(model_dir, EnsembleFormat).load(|m| check_matches(m, spec, ens));
    let events = problems
        .into_iter()
        .map(|m| (EventKind::StoreQuarantined, m))
        .collect();
    (model, events)
}

/// The last good checkpoint of an agent whose data lives in `agent_dir`, or an untrained
/// ensemble (version 0). Returns the problems found, as events to publish.
pub fn open_ensemble(
    spec: &AgentSpec,
    ens: &EnsembleSpec,
    agent_dir: &Path,
) -> Result<(Ensemble, Vec<(EventKind, String)>), ModelError> {
    let (loaded, events) = load_checkpoint(&agent_dir.join(MODEL_DIR), spec, ens);
    let ensemble = match loaded {
        Some(e) => e,
        None => Ensemble::new(ens, spec.obs_dim as usize, spec.act_dim as usize, spec.seed)?,
    };
    Ok((ensemble, events))
}

fn check_matches(m: &Ensemble, spec: &AgentSpec, ens: &EnsembleSpec) -> Result<(), String> {
    let same_arch = m.spec().members == ens.members
        && m.spec().hidden_layers == ens.hidden_layers
        && m.spec().hidden_width == ens.hidden_width
        && m.spec().activation == ens.activation
        && m.spec().predict_reward == ens.predict_reward;
    if m.obs_dim() != spec.obs_dim as usize || m.act_dim() != spec.act_dim as usize || !same_arch {
        return Err("it does not match the agent's dimensions or architecture".into());
    }
    Ok(())
}

/// The dynamics-model fit job (see the module docs).
pub struct ModelFit {
    publisher: Arc<Publisher<EnsembleFormat>>,
    /// Run as soon as any data exists (after recovery with an untrained model).
    force: bool,
}

impl ModelFit {
    /// The job publishing into `slot` (which serves the last good checkpoint of
    /// `agent_dir`, or version 0), for a store holding `stored` transitions.
    pub fn new(slot: Arc<Slot<Ensemble>>, agent_dir: &Path, stored: u64) -> Self {
        let version = slot.version();
        Self {
            publisher: Arc::new(Publisher::new(slot, model_checkpoints(agent_dir), version)),
            // Data but no trained model (a crash before the first checkpoint): train as
            // soon as the worker starts.
            force: version == 0 && stored >= MIN_TRANSITIONS,
        }
    }
}

impl LearningJob for ModelFit {
    fn name(&self) -> &'static str {
        "model fit"
    }

    fn due(&self, ctx: &JobContext, clock: &JobClock) -> Due {
        let spec = ctx.spec.load();
        let t = &spec.training;
        if !matches!(spec.model, ModelSpec::Ensemble(_)) {
            return Due::Later(None);
        }
        let by_count = t.every_transitions > 0 && clock.pending >= t.every_transitions as u64;
        let by_time = t.every_seconds > 0.0
            && clock.pending > 0
            && clock.last_run.elapsed().as_secs_f32() >= t.every_seconds;
        let by_episode = t.every_episodes > 0
            && clock.pending > 0
            && clock.pending_episodes >= t.every_episodes as u64;
        if t.enabled && (by_count || by_time || by_episode || (self.force && ctx.stored() >= 2)) {
            return Due::Now;
        }
        // Until woken (new data, config, stop), or the time trigger.
        Due::Later((t.every_seconds > 0.0 && clock.pending > 0).then(|| {
            Duration::from_secs_f32(t.every_seconds)
                .saturating_sub(clock.last_run.elapsed())
                .max(Duration::from_millis(5))
        }))
    }

    fn run(&mut self, ctx: &JobContext) -> Result<JobReport, TrainError> {
        self.force = false;
        let spec = ctx.spec();
        let ModelSpec::Ensemble(ens) = &spec.model else {
            unreachable!("due only for ensemble agents")
        };
        let started = Instant::now();
        let data = training_data(&ctx.transitions, ens.predict_reward);
        let rows = data.rows;
        let current = self.publisher.slot().load();
        let mut next = (*current).clone();
        let t = &spec.training;
        let cfg = TrainConfig {
            max_epochs: t.epochs.max(1) as usize,
            patience: t.patience as usize,
            validation_fraction: t.validation_fraction,
            seed: spec.seed ^ (current.version() + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            ..TrainConfig::from_spec(ens)
        };
        let report = ctx
            .pool
            .install(|| {
                next.fit(
                    &Transitions {
                        obs: &data.obs,
                        act: &data.act,
                        next_obs: &data.next_obs,
                        reward: data.reward.as_deref(),
                    },
                    &cfg,
                )
            })
            .map_err(|source| TrainError::Fit { rows, source })?;
        let loss = report.train_nll.last().copied().unwrap_or(f32::NAN);
        if !loss.is_finite() {
            return Err(TrainError::Diverged { loss });
        }
        let validation = report
            .validation_nll
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .reduce(f32::min);
        let version = current.version() + 1;
        next.set_version(version);
        let checkpoint = self.publisher.publish(Arc::new(next), version);
        let epochs = report.epochs as u32;
        let secs = started.elapsed().as_secs_f32();
        tracing::info!(
            agent = %ctx.agent, version, rows, epochs, loss, validation = ?validation, secs,
            "model trained"
        );
        Ok(JobReport {
            loss: Some(loss),
            validation,
            epochs,
            published: Some(Publication {
                what: format!("model v{version}"),
                event: EventKind::ModelUpdated,
                message: format!(
                    "model v{version} trained on {rows} transitions in {epochs} epochs ({secs:.2} s): loss {loss:.4}, validation {}",
                    validation.map(|v| format!("{v:.4}")).unwrap_or_else(|| "-".into())
                ),
                checkpoint,
            }),
        })
    }

    fn checkpointed(&self) -> Option<Arc<dyn Checkpointed>> {
        Some(self.publisher.clone())
    }
}

/// Training data copied out of the replay store.
struct TrainingData {
    rows: usize,
    /// `rows × obs_dim`.
    obs: Vec<f32>,
    /// `rows × act_dim`.
    act: Vec<f32>,
    /// `rows × obs_dim`.
    next_obs: Vec<f32>,
    /// `rows`, when a reward head is trained.
    reward: Option<Vec<f32>>,
}

/// Copies the retained transitions into training arrays.
fn training_data(store: &SharedStore, with_reward: bool) -> TrainingData {
    let store = store.lock();
    let ts = store.transitions();
    let n = ts.len();
    let (od, ad) = ts
        .first()
        .map(|t| (t.observation.len(), t.action.len()))
        .unwrap_or((0, 0));
    let mut d = TrainingData {
        rows: n,
        obs: Vec::with_capacity(n * od),
        act: Vec::with_capacity(n * ad),
        next_obs: Vec::with_capacity(n * od),
        reward: with_reward.then(|| Vec::with_capacity(n)),
    };
    for t in ts {
        d.obs.extend_from_slice(&t.observation);
        d.act.extend_from_slice(&t.action);
        d.next_obs.extend_from_slice(&t.next_observation);
        if let Some(r) = &mut d.reward {
            r.push(t.reward);
        }
    }
    d
}
