//! `foresight experiment apex` (thesis Fig. 4.11–4.13, Alg. 3): neural-network policies
//! extracted from iCEM by BC, BC-DAgger, GPS with a fixed λ and APEX (adaptive λ), on
//! noise-free pick-and-place with the ground-truth model; the policy alone and its planner
//! teacher per APEX iteration, and the planner's action spread over CEM iterations for
//! fixed against adaptive λ from an untrained policy (Fig. 4.13A).
//!
//! **Cells.** One APEX run per (variant, seed), in process, on the same pieces the daemon's
//! jobs use (the policy's BC fit, the GPS cost of [`crate::apex::gps_cost`], the guided
//! planner step with warm start and policy sample). One APEX iteration (Alg. 3 lines 5–12):
//! `rollouts` teacher episodes with the variant's planner (guided by the current policy for
//! `gps_fixed` and `apex`; plain iCEM for `bc` and `bc_dagger`), BC on the labels, one
//! episode of the policy alone (its outcome is the iteration's policy-alone result), and for
//! the DAgger variants the planner's relabelling of that episode's states (in step order,
//! with one planner memory) followed by a second fit. `bc` trains on the planner's labels
//! only. Planner seeds derive from (seed, iteration, rollout) alone, so `bc` and
//! `bc_dagger` meet identical teacher episodes: `bc`'s teacher is the plain-iCEM reference
//! at the same budget.
//!
//! **Success.** The cube ends within [`SUCCESS_DISTANCE`] of the target (the last step's
//! reward is minus that distance). The environment starts from one fixed state, so the
//! policy alone is one deterministic episode per iteration; the spread is over seeds
//! (policy initialisation and planner sampling).
//!
//! **Action spread.** The sampling std (mean over horizon and action coordinates, action
//! units) after each CEM iteration, averaged over the planning steps of the first teacher
//! episode of iteration 0, whose guide is the untrained policy.
//!
//! Full size: 5 seeds, 8 iterations of 4 teacher episodes, budget 100, 50 steps, the
//! policy of Table C.5. Quick: 3 seeds, 5 iterations of 2 episodes of 40 steps, a 3 × 64
//! policy fitted for 300 steps of batch 256 per call.
//!
//! **Full size** (`server/experiments/results/apex/`, AMD EPYC Zen 2, 5 seeds), last-half
//! success: APEX's policy 0.80 (four seeds at 1.0, one at 0.0) against its teacher's 0.99,
//! i.e. 81 % of it; APEX's warm-started teacher 0.99 against plain iCEM's 0.38 at the same
//! budget; BC 0.20, BC-DAgger 0.05, GPS-fixed 0.00 (policy and teacher). The adaptive λ
//! keeps the spread (σ after the last CEM iteration 0.28) where the fixed λ collapses it
//! (0.20).
//!
//! **Findings at quick size** (see `report.md`). GPS with a fixed λ never learns here: the
//! cost is exactly flat until a candidate moves the cube, so with any λ > 0 the KL alone
//! ranks the candidates and the planner follows the untrained policy, never reaching the
//! cube (λ = 1 and λ = 0.1 gave identical runs); this is the failure of thesis Fig. 4.13,
//! and in the thesis' Fetch Pick&Place too only APEX learns. APEX's policy lags its
//! teacher at this size: 2 teacher episodes per iteration (the thesis uses 25 on Fetch)
//! give a few hundred labels, and the policy's mean must close the gripper within the
//! 3.5 cm grasp window; a 1000-step fit per call did not close the gap. The warm start
//! replaces iCEM's initial mean with the policy's sequence at every step. Initialising
//! the mean from the policy only at an episode's first step (the shifted mean afterwards)
//! measured worse (seeds 0–5, last-half success of the teacher 0.28 against 0.50), its
//! teacher failing for good once a trained but failing policy seeds the mean. Without
//! the mean initialisation (policy sample, shift and KL kept) the teacher does not
//! collapse (0.56) but the policy alone does worse (0.17 against 0.33; 0.22 with Table
//! C.5's 3 × 128 network and 1000 fit steps), and Table C.4 sets the warm start.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use foresight_proto::{AgentSpec, ApexVariant, PlannerKind, PolicySpec};
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::episode::{spec, step_seed};
use super::plot::{self, Axes, Curve};
use super::report::{markdown_table, mean_std, text_table, Report};
use super::{CellKey, Experiment, Options};
use crate::planning::{EpisodeMemory, GroundTruthModel, Guide, PlanInput, Planner};
use crate::policy::bc::Labels;
use crate::policy::GaussianPolicy;

