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
    load_matching(&path(dir, key), cell)
}

/// The outcome stored at `file` if its cell serialises exactly as `cell` does. The JSON is
/// compared, not the deserialised cell: a file written before a parameter was added lacks
/// it, and deserialising would fill in the default and reuse an outcome the parameter may
/// have changed.
fn load_matching<C: Serialize, O: serde::de::DeserializeOwned>(file: &Path, cell: &C) -> Option<O> {
    let text = std::fs::read(file).ok()?;
    let s: Stored<serde_json::Value, O> = serde_json::from_slice(&text).ok()?;
    // Through the text, as the file was written: `to_value` would widen an `f32` to the
    // nearest `f64`, where the file holds its shortest decimal form.
    let now: serde_json::Value = serde_json::from_slice(&serde_json::to_vec(cell).ok()?).ok()?;
    (s.cell == now).then_some(s.outcome)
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

    /// A stored cell is reused only when it has exactly the current parameters: not when
    /// one differs, and not when it was written before a parameter existed (even though it
    /// would deserialise, with the new parameter's default).
    #[test]
    fn a_cell_from_before_a_parameter_existed_is_not_reused() {
        #[derive(Serialize)]
        struct Old {
            budget: u32,
        }
        #[derive(Serialize)]
        struct New {
            budget: u32,
            uniform: bool,
            beta: f32,
        }
        let dir = std::env::temp_dir().join(format!("foresight-store-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("cell.json");
        fn write<C: Serialize>(file: &Path, cell: &C) {
            let s = Stored { cell, outcome: 7.5 };
            std::fs::write(file, serde_json::to_vec(&s).unwrap()).unwrap();
        }
        write(&file, &Old { budget: 100 });
        let new = New {
            budget: 100,
            uniform: false,
            beta: 0.1,
        };
        assert_eq!(load_matching::<_, f64>(&file, &new), None);
        write(&file, &new);
        assert_eq!(load_matching::<_, f64>(&file, &new), Some(7.5));
        let other = New {
            budget: 300,
            uniform: false,
            beta: 0.1,
        };
        assert_eq!(load_matching::<_, f64>(&file, &other), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
