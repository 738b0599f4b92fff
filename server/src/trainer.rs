//! The training worker of a learned-ensemble agent, and its checkpoints.
//!
//! Each ensemble agent gets one dedicated OS thread (`foresight-train-<agent>`) that waits
//! for its schedule ([`foresight_proto::TrainingSpec`]: every `every_transitions` new
//! transitions and/or every `every_seconds` while new data exists) and then runs a job:
//!
//! 1. copies the retained transitions out of the replay store (the store lock is held only
//!    for the copy),
//! 2. clones the served ensemble (warm start: training continues from the current weights;
//!    the served snapshot is never touched) and calls [`Ensemble::fit`] inside a private
//!    rayon pool of `training.threads` threads — never on the compute pool that answers
//!    `act` queries — whose threads run at a lower scheduling priority
//!    (`nice`, [`TrainerOptions::nice`], or on Linux the `SCHED_IDLE` class if asked,
//!    [`TrainerOptions::sched_idle`]) so that acting stays responsive,
//! 3. bumps the version, writes the checkpoint atomically, then swaps the served model
//!    (`ArcSwap`: queries in flight keep the snapshot they started with) and publishes
//!    `model_updated` and `checkpoint_written` events.
//!
//! A failing job (bad data, a panic inside the model code, a full disk) is reported as a
//! `training_failed` event and in the status' `last_error`; the previous model keeps
//! serving and the daemon keeps running.
//!
//! # Checkpoint layout
//!
//! Inside the agent's directory:
//!
//! ```text
//! model/ckpt-0000000007/{model.safetensors, model.json}   (model crate's format)
//! model/CURRENT                                           ("ckpt-0000000007\n")
//! ```
//!
//! A job writes a fresh `ckpt-<version>` directory (each file temp + fsync + rename), then
//! replaces `CURRENT` atomically; the two newest checkpoints are kept. On start
//! ([`load_checkpoint`]) the checkpoint named by `CURRENT` is loaded; one that fails to
//! load is corrupt and is renamed to `ckpt-….quarantine-<unix ms>` (reported as a
//! `store_quarantined` event), and the newest other checkpoint that loads is used instead.
//! A directory newer than `CURRENT` is a save torn by a crash and is removed.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, Weak};
use std::time::{Duration, Instant};

use arc_swap::ArcSwap;
use foresight_proto::{AgentSpec, EnsembleSpec, EventKind, ModelSpec};

use crate::agent::{write_atomic, Agent};
use crate::model::{checkpoint, Ensemble, TrainConfig, Transitions};

/// Sub-directory of an agent's directory holding its checkpoints.
pub const MODEL_DIR: &str = "model";
/// File in [`MODEL_DIR`] naming the current checkpoint.
pub const CURRENT_FILE: &str = "CURRENT";
/// Fewest stored transitions a job trains on.
pub const MIN_TRANSITIONS: u64 = 10;
/// Checkpoints kept (the current one and its predecessor).
const KEEP_CHECKPOINTS: usize = 2;

/// How the training worker runs (daemon-wide settings, not part of an agent's spec).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrainerOptions {
    /// `nice` increment of the training threads (0 = same priority as acting, 19 = lowest).
    /// Linux schedules threads individually, so this lowers only the trainer.
    pub nice: i32,
    /// Linux: put the training threads in the `SCHED_IDLE` class as well, so that they run
    /// only on a core no normal thread wants and are preempted at once when a planning
    /// thread wakes (a `nice` value still competes for a share of the CPU). The price: the
    /// trainer then yields to every other process on the machine too, and starves when it
    /// is loaded. Off by default.
    pub sched_idle: bool,
}

impl Default for TrainerOptions {
    fn default() -> Self {
        Self {
            nice: 10,
            sched_idle: false,
        }
    }
}

/// What the worker has done, for the agent's status.
#[derive(Debug, Clone, Default)]
pub struct TrainStats {
    /// A job is running.
    pub training: bool,
    /// Jobs that published a model.
    pub trainings_done: u64,
    /// Jobs that failed.
    pub failures: u64,
    /// Final-epoch training NLL of the last successful job.
    pub last_loss: Option<f32>,
    /// Best validation NLL of the last successful job.
    pub last_validation: Option<f32>,
    /// Epochs of the last successful job.
    pub last_epochs: u32,
    /// Wall time of the last successful job.
    pub last_duration: Option<Duration>,
    /// The last failure.
    pub last_error: Option<String>,
}

