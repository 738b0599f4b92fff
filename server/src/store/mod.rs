//! The durable replay store: one append-only log of transitions per agent.
//!
//! ## File format (`replay.log`)
//!
//! A sequence of records, each
//!
//! | bytes | content |
//! | --- | --- |
//! | 4 | `u32` LE payload length `n` |
//! | 4 | `u32` LE CRC-32 (IEEE) of the payload |
//! | `n` | payload: one [`Transition`] in the wire encoding of `foresight-proto` (without version) |
//!
//! ## Invariants
//!
//! - [`ReplayStore::append`] returns only after the records are written *and* `fsync`ed:
//!   an acknowledged transition is on disk. [`SharedStore`] (the thread-safe store an agent
//!   owns) completes an append only after an `fsync` covering its records has returned, in
//!   either [`FsyncMode`]; a failed `fsync` fails every append it was to cover.
//! - `(episode, step)` is unique: re-sent transitions are counted as duplicates, not stored.
//! - On open, records are read until the first one that is truncated or fails its CRC; the
//!   file is cut back to the valid prefix (a torn write from a crash) and the damage is
//!   reported in [`Recovery`]. Anything after a corrupt record is kept in a quarantine file
//!   next to the log, never silently dropped.
//! - Retention is by arrival order: when more than `max_transitions` are held, the
//!   transitions that arrived first are dropped (down to 15/16 of the bound, so the drop
//!   is amortised), never those the same commit acknowledges; the log is compacted
//!   (rewritten atomically) once it holds twice what is retained. With retention on,
//!   *acknowledged* means: on disk, held until at least `max_transitions − 1/16` newer
//!   transitions have arrived, and a resend is counted as a duplicate while it is held and
//!   for as many dropped transitions again after (keys of dropped transitions are
//!   remembered in a bounded ring; across a restart only retained keys are).

pub mod labels;

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
#[cfg(test)]
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use foresight_proto::Transition;
use serde::{Deserialize, Serialize};

use crate::fsutil::write_atomic;

/// Name of the log file inside an agent's directory.
pub const LOG_FILE: &str = "replay.log";
const HEADER: usize = 8;
/// Largest record accepted when reading (a larger length is corruption).
const MAX_RECORD: usize = 1 << 24;

fn record_config() -> impl bincode::config::Config {
    bincode::config::legacy().with_limit::<MAX_RECORD>()
}

/// What opening a log found and repaired.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recovery {
    /// Valid records read.
    pub records: u64,
    /// Bytes cut from the end of the log (torn or corrupt tail).
    pub truncated_bytes: u64,
    /// Where the cut-off bytes were saved, if any.
    pub quarantined: Option<PathBuf>,
    /// Description of the damage, if any.
    pub problem: Option<String>,
}

/// Outcome of an append.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AppendOutcome {
    /// Newly stored transitions.
    pub accepted: u32,
    /// Skipped duplicates.
    pub duplicates: u32,
    /// Transitions held after the append.
    pub total: u64,
}

/// An agent's replay store: the in-memory transitions plus the log that makes them durable.
///
/// Besides the one-call [`ReplayStore::append`] (write + fsync), the store has the three
/// steps group commit is made of: [`ReplayStore::stage`] writes records without syncing
/// (they are *pending*: not visible in [`ReplayStore::transitions`], but already counted
/// for de-duplication), [`ReplayStore::commit`] makes pending records visible once an
/// `fsync` covering them has returned, and [`ReplayStore::abort_pending`] cuts them off
/// the log again after a failed `fsync`. [`SharedStore`] drives these.
pub struct ReplayStore {
    path: PathBuf,
    file: Arc<File>,
    transitions: Vec<Transition>,
    seen: HashSet<(u64, u32)>,
    episodes: BTreeMap<u64, u64>,
    max_transitions: u64,
    /// Keys of transitions retention dropped, still recognised as duplicates (oldest
    /// first, at most `max_transitions` of them).
    retired: HashSet<(u64, u32)>,
    retired_order: VecDeque<(u64, u32)>,
    log_records: u64,
    /// Written but not yet known to be on disk, in log order, with their encoded sizes.
    pending: VecDeque<(Transition, u64)>,
    pending_keys: HashSet<(u64, u32)>,
    /// Log length known to be on disk (the end of the last committed record).
    synced_len: u64,
    /// Log length including pending records.
    written_len: u64,
    /// Records ever staged (monotone; reset to `committed_seq` by an abort).
    staged_seq: u64,
    /// Records ever committed (monotone).
    committed_seq: u64,
    /// `fsync` calls made on the log for appends.
    fsyncs: u64,
}