/// The environment (thesis: Fetch Pick&Place with the ground-truth model).
pub const ENV: &str = "noisy_pick_place:noise=0";

/// Final cube–target distance counted as success (metres).
pub const SUCCESS_DISTANCE: f32 = 0.05;

/// The compared extraction methods, in the thesis' order.
pub const METHODS: [ApexVariant; 4] = [
    ApexVariant::Bc,
    ApexVariant::BcDagger,
    ApexVariant::GpsFixed,
    ApexVariant::Apex,
];

/// Snake-case name of a variant (as in specs).
pub fn variant_name(v: ApexVariant) -> &'static str {
    match v {
        ApexVariant::Bc => "bc",
        ApexVariant::BcDagger => "bc_dagger",
        ApexVariant::GpsFixed => "gps_fixed",
        ApexVariant::Apex => "apex",
    }
}

/// One APEX run's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Environment.
    pub env: String,
    /// Seed (policy initialisation and planner sampling).
    pub seed: u64,
    /// APEX iterations.
    pub iterations: u32,
    /// Teacher episodes per iteration (Table C.4's n).
    pub rollouts: u32,
    /// Planner budget (trajectories per step).
    pub budget: u32,
    /// Planning horizon.
    pub horizon: u32,
    /// Colored-noise exponent.
    pub beta: f32,
    /// Steps per episode.
    pub steps: u32,
    /// The policy and its training (the variant included).
    pub policy: PolicySpec,
}

/// One episode's result.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Sum of rewards.
    pub ret: f64,
    /// Final cube–target distance.
    pub distance: f64,
    /// Whether `distance < SUCCESS_DISTANCE`.
    pub success: bool,
}

/// One APEX iteration's results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IterationResult {
    /// The teacher's episodes.
    pub teacher: Vec<EpisodeResult>,
    /// The policy alone (after the iteration's first fit).
    pub policy: EpisodeResult,
    /// Labels after the iteration.
    pub labels: usize,
    /// BC loss of the iteration's last fit.
    pub loss: f32,
}

/// One APEX run's results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Outcome {
    /// Per APEX iteration.
    pub iterations: Vec<IterationResult>,
    /// Mean sampling std after each CEM iteration (see the module docs).
    pub std_by_cem_iteration: Vec<f32>,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// The experiment.
#[derive(Debug, Clone, Copy, Default)]
pub struct Apex;

/// A resolved spec for `cell` (planner and policy).
fn agent_spec(c: &Cell) -> anyhow::Result<AgentSpec> {
    let mut s = spec(&c.env, PlannerKind::Icem, c.budget, c.beta)?;
    s.planner.horizon = c.horizon;
    s.seed = c.seed;
    s.policy = Some(c.policy.clone());
    Ok(s)
}

/// Stored labels: inputs, actions, and whether each came from relabelling.
#[derive(Default)]
struct Dataset {
    inputs: Vec<f32>,
    actions: Vec<f32>,
    relabelled: Vec<bool>,
}

struct Run<'a> {
    cell: &'a Cell,
    planner: Planner,
    model: GroundTruthModel,
    din: usize,
    act_dim: usize,
}

