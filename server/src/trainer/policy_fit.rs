//! The APEX policy job (thesis Alg. 3 lines 7–12): drains the agent's label inbox,
//! relabels the states of policy episodes with the planner (DAgger, on the trainer's
//! threads), appends every label to the durable label log, and after
//! `policy.train_every_labels` new labels fits the policy by behaviour cloning on the
//! newest `policy.max_labels` and publishes it (checkpoint under `policy/` first, then the
//! slot; `policy_updated`).
//!
//! Relabelling plans each policy episode's states in step order with one planner memory,
//! so iCEM's shifted elites carry from state to state as they would have while acting.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use foresight_proto::{ApexVariant, EventKind};

use super::job::{Due, JobClock, JobContext, JobReport, LearningJob, Publication, TrainError};
use super::slot::{Checkpointed, Publisher, Slot};
use crate::apex::{Inbox, Pending};
use crate::model::checkpoint::{CheckpointDir, CheckpointError};
use crate::planning::EpisodeMemory;
use crate::policy::bc::Labels;
use crate::policy::checkpoint::PolicyFormat;
use crate::policy::GaussianPolicy;
use crate::store::labels::{LabelLog, LabelSource};

/// Sub-directory of an agent's directory holding its policy checkpoints.
pub const POLICY_DIR: &str = "policy";
/// The label log inside an agent's directory.
pub const LABELS_FILE: &str = "labels/labels.log";

/// The planner as a teacher: the action for a state (observation, goal) with an episode's
/// planner memory and a seed.
pub type Teacher = Arc<
    dyn Fn(&[f32], Option<&[f32]>, &mut EpisodeMemory, u64) -> Result<Vec<f32>, String>
        + Send
        + Sync,
>;

/// The policy checkpoints of an agent whose data lives in `agent_dir`.
pub fn policy_checkpoints(agent_dir: &Path) -> CheckpointDir<PolicyFormat> {
    CheckpointDir::new(agent_dir.join(POLICY_DIR), PolicyFormat)
}

/// The APEX policy job (see the module docs).
pub struct PolicyFit {
    publisher: Arc<Publisher<PolicyFormat>>,
    inbox: Arc<Inbox>,
    labels: LabelLog,
    durable: Arc<AtomicU64>,
    teacher: Teacher,
    obs_dim: usize,
    since_fit: u64,
}

impl PolicyFit {
    /// The job publishing into `slot`, with the label log of `agent_dir` (already opened
    /// as `labels`), whose count it keeps in `durable`.
    pub fn new(
        slot: Arc<Slot<GaussianPolicy>>,
        agent_dir: &Path,
        labels: LabelLog,
        inbox: Arc<Inbox>,
        durable: Arc<AtomicU64>,
        teacher: Teacher,
        obs_dim: usize,
    ) -> Self {
        let version = slot.version();
        durable.store(labels.len() as u64, Ordering::Release);
        // Labels but no trained policy (a crash before the first checkpoint): train soon.
        let since_fit = if version == 0 { labels.len() as u64 } else { 0 };
        Self {
            publisher: Arc::new(Publisher::new(slot, policy_checkpoints(agent_dir), version)),
            inbox,
            labels,
            durable,
            teacher,
            obs_dim,
            since_fit,
        }
    }

    fn store(&mut self, rows: &[f32], source: LabelSource) -> Result<(), TrainError> {
        if rows.is_empty() {
            return Ok(());
        }
        let n = rows.len() / self.labels.width();
        self.labels.append(rows, source).map_err(|e| {
            TrainError::Checkpoint(CheckpointError::Io {
                path: self.labels.path().to_path_buf(),
                source: e,
            })
        })?;
        self.since_fit += n as u64;
        self.durable
            .store(self.labels.len() as u64, Ordering::Release);
        Ok(())
    }

