//! `foresight experiment icem` (thesis Table 4.2, Fig. 4.9): random shooting, CEM, CEM_MPC,
//! CEM_PETS, MPPI and iCEM with the ground-truth model, return against the planning budget
//! (trajectories per step, Table 4.1), on pendulum, cartpole swing-up, reacher and
//! noise-free pick-and-place.
//!
//! **Cells.** One closed-loop episode per (environment, method, budget, seed); the
//! episode's reset and planning seeds derive from the seed alone, so every method meets
//! the same start states. Full size: the 12 budgets of Table 4.1 (50 … 4000), 5 seeds, the
//! environments' full episodes. Quick (`--quick`): cartpole and reacher, budgets 50, 100, 300
//! and 1000, 3 seeds, at most 100 steps.
//!
//! **Sample efficiency (Table 4.2).** Returns here are negative costs, so "90 % of the
//! best baseline" is taken on the scale from the worst mean return of any (method, budget)
//! of the environment (`floor`) to the best baseline's mean at the largest budget run
//! (`ref`): the target is `floor + 0.9·(ref − floor)` (for positive returns with a zero
//! floor it is the thesis' 90 %). A method's budget to reach it is the first crossing of
//! its mean curve, interpolated linearly in log-budget between the neighbouring budgets;
//! reached at the smallest budget it is reported as "≤ b₀", never reached as "—". iCEM's
//! factor against a baseline is the baseline's budget over iCEM's; it is a lower bound
//! ("≥", "&gt;") when either budget is a bound. The last column is the thesis' "iCEM w.r.t.
//! baseline": iCEM's mean over budgets below 1000 of `(iCEM − floor)/(best baseline −
//! floor)` at the same budget.

use std::collections::BTreeMap;
use std::path::Path;

use foresight_proto::PlannerKind;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::episode::{run_episode, spec};
use super::plot::{self, Axes, Curve};
use super::report::{markdown_table, mean_std, text_table, Report};
use super::{CellKey, Experiment, Options};
use crate::planning::budget::BUDGETS;
use crate::planning::{GroundTruthModel, Planner};

/// The compared planners, baselines first, iCEM last.
pub const METHODS: [PlannerKind; 6] = [
    PlannerKind::RandomShooting,
    PlannerKind::Cem,
    PlannerKind::CemMpc,
    PlannerKind::CemPets,
    PlannerKind::Mppi,
    PlannerKind::Icem,
];

/// The CEM variants iCEM must beat (the acceptance ordering).
pub const CEM_VARIANTS: [PlannerKind; 3] =
    [PlannerKind::Cem, PlannerKind::CemMpc, PlannerKind::CemPets];

/// An environment with the planner settings used on it (the same for every method).
#[derive(Debug, Clone, Copy)]
struct EnvSetting {
    env: &'static str,
    horizon: u32,
    beta: f32,
    /// Steps per episode at full size.
    steps: u32,
}

const ENVS: [EnvSetting; 4] = [
    EnvSetting {
        env: "pendulum",
        horizon: 30,
        beta: 2.0,
        steps: 200,
    },
    EnvSetting {
        env: "cartpole",
        horizon: 30,
        beta: 2.0,
        steps: 200,
    },
    EnvSetting {
        env: "reacher",
        horizon: 30,
        beta: 2.0,
        steps: 50,
    },
    // Horizon 15 and β = 1 as in the planning acceptance test: the grasp and the carry each
    // fit in 15 steps, and β = 3 of thesis Table C.2 is for the Fetch arm.
    EnvSetting {
        env: "noisy_pick_place:noise=0",
        horizon: 15,
        beta: 1.0,
        steps: 50,
    },
];

/// Snake-case name of a planner kind (as in specs).
pub fn kind_name(kind: PlannerKind) -> &'static str {
    match kind {
        PlannerKind::RandomShooting => "random_shooting",
        PlannerKind::Cem => "cem",
        PlannerKind::CemMpc => "cem_mpc",
        PlannerKind::CemPets => "cem_pets",
        PlannerKind::Icem => "icem",
        PlannerKind::Mppi => "mppi",
    }
}

/// One episode's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Environment (registry name with options).
    pub env: String,
    /// Planner.
    pub method: PlannerKind,
    /// Trajectories per planning step.
    pub budget: u32,
    /// Seed (reset and planning).
    pub seed: u64,
    /// Planning horizon.
    pub horizon: u32,
    /// Colored-noise exponent (iCEM; other planners ignore it).
    pub beta: f32,
    /// Steps of the episode.
    pub steps: u32,
}

