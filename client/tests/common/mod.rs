//! Helpers of the client's integration tests: the real `foresightd` binary as a child
//! process on a free loopback port with its own data directory.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The daemon binary: `$FORESIGHTD`, else `foresightd` in this test's profile directory,
/// else `target/release/foresightd` of the workspace.
pub fn foresightd() -> PathBuf {
    if let Some(p) = std::env::var_os("FORESIGHTD") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> → target/<profile>/foresightd
    let profile = exe.parent().and_then(Path::parent).expect("profile dir");
    let candidates = [
        profile.join("foresightd"),
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/release/foresightd"),
    ];
    for c in &candidates {
        if c.exists() {
            return c.clone();
        }
    }
    panic!(
        "foresightd not found at {candidates:?}: build it with \
         `cargo build --release -p foresight-server --bin foresightd` or set FORESIGHTD"
    );
}

/// A free loopback TCP port.
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a free port");
    l.local_addr().expect("local addr").port()
}

/// A `foresightd` child process.
pub struct Daemon {
    /// The binary.
    pub bin: PathBuf,
    /// Its config file.
    pub config: PathBuf,
    /// Its data directory.
    pub data: PathBuf,
    /// The endpoint it listens on.
    pub endpoint: String,
    /// Where its output goes.
    pub log: PathBuf,
    /// The running process.
    pub child: Option<Child>,
}

impl Daemon {
    /// Starts the process.
    pub fn spawn(&mut self) {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .expect("daemon log");
        let child = Command::new(&self.bin)
            .arg("--config")
            .arg(&self.config)
            .arg("--listen")
            .arg(&self.endpoint)
            .arg("--data-dir")
            .arg(&self.data)
            .arg("--log-level")
            .arg("warn,foresight_server=info")
            .arg("--compute-threads")
            .arg("1")
            .stdin(Stdio::null())
            .stdout(log.try_clone().expect("log fd"))
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", self.bin.display()));
        self.child = Some(child);
    }

    /// SIGKILL and reap.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill().expect("SIGKILL the daemon");
            c.wait().expect("reap the daemon");
        }
    }

    /// SIGTERM, SIGKILL after 10 s.
    pub fn terminate(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = Command::new("kill")
                .arg("-TERM")
                .arg(c.id().to_string())
                .status();
            let until = Instant::now() + Duration::from_secs(10);
            while Instant::now() < until {
                if c.try_wait().ok().flatten().is_some() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A fresh temporary directory.
pub fn temp_dir(what: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "foresight-{what}-{}-{}",
        std::process::id(),
        rand::random::<u32>()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A daemon started with `config_toml` in a fresh directory on a free port.
pub fn start_daemon(what: &str, config_toml: &str) -> (Daemon, PathBuf) {
    let dir = temp_dir(what);
    let config = dir.join("foresightd.toml");
    std::fs::write(&config, config_toml).unwrap();
    let mut d = Daemon {
        bin: foresightd(),
        config,
        data: dir.join("data"),
        endpoint: format!("tcp/127.0.0.1:{}", free_port()),
        log: dir.join("foresightd.log"),
        child: None,
    };
    d.spawn();
    (d, dir)
}