impl Run<'_> {
    /// One planner step, guided by `policy` for the guiding variants.
    fn plan(
        &self,
        policy: &Arc<GaussianPolicy>,
        obs: &[f32],
        memory: &mut EpisodeMemory,
        seed: u64,
    ) -> anyhow::Result<Vec<f32>> {
        let input = PlanInput {
            observation: obs,
            goal: None,
            deadline: None,
            seed,
        };
        let out = match crate::apex::gps_cost(&self.cell.policy, policy) {
            Some(kl) => self.planner.plan_guided(
                &self.model,
                &input,
                memory,
                Some(&Guide {
                    prior: policy.as_ref(),
                    kl: Some(kl),
                }),
            ),
            None => self.planner.plan(&self.model, &input, memory),
        };
        Ok(out?.action)
    }

    /// An episode acted by `act`; returns its result and the visited states and actions.
    fn episode(
        &self,
        mut act: impl FnMut(&[f32], u32) -> anyhow::Result<Vec<f32>>,
    ) -> anyhow::Result<(EpisodeResult, Vec<f32>, Vec<f32>)> {
        let mut real = foresight_envs::make(&self.cell.env)?;
        let mut obs = real.reset(1000 + self.cell.seed);
        let mut next = vec![0.0f32; real.obs_dim()];
        let (mut states, mut actions) = (Vec::new(), Vec::new());
        let mut r = EpisodeResult::default();
        let mut last = 0.0f32;
        for t in 0..self.cell.steps {
            let a = act(&obs, t)?;
            let info = real.step_into(&a, &mut next);
            states.extend_from_slice(&obs[..self.din]);
            actions.extend_from_slice(&a);
            r.ret += info.reward as f64;
            last = info.reward;
            std::mem::swap(&mut obs, &mut next);
            if info.terminated || info.truncated {
                break;
            }
        }
        r.distance = -last as f64;
        r.success = -last < SUCCESS_DISTANCE;
        Ok((r, states, actions))
    }

    /// BC on the newest labels (the planner's only for `bc`).
    fn fit(
        &self,
        policy: &Arc<GaussianPolicy>,
        d: &Dataset,
        seed: u64,
    ) -> (Arc<GaussianPolicy>, f32) {
        let p = &self.cell.policy;
        let n = d.relabelled.len();
        let chosen: Vec<usize> = (0..n)
            .rev()
            .filter(|&i| p.variant != ApexVariant::Bc || !d.relabelled[i])
            .take(p.max_labels as usize)
            .collect();
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for &i in chosen.iter().rev() {
            x.extend_from_slice(&d.inputs[i * self.din..(i + 1) * self.din]);
            y.extend_from_slice(&d.actions[i * self.act_dim..(i + 1) * self.act_dim]);
        }
        let mut next = (**policy).clone();
        let rep = next.fit(
            &Labels {
                inputs: &x,
                actions: &y,
                rows: chosen.len(),
            },
            seed,
        );
        next.set_version(policy.version() + 1);
        (Arc::new(next), rep.loss)
    }
}

/// Planner seed of teacher episode `r` of iteration `it` (the same for every variant).
fn teacher_seed(seed: u64, it: u32, r: u32) -> u64 {
    seed.wrapping_mul(0x9E37_79B9)
        .wrapping_add(((it as u64) << 16) | r as u64)
}

