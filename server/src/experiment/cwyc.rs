//! `foresight experiment cwyc` (thesis 3.5.1, Fig. 3.16–3.18): CWYC against its baselines on
//! Warehouse, competence over environment steps.
//!
//! Each cell is one seed of one method: a fresh agent ([`CwycAgent`]) plays trials
//! (Alg. 1) until it has taken `steps` environment steps, training between trials. Every
//! `eval_every` steps it is evaluated on `eval_trials` fixed trials per task
//! ([`CwycAgent::evaluate`]: its planned chain, mean actions, no learning), so curves do not
//! depend on which tasks the scheduler picked; the point also stores the scheduler's
//! probabilities and the planner matrix B. Methods share the code and differ in fields:
//!
//! | method | fields |
//! | --- | --- |
//! | `cwyc` | the defaults |
//! | `cwyc_oracle` | `planning = oracle` (Fig. 3.11's graph, entity positions as sub-goals) |
//! | `cwyc_no_surprise` | `surprise_enabled = false` |
//! | `cwyc_uniform` | `scheduler.uniform = true` |
//! | `flat_sac` | `planning = flat` (the final task's skill alone), uniform scheduler |
//!
//! All use hindsight relabelling (a choice beyond the thesis, see `cwyc::her`); flat SAC
//! gets the same non-shaped reward as CWYC's skills (the thesis' SAC⁺ has a shaped one).
//!
//! **Preset.** The thesis' Warehouse (20 × 20, 1600 steps per trial) takes millions of steps
//! (Fig. 3.16: locomotion mastered at 2·10⁶), beyond a CPU-hour here. Both sizes run the
//! documented smaller Warehouse `warehouse:arena=4,grab=1.5,max_steps=200` (8 × 8) with
//! Table B.1's learning rates and iterations (SAC lr 3e-4, 200 updates per trial; goal
//! networks Adam 1e-4, 100 iterations per trial) on smaller networks (SAC 2 × 64, forward
//! model 3 × 64); **quick** is 3·10⁴ steps, one seed and 50 evaluation trials per task,
//! **full** 6·10⁴ steps, 3 seeds and 100 trials. The pick-up distance is 1.5 δ so that
//! the forklift is learned within the quick budget: at δ CWYC learns it too, later (seed
//! 0: 40 % at 3·10⁴ steps and 88 % at 4·10⁴, against 94 % and 98 % at 1.5 δ). At 2 δ
//! every skill, each driving the robot, picks objects up everywhere, and B no longer
//! tells the robot from other predecessors of the forklift. What lets CWYC pick the
//! forklift up at all is `goals.aim_beyond`: the goal network learns its sub-goal from
//! first contacts, at the pick-up distance on the robot's side, and a sub-task ends within
//! δ of its goal, so without it the robot stops out of reach (seed 0, 4·10⁴ steps:
//! forklift 0 %, competence 20 %, against 98 % and 58 % with it). A Table B.1 setting
//! beyond this preset: SAC at lr 1e-3 loses locomotion after mastering it; 20 goal-network
//! iterations per trial leave sub-goals at chance distance by 2·10⁴ steps.
//!
//! **Ceiling.** The report measures the preset's ceiling on the evaluation trials: a
//! scripted controller ([`Warehouse::scripted_action`]) per task, and uniform random
//! actions (the chance rate, the drone's in particular).
//!
//! **Full size** (`server/experiments/results/cwyc/`, AMD EPYC Zen 2, 3 seeds, 6·10⁴
//! steps), competence at the last point (over the second half of the points): CWYC 56.8 %
//! (48.6 %), uniform scheduler 52.5 % (48.6 %), no surprise 17.0 % (18.7 %), flat SAC
//! 10.7 % (17.0 %), oracle 69.3 % (67.6 %; 98 % of the 70.8 % ceiling, 90 % of it from
//! 3·10⁴ steps). CWYC ends at 80 % of the ceiling, the uniform scheduler at 74 %, neither
//! reaches 90 %. The thesis' orderings hold at the end; CWYC is above the uniform
//! scheduler in two seeds of three (56, 53, 61 % against 49, 55, 53 %) and equal to it
//! over the second half, where CWYC's scheduler has moved on to the anvil (75 % against
//! 54 % at the end). Learned B: forklift after the robot 1.00, anvil after the forklift
//! 1.00, cone after the robot 0.57 (after the forklift 0.42: the robot holds it). Mastery:
//! CWYC robot (2·10⁴ steps), then forklift (3.5·10⁴), the oracle's order; its scheduler
//! moves to the robot first (seed 0: 0.64 at 10⁴ steps), then the forklift (0.37 at
//! 3·10⁴), then the anvil (0.47 at 4·10⁴), the drone at 0.02–0.11 throughout. Without
//! surprise the goal networks get no positives and the forklift stays at 2 %.
//!
//! **Measured (quick, AMD EPYC Zen 2, 2 cores, seed 0):** the preset's ceiling is 70.4 %
//! (scripted: robot, forklift, anvil 100 %, cone 52 %, drone 0 %; random actions 0 %
//! everywhere). Competence over the second half of the evaluations (1.5–3·10⁴ steps), last
//! point in parentheses: oracle 49.8 % (60.8 %; forklift 96 %, anvil 62 %), CWYC 34.5 %
//! (41.2 %; forklift 94 %), uniform scheduler 30.8 % (42.4 %), no surprise 20.0 % (20.0 %),
//! flat SAC 19.5 % (19.2 %). Every method masters locomotion; flat SAC and CWYC without
//! surprise never move the forklift; CWYC's forklift rises from 26 % at 1.5·10⁴ steps to
//! 70 % at 2·10⁴ and 94 % at 3·10⁴. CWYC's scheduler moves to locomotion while it
//! progresses (0.64 at 10⁴ steps), then to the forklift (0.60 at 2.5·10⁴; locomotion
//! 0.12, drone 0.07).

