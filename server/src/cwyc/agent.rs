//! One CWYC learner (Alg. 1), split into what acting reads and what learning changes, so
//! that a trial can be driven one environment step at a time from outside (the daemon gets
//! its observations over the wire) and acting never waits for training.
//!
//! - [`ActSnapshot`]: the skills' actors, the goal-proposal networks (without their data),
//!   the scheduler and the task planner, as the learner last published them. It begins a
//!   [`Trial`] (final task `T*` from the scheduler, its goal, the chain from B, the first
//!   sub-goal), answers actions, and advances the trial's sub-task when an observation
//!   reaches its sub-goal. It is immutable: the daemon serves it from an `ArcSwap`.
//! - [`Learner`]: the skills with their critics and replay, the forward model and surprise
//!   detector, success rates, scheduler, planner and goal networks. [`Learner::end_trial`]
//!   feeds a finished trial's transitions to every component (Alg. 1 lines 9–14),
//!   [`Learner::train`] trains them (lines 15–18) and [`Learner::snapshot`] publishes.
//! - [`CwycAgent`]: both in one process with one RNG, running whole trials on an [`Env`]
//!   ([`CwycAgent::run_trial`]) through the same step API.
//!
//! Within a trial nothing the act side reads changes (goal networks and skills train
//! between trials), so feeding the transitions at the trial's end gives the same learner
//! as feeding them step by step.

use foresight_envs::Env;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::baseline::Planning;
use super::goal_proposal::{acting_steps, targets};
use super::her::{relabel, Trajectory};
use super::net::MlpWeights;
use super::sac::{reached, ActScratch, SacActor};
use super::task_planner::START;
use super::{
    Competence, CwycConfig, ForwardModel, GoalNet, SacSkill, Scheduler, SurpriseDetector,
    TaskPlanner,
};

mod eval;

/// Why an agent cannot be built, or a trial begun.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CwycError {
    /// The environment declares no task spaces.
    #[error("environment {0:?} has no task spaces; CWYC needs at least one")]
    NoTaskSpaces(String),
    /// A task space's coordinates lie outside the observation.
    #[error("task space {0} names coordinate {1}, beyond the observation's {2}")]
    BadTaskSpace(usize, usize, usize),
    /// A goal for a task the agent does not have.
    #[error("task {0} does not exist; this agent has tasks 0..{1}")]
    UnknownTask(usize, usize),
    /// A goal whose length is not its task space's.
    #[error("a goal for task {task} needs {expected} values, got {got}")]
    GoalLength {
        /// The task.
        task: usize,
        /// Its task space's dimension.
        expected: usize,
        /// The goal's length.
        got: usize,
    },
}

/// What one trial did.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialReport {
    /// The final task `T*`.
    pub final_task: usize,
    /// Its goal.
    pub goal: Vec<f32>,
    /// The planned chain, in execution order, ending with `T*`.
    pub chain: Vec<usize>,
    /// The sub-tasks reached, in order.
    pub solved: Vec<usize>,
    /// Whether `T*` was reached (eq. 3.3).
    pub success: bool,
    /// Environment steps taken.
    pub steps: u32,
    /// Per task space: whether any step was surprising.
    pub surprised: Vec<bool>,
    /// The last observation.
    pub last_obs: Vec<f32>,
}

/// What a step did to its trial ([`ActSnapshot::advance`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepOutcome {
    /// The active sub-task goes on.
    Continue,
    /// The active sub-goal was reached; the next sub-task of the chain is active.
    Switched,
    /// The final goal was reached: the trial is over, a success.
    Success,
    /// The episode ended (terminal, or the trial's step limit) without the final goal.
    Ended,
}

impl StepOutcome {
    /// Whether the trial is over.
    pub fn over(self) -> bool {
        matches!(self, StepOutcome::Success | StepOutcome::Ended)
    }
}

/// One trial in progress: the plan, the active sub-task and sub-goal, and the transitions
/// recorded so far. Begun by an [`ActSnapshot`], advanced by it step by step, recorded
/// with [`Trial::record`] and handed to [`Learner::end_trial`] when over.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    final_task: usize,
    goal: Vec<f32>,
    chain: Vec<usize>,
    idx: usize,
    /// The sub-goal of each chain position reached so far (the last is the active one).
    sub_goals: Vec<Vec<f32>>,
    t_max: u32,
    obs_dim: usize,
    steps: u32,
    outcome: StepOutcome,
    obs: Vec<f32>,
    acts: Vec<f32>,
    next: Vec<f32>,
    recorded: u32,
}

impl Trial {
    /// The final task `T*`.
    pub fn final_task(&self) -> usize {
        self.final_task
    }

    /// Its goal.
    pub fn goal(&self) -> &[f32] {
        &self.goal
    }

    /// The planned chain, ending with `T*`.
    pub fn chain(&self) -> &[usize] {
        &self.chain
    }

    /// The active sub-task.
    pub fn task(&self) -> usize {
        self.chain[self.idx]
    }

    /// The active sub-goal (the final goal once `T*` is active).
    pub fn sub_goal(&self) -> &[f32] {
        self.sub_goals.last().expect("a trial has a sub-goal")
    }

    /// Steps advanced so far.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Transitions recorded so far.
    pub fn recorded(&self) -> u32 {
        self.recorded
    }

    /// How the last step left the trial.
    pub fn outcome(&self) -> StepOutcome {
        self.outcome
    }

    /// Whether the trial is over and every one of its steps' transitions is recorded:
    /// ready for [`Learner::end_trial`].
    pub fn complete(&self) -> bool {
        self.outcome.over() && self.recorded >= self.steps
    }

    /// Records the next transition of the trial (its steps' transitions, in order).
    pub fn record(&mut self, obs: &[f32], act: &[f32], next: &[f32]) {
        self.obs.extend_from_slice(obs);
        self.acts.extend_from_slice(act);
        self.next.extend_from_slice(next);
        self.recorded += 1;
    }

    /// Ends the trial now without success (the client ended its episode).
    pub fn end(&mut self) {
        if !self.outcome.over() {
            self.outcome = StepOutcome::Ended;
        }
    }
}

/// What acting needs, as the learner last published it ([`Learner::snapshot`]).
#[derive(Debug, Clone)]
pub struct ActSnapshot {
    version: u64,
    dims: Vec<Vec<usize>>,
    delta: f32,
    actors: Vec<SacActor>,
    /// `G_{ℓ→k}` at `ℓ·K + k`, without data.
    goal_nets: Vec<GoalNet>,
    scheduler: Scheduler,
    planner: TaskPlanner,
    /// Learned B, the oracle graph or flat (the baselines).
    planning: Planning,
    /// Drop a sub-task whose sub-goal already holds when it becomes active.
    skip_reached: bool,
}