struct Schedule {
    /// New transitions since the last job started.
    pending: u64,
    last_job: Instant,
    /// Run a job now if any data exists (after recovery with an untrained model).
    force: bool,
    stop: bool,
}

/// The learned-model part of an agent: the served ensemble, the worker's schedule and
/// statistics, and where checkpoints go.
pub struct Learned {
    ensemble: ArcSwap<Ensemble>,
    schedule: Mutex<Schedule>,
    wake: Condvar,
    stats: Mutex<TrainStats>,
    dir: PathBuf,
    checkpointed: AtomicU64,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    /// Serialises checkpoint writes (worker and shutdown).
    saving: Mutex<()>,
}

impl Learned {
    /// Opens the learned model of an agent whose data lives in `agent_dir`: the last good
    /// checkpoint, or an untrained ensemble (version 0). Returns the problems found, as
    /// events to publish.
    pub fn open(
        spec: &AgentSpec,
        ens: &EnsembleSpec,
        agent_dir: &Path,
        stored: u64,
    ) -> Result<(Self, Vec<(EventKind, String)>), String> {
        let dir = agent_dir.join(MODEL_DIR);
        let (loaded, events) = load_checkpoint(&dir, spec, ens);
        let ensemble = match loaded {
            Some(e) => e,
            None => Ensemble::new(ens, spec.obs_dim as usize, spec.act_dim as usize, spec.seed)
                .map_err(|e| format!("ensemble: {e}"))?,
        };
        let version = ensemble.version();
        let learned = Self {
            ensemble: ArcSwap::from_pointee(ensemble),
            schedule: Mutex::new(Schedule {
                pending: 0,
                last_job: Instant::now(),
                // Data but no trained model (a crash before the first checkpoint):
                // train as soon as the worker starts.
                force: version == 0 && stored >= MIN_TRANSITIONS,
                stop: false,
            }),
            wake: Condvar::new(),
            stats: Mutex::new(TrainStats::default()),
            dir,
            checkpointed: AtomicU64::new(version),
            thread: Mutex::new(None),
            saving: Mutex::new(()),
        };
        Ok((learned, events))
    }

    /// The served ensemble snapshot.
    pub fn ensemble(&self) -> Arc<Ensemble> {
        self.ensemble.load_full()
    }

    /// The worker's statistics.
    pub fn stats(&self) -> TrainStats {
        self.stats.lock().expect("train stats").clone()
    }

    /// Version of the newest checkpoint on disk.
    pub fn checkpointed_version(&self) -> u64 {
        self.checkpointed.load(Ordering::Acquire)
    }

    /// Counts newly stored transitions and wakes the worker.
    pub fn notify_new(&self, n: u64) {
        if n == 0 {
            return;
        }
        self.schedule.lock().expect("schedule").pending += n;
        self.wake.notify_all();
    }

    /// Wakes the worker to re-read the schedule (after a config change).
    pub fn poke(&self) {
        self.wake.notify_all();
    }

    /// Starts the worker thread of `agent` (whose [`Agent::learned`] is `self`).
    pub fn start(agent: &Arc<Agent>, threads: usize, opts: TrainerOptions) {
        let Some(learned) = agent.learned() else {
            return;
        };
        let mut slot = learned.thread.lock().expect("trainer thread");
        if slot.is_some() {
            return;
        }
        let weak = Arc::downgrade(agent);
        let name = agent.name();
        let spawned = std::thread::Builder::new()
            .name(format!("foresight-train-{name}"))
            .spawn(move || worker(weak, threads.max(1), opts));
        match spawned {
            Ok(h) => *slot = Some(h),
            Err(e) => {
                let msg = format!("could not start the training thread: {e}");
                tracing::error!(agent = %name, "{msg}");
                learned.stats.lock().expect("train stats").last_error = Some(msg.clone());
                agent.emit(EventKind::TrainingFailed, msg);
            }
        }
    }

