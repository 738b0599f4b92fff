//! Evaluation trials: the agent's current behaviour on a given final task, without
//! learning (deterministic skills, nothing recorded), for competence curves that do not
//! depend on which tasks the scheduler happened to pick.

use foresight_envs::Env;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::super::baseline::Planning;
use super::super::sac::{reached, ActScratch};
use super::CwycAgent;

impl CwycAgent {
    /// One trial of `final_task` on `env` reset with `seed` (goal and chain drawn from
    /// `seed` too): the chain the agent would plan, each skill's mean action. Whether the
    /// final goal was reached. Changes nothing in the agent.
    pub fn evaluate(&self, env: &mut dyn Env, final_task: usize, seed: u64) -> bool {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e7a1);
        let mut o = env.reset(seed);
        let mut goal = vec![0.0; self.dims[final_task].len()];
        env.sample_goal(final_task, &o, &mut rng, &mut goal);
        let chain = match &self.cfg.planning {
            Planning::Learned => self.planner.chain(final_task, &mut rng),
            Planning::Oracle(g) => g.chain(final_task),
            Planning::Flat => vec![final_task],
        };
        let mut idx = 0;
        let mut sub_goal = self.sub_goal(&chain, 0, &o, &goal);
        let mut scratch = ActScratch::default();
        let mut act = vec![0.0; env.act_dim()];
        let mut next = vec![0.0; o.len()];
        for _ in 0..env.max_episode_steps() {
            let cur = chain[idx];
            self.skills[cur].act(&o, &sub_goal, true, &mut rng, &mut scratch, &mut act);
            let info = env.step_into(&act, &mut next);
            std::mem::swap(&mut o, &mut next);
            if reached(&o, &self.dims[cur], &sub_goal, self.cfg.delta) {
                if idx + 1 == chain.len() {
                    return true;
                }
                idx += 1;
                sub_goal = self.sub_goal(&chain, idx, &o, &goal);
            }
            if info.terminated || info.truncated {
                break;
            }
        }
        false
    }
}
