//! Hindsight relabelling for the goal-conditioned skills (Andrychowicz et al. 2017, the
//! "future" strategy): after a trial, every transition is stored again with goals the trial
//! reached later. A choice beyond the thesis, which trains Warehouse's SAC skills on the
//! proposed goals alone: without it no skill sees a success within minutes of play.
//!
//! The running skill gets `future` relabelled copies of each of its transitions. With
//! `other_skills`, every other skill gets them too for the steps after which its entity
//! still moves (a skill learns from what the others did: the forklift skill from the robot
//! bumping into the forklift); steps after which the entity stays put would only teach
//! "already there".

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::sac::{reached, SacSkill};

/// Relabelling parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HerConfig {
    /// Relabelled copies per transition (0: none, the thesis' setting).
    pub future: usize,
    /// Whether the skills that did not run learn from the trial too.
    pub other_skills: bool,
}

impl Default for HerConfig {
    fn default() -> Self {
        Self {
            future: 4,
            other_skills: true,
        }
    }
}

/// One trial's transitions: `obs` holds the `T` observations before each step, `last` the
/// one after the last step, `act` the actions, `running` the skill of each step.
pub struct Trajectory<'a> {
    /// Observations before each step (`T × n`).
    pub obs: &'a [f32],
    /// The observation after the last step.
    pub last: &'a [f32],
    /// Actions (`T × a`, environment bounds).
    pub act: &'a [f32],
    /// The skill that chose each step's action.
    pub running: &'a [usize],
}

impl Trajectory<'_> {
    fn next(&self, t: usize) -> &[f32] {
        let n = self.last.len();
        if t + 1 < self.running.len() {
            &self.obs[(t + 1) * n..(t + 2) * n]
        } else {
            self.last
        }
    }
}

/// Pushes the relabelled transitions of `tr` into `skills` (task space `dims[s]` of skill
/// `s`, goals reached within `delta`). Returns the number of transitions stored.
pub fn relabel(
    skills: &mut [SacSkill],
    dims: &[Vec<usize>],
    delta: f32,
    tr: &Trajectory<'_>,
    cfg: &HerConfig,
    rng: &mut impl Rng,
) -> usize {
    let steps = tr.running.len();
    if cfg.future == 0 || steps == 0 {
        return 0;
    }
    let n = tr.last.len();
    let a = tr.act.len() / steps;
    let mut goal = Vec::new();
    let mut moves_after = vec![false; steps + 1];
    let mut stored = 0;
    for (s, skill) in skills.iter_mut().enumerate() {
        let d = &dims[s];
        if cfg.other_skills {
            for t in (0..steps).rev() {
                let (o, x) = (&tr.obs[t * n..(t + 1) * n], tr.next(t));
                moves_after[t] = moves_after[t + 1] || d.iter().any(|&i| o[i] != x[i]);
            }
        }
        for (t, &moves) in moves_after.iter().enumerate().take(steps) {
            let own = tr.running[t] == s;
            if !(own || cfg.other_skills && moves) {
                continue;
            }
            let (o, x) = (&tr.obs[t * n..(t + 1) * n], tr.next(t));
            for _ in 0..cfg.future {
                let f = rng.random_range(t..steps);
                let reached_obs = tr.next(f);
                goal.clear();
                goal.extend(d.iter().map(|&i| reached_obs[i]));
                let r = skill.reward(x, &goal);
                let done = reached(x, d, &goal, delta);
                skill.push(o, &goal, &tr.act[t * a..(t + 1) * a], r, x, done);
                stored += 1;
            }
        }
    }
    stored
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::cwyc::SacConfig;

    fn skill(dims: &[usize]) -> SacSkill {
        let cfg = SacConfig {
            layer_size: 8,
            ..SacConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        SacSkill::new(&[-1.0; 4], &[1.0; 4], dims, &[-1.0], &[1.0], &cfg, &mut rng)
    }

    /// Three steps where skill 0 runs and moves coordinate 0 only: skill 0 gets `future`
    /// copies of each step, skill 1 (coordinate 1, never moving) none; then a trial where
    /// coordinate 1 moves at the first step only.
    #[test]
    fn future_goals_come_from_the_rest_of_the_trial() {
        let mut skills = vec![skill(&[0]), skill(&[1])];
        let dims = vec![vec![0], vec![1]];
        let obs = [0.0, 0.5, 0.0, 0.0, 0.1, 0.5, 0.0, 0.0, 0.2, 0.5, 0.0, 0.0];
        let last = [0.3, 0.5, 0.0, 0.0];
        let tr = Trajectory {
            obs: &obs,
            last: &last,
            act: &[0.1, 0.1, 0.1],
            running: &[0, 0, 0],
        };
        let cfg = HerConfig {
            future: 2,
            other_skills: true,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(relabel(&mut skills, &dims, 0.05, &tr, &cfg, &mut rng), 6);
        assert_eq!(skills[0].len(), 6);
        assert_eq!(skills[1].len(), 0);
        // Skill 1 learns from a trial in which its coordinate moves though skill 0 ran.
        let obs2 = [0.0, 0.5, 0.0, 0.0, 0.1, 0.6, 0.0, 0.0, 0.2, 0.6, 0.0, 0.0];
        let last2 = [0.3, 0.6, 0.0, 0.0];
        let tr2 = Trajectory {
            obs: &obs2,
            last: &last2,
            ..tr
        };
        let before = skills[1].len();
        relabel(&mut skills, &dims, 0.05, &tr2, &cfg, &mut rng);
        // It moved at step 0 only: step 0 is kept (2 copies), steps 1 and 2 are not.
        assert_eq!(skills[1].len() - before, 2);
        let none = HerConfig { future: 0, ..cfg };
        assert_eq!(relabel(&mut skills, &dims, 0.05, &tr2, &none, &mut rng), 0);
    }
}
