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

/// A loopback endpoint on a free port and an empty scratch data directory for a daemon a
/// benchmark embeds (`foresight-bench-NAME-PID-PORT` under the temporary directory); the
/// directory is removed when this is dropped, so a benchmark leaves nothing behind even
/// when it fails.
pub struct Scratch {
    /// `tcp/127.0.0.1:PORT`.
    pub endpoint: String,
    /// The data directory (absent until the daemon creates it).
    pub data_dir: std::path::PathBuf,
}

impl Scratch {
    /// A free port and the (emptied) directory for benchmark `name`.
    pub fn new(name: &str) -> anyhow::Result<Self> {
        let port = free_port()?;
        let data_dir = std::env::temp_dir().join(format!(
            "foresight-bench-{name}-{}-{port}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&data_dir);
        Ok(Self {
            endpoint: format!("tcp/127.0.0.1:{port}"),
            data_dir,
        })
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.data_dir);
    }
}

/// The `q` quantile of sorted `v` (0 when empty).
pub(crate) fn pct(v: &[u64], q: f64) -> u64 {
    v.get(((v.len() as f64 - 1.0) * q).round() as usize)
        .copied()
        .unwrap_or(0)
}
