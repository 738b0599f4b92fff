//! The learning side of an agent: one worker thread that runs its learning jobs.
//!
//! Each agent with something to learn gets a [`Trainer`] with one dedicated OS thread
//! (`foresight-train-<agent>`) and a private rayon pool of `training.threads` threads —
//! never the compute pool that answers `act` queries — whose threads run at a lower
//! scheduling priority (`nice`, [`TrainerOptions::nice`], or on Linux the `SCHED_IDLE`
//! class if asked, [`TrainerOptions::sched_idle`]) so that acting stays responsive.
//!
//! The trainer knows nothing of the agent. A job ([`LearningJob`], [`job`]) is given a
//! [`JobContext`]: a reader of the agent's committed transitions (its replay store), a
//! read handle on its current spec, its [`Events`], the pool and its priority. What a job
//! serves it publishes through its own [`Publisher`]: the checkpoint is written into the
//! job's [`CheckpointDir`](crate::model::checkpoint::CheckpointDir) first, then the value
//! is swapped into its [`Slot`] (`ArcSwap`: readers keep the snapshot they started with
//! and never wait for training); the slot's owner (the agent) is told through the slot's
//! publish hook. Job kinds, one file each: [`model_fit`] (the dynamics-model fit of an
//! ensemble agent) and [`policy_fit`] (APEX: DAgger relabelling, durable labels, BC fit of
//! the policy).
//!
//! The worker sleeps until new transitions arrive ([`Trainer::notify_new`]), the config
//! changes ([`Trainer::poke`]) or a job's time trigger comes, then asks each job whether
//! it is [`Due`] and runs the first that is. A failing job (bad data, a panic inside the
//! model code, a full disk) is reported as a `training_failed` event and in the status'
//! `last_error`; what was served keeps serving and the daemon keeps running. A successful
//! publication is announced by the trainer (`model_updated`, then `checkpoint_written`, or
//! `training_failed` if only the checkpoint failed).
//!
//! # Checkpoint layout
//!
//! Inside the agent's directory, the model fit's checkpoints ([`model_fit::MODEL_DIR`]):
//!
//! ```text
//! model/ckpt-0000000007/{model.safetensors, model.json}   (model crate's format)
//! model/CURRENT                                           ("ckpt-0000000007\n")
//! policy/ckpt-0000000003/{policy.safetensors, policy.json} (agents with a policy)
//! policy/CURRENT
//! labels/labels.log                                        (the policy's labels)
//! ```
//!
//! See [`crate::model::checkpoint`] for the format and the directory policy (retention,
//! quarantine, torn saves).

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use foresight_proto::EventKind;

pub mod cwyc_fit;
mod events;
pub mod job;
pub mod model_fit;
pub mod policy_fit;
mod slot;

pub use crate::model::checkpoint::{checkpoint_name, CURRENT_FILE};
pub use events::{EventSink, Events};
pub use job::{
    Due, JobClock, JobContext, JobReport, LearningJob, Publication, SpecHandle, TrainError,
};
pub use model_fit::{load_checkpoint, ModelFit, MIN_TRANSITIONS, MODEL_DIR};
pub use slot::{Checkpointed, OnPublish, Publisher, Slot};

use crate::affinity::CpuSet;
use crate::store::SharedStore;

/// How often an idle worker looks at its jobs again without being woken.
const IDLE_POLL: Duration = Duration::from_millis(500);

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
    /// The CPUs the training threads run on (`None`: any; see [`crate::affinity`]).
    pub cpus: Option<CpuSet>,
}

impl Default for TrainerOptions {
    fn default() -> Self {
        Self {
            nice: 10,
            sched_idle: false,
            cpus: None,
        }
    }
}

/// What the worker has done, for the agent's status.
#[derive(Debug, Clone, Default)]
pub struct TrainStats {
    /// A job is running.
    pub training: bool,
    /// Jobs that succeeded.
    pub trainings_done: u64,
    /// Jobs that failed.
    pub failures: u64,
    /// Final-epoch training loss of the last successful job.
    pub last_loss: Option<f32>,
    /// Best validation loss of the last successful job.
    pub last_validation: Option<f32>,
    /// Epochs of the last successful job.
    pub last_epochs: u32,
    /// Wall time of the last successful job.
    pub last_duration: Option<Duration>,
    /// The last failure.
    pub last_error: Option<String>,
    /// Episodes ended before the last successful job started (its data covers them).
    pub episodes_trained: u64,
}