/// What [`ReplayStore::stage`] did with a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Staged {
    /// New transitions written (pending until committed).
    pub accepted: u32,
    /// Transitions skipped as duplicates (of stored, pending or earlier batch entries).
    pub duplicates: u32,
    /// The batch is durable once [`ReplayStore::committed_seq`] reaches this (it also
    /// covers pending records the batch's duplicates refer to).
    pub durable_at: u64,
}

impl ReplayStore {
    /// Opens (or creates) the log in `dir`, recovering from a torn or corrupt tail.
    pub fn open(dir: &Path, max_transitions: u64) -> io::Result<(Self, Recovery)> {
        fs::create_dir_all(dir)?;
        let path = dir.join(LOG_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&path)?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)?;
        let mut recovery = Recovery::default();
        let mut transitions = Vec::new();
        let mut at = 0usize;
        while at < bytes.len() {
            match parse_record(&bytes[at..]) {
                Ok((t, used)) => {
                    transitions.push(t);
                    at += used;
                }
                Err(problem) => {
                    recovery.problem = Some(format!("{problem} at byte {at}"));
                    break;
                }
            }
        }
        recovery.records = transitions.len() as u64;
        if at < bytes.len() {
            let tail = &bytes[at..];
            recovery.truncated_bytes = tail.len() as u64;
            let q = dir.join(format!(
                "replay.log.quarantine-{}",
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_millis())
                    .unwrap_or(0)
            ));
            fs::write(&q, tail)?;
            File::open(&q)?.sync_all()?;
            recovery.quarantined = Some(q);
            file.set_len(at as u64)?;
            file.sync_all()?;
        }
        let len = file.seek(SeekFrom::End(0))?;
        let log_records = transitions.len() as u64;
        let mut store = Self {
            path,
            file: Arc::new(file),
            transitions: Vec::new(),
            seen: HashSet::new(),
            episodes: BTreeMap::new(),
            max_transitions,
            retired: HashSet::new(),
            retired_order: VecDeque::new(),
            log_records,
            pending: VecDeque::new(),
            pending_keys: HashSet::new(),
            synced_len: len,
            written_len: len,
            staged_seq: 0,
            committed_seq: 0,
            fsyncs: 0,
        };
        for t in transitions {
            store.remember(t);
        }
        store.enforce_retention(0)?;
        Ok((store, recovery))
    }

    fn remember(&mut self, t: Transition) -> bool {
        if !self.seen.insert((t.episode, t.step)) {
            return false;
        }
        *self.episodes.entry(t.episode).or_default() += 1;
        self.transitions.push(t);
        true
    }

    /// Stores the new transitions of a batch durably (write + fsync) and returns counts.
    /// On an I/O error nothing of the batch is counted as stored in memory either (nor is
    /// anything else pending: a failed `fsync` fails every record it was to cover).
    pub fn append(&mut self, batch: &[Transition]) -> io::Result<AppendOutcome> {
        let staged = self.stage(batch)?;
        if self.committed_seq < staged.durable_at {
            let target = self.staged_seq;
            let file = self.sync_handle();
            if let Err(e) = file.sync_data() {
                self.abort_pending();
                return Err(e);
            }
            self.commit(target)?;
        }
        Ok(AppendOutcome {
            accepted: staged.accepted,
            duplicates: staged.duplicates,
            total: self.len(),
        })
    }

    /// Writes the new transitions of a batch to the log without syncing it. They are
    /// pending: duplicates of them are recognised, but they are not in
    /// [`ReplayStore::transitions`] until [`ReplayStore::commit`]. On a write error the
    /// log is cut back to where the batch started and nothing of it is pending.
    pub fn stage(&mut self, batch: &[Transition]) -> io::Result<Staged> {
        let mut buf = Vec::new();
        let mut fresh = Vec::new();
        let mut batch_keys = HashSet::new();
        let mut duplicates = 0u32;
        let mut refers_to_pending = false;
        for t in batch {
            let key = (t.episode, t.step);
            if self.seen.contains(&key) || self.retired.contains(&key) || !batch_keys.insert(key) {
                duplicates += 1;
                continue;
            }
            if self.pending_keys.contains(&key) {
                // Acknowledging this duplicate claims the pending original is on disk.
                refers_to_pending = true;
                duplicates += 1;
                continue;
            }
            let at = buf.len();
            encode_record(t, &mut buf);
            fresh.push((t.clone(), (buf.len() - at) as u64));
        }
        if !fresh.is_empty() {
            if let Err(e) = (&*self.file).write_all(&buf) {
                // Leave no half-written batch behind: cut back to where we started.
                let _ = self.file.set_len(self.written_len);
                return Err(e);
            }
            self.written_len += buf.len() as u64;
            self.log_records += fresh.len() as u64;
        }
        let accepted = fresh.len() as u32;
        for (t, size) in fresh {
            self.pending_keys.insert((t.episode, t.step));
            self.pending.push_back((t, size));
            self.staged_seq += 1;
        }
        let durable_at = if accepted > 0 || refers_to_pending {
            self.staged_seq
        } else {
            self.committed_seq
        };
        Ok(Staged {
            accepted,
            duplicates,
            durable_at,
        })
    }

    /// Records ever staged (see [`Staged::durable_at`]): an `fsync` started now covers the
    /// pending records up to this number.
    pub fn staged_seq(&self) -> u64 {
        self.staged_seq
    }

    /// Records ever committed: a batch is durable once this reaches its
    /// [`Staged::durable_at`].
    pub fn committed_seq(&self) -> u64 {
        self.committed_seq
    }

    /// Pending records and their encoded bytes.
    pub fn pending(&self) -> (usize, u64) {
        (self.pending.len(), self.written_len - self.synced_len)
    }

    /// The log file, for an `fsync` outside the store's lock; counts the call in
    /// [`ReplayStore::fsyncs`].
    pub fn sync_handle(&mut self) -> Arc<File> {
        self.fsyncs += 1;
        self.file.clone()
    }

    /// `fsync` calls made for appends so far.
    pub fn fsyncs(&self) -> u64 {
        self.fsyncs
    }

    /// Makes the pending records up to `target` (a [`ReplayStore::staged_seq`] taken before
    /// an `fsync` that has since returned successfully) visible, then applies retention.
    /// Returns the new [`ReplayStore::committed_seq`]; a compaction rewrites pending records
    /// too (and syncs them), so it may be past `target`. An error comes from compaction
    /// only: the committed records are on disk either way.
    pub fn commit(&mut self, target: u64) -> io::Result<u64> {
        let before = self.transitions.len();
        while self.committed_seq < target {
            let Some((t, size)) = self.pending.pop_front() else {
                break;
            };
            self.pending_keys.remove(&(t.episode, t.step));
            self.synced_len += size;
            self.committed_seq += 1;
            self.remember(t);
        }
        self.enforce_retention(self.transitions.len() - before)?;
        Ok(self.committed_seq)
    }

    /// After a failed `fsync`: cuts every pending record off the log (their state on disk
    /// is unknown, and after a failed `fsync` Linux may have dropped the dirty pages) and
    /// forgets them, so a retry stores them afresh.
    pub fn abort_pending(&mut self) {
        if let Err(e) = self.file.set_len(self.synced_len) {
            tracing::error!(log = %self.path.display(), error = %e, "could not cut pending records off the log");
        }
        self.log_records -= self.pending.len() as u64;
        self.pending.clear();
        self.pending_keys.clear();
        self.written_len = self.synced_len;
        self.staged_seq = self.committed_seq;
    }

    /// Drops the transitions that arrived first once more than `max_transitions` are held
    /// (down to 15/16 of it), except the `keep_newest` this commit made visible, then
    /// compacts the log when it holds more than twice what is retained.
    fn enforce_retention(&mut self, keep_newest: usize) -> io::Result<()> {
        let len = self.transitions.len();
        if len as u64 <= self.max_transitions {
            return Ok(());
        }
        let target = self.max_transitions - self.max_transitions / 16;
        let n = (len - target as usize).min(len - keep_newest.min(len));
        let ring = self.max_transitions.min(1 << 24) as usize;
        for t in self.transitions.drain(..n) {
            let key = (t.episode, t.step);
            self.seen.remove(&key);
            if let Some(c) = self.episodes.get_mut(&t.episode) {
                *c -= 1;
                if *c == 0 {
                    self.episodes.remove(&t.episode);
                }
            }
            self.retired.insert(key);
            self.retired_order.push_back(key);
        }
        while self.retired_order.len() > ring {
            if let Some(k) = self.retired_order.pop_front() {
                self.retired.remove(&k);
            }
        }
        if self.log_records > 2 * self.transitions.len() as u64 {
            self.compact()?;
        }
        Ok(())
    }

    /// Rewrites the log with only the retained transitions and the pending records
    /// ([`write_atomic`]), which commits the pending records: they are on disk now.
    fn compact(&mut self) -> io::Result<()> {
        let mut buf = Vec::new();
        for t in &self.transitions {
            encode_record(t, &mut buf);
        }
        let committed_len = buf.len() as u64;
        for (t, _) in &self.pending {
            encode_record(t, &mut buf);
        }
        write_atomic(&self.path, &buf)?;
        self.file = Arc::new(
            OpenOptions::new()
                .read(true)
                .append(true)
                .open(&self.path)?,
        );
        self.log_records = (self.transitions.len() + self.pending.len()) as u64;
        self.synced_len = committed_len;
        self.written_len = buf.len() as u64;
        // The pending records went into the synced file: commit them.
        while let Some((t, size)) = self.pending.pop_front() {
            self.pending_keys.remove(&(t.episode, t.step));
            self.synced_len += size;
            self.committed_seq += 1;
            self.remember(t);
        }
        Ok(())
    }

    /// All retained transitions, in arrival order.
    pub fn transitions(&self) -> &[Transition] {
        &self.transitions
    }

    /// Number of retained transitions.
    pub fn len(&self) -> u64 {
        self.transitions.len() as u64
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }

    /// Number of distinct retained episodes.
    pub fn episodes(&self) -> u64 {
        self.episodes.len() as u64
    }

    /// Flushes the log to disk (every append already does; used at shutdown).
    pub fn sync(&self) -> io::Result<()> {
        self.file.sync_all()
    }
}

