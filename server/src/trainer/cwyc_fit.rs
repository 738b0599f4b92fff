//! The CWYC job: takes the trials the act side finished (with their transitions, durably
//! stored; at most [`TRIALS_PER_RUN`] a run), feeds each to the [`Learner`] and trains it
//! after each (Alg. 1 lines 9–18),
//! checkpoints the learner every `cwyc.checkpoint_every_trials` trials (under `cwyc/`,
//! atomically, through [`CheckpointDir`]), then publishes the new acting snapshot and
//! status and announces tasks whose success rate reached the mastery level
//! (`task_mastered`).
//!
//! Acting reads only the published snapshot, so a long job never holds up an act. After a
//! crash the agent resumes from the last checkpoint: the trials learned since are lost
//! (their transitions stay in the replay log), and so are the optimiser moments and replay
//! buffers, which checkpoints leave out ([`LearnerState`]); the surprise gate and the
//! hindsight RNG come back with the rest.

use std::path::Path;
use std::sync::{Arc, Mutex};

use foresight_proto::{CwycStatus, EventKind};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::job::{Due, JobClock, JobContext, JobReport, LearningJob, Publication, TrainError};
use super::slot::Checkpointed;
use crate::cwyc::{Learner, LearnerState};
use crate::cwyc_serve::CwycServed;
use crate::fsutil::write_atomic;
use crate::model::checkpoint::{CheckpointDir, CheckpointError, CheckpointFormat};

/// Trials one run of the job learns at most: a run publishes, checkpoints and announces when
/// it ends, so a backlog is learned in several short runs, not one long one.
pub const TRIALS_PER_RUN: usize = 4;

/// Sub-directory of an agent's directory holding its CWYC checkpoints.
pub const CWYC_DIR: &str = "cwyc";
const STATE_FILE: &str = "learner.bin";
const META_FILE: &str = "cwyc.json";
/// The layout of `learner.bin`; a checkpoint of another layout is refused.
const FORMAT: &str = "foresight-cwyc-2";

/// One checkpoint: the learner, the RNG it trains with, and which tasks were announced as
/// mastered.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CwycCheckpoint {
    /// The learner.
    pub learner: LearnerState,
    /// The training RNG: seed, stream and word position.
    pub rng: ([u8; 32], u64, u128),
    /// Tasks announced as mastered.
    pub mastered: Vec<bool>,
}

impl CwycCheckpoint {
    /// The training RNG where the checkpoint left it.
    pub fn rng(&self) -> ChaCha8Rng {
        let mut r = ChaCha8Rng::from_seed(self.rng.0);
        r.set_stream(self.rng.1);
        r.set_word_pos(self.rng.2);
        r
    }
}

/// The checkpoint's meta data, readable by people.
#[derive(Debug, Serialize, Deserialize)]
struct Meta {
    format: String,
    tasks: usize,
    trials: u64,
    env_steps: u64,
    bytes: u64,
    crc32: u32,
}

/// Files of a CWYC checkpoint: `learner.bin` (bincode) and `cwyc.json` (its length and
/// CRC, so a torn or corrupt file is refused).
#[derive(Debug, Clone, Copy)]
pub struct CwycFormat;

impl CheckpointFormat for CwycFormat {
    type Value = CwycCheckpoint;
    type Error = std::io::Error;

    fn save(&self, v: &CwycCheckpoint, dir: &Path) -> std::io::Result<()> {
        let bytes = bincode::serde::encode_to_vec(v, bincode::config::standard())
            .map_err(std::io::Error::other)?;
        write_atomic(&dir.join(STATE_FILE), &bytes)?;
        let meta = Meta {
            format: FORMAT.into(),
            tasks: v.mastered.len(),
            trials: v.learner.counters.1,
            env_steps: v.learner.counters.0,
            bytes: bytes.len() as u64,
            crc32: crc32fast::hash(&bytes),
        };
        let json = serde_json::to_vec_pretty(&meta).map_err(std::io::Error::other)?;
        write_atomic(&dir.join(META_FILE), &json)
    }

    fn load(&self, dir: &Path) -> std::io::Result<CwycCheckpoint> {
        let meta: Meta = serde_json::from_slice(&std::fs::read(dir.join(META_FILE))?)
            .map_err(std::io::Error::other)?;
        if meta.format != FORMAT {
            return Err(std::io::Error::other(format!(
                "checkpoint format {} is not {FORMAT}",
                meta.format
            )));
        }
        let bytes = std::fs::read(dir.join(STATE_FILE))?;
        if bytes.len() as u64 != meta.bytes || crc32fast::hash(&bytes) != meta.crc32 {
            return Err(std::io::Error::other("learner.bin does not match its CRC"));
        }
        let (v, _) = bincode::serde::decode_from_slice(&bytes, bincode::config::standard())
            .map_err(std::io::Error::other)?;
        Ok(v)
    }
}

/// The CWYC checkpoints of an agent whose data lives in `agent_dir`.
pub fn cwyc_checkpoints(agent_dir: &Path) -> CheckpointDir<CwycFormat> {
    CheckpointDir::new(agent_dir.join(CWYC_DIR), CwycFormat)
}

