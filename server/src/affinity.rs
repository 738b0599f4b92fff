//! CPU affinity of the daemon's own threads: the training workers on some cores, the
//! planning and io pools on the others (Linux; elsewhere a no-op).
//!
//! An `act` reply passes through several threads (Zenoh's, the planning pool's, the
//! client's); whenever one of them runs on the core a training thread is using, the reply
//! is late by milliseconds, `nice` or `SCHED_IDLE` notwithstanding. Pinning only the
//! daemon's own pools and the trainer does not help, as Zenoh's threads still go there:
//! the training cores must be kept for the training threads alone
//! ([`Placement::apply`]; `foresight bench cwyc` measures it, `server/BENCHMARKS.md` has
//! the figures).

/// A set of CPUs (up to 1024), as the kernel's `cpu_set_t`.
#[derive(Clone, Copy, PartialEq, Eq)]
#[repr(transparent)]
pub struct CpuSet([u64; 16]);

impl std::fmt::Debug for CpuSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.cpus()).finish()
    }
}

impl CpuSet {
    /// The set of `cpus` (those ≥ 1024 are ignored).
    pub fn of(cpus: &[usize]) -> Self {
        let mut s = [0u64; 16];
        for &c in cpus.iter().filter(|&&c| c < 1024) {
            s[c / 64] |= 1 << (c % 64);
        }
        Self(s)
    }

    /// The CPUs in the set, increasing.
    pub fn cpus(&self) -> Vec<usize> {
        (0..1024)
            .filter(|&c| self.0[c / 64] >> (c % 64) & 1 == 1)
            .collect()
    }
}

/// How the daemon's threads share the CPUs: `serving` for the planning and io pools,
/// `training` for the training workers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    /// CPUs of the planning, heavy-planning and io pools.
    pub serving: CpuSet,
    /// CPUs of the training workers and their pools.
    pub training: CpuSet,
}

impl Placement {
    /// The last `training_cores` of `allowed` for training, the others for serving; `None`
    /// when that leaves either side empty.
    pub fn split(allowed: &[usize], training_cores: usize) -> Option<Self> {
        if training_cores == 0 || allowed.len() <= training_cores {
            return None;
        }
        let (serving, training) = allowed.split_at(allowed.len() - training_cores);
        Some(Self {
            serving: CpuSet::of(serving),
            training: CpuSet::of(training),
        })
    }
}

impl Placement {
    /// The placement for `training_cores` over the CPUs the process had the first time
    /// this was called (a process that hosts several daemons places them alike).
    pub fn for_process(training_cores: usize) -> Option<Self> {
        static CPUS: std::sync::OnceLock<Vec<usize>> = std::sync::OnceLock::new();
        Self::split(CPUS.get_or_init(allowed), training_cores)
    }

    /// Moves every thread of the process but the training threads (named
    /// `foresight-train…`) to the serving CPUs; threads created later inherit the mask of
    /// their creator, and training threads place themselves on the training CPUs.
    pub fn apply(&self) {
        pin_process_except_training(self.serving);
    }
}

#[cfg(target_os = "linux")]
extern "C" {
    fn sched_getaffinity(pid: i32, size: usize, mask: *mut CpuSet) -> i32;
    fn sched_setaffinity(pid: i32, size: usize, mask: *const CpuSet) -> i32;
}

/// The CPUs the calling thread may run on (every available core where affinity is not
/// supported).
pub fn allowed() -> Vec<usize> {
    #[cfg(target_os = "linux")]
    {
        let mut set = CpuSet([0; 16]);
        // SAFETY: pid 0 is the calling thread; `set` is a writable cpu_set_t of its size.
        if unsafe { sched_getaffinity(0, std::mem::size_of::<CpuSet>(), &mut set) } == 0 {
            return set.cpus();
        }
    }
    let n = std::thread::available_parallelism().map_or(1, |n| n.get());
    (0..n).collect()
}

/// Restricts the calling thread to `set`; logs and leaves it as it was if the kernel
/// refuses (for example a set outside the process's cpuset).
pub fn pin_current(set: CpuSet) {
    if let Err(e) = set_affinity(0, set) {
        tracing::warn!("could not pin a thread to CPUs {:?}: {e}", set.cpus());
    }
}

/// Restricts every thread of the process that exists now, but the training threads, to
/// `set`. Linux only.
fn pin_process_except_training(set: CpuSet) {
    #[cfg(target_os = "linux")]
    {
        let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
            return;
        };
        for t in tasks.flatten() {
            let Some(tid) = t.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
                continue;
            };
            let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
            if comm.starts_with("foresight-train") {
                continue;
            }
            if let Err(e) = set_affinity(tid, set) {
                tracing::debug!("could not pin thread {tid}: {e}");
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = set;
}

/// `sched_setaffinity` of thread `tid` (0: the calling thread); a no-op but on Linux.
fn set_affinity(tid: i32, set: CpuSet) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `tid` is 0 or a thread of this process; `set` outlives the call.
        if unsafe { sched_setaffinity(tid, std::mem::size_of::<CpuSet>(), &set) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (tid, set);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_keeps_the_last_cores_for_training() {
        let p = Placement::split(&[0, 1, 2, 3], 1).unwrap();
        assert_eq!(p.serving.cpus(), vec![0, 1, 2]);
        assert_eq!(p.training.cpus(), vec![3]);
        let p = Placement::split(&[2, 5, 7], 2).unwrap();
        assert_eq!(p.serving.cpus(), vec![2]);
        assert_eq!(p.training.cpus(), vec![5, 7]);
        assert_eq!(Placement::split(&[0, 1], 0), None);
        assert_eq!(Placement::split(&[0, 1], 2), None);
        assert_eq!(Placement::split(&[0], 1), None);
        assert_eq!(
            CpuSet::of(&[0, 63, 64, 1023, 2000]).cpus(),
            vec![0, 63, 64, 1023]
        );
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_pinned_thread_runs_only_on_its_cpus() {
        let all = allowed();
        if all.len() < 2 {
            return;
        }
        let last = *all.last().unwrap();
        let seen = std::thread::spawn(move || {
            pin_current(CpuSet::of(&[last]));
            allowed()
        })
        .join()
        .unwrap();
        assert_eq!(seen, vec![last]);
        assert_eq!(allowed(), all, "the spawning thread keeps its CPUs");
    }

    /// Placing the process moves every thread to the serving CPUs but the training
    /// threads, which keep theirs (this test's process is its own under nextest).
    #[cfg(target_os = "linux")]
    #[test]
    fn applying_a_placement_spares_the_training_threads() {
        let all = allowed();
        let Some(p) = Placement::split(&all, 1) else {
            return;
        };
        // Each thread says it runs (its name is set by then) and waits for the placement.
        let spawn = |name: &str| {
            let (tx, rx) = std::sync::mpsc::channel::<()>();
            let (ready_tx, ready_rx) = std::sync::mpsc::channel::<()>();
            let t = std::thread::Builder::new()
                .name(name.into())
                .spawn(move || {
                    ready_tx.send(()).unwrap();
                    rx.recv().unwrap();
                    allowed()
                })
                .unwrap();
            ready_rx.recv().unwrap();
            (tx, t)
        };
        let (go_trainer, trainer) = spawn("foresight-train-x");
        let (go_other, other) = spawn("some-worker");
        p.apply();
        go_trainer.send(()).unwrap();
        go_other.send(()).unwrap();
        assert_eq!(trainer.join().unwrap(), all);
        assert_eq!(other.join().unwrap(), p.serving.cpus());
        assert_eq!(allowed(), p.serving.cpus());
    }
}
