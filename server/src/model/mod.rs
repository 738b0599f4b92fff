//! Learned dynamics models: probabilistic ensembles (PETS / PETSUS, thesis 5.2.2–5.2.5)
//! with separated aleatoric and epistemic uncertainty, evaluated at GEMM speed.
//!
//! Everything here is pure computation (rayon for parallelism) except
//! [`checkpoint`], which reads and writes files.
//!
//! # Model
//!
//! An [`Ensemble`] holds `E` members (default 5 × 4 hidden layers × 200 SiLU, from
//! [`foresight_proto::EnsembleSpec`]). Member `k` maps the normalised `[obs, act]` to the
//! mean and raw log-variance of a diagonal Gaussian over the normalised
//! `[next_obs − obs, reward?]`; the log-variance is soft-clamped,
//! `lv = max − softplus(max − lv); lv = min + softplus(lv − min)`, with `min_logvar` /
//! `max_logvar` of the spec **in normalised target units** (the target is divided by its
//! training standard deviation, so the bounds do not depend on the scale of each state
//! coordinate). All predictions leave the model in data units.
//!
//! # For the planner
//!
//! ```ignore
//! use foresight_server::model::{Ensemble, RolloutRequest, RolloutWorkspace};
//! let mut ws = RolloutWorkspace::default();          // one per planning thread, reused
//! let req = RolloutRequest {
//!     start_obs: &obs,                                // obs_dim
//!     actions: &actions,                              // n_seq × horizon × act_dim
//!     n_seq, horizon, particles: 20,
//!     propagation: Propagation::Ts1,                  // or TsInf, Expectation
//!     uncertainty: true,                              // run the PETSUS mean path
//!     seed,
//! };
//! model.rollout(&req, &mut ws, |step| {
//!     // step.h; step.states / step.next_states: n_seq × P × obs_dim (particle j of
//!     // sequence s is row s·P + j); step.reward: Option<n_seq × P>;
//!     // step.uncertainty: Option<StepUncertainty> with per-sequence
//!     // aleatoric_var / epistemic_var (eq. 5.15/5.16), aleatoric_entropy /
//!     // epistemic_entropy (eq. 5.13/5.14), and the mean-path states.
//! })?;
//! ```
//!
//! [`Ensemble::rollout_until`] (the planner's entry point) cuts the sequences into one
//! parallel task per thread, each running the whole horizon for its sequences (their
//! particles plus the mean path, `E` extra rows per sequence); a thread that finishes
//! first takes over half of another's remaining sequences at its next step. It calls a
//! `Fn + Sync` callback per task and step with the task's sequence range; [`Ensemble::rollout`]
//! replays the stored horizon to an `FnMut` callback with all sequences per step. Neither
//! allocates once the workspace has grown. It is `&self`: share the model as
//! `Arc<Ensemble>` between query threads, each with its own [`RolloutWorkspace`].
//! Rollouts are deterministic for a given `seed` (independent of the thread count).
//!
//! # For the trainer
//!
//! ```ignore
//! let mut next = (*current).clone();                  // never train the published model
//! let report = next.fit(&Transitions { obs, act, next_obs, reward: None },
//!                       &TrainConfig { seed, ..TrainConfig::from_spec(&spec) })?;
//! next.set_version(current.version() + 1);
//! checkpoint::save(&next, &dir)?;                     // atomic
//! slot.store(Arc::new(next));
//! ```
//!
//! [`Ensemble::fit`] recomputes the normaliser from its training split, holds out
//! `validation_fraction` for early stopping, and trains each member on its own
//! bootstrap resample with AdamW. One-step predictions: [`Ensemble::predict`] /
//! [`Ensemble::predict_into`] → [`MemberPredictions`] (per-member means and variances,
//! plus [`MemberPredictions::aleatoric_var`] and [`MemberPredictions::epistemic_var`]).
//!
//! # Checkpoints
//!
//! [`checkpoint::save`] / [`checkpoint::load`]: a directory with `model.safetensors`
//! (weights and normaliser) and `model.json` (architecture, version); see [`checkpoint`]
//! for the tensor names. Loading gives bit-identical predictions.
//!
//! # Uncertainties
//!
//! Per planning step `h` and per sequence (its particle set), on the PETSUS mean path
//! (member `k` is fed its own previous mean, members in fixed order), summed over the
//! observation dimensions, variances over members being population variances:
//!
//! | field of [`StepUncertainty`] | thesis | formula |
//! | --- | --- | --- |
//! | `aleatoric_var` | eq. 5.15 | `Σ_d mean_k Σᵏ_d` |
//! | `epistemic_var` | eq. 5.16 | `Σ_d Var_k[μᵏ_d] + Var_k[Σᵏ_d]` |
//! | `aleatoric_entropy` | eq. 5.13 | `mean_k Σ_d ½ ln(2πe Σᵏ_d)` |
//! | `epistemic_entropy` | eq. 5.14 | `Σ_d ½ ln(2πe (Var_k[μᵏ_d] + ε)) + ½ ln(2πe (Var_k[Σᵏ_d] + ε))` |
//!
//! The entropy form of 𝔈 is the entropy of a diagonal Gaussian fitted to the members'
//! parameters (ε = [`rollout::ENTROPY_VAR_FLOOR`] keeps it finite when members agree).
//!
//! # Performance
//!
//! Predictions and rollouts use the members' weights packed once per model snapshot
//! ([`kernel::Members::packed`], dropped whenever the weights may change) for an AVX-512
//! or AVX2 kernel ([`kernel::PackedNets`]) that runs rows through all layers in blocks held
//! feature-major on the stack, with the activation and the output decoding applied in
//! registers: small row batches then cost no weight repacking. On the generic path,
//! for layers wider than 512, and in training, each layer is one `matrixmultiply::sgemm`
//! call followed by a fused bias + activation pass. The vectorised loops run in an
//! AVX-512, AVX2 or baseline build chosen once per process ([`kernel::isa`];
//! `FORESIGHT_ISA=avx2|generic` forces a lower one): results are reproducible on a given
//! machine and may differ in the last bits between instruction sets.
//!
//! sgemm is single-threaded — the workspace depends on `matrixmultiply` **without** its
//! `threading` feature, which is the `MATMUL_NUM_THREADS=1` behaviour; do not enable it —
//! and rayon parallelises: predictions and training batches go through
//! [`kernel::run_batched`], which cuts the rows of all members into equal contiguous
//! ranges, a few tasks per thread (so that the others can steal from a preempted thread);
//! rollouts run one whole-horizon task per set of sequences ([`kernel::run_members`]
//! inside each). Results never depend on the split or the thread count; rollout noise is
//! counter-based for that reason ([`kernel::counter_normal`]). The hot path does not
//! allocate except matrixmultiply's own packing buffer inside each sgemm call (training,
//! generic path).
//!
//! # Benchmark
//!
//! [`bench::run`] measures this machine's sgemm peak and the ensemble forward pass,
//! rollout and training speed, returning a serialisable [`bench::Report`].

pub mod bench;
pub mod checkpoint;
pub mod ensemble;
pub mod kernel;
pub mod rollout;

pub use ensemble::{
    Ensemble, MemberPredictions, Normalizer, TrainConfig, TrainReport, Transitions,
};
pub use kernel::BatchWorkspace;
pub(crate) use rollout::SharedOut;
pub use rollout::{RolloutRequest, RolloutStep, RolloutWorkspace, StepUncertainty, Trajectories};

/// Errors of the model layer.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A slice has the wrong length for the model's dimensions.
    #[error("shape: {0}")]
    Shape(String),
    /// The spec cannot be built.
    #[error("config: {0}")]
    Config(String),
    /// The training data is unusable (too few rows, NaN/Inf).
    #[error("data: {0}")]
    Data(String),
    /// A checkpoint is missing, malformed or does not match.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// An I/O error while reading or writing a checkpoint.
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}
#[cfg(test)]
mod tests;
