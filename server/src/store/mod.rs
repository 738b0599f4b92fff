//! The durable replay store: one append-only log of transitions per agent.
//!
//! ## File format (`replay.log`)
//!
//! A sequence of records, each
//!
//! | bytes | content |
//! | --- | --- |
//! | 4 | `u32` LE payload length `n` |
//! | 4 | `u32` LE CRC-32 (IEEE) of the payload |
//! | `n` | payload: one [`Transition`] in the wire encoding of `foresight-proto` (without version) |
//!
//! ## Invariants
//!
//! - [`ReplayStore::append`] returns only after the records are written *and* `fsync`ed:
//!   an acknowledged transition is on disk.
//! - `(episode, step)` is unique: re-sent transitions are counted as duplicates, not stored.
//! - On open, records are read until the first one that is truncated or fails its CRC; the
//!   file is cut back to the valid prefix (a torn write from a crash) and the damage is
//!   reported in [`Recovery`]. Anything after a corrupt record is kept in a quarantine file
//!   next to the log, never silently dropped.
//! - Retention: when more than `max_transitions` are stored, whole oldest episodes are
//!   dropped from memory and the log is compacted (rewritten atomically).

use std::collections::{BTreeMap, HashSet};
use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use foresight_proto::Transition;

/// Name of the log file inside an agent's directory.
pub const LOG_FILE: &str = "replay.log";
const HEADER: usize = 8;
/// Largest record accepted when reading (a larger length is corruption).
const MAX_RECORD: usize = 1 << 24;

fn record_config() -> impl bincode::config::Config {
    bincode::config::legacy().with_limit::<MAX_RECORD>()
}

/// What opening a log found and repaired.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recovery {
    /// Valid records read.
    pub records: u64,
    /// Bytes cut from the end of the log (torn or corrupt tail).
    pub truncated_bytes: u64,
    /// Where the cut-off bytes were saved, if any.
    pub quarantined: Option<PathBuf>,
    /// Description of the damage, if any.
    pub problem: Option<String>,
}

/// Outcome of an append.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AppendOutcome {
    /// Newly stored transitions.
    pub accepted: u32,
    /// Skipped duplicates.
    pub duplicates: u32,
    /// Transitions held after the append.
    pub total: u64,
}

/// An agent's replay store: the in-memory transitions plus the log that makes them durable.
pub struct ReplayStore {
    path: PathBuf,
    file: File,
    transitions: Vec<Transition>,
    seen: HashSet<(u64, u32)>,
    episodes: BTreeMap<u64, u64>,
    max_transitions: u64,
    log_records: u64,
}