    /// Stops the worker: a running job may finish within `grace`, otherwise the thread is
    /// left to die with the process. Returns whether the worker ended.
    pub fn stop(&self, grace: Duration) -> bool {
        self.schedule.lock().expect("schedule").stop = true;
        self.wake.notify_all();
        let Some(handle) = self.thread.lock().expect("trainer thread").take() else {
            return true;
        };
        let until = Instant::now() + grace;
        while !handle.is_finished() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10));
        }
        if handle.is_finished() {
            let _ = handle.join();
            true
        } else {
            false
        }
    }

    /// Writes a checkpoint of the served model unless one of its version exists already
    /// (and unless it is the untrained version 0). Returns the version written.
    pub fn checkpoint_if_needed(&self) -> Result<Option<u64>, String> {
        let _g = self.saving.lock().expect("saving");
        let model = self.ensemble();
        let v = model.version();
        if v == 0 || v <= self.checkpointed_version() {
            return Ok(None);
        }
        save_checkpoint(&self.dir, &model)?;
        self.checkpointed.store(v, Ordering::Release);
        Ok(Some(v))
    }
}

/// Name of the checkpoint directory of a model version.
pub fn checkpoint_name(version: u64) -> String {
    format!("ckpt-{version:010}")
}

fn parse_checkpoint_name(name: &str) -> Option<u64> {
    let v = name.strip_prefix("ckpt-")?;
    (v.len() == 10 && v.bytes().all(|b| b.is_ascii_digit()))
        .then(|| v.parse().ok())
        .flatten()
}

fn unix_ms() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis())
        .unwrap_or(0)
}

