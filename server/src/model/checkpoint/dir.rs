//! A directory of versioned checkpoints: naming, the `CURRENT` pointer, retention,
//! quarantine of unusable checkpoints and removal of saves torn by a crash.
//!
//! ```text
//! <root>/ckpt-0000000007/...      (one version, written by a CheckpointFormat)
//! <root>/CURRENT                  ("ckpt-0000000007\n")
//! ```
//!
//! [`CheckpointDir::save`] writes a fresh `ckpt-<version>` directory, then replaces
//! `CURRENT` atomically and keeps the two newest checkpoints. [`CheckpointDir::load`] loads
//! the checkpoint named by `CURRENT`; one that fails to load (or is not accepted by the
//! caller) is corrupt and is renamed to `ckpt-….quarantine-<unix ms>`, and the newest
//! other checkpoint that loads is used instead. A directory newer than `CURRENT` is a save
//! torn by a crash and is removed.
//!
//! The policy is independent of what is stored: a [`CheckpointFormat`] says how one
//! version is written into and read from its directory.

use std::path::{Path, PathBuf};

use crate::fsutil::{unix_ms, write_atomic};

/// File naming the current checkpoint.
pub const CURRENT_FILE: &str = "CURRENT";
/// Checkpoints kept (the current one and its predecessor).
const KEEP_CHECKPOINTS: usize = 2;

/// How one version of a checkpointed value is stored in its own directory.
pub trait CheckpointFormat: Send + Sync {
    /// What is checkpointed.
    type Value;
    /// What can go wrong writing or reading it.
    type Error: std::error::Error + Send + Sync + 'static;
    /// Writes `value` into `dir` (created by the caller, empty).
    fn save(&self, value: &Self::Value, dir: &Path) -> Result<(), Self::Error>;
    /// Reads the value stored in `dir`.
    fn load(&self, dir: &Path) -> Result<Self::Value, Self::Error>;
}