/// Runs one cell (see the module docs).
pub fn run_apex(c: &Cell) -> anyhow::Result<Outcome> {
    let t0 = std::time::Instant::now();
    let s = agent_spec(c)?;
    let run = Run {
        cell: c,
        planner: Planner::new(&s)?,
        model: GroundTruthModel::new(foresight_envs::make(&c.env)?)?,
        din: s.obs_dim as usize,
        act_dim: s.act_dim as usize,
    };
    let mut policy = Arc::new(GaussianPolicy::new(&s)?);
    let mut data = Dataset::default();
    let mut out = Outcome {
        iterations: Vec::new(),
        std_by_cem_iteration: Vec::new(),
        seconds: 0.0,
    };
    let cem_iters = run.planner.settings().iterations.max(1);
    for it in 0..c.iterations {
        // Lines 5–7: teacher episodes with iCEM_π (guided by the current policy).
        let mut teacher = Vec::new();
        for r in 0..c.rollouts {
            let es = teacher_seed(c.seed, it, r);
            let mut memory = EpisodeMemory::default();
            let traced = it == 0 && r == 0;
            if traced {
                memory.trace_std();
            }
            let (res, st, ac) =
                run.episode(|obs, t| run.plan(&policy, obs, &mut memory, step_seed(es, t)))?;
            if traced {
                out.std_by_cem_iteration = mean_by_iteration(memory.std_trace(), cem_iters);
            }
            data.relabelled
                .extend(std::iter::repeat_n(false, ac.len() / run.act_dim));
            data.inputs.extend(st);
            data.actions.extend(ac);
            teacher.push(res);
        }
        // Line 8: BC.
        let fit_seed = c.seed ^ (it as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03);
        let (p, mut loss) = run.fit(&policy, &data, fit_seed);
        policy = p;
        // Line 9: the policy alone.
        let (alone, states, _) = run.episode(|obs, _| Ok(policy.act(obs, None)))?;
        // Lines 10–12: DAgger relabelling and a second fit.
        if c.policy.variant.relabels() {
            let mut memory = EpisodeMemory::default();
            let es = teacher_seed(c.seed, it, 0xFFFF);
            for (t, obs) in states.chunks_exact(run.din).enumerate() {
                let a = run.plan(&policy, obs, &mut memory, step_seed(es, t as u32))?;
                data.inputs.extend_from_slice(obs);
                data.actions.extend_from_slice(&a);
                data.relabelled.push(true);
            }
            let (p, l) = run.fit(&policy, &data, fit_seed ^ 1);
            policy = p;
            loss = l;
        }
        out.iterations.push(IterationResult {
            teacher,
            policy: alone,
            labels: data.relabelled.len(),
            loss,
        });
    }
    out.seconds = t0.elapsed().as_secs_f64();
    Ok(out)
}

/// Mean over planning steps of the trace value at each CEM iteration index.
fn mean_by_iteration(trace: &[f32], iters: usize) -> Vec<f32> {
    let steps = trace.len() / iters;
    (0..iters)
        .map(|i| (0..steps).map(|s| trace[s * iters + i]).sum::<f32>() / steps.max(1) as f32)
        .collect()
}

impl Experiment for Apex {
    type Cell = Cell;
    type Outcome = Outcome;
    const NAME: &'static str = "apex";
    const DESCRIPTION: &'static str = "Thesis Fig. 4.11–4.13 (Alg. 3): policies extracted \
        from iCEM by BC, BC-DAgger, GPS with fixed λ and APEX on noise-free pick-and-place \
        with the ground-truth model; policy-alone and teacher success per APEX iteration, \
        and the planner's action spread for fixed against adaptive λ.";

    fn cells(&self, opts: &Options) -> Vec<Cell> {
        let seeds = opts.seeds_or(5, 3);
        let base = PolicySpec::default();
        let (iterations, rollouts, steps, policy) = if opts.quick {
            (
                5,
                2,
                40,
                PolicySpec {
                    hidden_width: 64,
                    batch_size: 256,
                    iterations: 300,
                    ..base
                },
            )
        } else {
            (8, 4, 50, base)
        };
        let mut out = Vec::new();
        for &variant in &METHODS {
            for seed in 0..seeds as u64 {
                out.push(Cell {
                    env: ENV.into(),
                    seed,
                    iterations,
                    rollouts,
                    budget: 100,
                    horizon: 15,
                    beta: 1.0,
                    steps,
                    policy: PolicySpec {
                        variant,
                        ..policy.clone()
                    },
                });
            }
        }
        out
    }

    fn key(&self, c: &Cell) -> CellKey {
        CellKey::new(
            variant_name(c.policy.variant),
            format!("{}@{}", c.env, c.budget),
            c.seed,
        )
    }

    fn run_cell(&self, c: &Cell) -> anyhow::Result<Outcome> {
        run_apex(c)
    }

