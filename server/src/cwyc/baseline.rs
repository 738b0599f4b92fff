//! How the task chain and the sub-goals are chosen: learned (CWYC), by an oracle (the known
//! dependency graph of Fig. 3.11 and its sub-goals, Fig. 3.12–3.13), or not at all (flat
//! goal-conditioned SAC on the final task). The other baselines are fields elsewhere:
//! without surprise `CwycConfig::surprise_enabled`, a uniform scheduler
//! `SchedulerConfig::uniform`.

use serde::{Deserialize, Serialize};

/// The source of task chains and sub-goals.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Planning {
    /// The task planner B and the goal-proposal networks (CWYC).
    #[default]
    Learned,
    /// A known dependency graph; the sub-goal of `ℓ` before `k` puts `ℓ`'s entity where
    /// `k`'s is (CWYC-oracle).
    Oracle(OracleGraph),
    /// The final task alone, no sub-goals, no goal networks (flat SAC).
    Flat,
}

impl Planning {
    /// Whether the goal-proposal networks are used (and so trained).
    pub fn learns_goals(&self) -> bool {
        matches!(self, Planning::Learned)
    }
}

/// A dependency tree: each task's one prerequisite (if any).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OracleGraph {
    /// `prerequisite[k]`: the task that must be solved right before `k`.
    pub prerequisite: Vec<Option<usize>>,
}

impl OracleGraph {
    /// Warehouse's graph (Fig. 3.11): locomotion before forklift and cone, forklift before
    /// anvil, the drone alone.
    pub fn warehouse() -> Self {
        Self {
            prerequisite: vec![None, Some(0), Some(1), Some(0), None],
        }
    }

    /// The chain ending in `final_task`, prerequisites first (a cycle is cut where a task
    /// would repeat).
    pub fn chain(&self, final_task: usize) -> Vec<usize> {
        let mut chain = vec![final_task];
        let mut cur = final_task;
        while let Some(Some(p)) = self.prerequisite.get(cur) {
            if chain.contains(p) {
                break;
            }
            chain.push(*p);
            cur = *p;
        }
        chain.reverse();
        chain
    }

    /// The sub-goal for task `l` (coordinates `dims[l]`) run before `next`: where `next`'s
    /// entity is in `obs`. `None` when the two task spaces differ in size.
    pub fn sub_goal(
        &self,
        dims: &[Vec<usize>],
        l: usize,
        next: usize,
        obs: &[f32],
    ) -> Option<Vec<f32>> {
        (dims[l].len() == dims[next].len()).then(|| dims[next].iter().map(|&d| obs[d]).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warehouse_oracle_chains_and_sub_goals() {
        let g = OracleGraph::warehouse();
        assert_eq!(g.chain(0), vec![0]);
        assert_eq!(g.chain(1), vec![0, 1]);
        assert_eq!(g.chain(2), vec![0, 1, 2]);
        assert_eq!(g.chain(3), vec![0, 3]);
        assert_eq!(g.chain(4), vec![4]);
        let cyclic = OracleGraph {
            prerequisite: vec![Some(1), Some(0)],
        };
        assert_eq!(cyclic.chain(0), vec![1, 0]);
        let dims: Vec<Vec<usize>> = (0..5).map(|t| vec![2 * t, 2 * t + 1]).collect();
        let obs: Vec<f32> = (0..10).map(|i| i as f32).collect();
        assert_eq!(g.sub_goal(&dims, 0, 1, &obs), Some(vec![2.0, 3.0]));
        assert_eq!(g.sub_goal(&dims, 1, 2, &obs), Some(vec![4.0, 5.0]));
        let spec: Planning =
            serde_json::from_str(r#"{"oracle": {"prerequisite": [null, 0, 1, 0, null]}}"#).unwrap();
        assert_eq!(spec, Planning::Oracle(g));
        assert_eq!(
            serde_json::from_str::<Planning>(r#""flat""#).unwrap(),
            Planning::Flat
        );
        assert!(Planning::Learned.learns_goals() && !Planning::Flat.learns_goals());
    }
}