impl ReplayStore {
    /// Opens (or creates) the log in `dir`, recovering from a torn or corrupt tail.
    pub fn open(dir: &Path, max_transitions: u64) -> io::Result<(Self, Recovery)> {
        fs::create_dir_all(dir)?;
        let path = dir.join(LOG_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&path)?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)?;
        let mut recovery = Recovery::default();
        let mut transitions = Vec::new();
        let mut at = 0usize;
        while at < bytes.len() {
            match parse_record(&bytes[at..]) {
                Ok((t, used)) => {
                    transitions.push(t);
                    at += used;
                }
                Err(problem) => {
                    recovery.problem = Some(format!("{problem} at byte {at}"));
                    break;
                }
            }
        }
        recovery.records = transitions.len() as u64;
        if at < bytes.len() {
            let tail = &bytes[at..];
            recovery.truncated_bytes = tail.len() as u64;
            let q = dir.join(format!(
                "replay.log.quarantine-{}",
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_millis())
                    .unwrap_or(0)
            ));
            fs::write(&q, tail)?;
            File::open(&q)?.sync_all()?;
            recovery.quarantined = Some(q);
            file.set_len(at as u64)?;
            file.sync_all()?;
        }
        file.seek(SeekFrom::End(0))?;
        let log_records = transitions.len() as u64;
        let mut store = Self {
            path,
            file,
            transitions: Vec::new(),
            seen: HashSet::new(),
            episodes: BTreeMap::new(),
            max_transitions,
            log_records,
        };
        for t in transitions {
            store.remember(t);
        }
        store.enforce_retention()?;
        Ok((store, recovery))
    }

    fn remember(&mut self, t: Transition) -> bool {
        if !self.seen.insert((t.episode, t.step)) {
            return false;
        }
        *self.episodes.entry(t.episode).or_default() += 1;
        self.transitions.push(t);
        true
    }

    /// Stores the new transitions of a batch durably (write + fsync) and returns counts.
    /// On an I/O error nothing of the batch is counted as stored in memory either.
    pub fn append(&mut self, batch: &[Transition]) -> io::Result<AppendOutcome> {
        let mut buf = Vec::new();
        let mut fresh = Vec::new();
        let mut batch_keys = HashSet::new();
        let mut duplicates = 0u32;
        for t in batch {
            let key = (t.episode, t.step);
            if self.seen.contains(&key) || !batch_keys.insert(key) {
                duplicates += 1;
                continue;
            }
            encode_record(t, &mut buf);
            fresh.push(t.clone());
        }
        if !fresh.is_empty() {
            let before = self.file.metadata()?.len();
            let written = self
                .file
                .write_all(&buf)
                .and_then(|_| self.file.sync_data());
            if let Err(e) = written {
                // Leave no half-written batch behind: cut back to where we started.
                let _ = self.file.set_len(before);
                return Err(e);
            }
            self.log_records += fresh.len() as u64;
        }
        let accepted = fresh.len() as u32;
        for t in fresh {
            self.remember(t);
        }
        self.enforce_retention()?;
        Ok(AppendOutcome {
            accepted,
            duplicates,
            total: self.transitions.len() as u64,
        })
    }

    /// Drops whole oldest episodes while more than `max_transitions` are held, then
    /// compacts the log when it holds more than twice what is retained.
    fn enforce_retention(&mut self) -> io::Result<()> {
        if self.transitions.len() as u64 <= self.max_transitions {
            return Ok(());
        }
        let mut excess = self.transitions.len() as u64 - self.max_transitions;
        let mut drop = HashSet::new();
        for (&ep, &n) in &self.episodes {
            if excess == 0 {
                break;
            }
            drop.insert(ep);
            excess = excess.saturating_sub(n);
        }
        self.transitions.retain(|t| !drop.contains(&t.episode));
        self.seen.retain(|(ep, _)| !drop.contains(ep));
        self.episodes.retain(|ep, _| !drop.contains(ep));
        if self.log_records > 2 * self.transitions.len() as u64 {
            self.compact()?;
        }
        Ok(())
    }

    /// Rewrites the log with only the retained transitions (temp file, fsync, rename).
    fn compact(&mut self) -> io::Result<()> {
        let tmp = self.path.with_extension("log.tmp");
        let mut buf = Vec::new();
        for t in &self.transitions {
            encode_record(t, &mut buf);
        }
        {
            let mut f = File::create(&tmp)?;
            f.write_all(&buf)?;
            f.sync_all()?;
        }
        fs::rename(&tmp, &self.path)?;
        if let Some(dir) = self.path.parent() {
            File::open(dir)?.sync_all()?;
        }
        self.file = OpenOptions::new()
            .read(true)
            .append(true)
            .open(&self.path)?;
        self.log_records = self.transitions.len() as u64;
        Ok(())
    }

    /// All retained transitions, in arrival order.
    pub fn transitions(&self) -> &[Transition] {
        &self.transitions
    }

    /// Number of retained transitions.
    pub fn len(&self) -> u64 {
        self.transitions.len() as u64
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }

    /// Number of distinct retained episodes.
    pub fn episodes(&self) -> u64 {
        self.episodes.len() as u64
    }

    /// Flushes the log to disk (every append already does; used at shutdown).
    pub fn sync(&self) -> io::Result<()> {
        self.file.sync_all()
    }
}

fn encode_record(t: &Transition, buf: &mut Vec<u8>) {
    let payload = bincode::serde::encode_to_vec(t, record_config()).expect("transition encodes");
    buf.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    buf.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    buf.extend_from_slice(&payload);
}

