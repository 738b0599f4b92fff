//! A TCP relay that delays every byte by a fixed time each way: link delay for emulated
//! hosts on kernels without `sch_netem`. Runs inside a network namespace; stopped (and its
//! connections shut) on drop. Bytes pass through untouched, so TLS runs end to end.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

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

/// A delaying TCP relay from `listen` to `target`.
pub struct Relay {
    stop: Arc<AtomicBool>,
    conns: Arc<Mutex<Vec<TcpStream>>>,
    acceptor: Option<std::thread::JoinHandle<()>>,
}

impl Relay {
    /// Starts relaying in namespace `ns`, adding `one_way` to each direction.
    pub fn start(
        ns: &str,
        listen: SocketAddr,
        target: SocketAddr,
        one_way: Duration,
    ) -> Result<Self, String> {
        let stop = Arc::new(AtomicBool::new(false));
        let conns = Arc::new(Mutex::new(Vec::new()));
        let (ready_tx, ready_rx) = mpsc::channel();
        let (s, c, ns) = (stop.clone(), conns.clone(), ns.to_string());
        let acceptor = std::thread::spawn(move || {
            let listener = enter_netns(&ns).and_then(|()| {
                let l = TcpListener::bind(listen).map_err(|e| format!("bind {listen}: {e}"))?;
                l.set_nonblocking(true).map_err(|e| e.to_string())?;
                Ok(l)
            });
            let listener = match listener {
                Ok(l) => {
                    let _ = ready_tx.send(Ok(()));
                    l
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            while !s.load(Ordering::Acquire) {
                match listener.accept() {
                    Ok((down, _)) => {
                        let _ = down.set_nonblocking(false);
                        let Ok(up) = TcpStream::connect(target) else {
                            continue;
                        };
                        let _ = (down.set_nodelay(true), up.set_nodelay(true));
                        let mut list = c.lock().unwrap();
                        for (a, b) in [(&down, &up), (&up, &down)] {
                            if let (Ok(r), Ok(w)) = (a.try_clone(), b.try_clone()) {
                                pump(r, w, one_way);
                            }
                        }
                        list.push(down);
                        list.push(up);
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
        });
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .map_err(|e| format!("relay did not start: {e}"))??;
        Ok(Self {
            stop,
            conns,
            acceptor: Some(acceptor),
        })
    }
}

/// Copies `r` to `w`, each chunk released `delay` after it was read.
fn pump(mut r: TcpStream, mut w: TcpStream, delay: Duration) {
    let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
    std::thread::spawn(move || {
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            match r.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if tx
                        .send((Instant::now() + delay, buf[..n].to_vec()))
                        .is_err()
                    {
                        break;
                    }
                }
            }
        }
    });
    std::thread::spawn(move || {
        while let Ok((due, bytes)) = rx.recv() {
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            if w.write_all(&bytes).is_err() {
                break;
            }
        }
        let _ = w.shutdown(Shutdown::Write);
    });
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(a) = self.acceptor.take() {
            let _ = a.join();
        }
        for c in self.conns.lock().unwrap().drain(..) {
            let _ = c.shutdown(Shutdown::Both);
        }
    }
}
