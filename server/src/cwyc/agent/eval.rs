//! Evaluation trials: the agent's current behaviour on a given final task, without
//! learning (deterministic skills, nothing recorded), for competence curves that do not
//! depend on which tasks the scheduler happened to pick.

use foresight_envs::Env;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::super::sac::ActScratch;
use super::{CwycAgent, StepOutcome};

impl CwycAgent {
    /// One trial of `final_task` on `env` reset with `seed` (goal and chain drawn from
    /// `seed` too) on the published [`ActSnapshot`](super::ActSnapshot): the chain it would
    /// plan, each skill's mean action. Whether the final goal was reached. Changes nothing
    /// in the agent.
    pub fn evaluate(&self, env: &mut dyn Env, final_task: usize, seed: u64) -> bool {
        let s = &self.acting;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e7a1);
        let mut o = env.reset(seed);
        let mut goal = vec![0.0; s.dims[final_task].len()];
        env.sample_goal(final_task, &o, &mut rng, &mut goal);
        let Ok(mut trial) =
            s.begin_trial_with(&o, env.max_episode_steps(), final_task, &goal, &mut rng)
        else {
            return false;
        };
        let mut scratch = ActScratch::default();
        let mut act = vec![0.0; env.act_dim()];
        let mut next = vec![0.0; o.len()];
        loop {
            s.actors[trial.task()].act(
                &o,
                trial.sub_goal(),
                true,
                &mut rng,
                &mut scratch,
                &mut act,
            );
            let info = env.step_into(&act, &mut next);
            match s.advance(&mut trial, &next, info.terminated || info.truncated) {
                StepOutcome::Success => return true,
                StepOutcome::Ended => return false,
                _ => std::mem::swap(&mut o, &mut next),
            }
        }
    }
}
