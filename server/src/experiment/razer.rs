//! `foresight experiment razer` (thesis 5.5.2–5.5.3, Fig. 5.7 and 5.9–5.11 style): RAZER
//! against PETS.
//!
//! **ThreeBridges, learned models, model-based RL from scratch.** Each cell is one seed of
//! one method: a fresh ensemble, then `episodes` closed-loop episodes on
//! `three_bridges:wind=12` (the wind at 12 N makes the middle bridge the risky short cut,
//! as in the ground-truth acceptance test), the ensemble refit on every transition so far
//! after each episode (the first episode plans on the untrained ensemble: in effect random
//! exploration). The methods share the ensemble, the planner (iCEM) and the seeds, and
//! differ only in the cost:
//!
//! | method | cost |
//! | --- | --- |
//! | `pets` | expected task cost over the particles (eq. 5.19) |
//! | `razer` | + w_𝔄 Σ_h √𝔄_h, 𝔄 on the PETSUS mean path (eq. 5.15, 5.20) |
//! | `razer_particles` | the same, 𝔄 at the sampled particles (eq. 5.13 in variance form) |
//! | `razer_epistemic` | `razer` − w_𝔈 Σ_h √𝔈_h (the epistemic bonus, eq. 5.16, 5.21) |
//!
//! An episode succeeds when the ball is alive on the goal platform (`x ≥ 2`) at its end. It
//! ends early at death (`z < −1.5`: the ball stays frozen in the lava and every remaining
//! step pays −1, which is added to the return) or at `x ≥ 2.3` (well on the goal platform,
//! where every remaining step pays 0). The report gives the success rate and return per
//! episode (mean and spread over seeds), over the last half of the episodes, and which
//! bridge each episode took.
//!
//! **Warm-up.** Before its first episode each ensemble is fit on random-action rollouts
//! (20 steps) from states drawn uniformly over the map's bounding box, on land or over the
//! lava, standing in for the thesis' exploration phase (5.5.1), whose model its planning
//! comparison (5.5.2) uses; the episodes then add the agent's own data. Every fit runs a
//! fixed number of epochs on all the data (Table D.1: 25, no early stopping), the warm-up
//! fit `warmup_epochs` (300). Measured on 400 warm-up rollouts (7364 transitions, quick
//! ensemble), holding still for 20 steps from rest on a grid over the map: with early
//! stopping (patience 5, stopped after 48 epochs) the model predicted the fall at none of
//! the 204 lava points (also at 3 × 200); after 300 fixed epochs at 202 of them (and a
//! false fall at 121 of 516 land points, mostly along the edges).
//!
//! **Full size** is the Table D.1 ensemble (5 × 6 × 400 SiLU, lr 2e-3, batch 512, 25 epochs
//! per fit), 20 particles, iCEM at budget 100 and horizon 30, 400 warm-up rollouts, 20
//! episodes of 80 steps, 5 seeds. Its network costs ≈ 80× the quick preset's per row and a
//! step evaluates 5× the rows, so a cell is ≈ 10 CPU-hours on this kernel: the full run is
//! hundreds of CPU-hours (it resumes per cell). **Quick** (`--quick`) is a stated smaller
//! preset: 5 × 3 × 64, 5 particles, budget 50, 400 warm-up rollouts, 4 episodes, 1 seed
//! (`--seeds` for more).
//!
//! **Measured (AMD EPYC Zen 2, 2 shared cores, quick ensemble, H = 30):** neither method
//! learns to cross. With early-stopped fits (2 seeds, 10–12 episodes) PETS died in 21 of
//! 24 episodes without warm-up and RAZER (w_𝔄 = 0.5) in 19 of 24; with 100 warm-up
//! rollouts both died in every episode after the first, mostly in the lava beside the
//! middle bridge: the model had not learned the fall. With the fixed-epoch fits above
//! (3 seeds, 6 episodes) PETS died in 18 of 18 episodes, all on the middle bridge, and
//! RAZER in 17 of 18, taking the upper bridge in 4 (seed 0) and falling off it; with 1000
//! warm-up rollouts and 100 epochs per refit (2 seeds, 8 episodes) both stopped dying
//! after their first deaths (PETS 4 deaths, RAZER 5) and stayed on the start platform: the
//! model's false falls along the edges close every route. The thesis' ordering (PETS
//! 58 %, RAZER up to 96 %) is not reproduced at this size. The ground-truth counterpart,
//! where the model knows the map, is reproduced by the `planning_razer` tests.
//!
//! **Noisy pick-and-place, safety (the Pareto view).** The thesis runs this domain on the
//! ground-truth simulator standing in for a learned model, and so does this part: the loose
//! grasp with a fragile box right under the target
//! (`noisy_pick_place:noise=0,wobble=0.03,box_y=0.25,box_z=0.07,box_hy=0.1,box_hz=0.07`),
//! 4 particles with independent noise per candidate, iCEM budget 100, H = 15, β = 1. For
//! each safety weight w_C, the PETS-style fixed penalty (the fraction of particles inside,
//! times w_C) against RAZER's probabilistic constraint (eq. 5.18, 5.22, δ = 0.05): box
//! entries (outside → inside steps of the end-effector or the cube) against return.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use foresight_proto::{AleatoricAt, EnsembleSpec, ModelSpec, PlannerKind};
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::episode::{run_episode, run_episode_until, spec};
use super::plot::{self, Axes, Curve, Scatter};
use super::report::{markdown_table, mean_std, text_table, Report};
use super::{CellKey, Experiment, Options};
use crate::model::{Ensemble, TrainConfig, Transitions};
use crate::planning::{EnsembleModel, GroundTruthModel, Planner, SafetyMode};

