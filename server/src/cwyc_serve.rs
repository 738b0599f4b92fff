//! A CWYC agent's serving side: the learned state acting reads (an [`ActSnapshot`] in an
//! `ArcSwap`, published by the `cwyc_fit` trainer job), the trial of each live episode,
//! and the finished trials waiting for the trainer.
//!
//! The act path begins a trial at an episode's first step (the scheduler's `T*` and the
//! environment's goal, or the request's goal), advances it on each observation (a sub-goal
//! reached switches to the next sub-task of the chain) and answers with the active skill.
//! It locks only the small table of live trials, never the learner. Transitions, once on
//! disk, are recorded into the trial that acted at their step; a trial that is over and has
//! all its transitions goes to the trainer's inbox.
//!
//! The table holds at most `limits.max_live_episodes` episodes: a new episode beyond it
//! evicts the least recently acted one (its trials are dropped, their transitions stay on
//! disk), so clients inventing episode ids cannot grow the daemon's memory.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use arc_swap::ArcSwap;
use foresight_envs::Env;
use foresight_proto::{
    ActRequest, CwycSpec, CwycStatus, CwycStep, ErrorCode, ProtoError, Transition,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::cwyc::{ActScratch, ActSnapshot, CwycConfig, CwycError, StepOutcome, Trial};

/// Parses the spec's `cwyc.config` (empty = the defaults).
pub fn parse_config(spec: &CwycSpec) -> Result<CwycConfig, ProtoError> {
    if spec.config.trim().is_empty() {
        return Ok(CwycConfig::default());
    }
    serde_json::from_str(&spec.config).map_err(|e| {
        ProtoError::new(
            ErrorCode::InvalidSpec,
            format!("cwyc.config is not a valid CWYC configuration: {e}"),
        )
    })
}

/// The error a bad client goal gets.
pub fn goal_error(e: CwycError) -> ProtoError {
    let code = match e {
        CwycError::UnknownTask(..) => ErrorCode::UnknownTask,
        CwycError::GoalLength { .. } => ErrorCode::WrongLength,
        _ => ErrorCode::InvalidSpec,
    };
    ProtoError::new(code, e.to_string())
}

/// One episode's trials: the one acting now and those over but still missing
/// transitions.
struct EpisodeTrials {
    /// `(first step, number, trial)` of the acting trial.
    current: Option<(u32, u64, Trial)>,
    /// Trials over, waiting for their transitions.
    closed: Vec<(u32, u64, Trial)>,
    /// The last step acted on.
    last_step: u32,
    /// When it last acted (the table's clock), for eviction.
    last_used: u64,
}

/// What the act path and the ingest path share.
#[derive(Default)]
struct Table {
    episodes: HashMap<u64, EpisodeTrials>,
    /// Trials complete with their transitions, for the trainer.
    inbox: Vec<Trial>,
    /// Counts acts: the recency of an episode.
    clock: u64,
    /// Episodes evicted so far.
    evicted: u64,
}

/// A CWYC agent's serving side (see the [module docs](self)).
pub struct CwycServed {
    snapshot: ArcSwap<ActSnapshot>,
    status: ArcSwap<CwycStatus>,
    table: Mutex<Table>,
    /// The environment, for its goal sampler.
    env: Box<dyn Env>,
    t_max: u32,
    trials: AtomicU64,
    /// Most episodes in the table.
    max_episodes: usize,
}

/// Episodes a [`CwycServed`] keeps unless told otherwise (the default
/// `limits.max_live_episodes`).
pub const DEFAULT_MAX_EPISODES: usize = 64;

impl CwycServed {
    /// Serving `snapshot` for `env`; trials of at most `t_max` steps, numbered from
    /// `trials_before`.
    pub fn new(
        snapshot: ActSnapshot,
        status: CwycStatus,
        env: Box<dyn Env>,
        t_max: u32,
        trials_before: u64,
    ) -> Self {
        Self {
            snapshot: ArcSwap::from_pointee(snapshot),
            status: ArcSwap::from_pointee(status),
            table: Mutex::new(Table::default()),
            env,
            t_max,
            trials: AtomicU64::new(trials_before),
            max_episodes: DEFAULT_MAX_EPISODES,
        }
    }

    /// Keeps at most `max` episodes' trials (at least one).
    pub fn with_max_episodes(mut self, max: usize) -> Self {
        self.max_episodes = max.max(1);
        self
    }

    /// Episodes evicted by the cap so far.
    pub fn evicted(&self) -> u64 {
        self.table.lock().expect("cwyc table").evicted
    }

    /// Serves a new snapshot and status (the trainer job, after learning).
    pub fn publish(&self, snapshot: ActSnapshot, status: CwycStatus) {
        self.snapshot.store(Arc::new(snapshot));
        self.status.store(Arc::new(status));
    }

    /// The status published last.
    pub fn status(&self) -> CwycStatus {
        (**self.status.load()).clone()
    }

    /// The snapshot served now.
    pub fn snapshot(&self) -> Arc<ActSnapshot> {
        self.snapshot.load_full()
    }

    /// Takes the trials ready for learning.
    pub fn take_finished(&self) -> Vec<Trial> {
        self.take_finished_at_most(usize::MAX)
    }

    /// Takes the oldest `n` trials ready for learning (or all, if fewer).
    pub fn take_finished_at_most(&self, n: usize) -> Vec<Trial> {
        let mut table = self.table.lock().expect("cwyc table");
        let n = n.min(table.inbox.len());
        table.inbox.drain(..n).collect()
    }

    /// Whether trials wait for the trainer.
    pub fn has_finished(&self) -> bool {
        !self.table.lock().expect("cwyc table").inbox.is_empty()
    }

    /// Episodes with a trial in progress or waiting for transitions.
    pub fn live_episodes(&self) -> usize {
        self.table.lock().expect("cwyc table").episodes.len()
    }

    /// Answers one step: the action into `out` and where the trial stands. `seed` is the
    /// step's seed (agent seed, episode, step).
    pub fn act(
        &self,
        req: &ActRequest,
        seed: u64,
        out: &mut [f32],
    ) -> Result<CwycStep, ProtoError> {
        let snap = self.snapshot.load_full();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let obs = &req.observation;
        let mut table = self.table.lock().expect("cwyc table");
        let table = &mut *table;
        table.clock += 1;
        if !table.episodes.contains_key(&req.episode) {
            while table.episodes.len() >= self.max_episodes {
                let oldest = table
                    .episodes
                    .iter()
                    .min_by_key(|(_, e)| e.last_used)
                    .map(|(&id, _)| id)
                    .expect("a full table has an episode");
                table.episodes.remove(&oldest);
                table.evicted += 1;
            }
        }
        let ep = table.episodes.entry(req.episode).or_insert(EpisodeTrials {
            current: None,
            closed: Vec::new(),
            last_step: req.step,
            last_used: 0,
        });
        ep.last_used = table.clock;
        let mut reached = false;
        // The observation closes the step before it: advance the acting trial.
        if req.step > ep.last_step {
            if let Some((_, _, trial)) = &mut ep.current {
                let outcome = snap.advance(trial, obs, false);
                reached = outcome == StepOutcome::Success;
            }
            ep.last_step = req.step;
        }
        if ep
            .current
            .as_ref()
            .is_some_and(|(_, _, t)| t.outcome().over())
        {
            if reached {
                // Answer this step with the trial it ends; the next step begins another.
                let (_, number, trial) = ep.current.as_ref().expect("current");
                let info = step_info(*number, trial, true, snap.version());
                snap.act(trial, obs, &mut rng, &mut ActScratch::default(), out);
                let done = ep.current.take().expect("current");
                ep.closed.push(done);
                move_complete(ep, &mut table.inbox);
                if ep.closed.is_empty() {
                    table.episodes.remove(&req.episode);
                }
                return Ok(info);
            }
            let done = ep.current.take().expect("current");
            ep.closed.push(done);
            move_complete(ep, &mut table.inbox);
        }
        if ep.current.is_none() {
            let trial = match &req.goal {
                Some(g) => snap
                    .begin_trial_with(obs, self.t_max, g.task as usize, &g.values, &mut rng)
                    .map_err(goal_error)?,
                None => snap.begin_trial(obs, self.t_max, &mut rng, |t, o, r, g| {
                    self.env.sample_goal(t, o, r, g)
                }),
            };
            let number = self.trials.fetch_add(1, Ordering::Relaxed);
            ep.current = Some((req.step, number, trial));
        }
        let (_, number, trial) = ep.current.as_ref().expect("current");
        snap.act(trial, obs, &mut rng, &mut ActScratch::default(), out);
        Ok(step_info(*number, trial, false, snap.version()))
    }

    /// Records durably stored transitions into the trials that acted at their steps; a
    /// terminal or truncated transition ends its episode's trial. Returns how many trials
    /// became ready for the trainer.
    pub fn record(&self, transitions: &[Transition]) -> usize {
        let snap = self.snapshot.load_full();
        let mut table = self.table.lock().expect("cwyc table");
        let table = &mut *table;
        let before = table.inbox.len();
        for tr in transitions {
            let Some(ep) = table.episodes.get_mut(&tr.episode) else {
                continue;
            };
            // The trial that acted at this step and needs it next: transitions are
            // recorded in step order; one past a finished trial's end belongs to a later
            // trial.
            let owner = ep
                .closed
                .iter_mut()
                .chain(ep.current.iter_mut())
                .find(|(start, _, t)| {
                    tr.step >= *start
                        && tr.step - *start == t.recorded()
                        && !(t.outcome().over() && t.recorded() >= t.steps())
                });
            if let Some((start, _, trial)) = owner {
                // The act side advances on the next observation; the last one of an
                // episode has no next act, so it advances here.
                if (tr.terminated || tr.truncated) && tr.step - *start == trial.steps() {
                    snap.advance(trial, &tr.next_observation, true);
                }
                trial.record(&tr.observation, &tr.action, &tr.next_observation);
            }
            if tr.terminated || tr.truncated {
                if let Some(mut cur) = ep.current.take() {
                    cur.2.end();
                    ep.closed.push(cur);
                }
            }
            move_complete(ep, &mut table.inbox);
            if ep.current.is_none() && ep.closed.is_empty() {
                table.episodes.remove(&tr.episode);
            }
        }
        table.inbox.len() - before
    }
}

fn move_complete(ep: &mut EpisodeTrials, inbox: &mut Vec<Trial>) {
    let mut i = 0;
    while i < ep.closed.len() {
        if ep.closed[i].2.complete() {
            inbox.push(ep.closed.remove(i).2);
        } else if ep.closed[i].2.steps() == 0 {
            // Over before its first step: nothing to learn from.
            ep.closed.remove(i);
        } else {
            i += 1;
        }
    }
}

fn step_info(number: u64, trial: &Trial, reached: bool, snapshot: u64) -> CwycStep {
    CwycStep {
        trial: number,
        trial_step: trial.steps(),
        final_task: trial.final_task() as u32,
        goal: trial.goal().to_vec(),
        task: trial.task() as u32,
        sub_goal: trial.sub_goal().to_vec(),
        reached,
        snapshot,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cwyc::Learner;
    use foresight_proto::Goal;

    fn served(t_max: u32) -> (CwycServed, Learner) {
        let env = foresight_envs::make("warehouse").unwrap();
        let cfg: CwycConfig = serde_json::from_str(
            r#"{"sac":{"layer_size":8},"surprise":{"layers":1,"layer_size":8}}"#,
        )
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut learner = Learner::new(env.as_ref(), &cfg, &mut rng).unwrap();
        let snap = learner.snapshot();
        let names = vec![String::new(); 5];
        let status = crate::trainer::cwyc_fit::status(&learner, &names, &[false; 5], 1);
        (CwycServed::new(snap, status, env, t_max, 0), learner)
    }

    fn transition(ep: u64, step: u32, o: &[f32], a: &[f32], n: &[f32], end: bool) -> Transition {
        Transition {
            episode: ep,
            step,
            observation: o.to_vec(),
            action: a.to_vec(),
            reward: 0.0,
            next_observation: n.to_vec(),
            terminated: false,
            truncated: end,
        }
    }

    /// Steps driven over the wire: transitions recorded before or after the act that
    /// closes their step land in the trial that acted; a trial at its step limit makes
    /// room for the next one; an episode's truncated transition ends its trial; complete
    /// trials reach the inbox and the learner takes them.
    #[test]
    fn trials_follow_acts_and_transitions_in_any_interleaving() {
        let (s, mut learner) = served(5);
        let mut env = foresight_envs::make("warehouse").unwrap();
        let mut obs = env.reset(3);
        let mut next = vec![0.0; obs.len()];
        let mut act = vec![0.0; 2];
        let mut pending = Vec::new();
        let mut trials = Vec::new();
        for step in 0..12u32 {
            let mut req = ActRequest::new(9, step, obs.clone());
            if step == 0 {
                // A client-given goal far away: never reached, trials end at their limit.
                req.goal = Some(Goal {
                    task: 0,
                    values: vec![9.0, 9.0],
                });
            }
            let info = s.act(&req, step as u64, &mut act).unwrap();
            assert!(!info.reached);
            trials.push((info.trial, info.trial_step));
            env.step_into(&act, &mut next);
            pending.push(transition(9, step, &obs, &act, &next, step == 11));
            // Odd steps' transitions arrive at once, even ones with the next.
            if step % 2 == 1 {
                s.record(&pending);
                pending.clear();
            }
            obs.copy_from_slice(&next);
        }
        s.record(&pending);
        // Trials of 5 steps: 0..5, 5..10, then 10..12 ended by the truncation.
        assert_eq!(trials[0], (0, 0));
        assert_eq!(trials[4], (0, 4));
        assert_eq!(trials[5], (1, 0));
        assert_eq!(trials[10], (2, 0));
        let done = s.take_finished();
        assert_eq!(done.len(), 3);
        assert_eq!(done[0].final_task(), 0);
        let steps: Vec<u32> = done.iter().map(|t| t.steps()).collect();
        assert_eq!(steps, vec![5, 5, 2]);
        assert!(done.iter().all(|t| t.complete()));
        assert_eq!(s.live_episodes(), 0);
        for t in done {
            let rep = learner.end_trial(t);
            assert!(!rep.success);
        }
        assert_eq!(learner.env_steps(), 12);
    }

    /// Acts on ever new episode ids keep the table at its cap: the least recently acted
    /// episode goes first, an episode acting on stays, and an evicted one begins afresh.
    #[test]
    fn invented_episode_ids_cannot_grow_the_table() {
        let (s, _) = served(10_000);
        let s = s.with_max_episodes(4);
        let mut env = foresight_envs::make("warehouse").unwrap();
        let obs = env.reset(3);
        let mut act = vec![0.0; 2];
        // Episode 0's goal is never reached: its trial lasts.
        let mut req = ActRequest::new(0, 0, obs.clone());
        req.goal = Some(Goal {
            task: 0,
            values: vec![9.0, 9.0],
        });
        let first = s.act(&req, 0, &mut act).unwrap();
        for id in 1..1000u64 {
            s.act(&ActRequest::new(id, 0, obs.clone()), id, &mut act)
                .unwrap();
            // Episode 0 acts on, so it stays the most recent but one.
            let again = s
                .act(&ActRequest::new(0, id as u32, obs.clone()), id, &mut act)
                .unwrap();
            assert_eq!(again.trial, first.trial, "episode 0 was evicted at {id}");
            assert!(s.live_episodes() <= 4);
        }
        assert_eq!(s.live_episodes(), 4);
        assert_eq!(s.evicted(), 999 - 3);
        // Episode 1 went long ago: its next step begins a new trial.
        let back = s
            .act(&ActRequest::new(1, 1, obs.clone()), 1, &mut act)
            .unwrap();
        assert_eq!(back.trial_step, 0);
        assert!(back.trial > first.trial);
    }

    /// An observation at the final goal answers `reached` and ends the trial; the next
    /// step begins another one. Bad client goals get their codes.
    #[test]
    fn reaching_the_final_goal_ends_the_trial_and_bad_goals_are_refused() {
        let (s, _) = served(100);
        let mut env = foresight_envs::make("warehouse").unwrap();
        let obs = env.reset(3);
        let mut act = vec![0.0; 2];
        let mut req = ActRequest::new(4, 0, obs.clone());
        req.goal = Some(Goal {
            task: 5,
            values: vec![0.0, 0.0],
        });
        assert_eq!(
            s.act(&req, 0, &mut act).unwrap_err().code,
            ErrorCode::UnknownTask
        );
        req.goal = Some(Goal {
            task: 0,
            values: vec![0.0; 3],
        });
        assert_eq!(
            s.act(&req, 0, &mut act).unwrap_err().code,
            ErrorCode::WrongLength
        );
        // The robot's goal at its own position plus a little: reached at the next step.
        let goal = vec![obs[0] + 0.5, obs[1]];
        req.goal = Some(Goal {
            task: 0,
            values: goal.clone(),
        });
        let first = s.act(&req, 0, &mut act).unwrap();
        assert_eq!((first.final_task, first.task), (0, 0));
        assert_eq!(first.goal, goal);
        let second = s
            .act(&ActRequest::new(4, 1, obs.clone()), 1, &mut act)
            .unwrap();
        assert!(second.reached);
        assert_eq!(second.trial, first.trial);
        s.record(&[transition(4, 0, &obs, &act, &obs, false)]);
        assert_eq!(s.take_finished().len(), 1);
        let third = s
            .act(&ActRequest::new(4, 2, obs.clone()), 2, &mut act)
            .unwrap();
        assert!(!third.reached);
        assert_eq!(third.trial, first.trial + 1);
        assert_eq!(third.trial_step, 0);
    }
}