/// Why a checkpoint could not be written.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file system operation on `path` failed.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The format could not write the checkpoint directory `dir`.
    #[error("checkpoint {}: {source}", .dir.display())]
    Format {
        /// The checkpoint's directory.
        dir: PathBuf,
        /// The format's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// Name of the checkpoint directory of a version.
pub fn checkpoint_name(version: u64) -> String {
    format!("ckpt-{version:010}")
}

fn parse_checkpoint_name(name: &str) -> Option<u64> {
    let v = name.strip_prefix("ckpt-")?;
    (v.len() == 10 && v.bytes().all(|b| b.is_ascii_digit()))
        .then(|| v.parse().ok())
        .flatten()
}

/// A directory of versioned checkpoints in format `F` (see the module docs).
#[derive(Debug, Clone)]
pub struct CheckpointDir<F> {
    root: PathBuf,
    format: F,
}

impl<F: CheckpointFormat> CheckpointDir<F> {
    /// The checkpoints under `root` (created on the first save).
    pub fn new(root: impl Into<PathBuf>, format: F) -> Self {
        Self {
            root: root.into(),
            format,
        }
    }

    /// The directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The version `CURRENT` names, if it names one.
    pub fn current(&self) -> Option<u64> {
        std::fs::read_to_string(self.root.join(CURRENT_FILE))
            .ok()
            .and_then(|s| parse_checkpoint_name(s.trim()))
    }

    /// Versions present, newest first.
    pub fn versions(&self) -> Vec<u64> {
        let mut v: Vec<u64> = std::fs::read_dir(&self.root)
            .map(|rd| {
                rd.filter_map(Result::ok)
                    .filter_map(|e| parse_checkpoint_name(&e.file_name().to_string_lossy()))
                    .collect()
            })
            .unwrap_or_default();
        v.sort_unstable_by(|a, b| b.cmp(a));
        v
    }

    /// Saves `value` as checkpoint `ckpt-<version>`, points `CURRENT` at it (atomically)
    /// and removes all but the newest checkpoints. Returns the checkpoint's directory.
    pub fn save(&self, version: u64, value: &F::Value) -> Result<PathBuf, CheckpointError> {
        let name = checkpoint_name(version);
        let dir = self.root.join(&name);
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| CheckpointError::Io { path, source }
        };
        if dir.exists() {
            // A leftover of a torn save of the same version: start over.
            std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
        }
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        self.format
            .save(value, &dir)
            .map_err(|e| CheckpointError::Format {
                dir: dir.clone(),
                source: Box::new(e),
            })?;
        let current = self.root.join(CURRENT_FILE);
        write_atomic(&current, format!("{name}\n").as_bytes()).map_err(io(&current))?;
        for old in self.versions().into_iter().skip(KEEP_CHECKPOINTS) {
            let _ = std::fs::remove_dir_all(self.root.join(checkpoint_name(old)));
        }
        Ok(dir)
    }

    /// Loads the newest good checkpoint (see the module docs). `accept` may reject a value
    /// that loads but does not fit its user (the reason is reported); a rejected checkpoint
    /// is quarantined like a corrupt one. Returns the value and a message for each
    /// checkpoint quarantined.
    pub fn load(
        &self,
        mut accept: impl FnMut(&F::Value) -> Result<(), String>,
    ) -> (Option<F::Value>, Vec<String>) {
        let mut problems = Vec::new();
        let current = self.current();
        for v in self.versions() {
            let dir = self.root.join(checkpoint_name(v));
            if current.is_some_and(|c| v > c) {
                tracing::warn!(dir = %dir.display(), "removing a checkpoint torn by a crash");
                let _ = std::fs::remove_dir_all(&dir);
                continue;
            }
            let loaded = self
                .format
                .load(&dir)
                .map_err(|e| e.to_string())
                .and_then(|m| accept(&m).map(|_| m));
            match loaded {
                Ok(m) => return (Some(m), problems),
                Err(problem) => {
                    let q =
                        self.root
                            .join(format!("{}.quarantine-{}", checkpoint_name(v), unix_ms()));
                    let msg = match std::fs::rename(&dir, &q) {
                        Ok(()) => format!(
                            "checkpoint {} is unusable ({problem}); moved to {}",
                            dir.display(),
                            q.display()
                        ),
                        Err(e) => format!(
                            "checkpoint {} is unusable ({problem}); could not move it aside: {e}",
                            dir.display()
                        ),
                    };
                    tracing::error!("{msg}");
                    problems.push(msg);
                }
            }
        }
        (None, problems)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A format storing one number in `value.txt`.
    struct Number;

    impl CheckpointFormat for Number {
        type Value = u64;
        type Error = std::io::Error;
        fn save(&self, value: &u64, dir: &Path) -> std::io::Result<()> {
            write_atomic(&dir.join("value.txt"), value.to_string().as_bytes())
        }
        fn load(&self, dir: &Path) -> std::io::Result<u64> {
            std::fs::read_to_string(dir.join("value.txt"))?
                .parse()
                .map_err(std::io::Error::other)
        }
    }

    #[test]
    fn keeps_the_two_newest_and_loads_current() {
        let root = tempfile::tempdir().unwrap();
        let d = CheckpointDir::new(root.path().join("m"), Number);
        assert_eq!(d.load(|_| Ok(())), (None, vec![]));
        for v in 1..=4 {
            let dir = d.save(v, &(v * 10)).unwrap();
            assert_eq!(dir, root.path().join("m").join(checkpoint_name(v)));
        }
        assert_eq!(d.versions(), vec![4, 3]);
        assert_eq!(d.current(), Some(4));
        assert_eq!(d.load(|_| Ok(())), (Some(40), vec![]));
    }

    #[test]
    fn quarantines_bad_ones_and_removes_torn_saves() {
        let root = tempfile::tempdir().unwrap();
        let d = CheckpointDir::new(root.path(), Number);
        d.save(1, &10).unwrap();
        d.save(2, &20).unwrap();
        // A save torn after its directory but before `CURRENT`.
        std::fs::create_dir_all(root.path().join(checkpoint_name(3))).unwrap();
        // The current one is corrupt.
        std::fs::write(root.path().join(checkpoint_name(2)).join("value.txt"), "x").unwrap();
        let (v, problems) = d.load(|_| Ok(()));
        assert_eq!(v, Some(10));
        assert_eq!(problems.len(), 1);
        assert!(problems[0].contains(&checkpoint_name(2)), "{}", problems[0]);
        assert!(problems[0].contains("moved to"), "{}", problems[0]);
        assert!(!root.path().join(checkpoint_name(3)).exists());
        // A rejected value is quarantined too.
        let (v, problems) = d.load(|_| Err("too small".into()));
        assert_eq!(v, None);
        assert!(problems[0].contains("(too small)"), "{}", problems[0]);
        assert_eq!(d.versions(), Vec::<u64>::new());
    }
}
