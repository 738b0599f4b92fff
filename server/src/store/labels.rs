//! The durable log of policy labels: fixed-width rows of `f32` (an input and the teacher's
//! action), appended in batches, each batch written and `fsync`ed before
//! [`LabelLog::append`] returns, so a label counted by [`LabelLog::len`] survives a crash.
//!
//! Record layout (little-endian): `u32` payload length, `u32` CRC-32 of the payload, then
//! the payload: `u8` source (0 planner, 1 relabelled), `width` `f32` values. At open a torn
//! or corrupt tail is cut (it was never counted).

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Where a label came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabelSource {
    /// The planner's executed action.
    Planner,
    /// A state the policy visited, relabelled by the planner (DAgger).
    Relabelled,
}

/// The label log of one agent (see the module docs).
pub struct LabelLog {
    path: PathBuf,
    file: File,
    width: usize,
    rows: Vec<f32>,
    sources: Vec<LabelSource>,
    /// Bytes cut from a torn tail at open.
    pub truncated: u64,
}

impl LabelLog {
    /// Opens (or creates) the log at `path` for rows of `width` values, reading what it
    /// holds and cutting a torn tail.
    pub fn open(path: &Path, width: usize) -> io::Result<Self> {
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d)?;
        }
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(path)?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)?;
        let (mut rows, mut sources) = (Vec::new(), Vec::new());
        let mut at = 0usize;
        let rec = 1 + 4 * width;
        while at + 8 <= bytes.len() {
            let len = u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4")) as usize;
            let crc = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().expect("4"));
            let Some(payload) = bytes.get(at + 8..at + 8 + len) else {
                break;
            };
            if len != rec || crc32fast::hash(payload) != crc {
                break;
            }
            sources.push(if payload[0] == 1 {
                LabelSource::Relabelled
            } else {
                LabelSource::Planner
            });
            rows.extend(
                payload[1..]
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
            at += 8 + len;
        }
        let truncated = (bytes.len() - at) as u64;
        if truncated > 0 {
            file.set_len(at as u64)?;
            file.sync_all()?;
        }
        file.seek(SeekFrom::End(0))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            width,
            rows,
            sources,
            truncated,
        })
    }

    /// Appends rows (`width` values each) and `fsync`s; on error nothing is counted.
    pub fn append(&mut self, rows: &[f32], source: LabelSource) -> io::Result<()> {
        let w = self.width;
        let mut buf = Vec::with_capacity(rows.len() / w.max(1) * (9 + 4 * w));
        for r in rows.chunks_exact(w) {
            let mut payload = Vec::with_capacity(1 + 4 * w);
            payload.push(u8::from(source == LabelSource::Relabelled));
            payload.extend(r.iter().flat_map(|x| x.to_le_bytes()));
            buf.extend((payload.len() as u32).to_le_bytes());
            buf.extend(crc32fast::hash(&payload).to_le_bytes());
            buf.extend(payload);
        }
        self.file.write_all(&buf)?;
        self.file.sync_data()?;
        let n = rows.len() / w.max(1);
        self.rows.extend_from_slice(&rows[..n * w]);
        self.sources.extend(std::iter::repeat_n(source, n));
        Ok(())
    }

    /// Labels held.
    pub fn len(&self) -> usize {
        self.sources.len()
    }

    /// Whether the log is empty.
    pub fn is_empty(&self) -> bool {
        self.sources.is_empty()
    }

    /// Values per row.
    pub fn width(&self) -> usize {
        self.width
    }

    /// All rows, oldest first (`len × width`).
    pub fn rows(&self) -> &[f32] {
        &self.rows
    }

    /// Each row's source.
    pub fn sources(&self) -> &[LabelSource] {
        &self.sources
    }

    /// The log's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn appended_labels_survive_and_a_torn_tail_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("labels.log");
        {
            let mut log = LabelLog::open(&path, 3).unwrap();
            log.append(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], LabelSource::Planner)
                .unwrap();
            log.append(&[7.0, 8.0, 9.0], LabelSource::Relabelled)
                .unwrap();
        }
        // A torn write of a fourth record.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&[13, 0, 0, 0, 1, 2]).unwrap();
        drop(f);
        let log = LabelLog::open(&path, 3).unwrap();
        assert_eq!(log.len(), 3);
        assert_eq!(log.rows()[6..], [7.0, 8.0, 9.0]);
        assert_eq!(log.sources()[2], LabelSource::Relabelled);
        assert_eq!(log.truncated, 6);
        drop(log);
        let mut log = LabelLog::open(&path, 3).unwrap();
        assert_eq!((log.len(), log.truncated), (3, 0));
        log.append(&[0.5, 0.5, 0.5], LabelSource::Planner).unwrap();
        assert_eq!(LabelLog::open(&path, 3).unwrap().len(), 4);
    }
}