/// Saves `model` as checkpoint `ckpt-<version>` under `model_dir`, points `CURRENT` at it
/// (atomically) and removes all but the newest checkpoints.
pub fn save_checkpoint(model_dir: &Path, model: &Ensemble) -> Result<PathBuf, String> {
    let name = checkpoint_name(model.version());
    let dir = model_dir.join(&name);
    if dir.exists() {
        // A leftover of a torn save of the same version: start over.
        std::fs::remove_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    checkpoint::save(model, &dir).map_err(|e| format!("checkpoint {}: {e}", dir.display()))?;
    write_atomic(
        &model_dir.join(CURRENT_FILE),
        format!("{name}\n").as_bytes(),
    )
    .map_err(|e| format!("{}/{CURRENT_FILE}: {e}", model_dir.display()))?;
    let mut versions = list_checkpoints(model_dir);
    versions.sort_unstable_by(|a, b| b.cmp(a));
    for old in versions.into_iter().skip(KEEP_CHECKPOINTS) {
        let _ = std::fs::remove_dir_all(model_dir.join(checkpoint_name(old)));
    }
    Ok(dir)
}

fn list_checkpoints(model_dir: &Path) -> Vec<u64> {
    std::fs::read_dir(model_dir)
        .map(|rd| {
            rd.filter_map(Result::ok)
                .filter_map(|e| parse_checkpoint_name(&e.file_name().to_string_lossy()))
                .collect()
        })
        .unwrap_or_default()
}

/// Loads the newest good checkpoint under `model_dir` (see the module docs), checking it
/// matches the agent's dimensions and architecture. Returns the problems found as events.
pub fn load_checkpoint(
    model_dir: &Path,
    spec: &AgentSpec,
    ens: &EnsembleSpec,
) -> (Option<Ensemble>, Vec<(EventKind, String)>) {
    let mut events = Vec::new();
    let current = std::fs::read_to_string(model_dir.join(CURRENT_FILE))
        .ok()
        .and_then(|s| parse_checkpoint_name(s.trim()));
    let mut versions = list_checkpoints(model_dir);
    versions.sort_unstable_by(|a, b| b.cmp(a));
    for v in versions {
        let dir = model_dir.join(checkpoint_name(v));
        if current.is_some_and(|c| v > c) {
            tracing::warn!(dir = %dir.display(), "removing a checkpoint torn by a crash");
            let _ = std::fs::remove_dir_all(&dir);
            continue;
        }
        let loaded = checkpoint::load(&dir)
            .map_err(|e| e.to_string())
            .and_then(|m| check_matches(&m, spec, ens).map(|_| m));
        match loaded {
            Ok(m) => return (Some(m), events),
            Err(problem) => {
                let q = model_dir.join(format!("{}.quarantine-{}", checkpoint_name(v), unix_ms()));
                let moved = std::fs::rename(&dir, &q);
                let msg = match moved {
                    Ok(()) => format!(
                        "checkpoint {} is unusable ({problem}); moved to {}",
                        dir.display(),
                        q.display()
                    ),
                    Err(e) => format!(
                        "checkpoint {} is unusable ({problem}); could not move it aside: {e}",
                        dir.display()
                    ),
                };
                tracing::error!("{msg}");
                events.push((EventKind::StoreQuarantined, msg));
            }
        }
    }
    (None, events)
}

fn check_matches(m: &Ensemble, spec: &AgentSpec, ens: &EnsembleSpec) -> Result<(), String> {
    let same_arch = m.spec().members == ens.members
        && m.spec().hidden_layers == ens.hidden_layers
        && m.spec().hidden_width == ens.hidden_width
        && m.spec().activation == ens.activation
        && m.spec().predict_reward == ens.predict_reward;
    if m.obs_dim() != spec.obs_dim as usize || m.act_dim() != spec.act_dim as usize || !same_arch {
        return Err("it does not match the agent's dimensions or architecture".into());
    }
    Ok(())
}

/// Lowers the calling thread's scheduling priority (Linux: per thread): `nice`, and the
/// `SCHED_IDLE` class if asked.
fn lower_priority(opts: TrainerOptions) {
    #[cfg(target_os = "linux")]
    {
        #[repr(C)]
        struct SchedParam {
            sched_priority: i32,
        }
        extern "C" {
            fn setpriority(which: i32, who: u32, prio: i32) -> i32;
            fn sched_setscheduler(pid: i32, policy: i32, param: *const SchedParam) -> i32;
        }
        const SCHED_IDLE: i32 = 5;
        if opts.nice > 0 {
            // SAFETY: plain libc call on the calling thread (PRIO_PROCESS = 0, who = 0).
            let rc = unsafe { setpriority(0, 0, opts.nice.min(19)) };
            if rc != 0 {
                tracing::debug!("setpriority failed: {}", std::io::Error::last_os_error());
            }
        }
        if opts.sched_idle {
            let param = SchedParam { sched_priority: 0 };
            // SAFETY: pid 0 is the calling thread; `param` outlives the call.
            let rc = unsafe { sched_setscheduler(0, SCHED_IDLE, &param) };
            if rc != 0 {
                tracing::warn!(
                    "could not put a training thread in SCHED_IDLE: {}",
                    std::io::Error::last_os_error()
                );
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = opts;
}

fn worker(agent: Weak<Agent>, threads: usize, opts: TrainerOptions) {
    lower_priority(opts);
    let pool = match rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("foresight-train-pool-{i}"))
        .start_handler(move |_| lower_priority(opts))
        .build()
    {
        Ok(p) => p,
        Err(e) => {
            if let Some(a) = agent.upgrade() {
                a.emit(
                    EventKind::TrainingFailed,
                    format!("could not build the training pool: {e}"),
                );
            }
            return;
        }
    };
    loop {
        let Some(a) = agent.upgrade() else { return };
        let Some(learned) = a.learned() else { return };
        let spec = a.spec();
        let t = &spec.training;
        let due = {
            let mut s = learned.schedule.lock().expect("schedule");
            if s.stop {
                return;
            }
            let by_count = t.every_transitions > 0 && s.pending >= t.every_transitions as u64;
            let by_time = t.every_seconds > 0.0
                && s.pending > 0
                && s.last_job.elapsed().as_secs_f32() >= t.every_seconds;
            let due = t.enabled && (by_count || by_time || (s.force && a.stored() >= 2));
            if due {
                s.pending = 0;
                s.force = false;
                s.last_job = Instant::now();
            } else {
                // Sleep until woken (new data, config, stop) or the time trigger.
                let wait = if t.every_seconds > 0.0 && s.pending > 0 {
                    Duration::from_secs_f32(t.every_seconds)
                        .saturating_sub(s.last_job.elapsed())
                        .max(Duration::from_millis(5))
                } else {
                    Duration::from_millis(500)
                };
                let _ = learned.wake.wait_timeout(s, wait).expect("schedule");
                continue;
            }
            due
        };
        debug_assert!(due);
        run_job(&a, learned, &spec, &pool);
    }
}

/// One training job; every failure ends as an event and in the stats.
fn run_job(agent: &Agent, learned: &Learned, spec: &AgentSpec, pool: &rayon::ThreadPool) {
    let ModelSpec::Ensemble(ens) = &spec.model else {
        return;
    };
    learned.stats.lock().expect("train stats").training = true;
    let started = Instant::now();
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        train_once(agent, learned, spec, ens, pool)
    }))
    .unwrap_or_else(|p| {
        let what = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "unknown panic".into());
        Err(format!("the training job panicked: {what}"))
    });
    let name = agent.name();
    let mut st = learned.stats.lock().expect("train stats");
    st.training = false;
    match outcome {
        Ok(done) => {
            st.trainings_done += 1;
            st.last_loss = Some(done.loss);
            st.last_validation = done.validation;
            st.last_epochs = done.epochs;
            st.last_duration = Some(started.elapsed());
            drop(st);
            tracing::info!(
                agent = %name, version = done.version, rows = done.rows, epochs = done.epochs,
                loss = done.loss, validation = ?done.validation,
                secs = started.elapsed().as_secs_f32(), "model trained"
            );
            agent.emit(
                EventKind::ModelUpdated,
                format!(
                    "model v{} trained on {} transitions in {} epochs ({:.2} s): loss {:.4}, validation {}",
                    done.version,
                    done.rows,
                    done.epochs,
                    started.elapsed().as_secs_f32(),
                    done.loss,
                    done.validation.map(|v| format!("{v:.4}")).unwrap_or_else(|| "-".into())
                ),
            );
            match done.checkpoint {
                Ok(path) => agent.emit(
                    EventKind::CheckpointWritten,
                    format!(
                        "checkpoint of model v{} written to {}",
                        done.version,
                        path.display()
                    ),
                ),
                Err(e) => {
                    let msg = format!(
                        "model v{} is served but its checkpoint failed: {e}",
                        done.version
                    );
                    tracing::error!(agent = %name, "{msg}");
                    learned.stats.lock().expect("train stats").last_error = Some(msg.clone());
                    agent.emit(EventKind::TrainingFailed, msg);
                }
            }
        }
        Err(msg) => {
            st.failures += 1;
            st.last_error = Some(msg.clone());
            drop(st);
            tracing::error!(agent = %name, "training failed: {msg}");
            agent.emit(EventKind::TrainingFailed, msg);
        }
    }
}