    /// Relabels the states of each episode in step order; stores each episode's labels.
    fn relabel(
        &mut self,
        ctx: &JobContext,
        mut states: Vec<Pending>,
        seed: u64,
    ) -> Result<usize, TrainError> {
        states.sort_by_key(|p| (p.episode, p.step));
        let od = self.obs_dim;
        let mut done = 0;
        let mut i = 0;
        while i < states.len() {
            let ep = states[i].episode;
            let mut memory = EpisodeMemory::default();
            let mut rows = Vec::new();
            while i < states.len() && states[i].episode == ep {
                let p = &states[i];
                let (obs, goal) = p.input.split_at(od);
                let goal = (!goal.is_empty()).then_some(goal);
                let s = seed ^ ep.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ p.step as u64;
                let teacher = &self.teacher;
                let action = ctx
                    .pool
                    .install(|| teacher(obs, goal, &mut memory, s))
                    .map_err(TrainError::Relabel)?;
                rows.extend_from_slice(&p.input);
                rows.extend_from_slice(&action);
                i += 1;
            }
            done += rows.len() / self.labels.width();
            self.store(&rows, LabelSource::Relabelled)?;
        }
        Ok(done)
    }
}

impl LearningJob for PolicyFit {
    fn name(&self) -> &'static str {
        "policy fit"
    }

    fn due(&self, ctx: &JobContext, _clock: &JobClock) -> Due {
        let spec = ctx.spec.load();
        let Some(p) = &spec.policy else {
            return Due::Later(None);
        };
        if !self.inbox.is_empty() || self.since_fit >= p.train_every_labels as u64 {
            Due::Now
        } else {
            Due::Later(None)
        }
    }

    fn run(&mut self, ctx: &JobContext) -> Result<JobReport, TrainError> {
        let spec = ctx.spec();
        let Some(p) = spec.policy.clone() else {
            return Ok(JobReport {
                loss: None,
                validation: None,
                epochs: 0,
                published: None,
            });
        };
        let started = Instant::now();
        let pending = self.inbox.drain();
        let (planned, to_relabel): (Vec<_>, Vec<_>) =
            pending.into_iter().partition(|p| p.action.is_some());
        let mut rows = Vec::with_capacity(planned.len() * self.labels.width());
        for l in &planned {
            rows.extend_from_slice(&l.input);
            rows.extend_from_slice(l.action.as_deref().expect("partitioned"));
        }
        self.store(&rows, LabelSource::Planner)?;
        let version = self.publisher.slot().version() + 1;
        let seed = spec.seed ^ version.wrapping_mul(0xD1B5_4A32_D192_ED03);
        let relabelled = if p.variant.relabels() {
            self.relabel(ctx, to_relabel, seed)?
        } else {
            0
        };
        if self.since_fit < p.train_every_labels as u64 {
            return Ok(JobReport {
                loss: None,
                validation: None,
                epochs: 0,
                published: None,
            });
        }
        // BC on the newest labels (the BC variant learns from the planner's alone).
        let w = self.labels.width();
        let din = w - spec.act_dim as usize;
        let (mut inputs, mut actions) = (Vec::new(), Vec::new());
        let use_relabelled = p.variant != ApexVariant::Bc;
        let chosen: Vec<usize> = (0..self.labels.len())
            .rev()
            .filter(|&i| use_relabelled || self.labels.sources()[i] == LabelSource::Planner)
            .take(p.max_labels as usize)
            .collect();
        for &i in chosen.iter().rev() {
            let r = &self.labels.rows()[i * w..(i + 1) * w];
            inputs.extend_from_slice(&r[..din]);
            actions.extend_from_slice(&r[din..]);
        }
        let n = chosen.len();
        let current = self.publisher.slot().load();
        let mut next = (*current).clone();
        let rep = ctx.pool.install(|| {
            next.fit(
                &Labels {
                    inputs: &inputs,
                    actions: &actions,
                    rows: n,
                },
                seed,
            )
        });
        if !rep.loss.is_finite() {
            return Err(TrainError::Diverged { loss: rep.loss });
        }
        self.since_fit = 0;
        next.set_version(version);
        let checkpoint = self.publisher.publish(Arc::new(next), version);
        let secs = started.elapsed().as_secs_f32();
        tracing::info!(agent = %ctx.agent, version, labels = n, relabelled, loss = rep.loss, secs, "policy trained");
        Ok(JobReport {
            loss: Some(rep.loss),
            validation: None,
            epochs: rep.iterations,
            published: Some(Publication {
                what: format!("policy v{version}"),
                event: EventKind::PolicyUpdated,
                message: format!(
                    "policy v{version} trained on {n} labels ({relabelled} relabelled in this run) in {} iterations ({secs:.2} s): NLL {:.4}",
                    rep.iterations, rep.loss
                ),
                checkpoint,
            }),
        })
    }

    fn checkpointed(&self) -> Option<Arc<dyn Checkpointed>> {
        Some(self.publisher.clone())
    }
}