struct State {
    learner: Learner,
    rng: ChaCha8Rng,
    mastered: Vec<bool>,
    /// Trials learned at the last checkpoint.
    saved_trials: u64,
}

/// The learner and its checkpoint directory, shared by the job and the shutdown.
struct Shared {
    state: Mutex<State>,
    dir: CheckpointDir<CwycFormat>,
}

impl Shared {
    fn save(&self, st: &mut State) -> Result<std::path::PathBuf, CheckpointError> {
        let ck = CwycCheckpoint {
            learner: st.learner.state(),
            rng: (
                st.rng.get_seed(),
                st.rng.get_stream(),
                st.rng.get_word_pos(),
            ),
            mastered: st.mastered.clone(),
        };
        let path = self.dir.save(st.learner.trials(), &ck)?;
        st.saved_trials = st.learner.trials();
        Ok(path)
    }
}

impl Checkpointed for Shared {
    fn checkpoint_if_needed(&self) -> Result<Option<u64>, CheckpointError> {
        let mut st = self.state.lock().expect("cwyc state");
        if st.learner.trials() == 0 || st.learner.trials() <= st.saved_trials {
            return Ok(None);
        }
        self.save(&mut st)?;
        Ok(Some(st.learner.trials()))
    }
}

/// The CWYC job (see the module docs).
pub struct CwycFit {
    served: Arc<CwycServed>,
    shared: Arc<Shared>,
    names: Vec<String>,
    mastery: f32,
    every: u64,
}

impl CwycFit {
    /// The job learning with `learner` (and `rng`) for `served`, checkpointing into
    /// `agent_dir` every `every` trials; tasks named `names`, mastered at success rate
    /// `mastery` (those already in `mastered` are not announced again).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        served: Arc<CwycServed>,
        learner: Learner,
        rng: ChaCha8Rng,
        names: Vec<String>,
        mastered: Vec<bool>,
        mastery: f32,
        agent_dir: &Path,
        every: u32,
    ) -> Self {
        let saved_trials = learner.trials();
        Self {
            served,
            shared: Arc::new(Shared {
                state: Mutex::new(State {
                    learner,
                    rng,
                    mastered,
                    saved_trials,
                }),
                dir: cwyc_checkpoints(agent_dir),
            }),
            names,
            mastery,
            every: every.max(1) as u64,
        }
    }
}

/// The status of `learner`.
pub fn status(learner: &Learner, names: &[String], mastered: &[bool], snapshot: u64) -> CwycStatus {
    CwycStatus {
        tasks: names.to_vec(),
        trials: learner.trials(),
        env_steps: learner.env_steps(),
        competence: learner.competence(),
        success_rates: learner.success_rates(),
        probabilities: learner.probabilities(),
        planner: learner.planner_matrix(),
        skill_updates: learner.skill_updates(),
        snapshot,
        mastered: mastered.to_vec(),
    }
}

impl LearningJob for CwycFit {
    fn name(&self) -> &'static str {
        "cwyc_fit"
    }

    fn due(&self, _ctx: &JobContext, _clock: &JobClock) -> Due {
        if self.served.has_finished() {
            Due::Now
        } else {
            Due::Later(None)
        }
    }

    fn run(&mut self, ctx: &JobContext) -> Result<JobReport, TrainError> {
        let trials = self.served.take_finished_at_most(TRIALS_PER_RUN);
        let n = trials.len();
        let mut guard = self.shared.state.lock().expect("cwyc state");
        let st = &mut *guard;
        for trial in trials {
            st.learner.end_trial(trial);
            let (learner, rng) = (&mut st.learner, &mut st.rng);
            ctx.pool.install(|| learner.train(rng));
        }
        let rates = st.learner.success_rates();
        for (t, &r) in rates.iter().enumerate() {
            if !st.mastered[t] && r >= self.mastery {
                st.mastered[t] = true;
                ctx.events.emit(
                    EventKind::TaskMastered,
                    format!(
                        "task {t} ({}) mastered: success rate {r:.2} after {} trials",
                        self.names[t],
                        st.learner.trials()
                    ),
                );
            }
        }
        let trials_done = st.learner.trials();
        let published = (trials_done >= st.saved_trials + self.every).then(|| {
            // Checkpoint first, then serve.
            let checkpoint = self.shared.save(st);
            Publication {
                what: format!("CWYC learner after {trials_done} trials"),
                event: EventKind::ModelUpdated,
                message: format!(
                    "CWYC learner after {trials_done} trials: competence {:.3}",
                    st.learner.competence()
                ),
                checkpoint,
            }
        });
        let snap = st.learner.snapshot();
        let status = status(&st.learner, &self.names, &st.mastered, snap.version());
        drop(guard);
        self.served.publish(snap, status);
        Ok(JobReport {
            loss: None,
            validation: None,
            epochs: n as u32,
            published,
        })
    }

    fn checkpointed(&self) -> Option<Arc<dyn Checkpointed>> {
        Some(self.shared.clone())
    }
}
