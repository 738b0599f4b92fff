//! One JSON file per finished cell: `{"cell": …, "outcome": …}`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{CellKey, Experiment};

#[derive(Serialize, Deserialize)]
struct Stored<C, O> {
    cell: C,
    outcome: O,
}

fn sanitise(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn path(dir: &Path, key: &CellKey) -> PathBuf {
    dir.join(format!(
        "{}__{}__seed{}.json",
        sanitise(&key.method),
        sanitise(&key.setting),
        key.seed
    ))
}

/// The stored outcome of `cell`, if its file exists and holds exactly these parameters (a
/// file from other parameters or an unreadable one is ignored and rewritten by the run).
pub(super) fn load<E: Experiment>(dir: &Path, key: &CellKey, cell: &E::Cell) -> Option<E::Outcome> {
    let text = std::fs::read(path(dir, key)).ok()?;
    let s: Stored<E::Cell, E::Outcome> = serde_json::from_slice(&text).ok()?;
    (s.cell == *cell).then_some(s.outcome)
}

/// Stores a finished cell atomically.
pub(super) fn save<E: Experiment>(
    dir: &Path,
    key: &CellKey,
    cell: &E::Cell,
    outcome: &E::Outcome,
) -> anyhow::Result<()> {
    let s = Stored { cell, outcome };
    crate::fsutil::write_atomic(&path(dir, key), &serde_json::to_vec_pretty(&s)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_are_plain() {
        let k = CellKey::new("cem_mpc", "noisy_pick_place:noise=0@100", 3);
        let p = path(Path::new("d"), &k);
        assert_eq!(
            p,
            Path::new("d/cem_mpc__noisy_pick_place_noise_0_100__seed3.json")
        );
    }
}