impl ActSnapshot {
    /// The learner's publication counter when this snapshot was taken.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Number of tasks.
    pub fn tasks(&self) -> usize {
        self.dims.len()
    }

    /// Observation coordinates of each task space.
    pub fn task_dims(&self) -> &[Vec<usize>] {
        &self.dims
    }

    /// Begins a trial at `obs` (Alg. 1 lines 3–5): `T*` from the scheduler, its goal from
    /// `sample_goal(task, obs, rng, out)` (the environment's), the chain from B and the
    /// first sub-goal. At most `t_max` steps.
    pub fn begin_trial(
        &self,
        obs: &[f32],
        t_max: u32,
        rng: &mut ChaCha8Rng,
        sample_goal: impl FnOnce(usize, &[f32], &mut ChaCha8Rng, &mut [f32]),
    ) -> Trial {
        let final_task = self.scheduler.sample(rng);
        let mut goal = vec![0.0; self.dims[final_task].len()];
        sample_goal(final_task, obs, rng, &mut goal);
        self.plan(obs, t_max, final_task, goal, rng)
    }

    /// Begins a trial for a client-given final task and goal.
    pub fn begin_trial_with(
        &self,
        obs: &[f32],
        t_max: u32,
        task: usize,
        goal: &[f32],
        rng: &mut ChaCha8Rng,
    ) -> Result<Trial, CwycError> {
        let k = self.dims.len();
        if task >= k {
            return Err(CwycError::UnknownTask(task, k));
        }
        if goal.len() != self.dims[task].len() {
            return Err(CwycError::GoalLength {
                task,
                expected: self.dims[task].len(),
                got: goal.len(),
            });
        }
        Ok(self.plan(obs, t_max, task, goal.to_vec(), rng))
    }

    fn plan(
        &self,
        obs: &[f32],
        t_max: u32,
        final_task: usize,
        goal: Vec<f32>,
        rng: &mut ChaCha8Rng,
    ) -> Trial {
        let mut chain = match &self.planning {
            Planning::Learned => self.planner.chain(final_task, rng),
            Planning::Oracle(g) => g.chain(final_task),
            Planning::Flat => vec![final_task],
        };
        let first = self.activate(&mut chain, 0, obs, &goal);
        Trial {
            final_task,
            goal,
            chain,
            idx: 0,
            sub_goals: vec![first],
            t_max,
            obs_dim: obs.len(),
            steps: 0,
            outcome: StepOutcome::Continue,
            obs: Vec::new(),
            acts: Vec::new(),
            next: Vec::new(),
            recorded: 0,
        }
    }

    /// The goal of position `idx` of `chain` as it becomes active at `obs`. With
    /// `skip_reached`, a sub-task whose sub-goal already holds there is dropped from the
    /// chain (it would be "solved" without acting: a drone hovering at its proposed
    /// position, an anvil left where it lies), so B credits the next task to the task that
    /// really ran before it.
    fn activate(
        &self,
        chain: &mut Vec<usize>,
        idx: usize,
        obs: &[f32],
        final_goal: &[f32],
    ) -> Vec<f32> {
        loop {
            let g = self.sub_goal(chain, idx, obs, final_goal);
            if self.skip_reached
                && idx + 1 < chain.len()
                && reached(obs, &self.dims[chain[idx]], &g, self.delta)
            {
                chain.remove(idx);
            } else {
                return g;
            }
        }
    }

    /// The goal for position `idx` of `chain`: the final goal for `T*`, else the sub-goal of
    /// `G_{ℓ→k}` (eq. 3.18) with `ℓ` and the tasks before it free.
    fn sub_goal(&self, chain: &[usize], idx: usize, obs: &[f32], final_goal: &[f32]) -> Vec<f32> {
        let l = chain[idx];
        if idx + 1 == chain.len() {
            return final_goal.to_vec();
        }
        let k = self.dims.len();
        let next = chain[idx + 1];
        if let Planning::Oracle(g) = &self.planning {
            if let Some(goal) = g.sub_goal(&self.dims, l, next, obs) {
                return goal;
            }
        }
        let free: Vec<usize> = chain[..=idx]
            .iter()
            .flat_map(|&t| self.dims[t].iter().copied())
            .collect();
        self.goal_nets[l * k + next].sub_goal(obs, &free, &self.dims[l], self.delta)
    }

    /// The active skill's action for `obs` into `out` (a sample of its policy).
    pub fn act(
        &self,
        trial: &Trial,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
        scratch: &mut ActScratch,
        out: &mut [f32],
    ) {
        self.actors[trial.task()].act(obs, trial.sub_goal(), false, rng, scratch, out);
    }

    /// Advances `trial` by one step that led to `next` (`terminal`: the episode ended
    /// there): switches to the next sub-task when `next` reaches the active sub-goal
    /// (eq. 3.19), ends the trial at the final goal, at `terminal` or at its step limit.
    pub fn advance(&self, trial: &mut Trial, next: &[f32], terminal: bool) -> StepOutcome {
        if trial.outcome.over() {
            return trial.outcome;
        }
        trial.steps += 1;
        let mut outcome = StepOutcome::Continue;
        if reached(next, &self.dims[trial.task()], trial.sub_goal(), self.delta) {
            if trial.idx + 1 == trial.chain.len() {
                trial.outcome = StepOutcome::Success;
                return StepOutcome::Success;
            }
            trial.idx += 1;
            let g = self.activate(&mut trial.chain, trial.idx, next, &trial.goal);
            trial.sub_goals.push(g);
            outcome = StepOutcome::Switched;
        }
        if terminal || trial.steps >= trial.t_max {
            trial.outcome = StepOutcome::Ended;
            return StepOutcome::Ended;
        }
        trial.outcome = outcome;
        outcome
    }
}

/// Per step and task (`T × K`): whether the task's entity moved from `obs[t]` to `next[t]`
/// (`n` coordinates per observation).
fn entity_moves(dims: &[Vec<usize>], n: usize, obs: &[f32], next: &[f32]) -> Vec<bool> {
    obs.chunks(n)
        .zip(next.chunks(n))
        .flat_map(|(o, x)| dims.iter().map(|d| d.iter().any(|&i| o[i] != x[i])))
        .collect()
}