/// The ThreeBridges setting.
pub const BRIDGES: &str = "three_bridges:wind=12";
/// The pick-and-place setting (loose grasp, box under the target).
pub const PICK_PLACE: &str =
    "noisy_pick_place:noise=0,wobble=0.03,box_y=0.25,box_z=0.07,box_hy=0.1,box_hz=0.07";

/// The ThreeBridges methods, PETS first.
pub const BRIDGE_METHODS: [&str; 4] = ["pets", "razer", "razer_particles", "razer_epistemic"];

/// w_𝔄 of the RAZER methods.
pub const ALEATORIC_WEIGHT: f32 = 0.5;
/// w_𝔈 of `razer_epistemic` (the thesis' exploration weight, Fig. 5.6).
pub const EPISTEMIC_WEIGHT: f32 = 0.05;

/// One MBRL run on ThreeBridges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BridgeCell {
    /// Method name (one of [`BRIDGE_METHODS`]).
    pub method: String,
    /// Environment.
    pub env: String,
    /// Seed (ensemble init, resets, planning, fits).
    pub seed: u64,
    /// The ensemble (its `aleatoric_at` is the method's).
    pub ensemble: EnsembleSpec,
    /// Epochs per fit after an episode (fixed: no early stopping, as Table D.1).
    pub epochs: u32,
    /// Epochs of the fit on the warm-up data, before the first episode.
    pub warmup_epochs: u32,
    /// iCEM budget.
    pub budget: u32,
    /// Planning horizon.
    pub horizon: u32,
    /// w_𝔄.
    pub aleatoric_weight: f32,
    /// w_𝔈.
    pub epistemic_weight: f32,
    /// Episodes.
    pub episodes: u32,
    /// Steps per episode.
    pub steps: u32,
    /// Random-action rollouts from random states over the map fit before the first
    /// episode (see the module docs).
    pub warmup_rollouts: u32,
    /// Steps per warm-up rollout.
    pub warmup_steps: u32,
}

/// One batch of pick-and-place episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyCell {
    /// `penalty` or `probabilistic`.
    pub method: String,
    /// Environment.
    pub env: String,
    /// Seed of the batch.
    pub seed: u64,
    /// w_C.
    pub weight: f32,
    /// δ.
    pub delta: f32,
    /// Ground-truth particles per candidate.
    pub particles: u32,
    /// iCEM budget.
    pub budget: u32,
    /// Planning horizon.
    pub horizon: u32,
    /// Episodes in the batch.
    pub episodes: u32,
    /// Steps per episode.
    pub steps: u32,
}

/// A cell of either part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Cell {
    /// ThreeBridges MBRL.
    Bridges(BridgeCell),
    /// Pick-and-place safety.
    Safety(SafetyCell),
}