/// When the replay log is `fsync`ed (daemon config `[store] fsync`). Either way an append
/// is acknowledged only after an `fsync` covering it has returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FsyncMode {
    /// One `fsync` per append, under the store's lock: appends are serialised.
    Always,
    /// Group commit (default): appends write their records and wait; one `fsync` covers
    /// every append that arrived while the previous one ran or within
    /// [`StoreConfig::group_commit_window_us`].
    #[default]
    Group,
}

impl std::str::FromStr for FsyncMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "always" => Ok(FsyncMode::Always),
            "group" => Ok(FsyncMode::Group),
            _ => Err(format!("fsync mode {s:?} is not one of always, group")),
        }
    }
}

/// How the replay logs are made durable (daemon config table `[store]`).
///
/// ```toml
/// [store]
/// fsync = "group"                  # "always" = one fsync per ingest
/// group_commit_window_us = 0       # extra wait for more ingests before a group's fsync
/// group_commit_max_records = 4096  # stop waiting once a group holds this many records
/// group_commit_max_bytes = 4194304 # ... or this many bytes
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StoreConfig {
    /// `always` or `group`.
    pub fsync: FsyncMode,
    /// Group commit: how long the append that starts a group waits for more appends before
    /// it calls `fsync` (µs). 0 = no extra wait: a group is what arrived while the previous
    /// `fsync` ran, which costs a lone client nothing.
    pub group_commit_window_us: u64,
    /// Group commit: the window ends early once this many records are pending.
    pub group_commit_max_records: u32,
    /// Group commit: the window ends early once this many bytes are pending.
    pub group_commit_max_bytes: u64,
}

