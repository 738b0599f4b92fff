//! Experiments (`foresight experiment NAME`): the thesis' comparisons run on our
//! environments from one command, seeded and resumable, each writing `report.md`, the raw
//! JSON of every cell and SVG plots into its output directory.
//!
//! # Layout of an output directory
//!
//! ```text
//! OUT/
//!   report.md        tables, plots, the command that made them, machine and date
//!   summary.json     the headline numbers (what `--json` prints)
//!   cells/*.json     one file per finished (method, setting, seed) cell
//!   *.svg            plots
//! ```
//!
//! A cell's file holds its full parameters and its outcome. A rerun with the same
//! directory loads every cell whose stored parameters equal the ones it would run, and
//! runs only the others; an interrupted run therefore resumes where it stopped, and a
//! changed option (more seeds, other budgets) runs only what is new. Cells run in parallel
//! on the rayon pool; results do not depend on the order or the thread count (every cell
//! is seeded by its own parameters).
//!
//! # Adding an experiment
//!
//! 1. A file `server/src/experiment/NAME.rs` with a unit struct implementing
//!    [`Experiment`]: a serialisable [`Experiment::Cell`] (every parameter that changes
//!    the outcome, the seed included) and [`Experiment::Outcome`]; [`Experiment::cells`]
//!    lists the cells for the [`Options`] (smaller under `quick`);
//!    [`Experiment::run_cell`] runs one (no shared state, no I/O);
//!    [`Experiment::report`] turns all outcomes into a [`Report`] (markdown body, the
//!    printed table, headline JSON) and may draw plots with [`plot`] into the directory.
//! 2. One line in [`registry`]: `entry::<NAME::Exp>()`. The CLI's `foresight experiment
//!    NAME` and `foresight experiment all` pick it up from there.
//! 3. A test that runs it at `quick` size and asserts the headline ordering (see
//!    `server/tests/experiment_quick.rs`).

pub mod apex;
pub mod cwyc;
pub mod episode;
pub mod icem;
pub mod plot;
pub mod razer;
pub mod report;
mod store;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;
use serde::de::DeserializeOwned;
use serde::Serialize;

pub use report::Report;

/// Options shared by every experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    /// Seeds per cell (`--seeds`); `None` takes the experiment's default (full or quick).
    pub seeds: Option<u32>,
    /// Output directory (`--out`).
    pub out: PathBuf,
    /// Test size (`--quick`): fewer settings, seeds and steps, a few CPU-minutes.
    pub quick: bool,
}

impl Options {
    /// The seeds to run: `--seeds` or the experiment's default for this size.
    pub fn seeds_or(&self, full: u32, quick: u32) -> u32 {
        self.seeds
            .unwrap_or(if self.quick { quick } else { full })
            .max(1)
    }

    /// The command that regenerates this output (as it appears in `report.md`).
    pub fn command(&self, name: &str) -> String {
        let mut c = format!("foresight experiment {name}");
        if let Some(s) = self.seeds {
            c += &format!(" --seeds {s}");
        }
        if self.quick {
            c += " --quick";
        }
        c + &format!(" --out {}", self.out.display())
    }
}

/// Where a cell's file goes: `METHOD__SETTING__seedN.json`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct CellKey {
    /// The compared method (planner, cost, …).
    pub method: String,
    /// Environment and setting (budget, weight, …).
    pub setting: String,
    /// Seed.
    pub seed: u64,
}

impl CellKey {
    /// A key; the parts are sanitised for file names when stored.
    pub fn new(method: impl Into<String>, setting: impl Into<String>, seed: u64) -> Self {
        Self {
            method: method.into(),
            setting: setting.into(),
            seed,
        }
    }
}

/// One experiment of the family.
pub trait Experiment: Sync {
    /// Every parameter that changes a cell's outcome (stored with it and compared on reuse).
    type Cell: Serialize + DeserializeOwned + Clone + PartialEq + Send + Sync;
    /// What one cell measures.
    type Outcome: Serialize + DeserializeOwned + Clone + Send;
    /// Command name (`foresight experiment NAME`).
    const NAME: &'static str;
    /// One line for `--help` and the index.
    const DESCRIPTION: &'static str;

    /// The cells to run for `opts`.
    fn cells(&self, opts: &Options) -> Vec<Self::Cell>;
    /// The cell's file key.
    fn key(&self, cell: &Self::Cell) -> CellKey;
    /// Runs one cell.
    fn run_cell(&self, cell: &Self::Cell) -> anyhow::Result<Self::Outcome>;
    /// Turns every cell's outcome (in [`Experiment::cells`] order) into the report; may
    /// write plots into `dir` (link them from the markdown by file name).
    fn report(
        &self,
        opts: &Options,
        results: &[(Self::Cell, Self::Outcome)],
        dir: &Path,
    ) -> anyhow::Result<Report>;
}

/// Progress notifications (the CLI draws a bar from them).
pub trait Progress: Sync {
    /// An experiment starts: `total` cells, of which `reused` were already on disk.
    fn start(&self, _name: &str, _total: u64, _reused: u64) {}
    /// A cell finished.
    fn cell_done(&self, _key: &CellKey, _seconds: f64) {}
    /// The experiment's report was written.
    fn finish(&self, _name: &str) {}
}

