//! A TCP relay that delays every byte by a fixed time each way: link delay without root or
//! `tc netem` (`foresight relay`, `bench router`, and the emulated-host tests on kernels
//! without `sch_netem`). Bytes pass through untouched, so TLS runs end to end.
//!
//! Each direction of a connection is a reader thread that timestamps chunks and a writer
//! thread that releases each chunk at its due time, so the delay does not add up over a
//! burst and the link's bandwidth is not limited by it.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A delaying TCP relay; stopped, and its connections shut, on drop.
pub struct Relay {
    local: SocketAddr,
    stop: Arc<AtomicBool>,
    conns: Arc<Mutex<Vec<TcpStream>>>,
    acceptor: Option<JoinHandle<()>>,
}

impl Relay {
    /// Listens on `listen` (port 0: any free port, see [`local_addr`](Self::local_addr))
    /// and relays every connection to `target`, adding `one_way` to each direction.
    pub fn start(
        listen: SocketAddr,
        target: SocketAddr,
        one_way: Duration,
    ) -> std::io::Result<Self> {
        let listener = TcpListener::bind(listen)?;
        listener.set_nonblocking(true)?;
        let local = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let conns = Arc::new(Mutex::new(Vec::new()));
        let (s, c) = (stop.clone(), conns.clone());
        let acceptor = std::thread::Builder::new()
            .name("foresight-relay".into())
            .spawn(move || {
                while !s.load(Ordering::Acquire) {
                    match listener.accept() {
                        Ok((down, _)) => {
                            let _ = down.set_nonblocking(false);
                            let Ok(up) = TcpStream::connect(target) else {
                                continue;
                            };
                            let _ = (down.set_nodelay(true), up.set_nodelay(true));
                            for (a, b) in [(&down, &up), (&up, &down)] {
                                if let (Ok(r), Ok(w)) = (a.try_clone(), b.try_clone()) {
                                    pump(r, w, one_way);
                                }
                            }
                            let mut list = c.lock().unwrap_or_else(|e| e.into_inner());
                            list.push(down);
                            list.push(up);
                        }
                        Err(_) => std::thread::sleep(Duration::from_millis(5)),
                    }
                }
            })?;
        Ok(Self {
            local,
            stop,
            conns,
            acceptor: Some(acceptor),
        })
    }

    /// The address it listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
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
        for c in self
            .conns
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .drain(..)
        {
            let _ = c.shutdown(Shutdown::Both);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An echo server behind a relay: a round trip takes at least twice the one-way delay,
    /// and the bytes come back unchanged.
    #[test]
    fn delays_each_direction_and_passes_bytes_untouched() {
        let echo = TcpListener::bind("127.0.0.1:0").unwrap();
        let target = echo.local_addr().unwrap();
        std::thread::spawn(move || {
            let (mut s, _) = echo.accept().unwrap();
            let mut buf = [0u8; 1024];
            while let Ok(n) = s.read(&mut buf) {
                if n == 0 || s.write_all(&buf[..n]).is_err() {
                    break;
                }
            }
        });
        let one_way = Duration::from_millis(30);
        let relay = Relay::start("127.0.0.1:0".parse().unwrap(), target, one_way).unwrap();
        let mut c = TcpStream::connect(relay.local_addr()).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let msg: Vec<u8> = (0..=255u8).collect();
        let t = Instant::now();
        c.write_all(&msg).unwrap();
        let mut back = vec![0u8; msg.len()];
        c.read_exact(&mut back).unwrap();
        let rtt = t.elapsed();
        assert_eq!(back, msg);
        assert!(
            rtt >= 2 * one_way,
            "round trip {rtt:?} under 2 × {one_way:?}"
        );
    }
}