impl Default for StoreConfig {
    fn default() -> Self {
        Self {
            fsync: FsyncMode::Group,
            group_commit_window_us: 0,
            group_commit_max_records: 4096,
            group_commit_max_bytes: 4 << 20,
        }
    }
}

/// Called with the outcome of an append once it is durable (or has failed).
pub type AppendDone = Box<dyn FnOnce(io::Result<AppendOutcome>) + Send>;

struct Waiter {
    durable_at: u64,
    accepted: u32,
    duplicates: u32,
    done: AppendDone,
}

struct SharedState {
    store: ReplayStore,
    waiters: VecDeque<Waiter>,
    /// An append is leading a group (waiting its window, syncing or completing).
    leading: bool,
}

/// The thread-safe replay store an agent owns: a [`ReplayStore`] behind a lock, with group
/// commit.
///
/// [`SharedStore::append_then`] writes the batch's records under the lock and returns;
/// `done` is called once an `fsync` covering them has returned. In [`FsyncMode::Group`] the
/// caller that finds no group in progress *leads* one: it waits the configured window (if
/// any), takes the log's end, releases the lock, calls `fsync`, commits what the `fsync`
/// covered and calls the `done` of every append it covered; appends that arrived meanwhile
/// form the next group, which the same leader syncs before it returns. Other callers return
/// at once, so a small I/O pool is not blocked waiting for disks. A failed `fsync` fails
/// every pending append (the records are cut off the log and forgotten; a retry stores
/// them) — nothing is acknowledged that is not on disk.
pub struct SharedStore {
    state: Mutex<SharedState>,
    changed: Condvar,
    config: StoreConfig,
    #[cfg(test)]
    fail_syncs: std::sync::atomic::AtomicU32,
}