    fn report(
        &self,
        _opts: &Options,
        results: &[(Cell, Outcome)],
        dir: &Path,
    ) -> anyhow::Result<Report> {
        let a = analyse(results);
        let mut md = String::new();
        let iters = a.iterations;
        let mut header: Vec<String> = vec!["method".into()];
        header.extend((1..=iters).map(|i| format!("it {i}")));
        header.push("last half".into());
        let h: Vec<&str> = header.iter().map(String::as_str).collect();
        let rows = |f: &dyn Fn(&MethodStats) -> (&Vec<Stat>, Stat)| -> Vec<Vec<String>> {
            a.methods
                .iter()
                .map(|m| {
                    let (per, last) = f(m);
                    let mut r = vec![m.label.clone()];
                    r.extend(per.iter().map(fmt_stat));
                    r.push(fmt_stat(&last));
                    r
                })
                .collect()
        };
        let success_rows = rows(&|m| (&m.success, m.success_last));
        let return_rows = rows(&|m| (&m.ret, m.return_last));
        md += &format!(
            "## Success per APEX iteration\n\nSuccess rate (cube within {SUCCESS_DISTANCE} m of \
             the target at the end), mean ± std over {} seeds. Policy rows: the policy \
             alone; teacher rows: the variant's planner (plain iCEM for `bc`, iCEM guided by \
             the policy for `gps_fixed` and `apex`), same budget. Cell settings are in \
             `cells/*.json`.\n\n{}\n![success per iteration](apex_success.svg)\n\n",
            a.seeds,
            markdown_table(&h, &success_rows)
        );
        md += "\"Last half\": per seed, the mean over iterations ⌊I/2⌋ + 1 … I; mean ± std \
               over seeds.\n\n**Reading it.** GPS with a fixed λ cannot learn on this task: \
               the cost is exactly flat until a candidate moves the cube, so with any λ > 0 \
               the KL term alone ranks the candidates and the planner follows the untrained \
               policy without ever reaching the cube (thesis Fig. 4.13; in the thesis' Fetch \
               Pick&Place only APEX learns). With the adaptive λ the weight is 0 while the \
               cost is flat, so APEX's planner explores like plain iCEM and is then pulled \
               towards the policy it trains.\n\n";
        md += &format!(
            "## Return per APEX iteration\n\n{}\n![return per iteration](apex_return.svg)\n\n",
            markdown_table(&h, &return_rows)
        );
        let std_header = ["method", "σ after CEM it 1", "σ after last CEM it"];
        let std_rows: Vec<Vec<String>> = a
            .spread
            .iter()
            .map(|(k, v)| {
                let (m0, s0) = mean_std(&v.iter().map(|c| c[0] as f64).collect::<Vec<_>>());
                let (m1, s1) = mean_std(
                    &v.iter()
                        .map(|c| *c.last().unwrap_or(&0.0) as f64)
                        .collect::<Vec<_>>(),
                );
                vec![
                    k.clone(),
                    format!("{m0:.3} ± {s0:.3}"),
                    format!("{m1:.3} ± {s1:.3}"),
                ]
            })
            .collect();
        md += &format!(
            "## Action spread from an untrained policy (Fig. 4.13A)\n\nThe planner's sampling \
             std (action units) after each CEM iteration, averaged over the steps of the first \
             teacher episode (guided by the untrained policy for `gps_fixed` and `apex`).\n\n\
             {}\n![action std over CEM iterations](apex_spread.svg)\n",
            markdown_table(&std_header, &std_rows)
        );
        a.plots(dir)?;
        let table = text_table(
            &["method", "success (last half)", "return (last half)"],
            &a.methods
                .iter()
                .map(|m| {
                    vec![
                        m.label.clone(),
                        fmt_stat(&m.success_last),
                        fmt_stat(&m.return_last),
                    ]
                })
                .collect::<Vec<_>>(),
        );
        Ok(Report {
            markdown: md,
            table,
            headline: a.headline(),
        })
    }
}

/// Mean, std over seeds.
type Stat = (f64, f64);

fn fmt_stat(s: &Stat) -> String {
    format!("{:.2} ± {:.2}", s.0, s.1)
}