/// No progress output.
#[derive(Debug, Clone, Copy, Default)]
pub struct Quiet;
impl Progress for Quiet {}

/// What a run produced.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Experiment name.
    pub name: String,
    /// Cells run now.
    pub cells_run: u64,
    /// Cells loaded from an earlier run.
    pub cells_reused: u64,
    /// The written `report.md`.
    pub report_path: PathBuf,
    /// The table printed by the CLI.
    pub table: String,
    /// Headline numbers (also in `summary.json`).
    pub headline: serde_json::Value,
}

/// Runs `exp`: loads the finished cells from `opts.out`, runs the others in parallel
/// (each stored as soon as it finishes), then writes `report.md` and `summary.json`.
pub fn run<E: Experiment>(
    exp: &E,
    opts: &Options,
    progress: &dyn Progress,
) -> anyhow::Result<Summary> {
    let dir = &opts.out;
    let cells_dir = dir.join("cells");
    std::fs::create_dir_all(&cells_dir)?;
    let cells = exp.cells(opts);
    let mut results: Vec<Option<E::Outcome>> = cells
        .iter()
        .map(|c| store::load::<E>(&cells_dir, &exp.key(c), c))
        .collect();
    let reused = results.iter().filter(|r| r.is_some()).count() as u64;
    progress.start(E::NAME, cells.len() as u64, reused);
    let todo: Vec<usize> = (0..cells.len()).filter(|&i| results[i].is_none()).collect();
    let ran = AtomicU64::new(0);
    let fresh: Vec<(usize, anyhow::Result<E::Outcome>)> = todo
        .par_iter()
        .map(|&i| {
            let t = std::time::Instant::now();
            let cell = &cells[i];
            let key = exp.key(cell);
            let r = exp.run_cell(cell).and_then(|o| {
                store::save::<E>(&cells_dir, &key, cell, &o)?;
                Ok(o)
            });
            ran.fetch_add(1, Ordering::Relaxed);
            progress.cell_done(&key, t.elapsed().as_secs_f64());
            (i, r)
        })
        .collect();
    for (i, r) in fresh {
        let key = exp.key(&cells[i]);
        results[i] =
            Some(r.map_err(|e| {
                e.context(format!("{} {} seed {}", key.method, key.setting, key.seed))
            })?);
    }
    let results: Vec<(E::Cell, E::Outcome)> = cells
        .into_iter()
        .zip(results.into_iter().map(|r| r.expect("every cell ran")))
        .collect();
    let rep = exp.report(opts, &results, dir)?;
    let report_path = dir.join("report.md");
    let md = report::page(
        E::NAME,
        E::DESCRIPTION,
        &opts.command(E::NAME),
        &rep.markdown,
    );
    crate::fsutil::write_atomic(&report_path, md.as_bytes())?;
    crate::fsutil::write_atomic(
        &dir.join("summary.json"),
        serde_json::to_string_pretty(&rep.headline)?.as_bytes(),
    )?;
    progress.finish(E::NAME);
    Ok(Summary {
        name: E::NAME.to_string(),
        cells_run: ran.load(Ordering::Relaxed),
        cells_reused: reused,
        report_path,
        table: rep.table,
        headline: rep.headline,
    })
}

/// An experiment of the [`registry`].
#[derive(Clone, Copy)]
pub struct Entry {
    /// Command name.
    pub name: &'static str,
    /// One line.
    pub description: &'static str,
    /// Runs it ([`run`] on the experiment).
    pub run: fn(&Options, &dyn Progress) -> anyhow::Result<Summary>,
}

impl std::fmt::Debug for Entry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Entry").field("name", &self.name).finish()
    }
}

/// The [`Entry`] of an experiment type.
pub fn entry<E: Experiment + Default>() -> Entry {
    Entry {
        name: E::NAME,
        description: E::DESCRIPTION,
        run: |opts, progress| run(&E::default(), opts, progress),
    }
}

/// Every experiment, in the order `all` runs them.
pub fn registry() -> Vec<Entry> {
    vec![
        entry::<icem::Icem>(),
        entry::<razer::Razer>(),
        entry::<apex::Apex>(),
        entry::<cwyc::Cwyc>(),
    ]
}

/// The experiment called `name`.
pub fn find(name: &str) -> Option<Entry> {
    registry().into_iter().find(|e| e.name == name)
}

/// `foresight experiment all`: every experiment of the [`registry`] into `opts.out/NAME/`,
/// then an index `opts.out/report.md` linking each report with its table.
pub fn run_all(opts: &Options, progress: &dyn Progress) -> anyhow::Result<Vec<Summary>> {
    let mut out = Vec::new();
    for e in registry() {
        let sub = Options {
            out: opts.out.join(e.name),
            ..opts.clone()
        };
        out.push((e.run)(&sub, progress)?);
    }
    let mut md = String::new();
    for (s, e) in out.iter().zip(registry()) {
        md += &format!(
            "## [{}]({}/report.md)\n\n{}\n\n```text\n{}```\n\n",
            e.name, e.name, e.description, s.table
        );
    }
    let page = report::page(
        "all",
        "every experiment of the family, one section each",
        &opts.command("all"),
        &md,
    );
    crate::fsutil::write_atomic(&opts.out.join("report.md"), page.as_bytes())?;
    Ok(out)
}
