//! The simulator client: runs episodes of an `envs` environment against an agent, one
//! `act` query per step, and streams the transitions to `ingest` in the background.

use std::time::Instant;

use foresight_envs::Env;
use foresight_proto::Transition;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use crate::{AgentHandle, ClientError};

/// How to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Episodes to run.
    pub episodes: u32,
    /// Seed of the first episode's reset (episode `i` uses `seed + i`).
    pub seed: u64,
    /// Cap on steps per episode (default: the environment's own limit).
    pub max_steps: Option<u32>,
    /// Stream transitions to the daemon.
    pub ingest: bool,
    /// Transitions per `ingest` batch.
    pub batch: usize,
    /// Planning deadline per query, in µs.
    pub deadline_us: Option<u64>,
    /// Episode id of the first episode (default: random high bits, so that clients never
    /// collide); episode `i` is `base + i`.
    pub episode_base: Option<u64>,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            episodes: 1,
            seed: 0,
            max_steps: None,
            ingest: true,
            batch: 64,
            deadline_us: None,
            episode_base: None,
        }
    }
}

/// One finished episode.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeReport {
    /// Index in this run, from 0.
    pub index: u32,
    /// Episode id sent to the daemon.
    pub episode: u64,
    /// Sum of rewards.
    pub episode_return: f64,
    /// Steps taken.
    pub steps: u32,
    /// Mean `act` round trip in ms.
    pub mean_act_ms: f64,
    /// Mean optimizer iterations per step.
    pub mean_iterations: f64,
    /// Model version of the last reply.
    pub model_version: u64,
    /// Whether the episode ended in a terminal state.
    pub terminated: bool,
}

/// Background transition streamer with backpressure: at most a few batches wait.
struct Streamer {
    tx: mpsc::Sender<Vec<Transition>>,
    task: JoinHandle<Result<u64, ClientError>>,
}

impl Streamer {
    fn start(agent: AgentHandle) -> Self {
        let (tx, mut rx) = mpsc::channel::<Vec<Transition>>(4);
        let task = tokio::spawn(async move {
            let mut stored = 0u64;
            while let Some(batch) = rx.recv().await {
                let ack = agent.ingest_retrying(batch, 8).await?;
                stored = ack.stored_total;
            }
            Ok(stored)
        });
        Self { tx, task }
    }

    async fn send(&self, batch: Vec<Transition>) -> Result<(), ClientError> {
        self.tx
            .send(batch)
            .await
            .map_err(|_| ClientError::Zenoh("the ingest stream stopped".into()))
    }

    async fn finish(self) -> Result<u64, ClientError> {
        drop(self.tx);
        self.task
            .await
            .map_err(|e| ClientError::Zenoh(format!("ingest task: {e}")))?
    }
}

/// Runs episodes; `on_step(episode_index, step)` is called after every step (for progress
/// bars), `on_episode` after every episode.
pub async fn run_episodes(
    agent: &AgentHandle,
    env: &mut dyn Env,
    opts: &RunOptions,
    mut on_step: impl FnMut(u32, u32),
    mut on_episode: impl FnMut(&EpisodeReport),
) -> Result<Vec<EpisodeReport>, ClientError> {
    let base = opts
        .episode_base
        .unwrap_or_else(|| (rand::random::<u32>() as u64) << 32);
    let streamer = opts.ingest.then(|| Streamer::start(agent.clone()));
    let max_steps = opts.max_steps.unwrap_or(env.max_episode_steps());
    let mut reports = Vec::new();
    let mut next = vec![0.0f32; env.obs_dim()];
    for index in 0..opts.episodes {
        let episode = base + index as u64;
        let mut obs = env.reset(opts.seed + index as u64);
        let mut pending = Vec::new();
        let (mut ret, mut act_s, mut iters, mut model_version) = (0.0f64, 0.0f64, 0u64, 0u64);
        let mut steps = 0u32;
        let mut terminated = false;
        for step in 0..max_steps {
            let mut req = foresight_proto::ActRequest::new(episode, step, obs.clone());
            req.deadline_us = opts.deadline_us;
            let t = Instant::now();
            let reply = agent.act_with(&req).await?;
            act_s += t.elapsed().as_secs_f64();
            iters += reply.iterations as u64;
            model_version = reply.model_version;
            let info = env.step_into(&reply.action, &mut next);
            ret += info.reward as f64;
            steps = step + 1;
            let done = info.terminated || info.truncated || steps == max_steps;
            if streamer.is_some() {
                pending.push(Transition {
                    episode,
                    step,
                    observation: obs.clone(),
                    action: reply.action,
                    reward: info.reward,
                    next_observation: next.clone(),
                    terminated: info.terminated,
                    truncated: done && !info.terminated,
                });
                if pending.len() >= opts.batch || done {
                    if let Some(s) = &streamer {
                        s.send(std::mem::take(&mut pending)).await?;
                    }
                }
            }
            obs.copy_from_slice(&next);
            on_step(index, step);
            if done {
                terminated = info.terminated;
                break;
            }
        }
        let report = EpisodeReport {
            index,
            episode,
            episode_return: ret,
            steps,
            mean_act_ms: 1e3 * act_s / steps.max(1) as f64,
            mean_iterations: iters as f64 / steps.max(1) as f64,
            model_version,
            terminated,
        };
        on_episode(&report);
        reports.push(report);
    }
    if let Some(s) = streamer {
        s.finish().await?;
    }
    Ok(reports)
}
