//! A fair queue in front of the compute pool: `act` queries are served by agent, least
//! recently served first.
//!
//! Every queued job spawns one pool task, but the task picks *which* job to run when it
//! starts, not when it was queued: the oldest job of the agent whose last job started
//! longest ago. So an agent with many slow acts queued holds another agent's act for at
//! most the planning step it is running on each pool thread, instead of for its whole
//! backlog (a FIFO pool would run the backlog first).

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

type Job = Box<dyn FnOnce() + Send>;

/// Idle agents remembered (for their last turn) before the oldest idle ones are forgotten.
const REMEMBERED_IDLE: usize = 256;

#[derive(Default)]
struct Lane {
    jobs: VecDeque<Job>,
    /// Tick of the last job started (0: never).
    last_started: u64,
}

#[derive(Default)]
struct State {
    lanes: HashMap<String, Lane>,
    tick: u64,
}

/// Least-recently-served-first by agent over one rayon pool.
#[derive(Clone, Default)]
pub struct FairQueue {
    state: Arc<Mutex<State>>,
}

impl FairQueue {
    /// Queues `job` for `agent` and spawns a pool task that will run the next job in turn.
    pub fn spawn(
        &self,
        pool: &rayon::ThreadPool,
        agent: &str,
        job: impl FnOnce() + Send + 'static,
    ) {
        {
            let mut st = self.state.lock().expect("fair queue");
            if !st.lanes.contains_key(agent) && st.lanes.len() >= REMEMBERED_IDLE {
                st.lanes.retain(|_, l| !l.jobs.is_empty());
            }
            st.lanes
                .entry(agent.to_string())
                .or_default()
                .jobs
                .push_back(Box::new(job));
        }
        let me = self.clone();
        pool.spawn(move || me.run_next());
    }

    /// Jobs queued and not started.
    pub fn queued(&self) -> usize {
        let st = self.state.lock().expect("fair queue");
        st.lanes.values().map(|l| l.jobs.len()).sum()
    }

    fn run_next(&self) {
        let job = {
            let mut st = self.state.lock().expect("fair queue");
            st.tick += 1;
            let tick = st.tick;
            let lane = st
                .lanes
                .values_mut()
                .filter(|l| !l.jobs.is_empty())
                .min_by_key(|l| l.last_started);
            lane.and_then(|l| {
                l.last_started = tick;
                l.jobs.pop_front()
            })
        };
        if let Some(job) = job {
            job();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;
    use std::time::Duration;

    #[test]
    fn a_backlog_of_one_agent_does_not_hold_another() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let fair = FairQueue::default();
        let (tx, rx) = mpsc::channel();
        // Block the only thread (once it runs the first job) until everything is queued.
        let (go_tx, go_rx) = mpsc::channel::<()>();
        let (started_tx, started_rx) = mpsc::channel::<()>();
        let t = tx.clone();
        fair.spawn(&pool, "slow", move || {
            started_tx.send(()).unwrap();
            go_rx.recv().unwrap();
            t.send("slow-0").unwrap();
        });
        started_rx.recv().unwrap();
        for i in 1..5 {
            let t = tx.clone();
            fair.spawn(&pool, "slow", move || {
                std::thread::sleep(Duration::from_millis(5));
                t.send(["slow-1", "slow-2", "slow-3", "slow-4"][i - 1])
                    .unwrap();
            });
        }
        let t = tx.clone();
        fair.spawn(&pool, "fast", move || t.send("fast").unwrap());
        assert_eq!(fair.queued(), 5, "one job is running");
        go_tx.send(()).unwrap();
        let order: Vec<&str> = (0..6).map(|_| rx.recv().unwrap()).collect();
        // FIFO would run the fast agent's act last; it runs as soon as the slow step ends.
        assert_eq!(order[..2], ["slow-0", "fast"]);
        assert_eq!(order.iter().filter(|s| s.starts_with("slow")).count(), 5);
        assert_eq!(fair.queued(), 0);
    }
}