use std::path::Path;

use foresight_envs::{Env, Warehouse};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::plot::{self, Axes, Curve};
use super::report::{markdown_table, mean_std, text_table, Report};
use super::{CellKey, Experiment, Options};
use crate::cwyc::{CwycAgent, CwycConfig, OracleGraph, Planning, SacConfig, SurpriseConfig};

/// The Warehouse preset of both sizes.
pub const ENV: &str = "warehouse:arena=4,grab=1.5,max_steps=200";
/// The methods, CWYC first.
pub const METHODS: [&str; 5] = [
    "cwyc",
    "cwyc_oracle",
    "cwyc_no_surprise",
    "cwyc_uniform",
    "flat_sac",
];
/// Seeds of the evaluation trials (the same for every method and point).
pub const EVAL_SEED: u64 = 1 << 40;

/// The experiment.
#[derive(Debug, Clone, Copy, Default)]
pub struct Cwyc;

/// One (method, seed) run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Method name ([`METHODS`]).
    pub method: String,
    /// Seed of the agent and its trials.
    pub seed: u64,
    /// Environment.
    pub env: String,
    /// Environment steps to take.
    pub steps: u64,
    /// Steps between evaluations.
    pub eval_every: u64,
    /// Evaluation trials per task.
    pub eval_trials: u32,
    /// The agent's configuration.
    pub config: CwycConfig,
}

/// One evaluation point.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Point {
    /// Environment steps taken (training trials only).
    pub steps: u64,
    /// Training trials run.
    pub trials: u64,
    /// Evaluation success rate per task.
    pub success: Vec<f32>,
    /// Their mean (eq. 3.24 on the evaluation trials).
    pub competence: f32,
    /// The scheduler's probabilities per task.
    pub probabilities: Vec<f32>,
    /// The planner's matrix B (row `k`: `[B_{k,S}, B_{k,0}, …]`).
    pub b: Vec<f32>,
    /// Wall-clock seconds since the cell started.
    pub seconds: f64,
}