/// Read access to the store inside a [`SharedStore`] (holds its lock).
pub struct StoreGuard<'a>(MutexGuard<'a, SharedState>);

impl std::ops::Deref for StoreGuard<'_> {
    type Target = ReplayStore;
    fn deref(&self) -> &ReplayStore {
        &self.0.store
    }
}

impl SharedStore {
    /// Wraps an opened store.
    pub fn new(store: ReplayStore, config: StoreConfig) -> Self {
        Self {
            state: Mutex::new(SharedState {
                store,
                waiters: VecDeque::new(),
                leading: false,
            }),
            changed: Condvar::new(),
            config,
            #[cfg(test)]
            fail_syncs: std::sync::atomic::AtomicU32::new(0),
        }
    }

    /// The configuration.
    pub fn config(&self) -> StoreConfig {
        self.config
    }

    /// The store, locked (for reading the transitions; pending records are not in it).
    /// Appends wait while the guard lives: keep it short.
    pub fn lock(&self) -> StoreGuard<'_> {
        StoreGuard(self.state.lock().expect("store lock"))
    }

    /// `fsync` calls made for appends so far (fewer than appends when groups form).
    pub fn fsyncs(&self) -> u64 {
        self.state.lock().expect("store lock").store.fsyncs()
    }

    /// Stores a batch and blocks until it is durable (see [`SharedStore::append_then`]).
    pub fn append(&self, batch: &[Transition]) -> io::Result<AppendOutcome> {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        self.append_then(
            batch,
            Box::new(move |r| {
                let _ = tx.send(r);
            }),
        );
        rx.recv()
            .unwrap_or_else(|_| Err(io::Error::other("the append was dropped")))
    }

    /// Writes a batch's new records and calls `done` once an `fsync` covering them (and any
    /// pending records its duplicates refer to) has returned, or with the error that
    /// prevented it. `done` runs on this thread or on the thread leading the group; it must
    /// not call back into this store.
    pub fn append_then(&self, batch: &[Transition], done: AppendDone) {
        let mut st = self.state.lock().expect("store lock");
        let staged = match self.config.fsync {
            FsyncMode::Always => {
                let r = st.store.append(batch);
                drop(st);
                done(r);
                return;
            }
            FsyncMode::Group => st.store.stage(batch),
        };
        let staged = match staged {
            Ok(s) => s,
            Err(e) => {
                drop(st);
                done(Err(e));
                return;
            }
        };
        if st.store.committed_seq() >= staged.durable_at {
            let total = st.store.len();
            drop(st);
            done(Ok(AppendOutcome {
                accepted: staged.accepted,
                duplicates: staged.duplicates,
                total,
            }));
            return;
        }
        st.waiters.push_back(Waiter {
            durable_at: staged.durable_at,
            accepted: staged.accepted,
            duplicates: staged.duplicates,
            done,
        });
        if st.leading {
            // The leader syncs us with its current or next group; it may be waiting for
            // the group to fill up.
            self.changed.notify_all();
            return;
        }
        st.leading = true;
        self.lead(st);
    }

    /// Syncs groups until no append waits any more.
    fn lead<'a>(&'a self, mut st: MutexGuard<'a, SharedState>) {
        let window = Duration::from_micros(self.config.group_commit_window_us);
        loop {
            if st.waiters.is_empty() {
                st.leading = false;
                self.changed.notify_all();
                return;
            }
            if !window.is_zero() {
                let until = Instant::now() + window;
                loop {
                    let (records, bytes) = st.store.pending();
                    let now = Instant::now();
                    if now >= until
                        || records >= self.config.group_commit_max_records as usize
                        || bytes >= self.config.group_commit_max_bytes
                    {
                        break;
                    }
                    st = self
                        .changed
                        .wait_timeout(st, until - now)
                        .expect("store lock")
                        .0;
                }
            }
            let target = st.store.staged_seq();
            let file = st.store.sync_handle();
            drop(st);
            let synced = self.sync(&file);
            st = self.state.lock().expect("store lock");
            let mut done = Vec::new();
            match synced {
                Ok(()) => {
                    let committed = match st.store.commit(target) {
                        Ok(c) => c,
                        Err(e) => {
                            // The records are on disk; only retention's rewrite failed.
                            tracing::error!(error = %e, "compacting the replay log failed");
                            st.store.committed_seq()
                        }
                    };
                    let total = st.store.len();
                    while st
                        .waiters
                        .front()
                        .is_some_and(|w| w.durable_at <= committed)
                    {
                        let w = st.waiters.pop_front().expect("front");
                        done.push((
                            w.done,
                            Ok(AppendOutcome {
                                accepted: w.accepted,
                                duplicates: w.duplicates,
                                total,
                            }),
                        ));
                    }
                }
                Err(e) => {
                    let (records, _) = st.store.pending();
                    tracing::error!(
                        error = %e, records, appends = st.waiters.len(),
                        "fsync of the replay log failed: failing every pending append"
                    );
                    st.store.abort_pending();
                    for w in st.waiters.drain(..) {
                        done.push((
                            w.done,
                            Err(io::Error::new(e.kind(), format!("fsync failed: {e}"))),
                        ));
                    }
                }
            }
            drop(st);
            for (f, r) in done {
                f(r);
            }
            st = self.state.lock().expect("store lock");
        }
    }

    fn sync(&self, file: &File) -> io::Result<()> {
        #[cfg(test)]
        if self
            .fail_syncs
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| n.checked_sub(1))
            .is_ok()
        {
            return Err(io::Error::other("injected fsync failure"));
        }
        file.sync_data()
    }

    /// Waits until no group is in progress, then flushes the log (used at shutdown: every
    /// append made before is completed first).
    pub fn flush(&self) -> io::Result<()> {
        let mut st = self.state.lock().expect("store lock");
        while st.leading || !st.waiters.is_empty() {
            st = self.changed.wait(st).expect("store lock");
        }
        st.store.sync()
    }
}

