//! Helpers of the end-to-end tests: spawn the real `foresightd` binary on a free loopback
//! port with its own data directory, and connect clients to it.
//!
//! The binaries must be built first (`cargo build --release --bins`); they are looked up
//! next to the test executable's target directory, or through the `FORESIGHTD` and
//! `FORESIGHT_CLI` environment variables.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use foresight_client::{Client, ClientConfig};

/// The profile directory (`target/release` or `target/debug`) the tests were built into.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test-binary>
    exe.parent()
        .and_then(Path::parent)
        .expect("test executable lives in target/<profile>/deps")
        .to_path_buf()
}

/// Path of a workspace binary, from `var` or the target directory.
pub fn binary(name: &str, var: &str) -> PathBuf {
    if let Some(p) = std::env::var_os(var) {
        return PathBuf::from(p);
    }
    let p = profile_dir().join(name);
    assert!(
        p.exists(),
        "{} not found: build the binaries first (cargo build --release --bins) or set {var}",
        p.display()
    );
    p
}

/// Path of `foresightd`.
pub fn foresightd() -> PathBuf {
    binary("foresightd", "FORESIGHTD")
}

/// Path of the `foresight` CLI.
pub fn foresight_cli() -> PathBuf {
    binary("foresight", "FORESIGHT_CLI")
}

/// A free TCP port on 127.0.0.1.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("free port")
}

/// A `foresightd` child process; SIGKILLed on drop unless stopped.
pub struct DaemonProcess {
    child: Option<Child>,
    /// Its endpoint, `tcp/127.0.0.1:PORT`.
    pub endpoint: String,
    /// Its data directory.
    pub data_dir: PathBuf,
    /// Its config file.
    pub config: PathBuf,
}

impl DaemonProcess {
    /// Starts `foresightd --config <config_toml written to data_dir/../daemon.toml>` on
    /// `port` with `data_dir`.
    pub fn start(config_toml: &str, data_dir: &Path, port: u16) -> Self {
        let config = data_dir.with_extension("toml");
        std::fs::write(&config, config_toml).expect("write config");
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let child = Command::new(foresightd())
            .arg("--config")
            .arg(&config)
            .arg("--listen")
            .arg(&endpoint)
            .arg("--data-dir")
            .arg(data_dir)
            .arg("--log-level")
            .arg(std::env::var("FORESIGHT_TEST_LOG").unwrap_or_else(|_| "warn,zenoh=error".into()))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn foresightd");
        Self {
            child: Some(child),
            endpoint,
            data_dir: data_dir.to_path_buf(),
            config,
        }
    }

    /// Client configuration for this daemon.
    pub fn client_config(&self) -> ClientConfig {
        ClientConfig {
            connect: vec![self.endpoint.clone()],
            timeout: Duration::from_secs(30),
            ..ClientConfig::default()
        }
    }

    /// Connects a client and waits until the daemon answers.
    pub async fn client(&self) -> Client {
        let client = Client::connect(&self.client_config())
            .await
            .expect("connect");
        client
            .wait_for_daemon(Duration::from_secs(30))
            .await
            .expect("daemon answers");
        client
    }

    /// Sends SIGTERM and waits for the exit status (SIGKILL after `grace`).
    pub fn terminate(&mut self, grace: Duration) -> Option<std::process::ExitStatus> {
        let mut child = self.child.take()?;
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

    /// SIGKILLs the daemon (a crash).
    pub fn kill(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for DaemonProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A config with one ground-truth pendulum agent planned by random shooting.
pub fn pendulum_config(budget: u32) -> String {
    format!(
        r#"
[[agents]]
name = "pendulum"
env = "pendulum"
seed = 1
planner = {{ kind = "random_shooting", budget = {budget}, horizon = 30 }}
"#
    )
}
