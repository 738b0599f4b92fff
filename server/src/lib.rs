//! # foresight-server
//!
//! The daemon's library. Layers, from the bottom:
//!
//! - [`model`], [`planning`], [`policy`]: the mathematics (ensembles, propagation,
//!   optimizers, costs, extracted policies). No Zenoh; files only in the checkpoint formats.
//! - [`fsutil`]: the one atomic, durable file write and the wall-clock helper.
//! - [`affinity`]: which CPUs the daemon's training and serving threads run on.
//! - [`store`]: the durable replay log. Knows nothing of the mathematics.
//! - [`trainer`]: the worker that runs an agent's learning jobs (the dynamics-model fit
//!   first). A job sees a narrow handle — the replay store, a read handle on the spec, an
//!   event sink, its thread pool — and publishes into its own slot and checkpoint
//!   directory. Knows nothing of the agent.
//! - [`apex`]: an agent's policy side — its served policy, the labels it learns from, the
//!   APEX schedule of `auto` mode and the reflex. Knows nothing of Zenoh.
//! - [`episodes`]: planner memory of live episodes, ended by terminal transitions, capped
//!   per agent and daemon-wide (least recently used evicted).
//! - [`agent`]: one hosted controller — its resolved spec, served model, planner memory
//!   per episode, replay store, events, statistics and trainer. Knows nothing of Zenoh.
//! - [`experiment`]: the thesis' comparisons as resumable, seeded experiments writing
//!   reports, raw JSON and SVG plots (`foresight experiment NAME`). Uses the planning and
//!   model layers like a user would; nothing below depends on it.
//! - [`service`] (feature `service`): the Zenoh queryables, the compute pool, the daemon's
//!   configuration and its lifecycle.

#![warn(missing_docs)]

pub mod affinity;
pub mod agent;
pub mod apex;
pub mod cwyc;
pub mod cwyc_serve;
pub mod episodes;
pub mod experiment;
pub mod fsutil;
pub mod model;
pub mod planning;
pub mod policy;
pub mod resources;
pub mod store;
pub mod trainer;

#[cfg(feature = "service")]
pub mod service;
