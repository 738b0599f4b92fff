//! Entering a network namespace, and a delaying TCP relay inside one (`foresight relay`):
//! link delay for emulated hosts on kernels without `sch_netem`.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use crate::{foresight_cli, Proc, Topology};

/// Moves the calling thread into network namespace `ns` (threads it spawns from now on are
/// born there; sockets it opens belong there).
pub fn enter_netns(ns: &str) -> Result<(), String> {
    use std::os::fd::AsRawFd;
    extern "C" {
        fn setns(fd: i32, nstype: i32) -> i32;
    }
    const CLONE_NEWNET: i32 = 0x4000_0000;
    let f = std::fs::File::open(format!("/run/netns/{ns}")).map_err(|e| format!("{ns}: {e}"))?;
    // SAFETY: a plain syscall on an open descriptor; only this thread's namespace changes.
    let rc = unsafe { setns(f.as_raw_fd(), CLONE_NEWNET) };
    if rc == 0 {
        Ok(())
    } else {
        Err(format!("setns {ns}: {}", std::io::Error::last_os_error()))
    }
}

/// A delaying TCP relay from `listen` to `target`: `foresight relay` running in a namespace,
/// killed on drop.
pub struct Relay {
    _proc: Proc,
}

impl Relay {
    /// Starts relaying in namespace `ns`, adding `one_way` to each direction; returns once
    /// it listens.
    pub fn start(
        ns: &str,
        listen: SocketAddr,
        target: SocketAddr,
        one_way: Duration,
    ) -> Result<Self, String> {
        let log = std::env::temp_dir().join(format!(
            "foresight-relay-{}-{}-{}.log",
            std::process::id(),
            listen.ip(),
            listen.port()
        ));
        let _ = std::fs::remove_file(&log);
        let mut cmd = Topology::command(ns, foresight_cli());
        cmd.arg("relay")
            .arg("--listen")
            .arg(listen.to_string())
            .arg("--to")
            .arg(target.to_string())
            .arg("--delay-ms")
            .arg(format!("{}", one_way.as_secs_f64() * 1e3));
        let mut proc = Proc::spawn("relay", cmd, &log);
        let until = Instant::now() + Duration::from_secs(10);
        loop {
            let text = proc.log_text();
            if text.contains("relay listening") {
                return Ok(Self { _proc: proc });
            }
            if proc.exited() || Instant::now() > until {
                return Err(format!("relay {listen} → {target} did not start: {text}"));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}
