//! The dense-network kernel: an ensemble of E independent multi-layer perceptrons,
//! evaluated together on batches, with a vectorised activation, a backward pass and
//! AdamW. Pure computation; nothing here knows about ensembles' statistics, rollouts or
//! files.
//!
//! | module | job |
//! | --- | --- |
//! | [`dispatch`] | which instruction set the vectorised loops run in ([`Isa`], [`isa`]) |
//! | [`gemm`] | row-major products on single-threaded `matrixmultiply::sgemm` |
//! | [`approx`] | branch-free `exp`, `ln`, softplus, sigmoid, normal quantile |
//! | [`noise`] | counter-based standard normal numbers for rollouts |
//! | `vector` | the hand-written kernels' vector type (`Simd`: AVX2, AVX-512), its `exp`, SiLU and tanh, and the SiLU pass of the sgemm layers |
//! | [`activation`] | activations, their derivatives, the fused bias + activation pass |
//! | [`mlp`] | one member: [`Mlp`], forward (inference, training) and backward pass |
//! | [`adamw`] | the optimiser, [`AdamW`] |
//! | [`head`] | the Gaussian output head: [`Decode`] and the NLL loss |
//! | [`packed`] | [`PackedNets`], the packed AVX-512 and AVX2 inference kernels, and [`Members`] |
//! | [`batch`] | all members over their rows in parallel: [`run_batched`], [`run_members`] |
//!
//! Each module uses only modules above it in the table. The kernel imports nothing from
//! the rest of [`crate::model`]; the ensemble and the rollout build on it.
//!
//! Every public item is re-exported here, so `crate::model::kernel::X` is the path to use.

pub mod activation;
pub mod adamw;
pub mod approx;
pub mod batch;
pub mod dispatch;
pub mod gemm;
pub mod head;
pub mod mlp;
pub mod noise;
pub mod packed;
mod vector;

pub use activation::{activate, activation_grad, bias_activation, bias_activation_deriv};
pub use adamw::AdamW;
pub use approx::{
    exp_approx, exp_approx_with, ln_approx, ln_in_place, normal_quantile, sigmoid, softplus,
};
pub use batch::{
    run_batched, run_members, task_count, BatchWorkspace, ROW_CHUNK, TASKS_PER_THREAD, TASK_ROWS,
};
pub use dispatch::{isa, Isa};
pub(crate) use gemm::gemm;
pub(crate) use head::nll_grad;
pub use head::Decode;
pub use mlp::{Dense, Mlp, MlpBuffers, TrainCache};
pub use noise::{counter_normal, fill_normals};
pub use packed::{Members, PackedNets};