/// One episode's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Outcome {
    /// Sum of rewards.
    pub ret: f64,
    /// Steps taken.
    pub steps: u32,
    /// Mean optimizer iterations per step.
    pub iterations: f64,
    /// Wall-clock seconds of the episode.
    pub seconds: f64,
}

/// The experiment.
#[derive(Debug, Clone, Copy, Default)]
pub struct Icem;

impl Icem {
    fn envs(quick: bool) -> Vec<EnvSetting> {
        if quick {
            // Pendulum is left out: CEM_PETS, MPPI and iCEM all reach its target at the
            // smallest quick budget, so no factor is resolved there.
            ENVS[1..3].to_vec()
        } else {
            ENVS.to_vec()
        }
    }

    fn budgets(quick: bool) -> Vec<u32> {
        if quick {
            vec![50, 100, 300, 1000]
        } else {
            BUDGETS.to_vec()
        }
    }
}

impl Experiment for Icem {
    type Cell = Cell;
    type Outcome = Outcome;
    const NAME: &'static str = "icem";
    const DESCRIPTION: &'static str = "Thesis Table 4.2 / Fig. 4.9: random shooting, CEM, \
        CEM_MPC, CEM_PETS, MPPI and iCEM on the ground-truth model, return against the \
        planning budget of Table 4.1, and iCEM's sample-efficiency factor against each \
        baseline.";

    fn cells(&self, opts: &Options) -> Vec<Cell> {
        let seeds = opts.seeds_or(5, 3);
        let mut out = Vec::new();
        for e in Self::envs(opts.quick) {
            for &method in &METHODS {
                for &budget in &Self::budgets(opts.quick) {
                    for seed in 0..seeds as u64 {
                        out.push(Cell {
                            env: e.env.to_string(),
                            method,
                            budget,
                            seed,
                            horizon: e.horizon,
                            beta: e.beta,
                            steps: if opts.quick {
                                e.steps.min(100)
                            } else {
                                e.steps
                            },
                        });
                    }
                }
            }
        }
        out
    }

    fn key(&self, c: &Cell) -> CellKey {
        CellKey::new(
            kind_name(c.method),
            format!("{}@{}", c.env, c.budget),
            c.seed,
        )
    }

    fn run_cell(&self, c: &Cell) -> anyhow::Result<Outcome> {
        let t = std::time::Instant::now();
        let mut s = spec(&c.env, c.method, c.budget, c.beta)?;
        s.planner.horizon = c.horizon;
        let planner = Planner::new(&s)?;
        let model = GroundTruthModel::new(foresight_envs::make(&c.env)?)?;
        let mut real = foresight_envs::make(&c.env)?;
        let ep = run_episode(&planner, &model, real.as_mut(), 1000 + c.seed, c.steps);
        Ok(Outcome {
            ret: ep.ret,
            steps: ep.steps,
            iterations: ep.iterations,
            seconds: t.elapsed().as_secs_f64(),
        })
    }

    fn report(
        &self,
        _opts: &Options,
        results: &[(Cell, Outcome)],
        dir: &Path,
    ) -> anyhow::Result<Report> {
        let analyses = analyse(results);
        let mut md = String::new();
        let mut summary_rows = Vec::new();
        for a in &analyses {
            md += &a.markdown();
            let file = format!("icem_{}.svg", file_stem(&a.env));
            a.plot(&dir.join(&file))?;
            md += &format!("![return against budget on {}]({file})\n\n", a.env);
            summary_rows.extend(a.summary_rows());
        }
        let header = [
            "env",
            "method",
            "budget to target",
            "iCEM factor",
            "iCEM % (<1000)",
        ];
        let table = text_table(&header, &summary_rows);
        md = format!(
            "## Summary\n\nTarget: `floor + 0.9·(best baseline at the largest budget − floor)`, \
             see the module docs of `experiment::icem`.\n\n{}\n{md}",
            markdown_table(&header, &summary_rows)
        );
        let headline = json!({
            "experiment": "icem",
            "envs": analyses.iter().map(Analysis::headline).collect::<Vec<_>>(),
        });
        Ok(Report {
            markdown: md,
            table,
            headline,
        })
    }
}