/// What the agent hands its trainer: everything a [`JobContext`] holds but the pool.
pub struct JobEnv {
    /// The agent's name.
    pub agent: String,
    /// The agent's current spec.
    pub spec: SpecHandle,
    /// The agent's replay store.
    pub transitions: Arc<SharedStore>,
    /// The agent's events.
    pub events: Events,
}

/// The jobs of one trainer, in the order they are asked whether they are due.
type Jobs = Vec<Box<dyn LearningJob>>;

struct Schedule {
    /// One clock per job, in the order of the jobs.
    clocks: Vec<JobClock>,
    /// Episodes ended so far.
    ended: u64,
    stop: bool,
}

struct Shared {
    schedule: Mutex<Schedule>,
    wake: Condvar,
    stats: Mutex<TrainStats>,
}

/// An agent's learning jobs and the worker thread that runs them (see the module docs).
pub struct Trainer {
    shared: Arc<Shared>,
    /// The jobs and their environment until the worker takes them.
    pending: Mutex<Option<(JobEnv, Jobs)>>,
    checkpointed: Vec<Arc<dyn Checkpointed>>,
    events: Events,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Trainer {
    /// A trainer for `jobs` (not running until [`Trainer::start`]).
    pub fn new(env: JobEnv, jobs: Vec<Box<dyn LearningJob>>) -> Self {
        let now = Instant::now();
        let clocks = jobs
            .iter()
            .map(|_| JobClock {
                pending: 0,
                pending_episodes: 0,
                last_run: now,
            })
            .collect();
        Self {
            shared: Arc::new(Shared {
                schedule: Mutex::new(Schedule {
                    clocks,
                    ended: 0,
                    stop: false,
                }),
                wake: Condvar::new(),
                stats: Mutex::new(TrainStats::default()),
            }),
            checkpointed: jobs.iter().filter_map(|j| j.checkpointed()).collect(),
            events: env.events.clone(),
            pending: Mutex::new(Some((env, jobs))),
            thread: Mutex::new(None),
        }
    }

    /// The worker's statistics.
    pub fn stats(&self) -> TrainStats {
        self.shared.stats.lock().expect("train stats").clone()
    }

    /// Counts newly committed transitions and episodes they ended, and wakes the worker.
    pub fn notify_new(&self, transitions: u64, episodes_ended: u64) {
        if transitions == 0 && episodes_ended == 0 {
            return;
        }
        let mut s = self.shared.schedule.lock().expect("schedule");
        s.ended += episodes_ended;
        for c in &mut s.clocks {
            c.pending += transitions;
            c.pending_episodes += episodes_ended;
        }
        drop(s);
        self.shared.wake.notify_all();
    }

    /// Wakes the worker to re-read the schedule (after a config change).
    pub fn poke(&self) {
        self.shared.wake.notify_all();
    }

    /// Starts the worker thread with a pool of `threads` threads (once; later calls do
    /// nothing).
    pub fn start(&self, threads: usize, opts: TrainerOptions) {
        let mut slot = self.thread.lock().expect("trainer thread");
        let Some((env, jobs)) = self.pending.lock().expect("trainer jobs").take() else {
            return;
        };
        let name = env.agent.clone();
        let shared = self.shared.clone();
        let spawned = std::thread::Builder::new()
            .name(format!("foresight-train-{name}"))
            .spawn(move || worker(shared, env, jobs, threads.max(1), opts));
        match spawned {
            Ok(h) => *slot = Some(h),
            Err(e) => {
                let msg = TrainError::Thread(e).to_string();
                tracing::error!(agent = %name, "{msg}");
                self.shared.stats.lock().expect("train stats").last_error = Some(msg.clone());
                self.events.emit(EventKind::TrainingFailed, msg);
            }
        }
    }

    /// Stops the worker: a running job may finish within `grace`, otherwise the thread is
    /// left to die with the process. Returns whether the worker ended.
    pub fn stop(&self, grace: Duration) -> bool {
        self.shared.schedule.lock().expect("schedule").stop = true;
        self.shared.wake.notify_all();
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

    /// Writes a checkpoint of what each job serves unless it has one already. Returns the
    /// versions written, or the first failure (after trying every job).
    pub fn checkpoint_if_needed(&self) -> Result<Vec<u64>, TrainError> {
        let mut written = Vec::new();
        let mut failure = None;
        for c in &self.checkpointed {
            match c.checkpoint_if_needed() {
                Ok(Some(v)) => written.push(v),
                Ok(None) => {}
                Err(e) => {
                    failure.get_or_insert(TrainError::from(e));
                }
            }
        }
        failure.map_or(Ok(written), Err)
    }
}

impl Drop for Trainer {
    /// The worker holds no reference to its owner: tell it to end at its next look.
    fn drop(&mut self) {
        if let Ok(mut s) = self.shared.schedule.lock() {
            s.stop = true;
        }
        self.shared.wake.notify_all();
    }
}

/// Places the calling thread on `opts.cpus` and lowers its scheduling priority (Linux:
/// per thread): `nice`, and the `SCHED_IDLE` class if asked.
pub(crate) fn lower_priority(opts: TrainerOptions) {
    if let Some(cpus) = opts.cpus {
        crate::affinity::pin_current(cpus);
    }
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

fn worker(shared: Arc<Shared>, env: JobEnv, mut jobs: Jobs, threads: usize, opts: TrainerOptions) {
    lower_priority(opts);
    let pool = match rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("foresight-train-pool-{i}"))
        .start_handler(move |_| lower_priority(opts))
        .build()
    {
        Ok(p) => p,
        Err(e) => {
            let msg = TrainError::Pool(e.to_string()).to_string();
            env.events.emit(EventKind::TrainingFailed, msg);
            return;
        }
    };
    let ctx = JobContext {
        agent: env.agent,
        spec: env.spec,
        transitions: env.transitions,
        events: env.events,
        pool,
        priority: opts,
    };
    loop {
        let next = {
            let mut s = shared.schedule.lock().expect("schedule");
            if s.stop {
                return;
            }
            let mut wait: Option<Duration> = None;
            let mut next = None;
            for (i, job) in jobs.iter().enumerate() {
                match job.due(&ctx, &s.clocks[i]) {
                    Due::Now => {
                        next = Some(i);
                        break;
                    }
                    Due::Later(Some(d)) => wait = Some(wait.map_or(d, |w| w.min(d))),
                    Due::Later(None) => {}
                }
            }
            match next {
                Some(i) => {
                    s.clocks[i] = JobClock {
                        pending: 0,
                        pending_episodes: 0,
                        last_run: Instant::now(),
                    };
                    (i, s.ended)
                }
                None => {
                    // Sleep until woken (new data, config, stop) or a time trigger.
                    let _ = shared
                        .wake
                        .wait_timeout(s, wait.unwrap_or(IDLE_POLL))
                        .expect("schedule");
                    continue;
                }
            }
        };
        let (next, covers) = next;
        run_job(&shared, &ctx, jobs[next].as_mut(), covers);
    }
}

/// Runs one job; every failure ends as an event and in the stats. `covers` is the count of
/// episodes ended before it started: its data holds them.
fn run_job(shared: &Shared, ctx: &JobContext, job: &mut dyn LearningJob, covers: u64) {
    shared.stats.lock().expect("train stats").training = true;
    let started = Instant::now();
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job.run(ctx)))
        .unwrap_or_else(|p| {
            let what = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Err(TrainError::Panicked(what))
        });
    let name = &ctx.agent;
    let mut st = shared.stats.lock().expect("train stats");
    st.training = false;
    match outcome {
        Ok(done) if done.loss.is_none() && done.published.is_none() => {
            // Bookkeeping only (e.g. labels stored, no fit yet): not a training.
        }
        Ok(done) => {
            st.trainings_done += 1;
            st.episodes_trained = st.episodes_trained.max(covers);
            st.last_loss = done.loss;
            st.last_validation = done.validation;
            st.last_epochs = done.epochs;
            st.last_duration = Some(started.elapsed());
            drop(st);
            let Some(p) = done.published else { return };
            ctx.events.emit(p.event, p.message);
            match p.checkpoint {
                Ok(path) => ctx.events.emit(
                    EventKind::CheckpointWritten,
                    format!("checkpoint of {} written to {}", p.what, path.display()),
                ),
                Err(e) => {
                    let msg = format!("{} is served but its checkpoint failed: {e}", p.what);
                    tracing::error!(agent = %name, "{msg}");
                    shared.stats.lock().expect("train stats").last_error = Some(msg.clone());
                    ctx.events.emit(EventKind::TrainingFailed, msg);
                }
            }
        }
        Err(e) => {
            let msg = e.to_string();
            st.failures += 1;
            st.last_error = Some(msg.clone());
            drop(st);
            tracing::error!(agent = %name, job = job.name(), "training failed: {msg}");
            ctx.events.emit(EventKind::TrainingFailed, msg);
        }
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::mpsc;

    use arc_swap::ArcSwap;
    use foresight_proto::{AgentSpec, Event};

    use super::*;
    use crate::model::checkpoint::{CheckpointDir, CheckpointFormat};
    use crate::store::{ReplayStore, StoreConfig};

    /// A format storing one number.
    #[derive(Clone)]
    struct Number;

    impl CheckpointFormat for Number {
        type Value = u64;
        type Error = std::io::Error;
        fn save(&self, v: &u64, dir: &Path) -> std::io::Result<()> {
            crate::fsutil::write_atomic(&dir.join("n"), v.to_string().as_bytes())
        }
        fn load(&self, dir: &Path) -> std::io::Result<u64> {
            std::fs::read_to_string(dir.join("n"))?
                .parse()
                .map_err(std::io::Error::other)
        }
    }

    /// Publishes `pending × 10` when new data arrived; panics on its second run.
    struct Toy {
        publisher: Arc<Publisher<Number>>,
        runs: u32,
    }

    impl LearningJob for Toy {
        fn name(&self) -> &'static str {
            "toy"
        }
        fn due(&self, _ctx: &JobContext, clock: &JobClock) -> Due {
            if clock.pending > 0 {
                Due::Now
            } else {
                Due::Later(None)
            }
        }
        fn run(&mut self, _ctx: &JobContext) -> Result<JobReport, TrainError> {
            self.runs += 1;
            assert!(self.runs < 2, "second run");
            let version = self.publisher.slot().version() + 1;
            let checkpoint = self.publisher.publish(Arc::new(version * 10), version);
            Ok(JobReport {
                loss: Some(0.5),
                validation: None,
                epochs: 1,
                published: Some(Publication {
                    what: format!("toy v{version}"),
                    event: EventKind::ModelUpdated,
                    message: format!("toy v{version} published"),
                    checkpoint,
                }),
            })
        }
        fn checkpointed(&self) -> Option<Arc<dyn Checkpointed>> {
            Some(self.publisher.clone())
        }
    }