/// Everything CWYC learns (see the [module docs](self)).
pub struct Learner {
    cfg: CwycConfig,
    dims: Vec<Vec<usize>>,
    skills: Vec<SacSkill>,
    model: ForwardModel,
    detector: SurpriseDetector,
    competence: Competence,
    scheduler: Scheduler,
    planner: TaskPlanner,
    /// `G_{ℓ→k}` at `ℓ·K + k`.
    goal_nets: Vec<GoalNet>,
    env_steps: u64,
    trials: u64,
    published: u64,
    /// Draws the hindsight goals.
    her_rng: ChaCha8Rng,
}

impl Learner {
    /// A learner for `env`'s task spaces, its networks drawn from `rng`.
    pub fn new(env: &dyn Env, cfg: &CwycConfig, rng: &mut ChaCha8Rng) -> Result<Self, CwycError> {
        let spaces = env.task_spaces();
        if spaces.is_empty() {
            return Err(CwycError::NoTaskSpaces(env.name().to_string()));
        }
        let n = env.obs_dim();
        for (t, s) in spaces.iter().enumerate() {
            if let Some(&d) = s.dims.iter().find(|&&d| d >= n) {
                return Err(CwycError::BadTaskSpace(t, d, n));
            }
        }
        let dims: Vec<Vec<usize>> = spaces.into_iter().map(|s| s.dims).collect();
        let k = dims.len();
        let (ol, oh) = (
            env.observation_space().low.clone(),
            env.observation_space().high.clone(),
        );
        let (al, ah) = (
            env.action_space().low.clone(),
            env.action_space().high.clone(),
        );
        let skills = dims
            .iter()
            .map(|d| SacSkill::new(&ol, &oh, d, &al, &ah, &cfg.sac, rng))
            .collect();
        let model = ForwardModel::new(&ol, &oh, &al, &ah, dims.clone(), &cfg.surprise, rng);
        let goal_nets = (0..k * k)
            .map(|_| GoalNet::for_tasks(&ol, &oh, &dims, &cfg.goals, rng))
            .collect();
        Ok(Self {
            detector: SurpriseDetector::new(k, &cfg.surprise),
            competence: Competence::new(k, &cfg.progress),
            scheduler: Scheduler::new(k, &cfg.scheduler),
            planner: TaskPlanner::new(k, &cfg.planner),
            cfg: cfg.clone(),
            dims,
            skills,
            model,
            goal_nets,
            env_steps: 0,
            trials: 0,
            published: 0,
            her_rng: ChaCha8Rng::seed_from_u64(rng.random()),
        })
    }

    /// What acting needs now, numbered by a counter of publications.
    pub fn snapshot(&mut self) -> ActSnapshot {
        self.published += 1;
        ActSnapshot {
            version: self.published,
            dims: self.dims.clone(),
            delta: self.cfg.delta,
            actors: self.skills.iter().map(|s| s.actor()).collect(),
            goal_nets: self.goal_nets.iter().map(|g| g.proposer()).collect(),
            scheduler: self.scheduler.clone(),
            planner: self.planner.clone(),
            planning: self.cfg.planning.clone(),
            skip_reached: self.cfg.skip_reached,
        }
    }

    /// Feeds a finished trial to every component (Alg. 1 lines 9–14): the skills' replay
    /// (the active sub-task's, towards its sub-goal), the forward model and surprise, the
    /// planner's runtimes and surprises, the success rates and the scheduler, the goal
    /// networks' data. Training is [`Learner::train`].
    pub fn end_trial(&mut self, trial: Trial) -> TrialReport {
        let k = self.dims.len();
        let t_max = trial.t_max;
        let delta = self.cfg.delta;
        let n = trial.obs_dim;
        let a = trial.acts.len() / trial.recorded.max(1) as usize;
        let steps_in = trial.steps.min(trial.recorded) as usize;
        self.detector.gate(self.model.settled());
        self.detector.start_trial();
        let chain = trial.chain.clone();
        let (mut idx, mut pred, mut cur) = (0usize, START, chain[0]);
        let mut sub_start = 0u32;
        let mut running: Vec<usize> = Vec::with_capacity(steps_in);
        let mut surprise_hist: Vec<bool> = Vec::with_capacity(steps_in * k);
        let mut switches: Vec<(usize, usize, usize)> = Vec::new();
        let mut solved = Vec::new();
        let mut errors = vec![0.0; k];
        let mut surprised = vec![false; k];
        let (mut success, mut steps) = (false, 0u32);
        let mut last_obs = Vec::new();
        for t in 0..steps_in {
            let Some(sub_goal) = trial.sub_goals.get(idx) else {
                // The act side never reached this position (inconsistent transitions).
                break;
            };
            let o = &trial.obs[t * n..(t + 1) * n];
            let act = &trial.acts[t * a..(t + 1) * a];
            let next = &trial.next[t * n..(t + 1) * n];
            let done = reached(next, &self.dims[cur], sub_goal, delta);
            let r = self.skills[cur].reward(next, sub_goal);
            self.skills[cur].push(o, sub_goal, act, r, next, done);
            self.model.push(o, act, next);
            self.model.errors(o, act, next, &mut errors);
            self.detector.observe(&errors, &mut surprised);
            if !self.cfg.surprise_enabled {
                surprised.iter_mut().for_each(|s| *s = false);
            }
            running.push(cur);
            surprise_hist.extend_from_slice(&surprised);
            last_obs = next.to_vec();
            steps = t as u32 + 1;
            if done {
                self.planner.record(pred, cur, steps - sub_start, t_max);
                solved.push(cur);
                if idx + 1 == chain.len() {
                    success = true;
                    break;
                }
                switches.push((steps as usize, cur, chain[idx + 1]));
                pred = cur;
                idx += 1;
                cur = chain[idx];
                sub_start = steps;
            }
        }
        if !success {
            self.planner.record(pred, cur, t_max, t_max);
        }
        self.env_steps += steps as u64;
        self.trials += 1;
        self.competence.record(trial.final_task, success);
        self.mark_solved();
        let tr = Trajectory {
            obs: &trial.obs[..running.len() * n],
            last: &last_obs,
            act: &trial.acts[..running.len() * a],
            running: &running,
        };
        relabel(
            &mut self.skills,
            &self.dims,
            delta,
            &tr,
            &self.cfg.her,
            &mut self.her_rng,
        );

        let trial_surprised: Vec<bool> = (0..k)
            .map(|tk| surprise_hist.iter().skip(tk).step_by(k).any(|&s| s))
            .collect();
        let mut progress = vec![0.0; k];
        self.competence.progress_all(&mut progress);
        self.scheduler.update(&progress, &trial_surprised);
        let mut pairs = Vec::new();
        for (t, &l) in running.iter().enumerate() {
            for tk in 0..k {
                if surprise_hist[t * k + tk] && !pairs.contains(&(l, tk)) {
                    pairs.push((l, tk));
                }
            }
        }
        self.planner.end_trial(&pairs);

        // Goal-network data for every pair whose first task acted (eq. 3.16–3.17).
        let obs_hist = &trial.obs[..running.len() * n];
        let moved = entity_moves(&self.dims, n, obs_hist, &trial.next[..running.len() * n]);
        let mut r = Vec::new();
        let mut acts = Vec::with_capacity(running.len());
        let mut surprise_k = Vec::with_capacity(running.len());
        for l in 0..k {
            if !acting_steps(
                l,
                k,
                &running,
                &moved,
                self.cfg.goals.credit_moved,
                &mut acts,
            ) {
                continue;
            }
            for tk in (0..k).filter(|&tk| tk != l) {
                surprise_k.clear();
                surprise_k.extend(
                    acts.iter()
                        .enumerate()
                        .map(|(t, &a)| a && surprise_hist[t * k + tk]),
                );
                let switch = switches
                    .iter()
                    .find(|&&(_, from, to)| from == l && to == tk)
                    .map(|&(s, _, _)| s);
                let success_k = switch.is_some() && solved.contains(&tk);
                let keep = targets(switch, success_k, &surprise_k, &mut r);
                self.goal_nets[l * k + tk].add_trial(obs_hist, &r, keep);
            }
        }
        TrialReport {
            final_task: trial.final_task,
            goal: trial.goal,
            chain,
            solved,
            success,
            steps,
            surprised: trial_surprised,
            last_obs,
        }
    }

