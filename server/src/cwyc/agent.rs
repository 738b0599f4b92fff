//! One CWYC learner in-process (Alg. 1): picks the final task and goal, plans the chain,
//! proposes sub-goals, runs the skills through a trial on an [`Env`], feeds every component
//! and trains them between trials. No Zenoh, no files; the daemon's agent and trainer jobs
//! are a later layer over this.

use foresight_envs::Env;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::baseline::Planning;
use super::goal_proposal::targets;
use super::her::{relabel, Trajectory};
use super::sac::{reached, ActScratch};
use super::task_planner::START;
use super::{
    Competence, CwycConfig, ForwardModel, GoalNet, SacSkill, Scheduler, SurpriseDetector,
    TaskPlanner,
};

mod eval;

/// Why an agent cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CwycError {
    /// The environment declares no task spaces.
    #[error("environment {0:?} has no task spaces; CWYC needs at least one")]
    NoTaskSpaces(String),
    /// A task space's coordinates lie outside the observation.
    #[error("task space {0} names coordinate {1}, beyond the observation's {2}")]
    BadTaskSpace(usize, usize, usize),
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

/// The whole learner.
pub struct CwycAgent {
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
    rng: ChaCha8Rng,
    scratch: ActScratch,
    env_steps: u64,
}

impl CwycAgent {
    /// An agent for `env`'s task spaces, seeded.
    pub fn new(env: &dyn Env, cfg: &CwycConfig, seed: u64) -> Result<Self, CwycError> {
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
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let skills = dims
            .iter()
            .map(|d| SacSkill::new(&ol, &oh, d, &al, &ah, &cfg.sac, &mut rng))
            .collect();
        let model = ForwardModel::new(&ol, &oh, &al, &ah, dims.clone(), &cfg.surprise, &mut rng);
        let goal_nets = (0..k * k)
            .map(|_| GoalNet::new(&ol, &oh, &cfg.goals, &mut rng))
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
            rng,
            scratch: ActScratch::default(),
            env_steps: 0,
        })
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
        if let Planning::Oracle(g) = &self.cfg.planning {
            if let Some(goal) = g.sub_goal(&self.dims, l, next, obs) {
                return goal;
            }
        }
        let free: Vec<usize> = chain[..=idx]
            .iter()
            .flat_map(|&t| self.dims[t].iter().copied())
            .collect();
        let mut star = vec![0.0; obs.len()];
        self.goal_nets[l * k + next].propose(obs, &free, &mut star);
        self.dims[l].iter().map(|&d| star[d]).collect()
    }

    /// Runs one trial on `env` (reset with `seed`) and updates the statistics of the
    /// scheduler, the planner, the success rates and the goal networks' data. Training is
    /// [`CwycAgent::train`].
    pub fn run_trial(&mut self, env: &mut dyn Env, seed: u64) -> TrialReport {
        let k = self.dims.len();
        let t_max = env.max_episode_steps();
        let delta = self.cfg.delta;
        let mut o = env.reset(seed);
        let n = o.len();
        self.detector.gate(self.model.settled());
        self.detector.start_trial();
        let final_task = self.scheduler.sample(&mut self.rng);
        let mut goal = vec![0.0; self.dims[final_task].len()];
        env.sample_goal(final_task, &o, &mut self.rng, &mut goal);
        let chain = match &self.cfg.planning {
            Planning::Learned => self.planner.chain(final_task, &mut self.rng),
            Planning::Oracle(g) => g.chain(final_task),
            Planning::Flat => vec![final_task],
        };
        let (mut idx, mut pred, mut cur) = (0usize, START, chain[0]);
        let mut sub_goal = self.sub_goal(&chain, 0, &o, &goal);
        let mut sub_start = 0u32;
        let mut obs_hist: Vec<f32> = Vec::with_capacity(n * t_max.min(1 << 16) as usize);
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
            self.skills[cur].act(
                &o,
                &sub_goal,
                false,
                &mut self.rng,
                &mut self.scratch,
                &mut act,
            );
            let info = env.step_into(&act, &mut next);
            let done = reached(&next, &self.dims[cur], &sub_goal, delta);
            let r = self.skills[cur].reward(&next, &sub_goal);
            self.skills[cur].push(&o, &sub_goal, &act, r, &next, done);
            self.model.push(&o, &act, &next);
            self.model.errors(&o, &act, &next, &mut errors);
            self.detector.observe(&errors, &mut surprised);
            if !self.cfg.surprise_enabled {
                surprised.iter_mut().for_each(|s| *s = false);
            }
            obs_hist.extend_from_slice(&o);
            act_hist.extend_from_slice(&act);
            running.push(cur);
            surprise_hist.extend_from_slice(&surprised);
            o.copy_from_slice(&next);
            steps = t + 1;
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
                sub_goal = self.sub_goal(&chain, idx, &o, &goal);
            }
            if info.terminated || info.truncated {
                break;
            }
        }
        if !success {
            self.planner.record(pred, cur, t_max, t_max);
        }
        self.env_steps += steps as u64;
        self.competence.record(final_task, success);
        let tr = Trajectory {
            obs: &obs_hist,
            last: &o,
            act: &act_hist,
            running: &running,
        };
        relabel(
            &mut self.skills,
            &self.dims,
            delta,
            &tr,
            &self.cfg.her,
            &mut self.rng,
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

        // Goal-network data for every pair whose first task ran (eq. 3.16–3.17).
        let mut ran: Vec<usize> = running.clone();
        ran.sort_unstable();
        ran.dedup();
        let mut r = Vec::new();
        let mut surprise_k = Vec::with_capacity(running.len());
        for &l in &ran {
            for tk in (0..k).filter(|&tk| tk != l) {
                surprise_k.clear();
                surprise_k.extend(
                    running
                        .iter()
                        .enumerate()
                        .map(|(t, &run)| run == l && surprise_hist[t * k + tk]),
                );
                let switch = switches
                    .iter()
                    .find(|&&(_, from, to)| from == l && to == tk)
                    .map(|&(s, _, _)| s);
                let success_k = switch.is_some() && solved.contains(&tk);
                let keep = targets(switch, success_k, &surprise_k, &mut r);
                self.goal_nets[l * k + tk].add_trial(&obs_hist, &r, keep);
            }
        }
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

    /// Trains every component between trials (Alg. 1 lines 15–18): each skill with data,
    /// the forward model, and the goal networks that hold both classes.
    pub fn train(&mut self) {
        for s in &mut self.skills {
            s.train(&mut self.rng);
        }
        self.model.train(&mut self.rng);
        if !self.cfg.planning.learns_goals() {
            return;
        }
        for g in &mut self.goal_nets {
            let (p, q) = g.samples();
            if p > 0 && q > 0 {
                g.train(&mut self.rng);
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

    /// Environment steps taken so far.
    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cwyc::{GoalNetConfig, SacConfig, SurpriseConfig};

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
            assert_eq!(agent.competence.attempts(t), attempts[t] as u64);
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

    #[test]
    fn an_environment_without_task_spaces_is_refused() {
        let env = foresight_envs::make("pendulum").unwrap();
        assert!(matches!(
            CwycAgent::new(env.as_ref(), &CwycConfig::default(), 0),
            Err(CwycError::NoTaskSpaces(_))
        ));
    }
}
