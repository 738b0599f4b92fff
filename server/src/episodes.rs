//! Planner memory of an agent's live episodes: taken for a step and put back after it,
//! ended by a terminal or truncated transition, and capped per agent and daemon-wide.
//!
//! An episode is *live* from its first `act` until a transition that ends it is
//! acknowledged, it stays idle longer than `planner.episode_idle_s`, or it is evicted.
//! Eviction is least recently used first: beyond `limits.max_live_episodes` episodes of one
//! agent the agent's oldest goes, beyond `limits.max_live_episodes_total` of the daemon the
//! daemon's oldest. An evicted episode's next step plans from scratch (as a first step
//! does); nothing else is lost. What an episode keeps is small (the shifted mean and
//! elites, see [`crate::planning::WorkspacePool`]); the caps bound it anyway, because the
//! number of episode ids a client may invent is not bounded.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

use crate::planning::EpisodeMemory;

/// Ended episode ids remembered, so that a step in flight when its episode ended does not
/// bring the episode back, and a resent terminal transition is not counted twice.
const REMEMBERED_ENDS: usize = 4096;

struct Entry {
    memory: EpisodeMemory,
    last_step: u32,
    last_used: Instant,
}

#[derive(Default)]
struct Inner {
    map: HashMap<u64, Entry>,
    ended: HashSet<u64>,
    ended_order: VecDeque<u64>,
}

impl Inner {
    fn oldest(&self) -> Option<(u64, Instant)> {
        self.map
            .iter()
            .map(|(&id, e)| (id, e.last_used))
            .min_by_key(|&(_, t)| t)
    }
}

#[derive(Default)]
struct Table {
    inner: Mutex<Inner>,
    evicted: AtomicU64,
}

impl Table {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().expect("episodes lock")
    }
}

/// The daemon-wide cap on live episodes, shared by the [`Episodes`] of every agent.
pub struct EpisodeCap {
    total: usize,
    live: AtomicUsize,
    tables: Mutex<Vec<Weak<Table>>>,
}

impl EpisodeCap {
    /// A cap of `total` live episodes over all agents (at least 1).
    pub fn new(total: u32) -> Arc<Self> {
        Arc::new(Self {
            total: total.max(1) as usize,
            live: AtomicUsize::new(0),
            tables: Mutex::new(Vec::new()),
        })
    }

    /// Live episodes of all agents now.
    pub fn live(&self) -> usize {
        self.live.load(Ordering::Relaxed)
    }