    /// Tells the planner which tasks may be predecessors: those solved as a final task within
    /// their last `Z` attempts.
    fn mark_solved(&mut self) {
        let solved: Vec<bool> = (0..self.dims.len())
            .map(|t| self.competence.success_rate(t) > 0.0)
            .collect();
        self.planner.set_solved(&solved);
    }

    /// Trains every component between trials (Alg. 1 lines 15–18): each skill with data,
    /// the forward model, and the goal networks that hold both classes.
    pub fn train(&mut self, rng: &mut ChaCha8Rng) {
        for s in &mut self.skills {
            s.train(rng);
        }
        self.model.train(rng);
        if !self.cfg.planning.learns_goals() {
            return;
        }
        for g in &mut self.goal_nets {
            let (p, q) = g.samples();
            if p > 0 && q > 0 {
                g.train(rng);
            }
        }
    }

    /// The scheduler's probabilities per task.
    pub fn probabilities(&self) -> Vec<f32> {
        let mut p = vec![0.0; self.dims.len()];
        self.scheduler.probabilities(&mut p);
        p
    }

    /// Success rate per task (eq. 3.4).
    pub fn success_rates(&self) -> Vec<f32> {
        (0..self.dims.len())
            .map(|t| self.competence.success_rate(t))
            .collect()
    }

    /// Overall competence (eq. 3.24).
    pub fn competence(&self) -> f32 {
        self.competence.competence()
    }

    /// The planner's matrix B (row `k`: `[B_{k,S}, B_{k,0}, …]`).
    pub fn planner_matrix(&self) -> Vec<f32> {
        self.planner.matrix()
    }

    /// The scheduler.
    pub fn scheduler(&self) -> &Scheduler {
        &self.scheduler
    }

    /// Environment steps fed so far.
    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }

    /// Trials fed so far.
    pub fn trials(&self) -> u64 {
        self.trials
    }

    /// Number of tasks.
    pub fn tasks(&self) -> usize {
        self.dims.len()
    }

    /// SAC updates done, summed over the skills.
    pub fn skill_updates(&self) -> u64 {
        self.skills.iter().map(|s| s.updates()).sum()
    }
}

/// What a checkpoint of a [`Learner`] holds: every network's weights and every
/// statistic (success rates, scheduler, planner, surprise moments and gate, counters, the
/// hindsight RNG). Optimiser moments and replay buffers are left out (they are the bulk: a
/// skill's replay holds up to `buffer_size` transitions): after a restore the skills go on
/// from their weights with fresh Adam moments and refill their replay from new trials, so
/// the first updates after a restore differ from an uninterrupted learner's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerState {
    /// Per skill: its networks (π, Q₁, Q₂, V, target V) and update count.
    pub skills: Vec<(Vec<MlpWeights>, u64)>,
    /// The forward model.
    pub model: MlpWeights,
    /// Surprise moments per task.
    pub detector: Vec<(u64, f64, f64, Option<f32>)>,
    /// Outcomes in the window and attempts, per task.
    pub competence: (Vec<Vec<bool>>, Vec<u64>),
    /// Scheduler: Q, last surprise, trials.
    pub scheduler: (Vec<f32>, Vec<Option<u64>>, u64),
    /// Planner: runtime windows, last surprise, trials.
    pub planner: (Vec<Vec<f32>>, Vec<Option<u64>>, u64),
    /// Goal networks' parameters, `ℓ·K + k`.
    pub goal_nets: Vec<Vec<f32>>,
    /// Environment steps, trials and publications so far.
    pub counters: (u64, u64, u64),
    /// The forward model's gate: updates, last loss, settled.
    pub model_gate: (u64, Option<f32>, bool),
    /// The hindsight RNG: seed, stream and word position.
    pub her_rng: ([u8; 32], u64, u128),
}

impl Learner {
    /// A checkpoint of the learner.
    pub fn state(&self) -> LearnerState {
        LearnerState {
            skills: self.skills.iter().map(|s| s.weights()).collect(),
            model: self.model.weights(),
            detector: self.detector.state(),
            competence: self.competence.state(),
            scheduler: self.scheduler.state(),
            planner: self.planner.state(),
            goal_nets: self.goal_nets.iter().map(|g| g.params().to_vec()).collect(),
            counters: (self.env_steps, self.trials, self.published),
            model_gate: self.model.gate_state(),
            her_rng: (
                self.her_rng.get_seed(),
                self.her_rng.get_stream(),
                self.her_rng.get_word_pos(),
            ),
        }
    }