/// A cell's curve.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Outcome {
    /// Task names.
    pub tasks: Vec<String>,
    /// Points in increasing steps, the first before any training.
    pub points: Vec<Point>,
}

/// The agent configuration of both sizes (before the method's fields).
pub fn base_config() -> CwycConfig {
    CwycConfig {
        sac: SacConfig {
            layer_size: 64,
            buffer_size: 200_000,
            ..SacConfig::default()
        },
        surprise: SurpriseConfig {
            layers: 3,
            layer_size: 64,
            lr: 1e-3,
            train_iterations: 20,
            settle_updates: 400,
            ..SurpriseConfig::default()
        },
        ..CwycConfig::default()
    }
}

/// `method`'s configuration.
pub fn method_config(method: &str) -> anyhow::Result<CwycConfig> {
    let mut c = base_config();
    match method {
        "cwyc" => {}
        "cwyc_oracle" => c.planning = Planning::Oracle(OracleGraph::warehouse()),
        "cwyc_no_surprise" => c.surprise_enabled = false,
        "cwyc_uniform" => c.scheduler.uniform = true,
        "flat_sac" => {
            c.planning = Planning::Flat;
            c.scheduler.uniform = true;
        }
        other => anyhow::bail!("unknown method {other:?}"),
    }
    Ok(c)
}

/// Evaluation success per task of `agent` on `trials` fixed trials.
fn evaluate(agent: &CwycAgent, env: &mut dyn Env, tasks: usize, trials: u32) -> Vec<f32> {
    (0..tasks)
        .map(|t| {
            let ok = (0..trials)
                .filter(|&i| agent.evaluate(env, t, EVAL_SEED + i as u64))
                .count();
            ok as f32 / trials.max(1) as f32
        })
        .collect()
}

/// Runs one cell.
pub fn run(cell: &Cell) -> anyhow::Result<Outcome> {
    let start = std::time::Instant::now();
    let mut env = foresight_envs::make(&cell.env)?;
    let mut eval_env = foresight_envs::make(&cell.env)?;
    let tasks: Vec<String> = env.task_spaces().into_iter().map(|s| s.name).collect();
    let k = tasks.len();
    let mut agent = CwycAgent::new(env.as_ref(), &cell.config, cell.seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cell.seed ^ 0x7a1a_15ee_d000);
    let mut points = Vec::new();
    let mut trials = 0u64;
    let mut next_eval = 0u64;
    loop {
        if agent.env_steps() >= next_eval {
            let success = evaluate(&agent, eval_env.as_mut(), k, cell.eval_trials);
            points.push(Point {
                steps: agent.env_steps(),
                trials,
                competence: success.iter().sum::<f32>() / k as f32,
                success,
                probabilities: agent.probabilities(),
                b: agent.planner_matrix(),
                seconds: start.elapsed().as_secs_f64(),
            });
            next_eval += cell.eval_every.max(1);
        }
        if agent.env_steps() >= cell.steps {
            break;
        }
        agent.run_trial(env.as_mut(), rng.random());
        agent.train();
        trials += 1;
    }
    Ok(Outcome { tasks, points })
}

/// The ceiling of `env` on `trials` evaluation trials per task: success of the scripted
/// controller and of uniform random actions.
pub fn ceiling(env: &str, trials: u32) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
    let mut e = foresight_envs::make(env)?;
    let k = e.task_spaces().len();
    let (mut scripted, mut random) = (vec![0.0; k], vec![0.0; k]);
    for t in 0..k {
        for i in 0..trials {
            let seed = EVAL_SEED + i as u64;
            for (scripted_run, out) in [(true, &mut scripted), (false, &mut random)] {
                // The goal as `CwycAgent::evaluate` draws it.
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e7a1);
                let mut o = e.reset(seed);
                let mut g = [0.0f32; 2];
                e.sample_goal(t, &o, &mut rng, &mut g);
                let mut next = vec![0.0; o.len()];
                for _ in 0..e.max_episode_steps() {
                    let a = if scripted_run {
                        Warehouse::scripted_action(&o, t, g)
                    } else {
                        [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]
                    };
                    let info = e.step_into(&a, &mut next);
                    std::mem::swap(&mut o, &mut next);
                    if Warehouse::success(&o, t, g) {
                        out[t] += 1.0 / trials as f32;
                        break;
                    }
                    if info.truncated || info.terminated {
                        break;
                    }
                }
            }
        }
    }
    Ok((scripted, random))
}