    /// Evicts the daemon's least recently used episodes while more than `total` are live.
    /// Takes one agent's lock at a time, so it may run while no lock is held only.
    fn enforce(&self) {
        while self.live() > self.total {
            let tables: Vec<Arc<Table>> = {
                let mut t = self.tables.lock().expect("episode tables");
                t.retain(|w| w.strong_count() > 0);
                t.iter().filter_map(Weak::upgrade).collect()
            };
            let victim = tables
                .iter()
                .filter_map(|t| t.lock().oldest().map(|(id, at)| (t, id, at)))
                .min_by_key(|&(_, _, at)| at);
            let Some((table, id, _)) = victim else { return };
            if table.lock().map.remove(&id).is_some() {
                self.live.fetch_sub(1, Ordering::Relaxed);
                table.evicted.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// One agent's live episodes (see the module docs).
pub struct Episodes {
    table: Arc<Table>,
    cap: Arc<EpisodeCap>,
    per_agent: usize,
    finished: AtomicU64,
}

impl Episodes {
    /// Episodes of one agent, at most `per_agent` live (at least 1), under the daemon's
    /// `cap`.
    pub fn new(per_agent: u32, cap: Arc<EpisodeCap>) -> Self {
        let table = Arc::new(Table::default());
        cap.tables
            .lock()
            .expect("episode tables")
            .push(Arc::downgrade(&table));
        Self {
            table,
            cap,
            per_agent: per_agent.max(1) as usize,
            finished: AtomicU64::new(0),
        }
    }

    /// Takes the memory of `episode` for planning its `step`: the kept one if the episode
    /// is live and `step` follows its last, else a fresh one (a first step, an unknown or
    /// evicted episode, or a step that went back). Episodes idle for longer than `idle` are
    /// dropped first. Step 0 of an ended episode id starts a new episode of that id.
    pub fn take(&self, episode: u64, step: u32, idle: Duration) -> EpisodeMemory {
        let now = Instant::now();
        let mut inner = self.table.lock();
        let before = inner.map.len();
        inner
            .map
            .retain(|_, e| now.duration_since(e.last_used) <= idle);
        let kept = inner.map.remove(&episode);
        if step == 0 && inner.ended.remove(&episode) {
            inner.ended_order.retain(|&id| id != episode);
        }
        let gone = before - inner.map.len();
        drop(inner);
        self.cap.live.fetch_sub(gone, Ordering::Relaxed);
        match kept {
            Some(e) if step > e.last_step => e.memory,
            _ => EpisodeMemory::default(),
        }
    }

    /// Puts the memory back after planning `step` of `episode`, unless the episode ended
    /// meanwhile; then evicts least recently used episodes beyond the caps.
    pub fn put(&self, episode: u64, step: u32, memory: EpisodeMemory) {
        let mut inner = self.table.lock();
        if inner.ended.contains(&episode) {
            return;
        }
        let entry = Entry {
            memory,
            last_step: step,
            last_used: Instant::now(),
        };
        let mut added = 1usize;
        if inner.map.insert(episode, entry).is_some() {
            // A concurrent step of the same episode put its memory back first; the later
            // one wins and the count is unchanged.
            added = 0;
        }
        let mut evicted = 0usize;
        while inner.map.len() > self.per_agent {
            let Some((id, _)) = inner.oldest() else { break };
            inner.map.remove(&id);
            evicted += 1;
        }
        drop(inner);
        self.table
            .evicted
            .fetch_add(evicted as u64, Ordering::Relaxed);
        self.cap.live.fetch_add(added, Ordering::Relaxed);
        self.cap.live.fetch_sub(evicted, Ordering::Relaxed);
        self.cap.enforce();
    }

    /// Ends episodes (their terminal or truncated transition was acknowledged): their
    /// memory is freed now and a step in flight will not bring them back. Returns how many
    /// had not ended before (a resent terminal transition does not count twice).
    pub fn end(&self, episodes: impl IntoIterator<Item = u64>) -> u64 {
        let mut inner = self.table.lock();
        let (mut ended, mut freed) = (0u64, 0usize);
        for id in episodes {
            if inner.map.remove(&id).is_some() {
                freed += 1;
            }
            if inner.ended.insert(id) {
                ended += 1;
                inner.ended_order.push_back(id);
                if inner.ended_order.len() > REMEMBERED_ENDS {
                    if let Some(old) = inner.ended_order.pop_front() {
                        inner.ended.remove(&old);
                    }
                }
            }
        }
        drop(inner);
        self.cap.live.fetch_sub(freed, Ordering::Relaxed);
        self.finished.fetch_add(ended, Ordering::Relaxed);
        ended
    }

    /// Live episodes (with planner memory kept between steps).
    pub fn live(&self) -> usize {
        self.table.lock().map.len()
    }

    /// Episodes ended since the agent was loaded.
    pub fn finished(&self) -> u64 {
        self.finished.load(Ordering::Relaxed)
    }

    /// Episodes evicted by the caps since the agent was loaded.
    pub fn evicted(&self) -> u64 {
        self.table.evicted.load(Ordering::Relaxed)
    }
}

impl Drop for Episodes {
    fn drop(&mut self) {
        let n = std::mem::take(&mut self.table.lock().map).len();
        self.cap.live.fetch_sub(n, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const IDLE: Duration = Duration::from_secs(300);

    fn step(e: &Episodes, episode: u64, step: u32) {
        let m = e.take(episode, step, IDLE);
        e.put(episode, step, m);
    }

    #[test]
    fn the_least_recently_used_episode_of_an_agent_goes_first() {
        let cap = EpisodeCap::new(100);
        let e = Episodes::new(3, cap.clone());
        for ep in 0..3 {
            step(&e, ep, 0);
        }
        step(&e, 0, 1); // episode 1 is now the least recently used
        step(&e, 3, 0);
        assert_eq!((e.live(), e.evicted(), cap.live()), (3, 1, 3));
        let inner = e.table.lock();
        assert!(!inner.map.contains_key(&1), "{:?}", inner.map.keys());
    }

    #[test]
    fn the_daemon_cap_evicts_the_oldest_episode_of_any_agent() {
        let cap = EpisodeCap::new(4);
        let (a, b) = (
            Episodes::new(10, cap.clone()),
            Episodes::new(10, cap.clone()),
        );
        step(&a, 0, 0);
        step(&b, 0, 0);
        step(&a, 1, 0);
        step(&b, 1, 0);
        step(&b, 2, 0); // five live: a's episode 0 is the oldest
        assert_eq!(cap.live(), 4);
        assert_eq!((a.live(), a.evicted(), b.live(), b.evicted()), (1, 1, 3, 0));
        drop(b);
        assert_eq!(cap.live(), 1, "a dropped agent releases its episodes");
    }

    #[test]
    fn an_ended_episode_is_freed_at_once_and_stays_ended() {
        let cap = EpisodeCap::new(100);
        let e = Episodes::new(10, cap.clone());
        step(&e, 7, 0);
        // A step of episode 7 is in flight when its terminal transition is acknowledged.
        let m = e.take(7, 1, IDLE);
        assert_eq!(e.end([7, 7]), 1);
        e.put(7, 1, m);
        assert_eq!((e.live(), e.finished(), cap.live()), (0, 1, 0));
        assert_eq!(
            e.end([7]),
            0,
            "a resent terminal transition is not a second end"
        );
        // The id starts a new episode at step 0.
        step(&e, 7, 0);
        assert_eq!(e.live(), 1);
    }

    #[test]
    fn a_step_that_does_not_follow_starts_afresh() {
        let e = Episodes::new(10, EpisodeCap::new(10));
        let mut m = e.take(1, 0, IDLE);
        m.steps = 5;
        e.put(1, 4, m);
        assert_eq!(
            e.take(1, 5, IDLE).steps,
            5,
            "the next step keeps the memory"
        );
        e.put(1, 5, EpisodeMemory::default());
        assert_eq!(
            e.take(1, 3, IDLE).steps,
            0,
            "a step that went back does not"
        );
        let m = e.take(2, 0, IDLE);
        e.put(2, 0, m);
        assert_eq!(
            e.take(2, 1, Duration::ZERO).steps,
            0,
            "idle episodes expire"
        );
    }
}