    /// Restores a checkpoint taken of a learner with the same configuration and tasks.
    pub fn load_state(&mut self, s: &LearnerState) -> Result<(), String> {
        if s.skills.len() != self.skills.len() || s.goal_nets.len() != self.goal_nets.len() {
            return Err("the checkpoint has another number of tasks".into());
        }
        for (skill, (nets, updates)) in self.skills.iter_mut().zip(&s.skills) {
            skill.load_weights(nets, *updates)?;
        }
        self.model.load_weights(&s.model)?;
        self.detector.load_state(&s.detector)?;
        self.competence
            .load_state(&s.competence.0, &s.competence.1)?;
        self.mark_solved();
        self.scheduler
            .load_state(&s.scheduler.0, &s.scheduler.1, s.scheduler.2)?;
        self.planner
            .load_state(&s.planner.0, &s.planner.1, s.planner.2)?;
        for (g, p) in self.goal_nets.iter_mut().zip(&s.goal_nets) {
            g.load_params(p)?;
        }
        (self.env_steps, self.trials, self.published) = s.counters;
        self.model.load_gate_state(s.model_gate);
        let mut her = ChaCha8Rng::from_seed(s.her_rng.0);
        her.set_stream(s.her_rng.1);
        her.set_word_pos(s.her_rng.2);
        self.her_rng = her;
        Ok(())
    }
}

/// A whole CWYC agent in one process: a [`Learner`], the [`ActSnapshot`] it last
/// published, and one RNG for acting and training (so a seed fixes every trial).
pub struct CwycAgent {
    learner: Learner,
    acting: ActSnapshot,
    rng: ChaCha8Rng,
    scratch: ActScratch,
}

