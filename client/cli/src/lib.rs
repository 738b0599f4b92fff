//! # foresight-cli
//!
//! The `foresight` command-line client of `foresightd` (`src/main.rs`) and what only it
//! needs. It is a crate of its own so that the client library, `foresight-client`, does
//! not depend on the daemon: the CLI's `demo` and `bench serve` embed a daemon
//! (`foresight-server`), the library never does.

#![warn(missing_docs)]

pub mod bench_adversarial;
pub mod bench_policy;
pub mod bench_serve;
