//! Where learned state is served from ([`Slot`]) and how a job publishes into it
//! ([`Publisher`]: checkpoint first, then swap).

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use arc_swap::ArcSwap;

use crate::model::checkpoint::{CheckpointDir, CheckpointError, CheckpointFormat};

/// Called with each value published into a [`Slot`], after the swap.
pub type OnPublish<T> = Box<dyn Fn(&Arc<T>) + Send + Sync>;

struct Entry<T> {
    value: Arc<T>,
    version: u64,
}

/// A versioned value served to readers that never wait: a reader takes a snapshot
/// ([`Slot::load`]) and keeps it for as long as it likes while a writer swaps in the next
/// version.
pub struct Slot<T> {
    current: ArcSwap<Entry<T>>,
    on_publish: Option<OnPublish<T>>,
}

impl<T> Slot<T> {
    /// A slot serving `value` as `version`.
    pub fn new(value: Arc<T>, version: u64) -> Self {
        Self {
            current: ArcSwap::from_pointee(Entry { value, version }),
            on_publish: None,
        }
    }

    /// Calls `f` with every value published from now on (e.g. for the owner to rebuild
    /// what it derives from the value).
    pub fn on_publish(mut self, f: impl Fn(&Arc<T>) + Send + Sync + 'static) -> Self {
        self.on_publish = Some(Box::new(f));
        self
    }

    /// The value served now.
    pub fn load(&self) -> Arc<T> {
        self.current.load().value.clone()
    }

    /// The version served now.
    pub fn version(&self) -> u64 {
        self.current.load().version
    }

    /// The value served now with its version (a consistent pair).
    pub fn snapshot(&self) -> (Arc<T>, u64) {
        let e = self.current.load();
        (e.value.clone(), e.version)
    }

    /// Serves `value` as `version` from now on, then calls the [`Slot::on_publish`] hook.
    pub fn publish(&self, value: Arc<T>, version: u64) {
        self.current.store(Arc::new(Entry {
            value: value.clone(),
            version,
        }));
        if let Some(f) = &self.on_publish {
            f(&value);
        }
    }
}

/// Something served whose checkpoint can be brought up to date (at shutdown).
pub trait Checkpointed: Send + Sync {
    /// Writes a checkpoint of the served version unless it has one already (or is the
    /// untrained version 0). Returns the version written.
    fn checkpoint_if_needed(&self) -> Result<Option<u64>, CheckpointError>;
}

/// A job's way out: its [`Slot`] and the [`CheckpointDir`] behind it. Every version
/// published is checkpointed first, so every version ever served or announced has a
/// checkpoint (unless writing it failed, which is reported).
pub struct Publisher<F: CheckpointFormat> {
    slot: Arc<Slot<F::Value>>,
    dir: CheckpointDir<F>,
    checkpointed: AtomicU64,
    /// Serialises checkpoint writes (the job and the shutdown).
    saving: Mutex<()>,
}

impl<F: CheckpointFormat> Publisher<F> {
    /// Publishes into `slot`, checkpointing into `dir`, whose newest checkpoint is of
    /// version `checkpointed`.
    pub fn new(slot: Arc<Slot<F::Value>>, dir: CheckpointDir<F>, checkpointed: u64) -> Self {
        Self {
            slot,
            dir,
            checkpointed: AtomicU64::new(checkpointed),
            saving: Mutex::new(()),
        }
    }

    /// The slot.
    pub fn slot(&self) -> &Arc<Slot<F::Value>> {
        &self.slot
    }

    /// Version of the newest checkpoint on disk.
    pub fn checkpointed_version(&self) -> u64 {
        self.checkpointed.load(Ordering::Acquire)
    }

    /// Writes the checkpoint of `value`, then serves it (even if the checkpoint failed:
    /// the failure is returned for the trainer to report).
    pub fn publish(&self, value: Arc<F::Value>, version: u64) -> Result<PathBuf, CheckpointError> {
        let checkpoint = self.save(&value, version);
        self.slot.publish(value, version);
        checkpoint
    }

    fn save(&self, value: &F::Value, version: u64) -> Result<PathBuf, CheckpointError> {
        let _g = self.saving.lock().expect("saving");
        let r = self.dir.save(version, value);
        if r.is_ok() {
            self.checkpointed.store(version, Ordering::Release);
        }
        r
    }
}

impl<F: CheckpointFormat> Checkpointed for Publisher<F>
where
    F::Value: Send + Sync,
{
    fn checkpoint_if_needed(&self) -> Result<Option<u64>, CheckpointError> {
        let _g = self.saving.lock().expect("saving");
        let (value, v) = self.slot.snapshot();
        if v == 0 || v <= self.checkpointed_version() {
            return Ok(None);
        }
        self.dir.save(v, &value)?;
        self.checkpointed.store(v, Ordering::Release);
        Ok(Some(v))
    }
}