impl CwycAgent {
    /// An agent for `env`'s task spaces, seeded.
    pub fn new(env: &dyn Env, cfg: &CwycConfig, seed: u64) -> Result<Self, CwycError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut learner = Learner::new(env, cfg, &mut rng)?;
        let acting = learner.snapshot();
        Ok(Self {
            learner,
            acting,
            rng,
            scratch: ActScratch::default(),
        })
    }

    /// Begins a trial at `obs` with `T*` and its goal drawn as in Alg. 1 (the goal by
    /// `env`'s [`Env::sample_goal`]).
    pub fn begin_trial(&mut self, env: &dyn Env, obs: &[f32]) -> Trial {
        self.acting.begin_trial(
            obs,
            env.max_episode_steps(),
            &mut self.rng,
            |t, o, rng, g| env.sample_goal(t, o, rng, g),
        )
    }

    /// Begins a trial for a given final task and goal, at most `t_max` steps.
    pub fn begin_trial_with(
        &mut self,
        obs: &[f32],
        t_max: u32,
        task: usize,
        goal: &[f32],
    ) -> Result<Trial, CwycError> {
        self.acting
            .begin_trial_with(obs, t_max, task, goal, &mut self.rng)
    }

    /// The active skill's action for `obs` into `out`.
    pub fn act(&mut self, trial: &Trial, obs: &[f32], out: &mut [f32]) {
        self.acting
            .act(trial, obs, &mut self.rng, &mut self.scratch, out);
    }

    /// Records the step `obs → act → next` in `trial` and advances it.
    pub fn observe(
        &self,
        trial: &mut Trial,
        obs: &[f32],
        act: &[f32],
        next: &[f32],
        terminal: bool,
    ) -> StepOutcome {
        trial.record(obs, act, next);
        self.acting.advance(trial, next, terminal)
    }

    /// Feeds the finished trial to the learner ([`Learner::end_trial`]) and publishes the
    /// scheduler and planner it changed.
    pub fn end_trial(&mut self, trial: Trial) -> TrialReport {
        let report = self.learner.end_trial(trial);
        self.acting = self.learner.snapshot();
        report
    }

    /// Runs one trial on `env` (reset with `seed`) through the step API and updates the
    /// statistics of the scheduler, the planner, the success rates and the goal networks'
    /// data. Training is [`CwycAgent::train`].
    pub fn run_trial(&mut self, env: &mut dyn Env, seed: u64) -> TrialReport {
        let mut o = env.reset(seed);
        let mut trial = self.begin_trial(&*env, &o);
        let mut act = vec![0.0; env.act_dim()];
        let mut next = vec![0.0; o.len()];
        loop {
            self.act(&trial, &o, &mut act);
            let info = env.step_into(&act, &mut next);
            let out = self.observe(
                &mut trial,
                &o,
                &act,
                &next,
                info.terminated || info.truncated,
            );
            o.copy_from_slice(&next);
            if out.over() {
                break;
            }
        }
        self.end_trial(trial)
    }

    /// Trains every component between trials ([`Learner::train`]) and publishes.
    pub fn train(&mut self) {
        self.learner.train(&mut self.rng);
        self.acting = self.learner.snapshot();
    }

    /// The learner.
    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    /// The snapshot acting reads now.
    pub fn acting(&self) -> &ActSnapshot {
        &self.acting
    }

    /// The scheduler's probabilities per task.
    pub fn probabilities(&self) -> Vec<f32> {
        self.learner.probabilities()
    }

    /// Success rate per task (eq. 3.4).
    pub fn success_rates(&self) -> Vec<f32> {
        self.learner.success_rates()
    }

    /// Overall competence (eq. 3.24).
    pub fn competence(&self) -> f32 {
        self.learner.competence()
    }

    /// The planner's matrix B (row `k`: `[B_{k,S}, B_{k,0}, …]`).
    pub fn planner_matrix(&self) -> Vec<f32> {
        self.learner.planner_matrix()
    }

    /// The scheduler.
    pub fn scheduler(&self) -> &Scheduler {
        self.learner.scheduler()
    }

    /// Environment steps taken so far.
    pub fn env_steps(&self) -> u64 {
        self.learner.env_steps()
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::cwyc::{GoalNetConfig, SacConfig, SurpriseConfig};
    use std::sync::{mpsc, Arc, Mutex};

    fn tiny() -> CwycConfig {
        CwycConfig {
            sac: SacConfig {
                layer_size: 16,
                batch_size: 16,
                train_iterations: 5,
                ..SacConfig::default()
            },
            surprise: SurpriseConfig {
                layers: 2,
                layer_size: 16,
                train_iterations: 10,
                warmup: 20,
                ..SurpriseConfig::default()
            },
            goals: GoalNetConfig {
                train_iterations: 5,
                ..GoalNetConfig::default()
            },
            ..CwycConfig::default()
        }
    }

    /// A sub-task whose sub-goal already holds when it becomes active is dropped from the
    /// chain (with `skip_reached`): the oracle's locomotion sub-goal for the forklift is
    /// the forklift's position, so with the robot already there the chain is the forklift
    /// alone.
    #[test]
    fn a_sub_goal_that_already_holds_drops_its_sub_task() {
        let mut env = foresight_envs::make("warehouse:arena=4,grab=1,max_steps=50").unwrap();
        let o = env.reset(3);
        for (skip, want) in [(false, vec![0, 1]), (true, vec![0, 1])] {
            let cfg = CwycConfig {
                planning: crate::cwyc::Planning::Oracle(crate::cwyc::OracleGraph::warehouse()),
                skip_reached: skip,
                ..tiny()
            };
            let mut agent = CwycAgent::new(env.as_ref(), &cfg, 0).unwrap();
            let t = agent.begin_trial_with(&o, 50, 1, &[0.0, 0.0]).unwrap();
            assert_eq!(t.chain(), want.as_slice(), "robot away, skip {skip}");
            let mut at = o.clone();
            (at[0], at[1]) = (o[2], o[3]);
            let t = agent.begin_trial_with(&at, 50, 1, &[0.0, 0.0]).unwrap();
            let want: &[usize] = if skip { &[1] } else { &[0, 1] };
            assert_eq!(t.chain(), want, "robot at the forklift, skip {skip}");
            assert_eq!(t.task(), want[0]);
        }
    }

    /// A learned sub-goal farther than δ is moved δ beyond, along the line from the entity
    /// (with `goals.aim_beyond`), so the sub-task ends at the proposed point; the oracle's
    /// (the forklift's position) is left as it is.
    #[test]
    fn learned_sub_goals_are_aimed_beyond_by_delta() {
        let mut env = foresight_envs::make("warehouse:arena=4,grab=1,max_steps=50").unwrap();
        let o = env.reset(3);
        for aim in [false, true] {
            let mut cfg = tiny();
            cfg.goals.aim_beyond = aim;
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let mut l = Learner::new(env.as_ref(), &cfg, &mut rng).unwrap();
            // G_{robot→forklift}: the robot's coordinates coincide with the forklift's.
            let g = &mut l.goal_nets[1];
            g.clear(1.0);
            g.set_pair(0, 2, [1.0, -1.0, 0.0]);
            g.set_pair(1, 3, [1.0, -1.0, 0.0]);
            let got = l.snapshot().sub_goal(&[0, 1], 0, &o, &[0.0, 0.0]);
            let (dx, dy) = (o[2] - o[0], o[3] - o[1]);
            let d = (dx * dx + dy * dy).sqrt();
            assert!(d > 2.0, "the reset puts the forklift away from the robot");
            let s = if aim { 1.0 + cfg.delta / d } else { 1.0 };
            let want = [o[0] + s * dx, o[1] + s * dy];
            assert!(
                (got[0] - want[0]).abs() < 0.05 && (got[1] - want[1]).abs() < 0.05,
                "aim {aim}: sub-goal {got:?}, want {want:?}"
            );
            l.cfg.planning = crate::cwyc::Planning::Oracle(crate::cwyc::OracleGraph::warehouse());
            let oracle = l.snapshot().sub_goal(&[0, 1], 0, &o, &[0.0, 0.0]);
            assert_eq!(oracle, o[2..4], "aim {aim}");
        }
    }

    /// Alg. 1 written as one loop over the learner's own components, the way trials ran
    /// before acting and learning were split: the reference the step API must reproduce.
    fn reference_trial(agent: &mut CwycAgent, env: &mut dyn Env, seed: u64) -> TrialReport {
        let l = &mut agent.learner;
        let rng = &mut agent.rng;
        let k = l.dims.len();
        let t_max = env.max_episode_steps();
        let delta = l.cfg.delta;
        let mut o = env.reset(seed);
        let n = o.len();
        l.detector.gate(l.model.settled());
        l.detector.start_trial();
        let final_task = l.scheduler.sample(rng);
        let mut goal = vec![0.0; l.dims[final_task].len()];
        env.sample_goal(final_task, &o, rng, &mut goal);
        let mut chain = l.planner.chain(final_task, rng);
        let sub_goal_of = |l: &Learner, chain: &mut Vec<usize>, idx: usize, obs: &[f32]| loop {
            let g: Vec<f32> = if idx + 1 == chain.len() {
                goal.clone()
            } else {
                let free: Vec<usize> = chain[..=idx]
                    .iter()
                    .flat_map(|&t| l.dims[t].iter().copied())
                    .collect();
                l.goal_nets[chain[idx] * k + chain[idx + 1]].sub_goal(
                    obs,
                    &free,
                    &l.dims[chain[idx]],
                    delta,
                )
            };
            if idx + 1 < chain.len() && reached(obs, &l.dims[chain[idx]], &g, delta) {
                chain.remove(idx);
            } else {
                break g;
            }
        };
        let mut sub_goal = sub_goal_of(l, &mut chain, 0, &o);
        let (mut idx, mut pred, mut cur) = (0usize, START, chain[0]);
        let mut sub_start = 0u32;
        let mut obs_hist: Vec<f32> = Vec::new();
        let mut running: Vec<usize> = Vec::new();
        let mut act_hist: Vec<f32> = Vec::new();
        let mut surprise_hist: Vec<bool> = Vec::new();
        let mut switches: Vec<(usize, usize, usize)> = Vec::new();
        let mut solved = Vec::new();
        let mut act = vec![0.0; env.act_dim()];
        let mut next = vec![0.0; n];
        let mut errors = vec![0.0; k];
        let mut surprised = vec![false; k];
        let (mut success, mut steps) = (false, 0u32);
        for t in 0..t_max {
            l.skills[cur].act(&o, &sub_goal, false, rng, &mut agent.scratch, &mut act);
            let info = env.step_into(&act, &mut next);
            let done = reached(&next, &l.dims[cur], &sub_goal, delta);
            let r = l.skills[cur].reward(&next, &sub_goal);
            l.skills[cur].push(&o, &sub_goal, &act, r, &next, done);
            l.model.push(&o, &act, &next);
            l.model.errors(&o, &act, &next, &mut errors);
            l.detector.observe(&errors, &mut surprised);
            obs_hist.extend_from_slice(&o);
            act_hist.extend_from_slice(&act);
            running.push(cur);
            surprise_hist.extend_from_slice(&surprised);
            o.copy_from_slice(&next);
            steps = t + 1;
            if done {
                l.planner.record(pred, cur, steps - sub_start, t_max);
                solved.push(cur);
                if idx + 1 == chain.len() {
                    success = true;
                    break;
                }
                pred = cur;
                idx += 1;
                sub_goal = sub_goal_of(l, &mut chain, idx, &o);
                cur = chain[idx];
                switches.push((steps as usize, pred, cur));
                sub_start = steps;
            }
            if info.terminated || info.truncated {
                break;
            }
        }
        if !success {
            l.planner.record(pred, cur, t_max, t_max);
        }
        l.env_steps += steps as u64;
        l.competence.record(final_task, success);
        let tr = Trajectory {
            obs: &obs_hist,
            last: &o,
            act: &act_hist,
            running: &running,
        };
        relabel(
            &mut l.skills,
            &l.dims,
            delta,
            &tr,
            &l.cfg.her,
            &mut l.her_rng,
        );
        let trial_surprised: Vec<bool> = (0..k)
            .map(|tk| surprise_hist.iter().skip(tk).step_by(k).any(|&s| s))
            .collect();
        let mut progress = vec![0.0; k];
        l.competence.progress_all(&mut progress);
        l.scheduler.update(&progress, &trial_surprised);
        let mut pairs = Vec::new();
        for (t, &run) in running.iter().enumerate() {
            for tk in 0..k {
                if surprise_hist[t * k + tk] && !pairs.contains(&(run, tk)) {
                    pairs.push((run, tk));
                }
            }
        }
        l.planner.end_trial(&pairs);
        let steps_n = running.len();
        let acts_for: Vec<Vec<bool>> = (0..k)
            .map(|from| {
                (0..steps_n)
                    .map(|t| {
                        let next = if t + 1 < steps_n {
                            &obs_hist[(t + 1) * n..(t + 2) * n]
                        } else {
                            &o[..]
                        };
                        let moved = l.dims[from].iter().any(|&d| obs_hist[t * n + d] != next[d]);
                        running[t] == from || l.cfg.goals.credit_moved && moved
                    })
                    .collect()
            })
            .collect();
        let mut r = Vec::new();
        for (from, acts) in acts_for.iter().enumerate() {
            if !acts.contains(&true) {
                continue;
            }
            for tk in (0..k).filter(|&tk| tk != from) {
                let surprise_k: Vec<bool> = (0..steps_n)
                    .map(|t| acts[t] && surprise_hist[t * k + tk])
                    .collect();
                let switch = switches
                    .iter()
                    .find(|&&(_, f, to)| f == from && to == tk)
                    .map(|&(s, _, _)| s);
                let success_k = switch.is_some() && solved.contains(&tk);
                let keep = targets(switch, success_k, &surprise_k, &mut r);
                l.goal_nets[from * k + tk].add_trial(&obs_hist, &r, keep);
            }
        }
        agent.acting = agent.learner.snapshot();
        TrialReport {
            final_task,
            goal,
            chain,
            solved,
            success,
            steps,
            surprised: trial_surprised,
            last_obs: o,
        }
    }

    /// The step API reproduces the one-loop trials for a seed: the same reports, the same
    /// scheduler, planner and success rates, trial after trial with training between.
    #[test]
    fn run_trial_on_the_step_api_matches_the_one_loop_trial() {
        let mut env_a = foresight_envs::make("warehouse:max_steps=120").unwrap();
        let mut env_b = foresight_envs::make("warehouse:max_steps=120").unwrap();
        let mut a = CwycAgent::new(env_a.as_ref(), &tiny(), 11).unwrap();
        let mut b = CwycAgent::new(env_b.as_ref(), &tiny(), 11).unwrap();
        for trial in 0..10u64 {
            let ra = a.run_trial(env_a.as_mut(), trial);
            let rb = reference_trial(&mut b, env_b.as_mut(), trial);
            assert_eq!(ra, rb, "trial {trial}");
            a.train();
            b.train();
            assert_eq!(a.probabilities(), b.probabilities());
            assert_eq!(a.planner_matrix(), b.planner_matrix());
            assert_eq!(a.success_rates(), b.success_rates());
            assert_eq!(a.env_steps(), b.env_steps());
        }
    }

    /// A trial driven from outside: a client-given task and goal are checked, the active
    /// sub-task follows the chain, and the trial is complete only with all its transitions.
    #[test]
    fn client_goals_are_checked_and_trials_complete_with_their_transitions() {
        let mut env = foresight_envs::make("warehouse:max_steps=30").unwrap();
        let mut agent = CwycAgent::new(env.as_ref(), &tiny(), 3).unwrap();
        let o = env.reset(0);
        assert_eq!(
            agent.begin_trial_with(&o, 30, 9, &[0.0, 0.0]).unwrap_err(),
            CwycError::UnknownTask(9, 5)
        );
        assert!(matches!(
            agent.begin_trial_with(&o, 30, 1, &[0.0]),
            Err(CwycError::GoalLength {
                task: 1,
                expected: 2,
                got: 1
            })
        ));
        // A goal far outside the arena: never reached, the trial runs to its limit.
        let mut trial = agent.begin_trial_with(&o, 30, 0, &[1e3, 1e3]).unwrap();
        assert_eq!(trial.final_task(), 0);
        assert_eq!(trial.chain().last(), Some(&0));
        let mut obs = o.clone();
        let mut act = vec![0.0; env.act_dim()];
        let mut next = vec![0.0; obs.len()];
        let snap = agent.acting().clone();
        let mut steps = Vec::new();
        for t in 0..30 {
            assert!(trial.chain().contains(&trial.task()));
            agent.act(&trial, &obs, &mut act);
            env.step_into(&act, &mut next);
            // The act side advances on observations; the transitions come later.
            let out = snap.advance(&mut trial, &next, false);
            assert_eq!(out.over(), t == 29);
            steps.push((obs.clone(), act.clone(), next.clone()));
            obs.copy_from_slice(&next);
        }
        for (o, a, n) in &steps {
            assert!(!trial.complete());
            trial.record(o, a, n);
        }
        assert!(trial.complete());
        let rep = agent.end_trial(trial);
        assert!(!rep.success);
        assert_eq!(rep.steps, 30);
        assert_eq!(agent.learner().trials(), 1);
    }

    /// Acting reads a published snapshot: while the learner is locked by a training step,
    /// trials begin and act on the last snapshot, and the next publication swaps in
    /// without disturbing a snapshot held by an act in flight.
    #[test]
    fn acting_does_not_wait_for_training() {
        let mut env = foresight_envs::make("warehouse:max_steps=50").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut learner = Learner::new(env.as_ref(), &tiny(), &mut rng).unwrap();
        let served = Arc::new(arc_swap::ArcSwap::from_pointee(learner.snapshot()));
        let learner = Arc::new(Mutex::new(learner));
        let (locked_tx, locked_rx) = mpsc::channel();
        let (release_tx, release_rx) = mpsc::channel::<()>();
        let trainer = {
            let (learner, served) = (learner.clone(), served.clone());
            std::thread::spawn(move || {
                let mut l = learner.lock().unwrap();
                locked_tx.send(()).unwrap();
                // Hold the learner as a long training job would until acting is done.
                release_rx.recv().unwrap();
                let mut rng = ChaCha8Rng::seed_from_u64(2);
                l.train(&mut rng);
                served.store(Arc::new(l.snapshot()));
            })
        };
        locked_rx.recv().unwrap();
        let held = served.load_full();
        let o = env.reset(0);
        let mut act = vec![0.0; env.act_dim()];
        let mut scratch = ActScratch::default();
        let mut r = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20 {
            let snap = served.load();
            let mut trial =
                snap.begin_trial(&o, 50, &mut r, |t, o, rng, g| env.sample_goal(t, o, rng, g));
            snap.act(&trial, &o, &mut r, &mut scratch, &mut act);
            snap.advance(&mut trial, &o, false);
        }
        assert!(
            learner.try_lock().is_err(),
            "the learner was busy throughout"
        );
        release_tx.send(()).unwrap();
        trainer.join().unwrap();
        assert_eq!(held.version(), 1);
        assert_eq!(served.load().version(), 2);
    }

    /// A few short Warehouse trials: every trial plans a chain ending in its final task,
    /// stops exactly when the final goal is reached, and feeds scheduler, planner and
    /// success rates consistently.
    #[test]
    fn trials_keep_the_books_on_warehouse() {
        let mut env = foresight_envs::make("warehouse:max_steps=150").unwrap();
        let mut agent = CwycAgent::new(env.as_ref(), &tiny(), 7).unwrap();
        let mut attempts = [0u32; 5];
        let mut successes = [0u32; 5];
        let mut total = 0u64;
        for trial in 0..8u64 {
            let rep = agent.run_trial(env.as_mut(), trial);
            agent.train();
            assert_eq!(*rep.chain.last().unwrap(), rep.final_task);
            assert_eq!(rep.goal.len(), 2);
            let at_goal = reached(
                &rep.last_obs,
                &[2 * rep.final_task, 2 * rep.final_task + 1],
                &rep.goal,
                1.0,
            );
            assert_eq!(rep.success, at_goal, "{rep:?}");
            assert!(rep.success || rep.steps == 150);
            assert!(rep.solved.iter().all(|t| rep.chain.contains(t)));
            attempts[rep.final_task] += 1;
            successes[rep.final_task] += rep.success as u32;
            total += rep.steps as u64;
        }
        assert_eq!(agent.env_steps(), total);
        for t in 0..5 {
            assert_eq!(agent.learner.competence.attempts(t), attempts[t] as u64);
            let sr = agent.success_rates()[t];
            assert!(sr <= successes[t] as f32 / 10.0 + 1e-6);
        }
        let p = agent.probabilities();
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        for row in agent.planner_matrix().chunks(6) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        }
        assert_eq!(agent.scheduler().trials(), 8);
    }

    /// Calibration of small configurations: prints competence and success rates over
    /// trials (`FORESIGHT_CWYC_PROBE` = a `CwycConfig` JSON, `…_TRIALS`, `…_STEPS`).
    #[test]
    #[ignore = "calibration probe, prints only"]
    fn quick_learning_probe() {
        let var = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.into());
        let cfg: CwycConfig = serde_json::from_str(&var("FORESIGHT_CWYC_PROBE", "{}")).unwrap();
        let trials: u64 = var("FORESIGHT_CWYC_PROBE_TRIALS", "200").parse().unwrap();
        let steps = var("FORESIGHT_CWYC_PROBE_STEPS", "100");
        let mut env = foresight_envs::make(&format!("warehouse:max_steps={steps}")).unwrap();
        let mut agent = CwycAgent::new(env.as_ref(), &cfg, 3).unwrap();
        let t0 = std::time::Instant::now();
        for t in 0..trials {
            agent.run_trial(env.as_mut(), t);
            agent.train();
            if (t + 1) % 20 == 0 {
                eprintln!(
                    "{:4} trials {:7} steps {:6.1}s: competence {:.3} rates {:?} p {:?}",
                    t + 1,
                    agent.env_steps(),
                    t0.elapsed().as_secs_f64(),
                    agent.competence(),
                    agent.success_rates(),
                    agent.probabilities()
                );
            }
        }
    }

    /// A learner restored from its checkpoint takes the next trial as the uninterrupted one
    /// does: the same final task, chain, goal and actions, and the same books afterwards
    /// (the settled surprise gate and the hindsight RNG included). Replay and optimiser
    /// moments are not checkpointed, so only training after the restore may differ.
    #[test]
    fn a_restored_learner_takes_the_next_trial_like_the_uninterrupted_one() {
        let mut env = foresight_envs::make("warehouse:max_steps=40").unwrap();
        let mut cfg = tiny();
        cfg.surprise.settle_updates = 20;
        let mut agent = CwycAgent::new(env.as_ref(), &cfg, 5).unwrap();
        let mut seed = 0;
        while !agent.learner.model.settled() && seed < 100 {
            agent.run_trial(env.as_mut(), seed);
            agent.train();
            seed += 1;
        }
        assert!(
            agent.learner.model.settled(),
            "the forward model never settled"
        );
        let ck = agent.learner.state();
        let mut restored =
            Learner::new(env.as_ref(), &cfg, &mut ChaCha8Rng::seed_from_u64(99)).unwrap();
        assert!(!restored.model.settled());
        assert_ne!(restored.state(), ck);
        restored.load_state(&ck).unwrap();
        assert_eq!(restored.state(), ck);
        assert!(restored.model.settled());

        let mut learners = [&mut agent.learner, &mut restored];
        let mut reports = Vec::new();
        let mut actions = Vec::new();
        for l in learners.iter_mut() {
            let snap = l.snapshot();
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut obs = env.reset(1234);
            let mut trial =
                snap.begin_trial(&obs, 40, &mut rng, |t, o, r, g| env.sample_goal(t, o, r, g));
            let (mut act, mut next) = (vec![0.0; 2], vec![0.0; obs.len()]);
            let mut acts = Vec::new();
            while !trial.outcome().over() {
                snap.act(&trial, &obs, &mut rng, &mut ActScratch::default(), &mut act);
                env.step_into(&act, &mut next);
                trial.record(&obs, &act, &next);
                snap.advance(&mut trial, &next, false);
                acts.extend_from_slice(&act);
                obs.copy_from_slice(&next);
            }
            actions.push(acts);
            reports.push(l.end_trial(trial));
        }
        assert_eq!(actions[0], actions[1]);
        assert_eq!(reports[0], reports[1]);
        assert_eq!(learners[0].state(), learners[1].state());
    }

    #[test]
    fn an_environment_without_task_spaces_is_refused() {
        let env = foresight_envs::make("pendulum").unwrap();
        assert!(matches!(
            CwycAgent::new(env.as_ref(), &CwycConfig::default(), 0),
            Err(CwycError::NoTaskSpaces(_))
        ));
    }
}