fn encode_record(t: &Transition, buf: &mut Vec<u8>) {
    let payload = bincode::serde::encode_to_vec(t, record_config()).expect("transition encodes");
    buf.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    buf.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    buf.extend_from_slice(&payload);
}

fn parse_record(bytes: &[u8]) -> Result<(Transition, usize), String> {
    if bytes.len() < HEADER {
        return Err(format!("torn record header ({} bytes)", bytes.len()));
    }
    let len = u32::from_le_bytes(bytes[0..4].try_into().unwrap()) as usize;
    let crc = u32::from_le_bytes(bytes[4..8].try_into().unwrap());
    if len > MAX_RECORD {
        return Err(format!("record length {len} is implausible"));
    }
    if bytes.len() < HEADER + len {
        return Err(format!(
            "torn record: {len} bytes announced, {} present",
            bytes.len() - HEADER
        ));
    }
    let payload = &bytes[HEADER..HEADER + len];
    if crc32fast::hash(payload) != crc {
        return Err("record checksum mismatch".to_string());
    }
    let (t, used): (Transition, usize) =
        bincode::serde::decode_from_slice(payload, record_config())
            .map_err(|e| format!("record does not decode: {e}"))?;
    if used != len {
        return Err("record has trailing bytes".to_string());
    }
    Ok((t, HEADER + len))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tr(episode: u64, step: u32) -> Transition {
        Transition {
            episode,
            step,
            observation: vec![step as f32, 1.0, 2.0],
            action: vec![0.5],
            reward: -(step as f32),
            next_observation: vec![step as f32 + 1.0, 1.0, 2.0],
            terminated: false,
            truncated: false,
        }
    }

    #[test]
    fn append_is_idempotent_and_survives_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let (mut s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert_eq!(r.records, 0);
        let o = s.append(&[tr(1, 0), tr(1, 1), tr(1, 1)]).unwrap();
        assert_eq!((o.accepted, o.duplicates, o.total), (2, 1, 2));
        let o = s.append(&[tr(1, 1), tr(2, 0)]).unwrap();
        assert_eq!((o.accepted, o.duplicates, o.total), (1, 1, 3));
        drop(s);
        let (s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert_eq!(r.records, 3);
        assert!(r.problem.is_none());
        assert_eq!(s.transitions(), &[tr(1, 0), tr(1, 1), tr(2, 0)]);
        assert_eq!(s.episodes(), 2);
    }

    #[test]
    fn torn_tail_and_flipped_byte_are_cut_and_quarantined() {
        let dir = tempfile::tempdir().unwrap();
        let (mut s, _) = ReplayStore::open(dir.path(), 1000).unwrap();
        s.append(&[tr(1, 0), tr(1, 1), tr(1, 2)]).unwrap();
        drop(s);
        let log = dir.path().join(LOG_FILE);
        let full = fs::read(&log).unwrap();
        let rec = full.len() / 3;
        // Torn write: cut in the middle of the last record.
        fs::write(&log, &full[..full.len() - rec / 2]).unwrap();
        let (s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert_eq!(r.records, 2);
        assert!(r.problem.as_deref().unwrap().contains("torn"));
        assert!(r.quarantined.is_some());
        assert_eq!(s.transitions(), &[tr(1, 0), tr(1, 1)]);
        drop(s);
        // Flipped byte inside the second record's payload.
        let mut bytes = fs::read(&log).unwrap();
        bytes[rec + HEADER + 3] ^= 0x40;
        fs::write(&log, &bytes).unwrap();
        let (mut s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert_eq!(r.records, 1);
        assert!(r.problem.as_deref().unwrap().contains("checksum"));
        assert_eq!(s.transitions(), &[tr(1, 0)]);
        // The store keeps working after recovery.
        s.append(&[tr(1, 1)]).unwrap();
        drop(s);
        let (s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert!(r.problem.is_none());
        assert_eq!(s.len(), 2);
    }

    #[test]
    fn retention_drops_by_arrival_never_what_it_acknowledges() {
        let dir = tempfile::tempdir().unwrap();
        let (mut s, _) = ReplayStore::open(dir.path(), 5).unwrap();
        // Episode ids arrive out of order: the lowest id is the newest data.
        for ep in [7u64, 5, 3, 1] {
            s.append(&[tr(ep, 0), tr(ep, 1)]).unwrap();
        }
        // 8 > 5: the three transitions that arrived first go, down to 5 (15/16 of 5).
        let kept: Vec<(u64, u32)> = s
            .transitions()
            .iter()
            .map(|t| (t.episode, t.step))
            .collect();
        assert_eq!(kept, [(5, 1), (3, 0), (3, 1), (1, 0), (1, 1)]);
        assert_eq!(s.episodes(), 3);
        // A resend of what was just acknowledged, or of what was dropped, is a duplicate.
        let again = s.append(&[tr(1, 0), tr(1, 1), tr(7, 0)]).unwrap();
        assert_eq!((again.accepted, again.duplicates), (0, 3));
        // One batch larger than the bound is kept whole by the commit acknowledging it.
        let big: Vec<_> = (0..9).map(|k| tr(9, k)).collect();
        assert_eq!(s.append(&big).unwrap().accepted, 9);
        assert!(s.transitions().iter().filter(|t| t.episode == 9).count() == 9);
        drop(s);
        let (s, _) = ReplayStore::open(dir.path(), 5).unwrap();
        assert!(s.len() <= 5);
        assert!(
            s.transitions().iter().all(|t| t.episode == 9),
            "the newest survive"
        );
    }

    fn group(window_us: u64) -> StoreConfig {
        StoreConfig {
            fsync: FsyncMode::Group,
            group_commit_window_us: window_us,
            ..StoreConfig::default()
        }
    }

    /// `threads` appenders start together, each appending `per_thread` batches of 4.
    fn hammer(store: &Arc<SharedStore>, threads: u64, per_thread: u64) -> Vec<AppendOutcome> {
        let barrier = Arc::new(std::sync::Barrier::new(threads as usize));
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let (store, barrier) = (store.clone(), barrier.clone());
                std::thread::spawn(move || {
                    barrier.wait();
                    (0..per_thread)
                        .map(|b| {
                            let ep = k * 1000 + b;
                            let batch: Vec<_> = (0..4).map(|s| tr(ep, s)).collect();
                            store.append(&batch).unwrap()
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap())
            .collect()
    }

    #[test]
    fn group_commit_serves_concurrent_appends_with_fewer_fsyncs() {
        let dir = tempfile::tempdir().unwrap();
        let (s, _) = ReplayStore::open(dir.path(), 1_000_000).unwrap();
        let store = Arc::new(SharedStore::new(s, group(2000)));
        let (threads, per_thread) = (16u64, 4u64);
        let outs = hammer(&store, threads, per_thread);
        let appends = threads * per_thread;
        assert!(outs.iter().all(|o| o.accepted == 4 && o.duplicates == 0));
        let fsyncs = store.fsyncs();
        assert!(
            fsyncs < appends,
            "{fsyncs} fsyncs for {appends} concurrent appends: no group formed"
        );
        assert_eq!(store.lock().len(), appends * 4);
        // Re-sent batches are duplicates, acknowledged without a new fsync.
        let again = store.append(&[tr(0, 0), tr(0, 1)]).unwrap();
        assert_eq!((again.accepted, again.duplicates), (0, 2));
        assert_eq!(store.fsyncs(), fsyncs);
        drop(store);
        let (s, r) = ReplayStore::open(dir.path(), 1_000_000).unwrap();
        assert!(r.problem.is_none());
        assert_eq!(s.len(), appends * 4);
        for k in 0..threads {
            for b in 0..per_thread {
                for st in 0..4 {
                    assert!(s.transitions().contains(&tr(k * 1000 + b, st)));
                }
            }
        }
    }

    #[test]
    fn always_mode_syncs_every_append() {
        let dir = tempfile::tempdir().unwrap();
        let (s, _) = ReplayStore::open(dir.path(), 1_000_000).unwrap();
        let cfg = StoreConfig {
            fsync: FsyncMode::Always,
            ..StoreConfig::default()
        };
        let store = Arc::new(SharedStore::new(s, cfg));
        hammer(&store, 4, 5);
        assert_eq!(store.fsyncs(), 20);
        assert_eq!(store.lock().len(), 80);
    }

    #[test]
    fn failed_fsync_fails_the_whole_group_and_a_retry_stores_it() {
        let dir = tempfile::tempdir().unwrap();
        let (s, _) = ReplayStore::open(dir.path(), 1_000_000).unwrap();
        let store = Arc::new(SharedStore::new(s, group(50_000)));
        store.append(&[tr(0, 0)]).unwrap();
        let synced = store.fsyncs();
        store.fail_syncs.store(1, Ordering::Release);
        // A first batch leads a group and waits 50 ms; a second batch (sharing one record
        // with the first, still pending) and a third join it.
        let spawn = |batch: Vec<Transition>| {
            let store = store.clone();
            std::thread::spawn(move || store.append(&batch))
        };
        let a = spawn(vec![tr(1, 0), tr(1, 1)]);
        std::thread::sleep(Duration::from_millis(10));
        let b = spawn(vec![tr(1, 1), tr(2, 0)]);
        let c = spawn(vec![tr(3, 0)]);
        for (name, h) in [("a", a), ("b", b), ("c", c)] {
            let e = h.join().unwrap().expect_err(name);
            assert!(e.to_string().contains("fsync failed"), "{name}: {e}");
        }
        assert_eq!(store.fsyncs(), synced + 1, "one fsync for the group");
        // Nothing of the failed group is stored or counted as seen.
        assert_eq!(store.lock().transitions(), &[tr(0, 0)]);
        let o = store
            .append(&[tr(1, 0), tr(1, 1), tr(2, 0), tr(3, 0)])
            .unwrap();
        assert_eq!((o.accepted, o.duplicates, o.total), (4, 0, 5));
        drop(store);
        let (s, r) = ReplayStore::open(dir.path(), 1_000_000).unwrap();
        assert!(r.problem.is_none(), "the failed records were cut: {r:?}");
        assert_eq!(
            s.transitions(),
            &[tr(0, 0), tr(1, 0), tr(1, 1), tr(2, 0), tr(3, 0)]
        );
    }

    #[test]
    fn a_duplicate_of_a_pending_record_waits_for_its_fsync() {
        let dir = tempfile::tempdir().unwrap();
        let (s, _) = ReplayStore::open(dir.path(), 1_000_000).unwrap();
        let store = Arc::new(SharedStore::new(s, group(50_000)));
        let first = {
            let store = store.clone();
            std::thread::spawn(move || store.append(&[tr(1, 0)]).unwrap())
        };
        std::thread::sleep(Duration::from_millis(10));
        let t = Instant::now();
        let dup = store.append(&[tr(1, 0)]).unwrap();
        assert!(
            t.elapsed() >= Duration::from_millis(20),
            "the duplicate was acknowledged before the original was synced"
        );
        assert_eq!((dup.accepted, dup.duplicates), (0, 1));
        assert_eq!(first.join().unwrap().accepted, 1);
        assert_eq!(store.lock().len(), 1);
    }

    #[test]
    fn retention_compacts_with_pending_records() {
        let dir = tempfile::tempdir().unwrap();
        let (s, _) = ReplayStore::open(dir.path(), 40).unwrap();
        let store = Arc::new(SharedStore::new(s, group(500)));
        hammer(&store, 8, 6);
        store.flush().unwrap();
        let kept: Vec<Transition> = store.lock().transitions().to_vec();
        assert!(kept.len() <= 40 && !kept.is_empty());
        drop(store);
        let (s, r) = ReplayStore::open(dir.path(), u64::MAX).unwrap();
        assert!(r.problem.is_none());
        // Everything retained in memory is in the log (compaction kept pending records).
        for t in &kept {
            assert!(s.transitions().contains(t), "{t:?} missing after reopen");
        }
    }
}