struct JobDone {
    version: u64,
    rows: usize,
    epochs: u32,
    loss: f32,
    validation: Option<f32>,
    checkpoint: Result<PathBuf, String>,
}

fn train_once(
    agent: &Agent,
    learned: &Learned,
    spec: &AgentSpec,
    ens: &EnsembleSpec,
    pool: &rayon::ThreadPool,
) -> Result<JobDone, String> {
    let data = agent.training_data(ens.predict_reward);
    let rows = data.rows;
    let current = learned.ensemble();
    let mut next = (*current).clone();
    let t = &spec.training;
    let cfg = TrainConfig {
        max_epochs: t.epochs.max(1) as usize,
        patience: t.patience as usize,
        validation_fraction: t.validation_fraction,
        seed: spec.seed ^ (current.version() + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        ..TrainConfig::from_spec(ens)
    };
    let report = pool
        .install(|| {
            next.fit(
                &Transitions {
                    obs: &data.obs,
                    act: &data.act,
                    next_obs: &data.next_obs,
                    reward: data.reward.as_deref(),
                },
                &cfg,
            )
        })
        .map_err(|e| format!("fit on {rows} transitions: {e}"))?;
    let loss = report.train_nll.last().copied().unwrap_or(f32::NAN);
    if !loss.is_finite() {
        return Err(format!(
            "training diverged (loss {loss}); the previous model keeps serving"
        ));
    }
    let validation = report
        .validation_nll
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .reduce(f32::min);
    let version = current.version() + 1;
    next.set_version(version);
    let next = Arc::new(next);
    // Disk first, then serve: every version ever served or announced has a checkpoint
    // (unless writing it failed, which is reported).
    let checkpoint = {
        let _g = learned.saving.lock().expect("saving");
        let r = save_checkpoint(&learned.dir, &next);
        if r.is_ok() {
            learned.checkpointed.store(version, Ordering::Release);
        }
        r
    };
    learned.ensemble.store(next);
    agent.refresh_model();
    Ok(JobDone {
        version,
        rows,
        epochs: report.epochs as u32,
        loss,
        validation,
        checkpoint,
    })
}

/// Training data copied out of the replay store.
pub struct TrainingData {
    /// Rows.
    pub rows: usize,
    /// `rows × obs_dim`.
    pub obs: Vec<f32>,
    /// `rows × act_dim`.
    pub act: Vec<f32>,
    /// `rows × obs_dim`.
    pub next_obs: Vec<f32>,
    /// `rows`, when a reward head is trained.
    pub reward: Option<Vec<f32>>,
}