/// One row of the analysis: a variant's policy or teacher.
#[derive(Debug, Clone)]
pub struct MethodStats {
    /// `bc`, …, or `bc teacher (icem)`, ….
    pub label: String,
    /// Key in the headline.
    pub key: String,
    /// Success per iteration (mean, std over seeds).
    pub success: Vec<Stat>,
    /// Return per iteration.
    pub ret: Vec<Stat>,
    /// Per seed, mean success over the last half of the iterations; mean, std over seeds.
    pub success_last: Stat,
    /// The same for the return.
    pub return_last: Stat,
    /// Per seed success per iteration (for the plot's band).
    per_seed: Vec<Vec<f64>>,
}

/// Every row and the spread traces.
#[derive(Debug, Clone)]
pub struct Analysis {
    /// APEX iterations (the smallest of any cell).
    pub iterations: usize,
    /// Seeds (the smallest count of any variant).
    pub seeds: usize,
    /// Policy rows (in [`METHODS`] order), then teacher rows.
    pub methods: Vec<MethodStats>,
    /// Per variant: per seed, the std after each CEM iteration.
    pub spread: Vec<(String, Vec<Vec<f32>>)>,
}

fn stats(per_seed: Vec<Vec<f64>>, iters: usize, label: String, key: String) -> MethodStats {
    let at = |i: usize| mean_std(&per_seed.iter().map(|s| s[i]).collect::<Vec<_>>());
    let half = iters / 2;
    let last = mean_std(
        &per_seed
            .iter()
            .map(|s| s[half..iters].iter().sum::<f64>() / (iters - half).max(1) as f64)
            .collect::<Vec<_>>(),
    );
    MethodStats {
        label,
        key,
        success: (0..iters).map(at).collect(),
        ret: Vec::new(),
        success_last: last,
        return_last: (0.0, 0.0),
        per_seed,
    }
}

/// The analysis of every cell.
pub fn analyse(results: &[(Cell, Outcome)]) -> Analysis {
    let iters = results
        .iter()
        .map(|(_, o)| o.iterations.len())
        .min()
        .unwrap_or(0);
    let mut by: BTreeMap<&'static str, Vec<&Outcome>> = BTreeMap::new();
    for (c, o) in results {
        by.entry(variant_name(c.policy.variant))
            .or_default()
            .push(o);
    }
    let seeds = by.values().map(Vec::len).min().unwrap_or(0);
    let mut methods = Vec::new();
    let mut teachers = Vec::new();
    let mut spread = Vec::new();
    for v in METHODS {
        let name = variant_name(v);
        let Some(os) = by.get(name) else { continue };
        let row = |f: &dyn Fn(&IterationResult) -> (f64, f64), label: String, key: String| {
            let succ: Vec<Vec<f64>> = os
                .iter()
                .map(|o| o.iterations[..iters].iter().map(|i| f(i).0).collect())
                .collect();
            let rets: Vec<Vec<f64>> = os
                .iter()
                .map(|o| o.iterations[..iters].iter().map(|i| f(i).1).collect())
                .collect();
            let mut m = stats(succ, iters, label, key);
            let r = stats(rets, iters, String::new(), String::new());
            m.ret = r.success;
            m.return_last = r.success_last;
            m
        };
        methods.push(row(
            &|i| (i.policy.success as u8 as f64, i.policy.ret),
            name.to_string(),
            name.to_string(),
        ));
        let tlabel = match v {
            ApexVariant::Bc => "plain icem (bc's teacher)".to_string(),
            _ => format!("{name}'s teacher"),
        };
        teachers.push(row(
            &|i| {
                let n = i.teacher.len().max(1) as f64;
                (
                    i.teacher.iter().filter(|e| e.success).count() as f64 / n,
                    i.teacher.iter().map(|e| e.ret).sum::<f64>() / n,
                )
            },
            tlabel,
            format!("{name}_teacher"),
        ));
        spread.push((
            name.to_string(),
            os.iter().map(|o| o.std_by_cem_iteration.clone()).collect(),
        ));
    }
    methods.extend(teachers);
    Analysis {
        iterations: iters,
        seeds,
        methods,
        spread,
    }
}

impl Analysis {
    /// The row with headline key `key`.
    pub fn method(&self, key: &str) -> Option<&MethodStats> {
        self.methods.iter().find(|m| m.key == key)
    }