/// Quick and full sizes: (steps, evaluation interval, evaluation trials, seeds).
const QUICK: (u64, u64, u32, u32) = (30_000, 5_000, 50, 1);
const FULL: (u64, u64, u32, u32) = (60_000, 5_000, 100, 3);

/// Steps of the first point at which `curve` reaches `level` (`None`: never).
fn first_at(points: &[(f64, f64)], level: f64) -> Option<f64> {
    points.iter().find(|p| p.1 >= level - 1e-9).map(|p| p.0)
}

/// Mean over seeds of a per-point value, per method: `(steps, mean, min, max)`.
fn band(outs: &[&Outcome], f: impl Fn(&Point) -> f64) -> Vec<(f64, f64, f64, f64)> {
    let n = outs.iter().map(|o| o.points.len()).min().unwrap_or(0);
    (0..n)
        .map(|i| {
            let v: Vec<f64> = outs.iter().map(|o| f(&o.points[i])).collect();
            let (m, _) = mean_std(&v);
            let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            (outs[0].points[i].steps as f64, m, lo, hi)
        })
        .collect()
}

impl Experiment for Cwyc {
    type Cell = Cell;
    type Outcome = Outcome;
    const NAME: &'static str = "cwyc";
    const DESCRIPTION: &'static str =
        "CWYC vs CWYC-oracle, without surprise, uniform scheduler and flat SAC on a small Warehouse: competence over environment steps";

    fn cells(&self, opts: &Options) -> Vec<Cell> {
        let (steps, every, trials, seeds) = if opts.quick { QUICK } else { FULL };
        let seeds = opts.seeds_or(seeds, seeds);
        METHODS
            .iter()
            .flat_map(|m| {
                (0..seeds as u64).map(move |seed| Cell {
                    method: m.to_string(),
                    seed,
                    env: ENV.to_string(),
                    steps,
                    eval_every: every,
                    eval_trials: trials,
                    config: method_config(m).expect("known method"),
                })
            })
            .collect()
    }

    fn key(&self, cell: &Cell) -> CellKey {
        CellKey::new(&cell.method, format!("{}steps", cell.steps), cell.seed)
    }

    fn run_cell(&self, cell: &Cell) -> anyhow::Result<Outcome> {
        run(cell)
    }