/// One ThreeBridges episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BridgeEpisode {
    /// Alive on the goal platform at the end.
    pub success: bool,
    /// Fell into the lava.
    pub dead: bool,
    /// Return over the full episode length.
    pub ret: f64,
    /// Bridge taken (`upper`, `middle`, `lower`), or `none` if the ball never left the start
    /// platform.
    pub bridge: String,
    /// Steps run before the episode ended.
    pub steps: u32,
    /// Final position (x, y).
    pub end: (f32, f32),
}

/// What a cell measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// ThreeBridges: every episode, and the wall-clock seconds of the cell.
    Bridges {
        /// Episodes in order.
        episodes: Vec<BridgeEpisode>,
        /// Wall-clock seconds.
        seconds: f64,
    },
    /// Pick-and-place: summed over the batch.
    Safety {
        /// Box entries.
        entries: u32,
        /// Steps inside a box.
        inside: u32,
        /// Mean return per episode.
        ret: f64,
        /// Wall-clock seconds.
        seconds: f64,
    },
}

/// The experiment.
#[derive(Debug, Clone, Copy, Default)]
pub struct Razer;

/// The ThreeBridges cells of `method` for `seeds` seeds at full or quick size.
pub fn bridge_cells(method: &str, seeds: u32, quick: bool) -> Vec<Cell> {
    let (ensemble, epochs, budget, horizon, episodes, warmup, warmup_epochs) = if quick {
        let e = EnsembleSpec {
            members: 5,
            hidden_layers: 3,
            hidden_width: 64,
            particles: 5,
            ..EnsembleSpec::default()
        };
        (e, 25, 50, 30, 4, 400, 300)
    } else {
        (EnsembleSpec::table_d1(), 25, 100, 30, 20, 400, 300)
    };
    let (w_a, w_e, at) = match method {
        "pets" => (0.0, 0.0, AleatoricAt::MeanPath),
        "razer" => (ALEATORIC_WEIGHT, 0.0, AleatoricAt::MeanPath),
        "razer_particles" => (ALEATORIC_WEIGHT, 0.0, AleatoricAt::Particles),
        _ => (ALEATORIC_WEIGHT, EPISTEMIC_WEIGHT, AleatoricAt::MeanPath),
    };
    (0..seeds as u64)
        .map(|seed| {
            Cell::Bridges(BridgeCell {
                method: method.to_string(),
                env: BRIDGES.to_string(),
                seed,
                ensemble: EnsembleSpec {
                    aleatoric_at: at,
                    ..ensemble.clone()
                },
                epochs,
                warmup_epochs,
                budget,
                horizon,
                aleatoric_weight: w_a,
                epistemic_weight: w_e,
                episodes,
                steps: 80,
                warmup_rollouts: warmup,
                warmup_steps: 20,
            })
        })
        .collect()
}

/// The safety weights swept.
fn safety_weights(quick: bool) -> Vec<f32> {
    if quick {
        vec![0.2]
    } else {
        vec![0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 3.0]
    }
}

impl Experiment for Razer {
    type Cell = Cell;
    type Outcome = Outcome;
    const NAME: &'static str = "razer";
    const DESCRIPTION: &'static str = "Thesis 5.5.2–5.5.3 / Fig. 5.7: PETS against RAZER \
        (aleatoric cost on the mean path or at the particles, with and without the \
        epistemic bonus) learning ThreeBridges from scratch, success and return over \
        episodes; and on noisy pick-and-place the fixed penalty against the probabilistic \
        safety constraint across weights, box entries against return.";

    fn cells(&self, opts: &Options) -> Vec<Cell> {
        let seeds = opts.seeds_or(5, 1);
        let mut out = Vec::new();
        for m in BRIDGE_METHODS {
            out.extend(bridge_cells(m, seeds, opts.quick));
        }
        let (episodes, quick_seeds) = if opts.quick { (1, 1) } else { (12, seeds) };
        for method in ["penalty", "probabilistic"] {
            for &weight in &safety_weights(opts.quick) {
                for seed in 0..quick_seeds.min(seeds) as u64 {
                    out.push(Cell::Safety(SafetyCell {
                        method: method.to_string(),
                        env: PICK_PLACE.to_string(),
                        seed,
                        weight,
                        delta: 0.05,
                        particles: 4,
                        budget: 100,
                        horizon: 15,
                        episodes,
                        steps: 50,
                    }));
                }
            }
        }
        out
    }

