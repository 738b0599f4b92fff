//! # foresight-cli
//!
//! The `foresight` command-line client of `foresightd` (`src/main.rs`) and what only it
//! needs. It is a crate of its own so that the client library, `foresight-client`, does
//! not depend on the daemon: the CLI's `demo` and `bench serve` embed a daemon
//! (`foresight-server`), the library never does.

#![warn(missing_docs)]

pub mod bench_adversarial;
pub mod bench_cwyc;
pub mod bench_policy;
pub mod bench_router;
pub mod bench_serve;
pub mod relay;
pub mod router;

/// A TCP port on 127.0.0.1 that was free when asked.
pub fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// The `q` quantile of sorted `v` (0 when empty).
pub(crate) fn pct(v: &[u64], q: f64) -> u64 {
    v.get(((v.len() as f64 - 1.0) * q).round() as usize)
        .copied()
        .unwrap_or(0)
}