    fn plots(&self, dir: &Path) -> anyhow::Result<()> {
        let band = |m: &MethodStats, y: &[Stat], per_seed: Option<&Vec<Vec<f64>>>| Curve {
            label: m.label.clone(),
            points: y
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let (lo, hi) = match per_seed {
                        Some(ps) => ps
                            .iter()
                            .map(|v| v[i])
                            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                                (a.min(x), b.max(x))
                            }),
                        None => (s.0 - s.1, s.0 + s.1),
                    };
                    ((i + 1) as f64, s.0, lo, hi)
                })
                .collect(),
        };
        let success: Vec<Curve> = self
            .methods
            .iter()
            .map(|m| band(m, &m.success, Some(&m.per_seed)))
            .collect();
        plot::curves(
            &dir.join("apex_success.svg"),
            &Axes {
                title: "success per APEX iteration (mean, min–max over seeds)",
                x: "APEX iteration",
                y: "success rate",
                log_x: false,
            },
            &success,
        )?;
        let ret: Vec<Curve> = self.methods.iter().map(|m| band(m, &m.ret, None)).collect();
        plot::curves(
            &dir.join("apex_return.svg"),
            &Axes {
                title: "return per APEX iteration (mean ± std over seeds)",
                x: "APEX iteration",
                y: "return",
                log_x: false,
            },
            &ret,
        )?;
        let spread: Vec<Curve> = self
            .spread
            .iter()
            .filter(|(k, _)| k != "bc_dagger")
            .map(|(k, v)| {
                let n = v.iter().map(Vec::len).min().unwrap_or(0);
                Curve {
                    label: match k.as_str() {
                        "bc" => "plain icem".into(),
                        "gps_fixed" => "fixed λ (gps_fixed)".into(),
                        "apex" => "adaptive λ (apex)".into(),
                        o => o.into(),
                    },
                    points: (0..n)
                        .map(|i| {
                            let xs: Vec<f64> = v.iter().map(|c| c[i] as f64).collect();
                            let (m, s) = mean_std(&xs);
                            ((i + 1) as f64, m, m - s, m + s)
                        })
                        .collect(),
                }
            })
            .collect();
        plot::curves(
            &dir.join("apex_spread.svg"),
            &Axes {
                title: "action std over CEM iterations, untrained policy (mean ± std)",
                x: "CEM iteration",
                y: "sampling std",
                log_x: false,
            },
            &spread,
        )
    }

    /// Mean std after the last CEM iteration of variant `name`, over seeds.
    pub fn final_spread(&self, name: &str) -> Option<f64> {
        let (_, v) = self.spread.iter().find(|(k, _)| k == name)?;
        let xs: Vec<f64> = v
            .iter()
            .filter_map(|c| c.last().map(|&x| x as f64))
            .collect();
        (!xs.is_empty()).then(|| mean_std(&xs).0)
    }

    fn headline(&self) -> serde_json::Value {
        let rows: BTreeMap<&str, serde_json::Value> = self
            .methods
            .iter()
            .map(|m| {
                (
                    m.key.as_str(),
                    json!({
                        "success": m.success.iter().map(|s| s.0).collect::<Vec<_>>(),
                        "return": m.ret.iter().map(|s| s.0).collect::<Vec<_>>(),
                        "success_last_half": m.success_last.0,
                        "return_last_half": m.return_last.0,
                    }),
                )
            })
            .collect();
        let spread: BTreeMap<&str, Option<f64>> = self
            .spread
            .iter()
            .map(|(k, _)| (k.as_str(), self.final_spread(k)))
            .collect();
        json!({
            "experiment": "apex",
            "env": ENV,
            "iterations": self.iterations,
            "seeds": self.seeds,
            "methods": rows,
            "final_cem_std": spread,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trace_means_per_cem_iteration() {
        let t = [1.0, 0.5, 3.0, 1.5];
        assert_eq!(mean_by_iteration(&t, 2), vec![2.0, 1.0]);
    }
}