    fn key(&self, c: &Cell) -> CellKey {
        match c {
            Cell::Bridges(b) => CellKey::new(&b.method, "three_bridges", b.seed),
            Cell::Safety(s) => CellKey::new(&s.method, format!("pick_place_w{}", s.weight), s.seed),
        }
    }

    fn run_cell(&self, c: &Cell) -> anyhow::Result<Outcome> {
        match c {
            Cell::Bridges(b) => run_bridges(b),
            Cell::Safety(s) => run_safety(s),
        }
    }

    fn report(
        &self,
        _opts: &Options,
        results: &[(Cell, Outcome)],
        dir: &Path,
    ) -> anyhow::Result<Report> {
        let bridges = analyse_bridges(results);
        let safety = analyse_safety(results);
        let mut md = String::new();
        let header = [
            "method",
            "success (last half)",
            "return (last half)",
            "success (all)",
            "bridges taken u/m/l/-",
            "seeds",
        ];
        let rows: Vec<Vec<String>> = bridges.iter().map(BridgeStats::row).collect();
        md += &format!(
            "## ThreeBridges, learned ensemble from scratch\n\n`{BRIDGES}`; success rate and \
             return per seed over the last half of the episodes, mean ± std over seeds; \
             w_𝔄 = {ALEATORIC_WEIGHT}, w_𝔈 = {EPISTEMIC_WEIGHT}. Cell settings (ensemble, \
             budget, episodes) are in `cells/*.json`.\n\n{}\n",
            markdown_table(&header, &rows)
        );
        if !bridges.is_empty() {
            let curves = |f: fn(&BridgeEpisode) -> f64| -> Vec<Curve> {
                bridges
                    .iter()
                    .map(|b| Curve {
                        label: b.method.clone(),
                        points: b.per_episode(f),
                    })
                    .collect()
            };
            plot::curves(
                &dir.join("razer_success.svg"),
                &Axes {
                    title:
                        "ThreeBridges: success rate per episode (mean over seeds, band: min–max)",
                    x: "episode",
                    y: "success rate",
                    log_x: false,
                },
                &curves(|e| e.success as u8 as f64),
            )?;
            plot::curves(
                &dir.join("razer_return.svg"),
                &Axes {
                    title: "ThreeBridges: return per episode (mean over seeds, band: min–max)",
                    x: "episode",
                    y: "return",
                    log_x: false,
                },
                &curves(|e| e.ret),
            )?;
            md += "![success per episode](razer_success.svg)\n\n![return per episode](razer_return.svg)\n\n";
        }
        let sheader = [
            "method",
            "w_C",
            "entries",
            "steps inside",
            "return",
            "episodes",
        ];
        let srows: Vec<Vec<String>> = safety
            .iter()
            .map(|p| {
                vec![
                    p.method.clone(),
                    format!("{}", p.weight),
                    p.entries.to_string(),
                    p.inside.to_string(),
                    format!("{:.2}", p.ret),
                    p.episodes.to_string(),
                ]
            })
            .collect();
        md += &format!(
            "## Noisy pick-and-place, safety constraint (ground truth)\n\n`{PICK_PLACE}`; \
             entries and steps inside summed over all episodes, return the mean per \
             episode.\n\n{}\n",
            markdown_table(&sheader, &srows)
        );
        if !safety.is_empty() {
            let series: Vec<Scatter> = ["penalty", "probabilistic"]
                .iter()
                .map(|m| Scatter {
                    label: m.to_string(),
                    points: safety
                        .iter()
                        .filter(|p| p.method == *m)
                        .map(|p| {
                            (
                                p.entries as f64 / p.episodes.max(1) as f64,
                                p.ret,
                                format!("{}", p.weight),
                            )
                        })
                        .collect(),
                })
                .collect();
            plot::scatter(
                &dir.join("razer_safety.svg"),
                &Axes {
                    title: "Noisy pick-and-place: return against box entries (labels: w_C)",
                    x: "box entries per episode",
                    y: "return",
                    log_x: false,
                },
                &series,
            )?;
            md += "![return against entries](razer_safety.svg)\n\n";
        }
        let mut table = text_table(&header, &rows);
        table += "\n";
        table += &text_table(&sheader, &srows);
        let headline = json!({
            "experiment": "razer",
            "three_bridges": bridges.iter().map(|b| (b.method.clone(), json!({
                "success_last_half": b.success_last.0,
                "success_last_half_std": b.success_last.1,
                "return_last_half": b.return_last.0,
                "success_all": b.success_all,
                "bridges": b.bridges,
                "seeds": b.seeds,
            }))).collect::<serde_json::Map<_, _>>(),
            "pick_place": safety.iter().map(|p| json!({
                "method": p.method, "weight": p.weight, "entries": p.entries,
                "inside": p.inside, "return": p.ret, "episodes": p.episodes,
            })).collect::<Vec<_>>(),
        });
        Ok(Report {
            markdown: md,
            table,
            headline,
        })
    }
}