fn file_stem(env: &str) -> String {
    env.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

/// How a method reaches the target return.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "bound", content = "budget")]
pub enum Reach {
    /// Already at the smallest budget run (the budget needed is at most this).
    AtMost(f64),
    /// At this (interpolated) budget.
    At(f64),
    /// Not within the budgets run.
    Never,
}

/// iCEM's sample-efficiency factor against one baseline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Factor {
    /// Baseline budget / iCEM budget (or its lower bound).
    pub value: f64,
    /// Whether `value` is only a lower bound (one of the budgets is a bound).
    pub lower_bound: bool,
}

/// The smallest budget at which the mean curve `(budget, mean)` reaches `target`.
pub fn reach(curve: &[(f64, f64)], target: f64) -> Reach {
    let Some(j) = curve.iter().position(|&(_, m)| m >= target) else {
        return Reach::Never;
    };
    if j == 0 {
        return Reach::AtMost(curve[0].0);
    }
    let ((b0, m0), (b1, m1)) = (curve[j - 1], curve[j]);
    let f = ((target - m0) / (m1 - m0)).clamp(0.0, 1.0);
    Reach::At((b0.ln() + f * (b1.ln() - b0.ln())).exp())
}

/// iCEM's factor against a baseline from both reaches; `None` when it is not defined
/// (iCEM never reaches the target, or both reach it at the smallest budget).
pub fn factor(icem: Reach, baseline: Reach, max_budget: f64) -> Option<Factor> {
    let exact = |value| Factor {
        value,
        lower_bound: false,
    };
    let bound = |value| Factor {
        value,
        lower_bound: true,
    };
    match (icem, baseline) {
        (Reach::Never, _) | (Reach::AtMost(_), Reach::AtMost(_)) => None,
        (Reach::At(i), Reach::At(b)) => Some(exact(b / i)),
        (Reach::AtMost(i), Reach::At(b)) => Some(bound(b / i)),
        (Reach::At(i) | Reach::AtMost(i), Reach::Never) => Some(bound(max_budget / i)),
        // The baseline was there at the smallest budget: the factor is at most b / i < 1.
        (Reach::At(i), Reach::AtMost(b)) => Some(exact(b / i)),
    }
}

/// Return statistics of one (method, budget) over seeds: mean, standard deviation, min, max.
pub type Stats = (f64, f64, f64, f64);

/// One environment's statistics.
#[derive(Debug, Clone)]
pub struct Analysis {
    /// Environment.
    pub env: String,
    /// Budgets run, ascending.
    pub budgets: Vec<u32>,
    /// Per method (in [`METHODS`] order, those present): per budget (mean, std, min, max)
    /// of the return over seeds.
    pub curves: Vec<(PlannerKind, Vec<Stats>)>,
    /// Seeds per cell (the smallest count of any method and budget).
    pub seeds: usize,
    /// Worst mean return of any method and budget.
    pub floor: f64,
    /// Best baseline's mean return at the largest budget, and that baseline.
    pub reference: (f64, PlannerKind),
    /// `floor + 0.9 (reference − floor)`.
    pub target: f64,
    /// Per method: budget to reach the target.
    pub reach: Vec<(PlannerKind, Reach)>,
    /// Per baseline: iCEM's factor against it.
    pub factors: Vec<(PlannerKind, Option<Factor>)>,
    /// iCEM's mean relative performance over budgets below 1000 (see the module docs).
    pub relative: Option<f64>,
}