fn parse_record(bytes: &[u8]) -> Result<(Transition, usize), String> {
    if bytes.len() < HEADER {
        return Err(format!("torn record header ({} bytes)", bytes.len()));
    }
    let len = u32::from_le_bytes(bytes[0..4].try_into().unwrap()) as usize;
    let crc = u32::from_le_bytes(bytes[4..8].try_into().unwrap());
    if len > MAX_RECORD {
        return Err(format!("record length {len} is implausible"));
    }
    if bytes.len() < HEADER + len {
        return Err(format!(
            "torn record: {len} bytes announced, {} present",
            bytes.len() - HEADER
        ));
    }
    let payload = &bytes[HEADER..HEADER + len];
    if crc32fast::hash(payload) != crc {
        return Err("record checksum mismatch".to_string());
    }
    let (t, used): (Transition, usize) =
        bincode::serde::decode_from_slice(payload, record_config())
            .map_err(|e| format!("record does not decode: {e}"))?;
    if used != len {
        return Err("record has trailing bytes".to_string());
    }
    Ok((t, HEADER + len))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tr(episode: u64, step: u32) -> Transition {
        Transition {
            episode,
            step,
            observation: vec![step as f32, 1.0, 2.0],
            action: vec![0.5],
            reward: -(step as f32),
            next_observation: vec![step as f32 + 1.0, 1.0, 2.0],
            terminated: false,
            truncated: false,
        }
    }

    #[test]
    fn append_is_idempotent_and_survives_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let (mut s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert_eq!(r.records, 0);
        let o = s.append(&[tr(1, 0), tr(1, 1), tr(1, 1)]).unwrap();
        assert_eq!((o.accepted, o.duplicates, o.total), (2, 1, 2));
        let o = s.append(&[tr(1, 1), tr(2, 0)]).unwrap();
        assert_eq!((o.accepted, o.duplicates, o.total), (1, 1, 3));
        drop(s);
        let (s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert_eq!(r.records, 3);
        assert!(r.problem.is_none());
        assert_eq!(s.transitions(), &[tr(1, 0), tr(1, 1), tr(2, 0)]);
        assert_eq!(s.episodes(), 2);
    }

    #[test]
    fn torn_tail_and_flipped_byte_are_cut_and_quarantined() {
        let dir = tempfile::tempdir().unwrap();
        let (mut s, _) = ReplayStore::open(dir.path(), 1000).unwrap();
        s.append(&[tr(1, 0), tr(1, 1), tr(1, 2)]).unwrap();
        drop(s);
        let log = dir.path().join(LOG_FILE);
        let full = fs::read(&log).unwrap();
        let rec = full.len() / 3;
        // Torn write: cut in the middle of the last record.
        fs::write(&log, &full[..full.len() - rec / 2]).unwrap();
        let (s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert_eq!(r.records, 2);
        assert!(r.problem.as_deref().unwrap().contains("torn"));
        assert!(r.quarantined.is_some());
        assert_eq!(s.transitions(), &[tr(1, 0), tr(1, 1)]);
        drop(s);
        // Flipped byte inside the second record's payload.
        let mut bytes = fs::read(&log).unwrap();
        bytes[rec + HEADER + 3] ^= 0x40;
        fs::write(&log, &bytes).unwrap();
        let (mut s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert_eq!(r.records, 1);
        assert!(r.problem.as_deref().unwrap().contains("checksum"));
        assert_eq!(s.transitions(), &[tr(1, 0)]);
        // The store keeps working after recovery.
        s.append(&[tr(1, 1)]).unwrap();
        drop(s);
        let (s, r) = ReplayStore::open(dir.path(), 1000).unwrap();
        assert!(r.problem.is_none());
        assert_eq!(s.len(), 2);
    }

    #[test]
    fn retention_drops_oldest_whole_episodes() {
        let dir = tempfile::tempdir().unwrap();
        let (mut s, _) = ReplayStore::open(dir.path(), 5).unwrap();
        for ep in 0..4u64 {
            s.append(&[tr(ep, 0), tr(ep, 1)]).unwrap();
        }
        // 8 > 5: episodes 0 and 1 go (whole episodes), 2 and 3 stay.
        assert_eq!(s.len(), 4);
        assert!(s.transitions().iter().all(|t| t.episode >= 2));
        drop(s);
        let (s, _) = ReplayStore::open(dir.path(), 5).unwrap();
        assert_eq!(s.len(), 4);
    }
}
