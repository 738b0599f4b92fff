//! The simulator client: runs episodes of an `envs` environment against an agent, one
//! `act` query per step, and streams the transitions to `ingest` in the background with
//! backpressure (built on [`Episodes`]). Queries and the stream ride
//! through a daemon restart within the client's recovery window.

use std::time::{Duration, Instant};

use foresight_envs::Env;
use foresight_proto::{ActMode, Controller, Goal};
use rand::SeedableRng;

use crate::{ActOptions, AgentHandle, ClientError, EpisodeOptions, Episodes};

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
    /// Transitions that may wait for the daemon before the simulator is held back.
    pub queue: usize,
    /// Episodic model-based RL: after each episode (but the last), wait up to this long for
    /// the daemon to finish a training job whose data holds the episode before the next
    /// one starts ([`AgentHandle::wait_for_episode_training`]; with the default
    /// `training.every_episodes = 1` every ended episode triggers one). For simulators
    /// much faster than the trainer.
    pub wait_training: Option<Duration>,
    /// Which controller answers each step (`auto`: the agent's schedule; `policy`: its
    /// policy alone, e.g. to evaluate an extracted policy).
    pub mode: ActMode,
    /// For a CWYC agent: make every trial's final task this task space, with a goal the
    /// environment draws ([`Env::sample_goal`], seeded by the episode's seed) sent with
    /// each query. `None`: the daemon's scheduler picks.
    pub cwyc_task: Option<u32>,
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
            queue: 1024,
            wait_training: None,
            mode: ActMode::default(),
            cwyc_task: None,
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
    /// Steps answered by the agent's policy (asked for, scheduled or as the reflex).
    pub policy_steps: u32,
    /// Policy version of the last reply (0 = untrained or no policy).
    pub policy_version: u64,
    /// A CWYC agent's trial: its final task and whether the episode reached its goal.
    pub cwyc: Option<CwycTrial>,
}

/// A CWYC agent's trial as one episode saw it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CwycTrial {
    /// The trial's number within the agent.
    pub trial: u64,
    /// The final task the daemon picked.
    pub final_task: u32,
    /// Whether an observation reached the final goal (the episode ended there).
    pub success: bool,
}

/// Runs episodes; `on_step(episode_index, step)` is called after every step (for progress
/// bars), `on_episode` after every episode. Returns once every streamed transition is
/// acknowledged by the daemon.
pub async fn run_episodes(
    agent: &AgentHandle,
    env: &mut dyn Env,
    opts: &RunOptions,
    mut on_step: impl FnMut(u32, u32),
    mut on_episode: impl FnMut(&EpisodeReport),
) -> Result<Vec<EpisodeReport>, ClientError> {
    let episodes = Episodes::new(
        agent.clone(),
        EpisodeOptions {
            ingest: opts.ingest,
            batch: opts.batch,
            queue: opts.queue,
            episode_base: opts.episode_base,
            ..EpisodeOptions::default()
        },
    );
    let act_opts = ActOptions {
        deadline: opts.deadline_us.map(Duration::from_micros),
        mode: opts.mode,
        ..ActOptions::default()
    };
    let max_steps = opts.max_steps.unwrap_or(env.max_episode_steps());
    let mut reports = Vec::new();
    let mut next = vec![0.0f32; env.obs_dim()];
    for index in 0..opts.episodes {
        let mut ep = episodes.begin();
        ep.set_options(act_opts.clone());
        let episode = ep.id();
        let mut obs = env.reset(opts.seed + index as u64);
        if let Some(task) = opts.cwyc_task {
            let dims = env.task_spaces().get(task as usize).map(|t| t.dims.len());
            let dims = dims.ok_or_else(|| {
                ClientError::Config(format!("{} has no task space {task}", env.name()))
            })?;
            let mut values = vec![0.0; dims];
            let mut rng = rand::rngs::StdRng::seed_from_u64(opts.seed + index as u64);
            env.sample_goal(task as usize, &obs, &mut rng, &mut values);
            let mut o = act_opts.clone();
            o.goal = Some(Goal { task, values });
            ep.set_options(o);
        }
        let (mut ret, mut act_s, mut iters, mut model_version) = (0.0f64, 0.0f64, 0u64, 0u64);
        let mut terminated = false;
        let (mut policy_steps, mut policy_version) = (0u32, 0u64);
        let mut cwyc: Option<CwycTrial> = None;
        for step in 0..max_steps {
            let t = Instant::now();
            let reply = ep.act(&obs).await?;
            act_s += t.elapsed().as_secs_f64();
            if let Some(c) = &reply.cwyc {
                if cwyc.as_ref().is_none_or(|t| t.trial != c.trial) && !c.reached {
                    cwyc = Some(CwycTrial {
                        trial: c.trial,
                        final_task: c.final_task,
                        success: false,
                    });
                }
                if c.reached {
                    // The trial is over at this observation: the episode ends here.
                    if let Some(t) = &mut cwyc {
                        t.success = true;
                    }
                    break;
                }
            }
            iters += reply.iterations as u64;
            model_version = reply.model_version;
            policy_version = reply.policy_version;
            if reply.controller != Controller::Planner {
                policy_steps += 1;
            }
            let info = env.step_into(&reply.action, &mut next);
            ret += info.reward as f64;
            let done = info.terminated || info.truncated || step + 1 == max_steps;
            ep.record(
                &obs,
                &reply.action,
                info.reward,
                &next,
                info.terminated,
                done && !info.terminated,
            )
            .await?;
            obs.copy_from_slice(&next);
            on_step(index, step);
            if done {
                terminated = info.terminated;
                break;
            }
        }
        let steps = ep.step();
        ep.end().await?;
        let report = EpisodeReport {
            index,
            episode,
            episode_return: ret,
            steps,
            mean_act_ms: 1e3 * act_s / steps.max(1) as f64,
            mean_iterations: iters as f64 / steps.max(1) as f64,
            model_version,
            terminated,
            policy_steps,
            policy_version,
            cwyc,
        };
        on_episode(&report);
        reports.push(report);
        if let Some(wait) = opts.wait_training {
            if index + 1 < opts.episodes {
                // The episode's last transition ended it; once it is acknowledged, wait
                // for a job whose data holds the episode.
                episodes.flush().await?;
                agent.wait_for_episode_training(wait).await?;
            }
        }
    }
    episodes.finish().await?;
    Ok(reports)
}