    #[test]
    fn a_job_publishes_checkpoints_and_reports_through_the_trainer() {
        let root = tempfile::tempdir().unwrap();
        let (store, _) = ReplayStore::open(root.path(), 100).unwrap();
        let published = Arc::new(AtomicU64::new(0));
        let slot = Arc::new(Slot::new(Arc::new(0u64), 0).on_publish({
            let published = published.clone();
            move |v| published.store(**v, Ordering::SeqCst)
        }));
        let events = Events::new("toy".into(), {
            let slot = slot.clone();
            move || slot.version()
        });
        let (tx, rx) = mpsc::channel::<Event>();
        let tx = Mutex::new(tx);
        assert!(events
            .set_sink(Arc::new(move |e| tx.lock().unwrap().send(e).unwrap()))
            .is_empty());
        let dir = CheckpointDir::new(root.path().join("toy"), Number);
        let job = Toy {
            publisher: Arc::new(Publisher::new(slot.clone(), dir.clone(), 0)),
            runs: 0,
        };
        let env = JobEnv {
            agent: "toy".into(),
            spec: Arc::new(ArcSwap::from_pointee(AgentSpec::for_env("toy", "pendulum"))),
            transitions: Arc::new(SharedStore::new(store, StoreConfig::default())),
            events,
        };
        let trainer = Trainer::new(env, vec![Box::new(job)]);
        trainer.start(1, TrainerOptions::default());
        trainer.notify_new(3, 0);
        let wait = |kind: EventKind| {
            let e = rx.recv_timeout(Duration::from_secs(20)).unwrap();
            assert_eq!(e.kind, kind, "{}", e.message);
            e
        };
        let e = wait(EventKind::ModelUpdated);
        assert_eq!(
            (e.message.as_str(), e.model_version),
            ("toy v1 published", 1)
        );
        let e = wait(EventKind::CheckpointWritten);
        assert!(e.message.starts_with("checkpoint of toy v1 written to "));
        assert_eq!((slot.version(), published.load(Ordering::SeqCst)), (1, 10));
        assert_eq!(dir.load(|_| Ok(())).0, Some(10));
        trainer.notify_new(1, 0);
        let e = wait(EventKind::TrainingFailed);
        assert!(e
            .message
            .starts_with("the training job panicked: second run"));
        let st = trainer.stats();
        assert_eq!(
            (st.trainings_done, st.failures, st.last_loss),
            (1, 1, Some(0.5))
        );
        assert!(trainer.stop(Duration::from_secs(5)));
        // Already checkpointed: nothing to write at shutdown.
        assert!(trainer.checkpoint_if_needed().unwrap().is_empty());
        slot.publish(Arc::new(7), 2);
        assert_eq!(trainer.checkpoint_if_needed().unwrap(), vec![2]);
        assert_eq!(dir.load(|_| Ok(())).0, Some(7));
    }
}
