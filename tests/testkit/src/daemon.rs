//! `foresightd` as a child process.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use foresight_client::{Client, ClientConfig};

use crate::{fixtures::temp_dir, foresightd, free_port};

/// A `foresightd` child process with its own config file, data directory and endpoint.
///
/// It can be stopped ([`kill`](Self::kill), [`terminate`](Self::terminate)) and started
/// again ([`spawn`](Self::spawn)) on the same port and data, as a restart. SIGKILLed on
/// drop if still running.
pub struct Daemon {
    /// The binary.
    pub bin: PathBuf,
    /// Its config file.
    pub config: PathBuf,
    /// Its data directory.
    pub data_dir: PathBuf,
    /// The endpoint it listens on, `tcp/127.0.0.1:PORT`.
    pub endpoint: String,
    /// The file its stdout and stderr are appended to; `None`: stdout discarded, stderr
    /// shown with the test's output.
    pub log: Option<PathBuf>,
    /// Its `--log-level` filter.
    pub log_level: String,
    /// Its `--compute-threads`; `None`: the daemon's default (every core).
    pub compute_threads: Option<u32>,
    child: Option<Child>,
}

/// `$FORESIGHT_TEST_LOG`, else `default`.
fn log_level(default: &str) -> String {
    std::env::var("FORESIGHT_TEST_LOG").unwrap_or_else(|_| default.into())
}

impl Daemon {
    /// A daemon, not started yet, for `config_toml` (written to `data_dir` with the
    /// extension `.toml`, i.e. beside it) on `port` with `data_dir`; stderr shown, every
    /// core computes.
    pub fn new(config_toml: &str, data_dir: &Path, port: u16) -> Self {
        let config = data_dir.with_extension("toml");
        std::fs::write(&config, config_toml).expect("write config");
        Self {
            bin: foresightd(),
            config,
            data_dir: data_dir.to_path_buf(),
            endpoint: format!("tcp/127.0.0.1:{port}"),
            log: None,
            log_level: log_level("warn,zenoh=error"),
            compute_threads: None,
            child: None,
        }
    }

    /// [`new`](Self::new), started.
    pub fn start(config_toml: &str, data_dir: &Path, port: u16) -> Self {
        let mut d = Self::new(config_toml, data_dir, port);
        d.spawn();
        d
    }

    /// A started daemon in a fresh temporary directory `dir` (returned; named after
    /// `what`) on a free port: config `dir/foresightd.toml`, data `dir/data`, output
    /// appended to `dir/foresightd.log`, one compute thread (a light neighbour for tests
    /// that run in parallel).
    pub fn start_in_temp_dir(what: &str, config_toml: &str) -> (Self, PathBuf) {
        let dir = temp_dir(what);
        let config = dir.join("foresightd.toml");
        std::fs::write(&config, config_toml).expect("write config");
        let mut d = Self {
            bin: foresightd(),
            config,
            data_dir: dir.join("data"),
            endpoint: format!("tcp/127.0.0.1:{}", free_port()),
            log: Some(dir.join("foresightd.log")),
            log_level: log_level("warn,foresight_server=info"),
            compute_threads: Some(1),
            child: None,
        };
        d.spawn();
        (d, dir)
    }

    /// Starts the process (again, after a stop: same port, config and data).
    pub fn spawn(&mut self) {
        assert!(self.child.is_none(), "the daemon is already running");
        let mut cmd = Command::new(&self.bin);
        cmd.arg("--config")
            .arg(&self.config)
            .arg("--listen")
            .arg(&self.endpoint)
            .arg("--data-dir")
            .arg(&self.data_dir)
            .arg("--log-level")
            .arg(&self.log_level)
            .stdin(Stdio::null());
        if let Some(n) = self.compute_threads {
            cmd.arg("--compute-threads").arg(n.to_string());
        }
        match &self.log {
            Some(path) => {
                let log = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(path)
                    .expect("daemon log");
                cmd.stdout(log.try_clone().expect("log fd")).stderr(log);
            }
            None => {
                cmd.stdout(Stdio::null()).stderr(Stdio::inherit());
            }
        }
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", self.bin.display()));
        self.child = Some(child);
    }

    /// Client configuration for this daemon (30 s per query).
    pub fn client_config(&self) -> ClientConfig {
        ClientConfig {
            connect: vec![self.endpoint.clone()],
            timeout: Duration::from_secs(30),
            ..ClientConfig::default()
        }
    }

    /// Connects a client and waits (up to 30 s) until the daemon answers.
    pub async fn client(&self) -> Client {
        connect_client(&self.client_config()).await
    }

    /// Sends SIGTERM and waits for the exit status, SIGKILLing after `grace`; `None` if it
    /// was not running.
    pub fn terminate(&mut self, grace: Duration) -> Option<ExitStatus> {
        let mut child = self.child.take()?;
        // std has no SIGTERM; `kill(1)` avoids a libc dependency.
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(child.id().to_string())
            .status();
        let until = Instant::now() + grace;
        while Instant::now() < until {
            if let Ok(Some(status)) = child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        child.wait().ok()
    }

    /// SIGKILLs the daemon (a crash) and reaps it.
    pub fn kill(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Connects a client with `cfg` and waits (up to 30 s) until a daemon answers it.
pub async fn connect_client(cfg: &ClientConfig) -> Client {
    let client = Client::connect(cfg).await.expect("connect");
    client
        .wait_for_daemon(Duration::from_secs(30))
        .await
        .expect("a daemon answers");
    client
}