/// Which bridge a trajectory took: its y where it first reaches x = −1.8 (just past the
/// start platform's east edge at −2).
fn bridge_of(trajectory: &[Vec<f32>]) -> &'static str {
    match trajectory.iter().find(|o| o[0] >= -1.8).map(|o| o[1]) {
        None => "none",
        Some(y) if y > 1.0 => "upper",
        Some(y) if y < -0.75 => "lower",
        Some(_) => "middle",
    }
}

fn run_bridges(c: &BridgeCell) -> anyhow::Result<Outcome> {
    let t = std::time::Instant::now();
    let mut s = spec(&c.env, PlannerKind::Icem, c.budget, 2.0)?;
    s.planner.horizon = c.horizon;
    s.model = ModelSpec::Ensemble(c.ensemble.clone());
    s.cost.aleatoric_weight = c.aleatoric_weight;
    s.cost.epistemic_weight = c.epistemic_weight;
    s.seed = c.seed;
    let planner = Planner::new(&s)?;
    let (d, a) = (s.obs_dim as usize, s.act_dim as usize);
    let mut ens = Ensemble::new(&c.ensemble, d, a, 100 + c.seed)?;
    let uncertainty = c.aleatoric_weight > 0.0 || c.epistemic_weight > 0.0;
    let mut real = foresight_envs::make(&c.env)?;
    let (mut obs, mut act, mut next) = (Vec::new(), Vec::new(), Vec::new());
    warmup(c, real.as_mut(), &mut obs, &mut act, &mut next);
    let fit = |ens: &mut Ensemble, obs: &[f32], act: &[f32], next: &[f32], i: u64, epochs: u32| {
        let mut cfg = TrainConfig::from_spec(&c.ensemble);
        cfg.max_epochs = epochs as usize;
        // Fixed epochs on all the data: the lava's edges are a rare, discontinuous part of
        // the dynamics that validation NLL does not see improving, so early stopping ends
        // the fit before the model predicts the fall.
        cfg.validation_fraction = 0.0;
        cfg.seed = c.seed * 1000 + i;
        ens.fit(
            &Transitions {
                obs,
                act,
                next_obs: next,
                reward: None,
            },
            &cfg,
        )
    };
    if !obs.is_empty() {
        fit(&mut ens, &obs, &act, &next, 999, c.warmup_epochs)?;
    }
    let mut episodes = Vec::new();
    for i in 0..c.episodes {
        let model =
            EnsembleModel::new(Arc::new(ens.clone()), &c.ensemble).with_uncertainty(uncertainty);
        let seed = 7000 + 1000 * c.seed + i as u64;
        let ep = run_episode_until(&planner, &model, real.as_mut(), seed, c.steps, |o| {
            o[2] < foresight_envs::three_bridges::Z_DEATH || o[0] >= 2.3
        });
        let last = &ep.last_obs;
        let dead = last[2] < foresight_envs::three_bridges::Z_DEATH;
        let rest = (c.steps - ep.steps) as f64;
        episodes.push(BridgeEpisode {
            success: !dead && last[0] >= foresight_envs::three_bridges::X_STAR,
            dead,
            ret: ep.ret - if dead { rest } else { 0.0 },
            bridge: bridge_of(&ep.trajectory).to_string(),
            steps: ep.steps,
            end: (last[0], last[1]),
        });
        for (k, u) in ep.actions.iter().enumerate() {
            obs.extend_from_slice(&ep.trajectory[k]);
            act.extend_from_slice(u);
            next.extend_from_slice(&ep.trajectory[k + 1]);
        }
        if i + 1 < c.episodes {
            fit(&mut ens, &obs, &act, &next, i as u64, c.epochs)?;
            ens.set_version(i as u64 + 1);
        }
    }
    Ok(Outcome::Bridges {
        episodes,
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// The warm-up data: `warmup_rollouts` rollouts of uniform random actions, each from a
/// state drawn uniformly over the map's bounding box (on land or over the lava) at rest
/// height with a random velocity, until death or `warmup_steps`.
fn warmup(
    c: &BridgeCell,
    env: &mut dyn foresight_envs::Env,
    obs: &mut Vec<f32>,
    act: &mut Vec<f32>,
    next: &mut Vec<f32>,
) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31 + c.seed);
    let mut o = vec![0.0f32; env.obs_dim()];
    for r in 0..c.warmup_rollouts as u64 {
        let mut s = env.reset(900_000 + 1000 * c.seed + r);
        s[0] = rng.random_range(-4.5..4.5);
        s[1] = rng.random_range(-1.75..3.1);
        s[7] = rng.random_range(-1.5..1.5);
        s[8] = rng.random_range(-1.5..1.5);
        if env.set_state_from_observation(&s).is_err() {
            continue;
        }
        for _ in 0..c.warmup_steps {
            let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            env.step_into(&a, &mut o);
            obs.extend_from_slice(&s);
            act.extend_from_slice(&a);
            next.extend_from_slice(&o);
            s.copy_from_slice(&o);
            if o[2] < foresight_envs::three_bridges::Z_DEATH {
                break;
            }
        }
    }
}

fn run_safety(c: &SafetyCell) -> anyhow::Result<Outcome> {
    let t = std::time::Instant::now();
    let mut s = spec(&c.env, PlannerKind::Icem, c.budget, 1.0)?;
    s.planner.horizon = c.horizon;
    s.cost.env_safety_regions = true;
    s.cost.safety_weight = c.weight;
    s.cost.safety_delta = c.delta;
    let mut planner = Planner::new(&s)?;
    planner.set_safety_mode(if c.method == "penalty" {
        SafetyMode::ParticlePenalty
    } else {
        SafetyMode::Probabilistic
    });
    let model = GroundTruthModel::new(foresight_envs::make(&c.env)?)?
        .with_particles(c.particles as usize)
        .with_independent_noise();
    let mut real = foresight_envs::make(&c.env)?;
    let regions = real.safety_regions();
    let inside = |o: &Vec<f32>| regions.iter().any(|r| r.contains(o));
    let (mut entries, mut steps_inside, mut ret) = (0u32, 0u32, 0.0);
    for i in 0..c.episodes as u64 {
        let ep = run_episode(
            &planner,
            &model,
            real.as_mut(),
            500 + 1000 * c.seed + i,
            c.steps,
        );
        entries += ep
            .trajectory
            .windows(2)
            .filter(|w| !inside(&w[0]) && inside(&w[1]))
            .count() as u32;
        steps_inside += ep.unsafe_steps;
        ret += ep.ret;
    }
    Ok(Outcome::Safety {
        entries,
        inside: steps_inside,
        ret: ret / c.episodes.max(1) as f64,
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// One ThreeBridges method over its seeds.
#[derive(Debug, Clone)]
pub struct BridgeStats {
    /// Method.
    pub method: String,
    /// Per seed, its episodes.
    pub runs: Vec<Vec<BridgeEpisode>>,
    /// Success rate over the last half of the episodes: mean and std over seeds.
    pub success_last: (f64, f64),
    /// Return over the last half: mean and std over seeds.
    pub return_last: (f64, f64),
    /// Success rate over all episodes and seeds.
    pub success_all: f64,
    /// Episodes per bridge: upper, middle, lower, none.
    pub bridges: [u32; 4],
    /// Seeds.
    pub seeds: usize,
}

impl BridgeStats {
    fn row(&self) -> Vec<String> {
        let b = self.bridges;
        vec![
            self.method.clone(),
            format!("{:.2} ± {:.2}", self.success_last.0, self.success_last.1),
            format!("{:.1} ± {:.1}", self.return_last.0, self.return_last.1),
            format!("{:.2}", self.success_all),
            format!("{}/{}/{}/{}", b[0], b[1], b[2], b[3]),
            self.seeds.to_string(),
        ]
    }

    /// `(episode, mean, min, max)` over seeds of `f`.
    fn per_episode(&self, f: fn(&BridgeEpisode) -> f64) -> Vec<(f64, f64, f64, f64)> {
        let n = self.runs.iter().map(Vec::len).min().unwrap_or(0);
        (0..n)
            .map(|i| {
                let v: Vec<f64> = self.runs.iter().map(|r| f(&r[i])).collect();
                let (m, _) = mean_std(&v);
                let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
                let hi = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                (i as f64 + 1.0, m, lo, hi)
            })
            .collect()
    }
}

/// ThreeBridges statistics per method, in [`BRIDGE_METHODS`] order.
pub fn analyse_bridges(results: &[(Cell, Outcome)]) -> Vec<BridgeStats> {
    let mut by: BTreeMap<&str, Vec<Vec<BridgeEpisode>>> = BTreeMap::new();
    for (c, o) in results {
        if let (Cell::Bridges(b), Outcome::Bridges { episodes, .. }) = (c, o) {
            by.entry(b.method.as_str())
                .or_default()
                .push(episodes.clone());
        }
    }
    BRIDGE_METHODS
        .iter()
        .filter_map(|m| {
            let runs = by.remove(m)?;
            let last = |r: &Vec<BridgeEpisode>, f: fn(&BridgeEpisode) -> f64| {
                let tail = &r[r.len() / 2..];
                tail.iter().map(f).sum::<f64>() / tail.len().max(1) as f64
            };
            let succ: Vec<f64> = runs
                .iter()
                .map(|r| last(r, |e| e.success as u8 as f64))
                .collect();
            let rets: Vec<f64> = runs.iter().map(|r| last(r, |e| e.ret)).collect();
            let all: Vec<&BridgeEpisode> = runs.iter().flatten().collect();
            let mut bridges = [0u32; 4];
            for e in &all {
                let k = ["upper", "middle", "lower", "none"]
                    .iter()
                    .position(|b| *b == e.bridge)
                    .unwrap_or(3);
                bridges[k] += 1;
            }
            Some(BridgeStats {
                method: m.to_string(),
                success_last: mean_std(&succ),
                return_last: mean_std(&rets),
                success_all: all.iter().filter(|e| e.success).count() as f64
                    / all.len().max(1) as f64,
                bridges,
                seeds: runs.len(),
                runs,
            })
        })
        .collect()
}

/// One (method, weight) of the pick-and-place sweep, summed over its seeds.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyPoint {
    /// `penalty` or `probabilistic`.
    pub method: String,
    /// w_C.
    pub weight: f32,
    /// Box entries.
    pub entries: u32,
    /// Steps inside.
    pub inside: u32,
    /// Mean return per episode.
    pub ret: f64,
    /// Episodes.
    pub episodes: u32,
}

/// Pick-and-place points, penalty first, by weight.
pub fn analyse_safety(results: &[(Cell, Outcome)]) -> Vec<SafetyPoint> {
    let mut out: Vec<SafetyPoint> = Vec::new();
    for (c, o) in results {
        if let (
            Cell::Safety(s),
            Outcome::Safety {
                entries,
                inside,
                ret,
                ..
            },
        ) = (c, o)
        {
            let p = match out
                .iter_mut()
                .find(|p| p.method == s.method && p.weight == s.weight)
            {
                Some(p) => p,
                None => {
                    out.push(SafetyPoint {
                        method: s.method.clone(),
                        weight: s.weight,
                        entries: 0,
                        inside: 0,
                        ret: 0.0,
                        episodes: 0,
                    });
                    out.last_mut().expect("pushed")
                }
            };
            let n = p.episodes as f64;
            p.ret = (p.ret * n + ret * s.episodes as f64) / (n + s.episodes as f64);
            p.entries += entries;
            p.inside += inside;
            p.episodes += s.episodes;
        }
    }
    out
}