    fn report(
        &self,
        _opts: &Options,
        results: &[(Cell, Outcome)],
        dir: &Path,
    ) -> anyhow::Result<Report> {
        let Some((first, first_out)) = results.first() else {
            anyhow::bail!("no cells");
        };
        let tasks = first_out.tasks.clone();
        let k = tasks.len();
        let (scripted, random) = ceiling(&first.env, first.eval_trials.max(50))?;
        let ceil = scripted.iter().sum::<f32>() as f64 / k as f64;
        let mut md = format!(
            "Environment `{}`, {} environment steps per cell, evaluation every {} steps on \
             {} fixed trials per task; seeds per method: {}.\n\n",
            first.env,
            first.steps,
            first.eval_every,
            first.eval_trials,
            results
                .iter()
                .filter(|(c, _)| c.method == first.method)
                .count()
        );
        md += "### Ceiling of this preset\n\n";
        let crow = |name: &str, v: &[f32]| -> Vec<String> {
            let mut r = vec![name.to_string()];
            r.extend(v.iter().map(|x| format!("{:.0} %", 100.0 * x)));
            r.push(format!("{:.1} %", 100.0 * v.iter().sum::<f32>() / k as f32));
            r
        };
        let mut cheader: Vec<&str> = vec!["controller"];
        cheader.extend(tasks.iter().map(|s| s.as_str()));
        cheader.push("competence");
        md += &markdown_table(
            &cheader,
            &[crow("scripted", &scripted), crow("random actions", &random)],
        );
        md += &format!(
            "\nThe scripted controller ({} trials per task) measures what a perfect agent can \
             solve (the thesis' ceiling is 70 %: the drone never, the cone when free); random \
             actions give the chance rate.\n\n",
            first.eval_trials.max(50)
        );

        let mut header = vec![
            "method",
            "final competence",
            "last-half competence",
            "of ceiling",
            "steps to 90 % of ceiling",
        ];
        header.extend(tasks.iter().map(|s| s.as_str()));
        let mut rows = Vec::new();
        let mut comp_curves = Vec::new();
        let mut headline = serde_json::Map::new();
        for m in METHODS {
            let outs: Vec<&Outcome> = results
                .iter()
                .filter(|(c, _)| c.method == m)
                .map(|(_, o)| o)
                .collect();
            if outs.is_empty() {
                continue;
            }
            let comp = band(&outs, |p| p.competence as f64);
            let Some(last) = comp.last() else { continue };
            // The second half of the points: less noisy than the last one alone.
            let late = &comp[comp.len() / 2..];
            let late_mean = late.iter().map(|p| p.1).sum::<f64>() / late.len() as f64;
            let reach = first_at(
                &comp.iter().map(|p| (p.0, p.1)).collect::<Vec<_>>(),
                0.9 * ceil,
            );
            let mut row = vec![
                m.to_string(),
                format!("{:.1} %", 100.0 * last.1),
                format!("{:.1} %", 100.0 * late_mean),
                format!("{:.0} %", 100.0 * last.1 / ceil.max(1e-9)),
                reach.map_or("never".into(), |s| format!("{s:.0}")),
            ];
            let mut mastered = Vec::new();
            for t in 0..k {
                let c = band(&outs, |p| p.success[t] as f64);
                let fin = c.last().map_or(0.0, |p| p.1);
                row.push(format!("{:.0} %", 100.0 * fin));
                // Mastered: 80 % of what the scripted controller reaches, if anything.
                if scripted[t] > 0.0 {
                    let at = first_at(
                        &c.iter().map(|p| (p.0, p.1)).collect::<Vec<_>>(),
                        0.8 * scripted[t] as f64,
                    );
                    if let Some(s) = at {
                        mastered.push((s, tasks[t].clone()));
                    }
                }
            }
            mastered.sort_by(|a, b| a.0.total_cmp(&b.0));
            rows.push(row);
            headline.insert(
                m.to_string(),
                json!({
                    "final_competence": last.1,
                    "last_half_competence": late_mean,
                    "of_ceiling": last.1 / ceil.max(1e-9),
                    "steps_to_90pct_ceiling": reach,
                    "mastery_order": mastered.iter().map(|m| json!({"task": m.1, "steps": m.0})).collect::<Vec<_>>(),
                }),
            );
            comp_curves.push(Curve {
                label: m.to_string(),
                points: comp,
            });
        }
        headline.insert("ceiling".into(), json!(ceil));
        headline.insert("ceiling_scripted".into(), json!(scripted));
        headline.insert("chance".into(), json!(random));
        md += "### Competence\n\n";
        md += &markdown_table(&header, &rows);
        md += "\nCompetence is eq. 3.24 on the evaluation trials, mean over seeds, at the last \
               point and averaged over the second half of the points; per task the final \
               success rate.\n\n";
        md += "Mastery order (first evaluation at which a task's success reaches 80 % of the \
               scripted controller's):\n\n";
        for m in METHODS {
            if let Some(h) = headline.get(m) {
                let order: Vec<String> = h["mastery_order"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|e| format!("{} ({})", e["task"].as_str().unwrap_or(""), e["steps"]))
                    .collect();
                md += &format!(
                    "- `{m}`: {}\n",
                    if order.is_empty() {
                        "none".into()
                    } else {
                        order.join(", ")
                    }
                );
            }
        }
        plot::curves(
            &dir.join("cwyc_competence.svg"),
            &Axes {
                title: "Warehouse: competence (mean over seeds, band: min–max)",
                x: "environment steps",
                y: "competence",
                log_x: false,
            },
            &comp_curves,
        )?;
        md += "\n![competence](cwyc_competence.svg)\n\n";
        for (t, name) in tasks.iter().enumerate() {
            let curves: Vec<Curve> = METHODS
                .iter()
                .filter_map(|m| {
                    let outs: Vec<&Outcome> = results
                        .iter()
                        .filter(|(c, _)| c.method == *m)
                        .map(|(_, o)| o)
                        .collect();
                    (!outs.is_empty()).then(|| Curve {
                        label: m.to_string(),
                        points: band(&outs, |p| p.success[t] as f64),
                    })
                })
                .collect();
            let file = format!("cwyc_success_{name}.svg");
            plot::curves(
                &dir.join(&file),
                &Axes {
                    title: &format!("Warehouse: success rate, {name}"),
                    x: "environment steps",
                    y: "success rate",
                    log_x: false,
                },
                &curves,
            )?;
            md += &format!("![{name}]({file})\n");
        }
        // CWYC's scheduler and planner over time.
        let cw: Vec<&Outcome> = results
            .iter()
            .filter(|(c, _)| c.method == "cwyc")
            .map(|(_, o)| o)
            .collect();
        if !cw.is_empty() {
            let curves: Vec<Curve> = (0..k)
                .map(|t| Curve {
                    label: tasks[t].clone(),
                    points: band(&cw, |p| p.probabilities[t] as f64),
                })
                .collect();
            plot::curves(
                &dir.join("cwyc_scheduler.svg"),
                &Axes {
                    title: "CWYC: scheduler probability per task",
                    x: "environment steps",
                    y: "probability",
                    log_x: false,
                },
                &curves,
            )?;
            md += "\n### CWYC's scheduler and planner\n\n![scheduler](cwyc_scheduler.svg)\n\n";
            // B at the last point, mean over seeds: row = task, columns S then tasks.
            let width = k + 1;
            let mut bh = vec!["task".to_string(), "S".to_string()];
            bh.extend(tasks.iter().cloned());
            let bh: Vec<&str> = bh.iter().map(|s| s.as_str()).collect();
            let mut brows = Vec::new();
            let mut bmean = vec![0.0f64; k * width];
            for o in &cw {
                if let Some(p) = o.points.last() {
                    for (m, &b) in bmean.iter_mut().zip(&p.b) {
                        *m += b as f64 / cw.len() as f64;
                    }
                }
            }
            for t in 0..k {
                let mut r = vec![tasks[t].clone()];
                r.extend((0..width).map(|j| format!("{:.2}", bmean[t * width + j])));
                brows.push(r);
            }
            md += "Learned B at the end (mean over seeds; row: task, column: its predecessor, S = \
                   start):\n\n";
            md += &markdown_table(&bh, &brows);
            let before_needing: Vec<bool> = [1usize, 2, 3]
                .iter()
                .filter(|&&t| t < k)
                .map(|&t| {
                    let row = &bmean[t * width..(t + 1) * width];
                    row[1] >= row[0]
                })
                .collect();
            headline.insert("b_final".into(), json!(bmean));
            headline.insert(
                "b_locomotion_before_dependents".into(),
                json!(before_needing),
            );
        }
        let table = text_table(&header, &rows);
        Ok(Report {
            markdown: md,
            table,
            headline: serde_json::Value::Object(headline),
        })
    }
}