/// Statistics per environment, in the order the environments first appear.
pub fn analyse(results: &[(Cell, Outcome)]) -> Vec<Analysis> {
    let mut envs: Vec<String> = Vec::new();
    let mut by: BTreeMap<(String, &'static str, u32), Vec<f64>> = BTreeMap::new();
    for (c, o) in results {
        if !envs.contains(&c.env) {
            envs.push(c.env.clone());
        }
        by.entry((c.env.clone(), kind_name(c.method), c.budget))
            .or_default()
            .push(o.ret);
    }
    envs.into_iter()
        .map(|env| analyse_env(env, results, &by))
        .collect()
}

fn analyse_env(
    env: String,
    results: &[(Cell, Outcome)],
    by: &BTreeMap<(String, &'static str, u32), Vec<f64>>,
) -> Analysis {
    let mut budgets: Vec<u32> = results
        .iter()
        .filter(|(c, _)| c.env == env)
        .map(|(c, _)| c.budget)
        .collect();
    budgets.sort_unstable();
    budgets.dedup();
    let mut seeds = usize::MAX;
    let curves: Vec<(PlannerKind, Vec<Stats>)> = METHODS
        .iter()
        .filter_map(|&k| {
            let pts: Option<Vec<_>> = budgets
                .iter()
                .map(|&b| {
                    by.get(&(env.clone(), kind_name(k), b)).map(|r| {
                        seeds = seeds.min(r.len());
                        let (m, s) = mean_std(r);
                        let lo = r.iter().cloned().fold(f64::INFINITY, f64::min);
                        let hi = r.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                        (m, s, lo, hi)
                    })
                })
                .collect();
            pts.map(|p| (k, p))
        })
        .collect();
    let floor = curves
        .iter()
        .flat_map(|(_, p)| p.iter().map(|q| q.0))
        .fold(f64::INFINITY, f64::min);
    let reference = curves
        .iter()
        .filter(|(k, _)| *k != PlannerKind::Icem)
        .map(|(k, p)| (p.last().map_or(f64::NEG_INFINITY, |q| q.0), *k))
        .fold((f64::NEG_INFINITY, PlannerKind::Cem), |a, b| {
            if b.0 > a.0 {
                b
            } else {
                a
            }
        });
    let target = floor + 0.9 * (reference.0 - floor);
    let mean_curve = |p: &[Stats]| -> Vec<(f64, f64)> {
        budgets
            .iter()
            .zip(p)
            .map(|(&b, q)| (b as f64, q.0))
            .collect()
    };
    let reach_of: Vec<(PlannerKind, Reach)> = curves
        .iter()
        .map(|(k, p)| (*k, reach(&mean_curve(p), target)))
        .collect();
    let max_budget = *budgets.last().unwrap_or(&1) as f64;
    let icem = reach_of
        .iter()
        .find(|(k, _)| *k == PlannerKind::Icem)
        .map(|r| r.1);
    let factors = reach_of
        .iter()
        .filter(|(k, _)| *k != PlannerKind::Icem)
        .map(|&(k, r)| (k, icem.and_then(|i| factor(i, r, max_budget))))
        .collect();
    let relative = curves
        .iter()
        .find(|(k, _)| *k == PlannerKind::Icem)
        .and_then(|(_, ic)| {
            let ratios: Vec<f64> = budgets
                .iter()
                .enumerate()
                .filter(|(_, &b)| b < 1000)
                .filter_map(|(j, _)| {
                    let best = curves
                        .iter()
                        .filter(|(k, _)| *k != PlannerKind::Icem)
                        .map(|(_, p)| p[j].0)
                        .fold(f64::NEG_INFINITY, f64::max);
                    (best - floor > 1e-9).then(|| (ic[j].0 - floor) / (best - floor))
                })
                .collect();
            (!ratios.is_empty()).then(|| mean_std(&ratios).0)
        });
    Analysis {
        env,
        budgets,
        curves,
        seeds: if seeds == usize::MAX { 0 } else { seeds },
        floor,
        reference,
        target,
        reach: reach_of,
        factors,
        relative,
    }
}

fn fmt_reach(r: Reach) -> String {
    match r {
        Reach::AtMost(b) => format!("≤ {b:.0}"),
        Reach::At(b) => format!("{b:.0}"),
        Reach::Never => "—".into(),
    }
}

fn fmt_factor(f: Option<Factor>) -> String {
    match f {
        None => "n/a".into(),
        Some(f) if f.lower_bound => format!("≥ {:.1}", f.value),
        Some(f) => format!("{:.1}", f.value),
    }
}

impl Analysis {
    /// iCEM's factor against `kind`.
    pub fn factor(&self, kind: PlannerKind) -> Option<Factor> {
        self.factors.iter().find(|f| f.0 == kind).and_then(|f| f.1)
    }

    fn summary_rows(&self) -> Vec<Vec<String>> {
        self.reach
            .iter()
            .map(|&(k, r)| {
                let icem = k == PlannerKind::Icem;
                vec![
                    self.env.clone(),
                    kind_name(k).into(),
                    fmt_reach(r),
                    if icem {
                        String::new()
                    } else {
                        fmt_factor(self.factor(k))
                    },
                    match (icem, self.relative) {
                        (true, Some(v)) => format!("{:.0} %", 100.0 * v),
                        _ => String::new(),
                    },
                ]
            })
            .collect()
    }

    fn markdown(&self) -> String {
        let mut header: Vec<String> = vec!["method".into()];
        header.extend(self.budgets.iter().map(|b| b.to_string()));
        let rows: Vec<Vec<String>> = self
            .curves
            .iter()
            .map(|(k, p)| {
                let mut r = vec![kind_name(*k).to_string()];
                r.extend(p.iter().map(|q| format!("{:.1} ± {:.1}", q.0, q.1)));
                r
            })
            .collect();
        let h: Vec<&str> = header.iter().map(String::as_str).collect();
        format!(
            "## {}\n\nMean return ± standard deviation over {} seeds, by budget \
             (trajectories per step). Floor {:.1}, best baseline at budget {} {:.1} ({}), \
             target {:.1}.\n\n{}\n",
            self.env,
            self.seeds,
            self.floor,
            self.budgets.last().unwrap_or(&0),
            self.reference.0,
            kind_name(self.reference.1),
            self.target,
            markdown_table(&h, &rows)
        )
    }

    fn plot(&self, path: &Path) -> anyhow::Result<()> {
        let mut curves: Vec<Curve> = self
            .curves
            .iter()
            .map(|(k, p)| Curve {
                label: kind_name(*k).into(),
                points: self
                    .budgets
                    .iter()
                    .zip(p)
                    .map(|(&b, q)| (b as f64, q.0, q.0 - q.1, q.0 + q.1))
                    .collect(),
            })
            .collect();
        let (b0, b1) = (
            *self.budgets.first().unwrap_or(&1) as f64,
            *self.budgets.last().unwrap_or(&1) as f64,
        );
        curves.push(Curve {
            label: "target (90 %)".into(),
            points: vec![
                (b0, self.target, self.target, self.target),
                (b1, self.target, self.target, self.target),
            ],
        });
        plot::curves(
            path,
            &Axes {
                title: &format!("{}: return vs budget (mean ± std)", self.env),
                x: "trajectories per step",
                y: "return",
                log_x: true,
            },
            &curves,
        )
    }

    fn headline(&self) -> serde_json::Value {
        json!({
            "env": self.env,
            "seeds": self.seeds,
            "budgets": self.budgets,
            "floor": self.floor,
            "reference": {"method": kind_name(self.reference.1), "return": self.reference.0},
            "target": self.target,
            "mean_return": self.curves.iter()
                .map(|(k, p)| (kind_name(*k), p.iter().map(|q| q.0).collect::<Vec<_>>()))
                .collect::<BTreeMap<_, _>>(),
            "reach": self.reach.iter().map(|(k, r)| (kind_name(*k), *r)).collect::<BTreeMap<_, _>>(),
            "icem_factor": self.factors.iter().map(|(k, f)| (kind_name(*k), *f)).collect::<BTreeMap<_, _>>(),
            "icem_relative_below_1000": self.relative,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reach_interpolates_in_log_budget() {
        let c = [(100.0, -10.0), (400.0, -2.0), (1000.0, -1.0)];
        assert_eq!(reach(&c, -12.0), Reach::AtMost(100.0));
        assert_eq!(reach(&c, 0.0), Reach::Never);
        let Reach::At(b) = reach(&c, -6.0) else {
            panic!()
        };
        assert!((b - 200.0).abs() < 1e-9, "{b}");
    }

    #[test]
    fn factors_and_bounds() {
        let f = factor(Reach::At(100.0), Reach::At(700.0), 1000.0).unwrap();
        assert_eq!((f.value, f.lower_bound), (7.0, false));
        let f = factor(Reach::AtMost(50.0), Reach::At(200.0), 1000.0).unwrap();
        assert_eq!((f.value, f.lower_bound), (4.0, true));
        let f = factor(Reach::At(100.0), Reach::Never, 1000.0).unwrap();
        assert_eq!((f.value, f.lower_bound), (10.0, true));
        let f = factor(Reach::At(100.0), Reach::AtMost(50.0), 1000.0).unwrap();
        assert_eq!((f.value, f.lower_bound), (0.5, false));
        assert_eq!(factor(Reach::Never, Reach::At(1.0), 1000.0), None);
        assert_eq!(
            factor(Reach::AtMost(50.0), Reach::AtMost(50.0), 1000.0),
            None
        );
    }
}
