//! # foresight-server
//!
//! The daemon's library. Layers, from the bottom:
//!
//! - [`model`], [`planning`]: the mathematics (ensembles, propagation, optimizers, costs).
//!   No I/O, no async, no Zenoh.
//! - [`agent`]: one hosted controller — its resolved spec, model slot, planner memory per
//!   episode, replay store and statistics. Knows nothing of Zenoh.
//! - [`store`]: the durable replay log. Knows nothing of the mathematics.
//! - [`trainer`]: the training worker of ensemble agents and their checkpoints.
//! - [`service`] (feature `service`): the Zenoh queryables, the compute pool, the daemon's
//!   configuration and its lifecycle.

#![warn(missing_docs)]

pub mod agent;
pub mod model;
pub mod planning;
pub mod resources;
pub mod store;
pub mod trainer;

#[cfg(feature = "service")]
pub mod service;
